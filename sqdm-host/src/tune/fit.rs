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
    #[error(
        "no dip found: the deepest minimum below the quadratic background is {significance:.1} σ \
         (needs {MIN_SIGNIFICANCE} σ; σ = {sigma:.3e} Hz). Does the sweep cover a dip?"
    )]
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

    /// The fitted width of `dip`, if fitted.
    pub fn width(&self, dip: Dip) -> Option<f64> {
        self.get(match dip {
            Dip::Negative => W_NEG,
            Dip::Positive => W_POS,
        })
    }

    /// The fitted model (f64 evaluation and derivatives).
    pub fn model_fn(&self) -> SpectrumModel {
        SpectrumModel {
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

/// The spectrum model with `f64` parameters ([`PARAM_NAMES`] order) and
/// the set of dips it contains.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpectrumModel {
    /// Parameters.
    pub p: [f64; 12],
    /// The negative dip is included.
    pub neg: bool,
    /// The positive dip is included.
    pub pos: bool,
}

/// One dip term and what the derivatives need.
struct DipEval {
    /// exp(−g(x)).
    e: f64,
    x: f64,
    g1: f64,
    g2: f64,
    g3: f64,
}

fn dip_eval(v: f64, center: f64, w: f64, a: [f64; 3]) -> DipEval {
    let x = (v - center) / w;
    let x2 = x * x;
    let g = x2 * (a[0] + x2 * (a[1] + x2 * a[2]));
    let g1 = x * (2.0 * a[0] + x2 * (4.0 * a[1] + x2 * 6.0 * a[2]));
    let g2 = 2.0 * a[0] + x2 * (12.0 * a[1] + x2 * 30.0 * a[2]);
    let g3 = x * (24.0 * a[1] + x2 * 120.0 * a[2]);
    // g ≥ 0 on the feasible set; exp(−g) underflows to 0 cleanly far away.
    let e = if g > 745.0 { 0.0 } else { (-g).exp() };
    DipEval { e, x, g1, g2, g3 }
}

impl SpectrumModel {
    /// Tab. I with the dips at `dips`.
    pub fn from_params(p: &SpectrumParams, dips: DipPositions) -> Self {
        let mut v = [0.0; 12];
        v[C1] = p.c1 as f64;
        v[C2] = p.c2 as f64;
        v[C3] = p.c3 as f64;
        v[A1] = p.a1 as f64;
        v[A2] = p.a2 as f64;
        v[A3] = p.a3 as f64;
        v[D_NEG] = p.d_neg as f64;
        v[D_POS] = p.d_pos as f64;
        v[V_NEG] = dips.v_neg as f64;
        v[V_POS] = dips.v_pos as f64;
        v[W_NEG] = p.w_neg as f64;
        v[W_POS] = p.w_pos as f64;
        Self {
            p: v,
            neg: true,
            pos: true,
        }
    }

    fn pos_shape(&self) -> [f64; 3] {
        [self.p[A1], self.p[A2], self.p[A3]]
    }

    /// Δf at `v`, Hz.
    pub fn value(&self, v: f64) -> f64 {
        self.derivatives(v)[0]
    }

    /// `[Δf, Δf′, Δf″, Δf‴]` at `v` (Hz, Hz/V, Hz/V², Hz/V³).
    pub fn derivatives(&self, v: f64) -> [f64; 4] {
        let p = &self.p;
        let mut out = [
            (p[C1] * v + p[C2]) * v + p[C3],
            2.0 * p[C1] * v + p[C2],
            2.0 * p[C1],
            0.0,
        ];
        let mut add = |d: f64, center: f64, w: f64, a: [f64; 3]| {
            let t = dip_eval(v, center, w, a);
            let de = d * t.e;
            out[0] += de;
            out[1] += -de * t.g1 / w;
            out[2] += de * (t.g1 * t.g1 - t.g2) / (w * w);
            out[3] += de * (-t.g1 * t.g1 * t.g1 + 3.0 * t.g1 * t.g2 - t.g3) / (w * w * w);
        };
        if self.neg {
            add(p[D_NEG], p[V_NEG], p[W_NEG], [1.0, 0.0, 0.0]);
        }
        if self.pos {
            add(p[D_POS], p[V_POS], p[W_POS], self.pos_shape());
        }
        out
    }

    /// Δf at `v` and its gradient with respect to the 12 parameters.
    pub fn value_and_gradient(&self, v: f64, grad: &mut [f64; 12]) -> f64 {
        let p = &self.p;
        *grad = [0.0; 12];
        grad[C1] = v * v;
        grad[C2] = v;
        grad[C3] = 1.0;
        let mut f = (p[C1] * v + p[C2]) * v + p[C3];
        if self.neg {
            let (d, w) = (p[D_NEG], p[W_NEG]);
            let t = dip_eval(v, p[V_NEG], w, [1.0, 0.0, 0.0]);
            f += d * t.e;
            grad[D_NEG] = t.e;
            grad[V_NEG] = d * t.e * t.g1 / w;
            grad[W_NEG] = d * t.e * t.g1 * t.x / w;
        }
        if self.pos {
            let (d, w) = (p[D_POS], p[W_POS]);
            let t = dip_eval(v, p[V_POS], w, self.pos_shape());
            let de = d * t.e;
            f += de;
            grad[D_POS] = t.e;
            grad[V_POS] = de * t.g1 / w;
            grad[W_POS] = de * t.g1 * t.x / w;
            let x2 = t.x * t.x;
            grad[A1] = -de * x2;
            grad[A2] = -de * x2 * x2;
            grad[A3] = -de * x2 * x2 * x2;
        }
        f
    }

    /// The minimum of `dip` (Δf′ = 0, Δf″ > 0) within 1.5 widths of the dip
    /// parameter: a grid search, then Newton. `None` if there is none.
    pub fn dip_minimum(&self, dip: Dip) -> Option<f64> {
        let (center, w) = match dip {
            Dip::Negative => (self.p[V_NEG], self.p[W_NEG]),
            Dip::Positive => (self.p[V_POS], self.p[W_POS]),
        };
        if !(w > 0.0 && center.is_finite()) {
            return None;
        }
        let n = 600;
        let mut best = (f64::INFINITY, center);
        for i in 0..=n {
            let v = center + w * (3.0 * i as f64 / n as f64 - 1.5);
            let f = self.value(v);
            if f < best.0 {
                best = (f, v);
            }
        }
        let mut v = best.1;
        let h = 3.0 * w / n as f64;
        for _ in 0..60 {
            let [_, d1, d2, _] = self.derivatives(v);
            if !(d2 > 0.0) {
                return None;
            }
            let step = (d1 / d2).clamp(-h, h);
            v -= step;
            if step.abs() < 1e-14 * (1.0 + v.abs()) {
                break;
            }
        }
        let [_, d1, d2, _] = self.derivatives(v);
        let ok = d2 > 0.0 && d1.abs() <= 1e-6 * d2 * w && (v - center).abs() <= 1.5 * w;
        ok.then_some(v)
    }
}

/// Applies the PLL recursion `y_n = r·y_{n−1} + (1−r)·x_n` (y_0 = x_0) in
/// place.
pub fn apply_lag(values: &mut [f64], r: f64) {
    if r <= 0.0 {
        return;
    }
    let mut prev: Option<f64> = None;
    for v in values.iter_mut() {
        if let Some(p) = prev {
            *v = r * p + (1.0 - r) * *v;
        }
        prev = Some(*v);
    }
}

// ---------------------------------------------------------------------------
// Free-parameter layout.

/// The map from the free parameters to the 12 model parameters:
/// `full = offset + Σ_j columns[j]·free[j]` (linear).
#[derive(Clone, Debug)]
struct Layout {
    model: FitModel,
    center: f64,
    columns: Vec<[f64; 12]>,
    offset: [f64; 12],
}

impl Layout {
    fn new(model: FitModel, center: f64) -> Self {
        let unit = |i: usize| {
            let mut c = [0.0; 12];
            c[i] = 1.0;
            c
        };
        let mut columns = Vec::with_capacity(11);
        // b0, b1, b2: Δf_bg = b0 + b1·u + b2·u², u = Vb − center.
        columns.push(unit(C3));
        let mut b1 = [0.0; 12];
        b1[C2] = 1.0;
        b1[C3] = -center;
        columns.push(b1);
        let mut b2 = [0.0; 12];
        b2[C1] = 1.0;
        b2[C2] = -2.0 * center;
        b2[C3] = center * center;
        columns.push(b2);
        // Placeholders for absent dips: Tab. I's shape and widths, depth 0.
        let tab = SpectrumParams::paper();
        let pos0 = SpectrumParams::paper_positions();
        let mut offset = [0.0; 12];
        offset[W_NEG] = tab.w_neg as f64;
        offset[W_POS] = tab.w_pos as f64;
        offset[V_NEG] = pos0.v_neg as f64;
        offset[V_POS] = pos0.v_pos as f64;
        offset[A1] = tab.a1 as f64;
        offset[A2] = tab.a2 as f64;
        offset[A3] = tab.a3 as f64;
        if model.has(Dip::Negative) {
            offset[W_NEG] = 0.0;
            offset[V_NEG] = 0.0;
            for i in [D_NEG, V_NEG, W_NEG] {
                columns.push(unit(i));
            }
        }
        if model.has(Dip::Positive) {
            offset[W_POS] = 0.0;
            offset[V_POS] = 0.0;
            offset[A1] = 0.0;
            offset[A2] = 0.0;
            offset[A3] = POS_SHAPE_SUM;
            for i in [D_POS, V_POS, W_POS] {
                columns.push(unit(i));
            }
            let mut a1 = [0.0; 12];
            a1[A1] = 1.0;
            a1[A3] = -1.0;
            let mut a2 = [0.0; 12];
            a2[A2] = 1.0;
            a2[A3] = -1.0;
            columns.push(a1);
            columns.push(a2);
        }
        Self {
            model,
            center,
            columns,
            offset,
        }
    }

    fn len(&self) -> usize {
        self.columns.len()
    }

    fn full(&self, free: &[f64]) -> [f64; 12] {
        let mut p = self.offset;
        for (c, &x) in self.columns.iter().zip(free) {
            for (pi, ci) in p.iter_mut().zip(c) {
                *pi += ci * x;
            }
        }
        p
    }

    /// The free vector of a full vector that satisfies the gauge.
    fn free(&self, full: &[f64; 12]) -> Vec<f64> {
        let c = self.center;
        let mut out = vec![
            full[C3] + full[C2] * c + full[C1] * c * c,
            full[C2] + 2.0 * full[C1] * c,
            full[C1],
        ];
        if self.model.has(Dip::Negative) {
            out.extend([full[D_NEG], full[V_NEG], full[W_NEG]]);
        }
        if self.model.has(Dip::Positive) {
            out.extend([full[D_POS], full[V_POS], full[W_POS], full[A1], full[A2]]);
        }
        out
    }

    fn spectrum(&self, free: &[f64]) -> SpectrumModel {
        SpectrumModel {
            p: self.full(free),
            neg: self.model.has(Dip::Negative),
            pos: self.model.has(Dip::Positive),
        }
    }

    /// Feasible: positive widths below the sweep span, dips inside the
    /// sweep, and a positive-dip exponent that is positive and increasing
    /// (a1 > 0, a3 > 0, a2² < 3·a1·a3: g′ has no positive root).
    fn feasible(&self, free: &[f64], range: (f64, f64)) -> bool {
        if free.iter().any(|v| !v.is_finite()) {
            return false;
        }
        let p = self.full(free);
        let span = range.1 - range.0;
        let dip_ok = |v: f64, w: f64| w > 0.0 && w < span && v >= range.0 && v <= range.1;
        if self.model.has(Dip::Negative) && !dip_ok(p[V_NEG], p[W_NEG]) {
            return false;
        }
        if self.model.has(Dip::Positive) {
            if !dip_ok(p[V_POS], p[W_POS]) {
                return false;
            }
            let (a1, a2, a3) = (p[A1], p[A2], p[A3]);
            if !(a1 > 0.0 && a3 > 0.0 && a2 * a2 < 3.0 * a1 * a3) {
                return false;
            }
        }
        true
    }
}

// ---------------------------------------------------------------------------
// Small dense linear algebra (row-major n×n).

/// Cholesky factor L (lower, row-major) of a symmetric positive-definite
/// matrix, or `None`.
fn cholesky(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let mut l = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..=i {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= l[i * n + k] * l[j * n + k];
            }
            if i == j {
                if !(s > 0.0) || !s.is_finite() {
                    return None;
                }
                l[i * n + i] = s.sqrt();
            } else {
                l[i * n + j] = s / l[j * n + j];
            }
        }
    }
    Some(l)
}

