//! The fixed-point number type of the control loop: [`Fx`], signed
//! 24.40 bits (`fixed::types::I24F40`), saturating everywhere.
//!
//! One wide type for every signal, coefficient and state keeps ONE generic
//! implementation of every algorithm (see the crate docs, "Fixed point:
//! formats and analysis", for why 24.40 meets the range and resolution the
//! physics needs and what it costs).
//!
//! * Storage, constants, comparisons, conversions and the saturating
//!   `+`, `−`, negation come from the [`fixed`] crate.
//! * Multiplication is this module's own kernel ([`Fx::mul_bits`]): the
//!   exact signed 64×64-bit product (on 32-bit targets assembled from four
//!   32×32→64-bit partial products), **rounded to nearest** (ties towards
//!   +∞) and saturated. `fixed`'s `saturating_mul` truncates towards −∞ (a bias of
//!   −½ LSB per product) and forms a full 128×128-bit product: on
//!   `thumbv6m-none-eabi` it compiles to about 300 instructions and 20
//!   calls of `__aeabi_lmul`, this kernel to about 120 instructions and 4.
//!
//! Nothing here panics or wraps: every operation saturates at
//! [`Fx::MIN`]/[`Fx::MAX`], `from_f32(NaN)` is zero, `±∞` saturates.

use core::ops::{Add, Mul, Neg, Sub};

use fixed::types::I24F40;

use crate::num::{Real, COEFFICIENT_TOLERANCE};

/// A signed fixed-point number with 24 integer bits (sign included) and 40
/// fractional bits: range ±2²³ = ±8 388 608, resolution 2⁻⁴⁰ ≈ 9.09·10⁻¹³.
///
/// All arithmetic saturates; see the [module docs](self).
#[derive(Clone, Copy, Default, PartialEq, Eq, PartialOrd, Ord, Hash)]
#[repr(transparent)]
pub struct Fx(I24F40);

/// Mask of the low 32 bits.
const LOW: i64 = 0xffff_ffff;

impl Fx {
    /// Number of fractional bits.
    pub const FRAC_BITS: u32 = 40;
    /// Smallest value, −2²³.
    pub const MIN: Self = Self(I24F40::MIN);
    /// Largest value, 2²³ − 2⁻⁴⁰.
    pub const MAX: Self = Self(I24F40::MAX);
    /// One LSB, 2⁻⁴⁰.
    pub const LSB: Self = Self(I24F40::DELTA);
    /// Zero.
    pub const ZERO: Self = Self(I24F40::ZERO);
    /// Smallest magnitude a nonzero gain or coefficient may have:
    /// ½ LSB / [`COEFFICIENT_TOLERANCE`] = 2⁻³¹ ≈ 4.66·10⁻¹⁰, where the
    /// rounding error is at most 0.1 % of the value.
    pub const MIN_COEFFICIENT: f64 = 0.5 / (COEFFICIENT_TOLERANCE * (1u64 << 40) as f64);
    /// One.
    pub const ONE: Self = Self(I24F40::ONE);

    /// The value whose raw two's-complement representation is `bits`
    /// (value = bits·2⁻⁴⁰).
    #[inline]
    pub const fn from_bits(bits: i64) -> Self {
        Self(I24F40::from_bits(bits))
    }

    /// The raw representation (value·2⁴⁰).
    #[inline]
    pub const fn to_bits(self) -> i64 {
        self.0.to_bits()
    }

    /// Wraps a `fixed` number.
    #[inline]
    pub const fn from_fixed(x: I24F40) -> Self {
        Self(x)
    }

    /// The `fixed` number.
    #[inline]
    pub const fn to_fixed(self) -> I24F40 {
        self.0
    }

    /// Converts to `f64` (exact to 53 significant bits; tests and reports).
    #[inline]
    pub fn to_f64(self) -> f64 {
        self.0.to_num::<f64>()
    }

    /// Converts from `f64`, rounding to nearest and saturating; NaN gives
    /// zero.
    #[inline]
    pub fn from_f64(x: f64) -> Self {
        match I24F40::checked_from_num(x) {
            Some(v) => Self(v),
            None if x > 0.0 => Self::MAX,
            None if x < 0.0 => Self::MIN,
            None => Self::ZERO, // NaN
        }
    }

