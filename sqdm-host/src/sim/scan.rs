//! The scan of one dip map, run exactly as a board runs it: sqdm-hal's
//! [`SampleLoop`] on the emulated microscope ([`PlantFrontEnd`]: sqdm-core's
//! plant under sqdm-hal's [`ScanGenerator`] over a [`DipGrid`]), the dip
//! maps recorded per pass by the board's own line recorder
//! ([`PassRecorder`]: pixel means of Vb binned by the measured x, passes
//! from the loop's line detector).
//!
//! [`ScanSetup`] is the one description of such a scan. The simulator runs
//! it here; the emulated board builds its scanning front end and loop from
//! it; `sqdm pil` drives the firmware with its front end and compares with
//! [`run_scan`]. So the three give the same per-pass maps to the bit for
//! the same map, seed and settings.
//!
//! # What is fixed, and stated
//!
//! * The front end is ideal by default (no converter quantisation:
//!   [`Microscope::converters`] `None`); with the intended board's
//!   converters every reading and write goes through their codes.
//! * The noise stream of a scan of dip `d` is
//!   [`scan_seed`]`(seed, d)`, starting at the scan's first sample.
//! * The loop starts at the law's operating point on the model at the first
//!   pixel ([`ControllerParams::operating_point`], procedure step 2), Running,
//!   with the feedforward switched on or off before the first sample; a
//!   switched-on feedforward engages after
//!   `feedforward.engage_after_passes` passes.

use serde::Serialize;
use sqdm_core::{ControllerParams, Dip, OperatingPoint, PlantParams, Real, SpectrumModel, Status};
use sqdm_hal::drivers::ad5791::Ad5791Config;
use sqdm_hal::emulation::{scan_seed, Converters, Drift, PlantFrontEnd, ScanGenerator, ScanParams};
use sqdm_hal::frontend::{BiasRange, LineDetector};
use sqdm_hal::recorder::{PassImage, PassRecorder};
use sqdm_hal::sample_loop::{Events, LoopConfig, NoDeadline, SampleLoop};

use super::map::DipGrid;
use super::SimError;
use crate::io::Map2;

/// Feedforward buffer capacity of the simulator (bins ≤ this).
pub const FF_CAPACITY: usize = 1024;

/// The emulated microscope of a scan: the raster, the sample, the plant,
/// the noise seed and the front end (window, converters). The simulator,
/// the emulated board and `sqdm pil` build their front ends from it.
#[derive(Clone, Debug)]
pub struct Microscope {
    /// The raster (line length, pixels, lines, pass time, speed variation).
    pub scan: ScanParams,
    /// Sample period, s.
    pub ts: f32,
    /// The sample: dip positions per pixel.
    pub map: DipGrid,
    /// The microscope model.
    pub plant: PlantParams,
    /// Noise seed of the run (a scan of dip `d` draws `scan_seed(seed, d)`).
    pub seed: u64,
    /// The front end's safe bias window, V (a loop's clamp must lie inside).
    pub window: (f32, f32),
    /// Converter model (`None`: an ideal front end).
    pub converters: Option<Converters>,
    /// The sample's drift under the tip (its velocity; the clock's start
    /// is each scan's, see [`Self::drift_start`]). [`Drift::NONE`]: none.
    pub drift: Drift,
}

impl Microscope {
    /// Checks that the raster can be scanned (before any work): at least
    /// one sample per pixel and pass.
    pub fn validate(&self) -> Result<(), SimError> {
        let spp = f64::from(self.scan.pass_time) / f64::from(self.ts);
        // NaN (a non-finite pass time) fails too.
        let enough = spp.round() >= f64::from(self.scan.pixels);
        if !enough {
            return Err(SimError::Invalid(format!(
                "a pass of {:.3} s at Ts = {} s has {:.0} samples for {} pixels: scan slower or sample faster",
                self.scan.pass_time,
                self.ts,
                spp.round(),
                self.scan.pixels
            )));
        }
        Ok(())
    }

