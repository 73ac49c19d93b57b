//! The numeric trait every per-sample algorithm is written against.
//!
//! One implementation of each filter and controller serves `f32` and the
//! fixed-point type [`crate::fx::Fx`]: the algorithms are generic over
//! [`Real`], and the configuration (coefficients, gains) is computed once in
//! `f32` at construction and converted with the checked conversions
//! [`coefficient`] and [`level`], which reject a value the format cannot
//! hold with a [`ParamError`] naming the field
//! ([`Problem::NotRepresentable`]).
//!
//! # Contract for implementors
//!
//! * The arithmetic operators never panic and never wrap: a fixed-point
//!   implementation saturates at its range limits.
//! * [`Real::from_f32`] saturates too (NaN maps to zero); it is used at
//!   the converter boundary, never to hide a fault: the controller checks
//!   [`Real::is_valid_input`] on raw inputs first (and
//!   [`crate::TwoDof::step_f32`] checks raw `f32` readings before
//!   converting them).
//! * [`Real::try_from_f32`] and [`Real::try_level_from_f32`] are the checked
//!   conversions used at construction; their default implementations are
//!   correct for any type whose `from_f32`/`to_f32` round-trip is faithful
//!   in range.

use core::fmt::Debug;
use core::ops::{Add, Mul, Neg, Sub};

use crate::error::{ParamError, Problem};

/// Relative precision a gain or coefficient must keep when it is converted
/// into the loop's numeric type: 2⁻¹⁰ ≈ 0.1 %. For [`crate::fx::Fx`] this
/// admits magnitudes from 2⁻³¹ ≈ 4.7·10⁻¹⁰ up to the range limit 2²³.
pub const COEFFICIENT_TOLERANCE: f64 = 1.0 / 1024.0;

/// A real number type the control loop runs on (`f32` or fixed point).
pub trait Real:
    Copy
    + Debug
    + PartialOrd
    + Add<Output = Self>
    + Sub<Output = Self>
    + Mul<Output = Self>
    + Neg<Output = Self>
{
    /// Additive identity.
    const ZERO: Self;
    /// Multiplicative identity.
    const ONE: Self;
    /// Smallest positive step of the representation near 1 (for fixed point,
    /// one LSB; for `f32`, `f32::EPSILON`).
    const RESOLUTION: Self;

    /// Whether `+` and `-` are exact below saturation (fixed point). The
    /// Kahan compensation of [`Accumulator`] is then skipped: its carry
    /// would always be zero, except after a saturation, where it would
    /// remember the clipped amount instead of forgetting it.
    const EXACT_ADDITION: bool = false;

    /// Converts from `f32`, saturating at the range of `Self`; NaN gives zero.
    fn from_f32(x: f32) -> Self;

    /// Checked conversion of a gain or coefficient (a per-sample gain, a
    /// filter coefficient, a rotation): `None` if `x` is not finite, lies
    /// outside the range of `Self`, rounds to zero while `x ≠ 0`, or would
    /// lose more than [`COEFFICIENT_TOLERANCE`] relative precision.
    fn try_from_f32(x: f32) -> Option<Self> {
        if !x.is_finite() {
            return None;
        }
        let y = Self::from_f32(x);
        let err = (y.to_f32() as f64 - x as f64).abs();
        (err <= COEFFICIENT_TOLERANCE * (x as f64).abs()).then_some(y)
    }

    /// Checked conversion of a signal level (a bias in V, a Δf in Hz, a
    /// position in Å, a limit): `None` if `x` is not finite or lies outside
    /// the range of `Self`. The absolute rounding error (at most half of
    /// [`Real::RESOLUTION`]) is accepted, so a tiny level may round to zero.
    fn try_level_from_f32(x: f32) -> Option<Self> {
        if !x.is_finite() {
            return None;
        }
        let y = Self::from_f32(x);
        let err = (y.to_f32() as f64 - x as f64).abs();
        let tol = (Self::RESOLUTION.to_f32() as f64).max(COEFFICIENT_TOLERANCE * (x as f64).abs());
        (err <= tol).then_some(y)
    }

    /// Converts to `f32` (for telemetry and images; never on the control
    /// path's arithmetic).
    fn to_f32(self) -> f32;

    /// Whether a raw input sample may enter the loop: finite for `f32`;
    /// for fixed point (there is no NaN) not saturated at the range limits,
    /// which only a clipped conversion produces; range checks are done
    /// against the configured input limits as well.
    fn is_valid_input(self) -> bool;

    /// Divides by a positive integer count (used once per scan line by the
    /// feedforward smoother, not per sample). `n == 0` returns zero.
    fn div_count(self, n: u32) -> Self;

    /// Divides by `d` (used a few times per scan line by the line
    /// predictor, [`crate::predictor`], never per sample): for fixed point
    /// rounded to nearest (ties away from zero) and saturated at the range
    /// limits; for `f32` the IEEE quotient. `d == 0` returns zero.
    fn div_by(self, d: Self) -> Self;

    /// Converts a non-negative value to an integer index, truncating towards
    /// zero and saturating at `0..=i32::MAX`; NaN gives 0.
    fn to_index(self) -> i32;

    /// Converts an integer index to `Self` (saturating).
    fn from_index(i: i32) -> Self;

    /// `min(max(self, lo), hi)`; `lo <= hi` is the caller's invariant.
    #[inline]
    fn clamp_to(self, lo: Self, hi: Self) -> Self {
        if self < lo {
            lo
        } else if self > hi {
            hi
        } else {
            self
        }
    }

    /// Absolute value.
    #[inline]
    fn abs_val(self) -> Self {
        if self < Self::ZERO {
            -self
        } else {
            self
        }
    }
}

