//! Least-squares fit of the spectrum model of Sec. II-C to a measured sweep.
//!
//! ```text
//! Δf(Vb) = c1·Vb² + c2·Vb + c3 + d⁻·exp(−((Vb−V⁻)/w⁻)²) + d⁺·exp(−g((Vb−V⁺)/w⁺))
//! g(x)   = a1·x² + a2·x⁴ + a3·x⁶
//! ```
//!
//! # Identifiability: the positive dip has a gauge
//!
//! The positive dip is invariant under `w⁺ → λ·w⁺, a1 → λ²a1, a2 → λ⁴a2,
//! a3 → λ⁶a3` (the same curve for every λ > 0), so of its five parameters
//! (w⁺, a1, a2, a3 and the depth) only four shape/size combinations can be
//! estimated from data: `JᵀJ` of the literal 12-parameter model is
//! singular. The fit fixes the gauge by **`g(1) = a1 + a2 + a3 =`
//! [`POS_SHAPE_SUM`]** (= 1.73, Tab. I's value), which makes w⁺ a
//! measurable width: the half-width at which the positive dip has risen to
//! `e^{−1.73}` = 17.7 % of its depth, exactly what Tab. I's w⁺ = 0.087 V
//! is. So the fit has 11 free parameters (a3 follows from a1, a2), reports
//! all 12 with standard errors (a3's from the propagated covariance), and
//! on Tab. I data returns Tab. I's numbers, so a fitted w⁺ means the same
//! as the `DipWidths` of Tab. III and of the simulator's plant.
//!
//! The background is fitted internally as `b0 + b1·u + b2·u²` with
//! `u = Vb − V_c` (V_c the centre of the sweep) and converted to c1..c3
//! with the exact linear map (and its covariance): for a local sweep far
//! from 0 V the raw `c` columns are nearly collinear.
//!
//! # Solver
//!
//! A hand-written Levenberg–Marquardt (Marquardt's `diag(JᵀJ)` scaling,
//! Nielsen's damping update, Cholesky on the ≤ 11×11 normal equations,
//! analytic Jacobian, `f64`) rather than the `levenberg-marquardt` crate
//! with `nalgebra`: the problem is tiny, the fit must reject infeasible
//! trial steps (non-positive widths, a positive-dip exponent that is not
//! positive and increasing, dips leaving the sweep) which that crate's
//! trait has no way to express, the PLL-lag filter below is applied to the
//! model and Jacobian columns in place, and the two crates would add a
//! large compile-time dependency for ~150 lines of arithmetic.
//!
//! # PLL lag
//!
//! A sweep holds each Vb for a dwell `T_d` and reads Δf at its end, through
//! the first-order PLL. For a held input the reading obeys exactly
//! `y_n = r·y_{n−1} + (1−r)·Δf(V_n)` with `r = exp(−ω_PLL·T_d)` (the PLL
//! settled at the first point), which [`FitOptions::lag`] models: the
//! recursion is applied to the model and to every Jacobian column, rows
//! taken in measurement order. With `r` = 0 (the default) the sweep is
//! assumed settled; a settled sweep needs `T_d ≳ 5/ω_PLL`, otherwise the
//! dips are shifted by ≈ `ΔV·r/(1−r)` in the sweep direction (ΔV the step).
//!
//! # Initialisation
//!
//! Robust and deterministic: a quadratic background fitted with the dip
//! points masked iteratively (residuals below −3σ), the noise σ from the
//! median absolute second difference, then the deepest local minimum of the
//! residual (a multi-scale moving average picks the smoothing with the
//! highest significance), its depth and its half-depth crossings (→ width),
//! that region masked, and the next deepest. A dip must be ≥ 6σ (of the
//! smoothed residual) deep and span ≥ 3 points below half depth, a second
//! one also ≥ 3 % as deep as the first; a dip the fit cannot confirm
//! (depth < 5 standard errors, no minimum) is dropped and the other refitted
//! alone. Two dips:
//! the left one is the negative dip; one dip: the user's hint, else the
//! background slope at the dip (the negative dip sits on the rising side of
//! the concave parabola, the positive on the falling side). The positive
//! dip is started from Tab. I's shape and from a Gaussian shape; the lower
//! χ² wins.