fn cholesky_solve(l: &[f64], n: usize, b: &[f64]) -> Vec<f64> {
    let mut y = b.to_vec();
    for i in 0..n {
        let mut s = y[i];
        for k in 0..i {
            s -= l[i * n + k] * y[k];
        }
        y[i] = s / l[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = y[i];
        for k in i + 1..n {
            s -= l[k * n + i] * y[k];
        }
        y[i] = s / l[i * n + i];
    }
    y
}

/// Inverse of an SPD matrix via a scaled Cholesky factorisation (the
/// scaling by the diagonal makes the factorisation insensitive to the
/// parameters' units). `None` if singular.
fn spd_inverse(a: &[f64], n: usize) -> Option<Vec<f64>> {
    let d: Vec<f64> = (0..n).map(|i| a[i * n + i]).collect();
    if d.iter().any(|&x| !(x > 0.0)) {
        return None;
    }
    let s: Vec<f64> = d.iter().map(|x| 1.0 / x.sqrt()).collect();
    let mut b = vec![0.0; n * n];
    for i in 0..n {
        for j in 0..n {
            b[i * n + j] = a[i * n + j] * s[i] * s[j];
        }
    }
    let l = cholesky(&b, n)?;
    let mut inv = vec![0.0; n * n];
    for j in 0..n {
        let mut e = vec![0.0; n];
        e[j] = 1.0;
        let col = cholesky_solve(&l, n, &e);
        for i in 0..n {
            inv[i * n + j] = col[i] * s[i] * s[j];
        }
    }
    inv.iter().all(|v| v.is_finite()).then_some(inv)
}

// ---------------------------------------------------------------------------
// The least-squares problem.

struct Problem<'a> {
    vb: &'a [f64],
    df: &'a [f64],
    lag: f64,
    layout: Layout,
    range: (f64, f64),
}

