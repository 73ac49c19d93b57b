//! Dither oscillator: a rotating phasor, no per-sample trigonometry.
//!
//! The state is the unit phasor `p = e^{jθn}`; each sample multiplies it by
//! the constant rotation `r = e^{jθ}`, θ = ω_d·Ts (four multiplies, two
//! adds). Rounding makes `|p|` random-walk away from one, so each step also
//! applies the first-order Newton correction `p ← p·(3 − |p|²)/2`, which
//! pulls `|p|` back quadratically: the amplitude error stays at the level of
//! one rounding error forever (checked over 10⁹ steps in the tests).
//!
//! The phase is not re-anchored: rounding in the rotation shifts the phase
//! by ~10⁻⁸ rad per step at most, i.e. a frequency error of ~10⁻⁸·fs. The
//! ESC does not care about absolute phase: the dither and its phase-shifted
//! reference are read from the same phasor, so their relative phase is
//! exact at every sample.
//!
//! The phase-shifted reference `sin(θn + φ) = Im(p)·cos φ + Re(p)·sin φ`
//! costs two multiplies with the constants `cos φ`, `sin φ`.

use crate::error::ParamError;
use crate::num::{coefficient, level, Real};

/// Oscillator configuration: rotation per sample and reference phase.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Oscillator<T> {
    rot_re: T,
    rot_im: T,
    ref_cos: T,
    ref_sin: T,
    three_halves: T,
    half: T,
    /// Angle per sample θ = ω·Ts in rad (for reporting).
    theta: f32,
}

/// Oscillator state: the current unit phasor `e^{jθn}`.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OscillatorState<T> {
    re: T,
    im: T,
}

impl<T: Real> OscillatorState<T> {
    /// The phasor at phase zero (`sin = 0`, `cos = 1`).
    pub fn new() -> Self {
        Self {
            re: T::ONE,
            im: T::ZERO,
        }
    }

    /// `sin(θn)`: the unit dither at the current sample.
    #[inline]
    pub fn sin(&self) -> T {
        self.im
    }

    /// `cos(θn)`.
    #[inline]
    pub fn cos(&self) -> T {
        self.re
    }
}

impl<T: Real> Default for OscillatorState<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Real> Oscillator<T> {
    /// An oscillator at `omega` rad/s sampled every `ts` s, whose reference
    /// output leads the dither by `phase` rad.
    pub fn new(omega: f32, ts: f32, phase: f32) -> Result<Self, ParamError> {
        // Below Nyquist, and with at least 4 samples per period so the
        // demodulation product has a usable mean.
        let max = core::f32::consts::FRAC_PI_2 / ts;
        ParamError::check("esc.dither_omega", omega, 1e-6, max)?;
        ParamError::check("esc.phase", phase, -10.0, 10.0)?;
        let theta = omega as f64 * ts as f64;
        Ok(Self {
            rot_re: level("esc.dither_omega", omega, libm::cos(theta) as f32)?,
            // sin θ sets the frequency: it must keep its relative precision.
            rot_im: coefficient("esc.dither_omega", omega, libm::sin(theta) as f32)?,
            // |cos φ|, |sin φ| ≤ 1: only their absolute error matters.
            ref_cos: level("esc.phase", phase, libm::cosf(phase))?,
            ref_sin: level("esc.phase", phase, libm::sinf(phase))?,
            three_halves: level("esc.dither_omega", omega, 1.5)?,
            half: level("esc.dither_omega", omega, 0.5)?,
            theta: theta as f32,
        })
    }

    /// Angle per sample θ = ω·Ts in rad.
    pub fn theta(&self) -> f32 {
        self.theta
    }

    /// The phase-shifted unit reference `sin(θn + φ)` at the current sample.
    #[inline]
    pub fn reference(&self, s: &OscillatorState<T>) -> T {
        s.im * self.ref_cos + s.re * self.ref_sin
    }

