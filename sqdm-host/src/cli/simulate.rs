//! `sqdm demo`, `sqdm simulate` and `sqdm experiment`.

use std::path::{Path, PathBuf};

use clap::Args;
use sqdm_core::{
    ControllerParams, Dip, FeedbackParams, FeedforwardParams, LimitParams, PlantParams,
    PotentialReference, SpectrumModel, SpectrumParams,
};
use sqdm_hal::sample_loop::NoDeadline;

use super::{choice, parse_duration, progress_bar, user_sample, SourceArg};
use crate::laws::{label, parse_list};
use crate::params::ParamSet;
use crate::sim::experiments::{run_experiment, Experiment};
use crate::sim::image::ImageSource;
use crate::sim::map::Interpolation;
use crate::sim::output::{table, write_outcome, write_report};
use crate::sim::run::{simulate, Numeric, ScanOrder, SimConfig};
use crate::sim::sample::BuiltIn;
use crate::sim::scan::{ScanSetup, FF_CAPACITY};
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
    check_out_dir("--out", &a.out)?;
    let (plo, phi) = bounds::PIXELS;
    if !(plo..=phi).contains(&a.pixels) {
        return Err(SimError::Invalid(format!(
            "--pixels {}: must lie in {plo} … {phi} (the feedforward holds {phi} bins per line)",
            a.pixels
        )));
    }
    let sample = a
        .sample
        .build(a.pixels, 600.0, &PotentialReference::paper())?;
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = a.scan_time;
    cfg.seed = a.seed;
    if a.which != Experiment::ScanTime {
        check_timing(&cfg)?;
    }
    create_out_dir("--out", &a.out)?;
    // The bar counts samples of the scans; its total is an estimate for `all`.
    let per_sim = cfg.total_samples();
    let sims = match a.which {
        Experiment::Evolution => 4,
        Experiment::Images | Experiment::Table => 1,
        Experiment::ScanTime => 10,
        Experiment::DipShape => 0,
        Experiment::Headline => 26,
        Experiment::All => 17,
    };
    let bar = progress_bar(per_sim * sims / 2, "experiments");
    let started = std::time::Instant::now();
    let summary = run_experiment(a.which, &cfg, &a.out, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    super::out(&summary);
    super::outln(&format!(
        "{:.1} s; figures and JSON in {}",
        started.elapsed().as_secs_f64(),
        a.out.display()
    ));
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
    /// Built-in sample [default: island] (not with --vneg/--vpos).
    #[arg(long, value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
    sample: Option<BuiltIn>,
    /// Your own V⁻ map: the dip parameter per pixel, V (.npy f64/f32;
    /// .gsf; .csv or .txt, comma or whitespace separated, no header; rows
    /// are lines in scan order, the first row scanned first). Needs --vpos.
    #[arg(long, requires = "vpos")]
    vneg: Option<PathBuf>,
    /// Your own V⁺ map (same format and shape as --vneg; above V⁻ at
    /// every pixel).
    #[arg(long, requires = "vneg")]
    vpos: Option<PathBuf>,
    /// Side of the scanned square along x, Å [default: 600; a .gsf map
    /// brings its own].
    #[arg(long)]
    size_angstrom: Option<f64>,
    /// Which dip maps to scan: neg, pos or both.
    #[arg(long, default_value = "both", value_parser = choice::<Which>(&["neg", "pos", "both"]))]
    dip: Which,
    /// Which feedback laws, comma-separated: esc (the paper's extremum
    /// seeking), stc (the paper's slope tracking), tracker (sqdm's
    /// background-compensated tracker), or all.
    #[arg(long, default_value = "all", value_parser = parse_laws)]
    controller: Laws,
    /// Feedforward from earlier passes: on or off.
    #[arg(long, default_value = "on", value_parser = choice::<OnOff>(&["on", "off"]))]
    feedforward: OnOff,
    /// Which earlier passes the feedforward predicts from: previous_pass,
    /// same_direction, both_passes, or predicted (the multi-line predictor
    /// over every pass, learning the tracker's lag-free on-point bias)
    /// [default: the parameters' `feedforward_source`; paper, auto and a
    /// file without one: each law's own, predicted for the tracker,
    /// previous_pass for esc and stc].
    #[arg(long, value_parser = choice::<SourceArg>(&SourceArg::NAMES))]
    feedforward_source: Option<SourceArg>,
    /// Controller parameters: `paper` (Tab. III; the tracker at its
    /// defaults for the scan speed), `auto` (fit a sweep at the first pixel
    /// and derive everything from it) or a JSON file (what `sqdm tune
    /// --write-params` writes, or `sqdm tune --json`'s whole output).
    #[arg(long, default_value = "paper")]
    params: String,
    /// Scan time per dip map (e.g. 2h, 30min).
    #[arg(long, default_value = "2h", value_parser = parse_duration)]
    scan_time: f64,
    /// Pixels per line (and lines) of a built-in sample, 2 … 1024
    /// [default: 200] (user maps bring their own).
    #[arg(long)]
    pixels: Option<usize>,
    /// Sample period (e.g. 5ms, 50us), 10 µs … 1 s.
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
    /// The sample drifts under the tip at VX,VY Å/min (|v| ≤ 1000 per
    /// axis): V⁻ is scanned first, V⁺ right after it, so the V⁺ map is of
    /// a sample moved on by v·T_map (`sqdm potential --register` aligns
    /// them). The maps are scored against the sample as each scan saw it
    /// at the middle of each line, Φ* against the V⁻ scan's.
    #[arg(long, value_name = "VX,VY", value_parser = crate::cli::parse_drift, allow_hyphen_values = true)]
    drift: Option<sqdm_hal::emulation::Drift>,
    /// How the two dip maps are scanned: sequential (all of V⁻, then all
    /// of V⁺, --scan-time each) or interleaved (every line forward and
    /// backward on V⁻, then on V⁺, before the next line: one frame in
    /// twice --scan-time, the rests for the dip switches at the line starts
    /// included, so each pass is shorter). Interleaved needs --dip both.
    #[arg(long, default_value = "sequential", value_parser = choice::<ScanOrder>(&ScanOrder::NAMES))]
    scan_order: ScanOrder,
    /// Lines scanned on the first line before each dip map (or the
    /// interleaved frame), 0 … 1024, so the feedforward has learned the
    /// first line before it is imaged; their time is in --scan-time, so
    /// the frame's passes are faster.
    #[arg(long, value_name = "LINES", default_value_t = 0, allow_hyphen_values = true,
          value_parser = clap::value_parser!(u16).range(0..=1024))]
    lead_in_lines: u16,
    /// Time per pass of the lead-in (e.g. 18s): slow enough for the loop
    /// to follow the first line without the feedforward it teaches
    /// [default: a pass of a 2 h map, or the frame's if that is slower].
    /// Needs --lead-in-lines.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration)]
    lead_in_pass_time: Option<f64>,
    /// What the tracker images: the bias, or its model-based dip estimate.
    #[arg(long, default_value = "bias", value_parser = choice::<ImageSource>(&ImageSource::NAMES))]
    image: ImageSource,
    /// Output directory (created; an existing file is refused before any
    /// work).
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

