//! Seedable white Gaussian noise for the plant model, `no_std`.
//!
//! PCG32 (O'Neill's `pcg32`, XSH-RR output on a 64-bit LCG) feeds
//! Marsaglia and Tsang's ziggurat (J. Stat. Softw. 5(8), 2000; 128 layers):
//! 97 % of the samples cost one 32-bit draw, a table lookup, a compare and
//! a multiplication; the rest fall into a wedge (one `expf`) or the tail
//! (two `logf`). Unlike the paper's `RNOR`, the layer index, the sign and
//! the 24-bit magnitude come from disjoint bits of the draw, so layer and
//! value are independent (Doornik, 2005). Written here rather than taken from
//! `rand`/`rand_distr` because the same seed must give the *same* noise
//! sequence bit for bit on the host simulator, the emulated board and the
//! Cortex-M firmware (the processor-in-the-loop test compares their maps):
//! the tables are `f32` constants (the tests recompute them in `f64`) and
//! `libm`'s `f32` functions are pure Rust and platform-independent, while
//! `rand_distr`'s sampler works in `f64` tables whose rounding on a
//! soft-float target we would have to re-verify.

/// PCG32 random number generator.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Pcg32 {
    state: u64,
    inc: u64,
}

const MULTIPLIER: u64 = 6_364_136_223_846_793_005;

impl Pcg32 {
    /// A generator from a seed and a stream id (any values).
    pub fn new(seed: u64, stream: u64) -> Self {
        let mut rng = Self {
            state: 0,
            inc: (stream << 1) | 1,
        };
        rng.next_u32();
        rng.state = rng.state.wrapping_add(seed);
        rng.next_u32();
        rng
    }

    /// The next 32 random bits.
    #[inline]
    pub fn next_u32(&mut self) -> u32 {
        let old = self.state;
        self.state = old.wrapping_mul(MULTIPLIER).wrapping_add(self.inc);
        let xorshifted = (((old >> 18) ^ old) >> 27) as u32;
        let rot = (old >> 59) as u32;
        xorshifted.rotate_right(rot)
    }

    /// Uniform in [−1, 1) on a 2⁻²³ grid.
    #[inline]
    pub fn uniform_signed(&mut self) -> f32 {
        (self.next_u32() >> 8) as f32 * (1.0 / 8_388_608.0) - 1.0
    }

    /// Uniform in (0, 1]: never zero, so `ln` is finite.
    #[inline]
    pub fn uniform_open0(&mut self) -> f32 {
        ((self.next_u32() >> 8) as f32 + 1.0) * (1.0 / 16_777_216.0)
    }
}

/// Right edge of the ziggurat's base layer (Marsaglia and Tsang, 128 layers).
const R: f32 = 3.442_62;

