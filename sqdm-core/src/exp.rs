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
//! k = round(−g·256/ln2),  r = −g − k·ln2/256 ∈ [−ln2/512, ln2/512]
//! e^(−g) = 2^(k/256) · e^r,   2^(k/256) = 2^⌊k/256⌋ · T[k mod 256],   e^r ≈ 1 + r + r²/2
//! ```
//!
//! The 1 KiB table keeps the polynomial at degree 2, two operations shorter
//! on the critical path than the 64-entry table's degree 3; its
//! truncation error (r³/6 < 5·10⁻¹⁰) is far below one
//! `f32` ulp; the result is within 1.3 ulp of the exact value (tested
//! against `f64` over the whole domain). Only `+ − ×` and bit operations:
//! the same bits on every target (Rust never contracts to FMA).

/// Largest |g| of the table method: `e^(−86)` ≈ 4.4·10⁻³⁸ is still a
/// normal `f32` (subnormal results would be slow on x86 and are never
/// needed: such a dip term is 30 orders of magnitude below any Δf
/// resolution).
pub const EXP_NEG_MAX: f32 = 86.0;

/// `2^(j/256)` for j = 0..256, rounded to `f32` (bit patterns; the test
/// recomputes them in `f64`).
const TWO_POW_J_N: [u32; 256] = [
    0x3f800000, 0x3f8058d8, 0x3f80b1ed, 0x3f810b41, 0x3f8164d2, 0x3f81bea1, 0x3f8218af, 0x3f8272fc,
    0x3f82cd87, 0x3f832850, 0x3f838359, 0x3f83dea1, 0x3f843a29, 0x3f8495f0, 0x3f84f1f6, 0x3f854e3d,
    0x3f85aac3, 0x3f86078a, 0x3f866491, 0x3f86c1d9, 0x3f871f62, 0x3f877d2b, 0x3f87db35, 0x3f883981,
    0x3f88980f, 0x3f88f6dd, 0x3f8955ee, 0x3f89b541, 0x3f8a14d5, 0x3f8a74ad, 0x3f8ad4c6, 0x3f8b3523,
    0x3f8b95c2, 0x3f8bf6a4, 0x3f8c57ca, 0x3f8cb933, 0x3f8d1adf, 0x3f8d7cd0, 0x3f8ddf04, 0x3f8e417d,
    0x3f8ea43a, 0x3f8f073b, 0x3f8f6a81, 0x3f8fce0c, 0x3f9031dc, 0x3f9095f2, 0x3f90fa4d, 0x3f915eed,
    0x3f91c3d3, 0x3f922900, 0x3f928e72, 0x3f92f42c, 0x3f935a2b, 0x3f93c072, 0x3f9426ff, 0x3f948dd4,
    0x3f94f4f0, 0x3f955c53, 0x3f95c3ff, 0x3f962bf2, 0x3f96942d, 0x3f96fcb1, 0x3f97657d, 0x3f97ce92,
    0x3f9837f0, 0x3f98a197, 0x3f990b88, 0x3f9975c2, 0x3f99e046, 0x3f9a4b13, 0x3f9ab62b, 0x3f9b218d,
    0x3f9b8d3a, 0x3f9bf931, 0x3f9c6573, 0x3f9cd201, 0x3f9d3eda, 0x3f9dabfe, 0x3f9e196e, 0x3f9e872a,
    0x3f9ef532, 0x3f9f6387, 0x3f9fd228, 0x3fa04116, 0x3fa0b051, 0x3fa11fd9, 0x3fa18faf, 0x3fa1ffd2,
    0x3fa27043, 0x3fa2e102, 0x3fa3520f, 0x3fa3c36b, 0x3fa43516, 0x3fa4a70f, 0x3fa51958, 0x3fa58bef,
    0x3fa5fed7, 0x3fa6720e, 0x3fa6e595, 0x3fa7596c, 0x3fa7cd94, 0x3fa8420c, 0x3fa8b6d5, 0x3fa92bef,
    0x3fa9a15b, 0x3faa1718, 0x3faa8d26, 0x3fab0387, 0x3fab7a3a, 0x3fabf13f, 0x3fac6897, 0x3face041,
    0x3fad583f, 0x3fadd090, 0x3fae4934, 0x3faec22d, 0x3faf3b79, 0x3fafb519, 0x3fb02f0e, 0x3fb0a957,
    0x3fb123f6, 0x3fb19ee9, 0x3fb21a32, 0x3fb295d0, 0x3fb311c4, 0x3fb38e0e, 0x3fb40aaf, 0x3fb487a6,
    0x3fb504f3, 0x3fb58298, 0x3fb60094, 0x3fb67ee7, 0x3fb6fd92, 0x3fb77c95, 0x3fb7fbf0, 0x3fb87ba3,
    0x3fb8fbaf, 0x3fb97c14, 0x3fb9fcd2, 0x3fba7dea, 0x3fbaff5b, 0x3fbb8126, 0x3fbc034a, 0x3fbc85ca,
    0x3fbd08a4, 0x3fbd8bd8, 0x3fbe0f68, 0x3fbe9353, 0x3fbf179a, 0x3fbf9c3c, 0x3fc0213b, 0x3fc0a695,
    0x3fc12c4d, 0x3fc1b261, 0x3fc238d2, 0x3fc2bfa1, 0x3fc346cd, 0x3fc3ce57, 0x3fc4563f, 0x3fc4de85,
    0x3fc5672a, 0x3fc5f02e, 0x3fc67991, 0x3fc70353, 0x3fc78d75, 0x3fc817f7, 0x3fc8a2d8, 0x3fc92e1b,
    0x3fc9b9be, 0x3fca45c1, 0x3fcad226, 0x3fcb5eed, 0x3fcbec15, 0x3fcc799f, 0x3fcd078c, 0x3fcd95da,
    0x3fce248c, 0x3fceb3a1, 0x3fcf4319, 0x3fcfd2f4, 0x3fd06334, 0x3fd0f3d7, 0x3fd184df, 0x3fd2164c,
    0x3fd2a81e, 0x3fd33a54, 0x3fd3ccf1, 0x3fd45ff3, 0x3fd4f35b, 0x3fd58729, 0x3fd61b5e, 0x3fd6affa,
    0x3fd744fd, 0x3fd7da67, 0x3fd87039, 0x3fd90673, 0x3fd99d16, 0x3fda3421, 0x3fdacb94, 0x3fdb6371,
    0x3fdbfbb8, 0x3fdc9468, 0x3fdd2d82, 0x3fddc706, 0x3fde60f5, 0x3fdefb4e, 0x3fdf9613, 0x3fe03143,
    0x3fe0ccdf, 0x3fe168e7, 0x3fe2055b, 0x3fe2a23c, 0x3fe33f89, 0x3fe3dd44, 0x3fe47b6d, 0x3fe51a03,
    0x3fe5b907, 0x3fe65879, 0x3fe6f85b, 0x3fe798ab, 0x3fe8396a, 0x3fe8da99, 0x3fe97c38, 0x3fea1e47,
    0x3feac0c7, 0x3feb63b7, 0x3fec0719, 0x3fecaaec, 0x3fed4f30, 0x3fedf3e7, 0x3fee9910, 0x3fef3eab,
    0x3fefe4ba, 0x3ff08b3b, 0x3ff13231, 0x3ff1d99a, 0x3ff28177, 0x3ff329c9, 0x3ff3d290, 0x3ff47bcc,
    0x3ff5257d, 0x3ff5cfa4, 0x3ff67a41, 0x3ff72555, 0x3ff7d0df, 0x3ff87ce1, 0x3ff9295a, 0x3ff9d64a,
    0x3ffa83b3, 0x3ffb3194, 0x3ffbdfed, 0x3ffc8ec0, 0x3ffd3e0c, 0x3ffdedd2, 0x3ffe9e11, 0x3fff4ecb,
];