/// Runs `sqdm simulate`: every input is checked (the output folder, the
/// scan's size and timing, the maps, the parameters of every run) before
/// the first sample is simulated.
pub fn simulate_cmd(a: SimulateArgs) -> Result<(), SimError> {
    let cfg = simulate_config(&a)?;
    let bar = progress_bar(cfg.total_samples(), "simulating");
    let started = std::time::Instant::now();
    let outcome = simulate(&cfg, &|n| bar.inc(n))?;
    bar.finish_and_clear();
    let elapsed = started.elapsed().as_secs_f64();
    let runs = outcome.records();
    let mut files = write_outcome(&a.out, &outcome, cfg.feedforward)?;
    // Always, so `sqdm potential --truth DIR/truth` scores any run (the
    // README's drift section compares a drifting run with a still one).
    files.extend(write_truth(&a.out, &cfg)?);
    let report = write_report(
        &a.out,
        &runs,
        &files,
        simulate_report(&cfg, a.noise_asd, elapsed),
    )?;
    super::outln(&format!(
        "sample {}, {}×{} px, {} per dip map, Ts = {}, laws {}, seed {}",
        cfg.sample.name,
        cfg.pixels(),
        cfg.lines(),
        format_duration(cfg.scan_time_s),
        format_duration(cfg.ts),
        cfg.laws.join(", "),
        cfg.seed
    ));
    super::out(&table(&runs));
    if !cfg.drift.is_still() {
        let t_map = cfg.microscope()?.drift_start(Dip::Positive)?;
        let (dx, dy) = cfg.drift.displacement(t_map);
        let pitch = cfg.size_angstrom() / cfg.pixels() as f64;
        super::outln(&format!(
            "drift {:.4},{:.4} Å/min: the V⁺ scan sees the sample moved by ({:.2}, {:.2}) Å = \
             ({:.3}, {:.3}) px from the V⁻ scan; maps scored against the sample as each scan saw \
             it, Φ* against the V⁻ scan's (truth/vneg.npy, truth/vpos.npy)",
            f64::from(cfg.drift.vx) * 60.0,
            f64::from(cfg.drift.vy) * 60.0,
            dx,
            dy,
            f64::from(dx) / pitch,
            f64::from(dy) / pitch,
        ));
    }
    super::outln(&format!(
        "{:.1} s; figures, maps (.npy, .gsf) and {} in {}",
        elapsed,
        report
            .file_name()
            .and_then(|n| n.to_str())
            .unwrap_or("report.json"),
        a.out.display()
    ));
    Ok(())
}

