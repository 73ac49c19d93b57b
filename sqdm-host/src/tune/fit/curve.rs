//! The model as a curve: values and derivatives in `f64`, the PLL lag.

#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

use super::*;

/// The spectrum model with `f64` parameters ([`PARAM_NAMES`] order) and
/// the set of dips it contains.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SpectrumCurve {
    /// Parameters.
    pub p: [f64; 12],
    /// The negative dip is included.
    pub neg: bool,
    /// The positive dip is included.
    pub pos: bool,
}

/// One dip term and what the derivatives need.
pub(super) struct DipEval {
    /// exp(−g(x)).
    pub(super) e: f64,
    pub(super) x: f64,
    pub(super) g1: f64,
    pub(super) g2: f64,
    pub(super) g3: f64,
}

pub(super) fn dip_eval(v: f64, center: f64, w: f64, a: [f64; 3]) -> DipEval {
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

impl SpectrumCurve {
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

    pub(super) fn pos_shape(&self) -> [f64; 3] {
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
