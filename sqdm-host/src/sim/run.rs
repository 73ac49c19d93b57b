//! Whole simulations: one or both dips, any of the feedback laws, the Φ*
//! images and their figures. Every dip map (or both, interleaved in one
//! frame) is one [`ScanSetup`] run by [`run_scans`], the loop a board runs.

use super::image::{dip_image, ImageBasis, ImageSource};
use super::map::{DipGrid, Interpolation};
use super::metrics::{error_map, error_stats, ErrorStats};
use super::sample::Sample;
use super::scan::{minima, run_scans, DipScan, Microscope, RunOptions, ScanSetup, TraceSpec};
use super::SimError;
use crate::io::Map2;
use crate::params::ParamSet;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use sqdm_core::{
    Dip, FeedbackParams, OperatingPoint, PlantParams, PotentialReference, Spectrum, SpectrumModel,
};
use sqdm_hal::emulation::{Drift, ScanParams};
use sqdm_hal::frontend::DEFAULT_HYSTERESIS_ANGSTROM;

/// Numeric type the loop runs on.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum Numeric {
    /// IEEE single precision.
    #[default]
    F32,
    /// The core's fixed-point type (`sqdm_core::Fx`, I24F40), as a board
    /// without FPU runs it.
    Fixed,
}

impl Numeric {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 2] = ["f32", "fixed"];
}

impl std::str::FromStr for Numeric {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f32" => Ok(Self::F32),
            "fixed" => Ok(Self::Fixed),
            _ => Err(format!("{s:?}: use f32 or fixed")),
        }
    }
}

/// How the two dip maps are scanned.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum ScanOrder {
    /// One frame per dip: all of V⁻, then all of V⁺ (the paper's
    /// procedure), each in the scan time.
    #[default]
    Sequential,
    /// One frame of both: every line forward and backward on V⁻, then on
    /// V⁺, before the slow axis steps, the loop switching dips at the
    /// line's start while the tip rests there; in twice the scan time,
    /// rests included (so each pass is shorter than a sequential one).
    Interleaved,
}

impl ScanOrder {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 2] = ["sequential", "interleaved"];
}

impl std::str::FromStr for ScanOrder {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "sequential" => Ok(Self::Sequential),
            "interleaved" => Ok(Self::Interleaved),
            _ => Err(format!("{s:?}: use sequential or interleaved")),
        }
    }
}

/// PLL time constants an interleaved scan waits after the ramp to a dip:
/// the transient of the dip switch is then down by e⁻¹⁰ (measured on the
/// emulated microscope: 0.3 s at the paper's 10 s⁻¹ PLL leave a 7 mV bump
/// in the resumed bias, 0.5 s 0.8 mV, 1 s 5 µV; sqdm-hal's
/// `an_interleaved_scan_switches_dips_at_the_line_start_and_resumes_bumplessly`).
pub const SWITCH_SETTLE_TIME_CONSTANTS: f64 = 10.0;

/// The rest at the line's start covers the ramp between the dips this
/// many times over (the dips move with the sample's potential).
pub const SWITCH_RAMP_MARGIN: f64 = 1.2;

/// Everything one simulation needs.
#[derive(Clone, Debug)]
pub struct SimConfig {
    /// The sample (dip maps).
    pub sample: Sample,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Sample period, s.
    pub ts: f64,
    /// Speed variation within a pass (sqdm-hal's scan profile, 0 … 0.9).
    pub speed_variation: f64,
    /// Dip positions between pixel centres.
    pub interpolation: Interpolation,
    /// Which dips.
    pub dips: Vec<Dip>,
    /// Which feedback laws (sqdm-core's names).
    pub laws: Vec<&'static str>,
    /// Feedforward on (engaging after `params.feedforward_after_lines`).
    pub feedforward: bool,
    /// Controller parameters.
    pub params: ParamSet,
    /// The microscope model.
    pub plant: PlantParams,
    /// Reference point of eq. (SQDM).
    pub reference: PotentialReference,
    /// Noise seed (each dip's stream: `sqdm_hal::emulation::scan_seed`).
    pub seed: u64,
    /// Numeric type of the loop.
    pub numeric: Numeric,
    /// Optional time-evolution recording.
    pub trace: Option<TraceSpec>,
    /// What the tracker images.
    pub image_source: ImageSource,
    /// The spectrum model the controllers are built on (`--params auto`:
    /// the fit of a sweep at the first pixel); `None`: the plant's own with
    /// the map's first pixel.
    pub controller_model: Option<SpectrumModel>,
    /// The sample's drift under the tip (velocity; V⁻ is scanned first,
    /// V⁺ right after it: [`Microscope::drift_start`]).
    pub drift: Drift,
    /// Both dip maps one after the other, or interleaved line by line.
    pub scan_order: ScanOrder,
    /// Lines scanned on the first line before each frame, for the
    /// feedforward to learn it (sqdm-hal's `ScanParams::lead_in_lines`),
    /// in the scan time.
    pub lead_in_lines: u16,
    /// Time per pass of the lead-in, s; `None`: [`Self::lead_in_pass_s`]'s
    /// default, a pass of a [`LEAD_IN_SCAN_TIME_S`] map.
    pub lead_in_pass_time_s: Option<f64>,
}