// `!(x > 0.0)` is deliberate throughout: it is true for NaN, which the
// partial_cmp form would obscure.
#![allow(clippy::neg_cmp_op_on_partial_ord)]
// The dense linear algebra reads best with explicit indices.
#![allow(clippy::needless_range_loop)]

use sqdm_core::{Dip, DipPositions, SpectrumParams};

/// The gauge of the positive dip: `a1 + a2 + a3` is held at this value
/// (Tab. I: 0.70 − 0.61 + 1.64). See the module docs.
pub const POS_SHAPE_SUM: f64 = 0.70 - 0.61 + 1.64;

/// Names of the 12 model parameters, in the order of [`SpectrumFit::values`].
pub const PARAM_NAMES: [&str; 12] = [
    "c1", "c2", "c3", "a1", "a2", "a3", "d_neg", "d_pos", "v_neg", "v_pos", "w_neg", "w_pos",
];

/// Index of c1 in the parameter vector.
pub const C1: usize = 0;
/// Index of c2.
pub const C2: usize = 1;
/// Index of c3.
pub const C3: usize = 2;
/// Index of a1.
pub const A1: usize = 3;
/// Index of a2.
pub const A2: usize = 4;
/// Index of a3.
pub const A3: usize = 5;
/// Index of d⁻.
pub const D_NEG: usize = 6;
/// Index of d⁺.
pub const D_POS: usize = 7;
/// Index of V⁻.
pub const V_NEG: usize = 8;
/// Index of V⁺.
pub const V_POS: usize = 9;
/// Index of w⁻.
pub const W_NEG: usize = 10;
/// Index of w⁺.
pub const W_POS: usize = 11;

/// Smallest dip significance (depth over the noise of the smoothed
/// residual) the initialisation accepts.
pub const MIN_SIGNIFICANCE: f64 = 6.0;

/// Smallest depth of a second dip relative to the first (deepest) one
/// (Tab. I: 1.1/4.6 = 0.24).
pub const MIN_SECOND_DEPTH: f64 = 0.03;

/// Which dips the fitted model contains.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum FitModel {
    /// Parabola and both dips (11 free parameters).
    BothDips,
    /// Parabola and the negative (Gaussian) dip only (6 free parameters).
    NegativeOnly,
    /// Parabola and the positive (shaped) dip only (8 free parameters).
    PositiveOnly,
}

impl FitModel {
    /// Whether the model contains `dip`.
    pub fn has(self, dip: Dip) -> bool {
        matches!(
            (self, dip),
            (FitModel::BothDips, _)
                | (FitModel::NegativeOnly, Dip::Negative)
                | (FitModel::PositiveOnly, Dip::Positive)
        )
    }

    /// Number of free parameters.
    pub fn free_parameters(self) -> usize {
        match self {
            FitModel::BothDips => 11,
            FitModel::NegativeOnly => 6,
            FitModel::PositiveOnly => 8,
        }
    }
}

/// Options of [`fit_spectrum`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FitOptions {
    /// Noise σ of Δf in Hz, if known; `None` estimates it from the data.
    /// Used for the detection thresholds and the reported χ²; the standard
    /// errors are scaled by the residual σ̂ either way.
    pub noise_sigma: Option<f64>,
    /// PLL carry-over per point `r = exp(−ω_PLL·T_dwell)` in [0, 1): 0
    /// assumes a settled sweep (see the module docs).
    pub lag: f64,
    /// Fit only this dip (the deepest one found), e.g. for a local sweep
    /// whose dip is not identified correctly by the background slope.
    /// `None`: both dips if two are found, else the one found.
    pub only: Option<Dip>,
    /// Iteration limit of the Levenberg–Marquardt loop.
    pub max_iterations: usize,
}

