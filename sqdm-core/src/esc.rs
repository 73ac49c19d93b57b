//! Extremum seeking control (Sec. III-A).
//!
//! ```text
//! Vb_mod ──► plant (spectrum → PLL) ──► Δf ──► HP ──► × ref ──► LP ──► ξ2 ──► −g·ξ2 ──► ∫ ──► Vb
//!   ▲                                        sin(θn+φ)                                     │
//!   └──────────────────────── + a_d·sin(θn) ◄──────────────────────────────────────────────┘
//! ```
//!
//! # Conventions (and the mapping from the paper's Tab. III)
//!
//! With the dither `a_d·sin(ω_d t)` and the unit reference `sin(ω_d t + φ)`,
//! the demodulated, low-passed signal tends to `ξ2 = (a_d/2)·|G|·Δf′`, where
//! `G = G_PLL·G_HP` at ω_d. The core defines the **gradient estimate**
//! `ĝ = 2·ξ2/(a_d·|G|)` (Hz/V, → Δf′) and the descent law
//!
//! ```text
//! dVb/dt = −k · ĝ,      k > 0 (V²·Hz⁻¹·s⁻¹)
//! ```
//!
//! so near a minimum the loop is first order with rate `k·Δf″` (s⁻¹). This
//! is eq. (compGain): `K_ESC = k/|G|` applied to the gradient normalised by
//! `K = −2/a_d²` of the paper's block diagram. The text asks for `k > 0`;
//! Tab. III lists `k = −5·10⁻⁵` (negative dip) and `−6·10⁻⁵` (positive),
//! the sign folded in with the minus of `K`. **The core's `k` is the
//! table's magnitude: `k_core = −k_table`.** A negative `k` would climb
//! the dip and is rejected.
//!
//! # Compensation
//!
//! φ and |G| are computed from the discrete responses that actually run: the
//! PLL as the step-invariant first-order section *including the one-sample
//! delay* between a DAC write and the ADC read that sees it, and the
//! high-pass section of this controller. The paper writes
//! `G_PLL = 1/(jω+ω_PLL)`, which has the same phase but a magnitude
//! ω_PLL times smaller than the unity-DC-gain PLL; [`GainCompensation`]
//! chooses the reading.

use crate::dither::{Oscillator, OscillatorState};
use crate::error::{Guideline, Guidelines, ParamError};
use crate::filter::FirstOrder;
use crate::num::{coefficient, Real};
use crate::spectrum::Dip;

/// Which PLL model the gain compensation of eq. (compGain) divides by.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum GainCompensation {
    /// The unity-DC-gain PLL ω_PLL/(jω+ω_PLL) (physically right): the loop
    /// rate is `k·Δf″`.
    #[default]
    UnityPll,
    /// The paper's formula taken literally, G_PLL = 1/(jω+ω_PLL): the loop
    /// runs ω_PLL (in s⁻¹) times faster than `k·Δf″`.
    PaperLiteral,
}

/// ESC parameters (units in the field docs).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct EscParams {
    /// Dither amplitude a_d, V (paper: 1 mV).
    pub dither_amplitude: f32,
    /// Dither angular frequency ω_d, rad/s (paper: 4·ω_PLL).
    pub dither_omega: f32,
    /// Demodulation low-pass cut-off ω_L, rad/s (paper: 0.2·ω_d).
    pub lowpass_omega: f32,
    /// High-pass cut-off ω_H, rad/s (paper: 3·ω_d).
    pub highpass_omega: f32,
    /// Descent gain k, V²/(Hz·s): dVb/dt = −k·Δf′ (positive; see module docs
    /// for the mapping from Tab. III).
    pub gain: f32,
    /// PLL bandwidth ω_PLL assumed by the compensation, rad/s.
    pub pll_omega: f32,
    /// Which PLL model the compensation uses.
    pub compensation: GainCompensation,
}

impl EscParams {
    /// Tab. III for `dip`, with ω_PLL = 10 s⁻¹ and `k_core = −k_table`.
    pub const fn paper(dip: Dip) -> Self {
        let pll = 10.0;
        let wd = 4.0 * pll;
        Self {
            dither_amplitude: 1e-3,
            dither_omega: wd,
            lowpass_omega: 0.2 * wd,
            highpass_omega: 3.0 * wd,
            gain: match dip {
                Dip::Negative => 5e-5,
                Dip::Positive => 6e-5,
            },
            pll_omega: pll,
            compensation: GainCompensation::UnityPll,
        }
    }

    /// The paper's guidelines (Sec. III-A) this set does not follow, for a
    /// dip of width `dip_width` (V) sampled every `ts` (s).
    pub fn guidelines(&self, dip_width: f32, ts: f32) -> Guidelines {
        let mut g = Guidelines::default();
        let wd = self.dither_omega;
        if self.dither_amplitude > dip_width {
            g.insert(Guideline::DitherWiderThanDip);
        }
        if wd < 2.0 * self.pll_omega || wd > 10.0 * self.pll_omega {
            g.insert(Guideline::DitherFrequencyOutsidePllBand);
        }
        if self.highpass_omega < 0.5 * wd {
            g.insert(Guideline::HighPassTooLow);
        }
        if self.lowpass_omega < 0.1 * wd || self.lowpass_omega > 0.5 * wd {
            g.insert(Guideline::LowPassOutsideBand);
        }
        if wd * ts > core::f32::consts::TAU / 10.0 {
            g.insert(Guideline::DitherNearNyquist);
        }
        g
    }
}

