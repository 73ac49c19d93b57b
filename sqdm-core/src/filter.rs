//! First-order sections: low-pass ω/(s+ω) and high-pass s/(s+ω).
//!
//! # Discretisation: step invariance (zero-order hold)
//!
//! The continuous section is discretised so that its response to a held
//! (piecewise-constant) input is exact at the sample instants:
//!
//! ```text
//! a = exp(-ω·Ts),  b = 1 - a
//! low-pass   H_L(z) = b·z⁻¹ / (1 - a·z⁻¹)        y[n] = a·y[n-1] + b·x[n-1]
//! high-pass  H_H(z) = (1 - z⁻¹) / (1 - a·z⁻¹) = 1 - H_L(z)
//! ```
//!
//! Why this method:
//! * The plant's PLL sees the DAC output, which *is* held between samples,
//!   so the same section models the PLL exactly (including the one-sample
//!   delay between a DAC write and the ADC read that sees it).
//! * The step responses are exactly `1 - e^{-ωt}` and `e^{-ωt}` at
//!   `t = n·Ts`, for any `ω·Ts`: the section stays stable and correct from
//!   50 µs to 10 ms sample periods, where a forward-Euler section would go
//!   unstable for `ω·Ts > 2`.
//! * Low- and high-pass share one state (the high-pass is `x` minus the
//!   low-pass), one multiply-add per sample.
//!
//! The cost is a half-sample extra lag against the continuous section; the
//! exact discrete response [`FirstOrder::response`] is what the ESC uses
//! for its phase and gain compensation, so that lag is accounted for.

use crate::error::ParamError;
use crate::num::{coefficient, level, Real};
/// Complex numbers for the construction-time frequency responses.
pub type Complex = num_complex::Complex<f64>;

/// The design of a first-order section: corner frequency and sample period.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Corner {
    /// Corner (cut-off) angular frequency ω in rad/s.
    pub omega: f32,
    /// Sample period Ts in s.
    pub ts: f32,
}

/// Coefficients of a first-order section (the configuration; the state is
/// one value of `T` owned by the caller).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FirstOrder<T> {
    /// Pole `a = exp(-ω·Ts)`.
    a: T,
    /// `b = 1 - a`, computed as `-expm1(-ω·Ts)` so it keeps full relative
    /// precision when `ω·Ts` is small.
    b: T,
    corner: Corner,
}

/// Sample periods the core is specified for: 10 µs … 1 s (the issue asks for
/// 50 µs … 10 ms; the margin costs nothing).
pub const TS_RANGE: (f32, f32) = (1e-5, 1.0);

impl<T: Real> FirstOrder<T> {
    /// A section with corner `omega` (rad/s) at sample period `ts` (s).
    ///
    /// `field` names the parameter in the error (e.g. `esc.lowpass_omega`);
    /// a corner whose coefficient `b = 1 − e^{−ω·Ts}` the format `T` cannot
    /// hold to [`crate::num::COEFFICIENT_TOLERANCE`] is rejected with
    /// [`crate::Problem::NotRepresentable`].
    pub fn new(field: &'static str, omega: f32, ts: f32) -> Result<Self, ParamError> {
        ParamError::check("ts", ts, TS_RANGE.0, TS_RANGE.1)?;
        // Above Nyquist the "corner" is meaningless for a sampled section.
        let nyquist = core::f32::consts::PI / ts;
        ParamError::check(field, omega, 1e-6, nyquist)?;
        let x = (omega as f64) * (ts as f64);
        let b = -libm::expm1(-x);
        let a = libm::exp(-x);
        Ok(Self {
            a: level(field, omega, a as f32)?,
            // b sets the corner: it must keep its relative precision.
            b: coefficient(field, omega, b as f32)?,
            corner: Corner { omega, ts },
        })
    }

    /// A section with corner `omega` (rad/s) discretised by backward Euler,
    /// `b = ω·Ts/(1 + ω·Ts)`: its delay at low frequency is the continuous
    /// pole's, 1/ω, at every Ts (the step-invariant `b` of [`Self::new`]
    /// has (e^(ω·Ts) − 1)⁻¹·Ts, 0.58/ω at ω·Ts = 1), which is what a filter
    /// inside a loop designed in continuous time needs. Stable for any ω:
    /// a corner beyond Nyquist passes the input nearly unchanged.
    pub fn backward_euler(field: &'static str, omega: f32, ts: f32) -> Result<Self, ParamError> {
        ParamError::check("ts", ts, TS_RANGE.0, TS_RANGE.1)?;
        ParamError::check(field, omega, 1e-6, f32::MAX)?;
        let x = (omega as f64) * (ts as f64);
        Ok(Self {
            a: level(field, omega, (1.0 / (1.0 + x)) as f32)?,
            b: coefficient(field, omega, (x / (1.0 + x)) as f32)?,
            corner: Corner { omega, ts },
        })
    }

