//! The raster scan: where the tip is at every sample. The one scan
//! generator of the project: the emulated microscope, the simulator, the
//! processor-in-the-loop host and the firmware all move the tip with it.
//!
//! # Geometry and timing
//!
//! A frame is `lines` lines of `pixels` square pixels (pitch
//! `length / pixels`); every line is scanned forward (x increasing), then
//! backward, one pass of `round(pass_time / ts)` samples each. Sample `k`
//! of a pass is taken at pass phase `p = (k + ½) / samples_per_pass`, so a
//! pass covers the line symmetrically: the backward pass visits the
//! forward pass's positions mirrored, and at constant speed every pixel
//! gets the same number of samples in both directions.
//!
//! The speed varies within a pass by `speed_variation` v: the fast-axis
//! speed is proportional to `1 − v·(1 − 6p(1−p))`, from `1 − v` at the
//! turns to `1 + v/2` mid-line (a scanner slowing down near its turning
//! points), a polynomial so that the firmware needs no transcendental
//! function. The pixel under the tip is [`pixel_of`] its position, the
//! same function the board's line recorder bins the measured x with.
//!
//! # Repeated lines (multi-pass scans)
//!
//! With `repeats` r > 1 every line is scanned r times (forward and
//! backward each) before the slow axis steps, as the multi-pass modes of
//! SPM controllers do: pass `i` is on line `i / 2r`. Before every forward
//! pass but the frame's first, the tip rests at the line's start for
//! `dwell_time` (`round(dwell_time / ts)` samples at the position of the
//! pass's first sample, which is also the previous backward pass's last):
//! the time an interleaved scan of both dips gives the loop to move the
//! bias to the other dip and let the PLL settle, counted in the frame's
//! time.
//!
//! # Lead-in lines
//!
//! With `lead_in_lines` L > 0 the scanner scans the frame's first line L
//! times more (each as the frame's lines, all `repeats` of it) before the
//! frame: the feedforward learns the first line before it is imaged, as
//! an operator lets the first lines pass before the image counts
//! (the paper's procedure, step 5), but without losing the frame's first
//! lines to it. The lead-in passes come first in the pass count (a board
//! counts every pass from its x turning points); [`frame_pass`] maps a
//! pass to its index in the frame, or `None` in the lead-in. A lead-in
//! pass takes `lead_in_pass_time` (the frame's `pass_time` if 0): slow
//! enough, the loop follows the first line by feedback alone, so what the
//! feedforward learns there is the sample and not a lost dip.
//!
//! Everything is `f32` and computed per sample from the sample index (no
//! running sums), so the firmware and the host produce the same positions
//! to the bit.

use sqdm_core::{Direction, ParamError};

/// A raster of square pixels: `lines` lines of `pixels` pixels over
/// `length` Å along x, each line scanned forward then backward, one pass
/// per `pass_time`.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[derive(serde::Serialize, serde::Deserialize)]
pub struct ScanParams {
    /// Length L of a line, Å (the pixel pitch is `L / pixels` on both axes).
    pub length: f32,
    /// Pixels per line (fast axis).
    pub pixels: u16,
    /// Lines (slow axis).
    pub lines: u16,
    /// Time per pass (one direction of one line), s.
    pub pass_time: f32,
    /// Speed variation v within a pass, `0 ≤ v ≤ 0.9` (see the module
    /// docs). `0` is a constant speed.
    pub speed_variation: f32,
    /// Times each line is scanned before the slow axis steps, `1 ..= 16`
    /// (see the module docs). `1`: an ordinary raster.
    #[serde(default = "one_repeat")]
    pub repeats: u8,
    /// Rest at the line's start before every forward pass but the first,
    /// s (`0 ≤ dwell_time ≤ 3600`, see the module docs).
    #[serde(default)]
    pub dwell_time: f32,
    /// Lines scanned before the frame, on its first line, `0 ..= 1024`
    /// (see the module docs). `0`: the frame starts at once.
    #[serde(default)]
    pub lead_in_lines: u16,
    /// Time per pass of the lead-in, s (`0`: `pass_time`; else as long
    /// as `pass_time` may be): a slower lead-in lets the loop follow the
    /// first line without the feedforward it is there to teach.
    #[serde(default)]
    pub lead_in_pass_time: f32,
}

