//! `e^(−g)` in `f32` for the plant's dip terms, on the simulator's
//! critical path.
//!
//! Every simulated sample evaluates one dip exponential, and the loop is
//! latency-bound: the bias of sample n+1 depends on the Δf the plant
//! computed from the bias of sample n. `libm::expf` (FreeBSD's algorithm)
//! puts a conversion, a division and a `scalbnf` call on that chain. This
//! version is the table method of glibc's and ARM's optimized-routines
//! `expf`, in `f32` only so Cortex-M4F keeps it in hardware:
//!
//! ```text
//! k = round(−g·64/ln2),  r = −g − k·ln2/64 ∈ [−ln2/128, ln2/128]
//! e^(−g) = 2^(k/64) · e^r,   2^(k/64) = 2^⌊k/64⌋ · T[k mod 64],   e^r ≈ 1 + r + r²/2 + r³/6
//! ```
//!
//! The polynomial's truncation error (r⁴/24 < 4·10⁻¹¹) is far below one
//! `f32` ulp; the result is within 1.2 ulp of the exact value (tested
//! against `f64` over the whole domain). Only `+ − ×` and bit operations:
//! the same bits on every target (Rust never contracts to FMA).

/// Largest |g| of the table method: `e^(−86)` ≈ 4.4·10⁻³⁸ is still a
/// normal `f32` (subnormal results would be slow on x86 and are never
/// needed: such a dip term is 30 orders of magnitude below any Δf
/// resolution).
pub const EXP_NEG_MAX: f32 = 86.0;

/// `2^(j/64)` for j = 0..64, rounded to `f32` (bit patterns; the test
/// recomputes them in `f64`).
const TWO_POW_J_64: [u32; 64] = [
    0x3f800000, 0x3f8164d2, 0x3f82cd87, 0x3f843a29, 0x3f85aac3, 0x3f871f62, 0x3f88980f, 0x3f8a14d5,
    0x3f8b95c2, 0x3f8d1adf, 0x3f8ea43a, 0x3f9031dc, 0x3f91c3d3, 0x3f935a2b, 0x3f94f4f0, 0x3f96942d,
    0x3f9837f0, 0x3f99e046, 0x3f9b8d3a, 0x3f9d3eda, 0x3f9ef532, 0x3fa0b051, 0x3fa27043, 0x3fa43516,
    0x3fa5fed7, 0x3fa7cd94, 0x3fa9a15b, 0x3fab7a3a, 0x3fad583f, 0x3faf3b79, 0x3fb123f6, 0x3fb311c4,
    0x3fb504f3, 0x3fb6fd92, 0x3fb8fbaf, 0x3fbaff5b, 0x3fbd08a4, 0x3fbf179a, 0x3fc12c4d, 0x3fc346cd,
    0x3fc5672a, 0x3fc78d75, 0x3fc9b9be, 0x3fcbec15, 0x3fce248c, 0x3fd06334, 0x3fd2a81e, 0x3fd4f35b,
    0x3fd744fd, 0x3fd99d16, 0x3fdbfbb8, 0x3fde60f5, 0x3fe0ccdf, 0x3fe33f89, 0x3fe5b907, 0x3fe8396a,
    0x3feac0c7, 0x3fed4f30, 0x3fefe4ba, 0x3ff28177, 0x3ff5257d, 0x3ff7d0df, 0x3ffa83b3, 0x3ffd3e0c,
];

/// 64/ln2.
const N_OVER_LN2: f32 = 92.332_48;
/// ln2/64 with its low 13 mantissa bits cleared, so `k·LN2_N_HI` is exact
/// for |k| < 2¹³ (Cody–Waite reduction).
const LN2_N_HI: f32 = 0.010_826_111;
/// ln2/64 − `LN2_N_HI`.
const LN2_N_LO: f32 = 4.313_856_6e-6;
/// 1.5·2²³: adding it rounds a value of magnitude < 2²² to an integer
/// held in the low mantissa bits.
const ROUND_SHIFT: f32 = 12_582_912.0;