    /// The design this section was built from.
    pub fn corner(&self) -> Corner {
        self.corner
    }

    /// One low-pass step: returns `y[n]` and advances the state with `x[n]`.
    ///
    /// The state is the next output `y[n+1]`; start it at the expected
    /// initial value (e.g. the input's DC level) to avoid a start transient.
    #[inline]
    pub fn lowpass(&self, state: &mut T, x: T) -> T {
        let y = *state;
        *state = y + self.b * (x - y);
        y
    }

    /// One low-pass step that returns the advanced state, `y[n] = y[n−1] +
    /// b·(x[n] − y[n−1])`: the same pole and DC gain as [`Self::lowpass`]
    /// without its sample of delay (for a filter inside a feedback loop,
    /// where the delay would cost phase).
    #[inline]
    pub fn lowpass_current(&self, state: &mut T, x: T) -> T {
        let y = *state + self.b * (x - *state);
        *state = y;
        y
    }

    /// [`Self::lowpass`] of an input given in two parts, `x = early + late`,
    /// the caller passing `late` already multiplied by [`Self::input_gain`]:
    /// `a·y + b·early + (b·late)`, so that `late` enters with one addition
    /// (for an input whose last part is the end of a loop's critical path,
    /// as the plant's dip terms are). Equal to `lowpass` up to rounding;
    /// not exact at DC, so the controllers use `lowpass`.
    #[inline]
    pub fn lowpass_split(&self, state: &mut T, early: T, late_times_gain: T) -> T {
        let y = *state;
        *state = (self.a * y + self.b * early) + late_times_gain;
        y
    }

    /// The input gain `b = 1 − a` of the low-pass.
    pub fn input_gain(&self) -> T {
        self.b
    }

    /// One high-pass step: `x[n] - lowpass(x)[n]`.
    #[inline]
    pub fn highpass(&self, state: &mut T, x: T) -> T {
        x - self.lowpass(state, x)
    }

    /// Exact frequency response of the low-pass at angular frequency
    /// `omega` (rad/s): `b·e^{-jθ} / (1 - a·e^{-jθ})`, θ = ω·Ts.
    pub fn lowpass_response(&self, omega: f64) -> Complex {
        let (a, b) = self.coefficients_f64();
        let zinv = Complex::from_polar(1.0, -omega * self.corner.ts as f64);
        zinv.scale(b) / (Complex::new(1.0, 0.0) - zinv.scale(a))
    }

    /// Exact frequency response of the high-pass at `omega` (rad/s).
    pub fn highpass_response(&self, omega: f64) -> Complex {
        Complex::new(1.0, 0.0) - self.lowpass_response(omega)
    }

    /// Alias of [`Self::lowpass_response`] used where the section models a
    /// plant element (the PLL).
    pub fn response(&self, omega: f64) -> Complex {
        self.lowpass_response(omega)
    }

    fn coefficients_f64(&self) -> (f64, f64) {
        let x = self.corner.omega as f64 * self.corner.ts as f64;
        (libm::exp(-x), -libm::expm1(-x))
    }
}

/// The continuous-time low-pass ω_c/(jω+ω_c), for comparison and for the
/// paper-literal PLL model.
pub fn continuous_lowpass(omega_c: f64, omega: f64) -> Complex {
    Complex::new(omega_c, 0.0) / Complex::new(omega_c, omega)
}

