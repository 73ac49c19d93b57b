//! The numeric trait every per-sample algorithm is written against.
//!
//! One implementation of each filter and controller serves `f32` and the
//! fixed-point types: the algorithms are generic over [`Real`], and the
//! configuration (coefficients, gains) is computed once in `f32` at
//! construction and converted with [`Real::from_f32`].
//!
//! # Contract for implementors
//!
//! * The arithmetic operators never panic and never wrap: a fixed-point
//!   implementation saturates at its range limits.
//! * [`Real::from_f32`] saturates too (NaN maps to zero); it is used at
//!   construction and at the converter boundary, never to hide a fault: the
//!   controller checks [`Real::is_valid_input`] on raw inputs first.

use core::fmt::Debug;
use core::ops::{Add, Mul, Neg, Sub};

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

    /// Converts from `f32`, saturating at the range of `Self`; NaN gives zero.
    fn from_f32(x: f32) -> Self;

    /// Converts to `f32` (for telemetry and images; never on the control
    /// path's arithmetic).
    fn to_f32(self) -> f32;

    /// Whether a raw input sample may enter the loop: finite for `f32`;
    /// always true for fixed point (there is no NaN), where range checks are
    /// done against the configured input limits instead.
    fn is_valid_input(self) -> bool;

    /// Divides by a positive integer count (used once per scan line by the
    /// feedforward smoother, not per sample). `n == 0` returns zero.
    fn div_count(self, n: u32) -> Self;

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

/// A compensated (Kahan) accumulator.
///
/// The bias integrator adds increments of 10⁻¹⁰ V to a state of several
/// volts; in plain `f32` (ulp ≈ 0.24 µV at 2 V) such increments would be
/// lost, a dead band. The compensation term carries the rounding error of
/// every addition forward, so the sum resolves increments far below one ulp
/// at the cost of three extra additions. With exact (fixed-point)
/// arithmetic the compensation stays zero and this is a plain sum.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Accumulator<T> {
    sum: T,
    carry: T,
}

impl<T: Real> Accumulator<T> {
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

    /// Adds `increment`, keeping its rounding error for the next addition.
    #[inline]
    pub fn add(&mut self, increment: T) {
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
    fn f32_index_conversion_saturates() {
        assert_eq!(f32::NAN.to_index(), 0);
        assert_eq!((-3.5f32).to_index(), 0);
        assert_eq!(3.9f32.to_index(), 3);
        assert_eq!(f32::INFINITY.to_index(), i32::MAX);
        assert_eq!(1.0f32.div_count(0), 0.0);
    }
}
