//! Controller parameters from a fitted spectrum (Sec. III-A/B guidelines
//! plus gains from target loop rates).
//!
//! For each fitted dip, with the fitted curvature `Δf″(V_min)`, slope and
//! the PLL bandwidth ω_PLL:
//!
//! **ESC** (conventions of `sqdm_core::esc`: `dVb/dt = −k·ĝ`, loop rate
//! `k·Δf″`, [`GainCompensation::UnityPll`] so that the rate is exactly
//! that):
//! * `ω_d = 4·ω_PLL`, `ω_L = 0.2·ω_d`, `ω_H = 3·ω_d` — inside the paper's
//!   bands `[2, 10]·ω_PLL`, `[0.1, 0.5]·ω_d`, `≥ 0.5·ω_d` (Tab. III's
//!   choices);
//! * loop rate `λ = 0.1·ω_L` — the averaging limit (the demodulated
//!   gradient is a low-passed average; a loop faster than a tenth of ω_L
//!   no longer sees an average), so `k = λ/Δf″(V_min)`;
//! * dither amplitude from the noise. The gradient signal is ∝ a_d, so the
//!   position jitter from white Δf noise σ (sampled every Ts, entering after
//!   the PLL) is `σ_V = σ·√(λ·Ts) / (a_d·|G_PLL(ω_d)|·Δf″)`; the dither
//!   biases the equilibrium by `b = a_d²·Δf‴/(8·Δf″)` (the sine-averaged
//!   gradient is `Δf′ + a_d²·Δf‴/8 + …`). Minimising `b² + σ_V²` gives
//!   `a_d⁶ = 32·σ²·λ·Ts / (|G_PLL|²·Δf‴²)`. That optimum is then capped at
//!   `w/4`: beyond it the dither-averaged curvature falls off (for a
//!   Gaussian by ≈ ¾·(a_d/w)², 5 % at w/4), so `k` from Δf″ would no
//!   longer give the intended rate, and the guideline `a_d ≤ w` keeps a
//!   wide margin. (Near a symmetric dip Δf‴ is small, so the cap is what
//!   usually binds.) The jitter and the bias actually expected at the
//!   chosen amplitude are reported, the bias and the dithered curvature
//!   from the exact sine average of the fitted model.
//!
//! **STC** (`dVb/dt = K·(Δf_ref − Δf)`, rate `K·Δf′`):
//! * reference on the inner slope where `|Δf′|` is largest (the inflection
//!   point `Δf″ = 0`: away from the minimum, locally linear, the largest
//!   loop gain per Hz of noise), given as `DipWidths(m)`;
//! * rate `λ_STC = 0.25·ω_PLL`. The PLL pole is inside this loop:
//!   `s² + ω_PLL·s + ω_PLL·λ_STC = 0`, damping `ζ = ½·√(ω_PLL/λ_STC)`, so a
//!   quarter of ω_PLL is critical damping (ζ = 1), the fastest loop without
//!   overshoot; `K_STC = λ_STC/Δf′(V_ref)` (its sign follows the slope).
//!
//! Every derived set is built with `Esc::new` / `Stc::new` against the
//! fitted spectrum, and its guidelines (`EscParams::guidelines`,
//! `Esc::check_rate`) are reported.

// `!(x > 0.0)` is deliberate throughout: it is true for NaN, which the
// partial_cmp form would obscure.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use super::fit::{SpectrumCurve, SpectrumFit};
use crate::params::ParamSet;
use serde::Serialize;
use sqdm_core::{
    Dip, Esc, EscParams, FeedbackParams, FirstOrder, GainCompensation, Guideline, ParamError,
    Spectrum, Stc, StcParams, StcReference,
};

/// Targets and limits of the derivation (defaults: the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DeriveOptions {
    /// PLL bandwidth ω_PLL, rad/s (paper: 10).
    pub pll_omega: f64,
    /// Loop sample period Ts, s (paper: 5 ms).
    pub ts: f64,
    /// Noise σ of Δf for the dither choice, Hz; `None` takes the fit's
    /// residual σ̂.
    pub noise_sigma: Option<f64>,
    /// Dither frequency over ω_PLL (paper: 4).
    pub dither_per_pll: f64,
    /// Low-pass cut-off over ω_d (paper: 0.2).
    pub lowpass_per_dither: f64,
    /// High-pass cut-off over ω_d (paper: 3).
    pub highpass_per_dither: f64,
    /// ESC loop rate over ω_L (0.1: the averaging limit).
    pub esc_rate_per_lowpass: f64,
    /// STC loop rate over ω_PLL (0.25: critical damping with the PLL pole).
    pub stc_rate_per_pll: f64,
    /// Largest dither amplitude over the dip width (0.25).
    pub dither_cap: f64,
    /// Smallest dither amplitude over the dip width (0.01).
    pub dither_floor: f64,
}

