//! The scan engine: a raster scan of one dip map through plant and loop.
//!
//! Every line is scanned forward then backward (Sec. IV-C). Per sample:
//! the ADC reads the PLL ([`Plant::measure`]), the 2DOF controller steps on
//! Δf and the measured x, and the DAC holds the new bias for the period
//! with the dips of the current position ([`Plant::apply`]). The dip map is
//! the pixel mean of Vb (without dither) over each pass.

use super::SimError;
use crate::io::Map2;
use serde::Serialize;
use sqdm_core::feedforward::Direction;
use sqdm_core::{
    ControllerParams, Dip, DipPositions, Plant, PlantParams, Real, Spectrum, TwoDof, TwoDofState,
};

/// Feedforward buffer capacity of the simulator (bins ≤ this).
pub const FF_CAPACITY: usize = 1024;

/// How the dip positions vary between pixel centres.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, clap::ValueEnum, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// Piecewise constant per pixel (the paper's simulation).
    #[default]
    Nearest,
    /// Linear in x between pixel centres along the line.
    Bilinear,
}

/// The raster: geometry and timing of one dip map.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Raster {
    /// Pixels per line (the number of lines comes from the map).
    pub pixels: usize,
    /// Side of the square, Å.
    pub size_angstrom: f64,
    /// Time for one pass (half a line), s: T_scan / (2·pixels).
    pub pass_time_s: f64,
    /// Sample period, s.
    pub ts: f64,
    /// Relative speed variation within a pass: speed ∝ 1 − a·cos(2πt/T)
    /// (0 = constant speed; must be < 1).
    pub speed_variation: f64,
}

impl Raster {
    /// A raster for a whole dip map scanned in `scan_time_s`.
    pub fn new(pixels: usize, size_angstrom: f64, scan_time_s: f64, ts: f64) -> Self {
        Self {
            pixels,
            size_angstrom,
            pass_time_s: scan_time_s / (2.0 * pixels as f64),
            ts,
            speed_variation: 0.0,
        }
    }

    /// Samples per pass (at least one per pixel is required).
    pub fn samples_per_pass(&self) -> usize {
        (self.pass_time_s / self.ts).round().max(1.0) as usize
    }

    /// Pixel pitch, Å.
    pub fn pitch(&self) -> f64 {
        self.size_angstrom / self.pixels as f64
    }

    /// The fast-axis position at sample `k` of a pass, Å. Sample k is taken
    /// at the middle of its period, so a pass covers the pixels symmetrically.
    pub fn x(&self, k: usize, direction: Direction) -> f64 {
        let u = (k as f64 + 0.5) / self.samples_per_pass() as f64;
        let a = self.speed_variation;
        let p = u - a * (std::f64::consts::TAU * u).sin() / std::f64::consts::TAU;
        match direction {
            Direction::Forward => self.size_angstrom * p,
            Direction::Backward => self.size_angstrom * (1.0 - p),
        }
    }

    /// Pixel column of position `x` (clamped to the map).
    pub fn column(&self, x: f64) -> usize {
        ((x / self.pitch()).max(0.0) as usize).min(self.pixels - 1)
    }