impl Default for FitOptions {
    fn default() -> Self {
        Self {
            noise_sigma: None,
            lag: 0.0,
            only: None,
            max_iterations: 300,
        }
    }
}

impl FitOptions {
    /// The carry-over `r = exp(−ω_PLL·dwell)` of a sweep with `dwell` s per
    /// point through a PLL of bandwidth `pll_omega` rad/s.
    pub fn lag_of(pll_omega: f64, dwell: f64) -> f64 {
        let r = (-pll_omega * dwell).exp();
        if r.is_finite() {
            r.clamp(0.0, 1.0)
        } else {
            0.0
        }
    }
}

/// Why a sweep could not be fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum FitError {
    /// Not enough points for the model.
    #[error("the sweep has {got} points; at least {need} are needed to fit the spectrum model")]
    TooFewPoints {
        /// Points in the sweep.
        got: usize,
        /// Points needed.
        need: usize,
    },
    /// All points have (nearly) the same Vb.
    #[error("the sweep covers no Vb range (all points at {0} V)")]
    NoRange(f64),
    /// A value is NaN or infinite.
    #[error("point {index} is not finite (Vb = {vb}, Δf = {df})")]
    NotFinite {
        /// 0-based index of the point.
        index: usize,
        /// Its Vb.
        vb: f64,
        /// Its Δf.
        df: f64,
    },
    /// No dip stands out of the noise.
    #[error("{}", no_dip_text(*significance, *sigma))]
    NoDip {
        /// Significance of the deepest candidate, in σ of the smoothed residual.
        significance: f64,
        /// The noise σ used, Hz.
        sigma: f64,
    },
    /// A lag outside [0, 1) or another bad option.
    #[error("invalid fit option: {0}")]
    Option(String),
    /// The solver could not produce a finite fit.
    #[error("the fit failed: {0}")]
    Solver(String),
}

/// The text of [`FitError::NoDip`]: too shallow, or deep enough but not
/// dip-shaped (fewer than 3 points below half its depth, or no half-depth
/// edge on either side: a spike, or the sweep's end).
fn no_dip_text(significance: f64, sigma: f64) -> String {
    if significance >= MIN_SIGNIFICANCE {
        format!(
            "no dip found: the deepest minimum below the quadratic background ({significance:.1} σ, \
             σ = {sigma:.3e} Hz) is no dip: fewer than 3 points below half its depth, or no \
             half-depth edge on either side (a spike, or the sweep's end). Does the sweep cover a \
             dip?"
        )
    } else {
        format!(
            "no dip found: the deepest minimum below the quadratic background is {significance:.1} \
             σ (needs {MIN_SIGNIFICANCE} σ; σ = {sigma:.3e} Hz). Does the sweep cover a dip?"
        )
    }
}

/// A fitted spectrum with uncertainties.
#[derive(Clone, Debug, PartialEq)]
pub struct SpectrumFit {
    /// Which dips the model contains.
    pub model: FitModel,
    /// The 12 parameters in [`PARAM_NAMES`] order (V, Hz). A dip absent
    /// from the model has depth 0 and Tab. I's width/shape/position
    /// placeholders; use [`Self::get`] to see absences.
    pub values: [f64; 12],
    /// Standard errors from `(JᵀJ)⁻¹·σ̂²`; `None` where the parameter is
    /// absent or the normal matrix is singular.
    pub stderr: [Option<f64>; 12],
    /// Full 12×12 covariance (row-major; zero rows for absent parameters).
    pub covariance: Vec<f64>,
    /// The negative dip's spectrum minimum (Δf′ = 0), V.
    pub vmin_neg: Option<f64>,
    /// Standard error of [`Self::vmin_neg`], V.
    pub vmin_neg_stderr: Option<f64>,
    /// The positive dip's spectrum minimum, V.
    pub vmin_pos: Option<f64>,
    /// Standard error of [`Self::vmin_pos`], V.
    pub vmin_pos_stderr: Option<f64>,
    /// The starting point of the solver (same layout as `values`).
    pub initial: [f64; 12],
    /// Number of points.
    pub points: usize,
    /// Degrees of freedom, points − free parameters.
    pub dof: usize,
    /// Sum of squared residuals, Hz².
    pub rss: f64,
    /// Residual standard deviation σ̂ = √(rss/dof), Hz.
    pub sigma_hat: f64,
    /// The noise σ assumed (given, or estimated from second differences), Hz.
    pub sigma: f64,
    /// Whether σ was given (`false`: estimated from the data).
    pub sigma_given: bool,
    /// χ²/dof with the assumed σ (≈ 1 if the model fits to the noise).
    pub chi2_reduced: f64,
    /// Solver iterations.
    pub iterations: usize,
    /// Whether the solver met its convergence test (else it stopped at the
    /// iteration limit).
    pub converged: bool,
    /// PLL carry-over per point the model included.
    pub lag: f64,
    /// Vb range of the sweep, V.
    pub vb_range: (f64, f64),
}