impl Default for DeriveOptions {
    fn default() -> Self {
        Self {
            pll_omega: 10.0,
            ts: 5e-3,
            noise_sigma: None,
            dither_per_pll: 4.0,
            lowpass_per_dither: 0.2,
            highpass_per_dither: 3.0,
            esc_rate_per_lowpass: 0.1,
            stc_rate_per_pll: 0.25,
            dither_cap: 0.25,
            dither_floor: 0.01,
        }
    }
}

/// Why no controller parameters could be derived for a dip.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum DeriveError {
    /// The fitted dip has no minimum (Δf″ ≤ 0 there).
    #[error("the fitted {0} dip has no minimum to track")]
    NoMinimum(&'static str),
    /// No point of the inner slope has the right slope sign.
    #[error("the fitted {0} dip has no inner slope for the STC")]
    NoInnerSlope(&'static str),
    /// An option is out of range.
    #[error("invalid tuning option: {0}")]
    Option(String),
    /// The derived parameters were rejected by sqdm-core.
    #[error("{dip} dip: derived parameters rejected: {error}")]
    Param {
        /// Which dip.
        dip: &'static str,
        /// The core's error.
        error: ParamError,
    },
}

/// What limited the dither amplitude.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum DitherChoice {
    /// The noise/bias optimum lies inside the limits.
    NoiseOptimum,
    /// Capped at [`DeriveOptions::dither_cap`]·w.
    WidthCap,
    /// Raised to [`DeriveOptions::dither_floor`]·w.
    WidthFloor,
}

/// Derived parameters of one dip and the predictions behind them.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct DipTuning {
    /// Which dip.
    pub dip: Dip,
    /// Fitted spectrum minimum, V.
    pub vmin: f64,
    /// Fitted width w, V.
    pub width: f64,
    /// Δf″ at the minimum, Hz/V².
    pub curvature: f64,
    /// Δf‴ at the minimum, Hz/V³.
    pub third_derivative: f64,
    /// The ESC parameters.
    pub esc: EscParams,
    /// ESC loop rate `k·Δf″` as built, s⁻¹.
    pub esc_loop_rate: f64,
    /// The averaging limit 0.1·ω_L the rate is held to, s⁻¹.
    pub esc_rate_limit: f64,
    /// |G_PLL·G_HP| at ω_d of the built ESC.
    pub esc_plant_gain: f64,
    /// |G_PLL| at ω_d (discrete, with the loop delay).
    pub pll_gain_at_dither: f64,
    /// The noise/bias-optimal dither amplitude before the limits, V.
    pub dither_noise_optimal: f64,
    /// What set the dither amplitude.
    pub dither_choice: DitherChoice,
    /// Slope of the sine-averaged gradient at its zero, Hz/V² (the
    /// curvature the dithered loop sees).
    pub dithered_curvature: f64,
    /// ESC equilibrium offset from the minimum caused by the dither, V.
    pub esc_predicted_bias: f64,
    /// Predicted RMS position jitter of the ESC from the noise, V.
    pub esc_predicted_jitter: f64,
    /// The STC parameters.
    pub stc: StcParams,
    /// STC operating bias V_ref, V.
    pub stc_v_ref: f64,
    /// Δf at V_ref (the resolved Δf_ref), Hz.
    pub stc_delta_f_ref: f64,
    /// Δf′ at V_ref, Hz/V.
    pub stc_slope: f64,
    /// Systematic STC offset e_STC = V_ref − V_min, V.
    pub stc_offset: f64,
    /// STC loop rate `K·Δf′` as built, s⁻¹.
    pub stc_loop_rate: f64,
    /// Damping of the STC loop with the PLL pole, ζ = ½·√(ω_PLL/λ).
    pub stc_damping: f64,
    /// Guidelines checked (Sec. III-A and the averaging limit).
    pub guidelines_checked: Vec<Guideline>,
    /// Guidelines the derived set breaks (empty: all followed).
    pub guidelines_broken: Vec<Guideline>,
}

/// The derived controller parameters of a fit.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Derived {
    /// The parameter set for `sqdm simulate --params` and the console.
    /// Dips absent from the fit keep `ParamSet::paper()`'s parameters (see
    /// [`Self::neg`]/[`Self::pos`]).
    pub params: ParamSet,
    /// The negative dip's derivation (`None`: not in the sweep).
    pub neg: Option<DipTuning>,
    /// The positive dip's derivation (`None`: not in the sweep).
    pub pos: Option<DipTuning>,
    /// The options used.
    pub options: DeriveOptions,
    /// The noise σ used for the dither choice, Hz.
    pub noise_sigma: f64,
}