    /// The safe bias window on the intended board's DAC.
    pub fn bias_window(&self) -> Result<BiasRange, SimError> {
        let dac = Ad5791Config::board().map_err(|e| SimError::Invalid(format!("DAC: {e:?}")))?;
        BiasRange::new(self.window.0, self.window.1, dac.scale()).map_err(|e| {
            SimError::Invalid(format!(
                "bias window [{}, {}] V: {e:?}",
                self.window.0, self.window.1
            ))
        })
    }

    /// The raster as the front end runs it.
    pub fn generator(&self) -> Result<ScanGenerator, SimError> {
        self.validate()?;
        Ok(ScanGenerator::new(self.scan, self.ts)?)
    }

    /// The microscope at the scan's first sample, the DAC at `vb0` and the
    /// PLL settled there, drawing the noise stream of `dip`; a drifting
    /// sample has drifted for [`Self::drift_start`] of `dip` by then.
    pub fn front_end(&self, dip: Dip, vb0: f32) -> Result<PlantFrontEnd<DipGrid>, SimError> {
        self.front_end_at(dip, vb0, self.drift_start(dip)?)
    }

    /// [`Self::front_end`] with the drift's clock at `t0` s at the first
    /// sample (the emulated board: its own clock since it started).
    pub fn front_end_at(
        &self,
        dip: Dip,
        vb0: f32,
        t0: f64,
    ) -> Result<PlantFrontEnd<DipGrid>, SimError> {
        let fe = PlantFrontEnd::drifting(
            &self.plant,
            scan_seed(self.seed, dip),
            vb0,
            self.generator()?,
            self.map.clone(),
            self.bias_window()?,
            self.drift.starting_at(t0),
        )?;
        match self.converters {
            None => Ok(fe),
            Some(c) => fe
                .with_converters(c)
                .map_err(|e| SimError::Invalid(format!("converters: {e:?}"))),
        }
    }

    /// Whether the raster scans each line twice, once per dip (an
    /// interleaved scan: V⁻ first on every line, then V⁺).
    pub fn interleaved(&self) -> bool {
        self.scan.repeats > 1
    }

    /// Which of a line's scans is of `dip`: 0, or 1 for V⁺ in an
    /// interleaved scan.
    fn repeat_of(&self, dip: Dip) -> u32 {
        u32::from(self.interleaved() && dip == Dip::Positive)
    }

    /// The drift clock at the first sample of the scan of `dip`, s. In
    /// the sequential protocol V⁻ is scanned first, from 0; V⁺ right
    /// after it, from the V⁻ frame's duration (its samples × Ts: the V⁺
    /// scan starts where the V⁻ scan's time ended). An interleaved scan is
    /// one frame: 0 for both.
    pub fn drift_start(&self, dip: Dip) -> Result<f64, SimError> {
        Ok(match dip {
            Dip::Positive if !self.interleaved() => self.samples()? as f64 * f64::from(self.ts),
            Dip::Negative | Dip::Positive => 0.0,
        })
    }

    /// The dips of the map as the scan of `dip` sees them at each pixel
    /// (row-major): with drift, the map at the pixel centre moved back by
    /// the drift at the middle of the pixel's line (the mean time of its
    /// forward and backward samples); without, the map itself.
    pub fn seen_dips(&self, dip: Dip) -> Result<Vec<sqdm_core::DipPositions>, SimError> {
        self.seen_dips_from(self.drift_start(dip)?, self.repeat_of(dip))
    }

