//! Whole simulations: one or both dips, ESC and/or STC, the Φ* images and
//! their figures.

use super::metrics::{error_map, error_stats, ErrorStats};
use super::sample::Sample;
use super::scan::{minima, scan_dip, DipScan, Interpolation, Raster, ScanSpec, TraceSpec};
use super::SimError;
use crate::io::Map2;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sqdm_core::{
    ControllerParams, Dip, DipPositions, EscParams, FeedbackParams, FeedforwardParams,
    FeedforwardSource, GainCompensation, LimitParams, PlantParams, PotentialReference, Spectrum,
    SpectrumParams, Stc, StcParams, Tracker, TrackerParams,
};

/// Which feedback law.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ControllerKind {
    /// Extremum seeking.
    Esc,
    /// Slope tracking.
    Stc,
}

/// Which control method.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Method {
    /// The paper's 2DOF controller as published: Tab. III, one-pass mean
    /// feedforward, nothing added.
    Paper,
    /// Beyond the paper: background-compensated slope tracking with a
    /// PLL-cancelling PI and dip-loss recovery (`sqdm_core::tracker`), the
    /// image from the mean of the forward and backward passes (ESC runs as
    /// in `paper`).
    Sqdm,
}

/// Numeric type the loop runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "lowercase")]
pub enum Numeric {
    /// IEEE single precision.
    #[default]
    F32,
    /// The core's fixed-point type (`sqdm_core::Fx`, I24F40), as a board
    /// without FPU runs it.
    Fixed,
}

/// What the `sqdm` method images.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum, Default)]
#[serde(rename_all = "lowercase")]
pub enum ImageSource {
    /// The bias Vb (minus the operating offset), mean of both passes.
    #[default]
    Bias,
    /// The tracker's model-based dip estimate, mean of both passes.
    Estimate,
}

/// Controller parameters of one dip.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct DipParams {
    /// ESC parameters.
    pub esc: EscParams,
    /// STC parameters.
    pub stc: StcParams,
    /// Tracker parameters of `--method sqdm` (absent: the defaults of
    /// [`default_tracker`]).
    #[serde(default)]
    pub tracker: Option<TrackerParams>,
}

/// The `sqdm` tracker of `dip` for a fast-axis speed (Å/s), its bandwidth
/// scheduled by `sqdm_core::tracker::bandwidth_for_speed`.
pub fn default_tracker(dip: Dip, speed_angstrom_per_s: f64) -> TrackerParams {
    TrackerParams::for_dip(
        dip,
        sqdm_core::tracker::bandwidth_for_speed(speed_angstrom_per_s as f32),
    )
}

/// A full parameter set (`--params FILE` reads this as JSON).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ParamSet {
    /// Negative dip.
    pub neg: DipParams,
    /// Positive dip.
    pub pos: DipParams,
    /// Feedforward moving-mean window, pixels (odd).
    pub feedforward_window: u16,
    /// Which earlier pass the feedforward uses.
    pub feedforward_source: FeedforwardSource,
    /// Lines scanned before the feedforward is switched on (procedure step 5).
    pub feedforward_after_lines: usize,
    /// Output limits.
    pub limits: LimitParams,
}

impl ParamSet {
    /// Tab. III as the paper ran it: the core's conventions (see
    /// `sqdm_core::esc`; `k_core = −k_table`) with the paper's literal gain
    /// compensation `G_PLL = 1/(jω+ω_PLL)`
    /// ([`GainCompensation::PaperLiteral`]: the reading that reproduces the
    /// paper's ESC time scales, see README), a 5-pixel mean over the
    /// previous pass, feedforward from the second line.
    pub fn paper() -> Self {
        let esc = |dip| EscParams {
            compensation: GainCompensation::PaperLiteral,
            ..EscParams::paper(dip)
        };
        Self {
            neg: DipParams {
                esc: esc(Dip::Negative),
                stc: StcParams::paper(Dip::Negative),
                tracker: None,
            },
            pos: DipParams {
                esc: esc(Dip::Positive),
                stc: StcParams::paper(Dip::Positive),
                tracker: None,
            },
            feedforward_window: 5,
            feedforward_source: FeedforwardSource::PreviousPass,
            feedforward_after_lines: 1,
            limits: LimitParams::default(),
        }
    }

    /// The parameters of `dip`.
    pub fn dip(&self, dip: Dip) -> &DipParams {
        match dip {
            Dip::Negative => &self.neg,
            Dip::Positive => &self.pos,
        }
    }