impl Derived {
    /// The derivation of `dip`, if it was fitted.
    pub fn dip(&self, dip: Dip) -> Option<&DipTuning> {
        match dip {
            Dip::Negative => self.neg.as_ref(),
            Dip::Positive => self.pos.as_ref(),
        }
    }
}

/// The sine-averaged gradient `(2/a)·⟨Δf(V + a·sin θ)·sin θ⟩` (exact for
/// polynomials of degree < 64): what the ESC's demodulator estimates once
/// the PLL and high-pass are compensated.
pub fn dithered_gradient(model: &SpectrumCurve, v: f64, a: f64) -> f64 {
    let m = 64;
    let mut acc = 0.0;
    for i in 0..m {
        let th = std::f64::consts::TAU * i as f64 / m as f64;
        let s = th.sin();
        acc += model.value(v + a * s) * s;
    }
    2.0 / a * acc / m as f64
}

fn check_option(name: &str, v: f64, lo: f64, hi: f64) -> Result<f64, DeriveError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(v)
    } else {
        Err(DeriveError::Option(format!(
            "{name} = {v} must lie in [{lo}, {hi}]"
        )))
    }
}

/// Derives the parameters of one fitted dip.
pub fn derive_dip(
    fit: &SpectrumFit,
    dip: Dip,
    noise_sigma: f64,
    opts: &DeriveOptions,
) -> Result<DipTuning, DeriveError> {
    let name = dip.name();
    let model = fit.model_fn();
    let (Some(vmin), Some(w)) = (fit.vmin(dip), fit.width(dip)) else {
        return Err(DeriveError::NoMinimum(name));
    };
    let [_, _, f2, f3] = model.derivatives(vmin);
    if !(f2 > 0.0 && f2.is_finite()) {
        return Err(DeriveError::NoMinimum(name));
    }
    let ts = opts.ts;
    let param = |error: ParamError| DeriveError::Param { dip: name, error };
    // ESC frequencies (Tab. III) and the rate target.
    let wd = opts.dither_per_pll * opts.pll_omega;
    let wl = opts.lowpass_per_dither * wd;
    let wh = opts.highpass_per_dither * wd;
    let lambda = opts.esc_rate_per_lowpass * wl;
    let pll =
        FirstOrder::<f32>::new("esc.pll_omega", opts.pll_omega as f32, ts as f32).map_err(param)?;
    let g_pll = pll.response(wd).norm();
    // Dither amplitude: noise/bias optimum within [floor, cap]·w.
    let a_opt =
        (32.0 * noise_sigma.powi(2) * lambda * ts / (g_pll * g_pll * f3 * f3)).powf(1.0 / 6.0);
    let (cap, floor) = (opts.dither_cap * w, opts.dither_floor * w);
    let (a, choice) = if !(a_opt <= cap) {
        (cap, DitherChoice::WidthCap)
    } else if a_opt < floor {
        (floor, DitherChoice::WidthFloor)
    } else {
        (a_opt, DitherChoice::NoiseOptimum)
    };
    let mut esc = EscParams {
        dither_amplitude: a as f32,
        dither_omega: wd as f32,
        lowpass_omega: wl as f32,
        highpass_omega: wh as f32,
        gain: (lambda / f2) as f32,
        pll_omega: opts.pll_omega as f32,
        compensation: GainCompensation::UnityPll,
    };
    let mut built = Esc::<f32>::new(&esc, ts as f32).map_err(param)?;
    // Hold the rate at the limit despite f32 rounding.
    for _ in 0..8 {
        if built.check_rate(f2 as f32).is_none() {
            break;
        }
        esc.gain *= 1.0 - 1e-5;
        built = Esc::<f32>::new(&esc, ts as f32).map_err(param)?;
    }
    let esc_loop_rate = built.loop_rate(f2 as f32) as f64;
    // Bias and dithered curvature from the exact sine average.
    let ga = |v: f64| dithered_gradient(&model, v, a);
    let h = 1e-3 * w;
    let mut root = vmin;
    let mut slope = f2;
    for _ in 0..40 {
        slope = (ga(root + h) - ga(root - h)) / (2.0 * h);
        if !(slope > 0.0) {
            break;
        }
        let step = (ga(root) / slope).clamp(-0.1 * w, 0.1 * w);
        root -= step;
        if step.abs() < 1e-13 * (1.0 + root.abs()) {
            break;
        }
    }
    let jitter = noise_sigma * (esc_loop_rate.max(0.0) * ts).sqrt() / (a * g_pll * f2);
    // STC: the inflection point on the inner slope.
    let s = dip.inner_sign();
    let step = w / 400.0;
    let mut v_ref = None;
    let mut prev = vmin;
    for i in 1..=1600 {
        let v = vmin + s * step * i as f64;
        if model.derivatives(v)[2] <= 0.0 {
            let (mut lo, mut hi) = (prev, v);
            for _ in 0..80 {
                let m = 0.5 * (lo + hi);
                if model.derivatives(m)[2] > 0.0 {
                    lo = m;
                } else {
                    hi = m;
                }
            }
            v_ref = Some(0.5 * (lo + hi));
            break;
        }
        prev = v;
    }
    let Some(v_ref) = v_ref else {
        return Err(DeriveError::NoInnerSlope(name));
    };
    let [f_ref, f1_ref, _, _] = model.derivatives(v_ref);
    if !(f1_ref * s > 0.0) {
        return Err(DeriveError::NoInnerSlope(name));
    }
    let stc_lambda = opts.stc_rate_per_pll * opts.pll_omega;
    let stc = StcParams {
        reference: StcReference::DipWidths(((v_ref - vmin) / w) as f32),
        gain: (stc_lambda / f1_ref) as f32,
    };
    let spectrum = Spectrum::new(fit.spectrum_params()).map_err(param)?;
    let built_stc =
        Stc::<f32>::new(&stc, &spectrum, dip, fit.dip_positions(), ts as f32).map_err(param)?;
    let mut broken: Vec<Guideline> = esc.guidelines(w as f32, ts as f32).iter().collect();
    if let Some(g) = built.check_rate(f2 as f32) {
        broken.push(g);
    }
    Ok(DipTuning {
        dip,
        vmin,
        width: w,
        curvature: f2,
        third_derivative: f3,
        esc,
        esc_loop_rate,
        esc_rate_limit: 0.1 * wl,
        esc_plant_gain: built.plant_gain() as f64,
        pll_gain_at_dither: g_pll,
        dither_noise_optimal: a_opt,
        dither_choice: choice,
        dithered_curvature: slope,
        esc_predicted_bias: root - vmin,
        esc_predicted_jitter: jitter,
        stc,
        stc_v_ref: built_stc.operating_point() as f64,
        stc_delta_f_ref: f_ref,
        stc_slope: f1_ref,
        stc_offset: v_ref - vmin,
        stc_loop_rate: built_stc.loop_rate() as f64,
        stc_damping: 0.5 * (opts.pll_omega / stc_lambda).sqrt(),
        guidelines_checked: vec![
            Guideline::DitherWiderThanDip,
            Guideline::DitherFrequencyOutsidePllBand,
            Guideline::HighPassTooLow,
            Guideline::LowPassOutsideBand,
            Guideline::DitherNearNyquist,
            Guideline::LoopFasterThanAveraging,
        ],
        guidelines_broken: broken,
    })
}