/// The scan time per map whose speed the lead-in takes by default: the
/// paper's 2 h, at which the loop follows every built-in sample without a
/// feedforward (none loses a dip there in `sqdm experiment headline`).
pub const LEAD_IN_SCAN_TIME_S: f64 = 7200.0;

impl SimConfig {
    /// The paper's set-up on `sample`: 2 h per dip map, Ts = 5 ms, both
    /// dips, the paper's ESC and STC with feedforward, Tab. I plant, seed 1.
    pub fn paper(sample: Sample) -> Self {
        Self {
            sample,
            scan_time_s: 7200.0,
            ts: 5e-3,
            speed_variation: 0.0,
            interpolation: Interpolation::Nearest,
            dips: vec![Dip::Negative, Dip::Positive],
            laws: vec!["esc", "stc"],
            feedforward: true,
            params: ParamSet::paper(),
            plant: PlantParams::paper(),
            reference: PotentialReference::paper(),
            seed: 1,
            numeric: Numeric::F32,
            trace: None,
            image_source: ImageSource::Bias,
            controller_model: None,
            drift: Drift::NONE,
            scan_order: ScanOrder::Sequential,
            lead_in_lines: 0,
            lead_in_pass_time_s: None,
        }
    }

    /// Pixels per line of the sample.
    pub fn pixels(&self) -> usize {
        self.sample.v_neg.width()
    }

    /// Lines of the sample.
    pub fn lines(&self) -> usize {
        self.sample.v_neg.height()
    }

    /// Lines scanned per frame: the sample's and the lead-in's.
    pub fn scanned_lines(&self) -> usize {
        self.lines() + usize::from(self.lead_in_lines)
    }

    /// Side of the sample along x, Å.
    pub fn size_angstrom(&self) -> f64 {
        self.sample.v_neg.x_real_m() * 1e10
    }

    /// Scans of each line per frame: 1, or 2 interleaved (one per dip).
    pub fn repeats(&self) -> u8 {
        match self.scan_order {
            ScanOrder::Sequential => 1,
            ScanOrder::Interleaved => 2,
        }
    }

    /// Time per pass of the frame (one direction of one line), s:
    /// sequential, a dip map's scan time over its `2·lines` passes;
    /// interleaved, twice that time less the `2·lines − 1` rests over the
    /// frame's `4·lines` passes. The lead-in is in the scan time: its
    /// lines count as the frame's, or, with a lead-in pass time of its
    /// own, its passes' time comes off the scan time first.
    pub fn pass_time_s(&self) -> f64 {
        let repeats = f64::from(self.repeats());
        let lines = self.scanned_lines() as f64;
        // Both maps' time in one frame when interleaved.
        let budget = repeats * self.scan_time_s - (2.0 * lines - 1.0) * self.dwell_s();
        let lead_in_passes = 2.0 * repeats * f64::from(self.lead_in_lines);
        match self.lead_in_pass_s() {
            0.0 => budget / (2.0 * repeats * lines),
            lead => {
                let frame_passes = 2.0 * repeats * self.lines() as f64;
                (budget - lead_in_passes * lead) / frame_passes
            }
        }
    }