impl SpectrumFit {
    /// A parameter by index; `None` if the model does not contain it.
    pub fn get(&self, index: usize) -> Option<f64> {
        self.present(index)
            .then(|| self.values.get(index).copied())?
    }

    /// A parameter by its paper name (see [`PARAM_NAMES`]).
    pub fn by_name(&self, name: &str) -> Option<f64> {
        PARAM_NAMES
            .iter()
            .position(|n| *n == name)
            .and_then(|i| self.get(i))
    }

    /// Whether parameter `index` belongs to the fitted model.
    pub fn present(&self, index: usize) -> bool {
        match index {
            C1 | C2 | C3 => true,
            D_NEG | V_NEG | W_NEG => self.model.has(Dip::Negative),
            A1 | A2 | A3 | D_POS | V_POS | W_POS => self.model.has(Dip::Positive),
            _ => false,
        }
    }

    /// The spectrum minimum of `dip`, if fitted.
    pub fn vmin(&self, dip: Dip) -> Option<f64> {
        match dip {
            Dip::Negative => self.vmin_neg,
            Dip::Positive => self.vmin_pos,
        }
    }

    /// Standard error of [`Self::vmin`].
    pub fn vmin_stderr(&self, dip: Dip) -> Option<f64> {
        match dip {
            Dip::Negative => self.vmin_neg_stderr,
            Dip::Positive => self.vmin_pos_stderr,
        }
    }

    /// The fitted depth of `dip` (Hz, negative), if fitted.
    pub fn depth(&self, dip: Dip) -> Option<f64> {
        self.get(match dip {
            Dip::Negative => D_NEG,
            Dip::Positive => D_POS,
        })
    }

    /// The fitted width of `dip`, if fitted.
    pub fn width(&self, dip: Dip) -> Option<f64> {
        self.get(match dip {
            Dip::Negative => W_NEG,
            Dip::Positive => W_POS,
        })
    }

    /// The fitted model (f64 evaluation and derivatives).
    pub fn model_fn(&self) -> SpectrumCurve {
        SpectrumCurve {
            p: self.values,
            neg: self.model.has(Dip::Negative),
            pos: self.model.has(Dip::Positive),
        }
    }

    /// The fit as the core's `f32` spectrum parameters (an absent dip gets
    /// depth 0, so it contributes nothing).
    pub fn spectrum_params(&self) -> SpectrumParams {
        let v = &self.values;
        SpectrumParams {
            c1: v[C1] as f32,
            c2: v[C2] as f32,
            c3: v[C3] as f32,
            a1: v[A1] as f32,
            a2: v[A2] as f32,
            a3: v[A3] as f32,
            d_neg: v[D_NEG] as f32,
            d_pos: v[D_POS] as f32,
            w_neg: v[W_NEG] as f32,
            w_pos: v[W_POS] as f32,
        }
    }

    /// The fitted dip positions (the dip parameters V∓; placeholders for an
    /// absent dip).
    pub fn dip_positions(&self) -> DipPositions {
        DipPositions {
            v_neg: self.values[V_NEG] as f32,
            v_pos: self.values[V_POS] as f32,
        }
    }