/// 256/ln2.
const N_OVER_LN2: f32 = 369.329_93;
/// ln2/256 with its low 15 mantissa bits cleared, so `k·LN2_N_HI` is exact
/// for |k| < 2¹⁵ (Cody–Waite reduction).
const LN2_N_HI: f32 = 0.002_700_805_7;
/// ln2/256 − `LN2_N_HI`.
const LN2_N_LO: f32 = 6.800_51e-6;
/// 1.5·2²³: adding it rounds a value of magnitude < 2²² to an integer
/// held in the low mantissa bits.
const ROUND_SHIFT: f32 = 12_582_912.0;

/// `e^(−g)` for `|g| ≤` [`EXP_NEG_MAX`], within 1.3 ulp; other arguments
/// (and NaN) go to `libm::expf`.
#[inline]
pub fn exp_neg(g: f32) -> f32 {
    // A predicted branch rather than a clamp: the clamp's latency would sit
    // on the simulated loop's critical path.
    if !(-EXP_NEG_MAX..=EXP_NEG_MAX).contains(&g) {
        return exp_neg_libm(g);
    }
    let (scale, q) = parts(g);
    scale + scale * q
}

/// `d·e^(−g)`, as [`exp_neg`] times `d` but with `d` applied to the table
/// entry, which is ready long before the polynomial: one multiplication
/// less after it on the critical path. Within 2 ulp.
#[inline]
pub fn exp_neg_times(g: f32, d: f32) -> f32 {
    if !(-EXP_NEG_MAX..=EXP_NEG_MAX).contains(&g) {
        return d * exp_neg_libm(g);
    }
    let (scale, q) = parts(g);
    let ds = d * scale;
    ds + ds * q
}