    /// Time per pass of the lead-in, s, 0 for the frame's (sqdm-hal's
    /// `ScanParams::lead_in_pass_time`): as given, else a pass of a
    /// [`LEAD_IN_SCAN_TIME_S`] map of these lines, unless the frame is
    /// as slow (0 without a lead-in).
    pub fn lead_in_pass_s(&self) -> f64 {
        if self.lead_in_lines == 0 {
            return 0.0;
        }
        if let Some(t) = self.lead_in_pass_time_s {
            return t;
        }
        let slow = LEAD_IN_SCAN_TIME_S / (2.0 * self.lines() as f64);
        if self.scan_time_s >= LEAD_IN_SCAN_TIME_S {
            0.0
        } else {
            slow
        }
    }

    /// The lead-in's time per frame, s (its passes; an interleaved
    /// frame's rests between them not counted).
    pub fn lead_in_time_s(&self) -> f64 {
        let passes = 2.0 * f64::from(self.repeats()) * f64::from(self.lead_in_lines);
        match self.lead_in_pass_s() {
            0.0 => passes * self.pass_time_s(),
            lead => passes * lead,
        }
    }

    /// The PLL settling time of a dip switch, s
    /// ([`SWITCH_SETTLE_TIME_CONSTANTS`] of the microscope's PLL).
    pub fn switch_settle_s(&self) -> f64 {
        SWITCH_SETTLE_TIME_CONSTANTS / f64::from(self.plant.pll_omega)
    }

    /// The rest at the line's start before each forward pass of an
    /// interleaved scan, s: the ramp between the model's dips at the slew
    /// limit ([`SWITCH_RAMP_MARGIN`] over) and the settling; 0 when
    /// sequential.
    pub fn dwell_s(&self) -> f64 {
        if self.scan_order == ScanOrder::Sequential {
            return 0.0;
        }
        let dips = self.model().dips;
        let gap = f64::from(dips.v_pos - dips.v_neg).abs();
        SWITCH_RAMP_MARGIN * gap / f64::from(self.params.limits.slew_rate) + self.switch_settle_s()
    }

    /// Mean fast-axis speed, Å/s.
    pub fn speed(&self) -> f64 {
        self.size_angstrom() / self.pass_time_s()
    }

    /// The raster of one dip map.
    pub fn scan(&self) -> Result<ScanParams, SimError> {
        let n = |v: usize, what: &str| {
            u16::try_from(v).map_err(|_| SimError::Invalid(format!("{what} = {v}: too many")))
        };
        Ok(ScanParams {
            speed_variation: self.speed_variation as f32,
            repeats: self.repeats(),
            dwell_time: self.dwell_s() as f32,
            lead_in_lines: self.lead_in_lines,
            lead_in_pass_time: self.lead_in_pass_s() as f32,
            ..ScanParams::new(
                self.size_angstrom() as f32,
                n(self.pixels(), "pixels")?,
                n(self.lines(), "lines")?,
                self.pass_time_s() as f32,
            )
        })
    }

    /// The model the controllers are built on.
    pub fn model(&self) -> SpectrumModel {
        self.controller_model.unwrap_or(SpectrumModel {
            spectrum: self.plant.spectrum,
            dips: self
                .sample
                .dip_positions()
                .first()
                .copied()
                .unwrap_or(sqdm_core::SpectrumParams::paper_positions()),
        })
    }

    /// The scan of `dip` with law `law`.
    pub fn setup(&self, dip: Dip, law: &str) -> Result<ScanSetup, SimError> {
        let microscope = self.microscope()?;
        let scan = microscope.scan;
        let controller = self
            .params
            .controller(dip, law, self.ts as f32, scan.length, scan.pixels)
            .map_err(|e| SimError::Invalid(e.to_string()))?;
        Ok(ScanSetup {
            microscope,
            controller,
            second: None,
            model: self.model(),
            feedforward: self.feedforward,
            hysteresis: DEFAULT_HYSTERESIS_ANGSTROM,
        })
    }