// Ziggurat tables (`tests::tables_follow_marsaglia_tsang` recomputes them):
// `K[i]`: a 24-bit magnitude below it lies wholly under the curve in layer
// i; `W[i]`: layer i's width over 2²⁴ (`f32` bits); `F[i]`: e^(−x_i²/2) at
// its right edge (`f32` bits).
const K: [u32; 128] = [
    15555140, 0, 12590646, 14272655, 14988941, 15384586, 15635011, 15807563, 15933579, 16029596,
    16105157, 16166149, 16216401, 16258510, 16294297, 16325080, 16351833, 16375293, 16396028,
    16414481, 16431004, 16445882, 16459345, 16471580, 16482746, 16492973, 16502371, 16511033,
    16519041, 16526461, 16533355, 16539771, 16545757, 16551350, 16556586, 16561495, 16566103,
    16570436, 16574514, 16578356, 16581979, 16585400, 16588632, 16591687, 16594578, 16597313,
    16599904, 16602357, 16604681, 16606884, 16608971, 16610948, 16612821, 16614596, 16616275,
    16617864, 16619366, 16620785, 16622124, 16623386, 16624574, 16625689, 16626734, 16627712,
    16628623, 16629469, 16630252, 16630973, 16631633, 16632232, 16632772, 16633253, 16633676,
    16634040, 16634345, 16634592, 16634780, 16634909, 16634978, 16634986, 16634933, 16634816,
    16634636, 16634389, 16634074, 16633688, 16633230, 16632697, 16632084, 16631389, 16630608,
    16629736, 16628767, 16627697, 16626519, 16625225, 16623807, 16622256, 16620562, 16618713,
    16616695, 16614493, 16612090, 16609464, 16606592, 16603448, 16599998, 16596205, 16592024,
    16587401, 16582272, 16576558, 16570162, 16562964, 16554811, 16545510, 16534808, 16522367,
    16507732, 16490264, 16469044, 16442689, 16409025, 16364393, 16302110, 16208407, 16049218,
    15707337,
];
const W: [u32; 128] = [
    0x346da334, 0x328b6da4, 0x32b9ca49, 0x32da647f, 0x32f472bb, 0x330549b7, 0x330f0673, 0x3317cc6b,
    0x331fd5f7, 0x33274a60, 0x332e457f, 0x3334dbd9, 0x333b1d0b, 0x33411543, 0x3346ce35, 0x334c4fc3,
    0x3351a069, 0x3356c593, 0x335bc3d4, 0x33609f16, 0x33655ab5, 0x3369f9a0, 0x336e7e66, 0x3372eb48,
    0x33774247, 0x337b852c, 0x337fb591, 0x3381ea74, 0x3383f23f, 0x3385f2c2, 0x3387ec89, 0x3389e012,
    0x338bcdd4, 0x338db63a, 0x338f99aa, 0x33917880, 0x33935314, 0x339529b8, 0x3396fcb8, 0x3398cc5d,
    0x339a98ec, 0x339c62a4, 0x339e29c3, 0x339fee85, 0x33a1b120, 0x33a371cc, 0x33a530bb, 0x33a6ee1f,
    0x33a8aa28, 0x33aa6506, 0x33ac1ee4, 0x33add7f1, 0x33af9055, 0x33b1483d, 0x33b2ffd1, 0x33b4b73b,
    0x33b66ea2, 0x33b8262f, 0x33b9de0a, 0x33bb965b, 0x33bd4f48, 0x33bf08fa, 0x33c0c398, 0x33c27f4a,
    0x33c43c39, 0x33c5fa8e, 0x33c7ba71, 0x33c97c0d, 0x33cb3f8d, 0x33cd051c, 0x33cecce7, 0x33d0971c,
    0x33d263ea, 0x33d43382, 0x33d60616, 0x33d7dbda, 0x33d9b504, 0x33db91cb, 0x33dd726a, 0x33df571e,
    0x33e14027, 0x33e32dc6, 0x33e52042, 0x33e717e6, 0x33e914fd, 0x33eb17db, 0x33ed20d5, 0x33ef304a,
    0x33f1469a, 0x33f3642d, 0x33f58975, 0x33f7b6e7, 0x33f9ed05, 0x33fc2c58, 0x33fe7576, 0x3400647f,
    0x340193d1, 0x3402c90f, 0x340404a0, 0x340546f7, 0x3406908f, 0x3407e1f2, 0x34093bb9, 0x340a9e8b,
    0x340c0b26, 0x340d825c, 0x340f051a, 0x3410946f, 0x3412318c, 0x3413ddd1, 0x34159ad5, 0x34176a70,
    0x34194ecc, 0x341b4a7a, 0x341d608e, 0x341f94c2, 0x3421ebae, 0x34246b0c, 0x34271a2b, 0x342a0290,
    0x342d30f7, 0x3430b700, 0x3434ae16, 0x34393cef, 0x343ea2f6, 0x3445539f, 0x344e4706, 0x345c53e2,
];
const F: [u32; 128] = [
    0x3f800000, 0x3f76ae78, 0x3f6fb039, 0x3f69bd3a, 0x3f646c92, 0x3f5f8cdb, 0x3f5b0216, 0x3f56ba86,
    0x3f52aa0c, 0x3f4ec7f0, 0x3f4b0da6, 0x3f47761e, 0x3f43fd53, 0x3f40a003, 0x3f3d5b7d, 0x3f3a2d82,
    0x3f37142b, 0x3f340dd6, 0x3f311918, 0x3f2e34b7, 0x3f2b5f9d, 0x3f2898d4, 0x3f25df84, 0x3f2332e7,
    0x3f20924f, 0x3f1dfd1c, 0x3f1b72bd, 0x3f18f2b1, 0x3f167c7d, 0x3f140fb5, 0x3f11abf3, 0x3f0f50d9,
    0x3f0cfe12, 0x3f0ab34c, 0x3f08703e, 0x3f0634a1, 0x3f040036, 0x3f01d2c0, 0x3eff580d, 0x3efb17a7,
    0x3ef6e3ec, 0x3ef2bc7d, 0x3eeea102, 0x3eea9128, 0x3ee68ca0, 0x3ee29320, 0x3edea460, 0x3edac01e,
    0x3ed6e61c, 0x3ed3161b, 0x3ecf4fe5, 0x3ecb9342, 0x3ec7dffe, 0x3ec435e9, 0x3ec094d4, 0x3ebcfc92,
    0x3eb96cf8, 0x3eb5e5de, 0x3eb2671e, 0x3eaef092, 0x3eab8216, 0x3ea81b8a, 0x3ea4bccc, 0x3ea165bf,
    0x3e9e1644, 0x3e9ace41, 0x3e978d98, 0x3e945432, 0x3e9121f5, 0x3e8df6cb, 0x3e8ad29c, 0x3e87b554,
    0x3e849ede, 0x3e818f27, 0x3e7d0c3a, 0x3e77075b, 0x3e710f91, 0x3e6b24bc, 0x3e6546c0, 0x3e5f757f,
    0x3e59b0df, 0x3e53f8c8, 0x3e4e4d22, 0x3e48add7, 0x3e431ad5, 0x3e3d9407, 0x3e38195e, 0x3e32aaca,
    0x3e2d483e, 0x3e27f1ad, 0x3e22a70d, 0x3e1d6855, 0x3e18357f, 0x3e130e85, 0x3e0df364, 0x3e08e41b,
    0x3e03e0aa, 0x3dfdd226, 0x3df3fab7, 0x3dea3b16, 0x3de09356, 0x3dd7038f, 0x3dcd8bdf, 0x3dc42c6b,
    0x3dbae55f, 0x3db1b6eb, 0x3da8a14c, 0x3d9fa4c4, 0x3d96c1a1, 0x3d8df83b, 0x3d8548f8, 0x3d79689a,
    0x3d68757b, 0x3d57b9c6, 0x3d4736da, 0x3d36ee4f, 0x3d26e1fe, 0x3d171416, 0x3d07872a, 0x3cf07ca9,
    0x3cd27abd, 0x3cb511fd, 0x3c984e77, 0x3c788042, 0x3c41fa5f, 0x3c0d4db6, 0x3bb5d458, 0x3b2ef4f2,
];

