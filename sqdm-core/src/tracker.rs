//! Dip tracking that survives real samples (beyond the paper).
//!
//! The paper's STC holds Δf at a fixed Δf_ref. When the potential moves the
//! dip by 0.1–0.2 V, the dip also slides along the background parabola
//! (≈ 3.9 Hz/V at V⁻): its level moves by ~0.5 Hz, the operating point
//! drifts along the slope, and for large moves Δf_ref is no longer reached
//! on the dip at all: the loop parks on the background, the dip is lost.
//! Two changes fix it:
//!
//! 1. **Background removal.** The fitted parabola `b(V) = c1V² + c2V + c3`
//!    is evaluated at the bias actually written, passed through the same
//!    PLL model the plant has (step-invariant first-order section, one
//!    sample delay), and subtracted from the measured Δf. What remains is
//!    the PLL-filtered dip term `D(Vb − V∓)` alone, so the operating point
//!    `Vb − V∓` is fixed by the dip shape and rides with the dip.
//! 2. **A PI whose zero cancels the PLL pole.** With `C(s) = Kp + Ki/s`,
//!    `Ki/Kp = ω_PLL`, the open loop is `Kp·S·ω_PLL/s` (S the dip slope at
//!    the operating point): a first-order closed loop whose bandwidth
//!    `λ = Ki·S` is chosen directly, instead of the second-order loop the
//!    PLL pole makes of a pure integrator.
//!
//! Per sample (velocity form, one integrator in [`crate::twodof`]):
//!
//! ```text
//! y  = Δf − PLL(b(Vb_written))          dip term, Hz
//! e  = y_ref − y
//! ΔVb = Ki·Ts·e + Kp·(e − e_prev)
//! ```
//!
//! The signal `y` also says whether the loop is on the dip at all: off the
//! dip it is ≈ 0 on either side. [`TrackerStep::off_dip`] flags that, and
//! the 2DOF controller re-acquires the dip from the feedforward prediction
//! (see [`crate::twodof`]).

use crate::error::{ParamError, Problem};
use crate::filter::FirstOrder;
use crate::num::{coefficient, level, Real};
use crate::spectrum::{Dip, DipPositions, Spectrum};

/// Tracker parameters (units in the field docs).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct TrackerParams {
    /// Operating point: offset from the dip minimum in dip widths, on the
    /// inner slope (positive for the negative dip, negative for the
    /// positive dip).
    pub offset_widths: f32,
    /// Closed-loop bandwidth λ, s⁻¹.
    pub bandwidth: f32,
    /// PLL bandwidth ω_PLL of the plant, rad/s (the PI zero and the
    /// background's PLL model).
    pub pll_omega: f32,
    /// Background removal on (off: the PI runs on the raw Δf, as the STC).
    pub remove_background: bool,
    /// Fraction of the dip depth below which |y| counts as "off the dip".
    pub off_dip_fraction: f32,
    /// Time off the dip after which the 2DOF loop re-acquires it, s
    /// (0: never). It must exceed the PLL's settling (≈ 3/ω_PLL), or a
    /// search step is judged before the PLL shows where it landed.
    pub recover_after_s: f32,
}

impl TrackerParams {
    /// Operating point at the steepest point of a Gaussian dip (1/√2 widths
    /// from its centre), bandwidth `bandwidth`, ω_PLL = 10 s⁻¹.
    pub const fn for_dip(dip: Dip, bandwidth: f32) -> Self {
        Self {
            offset_widths: match dip {
                Dip::Negative => 0.7,
                Dip::Positive => -0.7,
            },
            bandwidth,
            pll_omega: 10.0,
            remove_background: true,
            off_dip_fraction: 0.1,
            recover_after_s: 0.3,
        }
    }
}