    /// Checks that the feedforward's pass turn, spread over samples
    /// (`feedforward_turn_bins`, named as the user gave it, `given`, e.g.
    /// `--turn-bins-per-sample 1`), ends within
    /// a pass of the frame: a pass shorter than the turn would leave the
    /// rest of it to the next pass's first sample, all at once, which is
    /// what spreading it was to avoid.
    pub fn check_turn_budget(&self, given: &str) -> Result<(), SimError> {
        let budget = self.params.feedforward_turn_bins;
        if budget == 0 || !self.feedforward {
            return Ok(());
        }
        let bins = u16::try_from(self.pixels()).unwrap_or(u16::MAX);
        // The longest turn of the runs asked for (each law's source may be
        // its own); a law that does not resolve is left to the run's own
        // check, which names it.
        let length = self.size_angstrom() as f32;
        let Some(ff) = self
            .dips
            .iter()
            .flat_map(|&dip| self.laws.iter().map(move |&law| (dip, law)))
            .filter_map(|(dip, law)| {
                let c = self
                    .params
                    .controller(dip, law, self.ts as f32, length, bins);
                Some(c.ok()?.feedforward)
            })
            .max_by_key(|ff| ff.turn_samples())
        else {
            return Ok(());
        };
        let turn = f64::from(ff.turn_samples());
        let per_pass = (self.pass_time_s() / self.ts).round();
        if turn <= per_pass {
            return Ok(());
        }
        let predicted = ff.source == sqdm_core::FeedforwardSource::Predicted;
        let work = f64::from(ff.turn_work());
        Err(SimError::Invalid(format!(
            "{given}: the feedforward's turn ({bins} bins{}) takes {turn} samples, and \
             a pass has {per_pass}: give at least {} bins per sample, or 0 (the whole turn at once)",
            if predicted {
                ", smoothed and through the predictor"
            } else {
                ", smoothed"
            },
            (work / per_pass.max(1.0)).ceil()
        )))
    }

    /// Checks that an interleaved scan can be run: both dips, and passes
    /// left after the rests.
    pub fn check_interleaved(&self) -> Result<(), SimError> {
        if self.dips.len() != 2 {
            return Err(SimError::Invalid(
                "--scan-order interleaved scans both dips in one frame: drop --dip (or use --scan-order sequential)".into(),
            ));
        }
        let lines = self.scanned_lines() as f64;
        let rests = (2.0 * lines - 1.0) * self.dwell_s();
        // One sample per pixel and pass at least, after the rests.
        let least = self.pixels().max(2) as f64;
        let per_pass = self.pass_time_s() / self.ts;
        if per_pass.is_nan() || per_pass < least - 0.5 {
            let needed = (4.0 * lines * least * self.ts + rests) / 2.0;
            return Err(SimError::Invalid(format!(
                "--scan-order interleaved: the {} rests of {:.2} s at the line starts (the ramp \
                 between the dips at {} V/s and {:.2} s for the PLL to settle) take {:.0} s of the \
                 {:.0} s of both maps, leaving fewer samples per pass than pixels: give \
                 --scan-time ≥ {:.0}s",
                2 * self.scanned_lines() - 1,
                self.dwell_s(),
                self.params.limits.slew_rate,
                self.switch_settle_s(),
                rests,
                2.0 * self.scan_time_s,
                needed.ceil()
            )));
        }
        Ok(())
    }

    /// The interleaved scan of both dips with law `law`: V⁻ first on every
    /// line, V⁺ second.
    pub fn interleaved_setup(&self, law: &str) -> Result<ScanSetup, SimError> {
        if self.scan_order != ScanOrder::Interleaved {
            return Err(SimError::Invalid(
                "interleaved_setup of a sequential scan".into(),
            ));
        }
        let mut setup = self.setup(Dip::Negative, law)?;
        let second = self.setup(Dip::Positive, law)?;
        setup.second = Some(super::scan::SecondDip {
            controller: second.controller,
            settle_samples: (self.switch_settle_s() / self.ts).round() as u32,
        });
        Ok(setup)
    }

    /// The emulated microscope every scan of `self` runs on.
    pub fn microscope(&self) -> Result<Microscope, SimError> {
        let scan = self.scan()?;
        let map = DipGrid::new(
            scan.pixels,
            scan.lines,
            scan.pitch(),
            self.sample.dip_positions(),
        )?
        .with_interpolation(self.interpolation);
        let limits = self.params.limits;
        Ok(Microscope {
            scan,
            ts: self.ts as f32,
            map,
            plant: self.plant,
            seed: self.seed,
            window: (limits.vb_min, limits.vb_max),
            converters: None,
            drift: self.drift,
        })
    }

