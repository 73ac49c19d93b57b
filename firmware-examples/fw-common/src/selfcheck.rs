//! End-of-run self-check. QEMU's exit status is the result of [`evaluate`].
//!
//! The image the loop produced is compared with the one precomputed on the
//! host by `build.rs` from the spectrum model alone (see [`crate::map`]):
//!
//! * **checked: Vb image vs the tracker's operating point** (`EXPECTED_VB`:
//!   the dip parameter plus the operating offset), RMS and max over the
//!   pixels within [`BOUNDS`]: tests the loop itself — tracking lag,
//!   feedforward, noise, numerics;
//! * **reported: Φ\* image vs the sample's potential** (`PHI_MEAN`): the
//!   end-to-end measurement, `Φ*_img = V0⁻ − (Vb − OP_OFFSET)`. The
//!   tracker's bias stands for the dip parameter (it removes the
//!   background), so this error is the Vb error with the sign flipped and
//!   a bound on it would add nothing to the Vb check;
//!
//! plus the run's integrity: exactly the raster's samples ran, in the right
//! virtual time, without overrun or latched fault.

use crate::config::TS_US;
use crate::geometry::{LINES, PIXELS, TOTAL_SAMPLES};
use crate::mps2;

/// Error statistics of an image against its expectation, V.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct MapError {
    /// Root mean square over all pixels (NaN if any pixel is NaN).
    pub rms: f32,
    /// Largest |error| (NaN if any pixel is NaN).
    pub max: f32,
    /// Mean (signed) error.
    pub mean: f32,
    /// Pixel `(column, line)` of the largest |error|.
    pub worst: (u8, u8),
}

/// Compares `got` with `expected` pixel by pixel (`got − expected`).
pub fn map_error(got: &[[f32; PIXELS]; LINES], expected: &[[f32; PIXELS]; LINES]) -> MapError {
    let (mut s1, mut s2, mut max) = (0.0f32, 0.0f32, 0.0f32);
    let mut worst = (0, 0);
    let mut nan = false;
    for (j, (g, e)) in got.iter().zip(expected).enumerate() {
        for (i, (g, e)) in g.iter().zip(e).enumerate() {
            let d = g - e;
            nan |= d.is_nan();
            s1 += d;
            s2 += d * d;
            if d.abs() > max {
                max = d.abs();
                worst = (i as u8, j as u8);
            }
        }
    }
    let n = (PIXELS * LINES) as f32;
    MapError {
        rms: if nan { f32::NAN } else { libm::sqrtf(s2 / n) },
        max: if nan { f32::NAN } else { max },
        mean: s1 / n,
        worst,
    }
}

/// Pass bounds of the image checks, V.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Bounds {
    /// RMS of Vb − EXPECTED_VB.
    pub vb_rms: f32,
    /// Max |Vb − EXPECTED_VB|.
    pub vb_max: f32,
}

/// The bounds the firmware checks: 0.15 mV RMS, 0.6 mV max.
///
/// The error is mostly Δf noise through the loop (the tracker's
/// proportional gain λ/(S·ω_PLL) ≈ 0.047 V/Hz puts the 0.03 Hz noise on
/// Vb as ≈ 1.4 mV per sample, averaged over the 100 samples of a pixel)
/// plus the lag where the dip moves fastest, which the feedforward mostly
/// removes. Measured on the host (`cargo test -p fw-common --release --
/// --nocapture`), with the tracker's own feedforward, the multi-line
/// predictor: 0.1282 mV RMS / 0.448 mV max (`f32`), 0.1283 / 0.448 mV
/// (`Fx`); with `--features previous-pass-feedforward` 0.1210 / 0.434 mV
/// (on this 16-line scan the predictor has few lines to learn from; the
/// host's full scans are where it wins). The QEMU images' figures are in
/// the README. The bounds leave 1.17× margin (1.24× with the previous
/// pass) and fail when the feedforward never engages (0.330 / 0.788 mV),
/// when the bandwidth is 4× too low (λ = 5 s⁻¹: 0.245 / 0.671 mV), and by
/// far when the loop is unstable (`Variant::PllModelTooSlow`: ≈ 1.7 V
/// RMS, the loop leaves the
/// dip). Both are a small fraction of the dip width w⁻ = 22 mV.
pub const BOUNDS: Bounds = Bounds {
    vb_rms: 0.15e-3,
    vb_max: 0.6e-3,
};

/// What one run recorded.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct RunRecord {
    /// Number of samples (SysTick ticks) run.
    pub ticks: u32,
    /// FPGAIO CLK100HZ at the first tick.
    pub clk100_start: u32,
    /// FPGAIO CLK100HZ at the last tick.
    pub clk100_end: u32,
    /// Longest SysTick handler in SysTick counts (25 MHz virtual clock).
    pub max_tick_counts: u32,
    /// Latched controller faults at the end (bits of `sqdm_core::Faults`).
    pub faults: u8,
    /// Entries of the sample loop into SafeHold (converter error, fault,
    /// overrun policy).
    pub holds: u32,
    /// Overruns the sample loop counted (SysTick pending again at the end
    /// of a tick).
    pub overruns: u32,
    /// Vb image − EXPECTED_VB (checked).
    pub vb: MapError,
    /// Φ* image − PHI_MEAN (reported).
    pub phi: MapError,
}