/// Derives the parameters of every fitted dip and the [`ParamSet`]
/// (feedforward and limits from `ParamSet::paper()`).
pub fn derive_params(fit: &SpectrumFit, opts: &DeriveOptions) -> Result<Derived, DeriveError> {
    check_option("pll_omega", opts.pll_omega, 1e-3, 1e5)?;
    check_option("ts", opts.ts, 1e-5, 1.0)?;
    check_option("dither_per_pll", opts.dither_per_pll, 1e-3, 1e3)?;
    check_option("lowpass_per_dither", opts.lowpass_per_dither, 1e-4, 10.0)?;
    check_option("highpass_per_dither", opts.highpass_per_dither, 1e-4, 100.0)?;
    check_option(
        "esc_rate_per_lowpass",
        opts.esc_rate_per_lowpass,
        1e-6,
        10.0,
    )?;
    check_option("stc_rate_per_pll", opts.stc_rate_per_pll, 1e-6, 10.0)?;
    check_option("dither_cap", opts.dither_cap, 1e-4, 1.0)?;
    check_option("dither_floor", opts.dither_floor, 1e-6, opts.dither_cap)?;
    let noise_sigma = match opts.noise_sigma {
        Some(s) => check_option("noise_sigma", s, 1e-12, 1e3)?,
        None => fit.sigma_hat.max(1e-12),
    };
    let mut params = ParamSet::paper();
    let mut out = [None, None];
    for (slot, dip) in out.iter_mut().zip([Dip::Negative, Dip::Positive]) {
        if !fit.model.has(dip) {
            continue;
        }
        let t = derive_dip(fit, dip, noise_sigma, opts)?;
        // The laws derived replace the paper's; others keep their defaults.
        let laws = params.dip_mut(dip);
        laws.set(FeedbackParams::Esc(t.esc));
        laws.set(FeedbackParams::Stc(t.stc));
        *slot = Some(t);
    }
    let [neg, pos] = out;
    Ok(Derived {
        params,
        neg,
        pos,
        options: *opts,
        noise_sigma,
    })
}