    /// The product kernel on raw representations: `round(a·b·2⁻⁴⁰)`,
    /// rounding to nearest (ties towards +∞), saturated to `i64`.
    ///
    /// On 32-bit targets the 128-bit product is assembled from four
    /// 32×32→64-bit partial products (one `UMULL`/`SMULL`-class multiply
    /// each on ARMv7-M, one `__aeabi_lmul` each on ARMv6-M); no 128-bit
    /// multiply is formed. On 64-bit targets, where a 64×64→128-bit
    /// multiply is one or two instructions, the product is formed in
    /// `i128`. Both give identical results (tested against each other).
    #[inline]
    pub const fn mul_bits(a: i64, b: i64) -> i64 {
        if cfg!(target_pointer_width = "64") {
            Self::mul_bits_wide(a, b)
        } else {
            Self::mul_bits_limbs(a, b)
        }
    }

    /// [`Self::mul_bits`] through a native 128-bit product.
    #[inline]
    const fn mul_bits_wide(a: i64, b: i64) -> i64 {
        let p = a as i128 * b as i128; // |p| ≤ 2¹²⁶: exact
        let r = (p + (1 << (Self::FRAC_BITS - 1))) >> Self::FRAC_BITS;
        if r > i64::MAX as i128 {
            i64::MAX
        } else if r < i64::MIN as i128 {
            i64::MIN
        } else {
            r as i64
        }
    }

    /// [`Self::mul_bits`] from four 32×32→64-bit partial products.
    #[inline]
    const fn mul_bits_limbs(a: i64, b: i64) -> i64 {
        // a = a1·2³² + a0, b = b1·2³² + b0 with a0, b0 unsigned 32-bit and
        // a1, b1 signed 32-bit (kept in i64).
        let (a1, a0) = (a >> 32, a & LOW);
        let (b1, b0) = (b >> 32, b & LOW);
        let ll = (a0 as u64) * (b0 as u64); // < 2⁶⁴
        let lh = a0 * b1; // |·| < 2⁶³
        let hl = a1 * b0;
        let hh = a1 * b1; // ≤ 2⁶²
                          // p = hh·2⁶⁴ + (lh + hl)·2³² + ll = hi·2⁶⁴ + lo.
        let mid = (ll >> 32) as i64 + (lh & LOW) + (hl & LOW); // < 3·2³²
        let lo = (ll & LOW as u64) | ((mid as u64) << 32);
        let hi = hh + (lh >> 32) + (hl >> 32) + (mid >> 32);
        // Round: add half an output LSB (2³⁹) to the 128-bit product.
        let (lo, carry) = lo.overflowing_add(1 << (Self::FRAC_BITS - 1));
        let hi = hi + carry as i64; // |hi| ≤ 2⁶², no overflow
                                    // p·2⁻⁴⁰ = hi·2²⁴ + lo·2⁻⁴⁰ fits i64 iff −2³⁹ ≤ hi < 2³⁹.
        const LIMIT: i64 = 1 << (63 - (64 - Fx::FRAC_BITS));
        if hi >= LIMIT {
            i64::MAX
        } else if hi < -LIMIT {
            i64::MIN
        } else {
            (hi << (64 - Self::FRAC_BITS)) | (lo >> Self::FRAC_BITS) as i64
        }
    }
}

impl core::fmt::Debug for Fx {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        core::fmt::Debug::fmt(&self.0, f)
    }
}

impl core::fmt::Display for Fx {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        core::fmt::Display::fmt(&self.0, f)
    }
}

#[cfg(feature = "defmt")]
impl defmt::Format for Fx {
    fn format(&self, f: defmt::Formatter<'_>) {
        defmt::write!(f, "{=i64}/2^40", self.to_bits());
    }
}

impl Add for Fx {
    type Output = Self;
    /// Saturating addition.
    #[inline]
    fn add(self, rhs: Self) -> Self {
        Self(self.0.saturating_add(rhs.0))
    }
}