/// The serde default of [`ScanParams::repeats`].
fn one_repeat() -> u8 {
    1
}

impl ScanParams {
    /// A constant-speed raster.
    pub const fn new(length: f32, pixels: u16, lines: u16, pass_time: f32) -> Self {
        Self {
            length,
            pixels,
            lines,
            pass_time,
            speed_variation: 0.0,
            repeats: 1,
            dwell_time: 0.0,
            lead_in_lines: 0,
            lead_in_pass_time: 0.0,
        }
    }

    /// Passes of the lead-in, `2·repeats·lead_in_lines`.
    pub fn lead_in_passes(&self) -> u32 {
        2 * u32::from(self.repeats.max(1)) * u32::from(self.lead_in_lines)
    }

    /// The pixel pitch, Å.
    pub fn pitch(&self) -> f32 {
        self.length / f32::from(self.pixels.max(1))
    }
}

/// Where the tip is at one sample.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ScanPoint {
    /// Fast-axis position, Å (0 … L).
    pub x: f32,
    /// Slow-axis position, Å: the centre of the current line.
    pub y: f32,
    /// Pixel column under the tip, `0..pixels` ([`pixel_of`] `x`).
    pub px: u16,
    /// Pixel row (the line), `0..lines` (0 in the lead-in).
    pub py: u16,
    /// Pass index in the scan, the lead-in's first (`2·(r·line + j)`
    /// forward and `2·(r·line + j) + 1` backward for the `j`-th of `r`
    /// repeats, the lead-in's lines counted before line 0; `r = 1`, no
    /// lead-in: `2·line`, `2·line + 1`). [`frame_pass`] gives its index in
    /// the frame.
    pub pass: u32,
    /// Direction of the pass.
    pub direction: Direction,
    /// Sample index within the pass (0 while the tip rests before it).
    pub sample_in_pass: u32,
    /// The frame is complete; the tip stays at the last sample's position.
    pub finished: bool,
}

/// The pixel column of position `x` on a line of `pixels` pixels that
/// starts at `x_start` with `pixels_per_angstrom` pixels per Å:
/// `⌊(x − x_start)·pixels_per_angstrom⌋`, clamped to `0..pixels`. The scan
/// generator places the tip with it and the board's line recorder bins the
/// measured x with it, so their pixels agree to the bit.
#[inline]
pub fn pixel_of(x: f32, x_start: f32, pixels_per_angstrom: f32, pixels: u16) -> u16 {
    let c = (x - x_start) * pixels_per_angstrom;
    let last = pixels.saturating_sub(1);
    // In range, the truncation is exact and needs no saturation; below the
    // first pixel (and NaN) it is 0, from the last pixel on the last.
    if c >= 1.0 && c < f32::from(last) {
        c as u16
    } else if c >= f32::from(last) {
        last
    } else {
        0
    }
}

/// Which of a line's `repeats` scans pass `pass` of a frame belongs to,
/// and its index among that scan's passes (`2·line` forward, `2·line + 1`
/// backward): pass `2·(r·line + j) + d` is pass `2·line + d` of scan `j`.
/// An interleaved scan of both dips is scan 0 on V⁻ and scan 1 on V⁺;
/// the board's loop, the simulator, `sqdm pil` and `sqdm ctl record` all
/// split a frame with it. `repeats` 0 counts as 1.
#[inline]
pub fn split_pass(pass: u32, repeats: u32) -> (u32, u32) {
    let r = repeats.max(1);
    let pair = pass / 2;
    (pair % r, (pair / r) * 2 + pass % 2)
}

/// The index in the frame of pass `pass` of a scan that begins with
/// `lead_in_passes` lead-in passes ([`ScanParams::lead_in_passes`]), or
/// `None` for a lead-in pass. The simulator, `sqdm pil` and `sqdm ctl
/// record` drop the lead-in from the images with it.
#[inline]
pub fn frame_pass(pass: u32, lead_in_passes: u32) -> Option<u32> {
    pass.checked_sub(lead_in_passes)
}

/// Pixels per Å of a line of `pixels` pixels over `span` Å (the scale of
/// [`pixel_of`]).
#[inline]
pub fn pixels_per_angstrom(pixels: u16, span: f32) -> f32 {
    f32::from(pixels) / span
}