impl Problem<'_> {
    /// Residual sum of squares at `free` (model through the lag).
    fn rss(&self, free: &[f64]) -> f64 {
        let m = self.layout.spectrum(free);
        let mut pred: Vec<f64> = self.vb.iter().map(|&v| m.value(v)).collect();
        apply_lag(&mut pred, self.lag);
        pred.iter().zip(self.df).map(|(p, y)| (y - p).powi(2)).sum()
    }

    /// Residuals and the Jacobian of the model (row-major N×P).
    fn residuals_and_jacobian(&self, free: &[f64]) -> (Vec<f64>, Vec<f64>) {
        let m = self.layout.spectrum(free);
        let np = self.layout.len();
        let n = self.vb.len();
        let mut pred = Vec::with_capacity(n);
        let mut jac = vec![0.0; n * np];
        let mut g = [0.0; 12];
        for (i, &v) in self.vb.iter().enumerate() {
            pred.push(m.value_and_gradient(v, &mut g));
            for (j, col) in self.layout.columns.iter().enumerate() {
                jac[i * np + j] = col.iter().zip(&g).map(|(c, gi)| c * gi).sum();
            }
        }
        if self.lag > 0.0 {
            let r = self.lag;
            apply_lag(&mut pred, r);
            for i in 1..n {
                for j in 0..np {
                    jac[i * np + j] = r * jac[(i - 1) * np + j] + (1.0 - r) * jac[i * np + j];
                }
            }
        }
        let res = pred.iter().zip(self.df).map(|(p, y)| y - p).collect();
        (res, jac)
    }
}

