//! The microscope as a plant (Sec. II-C), so a board or a test can emulate it.
//!
//! Vb → static spectrum Δf(Vb) → PLL (unity-DC-gain first-order system,
//! bandwidth ω_PLL) → additive white Gaussian noise → measured Δf.
//!
//! The DAC holds Vb between samples, so the PLL is discretised exactly by
//! the step-invariant section of [`crate::filter`]: the value measured at
//! sample n responds to the bias applied during the previous sample period.
//! This is the one-sample delay the ESC compensation accounts for.

use crate::error::ParamError;
use crate::filter::FirstOrder;
use crate::noise::Gaussian;
use crate::spectrum::{DipPositions, Spectrum, SpectrumParams};

/// Plant parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PlantParams {
    /// The spectrum model (Tab. I by default).
    pub spectrum: SpectrumParams,
    /// PLL bandwidth ω_PLL in rad/s (paper: 10 s⁻¹ from a step-response fit).
    pub pll_omega: f32,
    /// Standard deviation of the white measurement noise on Δf, Hz
    /// (paper: 0.03 Hz). Zero gives a noise-free plant.
    pub noise_sigma: f32,
}

impl PlantParams {
    /// The paper's simulation plant: Tab. I, ω_PLL = 10 s⁻¹, σ = 0.03 Hz.
    pub const fn paper() -> Self {
        Self {
            spectrum: SpectrumParams::paper(),
            pll_omega: 10.0,
            noise_sigma: 0.03,
        }
    }
}

/// The σ per sample, Hz, of white noise with the one-sided amplitude
/// spectral density `asd` (Hz/√Hz) sampled every `ts` (s): `σ =
/// asd·√(1/(2·Ts))`, the noise power `asd²` spread over the band from 0 to
/// the Nyquist frequency 1/(2·Ts). A PLL's output noise has a density, so
/// a faster loop sees more noise per sample; the paper's σ = 0.03 Hz at
/// 5 ms is 3.0 mHz/√Hz.
pub fn noise_sigma_for_asd(asd: f32, ts: f32) -> f32 {
    asd * libm::sqrtf(0.5 / ts)
}

impl Default for PlantParams {
    fn default() -> Self {
        Self::paper()
    }
}

/// The emulated microscope: spectrum, PLL state and noise generator.
#[derive(Clone, Debug)]
pub struct Plant {
    spectrum: Spectrum,
    /// The spectrum with its dip depths multiplied by the PLL's input gain
    /// (see [`Self::apply`]).
    dips_into_pll: Spectrum,
    pll: FirstOrder<f32>,
    pll_state: f32,
    noise_sigma: f32,
    noise: Gaussian,
}

impl Plant {
    /// A plant sampled every `ts` s with noise seed `seed`, its PLL settled
    /// at the spectrum value of `vb0` with the dips at `dips`.
    pub fn new(
        params: &PlantParams,
        ts: f32,
        seed: u64,
        vb0: f32,
        dips: DipPositions,
    ) -> Result<Self, ParamError> {
        let spectrum = Spectrum::new(params.spectrum)?;
        let pll = FirstOrder::new("plant.pll_omega", params.pll_omega, ts)?;
        ParamError::check("plant.noise_sigma", params.noise_sigma, 0.0, 100.0)?;
        let b = pll.input_gain();
        let dips_into_pll = Spectrum::new(SpectrumParams {
            d_neg: params.spectrum.d_neg * b,
            d_pos: params.spectrum.d_pos * b,
            ..params.spectrum
        })?;
        Ok(Self {
            pll_state: spectrum.delta_f(vb0, dips),
            spectrum,
            dips_into_pll,
            pll,
            noise_sigma: params.noise_sigma,
            noise: Gaussian::new(seed),
        })
    }

    /// The spectrum model.
    pub fn spectrum(&self) -> &Spectrum {
        &self.spectrum
    }

    /// The noise-free PLL output (what the PLL would show without noise).
    pub fn pll_output(&self) -> f32 {
        self.pll_state
    }

    /// The ADC reading at the start of a sample period: the PLL output plus
    /// measurement noise.
    #[inline(always)]
    pub fn measure(&mut self) -> f32 {
        let noise = if self.noise_sigma > 0.0 {
            self.noise_sigma * self.noise.sample()
        } else {
            0.0
        };
        self.pll_state + noise
    }