/// ESC configuration in the loop's numeric type (build with [`Esc::new`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Esc<T> {
    oscillator: Oscillator<T>,
    highpass: FirstOrder<T>,
    lowpass: FirstOrder<T>,
    amplitude: T,
    /// Per-sample integrator gain: ΔVb = −step_gain·ξ2.
    step_gain: T,
    /// ĝ = gradient_scale·ξ2.
    gradient_scale: T,
    phase: f32,
    plant_gain: f32,
    rate_per_curvature: f32,
    params: EscParams,
}

/// ESC running state.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EscState<T> {
    oscillator: OscillatorState<T>,
    highpass: T,
    lowpass: T,
    primed: bool,
}

impl<T: Real> EscState<T> {
    /// A fresh state; the high-pass is primed with the first sample it sees,
    /// so the start does not kick the integrator.
    pub fn new() -> Self {
        Self {
            oscillator: OscillatorState::new(),
            highpass: T::ZERO,
            lowpass: T::ZERO,
            primed: false,
        }
    }

    /// Forget the filter history (the next sample re-primes the high-pass);
    /// used after a fault hold, when the held samples say nothing about the
    /// gradient.
    pub fn reprime(&mut self) {
        self.primed = false;
        self.lowpass = T::ZERO;
    }
}

impl<T: Real> Default for EscState<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// What one ESC step produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct EscStep<T> {
    /// Increment of the bias integrator, V.
    pub dvb: T,
    /// Dither to add to the bias written this sample, V.
    pub dither: T,
    /// Gradient estimate ĝ, Hz/V.
    pub gradient: T,
}