/// The raster scan, advanced one sample at a time.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct ScanGenerator {
    params: ScanParams,
    ts: f32,
    samples_per_pass: u32,
    /// Samples of a rest before a forward pass (`round(dwell_time / ts)`).
    dwell_samples: u32,
    /// Samples per pass of the lead-in (`round(lead_in_pass_time / ts)`,
    /// the frame's without one).
    lead_in_samples_per_pass: u32,
    /// Samples the tip rests before the current pass's first position.
    rest: u32,
    /// Samples of the current pass (a lead-in's or the frame's).
    pass_samples: u32,
    /// `1 / pass_samples`.
    phase_per_sample: f32,
    pixels_per_angstrom: f32,
    pitch: f32,
    /// `speed_variation == 0`, tested per sample.
    constant_speed: bool,
    /// The column bin `[lo, hi)` of `point.px`: while `x · pixels_per_angstrom`
    /// stays inside it, [`pixel_of`] gives `point.px` again (see `place`).
    column_lo: f32,
    column_hi: f32,
    pass: u32,
    k: u32,
    /// The point of the current sample, kept up to date by `advance` (the
    /// per-pass parts change only at a turn).
    point: ScanPoint,
}

impl ScanGenerator {
    /// A raster sampled every `ts` s, at its first sample. Errors name the
    /// field: `scan.length` (1e-3 … 1e7 Å), `scan.pixels`, `scan.lines`
    /// (≥ 1), `scan.pass_time` (at least one sample per pixel and two per
    /// pass, at most 2³¹ samples), `scan.speed_variation` (0 … 0.9),
    /// `scan.repeats` (1 … 16), `scan.dwell_time` (0 … 3600 s),
    /// `scan.lead_in_lines` (0 … 1024), `scan.lead_in_pass_time` (0, or
    /// as `scan.pass_time`), `ts` (10 µs … 1 s).
    pub fn new(params: ScanParams, ts: f32) -> Result<Self, ParamError> {
        ParamError::check("ts", ts, 1e-5, 1.0)?;
        ParamError::check("scan.length", params.length, 1e-3, 1e7)?;
        ParamError::check("scan.pixels", f32::from(params.pixels), 1.0, 65535.0)?;
        ParamError::check("scan.lines", f32::from(params.lines), 1.0, 65535.0)?;
        ParamError::check("scan.speed_variation", params.speed_variation, 0.0, 0.9)?;
        ParamError::check("scan.repeats", f32::from(params.repeats), 1.0, 16.0)?;
        ParamError::check("scan.dwell_time", params.dwell_time, 0.0, 3600.0)?;
        ParamError::check(
            "scan.lead_in_lines",
            f32::from(params.lead_in_lines),
            0.0,
            1024.0,
        )?;
        let least = f64::from(params.pixels).max(2.0);
        // At least one sample per pixel and two per pass, at most 2³¹.
        let samples_of = |field: &'static str, time: f32| {
            let samples = f64::from(time) / f64::from(ts);
            if samples.is_finite() && (least..=2_147_483_648.0).contains(&samples) {
                Ok(round_half_up(samples) as u32)
            } else {
                Err(ParamError::range(
                    field,
                    time,
                    (least * f64::from(ts)) as f32,
                    (2_147_483_648.0 * f64::from(ts)) as f32,
                ))
            }
        };
        let samples_per_pass = samples_of("scan.pass_time", params.pass_time)?;
        let lead_in_samples_per_pass = if params.lead_in_pass_time == 0.0 {
            samples_per_pass
        } else {
            samples_of("scan.lead_in_pass_time", params.lead_in_pass_time)?
        };
        // ≤ 3600 s / 10 µs = 3.6e8 samples: fits a u32.
        let dwell_samples = round_half_up(f64::from(params.dwell_time) / f64::from(ts)) as u32;
        let mut g = Self {
            params,
            ts,
            samples_per_pass,
            dwell_samples,
            lead_in_samples_per_pass,
            rest: 0,
            // Set by the first `begin_pass`.
            pass_samples: 0,
            phase_per_sample: 1.0,
            pixels_per_angstrom: pixels_per_angstrom(params.pixels, params.length),
            pitch: params.pitch(),
            constant_speed: params.speed_variation == 0.0,
            // An empty bin: the first `place` computes the column.
            column_lo: f32::INFINITY,
            column_hi: f32::NEG_INFINITY,
            pass: 0,
            k: 0,
            point: ScanPoint {
                x: 0.0,
                y: 0.0,
                px: 0,
                py: 0,
                pass: 0,
                direction: Direction::Forward,
                sample_in_pass: 0,
                finished: false,
            },
        };
        g.restart();
        Ok(g)
    }

    /// The raster parameters.
    pub fn params(&self) -> &ScanParams {
        &self.params
    }

    /// The sample period, s.
    pub fn ts(&self) -> f32 {
        self.ts
    }

    /// Samples per pass, `round(pass_time / ts)`.
    pub fn samples_per_pass(&self) -> u32 {
        self.samples_per_pass
    }

    /// Samples of a rest before a forward pass, `round(dwell_time / ts)`.
    pub fn dwell_samples(&self) -> u32 {
        self.dwell_samples
    }

    /// Passes of the scan, `2·repeats·(lead_in_lines + lines)`: the
    /// lead-in's and the frame's.
    pub fn passes(&self) -> u32 {
        self.lead_in_passes() + self.passes_per_line() * u32::from(self.params.lines)
    }

    /// Passes of the lead-in before the frame, `2·repeats·lead_in_lines`.
    pub fn lead_in_passes(&self) -> u32 {
        self.params.lead_in_passes()
    }

    /// Passes per line, `2·repeats`.
    pub fn passes_per_line(&self) -> u32 {
        2 * u32::from(self.params.repeats)
    }

    /// Samples of the scan: every pass (the lead-in's too), and a rest
    /// before every forward pass but the first.
    pub fn samples_per_frame(&self) -> u64 {
        let passes = self.passes();
        self.pass_samples_before(passes) + u64::from(passes / 2 - 1) * u64::from(self.dwell_samples)
    }

    /// Samples of a lead-in pass (the frame's [`Self::samples_per_pass`]
    /// without a lead-in pass time).
    pub fn lead_in_samples_per_pass(&self) -> u32 {
        self.lead_in_samples_per_pass
    }

    /// The sample index in the scan of pass `pass`'s first position (after
    /// its rest): the samples of the passes before it and
    /// `⌊pass/2⌋·dwell_samples`.
    pub fn first_position_sample(&self, pass: u32) -> u64 {
        self.pass_samples_before(pass) + u64::from(pass / 2) * u64::from(self.dwell_samples)
    }

    /// The samples of passes `0..pass`, rests not counted.
    fn pass_samples_before(&self, pass: u32) -> u64 {
        let lead = pass.min(self.lead_in_passes());
        u64::from(lead) * u64::from(self.lead_in_samples_per_pass)
            + u64::from(pass - lead) * u64::from(self.samples_per_pass)
    }

    /// Whether the frame is complete.
    pub fn is_finished(&self) -> bool {
        self.pass >= self.passes()
    }

    /// Whether the current sample is the frame's last one (or the frame is
    /// complete): a recorder closes the last pass here, since no turn
    /// follows it.
    pub fn at_frame_end(&self) -> bool {
        self.point.finished
            || (self.pass + 1 >= self.passes() && self.k + 1 >= self.rest + self.pass_samples)
    }

    /// Back to the first sample of the frame.
    pub fn restart(&mut self) {
        self.pass = 0;
        self.k = 0;
        self.point.finished = false;
        self.begin_pass(0);
        self.place(0);
    }

    /// Moves to the next sample (stays put once the frame is complete).
    #[inline]
    pub fn advance(&mut self) {
        if self.point.finished {
            return;
        }
        self.k += 1;
        if self.k >= self.rest + self.pass_samples {
            if self.pass + 1 >= self.passes() {
                // The frame is complete: the tip stays at the last sample.
                self.pass = self.passes();
                self.k = 0;
                self.point.finished = true;
                return;
            }
            self.k = 0;
            self.pass += 1;
            self.begin_pass(self.pass);
        }
        // At rest before the pass, the tip stays at its first position.
        self.place(self.k.saturating_sub(self.rest));
    }

    /// The parts of the point that change at a turn.
    fn begin_pass(&mut self, pass: u32) {
        let per_line = self.passes_per_line();
        let p = &mut self.point;
        p.pass = pass;
        p.direction = if pass % 2 == 0 {
            Direction::Forward
        } else {
            Direction::Backward
        };
        // The lead-in scans line 0.
        p.py = (pass / per_line)
            .saturating_sub(u32::from(self.params.lead_in_lines))
            .min(u32::from(self.params.lines) - 1) as u16;
        p.y = (f32::from(p.py) + 0.5) * self.pitch;
        let samples = if pass < self.params.lead_in_passes() {
            self.lead_in_samples_per_pass
        } else {
            self.samples_per_pass
        };
        if samples != self.pass_samples {
            self.pass_samples = samples;
            self.phase_per_sample = 1.0 / samples as f32;
        }
        self.rest = if pass % 2 == 0 && pass > 0 {
            self.dwell_samples
        } else {
            0
        };
    }

    /// The position of sample `k` of the current pass.
    #[inline]
    fn place(&mut self, k: u32) {
        let p = (k as f32 + 0.5) * self.phase_per_sample;
        // ∫ 1 − v(1 − 6p + 6p²) dp = p − v·p(1 − p)(1 − 2p); monotonic for v < 1.
        // (At v = 0 the polynomial term is exactly 0: skipping it changes
        // no bit.)
        let s = if self.constant_speed {
            p
        } else {
            let v = self.params.speed_variation;
            p - v * p * (1.0 - p) * (1.0 - 2.0 * p)
        };
        let l = self.params.length;
        let x = match self.point.direction {
            Direction::Forward => l * s,
            Direction::Backward => l * (1.0 - s),
        };
        self.point.x = x;
        // `pixel_of(x, 0, …)`, whose `x − 0` is `x` to the bit. A pixel
        // spans many samples: while the column coordinate stays in the bin
        // of the last column, that column is the answer (NaN fails the test
        // and is computed).
        let c = x * self.pixels_per_angstrom;
        if !(c >= self.column_lo && c < self.column_hi) {
            self.set_column(x);
        }
        self.point.sample_in_pass = k;
    }

    /// The column of `x` by [`pixel_of`], and its bin: `[px, px + 1)`,
    /// open towards −∞ for the first column and +∞ for the last, where
    /// `pixel_of` clamps.
    #[cold]
    fn set_column(&mut self, x: f32) {
        let pixels = self.params.pixels;
        let px = pixel_of(x, 0.0, self.pixels_per_angstrom, pixels);
        let last = pixels.saturating_sub(1);
        self.point.px = px;
        self.column_lo = if px == 0 {
            f32::NEG_INFINITY
        } else {
            f32::from(px)
        };
        self.column_hi = if px >= last {
            f32::INFINITY
        } else {
            f32::from(px) + 1.0
        };
    }

    /// The tip position at the current sample, by reference.
    #[inline]
    pub fn point_ref(&self) -> &ScanPoint {
        &self.point
    }

    /// The tip position at the current sample.
    #[inline]
    pub fn point(&self) -> ScanPoint {
        self.point
    }
}