/// Which checks failed (all `false` = pass).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Verdict {
    /// Not exactly `TOTAL_SAMPLES` ticks ran.
    pub tick_count: bool,
    /// Virtual time between first and last tick (FPGAIO 100 Hz counter)
    /// differs from `(TOTAL_SAMPLES − 1)·Ts` by more than one 10 ms count.
    pub timing: bool,
    /// A tick took longer than one sample period.
    pub overrun: bool,
    /// The controller latched a fault or the loop entered SafeHold.
    pub faults: bool,
    /// Vb image RMS error above bound (or NaN).
    pub vb_rms: bool,
    /// Vb image max error above bound (or NaN).
    pub vb_max: bool,
}

impl Verdict {
    /// `true` if every check passed.
    pub fn passed(&self) -> bool {
        !(self.tick_count
            || self.timing
            || self.overrun
            || self.faults
            || self.vb_rms
            || self.vb_max)
    }
}

/// Judges a run against `b`.
pub fn evaluate(r: &RunRecord, b: &Bounds) -> Verdict {
    let expect_cs = ((TOTAL_SAMPLES - 1) as u64 * TS_US as u64 / 10_000) as i64;
    let got_cs = r.clk100_end.wrapping_sub(r.clk100_start) as i64;
    Verdict {
        tick_count: r.ticks != TOTAL_SAMPLES,
        timing: (got_cs - expect_cs).abs() > 1,
        overrun: r.max_tick_counts > mps2::systick_reload(TS_US) || r.overruns != 0,
        faults: r.faults != 0 || r.holds != 0,
        vb_rms: !within(r.vb.rms, b.vb_rms),
        vb_max: !within(r.vb.max, b.vb_max),
    }
}

/// `0 <= x <= bound`; false for NaN (a NaN image must fail the check).
fn within(x: f32, bound: f32) -> bool {
    matches!(
        x.partial_cmp(&bound),
        Some(core::cmp::Ordering::Less | core::cmp::Ordering::Equal)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> RunRecord {
        let ok = MapError {
            rms: 1e-4,
            max: 2e-4,
            mean: 0.0,
            worst: (0, 0),
        };
        RunRecord {
            ticks: TOTAL_SAMPLES,
            clk100_start: 3,
            clk100_end: 3 + (TOTAL_SAMPLES - 1) * TS_US / 10_000,
            max_tick_counts: 1000,
            faults: 0,
            holds: 0,
            overruns: 0,
            vb: ok,
            phi: ok,
        }
    }

    #[test]
    fn pass() {
        assert!(evaluate(&good(), &BOUNDS).passed());
    }

    #[test]
    fn each_failure_is_seen() {
        let b = &BOUNDS;
        let mut r = good();
        r.ticks -= 1;
        assert!(evaluate(&r, b).tick_count);
        let mut r = good();
        r.clk100_end += 2 * (TOTAL_SAMPLES - 1) * TS_US / 10_000;
        assert!(evaluate(&r, b).timing);
        let mut r = good();
        r.max_tick_counts = 200_000;
        assert!(evaluate(&r, b).overrun);
        let mut r = good();
        r.overruns = 1;
        assert!(evaluate(&r, b).overrun);
        let mut r = good();
        r.faults = 1;
        assert!(evaluate(&r, b).faults);
        let mut r = good();
        r.holds = 1;
        assert!(evaluate(&r, b).faults);
        let mut r = good();
        r.vb.rms = f32::NAN;
        assert!(evaluate(&r, b).vb_rms);
        let mut r = good();
        r.vb.max = 1.0;
        assert!(evaluate(&r, b).vb_max);
        let mut r = good();
        r.vb.max = f32::INFINITY;
        assert!(evaluate(&r, b).vb_max);
        // The Φ* figures are reported, not checked.
        let mut r = good();
        r.phi.rms = 1.0;
        assert!(evaluate(&r, b).passed());
    }

    #[test]
    fn map_error_statistics() {
        let e = [[1.0f32; PIXELS]; LINES];
        let mut g = e;
        g[3][5] = 1.5;
        let m = map_error(&g, &e);
        assert_eq!(m.worst, (5, 3));
        assert!((m.max - 0.5).abs() < 1e-6);
        let n = (PIXELS * LINES) as f32;
        assert!((m.rms - (0.25f32 / n).sqrt()).abs() < 1e-6);
        g[0][0] = f32::NAN;
        assert!(map_error(&g, &e).rms.is_nan());
    }
}