    /// [`Self::seen_dips`] with the drift's clock at `t0` s at the scan's
    /// first sample, at the times of the `repeat`-th scan of each line
    /// (0: the first; 1: V⁺ in an interleaved scan).
    pub fn seen_dips_from(
        &self,
        t0: f64,
        repeat: u32,
    ) -> Result<Vec<sqdm_core::DipPositions>, SimError> {
        if self.drift.is_still() {
            return Ok(self.map.dips().to_vec());
        }
        let g = self.generator()?;
        let spp = u64::from(g.samples_per_pass());
        let drift = self.drift.starting_at(t0);
        let pitch = self.scan.pitch();
        let mut point = g.point();
        let mut out = Vec::with_capacity(self.map.dips().len());
        for py in 0..self.scan.lines {
            // The forward and backward pass of this scan of the line: their
            // samples over a position average to the end of the forward
            // pass (the time between them).
            let forward = self.scan.lead_in_passes()
                + 2 * (u32::from(py) * u32::from(self.scan.repeats) + repeat);
            let t = (g.first_position_sample(forward) + spp) as f64 * f64::from(self.ts);
            for px in 0..self.scan.pixels {
                point.px = px;
                point.py = py;
                point.x = (f32::from(px) + 0.5) * pitch;
                point.y = (f32::from(py) + 0.5) * pitch;
                out.push(drift.dips_at(&self.map, &point, t, &self.scan));
            }
        }
        Ok(out)
    }

    /// Samples of the whole frame.
    pub fn samples(&self) -> Result<u64, SimError> {
        Ok(self.generator()?.samples_per_frame())
    }
}

/// The second dip of an interleaved scan (V⁺, after V⁻ on every line).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SecondDip {
    /// Its controller.
    pub controller: ControllerParams,
    /// Samples the loop holds the bias after the ramp to a dip, for the
    /// PLL to settle ([`SampleLoop::interleaved`]).
    pub settle_samples: u32,
}

/// Everything one dip-map scan is made of: the microscope and the loop.
#[derive(Clone, Debug)]
pub struct ScanSetup {
    /// The emulated microscope.
    pub microscope: Microscope,
    /// The controller (its dip is the dip scanned; the first of an
    /// interleaved scan).
    pub controller: ControllerParams,
    /// The second dip of an interleaved scan (the microscope repeats each
    /// line), or `None`.
    pub second: Option<SecondDip>,
    /// The spectrum model the controller is built on.
    pub model: SpectrumModel,
    /// Feedforward switched on before the first sample.
    pub feedforward: bool,
    /// Line detector hysteresis, Å.
    pub hysteresis: f32,
}

impl ScanSetup {
    /// The tip held over one spot with the dips at `dips` for `seconds`
    /// (a one-pixel "scan" of one line): for runs at a fixed position
    /// through the very same loop, e.g. the dip-shape experiments and the
    /// demo. Ideal front end, ±10 V window, no feedforward.
    pub fn parked(
        plant: PlantParams,
        dips: sqdm_core::DipPositions,
        controller: ControllerParams,
        seed: u64,
        seconds: f32,
    ) -> Result<Self, SimError> {
        Ok(Self {
            microscope: Microscope {
                scan: ScanParams::new(controller.feedforward.x_end, 1, 1, seconds),
                ts: controller.ts,
                map: DipGrid::new(1, 1, controller.feedforward.x_end, vec![dips])?,
                plant,
                seed,
                window: (-10.0, 10.0),
                converters: None,
                drift: Drift::NONE,
            },
            controller,
            second: None,
            model: SpectrumModel {
                spectrum: plant.spectrum,
                dips,
            },
            feedforward: false,
            hysteresis: sqdm_hal::frontend::DEFAULT_HYSTERESIS_ANGSTROM,
        })
    }

    /// The dip scanned.
    pub fn dip(&self) -> Dip {
        self.controller.dip
    }

    /// Checks the raster (see [`Microscope::validate`]).
    pub fn validate(&self) -> Result<(), SimError> {
        self.microscope.validate()
    }

    /// Where the loop starts: the law's operating point on the model at its
    /// first pixel.
    pub fn operating_point(&self) -> Result<OperatingPoint, SimError> {
        Ok(self
            .controller
            .operating_point(&self.model.build()?, self.model.dips)?)
    }