/// The continuous-time high-pass jω/(jω+ω_c).
pub fn continuous_highpass(omega_c: f64, omega: f64) -> Complex {
    Complex::new(0.0, omega) / Complex::new(omega_c, omega)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn backward_euler_has_the_continuous_poles_delay() {
        // ω·Ts = 1: b = 1/2, and a ramp x[n] = n lags by exactly 1/ω in
        // steady state (the continuous first-order lag), where the
        // step-invariant section lags by 0.58/ω.
        let ts = 1e-3f32;
        let f = FirstOrder::<f32>::backward_euler("test", 1000.0, ts).unwrap();
        let mut y = 0.0f32;
        assert_eq!(f.lowpass_current(&mut y, 1.0), 0.5);
        let mut y = 0.0f32;
        let mut out = 0.0;
        for n in 1..=200 {
            out = f.lowpass_current(&mut y, n as f32);
        }
        assert!(
            (200.0 - out - 1.0).abs() < 1e-3,
            "lag {} samples",
            200.0 - out
        );
        // Stable beyond Nyquist (ω·Ts = 10): passes nearly unchanged.
        let fast = FirstOrder::<f32>::backward_euler("test", 10_000.0, ts).unwrap();
        let mut y = 0.0f32;
        assert!((fast.lowpass_current(&mut y, 1.0) - 10.0 / 11.0).abs() < 1e-6);
        assert!(FirstOrder::<f32>::backward_euler("test", -1.0, ts).is_err());
    }

    #[test]
    fn step_responses_match_continuous_exactly() {
        for &(omega, ts) in &[
            (8.0f32, 5e-3f32),
            (120.0, 5e-3),
            (10.0, 50e-6),
            (300.0, 10e-3),
        ] {
            let f = FirstOrder::<f32>::new("w", omega, ts).unwrap();
            let (mut lp, mut hp) = (0.0f32, 0.0f32);
            // The high-pass state is the low-pass of the input; the input was
            // zero before n = 0, so both states start at zero.
            for n in 0..2000 {
                let t = n as f64 * ts as f64;
                let y_lp = f.lowpass(&mut lp, 1.0);
                let y_hp = f.highpass(&mut hp, 1.0);
                let lp_exact = 1.0 - (-(omega as f64) * t).exp();
                let hp_exact = (-(omega as f64) * t).exp();
                assert!(
                    (y_lp as f64 - lp_exact).abs() < 2e-6,
                    "lp n={n} {y_lp} {lp_exact}"
                );
                assert!(
                    (y_hp as f64 - hp_exact).abs() < 2e-6,
                    "hp n={n} {y_hp} {hp_exact}"
                );
            }
        }
    }

    /// Measures gain and phase of a filter by driving it with a sampled sine
    /// and projecting the steady-state output on sin/cos (a second method,
    /// independent of the closed-form response).
    fn measure(f: &FirstOrder<f32>, omega: f64, high: bool) -> Complex {
        let ts = f.corner().ts as f64;
        let mut s = 0.0f32;
        let settle = (20.0 / (f.corner().omega as f64 * ts)).ceil() as usize + 100;
        let period = 2.0 * core::f64::consts::PI / (omega * ts);
        let count = (period * 20.0).round() as usize;
        let (mut acc_s, mut acc_c) = (0.0f64, 0.0f64);
        for n in 0..settle + count {
            let th = omega * ts * n as f64;
            let x = th.sin() as f32;
            let y = if high {
                f.highpass(&mut s, x)
            } else {
                f.lowpass(&mut s, x)
            };
            if n >= settle {
                acc_s += y as f64 * th.sin();
                acc_c += y as f64 * th.cos();
            }
        }
        // y = |H| sin(θ + φ) = |H|(sin θ cos φ + cos θ sin φ)
        Complex::new(2.0 * acc_s / count as f64, 2.0 * acc_c / count as f64)
    }

    #[test]
    fn frequency_response_matches_measurement_and_continuous() {
        let ts = 5e-3f32;
        for &(corner, omega) in &[(8.0f32, 40.0f64), (120.0, 40.0), (10.0, 3.0), (8.0, 80.0)] {
            let f = FirstOrder::<f32>::new("w", corner, ts).unwrap();
            for high in [false, true] {
                let exact = if high {
                    f.highpass_response(omega)
                } else {
                    f.lowpass_response(omega)
                };
                let measured = measure(&f, omega, high);
                assert!(
                    (exact - measured).norm() < 2e-3,
                    "corner {corner} ω {omega} high {high}: {exact:?} vs {measured:?}"
                );
                // Against the continuous section: to second order in ωTs and
                // ω_c·Ts the step-invariant low-pass is the continuous one
                // delayed by half a sample (the hold), and the high-pass is
                // the continuous one scaled by e^{ω_c·Ts/2}.
                let cont = if high {
                    continuous_highpass(corner as f64, omega)
                } else {
                    continuous_lowpass(corner as f64, omega)
                };
                let th = omega * ts as f64;
                let c = corner as f64 * ts as f64;
                let expected = if high {
                    cont.scale((c / 2.0).exp())
                } else {
                    cont * Complex::from_polar(1.0, -th / 2.0)
                };
                let tol = 0.05 * (th + c).powi(2) + 1e-4;
                let rel = (exact - expected).norm() / expected.norm();
                assert!(rel < tol, "{rel} tol {tol} ({corner},{omega},{high})");
            }
        }
    }

    #[test]
    fn rejects_bad_corner_and_period() {
        assert_eq!(
            FirstOrder::<f32>::new("esc.lowpass_omega", -1.0, 5e-3)
                .unwrap_err()
                .field,
            "esc.lowpass_omega"
        );
        assert_eq!(
            FirstOrder::<f32>::new("esc.lowpass_omega", f32::NAN, 5e-3)
                .unwrap_err()
                .field,
            "esc.lowpass_omega"
        );
        assert_eq!(
            FirstOrder::<f32>::new("esc.lowpass_omega", 1e4, 5e-3)
                .unwrap_err()
                .field,
            "esc.lowpass_omega"
        );
        assert_eq!(
            FirstOrder::<f32>::new("w", 1.0, 0.0).unwrap_err().field,
            "ts"
        );
    }
}