    /// The model as the sweep would read it (PLL lag included), at the
    /// sweep's Vb values in measurement order.
    pub fn predicted(&self, vb: &[f64]) -> Vec<f64> {
        let m = self.model_fn();
        let mut out: Vec<f64> = vb.iter().map(|&v| m.value(v)).collect();
        apply_lag(&mut out, self.lag);
        out
    }
}

mod curve;
mod init;
mod layout;
mod linalg;
mod lm;
#[cfg(test)]
mod tests;

#[allow(unused_imports)]
use self::{curve::*, init::*, layout::*, linalg::*, lm::*};
pub use curve::{apply_lag, SpectrumCurve};
pub use init::{initialise, noise_from_differences, DipGuess, Initial};

/// Fits the spectrum model to a sweep of `(Vb in V, Δf in Hz)` points in
/// measurement order.
pub fn fit_spectrum(points: &[(f64, f64)], opts: &FitOptions) -> Result<SpectrumFit, FitError> {
    if let Some((index, &(vb, df))) = points
        .iter()
        .enumerate()
        .find(|(_, (v, f))| !(v.is_finite() && f.is_finite()))
    {
        return Err(FitError::NotFinite { index, vb, df });
    }
    if !(opts.lag >= 0.0 && opts.lag < 1.0) {
        return Err(FitError::Option(format!(
            "lag {} must lie in [0, 1)",
            opts.lag
        )));
    }
    if let Some(s) = opts.noise_sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(FitError::Option(format!(
                "noise sigma {s} must be a positive number"
            )));
        }
    }
    let min_points = 12;
    if points.len() < min_points {
        return Err(FitError::TooFewPoints {
            got: points.len(),
            need: min_points,
        });
    }
    let vb: Vec<f64> = points.iter().map(|p| p.0).collect();
    let df: Vec<f64> = points.iter().map(|p| p.1).collect();
    let lo = vb.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = vb.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if !(hi - lo > 1e-9 * (1.0 + lo.abs().max(hi.abs()))) {
        return Err(FitError::NoRange(lo));
    }
    // Initialisation on the points sorted by Vb.
    let mut order: Vec<usize> = (0..points.len()).collect();
    order.sort_by(|&a, &b| vb[a].total_cmp(&vb[b]));
    let svb: Vec<f64> = order.iter().map(|&i| vb[i]).collect();
    let sdf: Vec<f64> = order.iter().map(|&i| df[i]).collect();
    let init = initialise(&svb, &sdf, opts.noise_sigma)
        .ok_or_else(|| FitError::Solver("the quadratic background is degenerate".into()))?;
    let sigma = opts.noise_sigma.unwrap_or(init.sigma_estimate);
    if init.dips.is_empty() {
        return Err(FitError::NoDip {
            significance: init.best_significance,
            sigma,
        });
    }
    // Which model, and which guess is which dip.
    let (model, neg, pos) = match (opts.only, init.dips.as_slice()) {
        (None, [a, b, ..]) => {
            let (l, r) = if a.center < b.center { (a, b) } else { (b, a) };
            (FitModel::BothDips, Some(*l), Some(*r))
        }
        (hint, [a, ..]) => match classify(a, init.background, hint) {
            Dip::Negative => (FitModel::NegativeOnly, Some(*a), None),
            Dip::Positive => (FitModel::PositiveOnly, None, Some(*a)),
        },
        (_, []) => {
            return Err(FitError::NoDip {
                significance: init.best_significance,
                sigma,
            })
        }
    };
    let run = |model, neg, pos| {
        let sweep = Sweep {
            vb: &vb,
            df: &df,
            range: (lo, hi),
            sigma,
        };
        fit_with(&sweep, &init, model, neg, pos, opts)
    };
    let fit = run(model, neg, pos)?;
    if model != FitModel::BothDips {
        return Ok(fit);
    }
    // A second "dip" that the fit cannot confirm (depth below 5 standard
    // errors, or no minimum) is dropped: refit with the other dip alone.
    let ok = |d: Dip| {
        let (depth, se) = match d {
            Dip::Negative => (fit.values[D_NEG], fit.stderr[D_NEG]),
            Dip::Positive => (fit.values[D_POS], fit.stderr[D_POS]),
        };
        fit.vmin(d).is_some() && se.is_none_or(|e| depth.abs() > 5.0 * e)
    };
    let alone = |g: Option<DipGuess>| match g {
        Some(g) => match classify(&g, init.background, None) {
            Dip::Negative => run(FitModel::NegativeOnly, Some(g), None),
            Dip::Positive => run(FitModel::PositiveOnly, None, Some(g)),
        },
        None => Ok(fit.clone()),
    };
    match (ok(Dip::Negative), ok(Dip::Positive)) {
        (true, true) | (false, false) => Ok(fit),
        (true, false) => alone(neg),
        (false, true) => alone(pos),
    }
}