    /// The board's parameters for this scan: its controller(s) and model,
    /// as the emulated board and the firmware under `sqdm pil` get them.
    pub fn board_params(&self) -> sqdm_hal::protocol::BoardParams {
        sqdm_hal::protocol::BoardParams {
            controller: self.controller,
            model: self.model,
            interleave: self.second.map(|s| sqdm_hal::protocol::Interleave {
                controller: s.controller,
                model: self.model,
                settle_s: s.settle_samples as f32 * self.controller.ts,
            }),
        }
    }

    /// The controllers of the scan, the first dip's first.
    pub fn controllers(&self) -> Vec<ControllerParams> {
        core::iter::once(self.controller)
            .chain(self.second.map(|s| s.controller))
            .collect()
    }

    /// The microscope of the scanned dip at its first sample, the DAC at
    /// `vb0`.
    pub fn front_end(&self, vb0: f32) -> Result<PlantFrontEnd<DipGrid>, SimError> {
        self.microscope.front_end(self.dip(), vb0)
    }

    /// The loop settings: the window and a fresh line detector.
    pub fn loop_config(&self) -> Result<LoopConfig, SimError> {
        let detector = LineDetector::new(self.hysteresis)
            .map_err(|e| SimError::Invalid(format!("line detector hysteresis: {e:?}")))?;
        Ok(LoopConfig::new(self.microscope.bias_window()?, detector))
    }

    /// The loop at bias `vb0`, running, the feedforward as configured; an
    /// interleaved scan's second dip parked at its operating point.
    pub fn sample_loop<T: Real, const N: usize>(
        &self,
        vb0: f32,
    ) -> Result<SampleLoop<T, N>, SimError> {
        let model = self.model.build()?;
        let build = |c: &ControllerParams| sqdm_core::TwoDof::new(c, &model, self.model.dips, N);
        let controller = build(&self.controller)?;
        let l = match &self.second {
            None => SampleLoop::new(controller, vb0, self.loop_config()?),
            Some(second) => SampleLoop::interleaved(
                controller,
                build(&second.controller)?,
                vb0,
                second
                    .controller
                    .operating_point(&model, self.model.dips)?
                    .bias,
                second.settle_samples,
                self.loop_config()?,
            ),
        };
        let mut l = l.map_err(|e| SimError::Invalid(e.to_string()))?;
        l.set_feedforward(self.feedforward);
        l.resume();
        Ok(l)
    }
}

/// Forward and backward dip maps, one row per line, from the passes a
/// loop recorded (the value of a pixel no sample reached is NaN).
#[derive(Clone, Debug, PartialEq)]
pub struct PassMaps {
    /// Forward passes, V.
    pub forward: Map2,
    /// Backward passes, V.
    pub backward: Map2,
}

impl PassMaps {
    /// Empty (all NaN) maps of `width × height` pixels over the given size.
    pub fn new(
        width: usize,
        height: usize,
        x_real_m: f64,
        y_real_m: f64,
    ) -> Result<Self, SimError> {
        let empty = || {
            Map2::filled(width, height, f64::NAN, x_real_m, y_real_m)
                .map_err(|e| SimError::Invalid(e.to_string()))
        };
        Ok(Self {
            forward: empty()?,
            backward: empty()?,
        })
    }

    /// Puts one pass (`values` left to right) into line `pass / 2` of the
    /// map of its direction; passes beyond the maps are ignored.
    pub fn put(&mut self, pass: u32, direction: sqdm_core::Direction, values: &[f32]) {
        let map = match direction {
            sqdm_core::Direction::Forward => &mut self.forward,
            sqdm_core::Direction::Backward => &mut self.backward,
        };
        let (w, h) = map.shape();
        let line = (pass / 2) as usize;
        if line >= h {
            return;
        }
        let row = &mut map.data_mut()[line * w..(line + 1) * w];
        for (d, v) in row.iter_mut().zip(values) {
            *d = f64::from(*v);
        }
    }
}