    /// Total samples of all runs (for progress bars).
    pub fn total_samples(&self) -> u64 {
        // The scan generator's own count (a frame of each dip, or one of
        // both with its rests); 0 for a raster it refuses.
        let frame = self
            .scan()
            .ok()
            .and_then(|s| sqdm_hal::emulation::ScanGenerator::new(s, self.ts as f32).ok())
            .map_or(0, |g| g.samples_per_frame());
        let frames = match self.scan_order {
            ScanOrder::Sequential => self.dips.len() as u64,
            ScanOrder::Interleaved => 1,
        };
        frame * frames * self.laws.len() as u64
    }
}

/// One figure of `report.json` (a dip map or a Φ* image).
#[derive(Clone, Debug, Serialize)]
pub struct RunRecord {
    /// `neg`, `pos` or `potential`.
    pub dip: String,
    /// The feedback law (`esc`, `stc`, `tracker`).
    pub controller: String,
    /// Feedforward on.
    pub feedforward: bool,
    /// Numeric type of the loop.
    pub numeric: Numeric,
    /// Sample name.
    pub sample: String,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Pixels per line.
    pub pixels_per_line: usize,
    /// Lines of the map.
    pub lines: usize,
    /// Lead-in lines scanned before the map (in the scan time).
    pub lead_in_lines: u16,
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
    #[serde(skip_serializing_if = "Option::is_none")]
    pub backward: Option<ErrorStats>,
    /// The law's parameters (dip maps only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub feedback: Option<FeedbackParams>,
    /// Where the law started and what its bias stands for (dip maps only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub operating_point: Option<OperatingPoint>,
    /// Longest run off the dip, samples (dip maps only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub longest_off_dip_samples: Option<usize>,
    /// Fraction of samples off the dip (beyond 3 dip widths; dip maps only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub off_dip_fraction: Option<f64>,
    /// Pixels touched by a dip-loss recovery (dip maps only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub recovered_pixels: Option<usize>,
    /// Samples of the lead-in spent re-acquiring a lost dip (dip maps
    /// only; the lead-in is not imaged).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub lead_in_recovering_samples: Option<u64>,
    /// The noise levels the multi-line predictor estimated by the end of
    /// the scan (dip maps with `--feedforward-source predicted` only).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub predictor_noise: Option<sqdm_core::predictor::NoiseEstimate>,
}

impl RunRecord {
    /// The figures of `image` against `reference` (and `input`) for a run
    /// of `cfg`; the dip-map-only fields are empty and `lost` is false.
    fn new(
        cfg: &SimConfig,
        dip: &str,
        law: &str,
        image: &Map2,
        reference: &Map2,
        input: &Map2,
    ) -> Self {
        let stats = error_stats(image, reference);
        Self {
            dip: dip.to_string(),
            controller: law.to_string(),
            feedforward: cfg.feedforward,
            numeric: cfg.numeric,
            sample: cfg.sample.name.clone(),
            scan_time_s: cfg.scan_time_s,
            pixels_per_line: cfg.pixels(),
            lines: cfg.lines(),
            lead_in_lines: cfg.lead_in_lines,
            mse_v2: stats.mse_v2,
            mse_mv2: stats.mse_mv2,
            psnr_db: stats.psnr_db,
            err_min_v: stats.err_min_v,
            err_max_v: stats.err_max_v,
            err_mean_v: stats.err_mean_v,
            lost: false,
            vs_input: error_stats(image, input),
            backward: None,
            feedback: None,
            operating_point: None,
            longest_off_dip_samples: None,
            off_dip_fraction: None,
            recovered_pixels: None,
            lead_in_recovering_samples: None,
            predictor_noise: None,
        }
    }
}

/// A finished dip-map run.
#[derive(Clone, Debug)]
pub struct DipResult {
    /// Which dip.
    pub dip: Dip,
    /// The law's name.
    pub law: &'static str,
    /// The map as imaged (operating offset removed), V.
    pub map: Map2,
    /// The spectrum minima at every pixel, V.
    pub reference: Map2,
    /// The raw scan.
    pub scan: DipScan,
    /// What the image was made from.
    pub basis: ImageBasis,
    /// The record for the report.
    pub record: RunRecord,
}

