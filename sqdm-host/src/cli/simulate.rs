//! `sqdm demo`, `sqdm simulate` and `sqdm experiment`.

use std::path::PathBuf;

use clap::Args;
use sqdm_core::{
    ControllerParams, Dip, FeedbackParams, FeedforwardParams, LimitParams, PlantParams,
    PotentialReference, SpectrumModel, SpectrumParams,
};
use sqdm_hal::sample_loop::NoDeadline;

use super::{choice, parse_duration, progress_bar, user_sample};
use crate::laws::{label, parse_list};
use crate::params::ParamSet;
use crate::sim::experiments::{run_experiment, Experiment};
use crate::sim::image::ImageSource;
use crate::sim::map::Interpolation;
use crate::sim::output::{table, write_outcome, write_report};
use crate::sim::run::{simulate, Numeric, SimConfig};
use crate::sim::sample::BuiltIn;
use crate::sim::scan::ScanSetup;
use crate::sim::SimError;

/// Options of `sqdm experiment`.
#[derive(Args, Debug)]
pub struct ExperimentArgs {
    /// Which experiment.
    #[arg(value_parser = choice::<Experiment>(&Experiment::NAMES))]
    which: Experiment,
    /// Built-in sample.
    #[arg(long, default_value = "island", value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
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

/// Runs `sqdm experiment`.
pub fn experiment_cmd(a: ExperimentArgs) -> Result<(), SimError> {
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

/// Which dips `--dip` names.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Which {
    Neg,
    Pos,
    Both,
}

impl std::str::FromStr for Which {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "neg" => Ok(Self::Neg),
            "pos" => Ok(Self::Pos),
            "both" => Ok(Self::Both),
            _ => Err(format!("{s:?}: use neg, pos or both")),
        }
    }
}

/// Options of `sqdm simulate`.
#[derive(Args, Debug)]
pub struct SimulateArgs {
    /// Built-in sample.
    #[arg(long, default_value = "island", value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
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
    /// Which dip maps to scan: neg, pos or both.
    #[arg(long, default_value = "both", value_parser = choice::<Which>(&["neg", "pos", "both"]))]
    dip: Which,
    /// Which feedback laws, comma-separated: esc (the paper's extremum
    /// seeking), stc (the paper's slope tracking), tracker (sqdm's
    /// background-compensated tracker), or all.
    #[arg(long, default_value = "all", value_parser = parse_laws)]
    controller: Laws,
    /// Feedforward from the previous pass: on or off.
    #[arg(long, default_value = "on", value_parser = choice::<OnOff>(&["on", "off"]))]
    feedforward: OnOff,
    /// Controller parameters: `paper` (Tab. III; the tracker at its
    /// defaults for the scan speed), `auto` (fit a sweep at the first pixel
    /// and derive everything from it) or a JSON file.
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
    /// Δf noise as a density, Hz/√Hz (one-sided ASD): σ per sample =
    /// asd·√(1/(2·Ts)), so a faster loop sees more noise per sample, as
    /// from a real PLL [default: σ = 0.03 Hz per sample at every Ts, the
    /// paper's; that is 3e-3 at 5 ms].
    #[arg(long, value_name = "HZ_PER_SQRT_HZ", value_parser = crate::cli::parse_noise_asd)]
    noise_asd: Option<f64>,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Numeric type of the loop: f32 or fixed.
    #[arg(long, default_value = "f32", value_parser = choice::<Numeric>(&Numeric::NAMES))]
    numeric: Numeric,
    /// Dip positions between pixel centres: nearest or bilinear.
    #[arg(long, default_value = "nearest", value_parser = choice::<Interpolation>(&Interpolation::NAMES))]
    interpolation: Interpolation,
    /// Scan-speed variation within a pass (0 = constant, at most 0.9): the
    /// speed is ∝ 1 − a·(1 − 6p(1−p)) over the pass phase p.
    #[arg(long, default_value_t = 0.0)]
    speed_variation: f64,
    /// What the tracker images: the bias, or its model-based dip estimate.
    #[arg(long, default_value = "bias", value_parser = choice::<ImageSource>(&ImageSource::NAMES))]
    image: ImageSource,
    /// Output directory.
    #[arg(long, default_value = "sqdm-out")]
    out: PathBuf,
}

/// A list of feedback laws (sqdm-core's names).
#[derive(Clone, Debug)]
pub struct Laws(pub Vec<&'static str>);

/// Parses `esc,tracker` or `all` into [`Laws`].
pub fn parse_laws(text: &str) -> Result<Laws, String> {
    parse_list(text).map(Laws)
}

/// On or off.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum OnOff {
    /// On.
    On,
    /// Off.
    Off,
}

impl std::str::FromStr for OnOff {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "on" => Ok(Self::On),
            "off" => Ok(Self::Off),
            _ => Err(format!("{s:?}: use on or off")),
        }
    }
}