struct LmResult {
    free: Vec<f64>,
    rss: f64,
    iterations: usize,
    converged: bool,
}

fn normal_equations(res: &[f64], jac: &[f64], np: usize) -> (Vec<f64>, Vec<f64>) {
    let mut a = vec![0.0; np * np];
    let mut g = vec![0.0; np];
    for (row, r) in jac.chunks_exact(np).zip(res) {
        for j in 0..np {
            g[j] += row[j] * r;
            for k in 0..=j {
                a[j * np + k] += row[j] * row[k];
            }
        }
    }
    for j in 0..np {
        for k in 0..j {
            a[k * np + j] = a[j * np + k];
        }
    }
    (a, g)
}

fn levenberg_marquardt(pr: &Problem, start: Vec<f64>, max_iterations: usize) -> LmResult {
    let np = pr.layout.len();
    let mut p = start;
    let (mut res, mut jac) = pr.residuals_and_jacobian(&p);
    let mut rss: f64 = res.iter().map(|r| r * r).sum();
    let mut mu = -1.0;
    let mut nu = 2.0;
    let mut converged = false;
    let mut iterations = 0;
    while iterations < max_iterations {
        iterations += 1;
        if rss <= 1e-300 {
            converged = true;
            break;
        }
        let (a, g) = normal_equations(&res, &jac, np);
        let diag: Vec<f64> = (0..np).map(|j| a[j * np + j].max(1e-300)).collect();
        if mu < 0.0 {
            mu = 1e-3;
        }
        // Gradient test, scaled: cosine between residual and each column.
        let gmax = (0..np)
            .map(|j| g[j].abs() / (diag[j] * rss).sqrt())
            .fold(0.0, f64::max);
        if gmax < 1e-10 {
            converged = true;
            break;
        }
        let mut accepted = false;
        while mu < 1e20 {
            let mut m = a.clone();
            for j in 0..np {
                m[j * np + j] += mu * diag[j];
            }
            let Some(l) = cholesky(&m, np) else {
                mu *= nu;
                nu *= 2.0;
                continue;
            };
            let delta = cholesky_solve(&l, np, &g);
            let trial: Vec<f64> = p.iter().zip(&delta).map(|(x, d)| x + d).collect();
            if !pr.layout.feasible(&trial, pr.range) {
                mu *= nu;
                nu *= 2.0;
                continue;
            }
            let rss_new = pr.rss(&trial);
            let predicted: f64 = (0..np)
                .map(|j| delta[j] * (mu * diag[j] * delta[j] + g[j]))
                .sum();
            let rho = if predicted > 0.0 {
                (rss - rss_new) / predicted
            } else {
                -1.0
            };
            if rss_new.is_finite() && rho > 0.0 {
                let decrease = rss - rss_new;
                // Step small against the parameters' uncertainty scale:
                // δ_j²·A_jj is the χ² change along j.
                let step_small = (0..np).all(|j| delta[j] * delta[j] * diag[j] <= 1e-16 * rss);
                p = trial;
                (res, jac) = pr.residuals_and_jacobian(&p);
                rss = res.iter().map(|r| r * r).sum();
                mu *= f64::max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0).powi(3));
                nu = 2.0;
                accepted = true;
                if decrease <= 1e-14 * rss || step_small {
                    converged = true;
                }
                break;
            }
            mu *= nu;
            nu *= 2.0;
        }
        if !accepted {
            // No feasible descent direction left: a (possibly constrained)
            // minimum.
            converged = true;
        }
        if converged {
            break;
        }
    }
    LmResult {
        free: p,
        rss,
        iterations,
        converged,
    }
}

