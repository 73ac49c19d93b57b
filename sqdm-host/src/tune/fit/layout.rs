//! The free-parameter layout: which of the 12 model parameters the fit moves.

#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

use super::*;

// ---------------------------------------------------------------------------
// Free-parameter layout.

/// The map from the free parameters to the 12 model parameters:
/// `full = offset + Σ_j columns[j]·free[j]` (linear).
#[derive(Clone, Debug)]
pub(super) struct Layout {
    pub(super) model: FitModel,
    pub(super) center: f64,
    pub(super) columns: Vec<[f64; 12]>,
    pub(super) offset: [f64; 12],
}

impl Layout {
    pub(super) fn new(model: FitModel, center: f64) -> Self {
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

    pub(super) fn len(&self) -> usize {
        self.columns.len()
    }

    pub(super) fn full(&self, free: &[f64]) -> [f64; 12] {
        let mut p = self.offset;
        for (c, &x) in self.columns.iter().zip(free) {
            for (pi, ci) in p.iter_mut().zip(c) {
                *pi += ci * x;
            }
        }
        p
    }

    /// The free vector of a full vector that satisfies the gauge.
    pub(super) fn free(&self, full: &[f64; 12]) -> Vec<f64> {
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

    pub(super) fn spectrum(&self, free: &[f64]) -> SpectrumCurve {
        SpectrumCurve {
            p: self.full(free),
            neg: self.model.has(Dip::Negative),
            pos: self.model.has(Dip::Positive),
        }
    }

    /// Feasible: positive widths below the sweep span, dips inside the
    /// sweep, and a positive-dip exponent that is positive and increasing
    /// (a1 > 0, a3 > 0, a2² < 3·a1·a3: g′ has no positive root).
    pub(super) fn feasible(&self, free: &[f64], range: (f64, f64)) -> bool {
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