/// Rounds a non-negative `f64` (≤ 2³¹) to the nearest integer, ties up.
fn round_half_up(x: f64) -> f64 {
    ((x + 0.5) as u64) as f64
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::float_cmp)]
mod tests {
    extern crate std;

    use super::*;
    use std::vec::Vec;

    const TS: f32 = 5e-3;

    fn scan(pixels: u16, lines: u16, pass_time: f32) -> ScanGenerator {
        ScanGenerator::new(ScanParams::new(100.0, pixels, lines, pass_time), TS).unwrap()
    }

    #[test]
    fn raster_geometry_directions_and_pixels() {
        let mut s = scan(10, 3, 0.2); // 40 samples per pass
        assert_eq!(s.samples_per_pass(), 40);
        assert_eq!(s.passes(), 6);
        assert_eq!(s.samples_per_frame(), 240);
        let mut points = Vec::new();
        while !s.is_finished() {
            points.push(s.point());
            s.advance();
        }
        assert_eq!(points.len(), 240);
        for (pass, chunk) in points.chunks(40).enumerate() {
            let forward = pass % 2 == 0;
            for w in chunk.windows(2) {
                assert!(if forward {
                    w[1].x > w[0].x
                } else {
                    w[1].x < w[0].x
                });
            }
            let mut per_pixel = [0u32; 10];
            for p in chunk {
                assert_eq!(p.pass, pass as u32);
                assert_eq!(p.py, (pass / 2) as u16);
                assert_eq!(p.y, (p.py as f32 + 0.5) * 10.0);
                assert_eq!(p.px, ((p.x / 10.0) as u16).min(9));
                assert!(!p.finished);
                per_pixel[usize::from(p.px)] += 1;
            }
            // Sampled at the middle of each period: 4 samples per pixel in
            // both directions.
            assert_eq!(per_pixel, [4; 10], "pass {pass}");
        }
        // Symmetric: the first sample half a period in, the backward pass
        // mirrored.
        assert_eq!(points[0].x, 100.0 * 0.5 / 40.0);
        assert!((points[40].x - (100.0 - points[0].x)).abs() < 1e-4);
        let last = s.point();
        assert!(last.finished);
        assert_eq!(last.x, points[239].x);
        s.advance();
        assert_eq!(s.point(), last);
        s.restart();
        assert_eq!(s.point(), points[0]);
    }