// ---------------------------------------------------------------------------
// Initialisation.

/// A dip candidate from the initialisation.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DipGuess {
    /// Centre (midpoint of the half-depth crossings), V.
    pub center: f64,
    /// Half width at half depth, V.
    pub hwhm: f64,
    /// Depth below the background (negative for a dip), Hz.
    pub depth: f64,
    /// Depth over the noise of the smoothed residual.
    pub significance: f64,
}

/// What the initialisation found.
#[derive(Clone, Debug, PartialEq)]
pub struct Initial {
    /// Background `[c1, c2, c3]` of the masked quadratic fit.
    pub background: [f64; 3],
    /// Noise σ estimated from the second differences, Hz.
    pub sigma_estimate: f64,
    /// Dip candidates, deepest first (at most two).
    pub dips: Vec<DipGuess>,
    /// Significance of the deepest minimum, accepted or not.
    pub best_significance: f64,
}

fn median(v: &mut [f64]) -> f64 {
    if v.is_empty() {
        return 0.0;
    }
    v.sort_by(f64::total_cmp);
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// Robust noise σ from second differences of Δf in Vb order:
/// `1.4826·MAD/√6` (a second difference of white noise has variance 6σ²;
/// unlike first differences it does not see the local slope, so the dips'
/// flanks hardly inflate it).
pub fn noise_from_differences(df_in_vb_order: &[f64]) -> f64 {
    let mut d: Vec<f64> = df_in_vb_order
        .windows(3)
        .map(|w| w[2] - 2.0 * w[1] + w[0])
        .collect();
    let m = median(&mut d.clone());
    let mut dev: Vec<f64> = d.iter_mut().map(|x| (*x - m).abs()).collect();
    1.4826 * median(&mut dev) / 6f64.sqrt()
}

/// Least-squares quadratic `[c1, c2, c3]` through the points with
/// `mask[i] == false` (excluded when true); `None` if degenerate.
fn quadratic_fit(vb: &[f64], df: &[f64], mask: &[bool]) -> Option<[f64; 3]> {
    let used: Vec<usize> = (0..vb.len()).filter(|&i| !mask[i]).collect();
    if used.len() < 3 {
        return None;
    }
    let (lo, hi) = used
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |a, &i| {
            (a.0.min(vb[i]), a.1.max(vb[i]))
        });
    let c = 0.5 * (lo + hi);
    let s = 0.5 * (hi - lo);
    if !(s > 0.0) {
        return None;
    }
    let mut a = [0.0; 9];
    let mut b = [0.0; 3];
    for &i in &used {
        let u = (vb[i] - c) / s;
        let phi = [1.0, u, u * u];
        for j in 0..3 {
            b[j] += phi[j] * df[i];
            for k in 0..3 {
                a[j * 3 + k] += phi[j] * phi[k];
            }
        }
    }
    let l = cholesky(&a, 3)?;
    let x = cholesky_solve(&l, 3, &b);
    // Δf = x0 + x1·u + x2·u², u = (Vb − c)/s.
    let (b0, b1, b2) = (x[0], x[1] / s, x[2] / (s * s));
    let c1 = b2;
    let c2 = b1 - 2.0 * b2 * c;
    let c3 = b0 - b1 * c + b2 * c * c;
    [c1, c2, c3]
        .iter()
        .all(|v| v.is_finite())
        .then_some([c1, c2, c3])
}