/// Writes `DIR/truth/vneg.npy` and `vpos.npy`: the spectrum minima of both
/// dips where the V⁻ scan saw the sample (a drifting run's V⁻ frame), as
/// `sqdm potential --truth` reads them.
fn write_truth(dir: &Path, cfg: &SimConfig) -> Result<Vec<PathBuf>, SimError> {
    let truth = dir.join("truth");
    std::fs::create_dir_all(&truth)
        .map_err(|e| SimError::Io(format!("{}: {e}", truth.display())))?;
    let mut files = Vec::new();
    for (dip, name) in [(Dip::Negative, "vneg.npy"), (Dip::Positive, "vpos.npy")] {
        let map = crate::sim::run::truth_from(cfg, dip, 0.0)?;
        let path = truth.join(name);
        crate::io::write_npy(&path, &map).map_err(|e| SimError::Io(e.to_string()))?;
        files.push(path);
    }
    Ok(files)
}

/// What `report.json` of a simulation says beside its runs.
fn simulate_report(cfg: &SimConfig, noise_asd: Option<f64>, elapsed: f64) -> serde_json::Value {
    // The parameters every run used, resolved (a law the set does not give
    // runs at sqdm-core's default for the scan, stated here).
    let mut controllers = serde_json::Map::new();
    for &dip in &cfg.dips {
        let mut laws = serde_json::Map::new();
        for &law in &cfg.laws {
            if let Ok(setup) = cfg.setup(dip, law) {
                laws.insert(law.to_string(), crate::json::value(&setup.controller));
            }
        }
        controllers.insert(dip.name().to_string(), serde_json::Value::Object(laws));
    }
    crate::json::value(&serde_json::json!({
        "sample": cfg.sample.name,
        "pixels_per_line": cfg.pixels(),
        "lines": cfg.lines(),
        // Å from the map's metres, without the conversion's last-bit noise.
        "size_angstrom": format!("{:.12e}", cfg.size_angstrom()).parse::<f64>().unwrap_or(f64::NAN),
        "scan_time_s": cfg.scan_time_s,
        "seed": cfg.seed,
        "ts_s": cfg.ts,
        "numeric": cfg.numeric,
        "laws": cfg.laws,
        "feedforward": cfg.feedforward,
        "params": crate::json::value(&cfg.params),
        "controllers": controllers,
        "plant": crate::json::value(&cfg.plant),
        "noise_asd_hz_per_sqrt_hz": noise_asd,
        "controller_model": crate::json::value(&cfg.controller_model),
        "front_end": "ideal (no converter quantisation)",
        "drift_angstrom_per_min": [f64::from(cfg.drift.vx) * 60.0, f64::from(cfg.drift.vy) * 60.0],
        "elapsed_s": elapsed,
    }))
}