/// A finished Φ* image.
#[derive(Clone, Debug)]
pub struct PotentialResult {
    /// The law's name.
    pub law: &'static str,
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
    /// Pixels a dip-loss recovery touched, over every dip map.
    pub fn recovered_pixels(&self) -> usize {
        self.dips
            .iter()
            .map(|d| d.record.recovered_pixels.unwrap_or(0))
            .sum()
    }

    /// Samples of the lead-ins spent re-acquiring a lost dip, over every
    /// dip map.
    pub fn lead_in_recovering_samples(&self) -> u64 {
        self.dips
            .iter()
            .map(|d| d.record.lead_in_recovering_samples.unwrap_or(0))
            .sum()
    }

    /// All records, dip maps first.
    pub fn records(&self) -> Vec<RunRecord> {
        self.dips
            .iter()
            .map(|d| d.record.clone())
            .chain(self.potentials.iter().map(|p| p.record.clone()))
            .collect()
    }
}

/// The spectrum minima of `dip` at every pixel of `cfg`'s sample on the
/// plant's (true) spectrum, as a map: of the sample as the scan of `dip`
/// sees it (with drift: moved by the drift at each line's middle, the V⁺
/// scan after the V⁻ one, [`Microscope::seen_dips`]).
pub fn truth(cfg: &SimConfig, dip: Dip) -> Result<Map2, SimError> {
    let dips = if cfg.drift.is_still() {
        cfg.sample.dip_positions()
    } else {
        cfg.microscope()?.seen_dips(dip)?
    };
    truth_of(cfg, dip, &dips)
}

/// [`truth`] of `dip` on the sample as a scan whose drift clock starts at
/// `t0` s sees it at the times of the first dip's passes: `t0 = 0` is the
/// V⁻ scan's frame, the one a registered Φ* is in (and an interleaved
/// scan's V⁻ passes).
pub fn truth_from(cfg: &SimConfig, dip: Dip, t0: f64) -> Result<Map2, SimError> {
    let dips = if cfg.drift.is_still() {
        cfg.sample.dip_positions()
    } else {
        cfg.microscope()?.seen_dips_from(t0, 0)?
    };
    truth_of(cfg, dip, &dips)
}

/// The spectrum minima of `dip` over `dips` (row-major) as a map of the
/// sample's shape.
fn truth_of(cfg: &SimConfig, dip: Dip, dips: &[sqdm_core::DipPositions]) -> Result<Map2, SimError> {
    let spectrum = Spectrum::new(cfg.plant.spectrum)?;
    let reference = minima(&spectrum, dip, dips)?;
    let (w, h) = cfg.sample.v_neg.shape();
    Map2::new(
        w,
        h,
        reference,
        cfg.sample.v_neg.x_real_m(),
        cfg.sample.v_neg.y_real_m(),
    )
    .map_err(|e| SimError::Invalid(e.to_string()))
}

/// Scans one dip map with one law.
pub fn run_dip(
    cfg: &SimConfig,
    dip: Dip,
    law: &'static str,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DipResult, SimError> {
    let setup = cfg.setup(dip, law)?;
    let mut results = run_setup(cfg, &setup, law, progress)?;
    results
        .pop()
        .ok_or_else(|| SimError::Invalid("no scan".into()))
}

/// Scans both dip maps with one law in one interleaved frame (V⁻, V⁺).
pub fn run_interleaved(
    cfg: &SimConfig,
    law: &'static str,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<DipResult>, SimError> {
    let setup = cfg.interleaved_setup(law)?;
    run_setup(cfg, &setup, law, progress)
}

/// Runs the scan `setup` describes (one dip, or both interleaved) and
/// images every dip it scanned.
fn run_setup(
    cfg: &SimConfig,
    setup: &ScanSetup,
    law: &'static str,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<DipResult>, SimError> {
    // The truth (the plant's spectrum) judges the images; the controllers
    // only know the model they were given.
    let controllers = setup.controllers();
    let references = controllers
        .iter()
        .map(|c| truth(cfg, c.dip))
        .collect::<Result<Vec<_>, _>>()?;
    let data: Vec<&[f64]> = references.iter().map(|r| r.data()).collect();
    let opts = RunOptions {
        trace: cfg.trace,
        kick: None,
        estimate: cfg.image_source == ImageSource::Estimate,
    };
    let scans = match cfg.numeric {
        Numeric::F32 => run_scans::<f32>(setup, &data, &opts, false, progress)?,
        Numeric::Fixed => run_scans::<sqdm_core::Fx>(setup, &data, &opts, false, progress)?,
    };
    controllers
        .into_iter()
        .zip(scans)
        .zip(references)
        .map(|((controller, scan), reference)| {
            dip_result(cfg, law, &controller, setup.model, scan, reference)
        })
        .collect()
}