    /// Reads a parameter set from a JSON file.
    pub fn from_file(path: &std::path::Path) -> Result<Self, SimError> {
        let text = std::fs::read_to_string(path)
            .map_err(|e| SimError::Invalid(format!("{}: {e}", path.display())))?;
        serde_json::from_str(&text).map_err(|e| {
            SimError::Invalid(format!(
                "{}:{}:{}: {e}",
                path.display(),
                e.line(),
                e.column()
            ))
        })
    }
}

/// Everything one simulation needs.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// The sample (dip maps).
    pub sample: Sample,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Sample period, s.
    pub ts: f64,
    /// Relative speed variation within a pass.
    pub speed_variation: f64,
    /// Dip positions between pixels.
    pub interpolation: Interpolation,
    /// Which dips.
    pub dips: Vec<Dip>,
    /// Which controllers.
    pub controllers: Vec<ControllerKind>,
    /// Feedforward on (after `params.feedforward_after_lines`).
    pub feedforward: bool,
    /// The method.
    pub method: Method,
    /// Controller parameters.
    pub params: ParamSet,
    /// The microscope model.
    pub plant: PlantParams,
    /// Reference point of eq. (SQDM).
    pub reference: PotentialReference,
    /// Noise seed (the positive dip uses `seed + 1`).
    pub seed: u64,
    /// Numeric type of the loop.
    pub numeric: Numeric,
    /// Optional time-evolution recording.
    pub trace: Option<TraceSpec>,
    /// What the `sqdm` method images.
    pub image_source: ImageSource,
    /// The spectrum model the controllers are built on (`--params auto`: the
    /// fit of a sweep at the first pixel); `None`: the plant's own.
    pub controller_model: Option<ControllerModel>,
}

/// A spectrum model for the controllers, as a board has it after
/// procedure step 1 (a local sweep and its fit).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ControllerModel {
    /// The fitted spectrum parameters.
    pub spectrum: SpectrumParams,
    /// The fitted dip positions at the first pixel.
    pub first_pixel: DipPositions,
}

impl SimConfig {
    /// The paper's set-up on `sample`: 2 h per dip map, Ts = 5 ms, both
    /// dips, ESC and STC with feedforward, Tab. I plant, seed 1.
    pub fn paper(sample: Sample) -> Self {
        Self {
            sample,
            scan_time_s: 7200.0,
            ts: 5e-3,
            speed_variation: 0.0,
            interpolation: Interpolation::Nearest,
            dips: vec![Dip::Negative, Dip::Positive],
            controllers: vec![ControllerKind::Esc, ControllerKind::Stc],
            feedforward: true,
            method: Method::Paper,
            params: ParamSet::paper(),
            plant: PlantParams::paper(),
            reference: PotentialReference::paper(),
            seed: 1,
            numeric: Numeric::F32,
            trace: None,
            image_source: ImageSource::Bias,
            controller_model: None,
        }
    }

    /// Pixels per line of the sample.
    pub fn pixels(&self) -> usize {
        self.sample.v_neg.width()
    }

    /// Side of the sample, Å.
    pub fn size_angstrom(&self) -> f64 {
        self.sample.v_neg.x_real_m() * 1e10
    }

    /// The raster of one dip map.
    pub fn raster(&self) -> Raster {
        let mut r = Raster::new(
            self.pixels(),
            self.size_angstrom(),
            self.scan_time_s,
            self.ts,
        );
        r.speed_variation = self.speed_variation;
        r
    }

    /// Total samples of all runs (for progress bars).
    pub fn total_samples(&self) -> u64 {
        let r = self.raster();
        let lines = self.sample.v_neg.height();
        (2 * r.samples_per_pass() * lines) as u64
            * (self.dips.len() * self.controllers.len()) as u64
    }
}

/// One figure of `report.json` (a dip map or a Φ* image).
#[derive(Clone, Debug, Serialize)]
pub struct RunRecord {
    /// `neg`, `pos` or `potential`.
    pub dip: String,
    /// `esc` or `stc`.
    pub controller: ControllerKind,
    /// Feedforward on.
    pub feedforward: bool,
    /// The method.
    pub method: Method,
    /// Numeric type of the loop.
    pub numeric: Numeric,
    /// Sample name.
    pub sample: String,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Pixels per line.
    pub pixels: usize,
    /// MSE against the spectrum minima, V².
    pub mse_v2: f64,
    /// MSE, mV².
    pub mse_mv2: f64,
    /// PSNR against the spectrum minima, dB.
    pub psnr_db: f64,
    /// Smallest error, V.
    pub err_min_v: f64,
    /// Largest error, V.
    pub err_max_v: f64,
    /// Mean error, V.
    pub err_mean_v: f64,
    /// A dip was lost (for `potential`: either).
    pub lost: bool,
    /// The same figures against the input maps (dip parameters / input Φ*).
    pub vs_input: ErrorStats,
    /// The figures of the backward map (dip maps only).
    pub backward: Option<ErrorStats>,
    /// STC: the systematic offset e_STC removed from the map, V.
    pub stc_offset_v: Option<f64>,
    /// Longest run off the dip, samples (dip maps only).
    pub longest_off_dip_samples: Option<usize>,
    /// Fraction of samples off the dip (beyond 3 dip widths; dip maps only).
    pub off_dip_fraction: Option<f64>,
    /// Pixels touched by a dip-loss recovery (dip maps only).
    pub recovered_pixels: Option<usize>,
}