/// A recorded sample of the time evolution (decimated).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct TracePoint {
    /// Time since the start of the scan, s.
    pub t: f64,
    /// Bias for the image, V.
    pub vb: f32,
    /// The reference (spectrum minimum at the current position), V.
    pub reference: f32,
}

/// What to record of the time evolution.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TraceSpec {
    /// Keep every `every`-th sample.
    pub every: usize,
    /// Stop recording after this time, s.
    pub until_s: f64,
}

/// What a run records besides the dip maps.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct RunOptions {
    /// The time evolution, if wanted.
    pub trace: Option<TraceSpec>,
    /// A bias step at a given time: (t in s, ΔV in V), for the dip-shape
    /// experiments (bias moved onto the other slope).
    pub kick: Option<(f64, f64)>,
    /// Also record the maps of the law's dip estimate.
    pub estimate: bool,
}

/// The result of one dip-map scan.
#[derive(Clone, Debug)]
pub struct DipScan {
    /// Pixel means of Vb per pass, as the board's line recorder keeps them.
    pub maps: PassMaps,
    /// The same of the law's dip estimate (if recorded).
    pub estimate: Option<PassMaps>,
    /// Where the loop started and what its bias stands for.
    pub operating_point: OperatingPoint,
    /// Pixels where the loop was re-acquiring the dip (recovery) for at
    /// least one sample, either pass.
    pub recovered_pixels: usize,
    /// Number of samples spent re-acquiring the dip.
    pub recovering_samples: u64,
    /// Of those of the lead-in (not imaged, not in the other figures).
    pub lead_in_recovering_samples: u64,
    /// The noise levels the multi-line predictor estimated by the end of
    /// the scan (feedforward source `Predicted`; `None` otherwise).
    pub predictor_noise: Option<sqdm_core::predictor::NoiseEstimate>,
    /// The time evolution, if requested.
    pub trace: Vec<TracePoint>,
    /// The longest run of consecutive samples more than [`LOST_WIDTHS`] dip
    /// widths from the reference, in samples.
    pub longest_off_dip: usize,
    /// Samples per pass (the "lost" threshold is one pass).
    pub samples_per_pass: usize,
    /// Samples more than [`LOST_WIDTHS`] dip widths from the reference.
    pub off_dip_samples: u64,
    /// Samples simulated.
    pub samples: u64,
    /// Every sample's image bias Vb (only when asked, for comparisons).
    pub vb: Vec<f32>,
}

/// A dip counts as lost when Vb is more than this many dip widths from
/// the reference for longer than one pass.
pub const LOST_WIDTHS: f64 = 3.0;

impl DipScan {
    /// The dip-lost verdict: more than one pass worth of consecutive
    /// samples beyond [`LOST_WIDTHS`] dip widths.
    pub fn lost(&self) -> bool {
        self.longest_off_dip > self.samples_per_pass
    }
}

/// Records passes into maps: the recorder of each value and the maps.
struct Recording {
    recorder: Box<PassRecorder<FF_CAPACITY>>,
    image: Box<PassImage<FF_CAPACITY>>,
    maps: PassMaps,
}

impl Recording {
    fn new(maps: PassMaps) -> Self {
        Self {
            recorder: Box::new(PassRecorder::IDLE),
            image: Box::new(PassImage::EMPTY),
            maps,
        }
    }

    fn finish(&mut self) {
        if self.recorder.finish(&mut self.image) {
            let img = &self.image;
            self.maps.put(img.pass, img.direction, img.line());
        }
    }

    fn begin(
        &mut self,
        pass: u32,
        direction: sqdm_core::Direction,
        layout: &sqdm_core::FeedforwardParams,
    ) {
        self.finish();
        self.recorder
            .begin(pass, direction, layout.x_start, layout.x_end, layout.bins);
    }
}