    /// The DAC holds `vb` for one sample period with the dips at `dips`;
    /// the PLL follows the spectrum value over that period (exactly, for a
    /// held input).
    #[inline(always)]
    pub fn apply(&mut self, vb: f32, dips: DipPositions) {
        // The dip terms (an exponential) finish last, and the loop's next
        // sample waits for them: they come with the PLL's input gain folded
        // into their depths and enter its update with one addition; the
        // background takes the rest.
        let background = self.spectrum.background(vb);
        let dips = self.dips_into_pll.dips_sum(vb, dips);
        self.pll
            .lowpass_split(&mut self.pll_state, background, dips);
    }

    /// One sample period of a loop that computed `vb` from the previous
    /// reading: holds `vb` for the period ([`Self::apply`]), then returns the
    /// next ADC reading ([`Self::measure`]). The reading responds to `vb`
    /// one sample later: the loop delay the ESC compensation includes.
    #[inline]
    pub fn step(&mut self, vb: f32, dips: DipPositions) -> f32 {
        self.apply(vb, dips);
        self.measure()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A noise density is a property of time, not of samples: Δf averaged
    /// over a time T has variance asd²/(2T) whatever the sample period
    /// (white noise: σ²/N with N = T/Ts samples and σ² = asd²/(2·Ts)).
    #[test]
    fn a_noise_density_gives_the_same_averaged_noise_at_every_sample_period() {
        let asd = 3e-3f32;
        let block = 0.1f64;
        let expected = (asd as f64).powi(2) / (2.0 * block);
        let dips = SpectrumParams::paper_positions();
        for ts in [50e-6f32, 1e-3, 5e-3] {
            let params = PlantParams {
                noise_sigma: noise_sigma_for_asd(asd, ts),
                ..PlantParams::paper()
            };
            // Far from both dips, the PLL settled: Δf is the constant
            // background plus noise.
            let v = 1.5f32;
            let mut plant = Plant::new(&params, ts, 7, v, dips).unwrap();
            let n = (block / ts as f64).round() as usize;
            let blocks = 400usize;
            let mut means = [0.0f64; 400];
            for m in means.iter_mut() {
                *m = (0..n).map(|_| plant.step(v, dips) as f64).sum::<f64>() / n as f64;
            }
            let mean = means.iter().sum::<f64>() / blocks as f64;
            let var = means.iter().map(|m| (m - mean).powi(2)).sum::<f64>() / (blocks - 1) as f64;
            // 400 blocks: the variance estimate's relative sd is √(2/399) ≈ 7 %.
            assert!(
                (var / expected - 1.0).abs() < 0.25,
                "Ts = {ts}: block variance {var:e}, expected {expected:e}"
            );
        }
        // The paper's σ = 0.03 Hz at 5 ms.
        assert!((noise_sigma_for_asd(3e-3, 5e-3) - 0.03).abs() < 1e-6);
    }

    #[test]
    fn pll_step_response_is_first_order_with_one_sample_delay() {
        let params = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let dips = SpectrumParams::paper_positions();
        let ts = 5e-3;
        let v0 = 0.0f32;
        let v1 = 1.0f32;
        let mut plant = Plant::new(&params, ts, 1, v0, dips).unwrap();
        let s = *plant.spectrum();
        let (f0, f1) = (s.delta_f(v0, dips) as f64, s.delta_f(v1, dips) as f64);
        assert!((plant.measure() as f64 - f0).abs() < 1e-6);
        for n in 0..400 {
            // Bias stepped at t = 0, read at the end of each period.
            let y = plant.step(v1, dips) as f64;
            let t = (n + 1) as f64 * ts as f64;
            let expected = f1 + (f0 - f1) * (-10.0 * t).exp();
            assert!((y - expected).abs() < 1e-5, "n={n}: {y} vs {expected}");
        }
    }

    #[test]
    fn noise_has_configured_sigma() {
        let params = PlantParams::paper();
        let dips = SpectrumParams::paper_positions();
        let mut plant = Plant::new(&params, 5e-3, 9, 0.0, dips).unwrap();
        let settled = plant.pll_output() as f64;
        let n = 50_000;
        let mut s2 = 0.0f64;
        for _ in 0..n {
            let y = plant.step(0.0, dips) as f64;
            s2 += (y - settled).powi(2);
        }
        let sigma = (s2 / n as f64).sqrt();
        assert!((sigma - 0.03).abs() < 0.03 * 0.02, "sigma {sigma}");
    }
}