/// Runs `sqdm simulate`.
pub fn simulate_cmd(a: SimulateArgs) -> Result<(), SimError> {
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
    if !(0.0..=0.9).contains(&a.speed_variation) {
        return Err(SimError::Invalid(format!(
            "--speed-variation {}: must lie in [0, 0.9]",
            a.speed_variation
        )));
    }
    crate::cli::check_sample_period(a.ts, crate::cli::HOST_TS_RANGE).map_err(SimError::Invalid)?;
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = a.scan_time;
    cfg.ts = a.ts;
    if let Some(asd) = a.noise_asd {
        cfg.plant.noise_sigma = sqdm_core::plant::noise_sigma_for_asd(asd as f32, a.ts as f32);
    }
    cfg.seed = a.seed;
    cfg.numeric = a.numeric;
    cfg.interpolation = a.interpolation;
    cfg.speed_variation = a.speed_variation;
    cfg.image_source = a.image;
    cfg.feedforward = a.feedforward == OnOff::On;
    cfg.laws = a.controller.0.clone();
    cfg.dips = match a.dip {
        Which::Neg => vec![Dip::Negative],
        Which::Pos => vec![Dip::Positive],
        Which::Both => vec![Dip::Negative, Dip::Positive],
    };
    cfg.params = match a.params.as_str() {
        "paper" => ParamSet::paper(),
        "auto" => {
            let first = cfg.sample.dip_positions()[0];
            let (params, model) =
                crate::tune::auto_params(first, &cfg.plant, cfg.seed + 100, &cfg.params)
                    .map_err(|e| SimError::Invalid(format!("--params auto: {e}")))?;
            cfg.controller_model = Some(model);
            params
        }
        file => ParamSet::from_file(std::path::Path::new(file))
            .map_err(|e| SimError::Invalid(e.to_string()))?,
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
            "laws": cfg.laws,
            "params": cfg.params,
            "plant": cfg.plant,
            "noise_asd_hz_per_sqrt_hz": a.noise_asd,
            "controller_model": cfg.controller_model,
            "front_end": "ideal (no converter quantisation)",
            "elapsed_s": elapsed,
        }),
    )?;
    println!(
        "sample {}, {}×{} px, {} per dip map, Ts = {}, laws {}, seed {}",
        cfg.sample.name,
        cfg.pixels(),
        cfg.sample.v_neg.height(),
        format_duration(cfg.scan_time_s),
        format_duration(cfg.ts),
        cfg.laws.join(", "),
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

/// A duration as people write it: `2 h`, `30 min`, `90 s`.
pub fn format_duration(s: f64) -> String {
    // Six significant digits: the f64 of "100us" is 9.999999999999999e-5.
    let short = |v: f64| format!("{}", (v * 1e6).round() / 1e6);
    if s >= 3600.0 && (s / 3600.0).fract() == 0.0 {
        format!("{} h", s / 3600.0)
    } else if s >= 60.0 {
        format!("{} min", short(s / 60.0))
    } else if s >= 1.0 {
        format!("{} s", short(s))
    } else if s >= 1e-3 {
        format!("{} ms", short(s * 1e3))
    } else {
        format!("{} µs", short(s * 1e6))
    }
}

/// `sqdm demo`: every law on both dips of the paper's spectrum, started
/// half a dip width from its operating point on the inner side, for 30 s
/// through the loop every scan and board runs.
pub fn demo() -> Result<(), SimError> {
    let spectrum = sqdm_core::Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let model = SpectrumModel::paper();
    let ts = 5e-3;
    println!("dip  law         target V   start V    after 5 s  after 30 s  error mV");
    for dip in [Dip::Negative, Dip::Positive] {
        let w = spectrum.params().width(dip) as f64;
        for name in FeedbackParams::NAMES {
            let feedback = FeedbackParams::default_for(name, dip)
                .ok_or_else(|| SimError::Invalid(format!("no law {name}")))?;
            let controller = ControllerParams {
                ts,
                dip,
                feedback,
                feedforward: FeedforwardParams::per_pixel(600.0, 1, 1),
                limits: LimitParams::default(),
            };
            let target = f64::from(controller.operating_point(&spectrum, model.dips)?.bias);
            let setup = ScanSetup::parked(PlantParams::paper(), dips, controller, 1, 30.0)?;
            let start = (target + dip.inner_sign() * 0.5 * w) as f32;
            let mut fe = setup.front_end(start)?;
            let mut sl = setup.sample_loop::<f32, 1>(start)?;
            let (mut at5, mut last) = (0.0f32, 0.0f32);
            for n in 0..(30.0 / ts) as usize {
                last = sl.tick(&mut fe, &mut NoDeadline).vb;
                if n == (5.0 / ts) as usize {
                    at5 = last;
                }
            }
            println!(
                "{:<4} {:<11} {:>9.5} {:>9.5} {:>10.5} {:>11.5} {:>9.3}",
                dip.name(),
                label(name),
                target,
                start,
                at5,
                last,
                (f64::from(last) - target) * 1e3
            );
        }
    }
    Ok(())
}