/// Bounds of a simulation the machine can hold and run, stated in the
/// errors that enforce them.
pub mod bounds {
    /// Side of the scan, Å (sqdm-hal's scan generator).
    pub const SIZE_ANGSTROM: (f64, f64) = (1e-3, 1e7);
    /// Pixels per line: 2 … the feedforward's bins per line
    /// ([`crate::sim::scan::FF_CAPACITY`]).
    pub const PIXELS: (usize, usize) = (2, crate::sim::scan::FF_CAPACITY);
    /// Lines of a map (the scan generator counts them in 16 bits).
    pub const LINES: (usize, usize) = (1, 65_535);
    /// Pixels of a map: 2²⁰ (every run keeps a dozen f64 maps of this size,
    /// ≈ 8 MB each).
    pub const MAP_PIXELS: usize = 1 << 20;
    /// Samples per pass (sqdm-hal's scan generator counts them in 31 bits).
    pub const SAMPLES_PER_PASS: f64 = 2_147_483_648.0;
    /// Samples per dip map: 2³² (≈ 3–4 min of one core per map and law at
    /// ≈ 50 ns per sample; at Ts = 5 ms, 5 965 h per map).
    pub const SAMPLES_PER_MAP: f64 = 4_294_967_296.0;
    /// Cost of one simulated sample, s (the tracker's loop, README "Speed"),
    /// for the time estimate printed before a long run.
    pub const SECONDS_PER_SAMPLE: f64 = 5e-8;
}

fn invalid(text: String) -> SimError {
    SimError::Invalid(text)
}

/// Refuses `dir` as the output folder of a run before any work (without
/// creating it): an existing file, or a path whose nearest existing
/// ancestor is a file or a read-only folder. [`create_out_dir`] makes it
/// once every other check has passed.
pub fn check_out_dir(flag: &str, dir: &Path) -> Result<(), SimError> {
    if dir.exists() && !dir.is_dir() {
        return Err(invalid(format!(
            "{flag} {}: exists and is not a folder (give a folder to write the results into)",
            dir.display()
        )));
    }
    let mut at = Some(dir);
    while let Some(p) = at {
        let probe = if p.as_os_str().is_empty() {
            Path::new(".")
        } else {
            p
        };
        if let Ok(meta) = std::fs::metadata(probe) {
            if !meta.is_dir() {
                return Err(invalid(format!(
                    "{flag} {}: {} is a file, not a folder",
                    dir.display(),
                    probe.display()
                )));
            }
            if meta.permissions().readonly() {
                return Err(invalid(format!(
                    "{flag} {}: {} is read-only",
                    dir.display(),
                    probe.display()
                )));
            }
            return Ok(());
        }
        at = p.parent();
    }
    Ok(())
}

/// Creates the output folder `dir` (after [`check_out_dir`]) and checks
/// that a file can be written into it.
pub fn create_out_dir(flag: &str, dir: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|e| {
        invalid(format!(
            "{flag} {}: cannot create the folder: {e}",
            dir.display()
        ))
    })?;
    let probe = dir.join(format!(".sqdm-write-test-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(|e| {
        invalid(format!(
            "{flag} {}: cannot write into the folder: {e}",
            dir.display()
        ))
    })?;
    let _ = std::fs::remove_file(&probe);
    Ok(())
}