/// The image and figures of one dip's scan.
fn dip_result(
    cfg: &SimConfig,
    law: &'static str,
    controller: &sqdm_core::ControllerParams,
    model: SpectrumModel,
    scan: DipScan,
    reference: Map2,
) -> Result<DipResult, SimError> {
    let dip = controller.dip;
    let basis = ImageBasis {
        dip,
        feedback: controller.feedback,
        operating_point: scan.operating_point,
        model,
    };
    let (map, backward) = dip_image(&scan.maps, scan.estimate.as_ref(), &basis, cfg.image_source)?;
    let input = match dip {
        Dip::Negative => &cfg.sample.v_neg,
        Dip::Positive => &cfg.sample.v_pos,
    };
    let record = RunRecord {
        lost: scan.lost(),
        backward: Some(error_stats(&backward, &reference)),
        feedback: Some(controller.feedback),
        operating_point: Some(scan.operating_point),
        longest_off_dip_samples: Some(scan.longest_off_dip),
        off_dip_fraction: Some(scan.off_dip_samples as f64 / scan.samples.max(1) as f64),
        recovered_pixels: Some(scan.recovered_pixels),
        lead_in_recovering_samples: Some(scan.lead_in_recovering_samples),
        predictor_noise: scan.predictor_noise,
        ..RunRecord::new(cfg, dip.name(), law, &map, &reference, input)
    };
    Ok(DipResult {
        dip,
        law,
        map,
        reference,
        scan,
        basis,
        record,
    })
}

/// Φ* image from the two dip maps of one law.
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
    // The truth of the pixel-by-pixel combination: both dips of the sample
    // where the V⁻ scan saw it (with drift the V⁺ map is of a sample moved
    // on by v·T_map, and the image shows the misregistration).
    let reference = if cfg.drift.is_still() {
        phi(&neg.reference, &pos.reference)?
    } else {
        phi(&neg.reference, &truth_from(cfg, Dip::Positive, 0.0)?)?
    };
    let input = match &cfg.sample.phi {
        Some(p) => p.clone(),
        None => phi(&cfg.sample.v_neg, &cfg.sample.v_pos)?,
    };
    let record = RunRecord {
        lost: neg.record.lost || pos.record.lost,
        ..RunRecord::new(cfg, "potential", neg.law, &image, &reference, &input)
    };
    Ok(PotentialResult {
        law: neg.law,
        image,
        reference,
        record,
    })
}

/// Runs every (dip, law) scan of `cfg` in parallel and forms the Φ*
/// images.
pub fn simulate(cfg: &SimConfig, progress: &(dyn Fn(u64) + Sync)) -> Result<SimOutcome, SimError> {
    // Every run's set-up is checked before any runs.
    let dips: Vec<DipResult> = match cfg.scan_order {
        ScanOrder::Sequential => {
            let jobs: Vec<(Dip, &'static str)> = cfg
                .laws
                .iter()
                .flat_map(|&l| cfg.dips.iter().map(move |&d| (d, l)))
                .collect();
            for &(d, l) in &jobs {
                cfg.setup(d, l)?.validate()?;
            }
            jobs.par_iter()
                .map(|&(d, l)| run_dip(cfg, d, l, progress))
                .collect::<Result<_, _>>()?
        }
        ScanOrder::Interleaved => {
            cfg.check_interleaved()?;
            for &l in &cfg.laws {
                cfg.interleaved_setup(l)?.validate()?;
            }
            let runs: Vec<Vec<DipResult>> = cfg
                .laws
                .par_iter()
                .map(|&l| run_interleaved(cfg, l, progress))
                .collect::<Result<_, _>>()?;
            runs.into_iter().flatten().collect()
        }
    };
    let mut potentials = Vec::new();
    for &l in &cfg.laws {
        let find = |d: Dip| dips.iter().find(|r| r.dip == d && r.law == l);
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