    /// Checks the raster can be scanned.
    pub fn validate(&self) -> Result<(), SimError> {
        if self.pixels < 2 || self.pixels > FF_CAPACITY {
            return Err(SimError::Invalid(format!(
                "pixels = {}: must lie in 2..={FF_CAPACITY}",
                self.pixels
            )));
        }
        if !(self.size_angstrom.is_finite() && self.size_angstrom > 0.0) {
            return Err(SimError::Invalid(format!(
                "size = {} Å: must be positive",
                self.size_angstrom
            )));
        }
        if !(0.0..0.95).contains(&self.speed_variation) {
            return Err(SimError::Invalid(format!(
                "speed variation = {}: must lie in [0, 0.95)",
                self.speed_variation
            )));
        }
        if self.samples_per_pass() < self.pixels {
            return Err(SimError::Invalid(format!(
                "a pass of {:.3} s at Ts = {} s has {} samples for {} pixels: scan slower or sample faster",
                self.pass_time_s,
                self.ts,
                self.samples_per_pass(),
                self.pixels
            )));
        }
        Ok(())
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

/// Everything about one dip-map scan.
#[derive(Clone, Debug)]
pub struct ScanSpec {
    /// Geometry and timing.
    pub raster: Raster,
    /// Dip positions between pixel centres.
    pub interpolation: Interpolation,
    /// Switch the feedforward on after this many lines (None: never).
    pub feedforward_after_lines: Option<usize>,
    /// Plant noise seed.
    pub seed: u64,
    /// Optional time-evolution recording.
    pub trace: Option<TraceSpec>,
    /// An optional bias step at a given time: (t in s, ΔV in V), for the
    /// dip-shape experiments (bias moved onto the other slope).
    pub kick: Option<(f64, f64)>,
    /// The spectrum model and first-pixel dip positions the controller is
    /// built on (`None`: the plant's spectrum and the map's first pixel).
    pub model: Option<(sqdm_core::SpectrumParams, DipPositions)>,
}

/// The result of one dip-map scan.
#[derive(Clone, Debug)]
pub struct DipScan {
    /// Pixel mean of Vb over the forward passes, V.
    pub forward: Map2,
    /// Pixel mean of Vb over the backward passes, V.
    pub backward: Map2,
    /// Pixel mean of the loop's dip estimate over the forward passes, V
    /// (equal to `forward` for ESC and STC).
    pub forward_estimate: Map2,
    /// The same over the backward passes, V.
    pub backward_estimate: Map2,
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

/// Where the samples of one pass fall, computed once per scan: the speed
/// profile costs a sine and a pixel column a division per sample.
struct PassGeometry {
    /// Position of each sample, Å.
    x: Vec<f32>,
    /// Bilinear weights per sample: the two pixel columns around it and
    /// the fraction towards the second.
    lerp: Vec<(usize, usize, f32)>,
    /// Consecutive samples over the same pixel column: (column, samples).
    runs: Vec<(usize, std::ops::Range<usize>)>,
}

impl PassGeometry {
    fn new(raster: &Raster, direction: Direction) -> Self {
        let n = raster.pixels;
        let pitch = raster.pitch();
        let spp = raster.samples_per_pass();
        let mut geometry = Self {
            x: Vec::with_capacity(spp),
            lerp: Vec::with_capacity(spp),
            runs: Vec::with_capacity(n),
        };
        for k in 0..spp {
            let x = raster.x(k, direction);
            let col = raster.column(x);
            let u = x / pitch - 0.5;
            let c0 = (u.floor().max(0.0) as usize).min(n - 1);
            let c1 = (c0 + 1).min(n - 1);
            let f = (u - c0 as f64).clamp(0.0, 1.0) as f32;
            geometry.x.push(x as f32);
            geometry.lerp.push((c0, c1, f));
            match geometry.runs.last_mut() {
                Some((c, samples)) if *c == col => samples.end = k + 1,
                _ => geometry.runs.push((col, k..k + 1)),
            }
        }
        geometry
    }
}

/// Scans one dip map with the loop running on numeric type `T`.
///
/// `dips` holds the dip parameters per pixel (row-major, rows = lines in
/// scan order); `reference` the per-pixel reference bias (the spectrum
/// minimum) used for the dip-lost verdict and the trace; `vb0` the bias the
/// loop starts at (procedure step 2).
#[allow(clippy::too_many_arguments)]
pub fn scan_dip<T: Real>(
    params: &ControllerParams,
    plant: &PlantParams,
    dips: &[DipPositions],
    reference: &[f64],
    vb0: f64,
    spec: &ScanSpec,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DipScan, SimError> {
    let raster = &spec.raster;
    raster.validate()?;
    let n = raster.pixels;
    let lines = dips.len() / n;
    if lines == 0 || dips.len() != n * lines || reference.len() != dips.len() {
        return Err(SimError::Invalid(format!(
            "map has {} pixels and {} references, not whole lines of {n}",
            dips.len(),
            reference.len()
        )));
    }
    let spectrum = Spectrum::new(plant.spectrum)?;
    let (model, start) = match &spec.model {
        Some((m, s)) => (Spectrum::new(*m)?, *s),
        None => (spectrum, dips[0]),
    };
    let ctrl = TwoDof::<T>::new(params, &model, start, FF_CAPACITY)?;
    let mut st = TwoDofState::<T, FF_CAPACITY>::new(T::from_f32(vb0 as f32));
    let mut plant_sim = Plant::new(plant, params.ts, spec.seed, vb0 as f32, dips[0])?;
    let width = spectrum.params().width(params.dip) as f64;
    let off_limit = LOST_WIDTHS * width;

    let spp = raster.samples_per_pass();
    let mut sums = [vec![0.0f64; n * lines], vec![0.0f64; n * lines]];
    let mut est_sums = [vec![0.0f64; n * lines], vec![0.0f64; n * lines]];
    let mut counts = [vec![0u32; n * lines], vec![0u32; n * lines]];
    let mut recovered = vec![false; n * lines];
    let mut recovering_samples = 0u64;
    let mut trace = Vec::new();
    let mut run = 0usize;
    let mut off_dip = 0u64;
    let mut longest = 0usize;
    let mut t_index = 0u64;
    let kick_index = spec
        .kick
        .map(|(t, dv)| ((t / raster.ts).round() as u64, dv));
    let passes = [
        PassGeometry::new(raster, Direction::Forward),
        PassGeometry::new(raster, Direction::Backward),
    ];
    for line in 0..lines {
        for (d, direction) in [Direction::Forward, Direction::Backward]
            .into_iter()
            .enumerate()
        {
            ctrl.begin_pass(&mut st, direction);
            if spec.feedforward_after_lines == Some(line) && d == 0 {
                ctrl.set_feedforward(&mut st, true);
            }
            let row = line * n;
            let geometry = &passes[d];
            // The pass as runs of samples over one pixel: the pixel's dips,
            // reference and sums stay in registers for the run.
            for (col, samples) in &geometry.runs {
                let pixel = row + col;
                let (dips_here, reference_here) = (dips[pixel], reference[pixel]);
                let (mut sum, mut est, mut recovering) = (0.0f64, 0.0f64, 0u64);
                for k in samples.clone() {
                    let x = geometry.x[k];
                    let here = match spec.interpolation {
                        Interpolation::Nearest => dips_here,
                        Interpolation::Bilinear => {
                            let (c0, c1, f) = geometry.lerp[k];
                            let (a, b) = (dips[row + c0], dips[row + c1]);
                            DipPositions {
                                v_neg: a.v_neg + f * (b.v_neg - a.v_neg),
                                v_pos: a.v_pos + f * (b.v_pos - a.v_pos),
                            }
                        }
                    };
                    let df = plant_sim.measure();
                    if let Some((at, dv)) = kick_index {
                        if t_index == at {
                            let kicked = T::from_f32((st.vb().to_f32() as f64 + dv) as f32);
                            ctrl.set_bias(&mut st, kicked);
                        }
                    }
                    let out = ctrl.step_f32(&mut st, df, x);
                    plant_sim.apply(out.vb_mod.to_f32(), here);
                    let vb = out.vb.to_f32() as f64;
                    sum += vb;
                    est += out.estimate.to_f32() as f64;
                    recovering += u64::from(out.status.has(sqdm_core::Status::RECOVERING));
                    if (vb - reference_here).abs() > off_limit {
                        off_dip += 1;
                        run += 1;
                        longest = longest.max(run);
                    } else {
                        run = 0;
                    }
                    if let Some(tr) = &spec.trace {
                        let t = t_index as f64 * raster.ts;
                        if t <= tr.until_s && t_index % tr.every.max(1) as u64 == 0 {
                            trace.push(TracePoint {
                                t,
                                vb: vb as f32,
                                reference: reference_here as f32,
                            });
                        }
                    }
                    t_index += 1;
                }
                sums[d][pixel] += sum;
                est_sums[d][pixel] += est;
                counts[d][pixel] += samples.len() as u32;
                if recovering > 0 {
                    recovered[pixel] = true;
                    recovering_samples += recovering;
                }
            }
        }
        progress(2 * spp as u64);
    }
    let (xm, ym) = (
        raster.size_angstrom * 1e-10,
        raster.pitch() * lines as f64 * 1e-10,
    );
    let to_map = |sums: &[f64], d: usize| {
        let data = sums
            .iter()
            .zip(&counts[d])
            .map(|(&s, &c)| if c > 0 { s / c as f64 } else { f64::NAN })
            .collect();
        Map2::new(n, lines, data, xm, ym).map_err(|e| SimError::Invalid(e.to_string()))
    };
    Ok(DipScan {
        forward: to_map(&sums[0], 0)?,
        backward: to_map(&sums[1], 1)?,
        forward_estimate: to_map(&est_sums[0], 0)?,
        backward_estimate: to_map(&est_sums[1], 1)?,
        recovered_pixels: recovered.iter().filter(|&&r| r).count(),
        recovering_samples,
        trace,
        longest_off_dip: longest,
        samples_per_pass: spp,
        off_dip_samples: off_dip,
        samples: t_index,
    })
}

/// The per-pixel reference: the spectrum minimum next to `dip`.
pub fn minima(spectrum: &Spectrum, dip: Dip, dips: &[DipPositions]) -> Result<Vec<f64>, SimError> {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn raster_visits_every_pixel_in_order_with_the_right_timing() {
        let r = Raster::new(200, 600.0, 7200.0, 5e-3);
        assert!((r.pass_time_s - 18.0).abs() < 1e-12);
        assert_eq!(r.samples_per_pass(), 3600);
        for direction in [Direction::Forward, Direction::Backward] {
            let cols: Vec<usize> = (0..r.samples_per_pass())
                .map(|k| r.column(r.x(k, direction)))
                .collect();
            // Monotonic, every column visited, 18 samples (90 ms) each.
            let mut seen = vec![0usize; 200];
            for w in cols.windows(2) {
                match direction {
                    Direction::Forward => assert!(w[1] >= w[0]),
                    Direction::Backward => assert!(w[1] <= w[0]),
                }
            }
            for c in cols {
                seen[c] += 1;
            }
            assert!(seen.iter().all(|&s| s == 18), "{seen:?}");
        }
    }

    #[test]
    fn varying_speed_keeps_positions_inside_and_monotonic() {
        let mut r = Raster::new(50, 600.0, 1000.0, 5e-3);
        r.speed_variation = 0.6;
        let xs: Vec<f64> = (0..r.samples_per_pass())
            .map(|k| r.x(k, Direction::Forward))
            .collect();
        assert!(xs.windows(2).all(|w| w[1] > w[0]));
        assert!(xs[0] > 0.0 && *xs.last().unwrap() < 600.0);
        // Slow at the ends, fast in the middle: 1 − 0.6 vs 1 + 0.6.
        let mid = xs.len() / 2;
        let v_end = xs[1] - xs[0];
        let v_mid = xs[mid + 1] - xs[mid];
        assert!(
            (v_mid / v_end - 1.6 / 0.4).abs() < 0.05,
            "{}",
            v_mid / v_end
        );
    }

    #[test]
    fn too_few_samples_per_pixel_is_an_error() {
        let r = Raster::new(200, 600.0, 60.0, 5e-3);
        assert!(r.validate().is_err());
    }
}