/// What one dip of a scan accumulates: its recordings and statistics.
struct DipTally {
    vb: Recording,
    estimate: Option<Recording>,
    reference: Vec<f64>,
    off_limit: f64,
    recovered: Vec<bool>,
    recovering_samples: u64,
    lead_in_recovering_samples: u64,
    off_dip: u64,
    run: usize,
    longest: usize,
    samples: u64,
}

impl DipTally {
    fn into_scan(
        mut self,
        operating_point: OperatingPoint,
        predictor_noise: Option<sqdm_core::predictor::NoiseEstimate>,
        samples_per_pass: usize,
        trace: Vec<TracePoint>,
        vb: Vec<f32>,
    ) -> DipScan {
        // No turn follows the last pass: close it, as the board does at
        // the end of a frame.
        self.vb.finish();
        if let Some(e) = &mut self.estimate {
            e.finish();
        }
        DipScan {
            maps: self.vb.maps,
            estimate: self.estimate.map(|e| e.maps),
            operating_point,
            recovered_pixels: self.recovered.iter().filter(|&&r| r).count(),
            recovering_samples: self.recovering_samples,
            lead_in_recovering_samples: self.lead_in_recovering_samples,
            predictor_noise,
            trace,
            longest_off_dip: self.longest,
            samples_per_pass,
            off_dip_samples: self.off_dip,
            samples: self.samples,
            vb,
        }
    }
}

/// A pass began: close the last one of its dip and start recording the
/// new one (out of line: once per pass). `pass` is the dip's own pass
/// index (`2·line` forward, `2·line + 1` backward).
#[cold]
#[inline(never)]
fn begin_pass(
    tally: &mut DipTally,
    pass: u32,
    direction: sqdm_core::Direction,
    layout: &sqdm_core::FeedforwardParams,
) {
    tally.vb.begin(pass, direction, layout);
    if let Some(e) = &mut tally.estimate {
        e.begin(pass, direction, layout);
    }
}