/// The data of one fit (measurement order) and the noise σ assumed.
struct Sweep<'a> {
    vb: &'a [f64],
    df: &'a [f64],
    range: (f64, f64),
    sigma: f64,
}

/// Fits `model` from the initial guesses `neg`/`pos`.
fn fit_with(
    sweep: &Sweep,
    init: &Initial,
    model: FitModel,
    neg: Option<DipGuess>,
    pos: Option<DipGuess>,
    opts: &FitOptions,
) -> Result<SpectrumFit, FitError> {
    let (vb, df, sigma) = (sweep.vb, sweep.df, sweep.sigma);
    let (lo, hi) = sweep.range;
    let center = 0.5 * (lo + hi);
    let layout = Layout::new(model, center);
    let np = layout.len();
    if vb.len() < np + 6 {
        return Err(FitError::TooFewPoints {
            got: vb.len(),
            need: np + 6,
        });
    }
    let tab = SpectrumParams::paper();
    let tab_shape = [tab.a1 as f64, tab.a2 as f64, tab.a3 as f64];
    // Near-Gaussian (a small x⁶ term keeps g strictly increasing).
    let gauss_shape = [0.95 * POS_SHAPE_SUM, 0.0, 0.05 * POS_SHAPE_SUM];
    let mut starts: Vec<[f64; 12]> = Vec::new();
    let shapes: &[[f64; 3]] = if pos.is_some() {
        &[tab_shape, gauss_shape]
    } else {
        &[tab_shape]
    };
    for shape in shapes {
        let mut p = layout.full(&vec![0.0; np]);
        p[C1] = init.background[0];
        p[C2] = init.background[1];
        p[C3] = init.background[2];
        if let Some(g) = neg {
            p[D_NEG] = g.depth;
            p[V_NEG] = g.center;
            p[W_NEG] = g.hwhm / std::f64::consts::LN_2.sqrt();
        }
        if let Some(g) = pos {
            p[D_POS] = g.depth;
            p[V_POS] = g.center;
            p[W_POS] = g.hwhm / shape_crossing(*shape, std::f64::consts::LN_2);
            p[A1] = shape[0];
            p[A2] = shape[1];
            p[A3] = shape[2];
        }
        starts.push(p);
    }
    let problem = Problem {
        vb,
        df,
        lag: opts.lag,
        layout,
        range: (lo, hi),
    };
    let mut best: Option<(LmResult, [f64; 12])> = None;
    for s in starts {
        let mut free = problem.layout.free(&s);
        if !problem.layout.feasible(&free, problem.range) {
            // Keep the start inside the sweep (a guess at the very edge).
            let full = problem.layout.full(&free);
            let mut f2 = full;
            for (v, w) in [(V_NEG, W_NEG), (V_POS, W_POS)] {
                f2[v] = f2[v].clamp(lo, hi);
                f2[w] = f2[w].clamp(1e-6 * (hi - lo), 0.5 * (hi - lo));
            }
            free = problem.layout.free(&f2);
            if !problem.layout.feasible(&free, problem.range) {
                continue;
            }
        }
        let r = levenberg_marquardt(&problem, free, opts.max_iterations.max(1));
        if best.as_ref().is_none_or(|b| r.rss < b.0.rss) {
            best = Some((r, s));
        }
    }
    let Some((lm, initial)) = best else {
        return Err(FitError::Solver(
            "no feasible starting point (the dips found lie outside the sweep)".into(),
        ));
    };
    if !lm.rss.is_finite() {
        return Err(FitError::Solver("the residuals are not finite".into()));
    }
    let n = vb.len();
    let dof = n - np;
    let sigma_hat = (lm.rss / dof as f64).sqrt();
    let (res, jac) = problem.residuals_and_jacobian(&lm.free);
    let (a, _) = normal_equations(&res, &jac, np);
    let cov_free = spd_inverse(&a, np).map(|inv| {
        inv.iter()
            .map(|v| v * sigma_hat * sigma_hat)
            .collect::<Vec<_>>()
    });
    let values = problem.layout.full(&lm.free);
    let cols = &problem.layout.columns;
    let mut covariance = vec![0.0; 144];
    let mut stderr = [None; 12];
    if let Some(c) = &cov_free {
        for r in 0..12 {
            for s in 0..12 {
                let mut acc = 0.0;
                for j in 0..np {
                    for k in 0..np {
                        acc += cols[j][r] * c[j * np + k] * cols[k][s];
                    }
                }
                covariance[r * 12 + s] = acc;
            }
        }
    }
    let mut fit = SpectrumFit {
        model,
        values,
        stderr,
        covariance,
        vmin_neg: None,
        vmin_neg_stderr: None,
        vmin_pos: None,
        vmin_pos_stderr: None,
        initial,
        points: n,
        dof,
        rss: lm.rss,
        sigma_hat,
        sigma,
        sigma_given: opts.noise_sigma.is_some(),
        chi2_reduced: (sigma_hat / sigma.max(1e-300)).powi(2),
        iterations: lm.iterations,
        converged: lm.converged,
        lag: opts.lag,
        vb_range: (lo, hi),
    };
    if cov_free.is_some() {
        for (i, e) in stderr.iter_mut().enumerate() {
            let v = fit.covariance[i * 12 + i];
            if fit.present(i) && v >= 0.0 && v.is_finite() {
                *e = Some(v.sqrt());
            }
        }
        fit.stderr = stderr;
    }
    // Spectrum minima and their standard errors (delta method, central
    // differences over the free parameters at 1 % of their errors).
    for dip in [Dip::Negative, Dip::Positive] {
        if !model.has(dip) {
            continue;
        }
        let vmin = problem.layout.spectrum(&lm.free).dip_minimum(dip);
        let err = match (&cov_free, vmin) {
            (Some(c), Some(_)) => {
                let mut grad = vec![0.0; np];
                let mut ok = true;
                for j in 0..np {
                    let h = 0.01 * c[j * np + j].sqrt().max(1e-12 * (1.0 + lm.free[j].abs()));
                    let mut fp = lm.free.clone();
                    let mut fm = lm.free.clone();
                    fp[j] += h;
                    fm[j] -= h;
                    match (
                        problem.layout.spectrum(&fp).dip_minimum(dip),
                        problem.layout.spectrum(&fm).dip_minimum(dip),
                    ) {
                        (Some(a), Some(b)) => grad[j] = (a - b) / (2.0 * h),
                        _ => ok = false,
                    }
                }
                ok.then(|| {
                    let mut var = 0.0;
                    for j in 0..np {
                        for k in 0..np {
                            var += grad[j] * c[j * np + k] * grad[k];
                        }
                    }
                    var.max(0.0).sqrt()
                })
            }
            _ => None,
        };
        match dip {
            Dip::Negative => {
                fit.vmin_neg = vmin;
                fit.vmin_neg_stderr = err;
            }
            Dip::Positive => {
                fit.vmin_pos = vmin;
                fit.vmin_pos_stderr = err;
            }
        }
    }
    Ok(fit)
}