impl Real for f32 {
    const ZERO: Self = 0.0;
    const ONE: Self = 1.0;
    const RESOLUTION: Self = f32::EPSILON;

    #[inline]
    fn from_f32(x: f32) -> Self {
        if x.is_nan() {
            0.0
        } else {
            x
        }
    }

    #[inline]
    fn to_f32(self) -> f32 {
        self
    }

    #[inline]
    fn is_valid_input(self) -> bool {
        self.is_finite()
    }

    #[inline]
    fn div_count(self, n: u32) -> Self {
        if n == 0 {
            0.0
        } else {
            self / n as f32
        }
    }

    #[inline]
    fn div_by(self, d: Self) -> Self {
        if d == 0.0 {
            0.0
        } else {
            self / d
        }
    }

    #[inline]
    fn to_index(self) -> i32 {
        // `as` saturates and maps NaN to 0: exactly the documented contract.
        if self > 0.0 {
            self as i32
        } else {
            0
        }
    }

    #[inline]
    fn from_index(i: i32) -> Self {
        i as f32
    }
}

/// Converts the gain or coefficient `c`, derived from the parameter `field`
/// whose value is `value`, with [`Real::try_from_f32`]; a value the format
/// cannot hold is a [`Problem::NotRepresentable`] error naming `field`.
pub fn coefficient<T: Real>(field: &'static str, value: f32, c: f32) -> Result<T, ParamError> {
    T::try_from_f32(c).ok_or(ParamError::new(field, value, Problem::NotRepresentable))
}

/// Converts the signal level `v`, derived from the parameter `field` whose
/// value is `value`, with [`Real::try_level_from_f32`]; a value outside
/// the format's range is a [`Problem::NotRepresentable`] error naming
/// `field`.
pub fn level<T: Real>(field: &'static str, value: f32, v: f32) -> Result<T, ParamError> {
    T::try_level_from_f32(v).ok_or(ParamError::new(field, value, Problem::NotRepresentable))
}

/// A compensated (Kahan) accumulator.
///
/// The bias integrator adds increments of 10⁻¹⁰ V to a state of several
/// volts; in plain `f32` (ulp ≈ 0.24 µV at 2 V) such increments would be
/// lost, a dead band. The compensation term carries the rounding error of
/// every addition forward, so the sum resolves increments far below one ulp
/// at the cost of three extra additions. With exact (fixed-point)
/// arithmetic ([`Real::EXACT_ADDITION`]) the compensation would stay zero,
/// so it is skipped and this is a plain saturating sum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accumulator<T> {
    sum: T,
    carry: T,
}

impl<T: Real> Accumulator<T> {
    /// An empty accumulator (holding zero).
    pub const ZERO: Self = Self {
        sum: T::ZERO,
        carry: T::ZERO,
    };

    /// An accumulator holding `value`.
    #[inline]
    pub fn new(value: T) -> Self {
        Self {
            sum: value,
            carry: T::ZERO,
        }
    }

    /// The accumulated value.
    #[inline]
    pub fn value(&self) -> T {
        self.sum
    }

    /// Adds `increment`, keeping its rounding error for the next addition
    /// (a plain saturating sum when [`Real::EXACT_ADDITION`]).
    #[inline]
    pub fn add(&mut self, increment: T) {
        if T::EXACT_ADDITION {
            self.sum = self.sum + increment;
            return;
        }
        let y = increment - self.carry;
        let t = self.sum + y;
        self.carry = (t - self.sum) - y;
        self.sum = t;
    }