impl RunRecord {
    /// The figures of `image` against `reference` (and `input`) for a run
    /// of `cfg`; the dip-map-only fields are empty and `lost` is false.
    fn new(
        cfg: &SimConfig,
        dip: &str,
        controller: ControllerKind,
        image: &Map2,
        reference: &Map2,
        input: &Map2,
    ) -> Self {
        let stats = error_stats(image, reference);
        Self {
            dip: dip.to_string(),
            controller,
            feedforward: cfg.feedforward,
            method: cfg.method,
            numeric: cfg.numeric,
            sample: cfg.sample.name.clone(),
            scan_time_s: cfg.scan_time_s,
            pixels: cfg.pixels(),
            mse_v2: stats.mse_v2,
            mse_mv2: stats.mse_mv2,
            psnr_db: stats.psnr_db,
            err_min_v: stats.err_min_v,
            err_max_v: stats.err_max_v,
            err_mean_v: stats.err_mean_v,
            lost: false,
            vs_input: error_stats(image, input),
            backward: None,
            stc_offset_v: None,
            longest_off_dip_samples: None,
            off_dip_fraction: None,
            recovered_pixels: None,
        }
    }
}

/// A finished dip-map run.
#[derive(Clone, Debug)]
pub struct DipResult {
    /// Which dip.
    pub dip: Dip,
    /// Which controller.
    pub controller: ControllerKind,
    /// The map as imaged (STC offset removed), V.
    pub map: Map2,
    /// The spectrum minima at every pixel, V.
    pub reference: Map2,
    /// The raw scan.
    pub scan: DipScan,
    /// The record for the report.
    pub record: RunRecord,
}

/// A finished Φ* image.
#[derive(Clone, Debug)]
pub struct PotentialResult {
    /// Which controller.
    pub controller: ControllerKind,
    /// Φ* as imaged, V.
    pub image: Map2,
    /// Φ* from the spectrum minima, V.
    pub reference: Map2,
    /// The record for the report.
    pub record: RunRecord,
}

/// Everything a simulation produced.
#[derive(Clone, Debug)]
pub struct SimOutcome {
    /// Dip maps.
    pub dips: Vec<DipResult>,
    /// Φ* images (where both dips were scanned).
    pub potentials: Vec<PotentialResult>,
}

impl SimOutcome {
    /// All records, dip maps first.
    pub fn records(&self) -> Vec<RunRecord> {
        self.dips
            .iter()
            .map(|d| d.record.clone())
            .chain(self.potentials.iter().map(|p| p.record.clone()))
            .collect()
    }
}

/// The controller parameters of one run.
pub fn controller_params(cfg: &SimConfig, dip: Dip, kind: ControllerKind) -> ControllerParams {
    let p = cfg.params.dip(dip);
    let feedback = match (kind, cfg.method) {
        (ControllerKind::Esc, _) => FeedbackParams::Esc(p.esc),
        (ControllerKind::Stc, Method::Paper) => FeedbackParams::Stc(p.stc),
        (ControllerKind::Stc, Method::Sqdm) => {
            let r = cfg.raster();
            let speed = r.size_angstrom / r.pass_time_s;
            FeedbackParams::Tracker(p.tracker.unwrap_or_else(|| default_tracker(dip, speed)))
        }
    };
    let mut ff = FeedforwardParams::per_pixel(
        cfg.size_angstrom() as f32,
        cfg.pixels() as u16,
        cfg.params.feedforward_window,
    );
    ff.source = cfg.params.feedforward_source;
    ControllerParams {
        ts: cfg.ts as f32,
        dip,
        feedback,
        feedforward: ff,
        limits: cfg.params.limits,
    }
}

