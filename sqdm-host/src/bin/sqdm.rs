//! The `sqdm` command line.

use clap::{Args, Parser, Subcommand, ValueEnum};
use sqdm_core::*;
use sqdm_host::cli::{parse_duration, progress_bar, user_sample};
use sqdm_host::sim::experiments::{run_experiment, Experiment};
use sqdm_host::sim::output::{table, write_outcome, write_report};
use sqdm_host::sim::run::{
    simulate, ControllerKind, ImageSource, Method, Numeric, ParamSet, SimConfig,
};
use sqdm_host::sim::sample::BuiltIn;
use sqdm_host::sim::scan::Interpolation;
use sqdm_host::sim::SimError;
use std::path::PathBuf;

/// Scanning quantum dot microscopy: simulate, tune and drive the control loop.
#[derive(Parser)]
#[command(name = "sqdm", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Short demonstration of the core loop: ESC and STC acquire both dips
    /// of the paper's spectrum (Tab. I) from 0.5 dip widths away.
    Demo,
    /// Simulate whole scans (Sec. IV): dip maps, Φ* images, MSE/PSNR.
    Simulate(SimulateArgs),
    /// Run one of the paper's experiments (or all), writing PNG and JSON.
    Experiment(ExperimentArgs),
    /// Run an emulated board (controller, plant and scan) on a pseudo-terminal or TCP port.
    Emulate(sqdm_host::console::EmulateArgs),
    /// One-shot board commands that print JSON (status, get, set, sweep, start, stop, record, …).
    Ctl(sqdm_host::console::CtlArgs),
    /// The tuning console: live plots, sweep view, parameter editing.
    Console(sqdm_host::console::ConsoleArgs),
    /// Φ* image from recorded V⁻ and V⁺ maps (eq. SQDM).
    Potential(sqdm_host::console::PotentialArgs),
    /// Processor in the loop: the controller on QEMU's emulated Cortex-M4F,
    /// the microscope here, every sample over the emulated UART; compared
    /// with the same scan on the host, with the UART's throughput.
    Pil(sqdm_host::link::pil::PilArgs),
    /// Fit the spectrum model to a Δf(Vb) sweep and derive every controller
    /// parameter (ESC, STC) from it.
    Tune(sqdm_host::tune::TuneArgs),
    /// Fit every pixel of a grid spectroscopy file (Nanonis .3ds) and write
    /// V∓ and Φ* maps (.npy, .gsf, .png) with report.json.
    Grid(sqdm_host::grid::GridArgs),
}

/// Options of `sqdm experiment`.
#[derive(Args, Debug)]
struct ExperimentArgs {
    /// Which experiment.
    #[arg(value_enum)]
    which: Experiment,
    /// Built-in sample.
    #[arg(long, value_enum, default_value_t = BuiltIn::Island)]
    sample: BuiltIn,
    /// Pixels per line.
    #[arg(long, default_value_t = 200)]
    pixels: usize,
    /// Scan time per dip map (the scan-time sweep ignores it).
    #[arg(long, default_value = "2h", value_parser = parse_duration)]
    scan_time: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Output directory.
    #[arg(long, default_value = "sqdm-out/experiments")]
    out: PathBuf,
}