/// Gain scheduling with scan speed: the closed-loop bandwidth λ (s⁻¹) for
/// a fast-axis speed in Å/s.
///
/// The tracking lag is speed/λ, but every unit of bandwidth lets more Δf
/// noise into Vb. Measured with the simulator (paper plant, σ = 0.03 Hz,
/// Ts = 5 ms, 3 Å pixels; `sqdm simulate --method sqdm --params FILE` with
/// the tracker bandwidth set): at 33 Å/s (2 h per map) λ = 10–14 s⁻¹ is best
/// on the smooth island but the 60 mV step needs 20; at 133 and 267 Å/s
/// (30 and 15 min) 20 is best and 28 already loses to noise and the
/// one-sample delay. So λ = 20 s⁻¹ from 33 Å/s up, and slower scans get
/// `λ = 20·(v / 33.3 Å/s)^¼` (less noise where the lag allows), within
/// 5…20 s⁻¹. Evaluated when a loop is built, not per sample.
pub fn bandwidth_for_speed(speed_angstrom_per_s: f32) -> f32 {
    if !(speed_angstrom_per_s.is_finite() && speed_angstrom_per_s > 0.0) {
        return 20.0;
    }
    let ratio = speed_angstrom_per_s / 33.3;
    (20.0 * libm::sqrtf(libm::sqrtf(ratio))).clamp(5.0, 20.0)
}

/// Tracker configuration in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tracker<T> {
    c1: T,
    c2: T,
    c3: T,
    pll: FirstOrder<T>,
    reference: T,
    /// Per-sample integral gain plus proportional gain: the increment is
    /// `pi_gain·e[n] − proportional_gain·e[n−1]` (= ki·Ts·e + kp·(e[n] − e[n−1])).
    pi_gain: T,
    proportional_gain: T,
    off_dip_level: T,
    width: T,
    inverse_slope: T,
    offset_t: T,
    slope: f32,
    operating_offset: f32,
    params: TrackerParams,
}

/// Tracker running state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerState<T> {
    background: T,
    bias: T,
    previous_error: T,
    error_valid: bool,
    primed: bool,
}

impl<T: Real> TrackerState<T> {
    /// A fresh state (primed by the first sample).
    pub fn new() -> Self {
        Self {
            background: T::ZERO,
            bias: T::ZERO,
            previous_error: T::ZERO,
            error_valid: false,
            primed: false,
        }
    }

    /// Forget the last error (after a hold or a jump of the bias), so the
    /// proportional term does not kick. The PLL models keep running: they
    /// follow the written bias, which is what the plant's PLL sees.
    pub fn reprime(&mut self) {
        self.error_valid = false;
    }
}

impl<T: Real> Default for TrackerState<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// What one tracker step produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerStep<T> {
    /// Increment of the bias integrator, V.
    pub dvb: T,
    /// Control error e = y_ref − y, Hz.
    pub error: T,
    /// The dip term is below the off-dip level: the loop is not on the dip.
    pub off_dip: bool,
    /// Model-based estimate of the dip parameter V∓ (PLL-filtered), V:
    /// `PLL(Vb) − offset − e/S`, the bias the PLL is responding to,
    /// corrected by what the measured error says about the distance to the
    /// operating point. Unlike Vb it carries no loop lag (only the PLL's).
    pub estimate: T,
}