/// Scans one dip map with one controller.
pub fn run_dip(
    cfg: &SimConfig,
    dip: Dip,
    kind: ControllerKind,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DipResult, SimError> {
    // The truth (the plant's spectrum) judges the images; the controllers
    // only know the model they were given: the fitted one with
    // `--params auto`, else the plant's own.
    let spectrum = Spectrum::new(cfg.plant.spectrum)?;
    let dips = cfg.sample.dip_positions();
    let reference = minima(&spectrum, dip, &dips)?;
    let (model, start) = match &cfg.controller_model {
        Some(m) => (Spectrum::new(m.spectrum)?, m.first_pixel),
        None => (spectrum, dips[0]),
    };
    let params = controller_params(cfg, dip, kind);
    // Procedure step 2: start at the reference point of the first pixel.
    let tracker = match &params.feedback {
        FeedbackParams::Tracker(t) => {
            Some(Tracker::<f32>::new(t, &model, dip, start, cfg.ts as f32)?)
        }
        _ => None,
    };
    let (vb0, offset) = match kind {
        ControllerKind::Esc => (model.dip_minimum(dip, start)?, None),
        ControllerKind::Stc if tracker.is_some() => {
            let t = tracker
                .as_ref()
                .map_or(0.0, |t| t.operating_offset() as f64);
            (start.get(dip) as f64 + t, Some(t))
        }
        ControllerKind::Stc => {
            let stc = Stc::<f32>::new(&cfg.params.dip(dip).stc, &model, dip, start, cfg.ts as f32)?;
            (stc.operating_point() as f64, Some(stc.offset() as f64))
        }
    };
    let spec = ScanSpec {
        raster: cfg.raster(),
        interpolation: cfg.interpolation,
        feedforward_after_lines: cfg
            .feedforward
            .then_some(cfg.params.feedforward_after_lines),
        seed: cfg.seed + if dip == Dip::Positive { 1 } else { 0 },
        trace: cfg.trace,
        kick: None,
        model: Some((model.params().to_owned(), start)),
    };
    let scan = match cfg.numeric {
        Numeric::F32 => {
            scan_dip::<f32>(&params, &cfg.plant, &dips, &reference, vb0, &spec, progress)?
        }
        Numeric::Fixed => {
            scan_dip::<sqdm_core::Fx>(&params, &cfg.plant, &dips, &reference, vb0, &spec, progress)?
        }
    };
    let (w, h) = cfg.sample.v_neg.shape();
    let (xr, yr) = (cfg.sample.v_neg.x_real_m(), cfg.sample.v_neg.y_real_m());
    let reference =
        Map2::new(w, h, reference, xr, yr).map_err(|e| SimError::Invalid(e.to_string()))?;
    let shift = offset.unwrap_or(0.0);
    let (map, backward) = if tracker.is_some() {
        // The tracker holds Vb − V∓ at its operating offset: the image of
        // the dip parameter is Vb − offset, averaged over both passes (their
        // lags cancel to first order), and the reported dip position is the
        // model's spectrum minimum next to it.
        // Newton warm-started from the previous pixel's offset (two
        // iterations instead of six; the maps are smooth along a line).
        let offset_guess = std::cell::Cell::new(0.0);
        let to_minimum = |v: f64| {
            let mut d = start;
            match dip {
                Dip::Negative => d.v_neg = v as f32,
                Dip::Positive => d.v_pos = v as f32,
            }
            match model.dip_minimum_from(dip, d, offset_guess.get()) {
                Ok(m) => {
                    offset_guess.set(m - d.get(dip) as f64);
                    m
                }
                Err(_) => f64::NAN,
            }
        };
        // The estimate is the dip parameter already; the bias sits the
        // operating offset from it.
        let (fwd, bwd, off) = match cfg.image_source {
            ImageSource::Bias => (&scan.forward, &scan.backward, shift),
            ImageSource::Estimate => (&scan.forward_estimate, &scan.backward_estimate, 0.0),
        };
        let both = fwd
            .zip_with(bwd, |f, b| 0.5 * (f + b))
            .map_err(|e| SimError::Invalid(e.to_string()))?;
        (
            both.map_values(|v| to_minimum(v - off)),
            bwd.map_values(|v| to_minimum(v - off)),
        )
    } else {
        (
            scan.forward.map_values(|v| v - shift),
            scan.backward.map_values(|v| v - shift),
        )
    };
    let input = match dip {
        Dip::Negative => &cfg.sample.v_neg,
        Dip::Positive => &cfg.sample.v_pos,
    };
    let record = RunRecord {
        lost: scan.lost(),
        backward: Some(error_stats(&backward, &reference)),
        stc_offset_v: offset,
        longest_off_dip_samples: Some(scan.longest_off_dip),
        off_dip_fraction: Some(scan.off_dip_samples as f64 / scan.samples.max(1) as f64),
        recovered_pixels: Some(scan.recovered_pixels),
        ..RunRecord::new(cfg, dip.name(), kind, &map, &reference, input)
    };
    Ok(DipResult {
        dip,
        controller: kind,
        map,
        reference,
        scan,
        record,
    })
}

/// Φ* image from the two dip maps of one controller.
fn potential(
    cfg: &SimConfig,
    neg: &DipResult,
    pos: &DipResult,
) -> Result<PotentialResult, SimError> {
    let r = cfg.reference;
    let phi = |a: &Map2, b: &Map2| {
        a.zip_with(b, |n, p| r.phi_star(n, p))
            .map_err(|e| SimError::Invalid(e.to_string()))
    };
    let image = phi(&neg.map, &pos.map)?;
    let reference = phi(&neg.reference, &pos.reference)?;
    let input = match &cfg.sample.phi {
        Some(p) => p.clone(),
        None => phi(&cfg.sample.v_neg, &cfg.sample.v_pos)?,
    };
    let record = RunRecord {
        lost: neg.record.lost || pos.record.lost,
        ..RunRecord::new(cfg, "potential", neg.controller, &image, &reference, &input)
    };
    Ok(PotentialResult {
        controller: neg.controller,
        image,
        reference,
        record,
    })
}

/// Runs every (dip, controller) scan of `cfg` in parallel and forms the Φ*
/// images.
pub fn simulate(cfg: &SimConfig, progress: &(dyn Fn(u64) + Sync)) -> Result<SimOutcome, SimError> {
    let jobs: Vec<(Dip, ControllerKind)> = cfg
        .controllers
        .iter()
        .flat_map(|&c| cfg.dips.iter().map(move |&d| (d, c)))
        .collect();
    let dips: Vec<DipResult> = jobs
        .par_iter()
        .map(|&(d, c)| run_dip(cfg, d, c, progress))
        .collect::<Result<_, _>>()?;
    let mut potentials = Vec::new();
    for &c in &cfg.controllers {
        let find = |d: Dip| dips.iter().find(|r| r.dip == d && r.controller == c);
        if let (Some(n), Some(p)) = (find(Dip::Negative), find(Dip::Positive)) {
            potentials.push(potential(cfg, n, p)?);
        }
    }
    Ok(SimOutcome { dips, potentials })
}

/// Error image of a Φ* result.
pub fn potential_error(p: &PotentialResult) -> Map2 {
    error_map(&p.image, &p.reference)
}

/// `--params auto`: procedure step 1 done by the program. A sweep of the
/// plant at the sample's first pixel (Vb from 0.5 V below V⁻ to 0.5 V above
/// V⁺, 2 mV steps, 0.5 s per point, the plant's noise) is fitted
/// (`crate::tune`), and the controllers get the fitted spectrum, the fitted
/// dip positions and the parameters derived from them. No hand-set number.
pub fn auto_params(cfg: &SimConfig) -> Result<(ParamSet, ControllerModel), SimError> {
    use crate::tune::{fit::FitOptions, synthetic_sweep, tune, TuneOptions};
    let first = cfg.sample.dip_positions()[0];
    let range = (first.v_neg as f64 - 0.5, first.v_pos as f64 + 0.5);
    let points = ((range.1 - range.0) / 2e-3).round() as usize + 1;
    let dwell = 0.5;
    let sweep = synthetic_sweep(
        &cfg.plant.spectrum,
        first,
        range,
        points,
        dwell,
        &cfg.plant,
        cfg.seed + 100,
    )
    .map_err(|e| SimError::Invalid(format!("auto: {e}")))?;
    let opts = TuneOptions {
        fit: FitOptions {
            lag: FitOptions::lag_of(cfg.plant.pll_omega as f64, dwell),
            ..FitOptions::default()
        },
        ..TuneOptions::default()
    };
    let report = tune(&sweep, &opts, "first-pixel sweep")
        .map_err(|e| SimError::Invalid(format!("auto: {e}")))?;
    let mut params = report.derived.params;
    params.feedforward_window = cfg.params.feedforward_window;
    params.feedforward_source = cfg.params.feedforward_source;
    params.feedforward_after_lines = cfg.params.feedforward_after_lines;
    Ok((
        params,
        ControllerModel {
            spectrum: report.fit.spectrum_params(),
            first_pixel: report.fit.dip_positions(),
        },
    ))
}