    #[test]
    fn repeated_lines_rest_at_the_line_start_before_each_forward_pass() {
        // 2 lines scanned twice, 40 samples per pass, a rest of 7 samples.
        let params = ScanParams {
            repeats: 2,
            dwell_time: 7.0 * TS,
            ..ScanParams::new(100.0, 10, 2, 0.2)
        };
        let mut s = ScanGenerator::new(params, TS).unwrap();
        assert_eq!(
            (s.passes(), s.passes_per_line(), s.dwell_samples()),
            (8, 4, 7)
        );
        // 8 passes and a rest before each of the forward passes 2, 4, 6.
        assert_eq!(s.samples_per_frame(), 8 * 40 + 3 * 7);
        let mut points = Vec::new();
        while !s.is_finished() {
            points.push(s.point());
            s.advance();
        }
        assert_eq!(points.len() as u64, s.samples_per_frame());
        let plain = scan(10, 4, 0.2);
        for pass in 0..8u32 {
            let first = s.first_position_sample(pass) as usize;
            let rest = if pass % 2 == 0 && pass > 0 { 7 } else { 0 };
            // The rest: the tip at the pass's first position, on its line.
            for p in &points[first - rest..first] {
                assert_eq!((p.pass, p.sample_in_pass), (pass, 0));
                assert_eq!(p.x, points[first].x);
                // …which is where the backward pass before it ended.
                assert!((p.x - points[first - rest - 1].x).abs() < 1e-4);
            }
            // Then the positions of an ordinary pass, on line pass / 4.
            for k in 0..40 {
                let p = points[first + k];
                assert_eq!((p.pass, p.sample_in_pass), (pass, k as u32));
                assert_eq!(p.py, (pass / 4) as u16);
                let direction = if pass % 2 == 0 {
                    Direction::Forward
                } else {
                    Direction::Backward
                };
                assert_eq!(p.direction, direction);
                let reference = points_of(plain, pass % 2, k);
                assert_eq!((p.x, p.px), (reference.x, reference.px));
            }
        }
        let bad = |p: ScanParams| ScanGenerator::new(p, TS).unwrap_err().field;
        assert_eq!(
            bad(ScanParams {
                repeats: 0,
                ..params
            }),
            "scan.repeats"
        );
        assert_eq!(
            bad(ScanParams {
                repeats: 17,
                ..params
            }),
            "scan.repeats"
        );
        let dwell = |d: f32| ScanParams {
            dwell_time: d,
            ..params
        };
        assert_eq!(bad(dwell(-1.0)), "scan.dwell_time");
        assert_eq!(bad(dwell(f32::NAN)), "scan.dwell_time");
        assert_eq!(bad(dwell(1e5)), "scan.dwell_time");
    }