impl Sub for Fx {
    type Output = Self;
    /// Saturating subtraction.
    #[inline]
    fn sub(self, rhs: Self) -> Self {
        Self(self.0.saturating_sub(rhs.0))
    }
}

impl Neg for Fx {
    type Output = Self;
    /// Saturating negation (−MIN gives MAX).
    #[inline]
    fn neg(self) -> Self {
        Self(self.0.saturating_neg())
    }
}

impl Mul for Fx {
    type Output = Self;
    /// Saturating multiplication rounded to nearest ([`Fx::mul_bits`]).
    #[inline]
    fn mul(self, rhs: Self) -> Self {
        Self::from_bits(Self::mul_bits(self.to_bits(), rhs.to_bits()))
    }
}

impl Real for Fx {
    const ZERO: Self = Fx::ZERO;
    const ONE: Self = Fx::ONE;
    const RESOLUTION: Self = Fx::LSB;
    const EXACT_ADDITION: bool = true;

    #[inline]
    fn from_f32(x: f32) -> Self {
        match I24F40::checked_from_num(x) {
            Some(v) => Self(v),
            None if x > 0.0 => Self::MAX,
            None if x < 0.0 => Self::MIN,
            None => Self::ZERO, // NaN
        }
    }

    #[inline]
    fn to_f32(self) -> f32 {
        self.0.to_num::<f32>()
    }

    /// Worst-case rather than measured: a nonzero coefficient must have
    /// magnitude ≥ [`Fx::MIN_COEFFICIENT`], where half an LSB is at most
    /// [`COEFFICIENT_TOLERANCE`] of it, so acceptance does not depend on
    /// where the value happens to fall between two LSBs.
    fn try_from_f32(x: f32) -> Option<Self> {
        let y = Self(I24F40::checked_from_num(x)?);
        (x == 0.0 || x.abs() as f64 >= Self::MIN_COEFFICIENT).then_some(y)
    }

    fn try_level_from_f32(x: f32) -> Option<Self> {
        I24F40::checked_from_num(x).map(Self)
    }

    /// A raw sample that saturated its conversion ([`Fx::MIN`] or
    /// [`Fx::MAX`], e.g. from ±∞) is not a valid input; every other value
    /// is (there is no NaN).
    #[inline]
    fn is_valid_input(self) -> bool {
        self != Self::MIN && self != Self::MAX
    }

    /// Rounds to nearest (ties away from zero).
    #[inline]
    fn div_count(self, n: u32) -> Self {
        if n == 0 {
            return Self::ZERO;
        }
        let (x, n) = (self.to_bits(), n as i64);
        let (q, r) = (x / n, x % n);
        // |r| < n ≤ 2³², so 2|r| cannot overflow.
        let q = if 2 * r.abs() >= n {
            if x < 0 {
                q - 1
            } else {
                q + 1
            }
        } else {
            q
        };
        Self::from_bits(q)
    }

    /// `round(self/d)` on the raw representations in `i128` (the dividend
    /// `self·2⁴⁰` needs up to 103 bits), ties away from zero, saturated.
    fn div_by(self, d: Self) -> Self {
        let (n, b) = (
            (self.to_bits() as i128) << Self::FRAC_BITS,
            d.to_bits() as i128,
        );
        if b == 0 {
            return Self::ZERO;
        }
        let (q, r) = (n / b, n % b);
        // |r| < |b| ≤ 2⁶³, so 2|r| cannot overflow; the true quotient's sign
        // is that of n·b whenever r ≠ 0.
        let q = if 2 * r.abs() >= b.abs() {
            if (n < 0) != (b < 0) {
                q - 1
            } else {
                q + 1
            }
        } else {
            q
        };
        Self::from_bits(q.clamp(i64::MIN as i128, i64::MAX as i128) as i64)
    }

    #[inline]
    fn to_index(self) -> i32 {
        if self.to_bits() <= 0 {
            0
        } else {
            // ≤ 2²³: always fits.
            (self.to_bits() >> Self::FRAC_BITS) as i32
        }
    }