fn experiment_cmd(a: ExperimentArgs) -> Result<(), SimError> {
    if !(2..=1024).contains(&a.pixels) {
        return Err(SimError::Invalid(format!(
            "--pixels {}: must lie in 2..=1024",
            a.pixels
        )));
    }
    let sample = a
        .sample
        .build(a.pixels, 600.0, &PotentialReference::paper())?;
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = a.scan_time;
    cfg.seed = a.seed;
    // The bar counts samples of the scans; its total is an estimate for `all`.
    let per_sim = cfg.total_samples();
    let sims = match a.which {
        Experiment::Evolution => 4,
        Experiment::Images | Experiment::Table => 1,
        Experiment::ScanTime => 10,
        Experiment::DipShape => 0,
        Experiment::Headline => 18,
        Experiment::All => 17,
    };
    let bar = progress_bar(per_sim * sims / 2, "experiments");
    let started = std::time::Instant::now();
    let summary = run_experiment(a.which, &cfg, &a.out, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    print!("{summary}");
    println!(
        "{:.1} s; figures and JSON in {}",
        started.elapsed().as_secs_f64(),
        a.out.display()
    );
    Ok(())
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum Which {
    Neg,
    Pos,
    Both,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum ControllerChoice {
    Esc,
    Stc,
    Both,
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
enum OnOff {
    On,
    Off,
}

/// Options of `sqdm simulate`.
#[derive(Args, Debug)]
struct SimulateArgs {
    /// Built-in sample.
    #[arg(long, value_enum, default_value_t = BuiltIn::Island)]
    sample: BuiltIn,
    /// Your own V⁻ map (CSV: rows are lines in scan order, columns x pixels,
    /// volts, no header; or .npy f64/f32). Needs --vpos.
    #[arg(long, requires = "vpos")]
    vneg: Option<PathBuf>,
    /// Your own V⁺ map (same format and shape as --vneg).
    #[arg(long, requires = "vneg")]
    vpos: Option<PathBuf>,
    /// Side of the scanned square along x, Å.
    #[arg(long, default_value_t = 600.0)]
    size_angstrom: f64,
    /// Which dip maps to scan.
    #[arg(long, value_enum, default_value_t = Which::Both)]
    dip: Which,
    /// Which feedback controller(s).
    #[arg(long, value_enum, default_value_t = ControllerChoice::Both)]
    controller: ControllerChoice,
    /// Feedforward from the previous pass.
    #[arg(long, value_enum, default_value_t = OnOff::On)]
    feedforward: OnOff,
    /// Control method: `sqdm` (beyond the paper; the default) or `paper`
    /// (the paper's controller as published).
    #[arg(long, value_enum, default_value_t = Method::Sqdm)]
    method: Method,
    /// Controller parameters: `paper` (Tab. III), `auto` (fit a sweep at
    /// the first pixel and derive everything from it) or a JSON file.
    #[arg(long, default_value = "paper")]
    params: String,
    /// Scan time per dip map (e.g. 2h, 30min).
    #[arg(long, default_value = "2h", value_parser = parse_duration)]
    scan_time: f64,
    /// Pixels per line (built-in samples; user maps bring their own).
    #[arg(long, default_value_t = 200)]
    pixels: usize,
    /// Sample period (e.g. 5ms, 50us).
    #[arg(long, default_value = "5ms", value_parser = parse_duration)]
    ts: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Numeric type of the loop.
    #[arg(long, value_enum, default_value_t = Numeric::F32)]
    numeric: Numeric,
    /// Dip positions between pixel centres.
    #[arg(long, value_enum, default_value_t = Interpolation::Nearest)]
    interpolation: Interpolation,
    /// Relative scan-speed variation within a pass (0 = constant).
    #[arg(long, default_value_t = 0.0)]
    speed_variation: f64,
    /// What `--method sqdm` images: the bias or the tracker's model-based
    /// dip estimate.
    #[arg(long, value_enum, default_value_t = ImageSource::Bias)]
    image: ImageSource,
    /// Output directory.
    #[arg(long, default_value = "sqdm-out")]
    out: PathBuf,
}

fn simulate_cmd(a: SimulateArgs) -> Result<(), SimError> {
    let reference = PotentialReference::paper();
    let sample = match (&a.vneg, &a.vpos) {
        (Some(n), Some(p)) => user_sample(n, p, a.size_angstrom)?,
        _ => {
            if !(2..=1024).contains(&a.pixels) {
                return Err(SimError::Invalid(format!(
                    "--pixels {}: must lie in 2..=1024",
                    a.pixels
                )));
            }
            a.sample.build(a.pixels, a.size_angstrom, &reference)?
        }
    };
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = a.scan_time;
    cfg.ts = a.ts;
    cfg.seed = a.seed;
    cfg.method = a.method;
    cfg.numeric = a.numeric;
    cfg.interpolation = a.interpolation;
    cfg.speed_variation = a.speed_variation;
    cfg.image_source = a.image;
    cfg.feedforward = a.feedforward == OnOff::On;
    cfg.dips = match a.dip {
        Which::Neg => vec![Dip::Negative],
        Which::Pos => vec![Dip::Positive],
        Which::Both => vec![Dip::Negative, Dip::Positive],
    };
    cfg.controllers = match a.controller {
        ControllerChoice::Esc => vec![ControllerKind::Esc],
        ControllerChoice::Stc => vec![ControllerKind::Stc],
        ControllerChoice::Both => vec![ControllerKind::Esc, ControllerKind::Stc],
    };
    cfg.params = match a.params.as_str() {
        "paper" => ParamSet::paper(),
        "auto" => {
            let (params, model) = sqdm_host::sim::run::auto_params(&cfg)?;
            cfg.controller_model = Some(model);
            params
        }
        file => ParamSet::from_file(std::path::Path::new(file))?,
    };
    let bar = progress_bar(cfg.total_samples(), "simulating");
    let started = std::time::Instant::now();
    let outcome = simulate(&cfg, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    let runs = outcome.records();
    write_outcome(&a.out, &outcome, cfg.feedforward)?;
    let report = write_report(
        &a.out,
        &runs,
        serde_json::json!({
            "sample": cfg.sample.name,
            "seed": cfg.seed,
            "ts_s": cfg.ts,
            "numeric": cfg.numeric,
            "params": cfg.params,
            "plant": cfg.plant,
            "controller_model": cfg.controller_model,
            "elapsed_s": elapsed,
        }),
    )?;
    println!(
        "sample {}, {}×{} px, {} per dip map, Ts = {} ms, method {:?}, seed {}",
        cfg.sample.name,
        cfg.pixels(),
        cfg.sample.v_neg.height(),
        format_duration(cfg.scan_time_s),
        cfg.ts * 1e3,
        cfg.method,
        cfg.seed
    );
    print!("{}", table(&runs));
    println!(
        "{:.1} s; figures, maps (.npy, .gsf) and {} in {}",
        elapsed,
        report
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("report.json"),
        a.out.display()
    );
    Ok(())
}

fn tune_cmd(a: sqdm_host::tune::TuneArgs) -> Result<(), SimError> {
    let text = sqdm_host::tune::run_tune(&a).map_err(|e| SimError::Invalid(e.to_string()))?;
    print!("{text}");
    Ok(())
}

fn format_duration(s: f64) -> String {
    if s >= 3600.0 && (s / 3600.0).fract() == 0.0 {
        format!("{} h", s / 3600.0)
    } else if s >= 60.0 {
        format!("{} min", s / 60.0)
    } else {
        format!("{s} s")
    }
}

fn demo() -> Result<(), ParamError> {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let ts = 5e-3;
    println!("dip  controller  target V   start V    after 5 s  after 30 s  error mV");
    for dip in [Dip::Negative, Dip::Positive] {
        let vmin = spectrum.dip_minimum(dip, dips)?;
        let w = spectrum.params().width(dip) as f64;
        for esc in [true, false] {
            let (feedback, target) = if esc {
                (FeedbackParams::Esc(EscParams::paper(dip)), vmin)
            } else {
                let p = StcParams::paper(dip);
                let stc = Stc::<f32>::new(&p, &spectrum, dip, dips, ts)?;
                (FeedbackParams::Stc(p), stc.operating_point() as f64)
            };
            let params = ControllerParams {
                ts,
                dip,
                feedback,
                feedforward: FeedforwardParams::per_pixel(600.0, 200, 5),
                limits: LimitParams::default(),
            };
            let ctrl = TwoDof::<f32>::new(&params, &spectrum, dips, 256)?;
            let start = (target + dip.inner_sign() * 0.5 * w) as f32;
            let mut state = TwoDofState::<f32, 256>::new(start);
            let mut plant = Plant::new(&PlantParams::paper(), ts, 1, start, dips)?;
            let mut vb_mod = start;
            let mut at5 = 0.0;
            for n in 0..(30.0 / ts) as usize {
                let df = plant.step(vb_mod, dips);
                let out = ctrl.step(&mut state, df, 300.0);
                vb_mod = out.vb_mod;
                if n == (5.0 / ts) as usize {
                    at5 = out.vb;
                }
            }
            println!(
                "{:<4} {:<11} {:>9.5} {:>9.5} {:>10.5} {:>11.5} {:>9.3}",
                dip.name(),
                if esc { "esc" } else { "stc" },
                target,
                start,
                at5,
                state.vb(),
                (state.vb() as f64 - target) * 1e3
            );
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo => demo().map_err(SimError::from),
        Command::Simulate(a) => simulate_cmd(a),
        Command::Experiment(a) => experiment_cmd(a),
        Command::Emulate(a) => return sqdm_host::console::run_emulate(a),
        Command::Ctl(a) => return sqdm_host::console::run_ctl(a),
        Command::Console(a) => return sqdm_host::console::run_console(a),
        Command::Potential(a) => return sqdm_host::console::run_potential(a),
        Command::Pil(a) => return sqdm_host::link::pil::run_pil_cmd(a),
        Command::Tune(a) => tune_cmd(a),
        Command::Grid(a) => return sqdm_host::grid::run_grid_cmd(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