/// The configuration `sqdm simulate` runs, every input checked against
/// [`bounds`] and every run's controller built and validated (errors in
/// the options' terms) — before any work.
pub fn simulate_config(a: &SimulateArgs) -> Result<SimConfig, SimError> {
    check_out_dir("--out", &a.out)?;
    crate::cli::check_sample_period(a.ts, crate::cli::HOST_TS_RANGE).map_err(invalid)?;
    if let Some(size) = a.size_angstrom {
        let (lo, hi) = bounds::SIZE_ANGSTROM;
        if !(size.is_finite() && (lo..=hi).contains(&size)) {
            return Err(invalid(format!(
                "--size-angstrom {size}: the side of the scan must lie in {lo} … {hi:e} Å"
            )));
        }
    }
    if !(0.0..=0.9).contains(&a.speed_variation) {
        return Err(invalid(format!(
            "--speed-variation {}: must lie in [0, 0.9]",
            a.speed_variation
        )));
    }
    let reference = PotentialReference::paper();
    let (plo, phi) = bounds::PIXELS;
    let sample = match (&a.vneg, &a.vpos) {
        (Some(n), Some(p)) => {
            let ignored = [
                ("--sample", a.sample.is_some()),
                ("--pixels", a.pixels.is_some()),
            ];
            if let Some((flag, _)) = ignored.iter().find(|(_, given)| *given) {
                return Err(invalid(format!(
                    "{flag} applies to built-in samples; the maps given with --vneg/--vpos \
                     bring their own pixels (drop {flag}, or drop --vneg/--vpos)"
                )));
            }
            let s = user_sample(n, p, a.size_angstrom)?;
            let (w, h) = s.v_neg.shape();
            if !(plo..=phi).contains(&w)
                || !(bounds::LINES.0..=bounds::LINES.1).contains(&h)
                || w * h > bounds::MAP_PIXELS
            {
                return Err(invalid(format!(
                    "{}: {w}×{h} px: a map may have {plo} … {phi} pixels per line, up to {} lines \
                     and {} pixels in all",
                    n.display(),
                    bounds::LINES.1,
                    bounds::MAP_PIXELS
                )));
            }
            s
        }
        _ => {
            let pixels = a.pixels.unwrap_or(200);
            if !(plo..=phi).contains(&pixels) {
                return Err(invalid(format!(
                    "--pixels {pixels}: must lie in {plo} … {phi} (the feedforward holds {phi} bins per line)"
                )));
            }
            a.sample.unwrap_or(BuiltIn::Island).build(
                pixels,
                a.size_angstrom.unwrap_or(600.0),
                &reference,
            )?
        }
    };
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
    cfg.drift = a.drift.unwrap_or(sqdm_hal::emulation::Drift::NONE);
    cfg.feedforward = a.feedforward == OnOff::On;
    if let (Some(_), false) = (a.feedforward_source, cfg.feedforward) {
        return Err(invalid(
            "--feedforward-source: the feedforward is off (--feedforward off); drop one".into(),
        ));
    }
    cfg.laws = a.controller.0.clone();
    cfg.dips = match a.dip {
        Which::Neg => vec![Dip::Negative],
        Which::Pos => vec![Dip::Positive],
        Which::Both => vec![Dip::Negative, Dip::Positive],
    };
    cfg.scan_order = a.scan_order;
    cfg.lead_in_lines = a.lead_in_lines;
    if let Some(t) = a.lead_in_pass_time {
        if a.lead_in_lines == 0 {
            return Err(invalid(
                "--lead-in-pass-time: there is no lead-in (--lead-in-lines 0): give \
                 --lead-in-lines 1 or more, or drop --lead-in-pass-time"
                    .into(),
            ));
        }
        cfg.lead_in_pass_time_s = Some(t);
    }
    if cfg.scan_order == ScanOrder::Interleaved {
        // Its passes are what the rests leave (checked again once the
        // parameters give the slew limit).
        cfg.check_interleaved()?;
    }
    check_timing(&cfg)?;
    let mut given = None;
    cfg.params = match a.params.as_str() {
        "paper" => ParamSet::paper(),
        "auto" => {
            let first = cfg.sample.dip_positions()[0];
            let (params, model) =
                crate::tune::auto_params(first, &cfg.plant, cfg.seed + 100, &cfg.params)
                    .map_err(|e| invalid(format!("--params auto: {e}")))?;
            cfg.controller_model = Some(model);
            params
        }
        file => {
            let p = ParamSet::from_file(Path::new(file)).map_err(|e| invalid(e.to_string()))?;
            given = Some(p.clone());
            p
        }
    };
    if let Some(SourceArg(f)) = a.feedforward_source {
        cfg.params.feedforward_source = Some(f);
    }
    // Only a source the user gave can be the wrong one for a law: each
    // law's own is right for it.
    if let (true, Some(given)) = (cfg.feedforward, cfg.params.feedforward_source) {
        if let Some(w) = crate::laws::predictor_warning(given, cfg.laws.iter().copied()) {
            // Named where it came from: the flag, or the file's key (a
            // user who set it in a file never typed the flag).
            let origin = match a.feedforward_source {
                Some(_) => "--feedforward-source predicted".to_string(),
                None => format!("{}: \"feedforward_source\": \"predicted\"", a.params),
            };
            super::note(&format!("warning: {origin}: {w}"));
        }
    }
    let source = match a.params.as_str() {
        "paper" | "auto" => format!("--params {}", a.params),
        file => file.to_string(),
    };
    cfg.check_turn_budget(&format!(
        "{source}: feedforward_turn_bins = {}",
        cfg.params.feedforward_turn_bins
    ))?;
    // Every run the options ask for, and every law the file gives (a
    // section no run uses is still checked, then named in a warning).
    for &dip in &cfg.dips {
        for &law in &cfg.laws {
            check_run(&cfg, dip, law, &source, a)?;
        }
    }
    if let Some(p) = &given {
        let mut unused = Vec::new();
        for dip in [Dip::Negative, Dip::Positive] {
            for law in p.dip(dip).iter() {
                check_run(&cfg, dip, law.name(), &source, a)?;
                if !(cfg.dips.contains(&dip) && cfg.laws.contains(&law.name())) {
                    unused.push(format!("{}.{}", dip.name(), law.name()));
                }
            }
        }
        if !unused.is_empty() {
            super::note(&format!(
                "warning: {source}: {} not used by this run (--controller {}, --dip {})",
                unused.join(", "),
                cfg.laws.join(","),
                match a.dip {
                    Which::Neg => "neg",
                    Which::Pos => "pos",
                    Which::Both => "both",
                }
            ));
        }
    }
    // The rests of an interleaved scan follow from the model and the slew
    // limit the parameters give.
    if cfg.scan_order == ScanOrder::Interleaved {
        cfg.check_interleaved()?;
        check_timing(&cfg)?;
    }
    let runs = (cfg.dips.len() * cfg.laws.len()) as f64;
    let estimate = cfg.total_samples() as f64 * bounds::SECONDS_PER_SAMPLE
        / runs.min(rayon::current_num_threads() as f64).max(1.0);
    if estimate > 60.0 {
        super::note(&format!(
            "note: {} scans of {:.2e} samples each: about {} on {} cores",
            runs,
            cfg.total_samples() as f64 / runs,
            format_duration(estimate.round()),
            rayon::current_num_threads()
        ));
    }
    create_out_dir("--out", &a.out)?;
    Ok(cfg)
}