    /// Sets the value (dropping the carried rounding error).
    #[inline]
    pub fn set(&mut self, value: T) {
        self.sum = value;
        self.carry = T::ZERO;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accumulator_resolves_increments_below_one_ulp() {
        // 0.2 nV per sample onto -1.3 V: the STC dead-band case of the spec.
        let mut acc = Accumulator::new(-1.3f32);
        let mut plain = -1.3f32;
        let n = 100_000;
        for _ in 0..n {
            acc.add(0.2e-9);
            plain += 0.2e-9;
        }
        let expected = -1.3f32 as f64 + n as f64 * 0.2e-9;
        // The plain f32 sum does not move at all: a dead band.
        assert_eq!(plain, -1.3f32);
        // The compensated sum is within one ulp of the exact sum (it moved
        // by 2e-5 V, 168 ulp, in steps of 1/600 ulp).
        let ulp = f32::EPSILON as f64 * 1.3;
        let err = (acc.value() as f64 - expected).abs();
        assert!(err <= ulp, "compensated sum off by {err}");
    }

    #[test]
    fn accumulator_follows_an_f64_sum_of_mixed_increments() {
        // 10⁶ increments of both signs from 10⁻¹⁰ to 10⁻³ V (a random walk
        // with the integrator's range of step sizes), against f64: the
        // compensated sum stays within one f32 rounding of the exact running
        // sum, while a plain f32 sum drifts far off.
        let mut acc = Accumulator::new(-1.3f32);
        let mut exact = -1.3f32 as f64;
        let mut plain = -1.3f32;
        let mut rng = crate::noise::Pcg32::new(3, 7);
        let mut worst = 0.0f64;
        for _ in 0..1_000_000 {
            let u = rng.next_u32();
            let magnitude = 10f32.powi(-((u % 8) as i32 + 3)) * ((u >> 8) as f32 / 16_777_216.0);
            let inc = if u & 0x80 != 0 { magnitude } else { -magnitude };
            acc.add(inc);
            exact += inc as f64;
            plain += inc;
            let ulp = f32::EPSILON as f64 * exact.abs();
            worst = worst.max((acc.value() as f64 - exact).abs() / ulp);
        }
        assert!(worst <= 1.0, "compensated sum off by {worst} ulp");
        assert!((plain as f64 - exact).abs() > 10.0 * f32::EPSILON as f64);
    }

    #[test]
    fn f32_index_conversion_saturates() {
        assert_eq!(f32::NAN.to_index(), 0);
        assert_eq!((-3.5f32).to_index(), 0);
        assert_eq!(3.9f32.to_index(), 3);
        assert_eq!(f32::INFINITY.to_index(), i32::MAX);
        assert_eq!(1.0f32.div_count(0), 0.0);
    }

    #[test]
    fn f32_division_is_ieee_except_by_zero() {
        assert_eq!(3.0f32.div_by(4.0), 0.75);
        assert_eq!((-1.0f32).div_by(3.0), -1.0 / 3.0);
        assert_eq!(1.0f32.div_by(0.0), 0.0);
        assert_eq!((-1.0f32).div_by(-0.0), 0.0);
        assert_eq!(1e30f32.div_by(1e-30), f32::INFINITY);
    }

    #[test]
    fn f32_checked_conversions_reject_only_non_finite() {
        for x in [0.0f32, 1e-30, -1e-30, 1e30, f32::MAX, f32::MIN_POSITIVE] {
            assert_eq!(f32::try_from_f32(x), Some(x));
            assert_eq!(f32::try_level_from_f32(x), Some(x));
        }
        for x in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
            assert_eq!(f32::try_from_f32(x), None);
            assert_eq!(f32::try_level_from_f32(x), None);
        }
    }

    #[test]
    fn conversion_errors_name_the_field() {
        let e = coefficient::<crate::fx::Fx>("stc.gain", 1e-9, 5e-12).unwrap_err();
        assert_eq!(
            (e.field, e.value, e.problem),
            ("stc.gain", 1e-9, Problem::NotRepresentable)
        );
        let e = level::<crate::fx::Fx>("feedforward.x_start", -9e6, -9e6).unwrap_err();
        assert_eq!(e.field, "feedforward.x_start");
        assert_eq!(coefficient::<f32>("stc.gain", 1e-9, 5e-12), Ok(5e-12));
    }

    #[test]
    fn exact_accumulator_is_a_saturating_sum() {
        use crate::fx::Fx;
        let mut acc = Accumulator::new(Fx::MAX - Fx::ONE);
        acc.add(Fx::from_f32(3.0));
        assert_eq!(acc.value(), Fx::MAX);
        // Forgets the clipped amount: one step back is one step back.
        acc.add(-Fx::ONE);
        assert_eq!(acc.value(), Fx::MAX - Fx::ONE);
    }
}