    /// Advances the phasor by one sample and renormalises it.
    #[inline]
    pub fn advance(&self, s: &mut OscillatorState<T>) {
        let re = s.re * self.rot_re - s.im * self.rot_im;
        let im = s.re * self.rot_im + s.im * self.rot_re;
        // Newton step towards |p| = 1: g = (3 - |p|²)/2 ≈ 1/|p|.
        let g = self.three_halves - self.half * (re * re + im * im);
        s.re = re * g;
        s.im = im * g;
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;

    /// Runs `n` steps and returns the final phasor.
    fn run(osc: &Oscillator<f32>, n: u64) -> OscillatorState<f32> {
        let mut s = OscillatorState::new();
        for _ in 0..n {
            osc.advance(&mut s);
        }
        s
    }

    #[test]
    fn tracks_exact_sine_over_a_million_steps() {
        let (omega, ts) = (40.0f32, 5e-3f32);
        let osc = Oscillator::<f32>::new(omega, ts, 0.0).unwrap();
        let theta = osc.rot_im.atan2(osc.rot_re) as f64; // the rotation actually applied
        let mut s = OscillatorState::new();
        let mut worst_amp = 0.0f64;
        let n = 1_000_000u64;
        for _ in 0..n {
            osc.advance(&mut s);
            let amp = ((s.re as f64).powi(2) + (s.im as f64).powi(2)).sqrt();
            worst_amp = worst_amp.max((amp - 1.0).abs());
        }
        assert!(worst_amp < 3e-7, "amplitude error {worst_amp}");
        // Phase against the exact rotation, n·θ mod 2π: the rounding drift
        // is bounded by n·2⁻²⁴·θ (a relative frequency error of 6e-8).
        let phase = (s.im as f64).atan2(s.re as f64);
        let exact = (n as f64 * theta).rem_euclid(2.0 * core::f64::consts::PI);
        let mut d = (phase - exact).rem_euclid(2.0 * core::f64::consts::PI);
        if d > core::f64::consts::PI {
            d -= 2.0 * core::f64::consts::PI;
        }
        let bound = n as f64 * theta * f32::EPSILON as f64 / 2.0;
        assert!(d.abs() < bound, "phase drift {d} > {bound}");
    }

    #[test]
    #[ignore = "10⁹ steps: run with --ignored (about 5 s in release)"]
    fn amplitude_stable_over_a_billion_steps() {
        let osc = Oscillator::<f32>::new(40.0, 5e-3, 0.0).unwrap();
        let s = run(&osc, 1_000_000_000);
        let amp = ((s.re as f64).powi(2) + (s.im as f64).powi(2)).sqrt();
        assert!((amp - 1.0).abs() < 3e-7, "amplitude {amp}");
    }

    /// Runs the fixed-point oscillator for `n` steps and returns the worst
    /// amplitude error and the final phase error against the rotation its
    /// quantised coefficients actually apply, both in LSB (2⁻⁴⁰).
    fn fixed_drift(n: u64) -> (f64, f64) {
        use crate::fx::Fx;
        let osc = Oscillator::<Fx>::new(40.0, 5e-3, 0.0).unwrap();
        let theta = osc.rot_im.to_f64().atan2(osc.rot_re.to_f64());
        // The coefficients come from f32 values: the applied rotation is the
        // intended one to f32 precision (ω·Ts = 40·5e-3 in f32 arithmetic).
        assert!((theta - 0.2).abs() < 4.0 * f32::EPSILON as f64);
        let lsb = Fx::LSB.to_f64();
        let mut s = OscillatorState::<Fx>::new();
        let mut worst = 0.0f64;
        for _ in 0..n {
            osc.advance(&mut s);
            let (re, im) = (s.cos().to_f64(), s.sin().to_f64());
            worst = worst.max(((re * re + im * im).sqrt() - 1.0).abs());
        }
        let phase = s.sin().to_f64().atan2(s.cos().to_f64());
        let tau = 2.0 * core::f64::consts::PI;
        // n·θ mod 2π in f64: n·θ ≤ 2·10⁸ rad, f64 keeps 10⁻⁸ rad of it.
        let mut d = (phase - (n as f64 * theta).rem_euclid(tau)).rem_euclid(tau);
        if d > core::f64::consts::PI {
            d -= tau;
        }
        std::eprintln!(
            "{n} steps: worst amplitude error {:.2} LSB, phase drift {:.3e} rad",
            worst / lsb,
            d.abs()
        );
        (worst / lsb, d.abs() / lsb)
    }

    #[test]
    fn fixed_point_amplitude_is_stable_over_ten_million_steps() {
        // Each step rounds ~6 products by ≤ ½ LSB; the Newton correction
        // removes the accumulated error quadratically, so the amplitude
        // error stays at a few LSB however long it runs.
        let (amp, phase) = fixed_drift(10_000_000);
        assert!(amp <= 4.0, "amplitude error {amp} LSB");
        // Phase: at most ~1 LSB per step (rounded, so it random-walks far
        // below that bound); 10⁷ LSB = 9·10⁻⁶ rad.
        assert!(phase <= 1e7, "phase drift {phase} LSB");
    }

    #[test]
    #[ignore = "10⁹ fixed-point steps: run with --ignored --release (about a minute)"]
    fn fixed_point_amplitude_is_stable_over_a_billion_steps() {
        let (amp, phase) = fixed_drift(1_000_000_000);
        assert!(amp <= 4.0, "amplitude error {amp} LSB");
        assert!(phase <= 1e9, "phase drift {phase} LSB");
    }

    #[test]
    fn reference_leads_by_phase() {
        let phi = 0.7f32;
        let osc = Oscillator::<f32>::new(40.0, 5e-3, phi).unwrap();
        let mut s = OscillatorState::new();
        for n in 0..1000 {
            let th = n as f64 * 0.2;
            let r = osc.reference(&s) as f64;
            assert!((r - (th + phi as f64).sin()).abs() < 1e-4, "n={n}");
            assert!((s.sin() as f64 - th.sin()).abs() < 1e-4);
            osc.advance(&mut s);
        }
    }

    #[test]
    fn rejects_frequency_near_nyquist() {
        assert!(Oscillator::<f32>::new(400.0, 5e-3, 0.0).is_err());
        assert!(Oscillator::<f32>::new(f32::NAN, 5e-3, 0.0).is_err());
    }
}