    #[test]
    fn a_lead_in_scans_the_first_line_before_the_frame() {
        // 3 lines, 2 lead-in lines, each scanned twice with a rest of 7
        // samples: the lead-in is line 0's passes, then the frame as
        // without a lead-in.
        let frame = ScanParams {
            repeats: 2,
            dwell_time: 7.0 * TS,
            ..ScanParams::new(100.0, 10, 3, 0.2)
        };
        let led = ScanParams {
            lead_in_lines: 2,
            ..frame
        };
        let collect = |p: ScanParams| {
            let mut s = ScanGenerator::new(p, TS).unwrap();
            let mut points = Vec::new();
            while !s.is_finished() {
                points.push(s.point());
                s.advance();
            }
            (s, points)
        };
        let (plain, plain_points) = collect(frame);
        let (s, points) = collect(led);
        assert_eq!((s.passes(), s.lead_in_passes()), (12 + 8, 8));
        // Every pass and every rest but the first's: 20 passes, 9 rests.
        assert_eq!(s.samples_per_frame(), 20 * 40 + 9 * 7);
        assert_eq!(points.len() as u64, s.samples_per_frame());
        let lead = s.first_position_sample(8) as usize - 7;
        for p in &points[..lead] {
            assert_eq!(p.py, 0, "pass {}", p.pass);
            assert_eq!(frame_pass(p.pass, s.lead_in_passes()), None);
        }
        // After the lead-in's last pass and the rest before the frame's
        // first, the frame's own positions, passes shifted by the lead-in.
        let rest = &points[lead..lead + 7];
        assert!(rest.iter().all(|p| p.pass == 8 && p.sample_in_pass == 0));
        for (p, q) in points[lead + 7..].iter().zip(&plain_points) {
            assert_eq!(frame_pass(p.pass, s.lead_in_passes()), Some(q.pass));
            assert_eq!(
                (p.x, p.y, p.px, p.py, p.direction),
                (q.x, q.y, q.px, q.py, q.direction)
            );
        }
        assert_eq!(points.len() - lead - 7, plain_points.len());
        assert_eq!(plain.lead_in_passes(), 0);
        let bad = ScanGenerator::new(
            ScanParams {
                lead_in_lines: 1025,
                ..frame
            },
            TS,
        )
        .unwrap_err();
        assert_eq!(bad.field, "scan.lead_in_lines");
    }