/// The scan's timing against [`bounds`]: at least one sample per pixel
/// and pass, at most [`bounds::SAMPLES_PER_PASS`] per pass and
/// [`bounds::SAMPLES_PER_MAP`] per dip map.
fn check_timing(cfg: &SimConfig) -> Result<(), SimError> {
    let (lines, pixels) = (cfg.lines() as f64, cfg.pixels() as f64);
    let per_pass = cfg.pass_time_s() / cfg.ts;
    let least = pixels.max(2.0);
    let what = format!(
        "{} lines of {} px at --ts {}",
        cfg.lines(),
        cfg.pixels(),
        flag_duration(cfg.ts)
    );
    let lead = cfg.lead_in_pass_s();
    if lead > 0.0 {
        let lead_samples = lead / cfg.ts;
        if !(lead_samples.round() >= least && lead_samples <= bounds::SAMPLES_PER_PASS) {
            return Err(invalid(format!(
                "--lead-in-pass-time {}: {what} need {} … {} per pass",
                flag_duration(lead),
                flag_duration(least * cfg.ts),
                flag_duration((bounds::SAMPLES_PER_PASS * cfg.ts).floor())
            )));
        }
        if per_pass.is_nan() || per_pass.round() < least {
            return Err(invalid(format!(
                "--lead-in-lines {} at --lead-in-pass-time {}: the lead-in takes {} of \
                 --scan-time {}, leaving the frame's {what} fewer than one sample per pixel: \
                 give fewer lead-in lines, a shorter --lead-in-pass-time or a longer --scan-time",
                cfg.lead_in_lines,
                flag_duration(lead),
                flag_duration(cfg.lead_in_time_s().round()),
                flag_duration(cfg.scan_time_s),
            )));
        }
    }
    if per_pass.is_nan() || per_pass.round() < least {
        return Err(invalid(format!(
            "--scan-time {}: {what} leave {:.0} sample(s) per pass, fewer than one per pixel: \
             give --scan-time ≥ {} or --ts ≤ {}",
            flag_duration(cfg.scan_time_s),
            per_pass.round(),
            flag_duration(2.0 * lines * least * cfg.ts),
            flag_duration(cfg.pass_time_s() / least)
        )));
    }
    let per_map = 2.0 * lines * per_pass;
    let most = (2.0 * lines * bounds::SAMPLES_PER_PASS).min(bounds::SAMPLES_PER_MAP);
    if per_pass > bounds::SAMPLES_PER_PASS || per_map > most {
        return Err(invalid(format!(
            "--scan-time {}: {what} make {per_map:.2e} samples per dip map; at most {most:.2e} \
             (2³² per map, 2³¹ per pass): give --scan-time ≤ {}",
            flag_duration(cfg.scan_time_s),
            flag_duration((most * cfg.ts).floor())
        )));
    }
    Ok(())
}