fn moving_average(r: &[f64], k: usize) -> Vec<f64> {
    let n = r.len();
    let h = k / 2;
    let mut prefix = vec![0.0; n + 1];
    for i in 0..n {
        prefix[i + 1] = prefix[i] + r[i];
    }
    (0..n)
        .map(|i| {
            let a = i.saturating_sub(h);
            let b = (i + h + 1).min(n);
            (prefix[b] - prefix[a]) / (b - a) as f64
        })
        .collect()
}

/// Finds the background and up to two dips in a sweep sorted by Vb.
pub fn initialise(vb: &[f64], df: &[f64], sigma: Option<f64>) -> Option<Initial> {
    let n = vb.len();
    let sigma_estimate = noise_from_differences(df);
    let span_y = df.iter().fold(f64::NEG_INFINITY, |a, &b| a.max(b))
        - df.iter().fold(f64::INFINITY, |a, &b| a.min(b));
    // Below f32 resolution (the plant's and a board's Δf) nothing is signal.
    let max_abs = df.iter().fold(0.0f64, |a, &b| a.max(b.abs()));
    let floor = (1e-6 * max_abs).max(1e-9 * span_y.abs()).max(1e-300);
    let sig = sigma.unwrap_or(sigma_estimate).max(floor);
    // Background with the dip points masked iteratively; the threshold is
    // 3× the larger of σ and the robust scale of the unmasked residuals,
    // so a (nearly) noise-free sweep does not peel off half its points on
    // every pass.
    let mut mask = vec![false; n];
    let mut bg = quadratic_fit(vb, df, &mask)?;
    for _ in 0..30 {
        let r: Vec<f64> = (0..n)
            .map(|i| df[i] - ((bg[0] * vb[i] + bg[1]) * vb[i] + bg[2]))
            .collect();
        let mut kept: Vec<f64> = (0..n).filter(|&i| !mask[i]).map(|i| r[i]).collect();
        let m = median(&mut kept.clone());
        let mut dev: Vec<f64> = kept.iter_mut().map(|x| (*x - m).abs()).collect();
        let scale = sig.max(1.4826 * median(&mut dev));
        let new: Vec<bool> = r.iter().map(|&x| x < -3.0 * scale).collect();
        if new == mask {
            break;
        }
        if new.iter().filter(|&&m| !m).count() < (n / 5).max(6) {
            break;
        }
        mask = new;
        match quadratic_fit(vb, df, &mask) {
            Some(b) => bg = b,
            None => break,
        }
    }
    // The residual searched: a found dip's region is blanked, so the wide
    // smoothing windows do not drag its flanks into the next search.
    let mut work: Vec<f64> = (0..n)
        .map(|i| df[i] - ((bg[0] * vb[i] + bg[1]) * vb[i] + bg[2]))
        .collect();
    let mut excluded = vec![false; n];
    let mut dips = Vec::new();
    let mut best_significance = 0.0;
    for round in 0..2 {
        let mut best: Option<(f64, usize, usize)> = None;
        let mut smoothed: Vec<(usize, Vec<f64>)> = Vec::new();
        for k in [1usize, 3, 5, 9, 17, 33, 65] {
            if k > 1 && k > n / 4 {
                break;
            }
            let s = moving_average(&work, k);
            for i in 0..n {
                if excluded[i] {
                    continue;
                }
                let z = -s[i] * (k as f64).sqrt() / sig;
                if best.is_none_or(|b| z > b.0) {
                    best = Some((z, k, i));
                }
            }
            smoothed.push((k, s));
        }
        let Some((z, k, i)) = best else { break };
        if round == 0 {
            best_significance = z;
        }
        if z < MIN_SIGNIFICANCE {
            break;
        }
        let Some(s) = smoothed.iter().find(|(kk, _)| *kk == k).map(|(_, s)| s) else {
            break;
        };
        let depth = s[i];
        let half = 0.5 * depth;
        // Half-depth crossings, walking out from the minimum.
        let mut below = 1usize;
        let mut left = None;
        let mut j = i;
        while j > 0 {
            j -= 1;
            if s[j] >= half {
                let t = (half - s[j]) / (s[j + 1] - s[j]);
                left = Some(vb[j] + t * (vb[j + 1] - vb[j]));
                break;
            }
            below += 1;
        }
        let mut right = None;
        let mut j = i;
        while j + 1 < n {
            j += 1;
            if s[j] >= half {
                let t = (half - s[j - 1]) / (s[j] - s[j - 1]);
                right = Some(vb[j - 1] + t * (vb[j] - vb[j - 1]));
                break;
            }
            below += 1;
        }
        let (center, hwhm) = match (left, right) {
            (Some(l), Some(r)) => (0.5 * (l + r), 0.5 * (r - l)),
            (Some(l), None) => (vb[i], vb[i] - l),
            (None, Some(r)) => (vb[i], r - vb[i]),
            (None, None) => break,
        };
        // A second dip must be a charging dip, not the first one's tail or
        // a background wiggle: at least MIN_SECOND_DEPTH of its depth.
        let deep_enough = dips
            .first()
            .is_none_or(|d: &DipGuess| depth.abs() >= MIN_SECOND_DEPTH * d.depth.abs());
        let ok = below >= 3 && hwhm > 0.0 && hwhm.is_finite() && deep_enough;
        // Mask the region either way, so a rejected spike does not block the
        // search for the other dip.
        let reach = 3.0 * hwhm.max(0.0);
        for ((e, &v), r) in excluded.iter_mut().zip(vb).zip(work.iter_mut()) {
            if (v - center).abs() <= reach {
                *e = true;
                *r = 0.0;
            }
        }
        excluded[i] = true;
        work[i] = 0.0;
        if ok {
            dips.push(DipGuess {
                center,
                hwhm,
                depth,
                significance: z,
            });
        }
    }
    Some(Initial {
        background: bg,
        sigma_estimate,
        dips,
        best_significance,
    })
}