/// Standard normal samples by the ziggurat method.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gaussian {
    rng: Pcg32,
}

impl Gaussian {
    /// A generator with the given seed.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Pcg32::new(seed, 0x5_0d_1a),
        }
    }

    /// One N(0, 1) sample.
    #[inline]
    pub fn sample(&mut self) -> f32 {
        loop {
            let bits = self.rng.next_u32();
            let layer = (bits & 127) as usize;
            let negative = bits & 128 != 0;
            let magnitude = bits >> 8;
            let (k, w) = match (K.get(layer), W.get(layer)) {
                (Some(&k), Some(&w)) => (k, f32::from_bits(w)),
                _ => continue, // unreachable: layer < 128
            };
            let x = magnitude as f32 * w;
            if magnitude < k {
                return if negative { -x } else { x };
            }
            if let Some(x) = self.outside_core(layer, x) {
                return if negative { -x } else { x };
            }
        }
    }

    /// The rare draws (3 %) outside a layer's core rectangle: the tail
    /// beyond [`R`] for the base layer, else a wedge under the curve.
    /// `None`: rejected, draw again.
    #[cold]
    fn outside_core(&mut self, layer: usize, x: f32) -> Option<f32> {
        if layer == 0 {
            // Marsaglia's tail method: x = −ln(u₁)/R, accept if −2·ln(u₂) > x².
            loop {
                let t = -libm::logf(self.rng.uniform_open0()) * (1.0 / R);
                let y = -libm::logf(self.rng.uniform_open0());
                if y + y > t * t {
                    return Some(R + t);
                }
            }
        }
        let (lo, hi) = match (F.get(layer), F.get(layer - 1)) {
            (Some(&lo), Some(&hi)) => (f32::from_bits(lo), f32::from_bits(hi)),
            _ => return None,
        };
        let y = lo + self.rng.uniform_open0() * (hi - lo);
        (y < libm::expf(-0.5 * x * x)).then_some(x)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pcg32_matches_reference_vector() {
        // Reference output of pcg32 (pcg-c-basic demo: seed 42, stream 54).
        let mut rng = Pcg32::new(42, 54);
        let expected = [
            0xa15c_02b7u32,
            0x7b47_f409,
            0xba1d_3330,
            0x83d2_f293,
            0xbfa4_784b,
            0xcbed_606e,
        ];
        for e in expected {
            assert_eq!(rng.next_u32(), e);
        }
    }

    #[test]
    fn gaussian_moments() {
        let mut g = Gaussian::new(7);
        let n = 200_000;
        let (mut s1, mut s2, mut s4) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let x = g.sample() as f64;
            s1 += x;
            s2 += x * x;
            s4 += x * x * x * x;
        }
        let mean = s1 / n as f64;
        let var = s2 / n as f64 - mean * mean;
        let kurt = s4 / n as f64 / (var * var);
        // Standard errors: mean 1/√n = 0.0022, var √(2/n) = 0.0032, kurtosis ≈ 0.011.
        assert!(mean.abs() < 0.01, "mean {mean}");
        assert!((var - 1.0).abs() < 0.015, "var {var}");
        assert!((kurt - 3.0).abs() < 0.06, "kurtosis {kurt}");
    }

    #[test]
    fn tables_follow_marsaglia_tsang() {
        // zigset() of the paper, in f64 with libm: an independent
        // recomputation of the constants above.
        let m1 = 16_777_216.0f64;
        let mut dn = 3.442_619_855_899f64;
        let vn = 9.912_563_035_262_17e-3f64;
        let mut tn = dn;
        let q = vn / libm::exp(-0.5 * dn * dn);
        let mut k = [0u32; 128];
        let mut w = [0f64; 128];
        let mut f = [0f64; 128];
        k[0] = (dn / q * m1) as u32;
        w[0] = q / m1;
        w[127] = dn / m1;
        f[0] = 1.0;
        f[127] = libm::exp(-0.5 * dn * dn);
        for i in (1..127).rev() {
            dn = libm::sqrt(-2.0 * libm::log(vn / dn + libm::exp(-0.5 * dn * dn)));
            k[i + 1] = (dn / tn * m1) as u32;
            tn = dn;
            f[i] = libm::exp(-0.5 * dn * dn);
            w[i] = dn / m1;
        }
        for i in 0..128 {
            assert_eq!(K[i], k[i], "K[{i}]");
            assert_eq!(W[i], (w[i] as f32).to_bits(), "W[{i}]");
            assert_eq!(F[i], (f[i] as f32).to_bits(), "F[{i}]");
        }
        assert!((R as f64 - 3.442_619_855_899).abs() < 1e-6);
    }

    /// Φ(x), the standard normal CDF, from libm's erfc.
    fn phi(x: f64) -> f64 {
        0.5 * libm::erfc(-x / core::f64::consts::SQRT_2)
    }

    #[test]
    fn gaussian_matches_the_normal_cdf() {
        // Kolmogorov–Smirnov on a 1/64-σ histogram of 2·10⁶ samples: the
        // largest CDF difference must stay below the 0.1 % critical value
        // 1.95/√n; the tails beyond 3σ and 4σ (wedges and tail method)
        // must hold their probabilities within 4 standard errors.
        let n = 2_000_000usize;
        let mut g = Gaussian::new(11);
        const BINS: usize = 64 * 12;
        let mut hist = [0u32; BINS];
        let (mut beyond3, mut beyond4) = (0u32, 0u32);
        for _ in 0..n {
            let x = g.sample() as f64;
            let b = ((x + 6.0) * 64.0).floor();
            if (0.0..BINS as f64).contains(&b) {
                hist[b as usize] += 1;
            }
            beyond3 += u32::from(x.abs() > 3.0);
            beyond4 += u32::from(x.abs() > 4.0);
        }
        let mut cum = 0u64;
        let mut worst = 0.0f64;
        for (i, &h) in hist.iter().enumerate() {
            cum += h as u64;
            let edge = (i + 1) as f64 / 64.0 - 6.0;
            worst = worst.max((cum as f64 / n as f64 - phi(edge)).abs());
        }
        assert!(worst < 1.95 / (n as f64).sqrt(), "KS distance {worst}");
        for (count, at) in [(beyond3, 3.0), (beyond4, 4.0)] {
            let p = 2.0 * phi(-at);
            let se = (p * (1.0 - p) / n as f64).sqrt();
            let got = count as f64 / n as f64;
            assert!((got - p).abs() < 4.0 * se, "P(|x| > {at}) = {got} vs {p}");
        }
    }

    #[test]
    fn successive_samples_are_uncorrelated() {
        // Lag-1 and lag-2 autocorrelation of 10⁶ samples: standard error 10⁻³.
        let n = 1_000_000;
        let mut g = Gaussian::new(5);
        // `b`: the previous sample, `a`: the one before.
        let (mut a, mut b) = (g.sample() as f64, g.sample() as f64);
        let (mut c1, mut c2, mut s2) = (0.0f64, 0.0f64, 0.0f64);
        for _ in 0..n {
            let x = g.sample() as f64;
            c1 += x * b;
            c2 += x * a;
            s2 += x * x;
            a = b;
            b = x;
        }
        assert!((c1 / s2).abs() < 5e-3, "lag 1: {}", c1 / s2);
        assert!((c2 / s2).abs() < 5e-3, "lag 2: {}", c2 / s2);
    }

    #[test]
    fn same_seed_same_sequence() {
        let mut a = Gaussian::new(3);
        let mut b = Gaussian::new(3);
        let mut c = Gaussian::new(4);
        let va: [f32; 8] = core::array::from_fn(|_| a.sample());
        let vb: [f32; 8] = core::array::from_fn(|_| b.sample());
        let vc: [f32; 8] = core::array::from_fn(|_| c.sample());
        assert_eq!(va, vb);
        assert_ne!(va, vc);
    }
}