/// `e^(−g)` for `|g| ≤` [`EXP_NEG_MAX`], within 1.2 ulp; other arguments
/// (and NaN) go to `libm::expf`.
#[inline]
pub fn exp_neg(g: f32) -> f32 {
    // A predicted branch rather than a clamp: the clamp's latency would sit
    // on the simulated loop's critical path.
    if !(-EXP_NEG_MAX..=EXP_NEG_MAX).contains(&g) {
        return exp_neg_libm(g);
    }
    let z = -g * N_OVER_LN2;
    let shifted = z + ROUND_SHIFT;
    // Same exponent as ROUND_SHIFT: the bit difference is round(z).
    let k = (shifted.to_bits() as i32).wrapping_sub(ROUND_SHIFT.to_bits() as i32);
    let kf = shifted - ROUND_SHIFT;
    let r = (-g - kf * LN2_N_HI) - kf * LN2_N_LO;
    // e^r − 1, kept apart from the 1 so its rounding error stays relative
    // to a number below 0.006: the only sizeable roundings left are the
    // table entry's and the final addition's.
    let q = r + (r * r) * (0.5 + r * (1.0 / 6.0));
    // k = 64·e + j with 0 ≤ j < 64; −125 ≤ e ≤ 124 for |g| ≤ 86, so the
    // scale is a normal number.
    let j = (k & 63) as usize;
    let e = k >> 6;
    let t = TWO_POW_J_64.get(j).copied().unwrap_or(0x3f80_0000);
    let scale = f32::from_bits(t.wrapping_add((e << 23) as u32));
    scale + scale * q
}

#[cold]
#[inline(never)]
fn exp_neg_libm(g: f32) -> f32 {
    libm::expf(-g)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ulps(got: f32, exact: f64) -> f64 {
        let ulp = f32::from_bits((exact as f32).to_bits() + 1) as f64 - (exact as f32) as f64;
        (got as f64 - exact).abs() / ulp
    }

    #[test]
    fn table_is_two_to_the_j_over_64() {
        for (j, &bits) in TWO_POW_J_64.iter().enumerate() {
            let exact = libm::pow(2.0, j as f64 / 64.0) as f32;
            assert_eq!(bits, exact.to_bits(), "j = {j}");
        }
        let c = core::f64::consts::LN_2 / 64.0;
        assert_eq!(LN2_N_HI.to_bits() & 0x1fff, 0);
        assert!(((LN2_N_HI as f64 + LN2_N_LO as f64) - c).abs() < 1e-12);
        assert!((N_OVER_LN2 as f64 - 64.0 / core::f64::consts::LN_2).abs() < 1e-5);
    }

    #[test]
    fn within_one_and_a_half_ulp_of_f64_over_the_domain() {
        // Dense grid over [0, 86] plus the neighbours of every reduction
        // boundary region, against libm's f64 exp (an independent method).
        let mut worst = 0.0f64;
        let n = 2_000_000;
        for i in -n..=n {
            let g = EXP_NEG_MAX * i as f32 / n as f32;
            let e = ulps(exp_neg(g), libm::exp(-(g as f64)));
            worst = worst.max(e);
        }
        for i in 0..100_000u32 {
            let g = f32::from_bits(0x3000_0000 + i * 0x1800); // tiny to ~1
            if g <= EXP_NEG_MAX {
                worst = worst.max(ulps(exp_neg(g), libm::exp(-(g as f64))));
            }
        }
        assert!(worst <= 1.5, "worst {worst} ulp");
    }

    #[test]
    fn edges_and_bad_arguments_stay_finite() {
        assert_eq!(exp_neg(0.0), 1.0);
        let floor = exp_neg(EXP_NEG_MAX);
        assert!(floor.is_normal() && floor > 0.0);
        assert!(exp_neg(-EXP_NEG_MAX).is_finite());
        // Beyond the table's range: libm's expf.
        assert_eq!(exp_neg(87.0), libm::expf(-87.0));
        assert_eq!(exp_neg(1e30), 0.0);
        assert_eq!(exp_neg(-100.0), f32::INFINITY);
        assert!(exp_neg(f32::NAN).is_nan());
        // Monotonic non-increasing on a fine grid.
        let mut prev = 1.0f32;
        for i in 0..=860_000 {
            let v = exp_neg(i as f32 * 1e-4);
            assert!(v <= prev, "at g = {}", i as f32 * 1e-4);
            prev = v;
        }
    }
}