/// x where the positive-dip exponent with shape `a` reaches `level`
/// (bisection; g is increasing on the feasible set).
fn shape_crossing(a: [f64; 3], level: f64) -> f64 {
    let g = |x: f64| {
        let x2 = x * x;
        x2 * (a[0] + x2 * (a[1] + x2 * a[2]))
    };
    let (mut lo, mut hi) = (0.0, 1.0);
    while g(hi) < level && hi < 1e6 {
        hi *= 2.0;
    }
    for _ in 0..100 {
        let m = 0.5 * (lo + hi);
        if g(m) < level {
            lo = m;
        } else {
            hi = m;
        }
    }
    0.5 * (lo + hi)
}

/// Which dip a single candidate is: the hint, else the background slope at
/// the dip (rising: negative dip), else the sign of Vb.
fn classify(guess: &DipGuess, bg: [f64; 3], hint: Option<Dip>) -> Dip {
    if let Some(d) = hint {
        return d;
    }
    let slope = 2.0 * bg[0] * guess.center + bg[1];
    // "Significant" slope: the background changes by more than 1 % of the
    // dip depth across one half-width.
    if (slope * guess.hwhm).abs() > 0.01 * guess.depth.abs() {
        if slope > 0.0 {
            Dip::Negative
        } else {
            Dip::Positive
        }
    } else if guess.center < 0.0 {
        Dip::Negative
    } else {
        Dip::Positive
    }
}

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

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn gradient_matches_finite_differences() {
        let m =
            SpectrumModel::from_params(&SpectrumParams::paper(), SpectrumParams::paper_positions());
        for &v in &[-1.33, -1.3, -1.28, 0.2, 4.2, 4.31, 4.4] {
            let mut g = [0.0; 12];
            let f = m.value_and_gradient(v, &mut g);
            assert!((f - m.value(v)).abs() < 1e-12);
            for i in 0..12 {
                let h = 1e-6 * (1.0 + m.p[i].abs());
                let mut a = m;
                let mut b = m;
                a.p[i] += h;
                b.p[i] -= h;
                let fd = (a.value(v) - b.value(v)) / (2.0 * h);
                assert!((fd - g[i]).abs() < 1e-5 * (1.0 + g[i].abs()), "{i} at {v}");
            }
            let d = m.derivatives(v);
            let h = 1e-5;
            let d2p = m.derivatives(v + h)[2];
            let d2m = m.derivatives(v - h)[2];
            assert!(((d2p - d2m) / (2.0 * h) - d[3]).abs() < 1e-4 * (1.0 + d[3].abs()));
        }
    }

    #[test]
    fn model_agrees_with_the_core_spectrum() {
        let s = sqdm_core::Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        let m = SpectrumModel::from_params(s.params(), dips);
        for &v in &[-1.5, -1.3, 0.0, 4.25, 4.3, 4.5] {
            let (f, d1, d2) = s.with_derivatives(v, dips);
            let [g, g1, g2, _] = m.derivatives(v);
            assert!((f - g).abs() < 1e-9 && (d1 - g1).abs() < 1e-6 && (d2 - g2).abs() < 1e-3);
        }
        for dip in [Dip::Negative, Dip::Positive] {
            let a = s.dip_minimum(dip, dips).unwrap();
            let b = m.dip_minimum(dip).unwrap();
            assert!((a - b).abs() < 1e-9, "{dip:?}: {a} vs {b}");
        }
    }

    #[test]
    fn gauge_columns_round_trip() {
        let l = Layout::new(FitModel::BothDips, 1.5);
        let m =
            SpectrumModel::from_params(&SpectrumParams::paper(), SpectrumParams::paper_positions());
        let free = l.free(&m.p);
        let back = l.full(&free);
        for i in 0..12 {
            assert!((back[i] - m.p[i]).abs() < 1e-6, "{i}");
        }
        assert!((POS_SHAPE_SUM - 1.73).abs() < 1e-12);
    }

    #[test]
    fn lag_recursion() {
        let mut v = vec![1.0, 0.0, 0.0];
        apply_lag(&mut v, 0.5);
        assert_eq!(v, vec![1.0, 0.5, 0.25]);
    }
}