impl<T: Real> Esc<T> {
    /// Builds the ESC for sample period `ts` (s), validating every field.
    ///
    /// Besides the ranges, the derived per-sample quantities must fit the
    /// numeric type `T` ([`crate::Problem::NotRepresentable`] otherwise):
    /// the per-sample gain `k·Ts·2/(a_d·|G|)` (reported as `esc.gain`) and
    /// the gradient scale `2/(a_d·|G|)` (reported as
    /// `esc.dither_amplitude`).
    pub fn new(params: &EscParams, ts: f32) -> Result<Self, ParamError> {
        ParamError::check("esc.dither_amplitude", params.dither_amplitude, 1e-6, 1.0)?;
        ParamError::check("esc.pll_omega", params.pll_omega, 1e-3, 1e5)?;
        if !(params.gain.is_finite() && params.gain > 0.0 && params.gain <= 100.0) {
            return Err(ParamError::range("esc.gain", params.gain, 1e-12, 100.0));
        }
        let highpass = FirstOrder::new("esc.highpass_omega", params.highpass_omega, ts)?;
        let lowpass = FirstOrder::new("esc.lowpass_omega", params.lowpass_omega, ts)?;
        // Phase and gain of what the dither passes through before the
        // demodulator: PLL (with the loop's one-sample delay) and high-pass.
        let pll = FirstOrder::<f32>::new("esc.pll_omega", params.pll_omega, ts)?;
        let wd = params.dither_omega as f64;
        let g = pll.response(wd) * highpass.highpass_response(wd);
        let phase = g.arg() as f32;
        let plant_gain = g.norm() as f32;
        let oscillator = Oscillator::new(params.dither_omega, ts, phase)?;
        let rate_scale = match params.compensation {
            GainCompensation::UnityPll => 1.0,
            GainCompensation::PaperLiteral => params.pll_omega,
        };
        let gradient_scale = 2.0 / (params.dither_amplitude * plant_gain);
        let step_gain = params.gain * rate_scale * ts * gradient_scale;
        let a = params.dither_amplitude;
        Ok(Self {
            oscillator,
            highpass,
            lowpass,
            amplitude: coefficient("esc.dither_amplitude", a, a)?,
            step_gain: coefficient("esc.gain", params.gain, step_gain)?,
            gradient_scale: coefficient("esc.dither_amplitude", a, gradient_scale)?,
            phase,
            plant_gain,
            rate_per_curvature: params.gain * rate_scale,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &EscParams {
        &self.params
    }

    /// The compensated phase φ = arg(G_PLL·G_HP) at ω_d, rad.
    pub fn phase(&self) -> f32 {
        self.phase
    }

    /// |G_PLL·G_HP| at ω_d (unity-gain PLL).
    pub fn plant_gain(&self) -> f32 {
        self.plant_gain
    }

    /// Linearised loop rate near a minimum of curvature `curvature` (Hz/V²),
    /// in s⁻¹: `k·Δf″` (times ω_PLL in [`GainCompensation::PaperLiteral`]).
    pub fn loop_rate(&self, curvature: f32) -> f32 {
        self.rate_per_curvature * curvature
    }

    /// The dither amplitude a_d (V).
    pub fn amplitude(&self) -> T {
        self.amplitude
    }

    /// Checks the loop rate against the averaging the ESC relies on: rate
    /// at most a tenth of ω_L. Returns the guideline if broken.
    pub fn check_rate(&self, curvature: f32) -> Option<Guideline> {
        (self.loop_rate(curvature) > 0.1 * self.params.lowpass_omega)
            .then_some(Guideline::LoopFasterThanAveraging)
    }

    /// One sample: `delta_f` is the Δf measured now (it responds to the
    /// bias written at the previous sample).
    #[inline]
    pub fn step(&self, state: &mut EscState<T>, delta_f: T) -> EscStep<T> {
        if !state.primed {
            // Start the high-pass at the current level: no start transient.
            state.highpass = delta_f;
            state.primed = true;
        }
        let hp = self.highpass.highpass(&mut state.highpass, delta_f);
        let reference = self.oscillator.reference(&state.oscillator);
        let xi2 = self.lowpass.lowpass(&mut state.lowpass, hp * reference);
        let dither = self.amplitude * state.oscillator.sin();
        self.oscillator.advance(&mut state.oscillator);
        EscStep {
            dvb: -(self.step_gain * xi2),
            dither,
            gradient: self.gradient_scale * xi2,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paper_parameters_build_and_follow_guidelines() {
        for dip in [Dip::Negative, Dip::Positive] {
            let p = EscParams::paper(dip);
            let esc = Esc::<f32>::new(&p, 5e-3).unwrap();
            assert!(p.guidelines(0.022, 5e-3).is_empty());
            // Unity PLL at 4·ω_PLL: |G_PLL| = 1/√17 = 0.2425; HP at ω_H = 3ω_d:
            // |G_HP| = 1/√10 = 0.316 (continuous values; the sampled sections
            // differ by the hold delay and e^{ω_H·Ts/2}).
            assert!((esc.plant_gain() - 0.2425 * 0.316 * (0.3f32).exp()).abs() < 0.01);
        }
    }

    #[test]
    fn rejects_bad_fields_by_name() {
        let mut p = EscParams::paper(Dip::Negative);
        p.gain = -5e-5;
        assert_eq!(Esc::<f32>::new(&p, 5e-3).unwrap_err().field, "esc.gain");
        let mut p = EscParams::paper(Dip::Negative);
        p.dither_amplitude = 0.0;
        assert_eq!(
            Esc::<f32>::new(&p, 5e-3).unwrap_err().field,
            "esc.dither_amplitude"
        );
        let mut p = EscParams::paper(Dip::Negative);
        p.lowpass_omega = f32::INFINITY;
        assert_eq!(
            Esc::<f32>::new(&p, 5e-3).unwrap_err().field,
            "esc.lowpass_omega"
        );
        let mut p = EscParams::paper(Dip::Negative);
        p.dither_omega = 1000.0;
        assert_eq!(
            Esc::<f32>::new(&p, 5e-3).unwrap_err().field,
            "esc.dither_omega"
        );
    }

    #[test]
    fn guidelines_flag_each_rule() {
        let mut p = EscParams::paper(Dip::Negative);
        p.dither_amplitude = 0.05;
        p.dither_omega = 150.0;
        p.highpass_omega = 10.0;
        p.lowpass_omega = 100.0;
        let g = p.guidelines(0.022, 5e-3);
        for rule in [
            Guideline::DitherWiderThanDip,
            Guideline::DitherFrequencyOutsidePllBand,
            Guideline::HighPassTooLow,
            Guideline::LowPassOutsideBand,
            Guideline::DitherNearNyquist,
        ] {
            assert!(g.contains(rule), "{rule:?}");
        }
    }

    #[test]
    fn gradient_estimate_is_unbiased_on_a_linear_slope() {
        // Plant: Δf = s·Vb through the discrete PLL with its delay, fixed
        // Vb. The gradient estimate must converge to s.
        let p = EscParams::paper(Dip::Negative);
        let ts = 5e-3;
        let esc = Esc::<f32>::new(&p, ts).unwrap();
        let pll = FirstOrder::<f32>::new("pll", 10.0, ts).unwrap();
        let slope = 37.0f32;
        let vb = 0.2f32;
        let mut pll_state = slope * vb;
        let mut st = EscState::new();
        // Average over whole dither periods (the 2ω_d ripple of the product
        // is only attenuated ~10x by the low-pass, by design).
        let period = 2.0 * core::f32::consts::PI / (p.dither_omega * ts);
        let count = (period * 10.0).round() as usize;
        let mut g = 0.0f64;
        for n in 0..4000 + count {
            let df = pll_state;
            let out = esc.step(&mut st, df);
            if n >= 4000 {
                g += out.gradient as f64 / count as f64;
            }
            pll.lowpass(&mut pll_state, slope * (vb + out.dither));
        }
        let g = g as f32;
        assert!((g - slope).abs() < 0.02 * slope, "gradient {g} vs {slope}");
    }
}
