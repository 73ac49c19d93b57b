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

    /// The sequential protocol's drift clock at the first sample of the
    /// scan of `dip`, s: V⁻ is scanned first, from 0; V⁺ right after it,
    /// from the V⁻ frame's duration (its samples × Ts: the V⁺ scan starts
    /// where the V⁻ scan's time ended).
    pub fn drift_start(&self, dip: Dip) -> Result<f64, SimError> {
        Ok(match dip {
            Dip::Negative => 0.0,
            Dip::Positive => self.samples()? as f64 * f64::from(self.ts),
        })
    }

    /// The dips of the map as the scan of `dip` sees them at each pixel
    /// (row-major): with drift, the map at the pixel centre moved back by
    /// the drift at the middle of the pixel's line (the mean time of its
    /// forward and backward samples); without, the map itself.
    pub fn seen_dips(&self, dip: Dip) -> Result<Vec<sqdm_core::DipPositions>, SimError> {
        self.seen_dips_from(self.drift_start(dip)?)
    }

    /// [`Self::seen_dips`] with the drift's clock at `t0` s at the scan's
    /// first sample.
    pub fn seen_dips_from(&self, t0: f64) -> Result<Vec<sqdm_core::DipPositions>, SimError> {
        if self.drift.is_still() {
            return Ok(self.map.dips().to_vec());
        }
        let g = self.generator()?;
        let pass_s = f64::from(g.samples_per_pass()) * f64::from(self.ts);
        let drift = self.drift.starting_at(t0);
        let pitch = self.scan.pitch();
        let mut point = g.point();
        let mut out = Vec::with_capacity(self.map.dips().len());
        for py in 0..self.scan.lines {
            // Forward pass 2·py, backward 2·py + 1: their samples over a
            // position average to the line's middle, (2·py + 1)·T_pass.
            let t = (2.0 * f64::from(py) + 1.0) * pass_s;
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

/// Everything one dip-map scan is made of: the microscope and the loop.
#[derive(Clone, Debug)]
pub struct ScanSetup {
    /// The emulated microscope.
    pub microscope: Microscope,
    /// The controller (its dip is the dip scanned).
    pub controller: ControllerParams,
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

    /// The loop at bias `vb0`, running, the feedforward as configured.
    pub fn sample_loop<T: Real, const N: usize>(
        &self,
        vb0: f32,
    ) -> Result<SampleLoop<T, N>, SimError> {
        let controller =
            sqdm_core::TwoDof::new(&self.controller, &self.model.build()?, self.model.dips, N)?;
        let mut l = SampleLoop::new(controller, vb0, self.loop_config()?)
            .map_err(|e| SimError::Invalid(e.to_string()))?;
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

/// A pass began: close the last one and start recording the new one (out
/// of line: once per pass).
#[cold]
#[inline(never)]
fn begin_pass(
    vb_rec: &mut Recording,
    est_rec: &mut Option<Recording>,
    passes: u32,
    direction: sqdm_core::Direction,
    layout: &sqdm_core::FeedforwardParams,
) {
    let pass = passes.saturating_sub(1);
    vb_rec.begin(pass, direction, layout);
    if let Some(e) = est_rec {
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
    let m = &setup.microscope;
    let (w, h) = (usize::from(m.map.width()), usize::from(m.map.height()));
    if reference.len() != w * h || usize::from(m.scan.pixels) != w || usize::from(m.scan.lines) != h
    {
        return Err(SimError::Invalid(format!(
            "scan of {}×{} px over a {w}×{h} map with {} references",
            m.scan.pixels,
            m.scan.lines,
            reference.len()
        )));
    }
    let op = setup.operating_point()?;
    let vb0 = op.bias;
    let mut fe = setup.front_end(vb0)?;
    let mut sl = setup.sample_loop::<T, FF_CAPACITY>(vb0)?;
    let layout = setup.controller.feedforward;
    let spp = fe.scan().samples_per_pass() as usize;
    let samples = fe.scan().samples_per_frame();
    let x_m = f64::from(m.scan.length) * 1e-10;
    let y_m = x_m * h as f64 / w as f64;
    let mut vb_rec = Recording::new(PassMaps::new(w, h, x_m, y_m)?);
    let mut est_rec = if opts.estimate {
        Some(Recording::new(PassMaps::new(w, h, x_m, y_m)?))
    } else {
        None
    };

    let width = m.plant.spectrum.width(setup.dip()) as f64;
    let off_limit = LOST_WIDTHS * width;
    let mut recovered = vec![false; w * h];
    let (mut recovering_samples, mut off_dip, mut run, mut longest) = (0u64, 0u64, 0usize, 0usize);
    let mut trace = Vec::new();
    let mut all_vb = Vec::with_capacity(if keep_vb { samples as usize } else { 0 });
    let kick_at = opts
        .kick
        .map(|(t, dv)| ((t / f64::from(m.ts)).round() as u64, dv));
    let line = 2 * spp as u64;
    let mut until_progress = line;
    // The optional recordings, tested once per sample in the loop below
    // (a kick, a trace, every Vb, the estimate maps): a plain scan has none.
    let extras = kick_at.is_some() || opts.trace.is_some() || keep_vb || est_rec.is_some();
    // Samples to the next trace point (`n % every == 0`), counted down in
    // the trace branch: a `%` of the sample index there is turned into a
    // counter that runs every sample, traced or not.
    let mut trace_in = 0usize;
    let mut last_pixel = fe.pixel();
    let mut pixel = usize::from(last_pixel.1) * w + usize::from(last_pixel.0);
    let mut reference_here = reference.get(pixel).copied().unwrap_or(f64::NAN);
    for n in 0..samples {
        if extras {
            if let Some((at, dv)) = kick_at {
                if n == at {
                    sl.set_bias((f64::from(sl.vb()) + dv) as f32);
                }
            }
        }
        let r = sl.tick(&mut fe, &mut NoDeadline);
        if r.events.has(Events::PASS_START) {
            let direction = sl
                .detector()
                .direction()
                .unwrap_or(sqdm_core::Direction::Forward);
            // (The report's fields, not a reference to it: that would keep
            // the whole report in memory every sample.)
            begin_pass(&mut vb_rec, &mut est_rec, r.passes, direction, &layout);
        }
        let recorded = r.events.has(Events::STEPPED) && !r.status.has(Status::HOLDING);
        if recorded {
            vb_rec.recorder.record(r.x, r.y, r.vb);
        }
        // The pixel and its reference change every few samples only.
        let here = fe.pixel();
        if here != last_pixel {
            last_pixel = here;
            pixel = usize::from(here.1) * w + usize::from(here.0);
            reference_here = reference.get(pixel).copied().unwrap_or(f64::NAN);
        }
        let vb = f64::from(r.vb);
        if r.status.has(Status::RECOVERING) {
            recovering_samples += 1;
            if let Some(slot) = recovered.get_mut(pixel) {
                *slot = true;
            }
        }
        if (vb - reference_here).abs() > off_limit {
            off_dip += 1;
            run += 1;
            longest = longest.max(run);
        } else {
            run = 0;
        }
        if extras {
            if let Some(e) = &mut est_rec {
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
            until_progress = line;
            progress(line);
        }
    }
    // No turn follows the last pass: close it, as the board does at the
    // end of a frame.
    vb_rec.finish();
    if let Some(e) = &mut est_rec {
        e.finish();
    }
    Ok(DipScan {
        maps: vb_rec.maps,
        estimate: est_rec.map(|e| e.maps),
        operating_point: op,
        recovered_pixels: recovered.iter().filter(|&&r| r).count(),
        recovering_samples,
        trace,
        longest_off_dip: longest,
        samples_per_pass: spp,
        off_dip_samples: off_dip,
        samples,
        vb: all_vb,
    })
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