    #[inline]
    fn from_index(i: i32) -> Self {
        Self(I24F40::saturating_from_num(i))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    /// The reference product in i128, rounded to nearest (ties up).
    fn reference(a: i64, b: i64) -> i64 {
        let p = a as i128 * b as i128;
        let r = (p + (1i128 << 39)) >> 40;
        r.clamp(i64::MIN as i128, i64::MAX as i128) as i64
    }

    #[test]
    fn mul_kernel_matches_i128_at_the_edges() {
        let edges = [
            0i64,
            1,
            -1,
            2,
            -2,
            (1 << 39) - 1,
            1 << 39,
            -(1 << 39),
            1 << 40,
            -(1 << 40),
            LOW,
            -LOW,
            LOW + 1,
            1 << 62,
            -(1 << 62),
            i64::MAX,
            i64::MIN,
            i64::MAX - 1,
            i64::MIN + 1,
            0x0123_4567_89ab_cdef,
            -0x0123_4567_89ab_cdef,
        ];
        for &a in &edges {
            for &b in &edges {
                assert_eq!(Fx::mul_bits_limbs(a, b), reference(a, b), "{a} * {b}");
                assert_eq!(Fx::mul_bits_wide(a, b), reference(a, b), "{a} * {b}");
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(20_000))]
        #[test]
        fn mul_kernel_matches_i128(a in any::<i64>(), b in any::<i64>(), s in 0u32..63) {
            prop_assert_eq!(Fx::mul_bits_limbs(a, b), reference(a, b));
            prop_assert_eq!(Fx::mul_bits_wide(a, b), reference(a, b));
            // Smaller magnitudes too (where no saturation happens).
            let (a, b) = (a >> s, b >> (62 - s.min(62)));
            prop_assert_eq!(Fx::mul_bits_limbs(a, b), reference(a, b));
            prop_assert_eq!(Fx::mul_bits_wide(a, b), reference(a, b));
        }

        #[test]
        fn add_sub_saturate_like_wide_arithmetic(a in any::<i64>(), b in any::<i64>()) {
            let clamp = |x: i128| x.clamp(i64::MIN as i128, i64::MAX as i128) as i64;
            let (x, y) = (Fx::from_bits(a), Fx::from_bits(b));
            prop_assert_eq!((x + y).to_bits(), clamp(a as i128 + b as i128));
            prop_assert_eq!((x - y).to_bits(), clamp(a as i128 - b as i128));
            prop_assert_eq!((-x).to_bits(), clamp(-(a as i128)));
        }

        #[test]
        fn from_f32_rounds_to_nearest(x in -8.0e6f32..8.0e6) {
            let y = Fx::from_f32(x).to_f64();
            prop_assert!((y - x as f64).abs() <= 0.5 * Fx::LSB.to_f64());
        }

        #[test]
        fn div_by_rounds_to_nearest(a in any::<i64>(), b in any::<i64>(), s in 0u32..63) {
            for (a, b) in [(a, b), (a >> s, b >> (62 - s.min(62))), (a >> (62 - s.min(62)), b >> s)] {
                let q = Fx::from_bits(a).div_by(Fx::from_bits(b)).to_bits() as i128;
                if b == 0 {
                    prop_assert_eq!(q, 0);
                    continue;
                }
                // The exact quotient n/b with n = a·2⁴⁰; unsaturated, the
                // result is the nearest integer: |n − q·b| ≤ |b|/2.
                let n = (a as i128) << 40;
                let exact = n / b as i128;
                if exact > i64::MAX as i128 {
                    prop_assert_eq!(q, i64::MAX as i128);
                } else if exact < i64::MIN as i128 {
                    prop_assert_eq!(q, i64::MIN as i128);
                } else if q != i64::MAX as i128 && q != i64::MIN as i128 {
                    let rem = (n - q * b as i128).abs();
                    prop_assert!(2 * rem <= (b as i128).abs(), "{} / {} = {}", a, b, q);
                }
            }
        }

        #[test]
        fn div_count_rounds_to_nearest(a in any::<i64>(), n in 1u32..=u32::MAX) {
            let q = Fx::from_bits(a).div_count(n).to_bits() as i128;
            // |a − q·n| ≤ n/2 (the nearest integer quotient).
            let rem = (a as i128 - q * n as i128).abs();
            prop_assert!(2 * rem <= n as i128, "{} / {} = {}", a, n, q);
        }
    }

    #[test]
    fn products_are_exact_where_representable() {
        let (a, b) = (Fx::from_f32(1.5), Fx::from_f32(-2.25));
        assert_eq!((a * b).to_f64(), -3.375);
        // Round to nearest: (2⁻⁴⁰)·(0.5) = 2⁻⁴¹ is a tie and goes up to
        // one LSB; ·0.25 rounds down to zero.
        assert_eq!(Fx::LSB * Fx::from_f32(0.5), Fx::LSB);
        assert_eq!(Fx::LSB * Fx::from_f32(0.25), Fx::ZERO);
        assert_eq!(-Fx::LSB * Fx::from_f32(0.75), -Fx::LSB);
    }

    #[test]
    fn saturates_at_every_boundary() {
        let (max, min, one, lsb) = (Fx::MAX, Fx::MIN, Fx::ONE, Fx::LSB);
        // Addition and subtraction at ±max.
        assert_eq!(max + lsb, max);
        assert_eq!(max + max, max);
        assert_eq!(min - lsb, min);
        assert_eq!(min + min, min);
        assert_eq!(max - min, max);
        assert_eq!(min - max, min);
        assert_eq!(max + min, -lsb); // exact: 2²³ − 2⁻⁴⁰ − 2²³
                                     // Negation: −MIN does not exist in two's complement.
        assert_eq!(-min, max);
        assert_eq!(-max, min + lsb);
        // Multiplication at ±max, both signs, and products just past range.
        assert_eq!(max * max, max);
        assert_eq!(min * min, max);
        assert_eq!(max * min, min);
        assert_eq!(min * max, min);
        assert_eq!(min * -one, max);
        assert_eq!(max * one, max);
        assert_eq!(min * one, min);
        let big = Fx::from_f32(4096.0); // 4096² = 2²⁴ > 2²³
        assert_eq!(big * big, max);
        assert_eq!(big * -big, min);
        let edge = Fx::from_f32(2048.0); // 2048·4096 = 2²³: just out of range
        assert_eq!(edge * big, max);
        assert_eq!(-edge * big, min); // −2²³ is representable
        assert_eq!((-edge * big).to_f64(), -8_388_608.0);
        // Conversions from f32: beyond range, ±∞ and NaN.
        assert_eq!(Fx::from_f32(1e7), max);
        assert_eq!(Fx::from_f32(-1e7), min);
        assert_eq!(Fx::from_f32(f32::MAX), max);
        assert_eq!(Fx::from_f32(f32::MIN), min);
        assert_eq!(Fx::from_f32(f32::INFINITY), max);
        assert_eq!(Fx::from_f32(f32::NEG_INFINITY), min);
        assert_eq!(Fx::from_f32(f32::NAN), Fx::ZERO);
        assert_eq!(Fx::from_f32(-8_388_608.0), min);
        assert_eq!(Fx::from_f32(8_388_607.5).to_f64(), 8_388_607.5);
        assert_eq!(Fx::from_f64(f64::NAN), Fx::ZERO);
        assert_eq!(Fx::from_f64(1e300), max);
        assert_eq!(Fx::from_f64(-1e300), min);
        // Below resolution: rounds to zero (or one LSB at the tie).
        assert_eq!(Fx::from_f32(1e-13), Fx::ZERO);
        assert_eq!(Fx::from_f32(-1e-13), Fx::ZERO);
        assert_eq!(Fx::from_f32(1e-12), lsb);
        // Index conversions.
        assert_eq!(max.to_index(), (1 << 23) - 1);
        assert_eq!(min.to_index(), 0);
        assert_eq!(Fx::from_f32(3.999).to_index(), 3);
        assert_eq!(Fx::from_index(i32::MAX), max);
        assert_eq!(Fx::from_index(i32::MIN), min);
        assert_eq!(Fx::from_index(-5).to_f64(), -5.0);
        // Division by a count.
        assert_eq!(max.div_count(1), max);
        assert_eq!(min.div_count(1), min);
        assert_eq!(max.div_count(0), Fx::ZERO);
        assert_eq!(
            min.div_count(u32::MAX).to_bits(),
            i64::MIN / u32::MAX as i64 - 1
        );
        // Division: exact where representable, ties away from zero,
        // saturating, zero for a zero divisor.
        let three = Fx::from_f32(3.0);
        assert_eq!(Fx::from_f32(1.5).div_by(-three).to_f64(), -0.5);
        assert_eq!(
            Fx::from_f32(-6.0).div_by(Fx::from_f32(0.25)).to_f64(),
            -24.0
        );
        assert_eq!(
            (one.div_by(three) - Fx::from_f64(1.0 / 3.0)).abs_val(),
            Fx::ZERO
        );
        assert_eq!(lsb.div_by(Fx::from_f32(2.0)), lsb); // ½ LSB: tie, away from 0
        assert_eq!((-lsb).div_by(Fx::from_f32(2.0)), -lsb);
        assert_eq!(lsb.div_by(Fx::from_f32(4.0)), Fx::ZERO);
        assert_eq!(one.div_by(lsb), max);
        assert_eq!(one.div_by(-lsb), min);
        assert_eq!(min.div_by(-lsb), max);
        assert_eq!(min.div_by(-one), max);
        assert_eq!(max.div_by(max), one);
        assert_eq!(min.div_by(min), one);
        assert_eq!(max.div_by(Fx::ZERO), Fx::ZERO);
        assert_eq!(Fx::ZERO.div_by(Fx::ZERO), Fx::ZERO);
        // Clamp and absolute value at the limits.
        assert_eq!(min.abs_val(), max);
        assert_eq!(max.clamp_to(-one, one), one);
        assert_eq!(min.clamp_to(-one, one), -one);
        // Saturated conversions are not valid inputs; everything else is.
        assert!(!Fx::from_f32(f32::INFINITY).is_valid_input());
        assert!(!Fx::from_f32(-1e30).is_valid_input());
        assert!((max - lsb).is_valid_input() && (min + lsb).is_valid_input());
    }

    #[test]
    fn checked_conversions_reject_what_does_not_fit() {
        // Coefficients: range, zero-rounding and relative precision.
        assert_eq!(Fx::try_from_f32(0.0), Some(Fx::ZERO));
        assert_eq!(Fx::try_from_f32(1.5).map(Fx::to_f64), Some(1.5));
        assert_eq!(Fx::try_from_f32(8e6).map(Fx::to_f64), Some(8e6));
        assert_eq!(Fx::try_from_f32(9e6), None);
        assert_eq!(Fx::try_from_f32(-9e6), None);
        assert_eq!(Fx::try_from_f32(f32::NAN), None);
        assert_eq!(Fx::try_from_f32(f32::INFINITY), None);
        assert_eq!(Fx::try_from_f32(1e-13), None); // rounds to zero
                                                   // The smallest admitted magnitude is 2⁻³¹ (error ≤ 2⁻⁴¹ = 2⁻¹⁰·|x|).
        let lo = 2f32.powi(-31);
        assert!(Fx::try_from_f32(lo).is_some());
        assert!(Fx::try_from_f32(-lo).is_some());
        assert_eq!(Fx::MIN_COEFFICIENT, lo as f64);
        // Below 2⁻³¹ = 512 LSB even an exactly representable value fails
        // (acceptance is by worst case, not by luck); above, any value
        // passes and its rounding error is within the tolerance.
        assert_eq!(Fx::try_from_f32(1.5 * 2f32.powi(-40)), None);
        assert_eq!(Fx::try_from_f32(511.0 * 2f32.powi(-40)), None);
        let x = 512.5 * 2f32.powi(-40);
        let y = Fx::try_from_f32(x).unwrap().to_f64();
        assert!((y - x as f64).abs() <= COEFFICIENT_TOLERANCE * x as f64);
        // Levels: range only.
        assert_eq!(Fx::try_level_from_f32(1e-13), Some(Fx::ZERO));
        assert_eq!(Fx::try_level_from_f32(-8_388_608.0), Some(Fx::MIN));
        assert_eq!(Fx::try_level_from_f32(8_388_608.0), None);
        assert_eq!(Fx::try_level_from_f32(f32::NEG_INFINITY), None);
    }
}