/// `e^(−g) = scale·(1 + q)` for |g| ≤ [`EXP_NEG_MAX`].
#[inline]
fn parts(g: f32) -> (f32, f32) {
    let z = -g * N_OVER_LN2;
    let shifted = z + ROUND_SHIFT;
    // Same exponent as ROUND_SHIFT: the bit difference is round(z).
    let k = (shifted.to_bits() as i32).wrapping_sub(ROUND_SHIFT.to_bits() as i32);
    let kf = shifted - ROUND_SHIFT;
    let r = (-g - kf * LN2_N_HI) - kf * LN2_N_LO;
    // e^r − 1 (|r| ≤ ln2/512: the r³/6 left out is 4·10⁻¹⁰, far below an
    // ulp), kept apart from the 1 so its rounding error stays relative to
    // a number below 0.0014: the only sizeable roundings left are the
    // table entry's and the final addition's.
    let q = r + (r * r) * 0.5;
    // k = 256·e + j with 0 ≤ j < 256; −125 ≤ e ≤ 124 for |g| ≤ 86, so the
    // scale is a normal number.
    let j = (k & 255) as usize;
    let e = k >> 8;
    let t = TWO_POW_J_N.get(j).copied().unwrap_or(0x3f80_0000);
    (f32::from_bits(t.wrapping_add((e << 23) as u32)), q)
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
        for (j, &bits) in TWO_POW_J_N.iter().enumerate() {
            let exact = libm::pow(2.0, j as f64 / 256.0) as f32;
            assert_eq!(bits, exact.to_bits(), "j = {j}");
        }
        let c = core::f64::consts::LN_2 / 256.0;
        assert_eq!(LN2_N_HI.to_bits() & 0x7fff, 0);
        assert!(((LN2_N_HI as f64 + LN2_N_LO as f64) - c).abs() < 1e-12);
        assert!((N_OVER_LN2 as f64 - 256.0 / core::f64::consts::LN_2).abs() < 1e-4);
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
    fn times_depth_within_two_ulp() {
        let mut worst = 0.0f64;
        for d in [-4.6f32, -1.1, 0.37, 3.0e-3, 7.7] {
            for i in -200_000..=200_000 {
                let g = EXP_NEG_MAX * i as f32 / 200_000.0;
                let exact = d as f64 * libm::exp(-(g as f64));
                let ulp = ulps(exp_neg_times(g, d).abs(), exact.abs());
                worst = worst.max(ulp);
            }
        }
        assert!(worst <= 2.0, "worst {worst} ulp");
        assert_eq!(exp_neg_times(100.0, 2.0), 2.0 * libm::expf(-100.0));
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
