//! The loop configuration the firmware runs: sample period, plant,
//! controller parameters, and the deliberately broken variants.
//!
//! Also compiled into `fw-common/build.rs` (by `#[path]`), which
//! precomputes the expected image from [`controller_params`]`(Variant::Nominal)`,
//! [`operating_point`], [`scan_params`] and [`plant_params`]: only
//! `sqdm_core::`, `sqdm_hal::` and `super::geometry` paths here, no `crate::`.
//!
//! The law is sqdm's **tracker** (`FeedbackParams::default_for("tracker",
//! DIP, TS)`: background removal, a PI whose zero cancels the PLL pole,
//! the adaptive bandwidth of 8 … 32 s⁻¹, dip-loss recovery), and the loop starts at
//! `ControllerParams::operating_point`, the one start-bias function of
//! sqdm-core (never a `match` on the law here).

use super::geometry::{LINES, LINE_ANGSTROM, MAP_COLUMNS, SAMPLES_PER_PASS};
use sqdm_core::{
    ControllerParams, Dip, DipPositions, FeedbackParams, FeedforwardParams, FeedforwardSource,
    LimitParams, OperatingPoint, ParamError, PlantParams, SpectrumModel, TrackerParams,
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
/// Where the feedforward predicts from: the law's own source, as the host
/// and sqdm-hal's `BoardParams::new` choose it
/// (`FeedbackParams::default_feedforward_source`: the multi-line predictor
/// for the tracker); with the `previous-pass-feedforward` feature the
/// previous pass, the tracker's default before the predictor, so its
/// instruction counts and figures stay comparable (`run-qemu.sh` runs
/// both).
pub fn feedforward_source(feedback: &FeedbackParams) -> FeedforwardSource {
    if cfg!(feature = "previous-pass-feedforward") {
        FeedforwardSource::PreviousPass
    } else {
        feedback.default_feedforward_source()
    }
}
/// The ARMv6-M image's `FeedforwardParams::turn_bins_per_sample`: its
/// `Fx` pass turn does 64-bit soft divisions and products, about 2.2 k
/// instructions per bin, twice that with the multi-line predictor, so the
/// 64 bins at once took 142 k instructions in one sample (and with the
/// predictor more than the 312 k of a 5 ms sample of the emulated 25 MHz
/// core: 28 overruns). 16 bins per sample keep every sample's loop below
/// 81 k; the turn then ends 4 samples (8 with the predictor) into the next
/// pass of 1 600. The M4F images run `f32` and turn at once.
pub const ARMV6M_TURN_BINS_PER_SAMPLE: u16 = 16;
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

/// The PLL bandwidth ω_PLL the tracker of [`Variant::PllModelTooSlow`]
/// assumes, rad/s: 40× below the plant's 10 s⁻¹.
pub const BROKEN_PLL_OMEGA: f32 = 0.25;

/// The operating point of [`Variant::OuterSlope`], dip widths: the nominal
/// 0.7 with the wrong sign for the negative dip.
pub const OUTER_SLOPE_OFFSET_WIDTHS: f32 = -0.7;

/// Which parameter set to run.
// (defmt::Format is implemented in lib.rs: this file is also compiled into
// build.rs, which has the features but not the defmt crate.)
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Variant {
    /// The tracker for the negative dip at its defaults
    /// (`FeedbackParams::default_for("tracker", DIP, TS)`: steepest point,
    /// adaptive λ = 8 … 32 s⁻¹, ω_PLL = 10 s⁻¹), feedforward one bin per map cell from
    /// the tracker's own source (the multi-line predictor; see
    /// [`feedforward_source`]), engaging after the first line.
    Nominal,
    /// The tracker told that the PLL bandwidth is ω_PLL = 0.25 s⁻¹
    /// ([`BROKEN_PLL_OMEGA`], the plant's is 10 s⁻¹), closed-loop bandwidth
    /// the nominal bandwidth: accepted by `TwoDof::new` (ω_PLL only has to
    /// lie below Nyquist), but unstable.
    ///
    /// No closed-loop bandwidth λ alone can do this: with the PI zero on
    /// the PLL pole the linearised loop (plant PLL b/(z − a), a = e^(−ω·Ts);
    /// the tracker's PLL model of the background, one sample later; dip
    /// slope S = 42.7 Hz/V and background slope 3.9 Hz/V at the operating
    /// point) is stable up to λ ≈ 330 s⁻¹, and `TwoDof::new` accepts
    /// λ ≤ 0.2/Ts = 40 s⁻¹ (measured: λ = 5…40 all pass the check).
    /// The PI's proportional gain is kp = λ/(S·ω_PLL), so a PLL model that
    /// is too slow raises it: the characteristic polynomial (degree 4) gets
    /// a real root through z = −1 at ω_PLL = 0.549 s⁻¹ (λ/ω_PLL = 36.4), a
    /// period-two oscillation. At 0.25 s⁻¹ that root is −3.31: the
    /// oscillation grows ×3.3 per sample, the bias leaves the dip, the Δf
    /// channel saturates and the loop enters SafeHold (measured on the host:
    /// Vb error ≈ 1.7 V RMS). Between 0.55 and ≈ 1.2 s⁻¹ the linear loop is
    /// stable but kp amplifies the 0.03 Hz noise to 14–26 mV per sample, a
    /// dip width: the loop is knocked off the dip too (measured at 1.0 and
    /// 1.2 s⁻¹); at 1.5–2 s⁻¹ it rings at the slew limit with 0.8–1.8 mV RMS
    /// — failing too, but too subtle for a demonstration.
    PllModelTooSlow,
    /// The operating point on the dip's outer slope
    /// ([`OUTER_SLOPE_OFFSET_WIDTHS`]): `TwoDof::new` rejects it
    /// (`tracker.offset_widths`, `Problem::OuterSlope`). The firmware must
    /// end the run as a failure (exit 1), not panic.
    OuterSlope,
}

/// The plant (emulated microscope): Tab. I spectrum, ω_PLL = 10 s⁻¹,
/// σ = 0.03 Hz white noise (the paper's simulation plant).
pub const fn plant_params() -> PlantParams {
    PlantParams::paper()
}

/// The spectrum model the controller is built on: the plant's own spectrum
/// (the emulated microscope is Tab. I, so this is the exact fit) with the
/// dips at the first sample.
pub const fn spectrum_model(first: DipPositions) -> SpectrumModel {
    SpectrumModel {
        spectrum: plant_params().spectrum,
        dips: first,
    }
}

/// The nominal tracker's parameters (the defaults of sqdm-core).
fn nominal_tracker() -> TrackerParams {
    match FeedbackParams::default_for("tracker", DIP, TS) {
        Some(FeedbackParams::Tracker(t)) => t,
        // "tracker" is one of FeedbackParams::NAMES; this arm only keeps
        // the function total.
        _ => TrackerParams::adaptive(DIP, TS),
    }
}

/// The controller parameters of `variant`.
pub fn controller_params(variant: Variant) -> ControllerParams {
    let nominal = nominal_tracker();
    let tracker = match variant {
        Variant::Nominal => nominal,
        Variant::PllModelTooSlow => TrackerParams {
            pll_omega: BROKEN_PLL_OMEGA,
            ..nominal
        },
        Variant::OuterSlope => TrackerParams {
            offset_widths: OUTER_SLOPE_OFFSET_WIDTHS,
            ..nominal
        },
    };
    let feedback = FeedbackParams::Tracker(tracker);
    ControllerParams {
        ts: TS,
        dip: DIP,
        feedback,
        feedforward: FeedforwardParams {
            source: feedforward_source(&feedback),
            ..FeedforwardParams::per_pixel(LINE_ANGSTROM, FF_BINS as u16, FF_WINDOW)
        },
        limits: LimitParams {
            vb_min: BIAS_LIMITS_V.0,
            vb_max: BIAS_LIMITS_V.1,
            ..LimitParams::default_limits()
        },
    }
}

/// Where the loop of `params` starts and what its bias stands for, with
/// the dips at `first` (the first sample): sqdm-core's
/// `ControllerParams::operating_point` on [`spectrum_model`]. The firmware
/// starts there; `build.rs` derives the expected image from it.
pub fn operating_point(
    params: &ControllerParams,
    first: DipPositions,
) -> Result<OperatingPoint, ParamError> {
    let model = spectrum_model(first);
    params.operating_point(&model.build()?, model.dips)
}