impl<T: Real> Tracker<T> {
    /// Builds the tracker for `dip` on the (fitted) `spectrum`, with the
    /// dips at `dips` (the first pixel), at sample period `ts`.
    pub fn new(
        params: &TrackerParams,
        spectrum: &Spectrum,
        dip: Dip,
        dips: DipPositions,
        ts: f32,
    ) -> Result<Self, ParamError> {
        ParamError::check("tracker.offset_widths", params.offset_widths, -3.0, 3.0)?;
        if (params.offset_widths as f64) * dip.inner_sign() <= 0.0 {
            return Err(ParamError::new(
                "tracker.offset_widths",
                params.offset_widths,
                Problem::OuterSlope,
            ));
        }
        ParamError::check("tracker.bandwidth", params.bandwidth, 1e-3, 0.2 / ts)?;
        ParamError::check(
            "tracker.off_dip_fraction",
            params.off_dip_fraction,
            0.0,
            0.9,
        )?;
        let pll = FirstOrder::new("tracker.pll_omega", params.pll_omega, ts)?;
        let vmin = spectrum.dip_minimum(dip, dips)?;
        let w = spectrum.params().width(dip) as f64;
        let v_ref = vmin + params.offset_widths as f64 * w;
        let center = dips.get(dip) as f64;
        let (y_ref, slope, _) = if params.remove_background {
            spectrum.dip_terms(dip, v_ref, center)
        } else {
            spectrum.with_derivatives(v_ref, dips)
        };
        if slope * dip.inner_sign() <= 0.0 {
            return Err(ParamError::new(
                "tracker.offset_widths",
                params.offset_widths,
                Problem::OuterSlope,
            ));
        }
        let ki = params.bandwidth as f64 / slope;
        let kp = ki / params.pll_omega as f64;
        let p = spectrum.params();
        let (c1, c2, c3) = if params.remove_background {
            (p.c1, p.c2, p.c3)
        } else {
            (0.0, 0.0, 0.0)
        };
        let depth = p.depth(dip).abs();
        Ok(Self {
            c1: coefficient("spectrum.c1", c1, c1)?,
            c2: coefficient("spectrum.c2", c2, c2)?,
            c3: level("spectrum.c3", c3, c3)?,
            pll,
            reference: level("tracker.offset_widths", params.offset_widths, y_ref as f32)?,
            pi_gain: coefficient(
                "tracker.bandwidth",
                params.bandwidth,
                (ki * ts as f64 + kp) as f32,
            )?,
            proportional_gain: coefficient("tracker.bandwidth", params.bandwidth, kp as f32)?,
            off_dip_level: level(
                "tracker.off_dip_fraction",
                params.off_dip_fraction,
                params.off_dip_fraction * depth,
            )?,
            width: level(
                "spectrum.width",
                w as f32,
                w as f32 * dip.inner_sign() as f32,
            )?,
            inverse_slope: coefficient(
                "tracker.offset_widths",
                params.offset_widths,
                (1.0 / slope) as f32,
            )?,
            offset_t: level(
                "tracker.offset_widths",
                params.offset_widths,
                (v_ref - center) as f32,
            )?,
            slope: slope as f32,
            operating_offset: (v_ref - center) as f32,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// Slope of the tracked signal at the operating point, Hz/V.
    pub fn slope(&self) -> f32 {
        self.slope
    }

    /// The operating point relative to the dip parameter V∓, V: the image
    /// of the dip parameter is `Vb − operating_offset`.
    pub fn operating_offset(&self) -> f32 {
        self.operating_offset
    }

    /// The search step of the dip-loss recovery: one dip width towards the
    /// dip's inner side (+ for V⁻, − for V⁺), V. A loop that lost its dip
    /// ran off down the outer slope, so the dip lies on the inner side of
    /// where the bias ended up.
    pub fn search_step(&self) -> T {
        self.width
    }

    /// The background parabola at `v`.
    #[inline]
    fn background(&self, v: T) -> T {
        (self.c1 * v + self.c2) * v + self.c3
    }

    /// One sample: `delta_f` measured now, `vb_written` the bias the DAC
    /// held during the last period (what the PLL is responding to).
    #[inline]
    pub fn step(&self, state: &mut TrackerState<T>, delta_f: T, vb_written: T) -> TrackerStep<T> {
        let b = self.background(vb_written);
        if !state.primed {
            state.background = b;
            state.bias = vb_written;
            state.previous_error = T::ZERO;
        }
        let b_seen = self.pll.lowpass(&mut state.background, b);
        let vb_seen = self.pll.lowpass(&mut state.bias, vb_written);
        let y = delta_f - b_seen;
        // e = y_ref − y, with Δf entering last: the simulated loop waits for
        // this result every sample.
        let error = (self.reference + b_seen) - delta_f;
        state.primed = true;
        if !state.error_valid {
            state.previous_error = error;
            state.error_valid = true;
        }
        let dvb = self.pi_gain * error - self.proportional_gain * state.previous_error;
        state.previous_error = error;
        TrackerStep {
            dvb,
            error,
            off_dip: y.abs_val() < self.off_dip_level,
            // e = y_ref − y ≈ −S·(PLL(Vb) − V∓ − offset)  ⇒  V∓ ≈ PLL(Vb) − offset + e/S
            estimate: vb_seen - self.offset_t + error * self.inverse_slope,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{Plant, PlantParams};
    use crate::spectrum::SpectrumParams;

    /// Closed loop on the noise-free plant with the dip at `dips`.
    fn settle(dips: DipPositions, dip: Dip, remove_background: bool) -> f64 {
        let spectrum = Spectrum::paper();
        let mut p = TrackerParams::for_dip(dip, 10.0);
        p.remove_background = remove_background;
        let t = Tracker::<f32>::new(&p, &spectrum, dip, SpectrumParams::paper_positions(), 5e-3)
            .unwrap();
        let plant_p = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let v0 = dips.get(dip) + t.operating_offset();
        let mut plant = Plant::new(&plant_p, 5e-3, 1, v0, dips).unwrap();
        let mut st = TrackerState::new();
        let mut vb = v0;
        for _ in 0..4000 {
            let df = plant.measure();
            vb += t.step(&mut st, df, vb).dvb;
            plant.apply(vb, dips);
        }
        vb as f64 - dips.get(dip) as f64 - t.operating_offset() as f64
    }

    #[test]
    fn operating_point_rides_with_the_dip() {
        // Move the negative dip 0.2 V down the parabola: with background
        // removal the bias keeps its offset from the dip parameter; the
        // paper's fixed reference does not.
        let moved = DipPositions {
            v_neg: -1.5,
            v_pos: 4.3,
        };
        let with = settle(moved, Dip::Negative, true);
        let without = settle(moved, Dip::Negative, false);
        assert!(with.abs() < 1e-5, "with removal {with}");
        assert!(without.abs() > 1e-3, "without removal {without}");
        let home = settle(SpectrumParams::paper_positions(), Dip::Positive, true);
        assert!(home.abs() < 1e-5, "{home}");
    }

    #[test]
    fn closed_loop_rate_is_the_chosen_bandwidth() {
        // The PI zero cancels the PLL pole: a step response of rate λ.
        let spectrum = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        let lambda = 8.0f32;
        let t = Tracker::<f32>::new(
            &TrackerParams::for_dip(Dip::Negative, lambda),
            &spectrum,
            Dip::Negative,
            dips,
            5e-3,
        )
        .unwrap();
        let plant_p = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let target = dips.v_neg + t.operating_offset();
        let v0 = target + 1e-3;
        let mut plant = Plant::new(&plant_p, 5e-3, 1, v0, dips).unwrap();
        let mut st = TrackerState::new();
        let mut vb = v0;
        let mut errs = [0.0f64; 200];
        for e in errs.iter_mut() {
            let df = plant.measure();
            vb += t.step(&mut st, df, vb).dvb;
            plant.apply(vb, dips);
            *e = (vb - target) as f64;
        }
        // e(t) ≈ e0·exp(−λt): after 0.1 s and 0.2 s.
        let r1 = (errs[39] / errs[19]).ln() / -0.1;
        assert!((r1 / lambda as f64 - 1.0).abs() < 0.15, "rate {r1}");
    }

    #[test]
    fn bandwidth_schedule_is_monotonic_and_bounded() {
        assert_eq!(bandwidth_for_speed(33.3), 20.0);
        assert_eq!(bandwidth_for_speed(300.0), 20.0);
        let slow = bandwidth_for_speed(33.3 / 16.0);
        assert!((slow - 10.0).abs() < 1e-4, "{slow}");
        assert_eq!(bandwidth_for_speed(0.001), 5.0);
        assert_eq!(bandwidth_for_speed(f32::NAN), 20.0);
    }

    #[test]
    fn outer_slope_is_rejected() {
        let e = Tracker::<f32>::new(
            &TrackerParams::for_dip(Dip::Positive, 5.0),
            &Spectrum::paper(),
            Dip::Negative,
            SpectrumParams::paper_positions(),
            5e-3,
        )
        .unwrap_err();
        assert_eq!(
            (e.field, e.problem),
            ("tracker.offset_widths", Problem::OuterSlope)
        );
    }
}