    #[test]
    fn a_slow_lead_in_sweeps_the_first_line_at_its_own_speed() {
        // 2 lines at 40 samples per pass after a lead-in line at 100.
        let params = ScanParams {
            lead_in_lines: 1,
            lead_in_pass_time: 100.0 * TS,
            ..ScanParams::new(100.0, 10, 2, 0.2)
        };
        let mut s = ScanGenerator::new(params, TS).unwrap();
        assert_eq!(
            (s.lead_in_samples_per_pass(), s.samples_per_pass()),
            (100, 40)
        );
        assert_eq!(s.samples_per_frame(), 2 * 100 + 4 * 40);
        assert_eq!(s.first_position_sample(3), 200 + 40);
        let mut points = Vec::new();
        while !s.is_finished() {
            points.push(s.point());
            s.advance();
        }
        assert_eq!(points.len(), 360);
        // The lead-in: line 0 forward then backward, 100 samples each, 10
        // per pixel, mirrored.
        for (pass, chunk) in points[..200].chunks(100).enumerate() {
            let mut per_pixel = [0u32; 10];
            for (k, p) in chunk.iter().enumerate() {
                assert_eq!((p.pass, p.py, p.sample_in_pass), (pass as u32, 0, k as u32));
                per_pixel[usize::from(p.px)] += 1;
            }
            assert_eq!(per_pixel, [10; 10]);
        }
        assert!((points[0].x - 0.5).abs() < 1e-5);
        assert!((points[199].x - 0.5).abs() < 1e-4);
        // Then the frame at its own speed, as without a lead-in.
        let plain = scan(10, 2, 0.2);
        for k in 0..40 {
            let p = points[200 + k];
            let q = points_of(plain, 0, k);
            assert_eq!((p.pass, p.x, p.px, p.py), (2, q.x, q.px, 0));
        }
        let bad = |t: f32| {
            ScanGenerator::new(
                ScanParams {
                    lead_in_pass_time: t,
                    ..params
                },
                TS,
            )
            .unwrap_err()
            .field
        };
        // Fewer samples than pixels, NaN, negative.
        for t in [0.01, f32::NAN, -1.0] {
            assert_eq!(bad(t), "scan.lead_in_pass_time", "{t}");
        }
    }