/// Scans one dip map of `setup` with the loop running on numeric type `T`.
///
/// `reference` holds the per-pixel reference bias (the spectrum minimum,
/// row-major) for the dip-lost verdict and the trace; `keep_vb` keeps every
/// sample's Vb (for bit comparisons).
pub fn run_scan<T: Real>(
    setup: &ScanSetup,
    reference: &[f64],
    opts: &RunOptions,
    keep_vb: bool,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DipScan, SimError> {
    if setup.second.is_some() {
        return Err(SimError::Invalid(
            "an interleaved scan gives two dip maps: run it with run_scans".into(),
        ));
    }
    let mut scans = run_scans::<T>(setup, &[reference], opts, keep_vb, progress)?;
    scans
        .pop()
        .ok_or_else(|| SimError::Invalid("no scan".into()))
}

/// Scans the dip maps of `setup` (one, or both of an interleaved scan: the
/// first dip's first) with the loop running on numeric type `T`: one frame
/// of the one loop, its passes and statistics told apart by the dip the
/// loop runs at each turn. `references` holds one per-pixel reference map
/// per dip (see [`run_scan`]); the trace and `keep_vb` follow the loop
/// through both dips.
pub fn run_scans<T: Real>(
    setup: &ScanSetup,
    references: &[&[f64]],
    opts: &RunOptions,
    keep_vb: bool,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<DipScan>, SimError> {
    let m = &setup.microscope;
    let (w, h) = (usize::from(m.map.width()), usize::from(m.map.height()));
    let controllers = setup.controllers();
    if references.len() != controllers.len()
        || references.iter().any(|r| r.len() != w * h)
        || usize::from(m.scan.pixels) != w
        || usize::from(m.scan.lines) != h
        || m.interleaved() != (controllers.len() == 2)
    {
        return Err(SimError::Invalid(format!(
            "scan of {}×{} px ({} per line) over a {w}×{h} map with {} dips and {} references",
            m.scan.pixels,
            m.scan.lines,
            m.scan.repeats,
            controllers.len(),
            references.len()
        )));
    }
    let op = setup.operating_point()?;
    let vb0 = op.bias;
    let model = setup.model.build()?;
    let operating_points = controllers
        .iter()
        .map(|c| c.operating_point(&model, setup.model.dips))
        .collect::<Result<Vec<_>, _>>()?;
    let mut fe = setup.front_end(vb0)?;
    let mut sl = setup.sample_loop::<T, FF_CAPACITY>(vb0)?;
    let layout = setup.controller.feedforward;
    let spp = fe.scan().samples_per_pass() as usize;
    let samples = fe.scan().samples_per_frame();
    let repeats = u32::from(m.scan.repeats);
    let lead_in_passes = m.scan.lead_in_passes();
    // The lead-in's passes are scanned but not imaged nor judged.
    let mut in_lead_in = lead_in_passes > 0;
    let x_m = f64::from(m.scan.length) * 1e-10;
    let y_m = x_m * h as f64 / w as f64;
    let mut tallies = Vec::with_capacity(controllers.len());
    for (c, r) in controllers.iter().zip(references) {
        let maps = || PassMaps::new(w, h, x_m, y_m).map(Recording::new);
        tallies.push(DipTally {
            vb: maps()?,
            estimate: if opts.estimate { Some(maps()?) } else { None },
            reference: r.to_vec(),
            off_limit: LOST_WIDTHS * m.plant.spectrum.width(c.dip) as f64,
            recovered: vec![false; w * h],
            recovering_samples: 0,
            lead_in_recovering_samples: 0,
            off_dip: 0,
            run: 0,
            longest: 0,
            samples: 0,
        });
    }
    let slot_of = |dip: Dip| usize::from(dip != controllers[0].dip);
    let mut slot = 0usize;

    let mut trace = Vec::new();
    let mut all_vb = Vec::with_capacity(if keep_vb { samples as usize } else { 0 });
    let kick_at = opts
        .kick
        .map(|(t, dv)| ((t / f64::from(m.ts)).round() as u64, dv));
    let chunk = 2 * spp as u64;
    let mut until_progress = chunk;
    // The optional recordings, tested once per sample in the loop below
    // (a kick, a trace, every Vb, the estimate maps): a plain scan has none.
    let extras = kick_at.is_some() || opts.trace.is_some() || keep_vb || opts.estimate;
    // Samples to the next trace point (`n % every == 0`), counted down in
    // the trace branch: a `%` of the sample index there is turned into a
    // counter that runs every sample, traced or not.
    let mut trace_in = 0usize;
    let mut last_pixel = fe.pixel();
    let mut pixel = usize::from(last_pixel.1) * w + usize::from(last_pixel.0);
    let mut reference_here = tallies[0].reference.get(pixel).copied().unwrap_or(f64::NAN);
    for n in 0..samples {
        if extras {
            if let Some((at, dv)) = kick_at {
                if n == at {
                    sl.set_bias((f64::from(sl.vb()) + dv) as f32);
                }
            }
        }
        let r = sl.tick(&mut fe, &mut NoDeadline);
        if r.events.0 & (Events::PASS_START | Events::DIP_SWITCH) != 0 {
            if r.events.has(Events::DIP_SWITCH) {
                // The dip left ends its pass at the line's start; the rest
                // that follows is no pass (nothing is recorded until the
                // next turn), as on the board.
                tallies[slot].vb.finish();
                if let Some(e) = &mut tallies[slot].estimate {
                    e.finish();
                }
            }
            // The dip the loop runs now (an interleaved scan's switch).
            slot = slot_of(sl.controller().params().dip);
            reference_here = tallies[slot]
                .reference
                .get(pixel)
                .copied()
                .unwrap_or(f64::NAN);
            if r.events.has(Events::PASS_START) {
                let direction = sl
                    .detector()
                    .direction()
                    .unwrap_or(sqdm_core::Direction::Forward);
                // The pass in the frame, and in its dip's map.
                let pass = r.passes.saturating_sub(1);
                match sqdm_hal::scan::frame_pass(pass, lead_in_passes) {
                    Some(frame) => {
                        in_lead_in = false;
                        let (_, own) = sqdm_hal::scan::split_pass(frame, repeats);
                        begin_pass(&mut tallies[slot], own, direction, &layout);
                    }
                    None => in_lead_in = true,
                }
            }
        }

        let tally = &mut tallies[slot];
        // The lead-in is not judged: only the frame's samples step the
        // tallies.
        let stepped = r.events.has(Events::STEPPED) && !in_lead_in;
        let recorded = stepped && !r.status.has(Status::HOLDING);
        if recorded {
            tally.vb.recorder.record(r.x, r.y, r.vb);
        }
        // The pixel and its reference change every few samples only.
        let here = fe.pixel();
        if here != last_pixel {
            last_pixel = here;
            pixel = usize::from(here.1) * w + usize::from(here.0);
            reference_here = tally.reference.get(pixel).copied().unwrap_or(f64::NAN);
        }
        let vb = f64::from(r.vb);
        if in_lead_in {
            tally.lead_in_recovering_samples += u64::from(r.status.has(Status::RECOVERING));
        } else if r.status.has(Status::RECOVERING) {
            tally.recovering_samples += 1;
            if let Some(p) = tally.recovered.get_mut(pixel) {
                *p = true;
            }
        }
        // A dip switch moves the bias between the dips on purpose: only
        // the samples a controller steps are judged.
        if stepped {
            tally.samples += 1;
            if (vb - reference_here).abs() > tally.off_limit {
                tally.off_dip += 1;
                tally.run += 1;
                tally.longest = tally.longest.max(tally.run);
            } else {
                tally.run = 0;
            }
        }
        if extras {
            if let Some(e) = &mut tally.estimate {
                if recorded {
                    e.recorder.record(r.x, r.y, r.estimate);
                }
            }
            if let Some(tr) = &opts.trace {
                let t = n as f64 * f64::from(m.ts);
                if t <= tr.until_s && trace_in == 0 {
                    trace.push(TracePoint {
                        t,
                        vb: r.vb,
                        reference: reference_here as f32,
                    });
                }
                trace_in = match trace_in {
                    0 => tr.every.max(1) - 1,
                    k => k - 1,
                };
            }
            if keep_vb {
                all_vb.push(r.vb);
            }
        }
        until_progress -= 1;
        if until_progress == 0 {
            until_progress = chunk;
            progress(chunk);
        }
    }
    progress(chunk - until_progress);
    let mut scans = Vec::with_capacity(tallies.len());
    for (i, (tally, op)) in tallies.into_iter().zip(operating_points).enumerate() {
        // The trace and every Vb belong to the scan of the first dip.
        let (trace, vb) = if i == 0 {
            (std::mem::take(&mut trace), std::mem::take(&mut all_vb))
        } else {
            (Vec::new(), Vec::new())
        };
        // The dip's loop: running, or parked (an interleaved scan's other
        // dip).
        let dip = controllers[i].dip;
        let noise = std::iter::once((sl.controller(), sl.state()))
            .chain(sl.parked())
            .find(|(c, _)| c.params().dip == dip)
            .and_then(|(c, s)| c.feedforward().predictor_noise(s.feedforward()));
        scans.push(tally.into_scan(op, noise, spp, trace, vb));
    }
    Ok(scans)
}

/// The per-pixel reference: the spectrum minimum next to `dip`.
pub fn minima(
    spectrum: &sqdm_core::Spectrum,
    dip: Dip,
    dips: &[sqdm_core::DipPositions],
) -> Result<Vec<f64>, SimError> {
    // Warm start from the previous pixel's offset from its dip parameter.
    let mut offset = 0.0;
    dips.iter()
        .map(|d| {
            let v = spectrum.dip_minimum_from(dip, *d, offset)?;
            offset = v - d.get(dip) as f64;
            Ok(v)
        })
        .collect()
}