/// Builds and validates the controller of `law` on `dip` (before any
/// work), with sqdm-core's field names turned into the options that set
/// them.
fn check_run(
    cfg: &SimConfig,
    dip: Dip,
    law: &'static str,
    source: &str,
    a: &SimulateArgs,
) -> Result<(), SimError> {
    // Everything the scan builds before its first sample: the raster, the
    // operating point, the front end and the loop in its numeric type.
    let result = cfg.setup(dip, law).and_then(|s| {
        s.validate()?;
        let vb0 = s.operating_point()?.bias;
        s.front_end(vb0)?;
        match cfg.numeric {
            Numeric::F32 => s.sample_loop::<f32, FF_CAPACITY>(vb0).map(drop),
            Numeric::Fixed => s.sample_loop::<sqdm_core::Fx, FF_CAPACITY>(vb0).map(drop),
        }
    });
    let Err(SimError::Param(e)) = result else {
        return result;
    };
    let given = |what: &str| format!("{what} ({source})");
    let run = format!("{} on the {} dip", label(law), dip.name());
    let v = e.value;
    Err(invalid(match e.field {
        "tracker.bandwidth" if v * cfg.ts as f32 > 0.2 => format!(
            "--ts {}: the tracker's bandwidth λ = {v} s⁻¹ ({}) needs Ts ≤ 0.2/λ = {}",
            flag_duration(cfg.ts),
            if cfg.params.dip(dip).get(law).is_some() {
                given("as given")
            } else {
                "sqdm-core's default".to_string()
            },
            flag_duration(f64::from(0.2 / v))
        ),
        "feedforward.window" if cfg.feedforward && (v as usize) > cfg.pixels() => format!(
            "{} {}: the feedforward's moving mean spans {v} pixels ({}): give at least {v} \
             pixels per line, a smaller feedforward_window, or --feedforward off",
            if a.vneg.is_some() {
                "map width"
            } else {
                "--pixels"
            },
            cfg.pixels(),
            given("feedforward_window")
        ),
        "scan.length" | "feedforward.x_end" => format!(
            "--size-angstrom {}: the side of the scan must lie in {} … {:e} Å",
            cfg.size_angstrom(),
            bounds::SIZE_ANGSTROM.0,
            bounds::SIZE_ANGSTROM.1
        ),
        _ => format!("{run}: {e} ({source})"),
    }))
}

/// A duration as people write it: `2 h`, `30 min`, `90 s`, `5 ms`,
/// `50 µs` (4 significant digits).
pub fn format_duration(s: f64) -> String {
    let (v, unit) = if s >= 3600.0 {
        (s / 3600.0, "h")
    } else if s >= 60.0 {
        (s / 60.0, "min")
    } else if s >= 1.0 || s == 0.0 || !s.is_finite() {
        (s, "s")
    } else if s >= 1e-3 {
        (s * 1e3, "ms")
    } else {
        (s * 1e6, "µs")
    };
    if v.abs() >= 1e6 && v.is_finite() {
        // 1e30 h, not thirty-one digits.
        return format!("{v:.3e} {unit}").replace(".000e", "e");
    }
    let v = if v.is_finite() && v != 0.0 {
        let k = 10f64.powi(3 - v.abs().log10().floor() as i32);
        (v * k).round() / k
    } else {
        v
    };
    format!("{v} {unit}")
}

/// A duration as a flag takes it (`6.667min`, `750µs`).
fn flag_duration(s: f64) -> String {
    format_duration(s).replace(' ', "")
}

/// `sqdm demo`: every law on both dips of the paper's spectrum, started
/// half a dip width from its operating point on the inner side, for 30 s
/// through the loop every scan and board runs.
pub fn demo() -> Result<(), SimError> {
    let spectrum = sqdm_core::Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let model = SpectrumModel::paper();
    let ts = 5e-3;
    super::outln("dip  law         target V   start V    after 5 s  after 30 s  error mV");
    for dip in [Dip::Negative, Dip::Positive] {
        let w = spectrum.params().width(dip) as f64;
        for name in FeedbackParams::NAMES {
            let feedback = FeedbackParams::default_for(name, dip, ts)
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
            super::outln(&format!(
                "{:<4} {:<11} {:>9.5} {:>9.5} {:>10.5} {:>11.5} {:>9.3}",
                dip.name(),
                label(name),
                target,
                start,
                at5,
                last,
                (f64::from(last) - target) * 1e3
            ));
        }
    }
    Ok(())
}