    #[test]
    fn a_frame_splits_into_its_repeats_passes() {
        // Two repeats: passes 0, 1 | 2, 3 | 4, 5 … are scan 0 line 0,
        // scan 1 line 0, scan 0 line 1 …
        let split: Vec<(u32, u32)> = (0..8).map(|p| split_pass(p, 2)).collect();
        assert_eq!(
            split,
            [
                (0, 0),
                (0, 1),
                (1, 0),
                (1, 1),
                (0, 2),
                (0, 3),
                (1, 2),
                (1, 3)
            ]
        );
        // One repeat (and 0): the frame's own passes.
        for p in 0..6 {
            assert_eq!(split_pass(p, 1), (0, p));
            assert_eq!(split_pass(p, 0), (0, p));
        }
    }

    /// Sample `k` of the first pass in direction `parity` (0 forward) of
    /// an ordinary raster.
    fn points_of(mut s: ScanGenerator, parity: u32, k: usize) -> ScanPoint {
        for _ in 0..(parity as usize * 40 + k) {
            s.advance();
        }
        s.point()
    }

    #[test]
    fn speed_varies_within_a_pass() {
        let v = 0.6;
        let params = ScanParams {
            speed_variation: v,
            ..ScanParams::new(100.0, 10, 1, 1.0)
        };
        let mut s = ScanGenerator::new(params, TS).unwrap(); // 200 samples
        let xs: Vec<f32> = (0..200)
            .map(|_| {
                let x = s.point().x;
                s.advance();
                x
            })
            .collect();
        // The speed between samples k and k+1 is the profile at phase
        // (k + 1)/200: 1 − v(1 − 6p(1 − p)), slow at the turns, fast mid-line.
        let profile = |p: f32| 1.0 - v * (1.0 - 6.0 * p * (1.0 - p));
        let mean = 100.0 / 200.0;
        for k in [0usize, 50, 99, 150, 198] {
            let speed = (xs[k + 1] - xs[k]) / mean;
            let expected = profile((k + 1) as f32 / 200.0);
            assert!(
                (speed - expected).abs() < 1e-3,
                "{k}: {speed} vs {expected}"
            );
        }
        assert!(profile(0.0) == 1.0 - v && profile(0.5) == 1.0 + v / 2.0);
        assert!(xs.windows(2).all(|w| w[1] > w[0]));
        assert!(xs[0] > 0.0 && xs[199] < 100.0);
    }

    #[test]
    fn pixel_of_clamps_and_agrees_with_the_pitch() {
        let scale = pixels_per_angstrom(200, 600.0);
        assert_eq!(pixel_of(0.0, 0.0, scale, 200), 0);
        assert_eq!(pixel_of(2.99, 0.0, scale, 200), 0);
        assert_eq!(pixel_of(3.01, 0.0, scale, 200), 1);
        assert_eq!(pixel_of(600.0, 0.0, scale, 200), 199);
        assert_eq!(pixel_of(1e9, 0.0, scale, 200), 199);
        assert_eq!(pixel_of(-5.0, 0.0, scale, 200), 0);
        assert_eq!(pixel_of(f32::NAN, 0.0, scale, 200), 0);
        assert_eq!(pixel_of(13.0, 10.0, scale, 200), 1);
    }

    #[test]
    fn scan_parameters_are_validated_by_name() {
        let bad = |p: ScanParams, ts: f32| ScanGenerator::new(p, ts).unwrap_err().field;
        let ok = ScanParams::new(100.0, 10, 2, 1.0);
        assert_eq!(bad(ScanParams { length: 0.0, ..ok }, TS), "scan.length");
        assert_eq!(bad(ScanParams { pixels: 0, ..ok }, TS), "scan.pixels");
        assert_eq!(bad(ScanParams { lines: 0, ..ok }, TS), "scan.lines");
        // Fewer samples per pass than pixels.
        let short = ScanParams {
            pass_time: 0.045,
            ..ok
        };
        let e = ScanGenerator::new(short, TS).unwrap_err();
        assert_eq!(e.field, "scan.pass_time");
        assert!(
            matches!(e.problem, sqdm_core::Problem::OutOfRange { min, .. } if (min - 0.05).abs() < 1e-6),
            "{e:?}"
        );
        assert_eq!(
            bad(
                ScanParams {
                    pass_time: f32::NAN,
                    ..ok
                },
                TS
            ),
            "scan.pass_time"
        );
        let fast = ScanParams {
            speed_variation: 1.0,
            ..ok
        };
        assert_eq!(bad(fast, TS), "scan.speed_variation");
        assert_eq!(bad(ok, 0.0), "ts");
    }
}
