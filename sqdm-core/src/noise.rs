//! Seedable white Gaussian noise for the plant model, `no_std`.
//!
//! PCG32 (O'Neill's `pcg32`, XSH-RR output on a 64-bit LCG) feeds
//! Marsaglia's polar method in `f32` (one `ln` and one `sqrt` per pair of
//! samples, no trigonometry; 21 % of the uniform pairs are rejected). Written here rather than taken from
//! `rand`/`rand_distr` because the same seed must give the *same* noise
//! sequence bit for bit on the host simulator, the emulated board and the
//! Cortex-M firmware (the processor-in-the-loop test compares their maps):
//! `libm`'s `f32` functions are pure Rust and platform-independent, while
//! `rand_distr`'s normal sampler works in `f64` tables whose rounding on a
//! soft-float target we would have to re-verify. It is 40 lines.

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

/// Standard normal samples by Marsaglia's polar method (pairs, cached).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Gaussian {
    rng: Pcg32,
    spare: Option<f32>,
}

impl Gaussian {
    /// A generator with the given seed.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Pcg32::new(seed, 0x5_0d_1a),
            spare: None,
        }
    }

    /// One N(0, 1) sample.
    #[inline]
    pub fn sample(&mut self) -> f32 {
        if let Some(s) = self.spare.take() {
            return s;
        }
        loop {
            let u = self.rng.uniform_signed();
            let v = self.rng.uniform_signed();
            let s = u * u + v * v;
            if s < 1.0 && s > 0.0 {
                let m = libm::sqrtf(-2.0 * libm::logf(s) / s);
                self.spare = Some(v * m);
                return u * m;
            }
        }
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
