//! The loop configuration the firmware runs: sample period, plant,
//! controller parameters, and the deliberately broken variants.
//!
//! Also compiled into `fw-common/build.rs` (by `#[path]`), which
//! precomputes the expected image from [`controller_params`]`(Variant::Nominal)`,
//! [`scan_params`] and [`plant_params`]: only `sqdm_core::`, `sqdm_hal::`
//! and `super::geometry` paths here, no `crate::`.

use super::geometry::{LINES, LINE_ANGSTROM, MAP_COLUMNS, SAMPLES_PER_PASS};
use sqdm_core::{
    ControllerParams, Dip, FeedbackParams, FeedforwardParams, FeedforwardSource, LimitParams,
    PlantParams, StcParams,
};
use sqdm_hal::emulation::ScanParams;

/// Sample period in microseconds (Ts = 5 ms, 200 Hz; the paper's Ts).
pub const TS_US: u32 = 5_000;
/// Sample period, s.
pub const TS: f32 = TS_US as f32 * 1e-6;
/// The dip the loop tracks.
pub const DIP: Dip = Dip::Negative;
/// Feedforward bins per line (one per map cell, 4 per image pixel) = the
/// buffer capacity `N`.
pub const FF_BINS: usize = MAP_COLUMNS;
/// Moving-mean window of the feedforward smoother, bins (odd).
pub const FF_WINDOW: u16 = 5;
/// Noise seed of the emulated microscope (fixed: runs are reproducible).
pub const PLANT_SEED: u64 = 0x5d0d_2024;
/// Lowest and highest bias the controller may output (its clamp), V; the
/// emulated front end's safe window is the same.
pub const BIAS_LIMITS_V: (f32, f32) = (-5.0, 5.0);
/// Hysteresis of the pass detector on the measured x, Å (the scan moves
/// 0.1 Å per sample; the emulated x has only ADC quantisation as noise).
pub const LINE_HYSTERESIS_ANGSTROM: f32 = 0.5;
/// PLL output calibration of the emulated Δf channel: 2 Hz/V, no offset
/// (±10.24 V ADC span = ±20.48 Hz; LSB 0.6 mHz, well below the 30 mHz noise).
pub const DELTA_F_HZ_PER_VOLT: f32 = 2.0;
/// Scan monitor calibration of both emulated axes: 20 Å/V, no offset
/// (LSB 6.25 mÅ).
pub const POSITION_ANGSTROM_PER_VOLT: f32 = 20.0;

/// The raster: [`MAP_COLUMNS`] map cells per line, [`LINES`] lines, one pass
/// of [`SAMPLES_PER_PASS`] samples, constant speed.
pub fn scan_params() -> ScanParams {
    ScanParams::new(
        LINE_ANGSTROM,
        MAP_COLUMNS as u16,
        LINES as u16,
        SAMPLES_PER_PASS as f32 * TS,
    )
}

/// How much too high [`Variant::GainTooHigh`]'s STC gain is.
pub const GAIN_TOO_HIGH_FACTOR: f32 = 1000.0;

/// Which parameter set to run.
// (defmt::Format is implemented in lib.rs: this file is also compiled into
// build.rs, which has the features but not the defmt crate.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// Tab. III STC for the negative dip, feedforward from the mean of the
    /// last forward and backward pass (`BothPasses`).
    Nominal,
    /// K_STC 1000× Tab. III (40 V/(Hz·s)): accepted by `TwoDof::new` (the
    /// sign is right, |K| ≤ 100), but unstable. Linearised at the operating
    /// point (slope s = Δf′, PLL step-invariant coefficient a, one sample of
    /// delay) the loop's characteristic polynomial is
    /// `z² − (2 − a)·z + (1 − a) + a·K·Ts·s`, stable iff `K·Ts·s < 1`;
    /// Tab. III gives 0.0084, this set 8.4: the oscillation grows until the
    /// bias leaves the dip, and the image self-check fails by far.
    /// (100× is still stable, 0.84; 300×, 2.5, settles into a limit cycle
    /// whose pixel means are nearly right — too subtle for a demo failure.)
    GainTooHigh,
    /// K_STC with the wrong sign for the dip's inner slope: `TwoDof::new`
    /// rejects it (`WrongGainSign`). The firmware must end the run as a
    /// failure (exit 1), not panic.
    WrongSign,
}

/// The plant (emulated microscope): Tab. I spectrum, ω_PLL = 10 s⁻¹,
/// σ = 0.03 Hz white noise (the paper's simulation plant).
pub const fn plant_params() -> PlantParams {
    PlantParams::paper()
}

/// The controller parameters of `variant`.
pub fn controller_params(variant: Variant) -> ControllerParams {
    let nominal = StcParams::paper(DIP);
    let stc = match variant {
        Variant::Nominal => nominal,
        Variant::GainTooHigh => StcParams {
            gain: nominal.gain * GAIN_TOO_HIGH_FACTOR,
            ..nominal
        },
        Variant::WrongSign => StcParams {
            gain: -nominal.gain,
            ..nominal
        },
    };
    ControllerParams {
        ts: TS,
        dip: DIP,
        feedback: FeedbackParams::Stc(stc),
        feedforward: FeedforwardParams {
            x_start: 0.0,
            x_end: LINE_ANGSTROM,
            bins: FF_BINS as u16,
            window: FF_WINDOW,
            source: FeedforwardSource::BothPasses,
        },
        limits: LimitParams {
            vb_min: BIAS_LIMITS_V.0,
            vb_max: BIAS_LIMITS_V.1,
            ..LimitParams::default_limits()
        },
    }
}
