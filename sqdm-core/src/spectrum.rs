//! The Δf(Vb) spectrum model of Sec. II-C: parabola plus two dips.
//!
//! ```text
//! Δf(Vb) = c1·Vb² + c2·Vb + c3 + d⁻·exp(−g⁻((Vb−V⁻)/w⁻)) + d⁺·exp(−g⁺((Vb−V⁺)/w⁺))
//! g⁻(x) = x²                  (the Gaussian of eq. negPeak)
//! g⁺(x) = a1·x² + a2·x⁴ + a3·x⁶  (eq. posPeak)
//! ```
//!
//! Tab. I calls the parabola coefficients c1, c2, c3 and the text p1, p2, p3:
//! they are the same. The dip positions V∓ are inputs (they move with the
//! sample's potential); everything else is a fixed property of the tip.
//!
//! The paper defines V∓ as the voltages where the dips reach their
//! minimum; with the sloped background that is not the dip parameter.
//! [`Spectrum::dip_minimum`] finds the true minimum (Newton on Δf′), which
//! is the reference for every tracking error.

use crate::error::{ParamError, Problem};
use crate::exp::EXP_NEG_MAX;

/// Which of the two dips.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Dip {
    /// The dip at negative bias, V⁻.
    #[cfg_attr(feature = "serde", serde(rename = "neg"))]
    Negative,
    /// The dip at positive bias, V⁺.
    #[cfg_attr(feature = "serde", serde(rename = "pos"))]
    Positive,
}

impl Dip {
    /// Short name (`neg`/`pos`).
    pub fn name(self) -> &'static str {
        match self {
            Dip::Negative => "neg",
            Dip::Positive => "pos",
        }
    }

    /// Which way is "inner" (towards the parabola's vertex): +1 for the
    /// negative dip (its inner slope is on the right), −1 for the positive.
    pub fn inner_sign(self) -> f64 {
        match self {
            Dip::Negative => 1.0,
            Dip::Positive => -1.0,
        }
    }
}

/// The two dip positions (the dip parameters V∓ of eqs. negPeak/posPeak), V.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct DipPositions {
    /// V⁻ in V.
    pub v_neg: f32,
    /// V⁺ in V.
    pub v_pos: f32,
}

impl DipPositions {
    /// The position of one dip.
    pub fn get(&self, dip: Dip) -> f32 {
        match dip {
            Dip::Negative => self.v_neg,
            Dip::Positive => self.v_pos,
        }
    }
}

/// The spectrum model a controller is built on: the (fitted) spectrum
/// parameters and the dip positions at the first pixel, which resolve a
/// law's operating point (procedure step 1: a local sweep and its fit).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct SpectrumModel {
    /// The spectrum parameters.
    pub spectrum: SpectrumParams,
    /// The dip positions at the first pixel, V.
    pub dips: DipPositions,
}

impl SpectrumModel {
    /// Tab. I with its dip positions (an assumption, not a fit: right for
    /// the emulated microscope, no background for a real instrument).
    pub const fn paper() -> Self {
        Self {
            spectrum: SpectrumParams::paper(),
            dips: SpectrumParams::paper_positions(),
        }
    }

    /// The validated spectrum.
    pub fn build(&self) -> Result<Spectrum, ParamError> {
        Spectrum::new(self.spectrum)
    }
}

/// Parameters of the spectrum ansatz (Tab. I is [`SpectrumParams::paper`]).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct SpectrumParams {
    /// Parabola c1 (= p1), Hz/V².
    pub c1: f32,
    /// Parabola c2 (= p2), Hz/V.
    pub c2: f32,
    /// Parabola c3 (= p3), Hz.
    pub c3: f32,
    /// Positive-dip shape a1 (x² term of g), dimensionless.
    pub a1: f32,
    /// Positive-dip shape a2 (x⁴ term of g).
    pub a2: f32,
    /// Positive-dip shape a3 (x⁶ term of g).
    pub a3: f32,
    /// Negative-dip depth d⁻, Hz (negative: a dip).
    pub d_neg: f32,
    /// Positive-dip depth d⁺, Hz.
    pub d_pos: f32,
    /// Negative-dip width w⁻, V.
    pub w_neg: f32,
    /// Positive-dip width w⁺, V.
    pub w_pos: f32,
}

impl SpectrumParams {
    /// Tab. I of the paper.
    pub const fn paper() -> Self {
        Self {
            c1: -1.3,
            c2: 0.56,
            c3: -0.76,
            a1: 0.70,
            a2: -0.61,
            a3: 1.64,
            d_neg: -1.1,
            d_pos: -4.6,
            w_neg: 0.022,
            w_pos: 0.087,
        }
    }

    /// The dip positions of Tab. I: V⁻ = −1.3 V, V⁺ = 4.3 V.
    pub const fn paper_positions() -> DipPositions {
        DipPositions {
            v_neg: -1.3,
            v_pos: 4.3,
        }
    }

    /// Checks that every field is finite and the widths positive.
    pub fn validate(&self) -> Result<(), ParamError> {
        for (field, v) in [
            ("spectrum.c1", self.c1),
            ("spectrum.c2", self.c2),
            ("spectrum.c3", self.c3),
            ("spectrum.a1", self.a1),
            ("spectrum.a2", self.a2),
            ("spectrum.a3", self.a3),
        ] {
            ParamError::check(field, v, -1e6, 1e6)?;
        }
        ParamError::check("spectrum.d_neg", self.d_neg, -1e3, 1e3)?;
        ParamError::check("spectrum.d_pos", self.d_pos, -1e3, 1e3)?;
        ParamError::check("spectrum.w_neg", self.w_neg, 1e-6, 10.0)?;
        ParamError::check("spectrum.w_pos", self.w_pos, 1e-6, 10.0)?;
        Ok(())
    }

    /// The shape polynomial coefficients `[a1, a2, a3]` of one dip.
    pub fn shape(&self, dip: Dip) -> [f32; 3] {
        match dip {
            Dip::Negative => [1.0, 0.0, 0.0],
            Dip::Positive => [self.a1, self.a2, self.a3],
        }
    }

    /// Depth of one dip, Hz.
    pub fn depth(&self, dip: Dip) -> f32 {
        match dip {
            Dip::Negative => self.d_neg,
            Dip::Positive => self.d_pos,
        }
    }

    /// Width of one dip, V.
    pub fn width(&self, dip: Dip) -> f32 {
        match dip {
            Dip::Negative => self.w_neg,
            Dip::Positive => self.w_pos,
        }
    }
}

impl Default for SpectrumParams {
    fn default() -> Self {
        Self::paper()
    }
}

/// Floating-point operations the spectrum is evaluated with (`f32` for the
/// per-sample plant, `f64` for minima and metrics).
pub trait SpectrumFloat:
    Copy
    + PartialOrd
    + core::ops::Add<Output = Self>
    + core::ops::Sub<Output = Self>
    + core::ops::Mul<Output = Self>
    + core::ops::Div<Output = Self>
    + core::ops::Neg<Output = Self>
{
    /// Conversion from the `f32` parameters.
    fn of(x: f32) -> Self;
    /// `d·e^(−self)` for |self| ≤ [`EXP_NEG_MAX`].
    fn exp_neg_times(self, d: Self) -> Self;
    /// `self / w`, given `w` and its `f32` reciprocal `inv_w`.
    fn per_width(self, w: f32, inv_w: f32) -> Self;
}

impl SpectrumFloat for f32 {
    #[inline]
    fn of(x: f32) -> Self {
        x
    }
    /// The table method of [`crate::exp`]: the plant's per-sample path.
    #[inline]
    fn exp_neg_times(self, d: Self) -> Self {
        crate::exp::exp_neg_times(self, d)
    }
    /// A multiplication (a division has three times its latency, and the
    /// simulated loop waits for this result every sample).
    #[inline]
    fn per_width(self, _w: f32, inv_w: f32) -> Self {
        self * inv_w
    }
}

impl SpectrumFloat for f64 {
    #[inline]
    fn of(x: f32) -> Self {
        x as f64
    }
    #[inline]
    fn exp_neg_times(self, d: Self) -> Self {
        d * libm::exp(-self)
    }
    /// An exact division: the offline minima and derivatives.
    #[inline]
    fn per_width(self, w: f32, _inv_w: f32) -> Self {
        self / w as f64
    }
}

/// The spectrum model: parameters plus evaluation, derivatives and minima.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Spectrum {
    params: SpectrumParams,
    /// 1/w⁻, 1/w⁺ in `f32` (see [`SpectrumFloat::per_width`]).
    inv_width: [f32; 2],
}

impl Spectrum {
    /// A validated spectrum model.
    pub fn new(params: SpectrumParams) -> Result<Self, ParamError> {
        params.validate()?;
        Ok(Self::unchecked(params))
    }

    /// The paper's spectrum (Tab. I).
    pub fn paper() -> Self {
        Self::unchecked(SpectrumParams::paper())
    }

    fn unchecked(params: SpectrumParams) -> Self {
        Self {
            params,
            inv_width: [1.0 / params.w_neg, 1.0 / params.w_pos],
        }
    }

    /// The parameters.
    pub fn params(&self) -> &SpectrumParams {
        &self.params
    }

    /// The background parabola at `vb`.
    #[inline]
    pub fn background<F: SpectrumFloat>(&self, vb: F) -> F {
        let p = &self.params;
        (F::of(p.c1) * vb + F::of(p.c2)) * vb + F::of(p.c3)
    }

    /// One dip's contribution and its first two derivatives with respect to
    /// Vb at `vb`, for a dip centred at `center`.
    #[inline]
    pub fn dip_terms<F: SpectrumFloat>(&self, dip: Dip, vb: F, center: F) -> (F, F, F) {
        let [a1, a2, a3] = self.params.shape(dip);
        let (a1, a2, a3) = (F::of(a1), F::of(a2), F::of(a3));
        let w = self.params.width(dip);
        let inv_w = match dip {
            Dip::Negative => self.inv_width[0],
            Dip::Positive => self.inv_width[1],
        };
        let d = F::of(self.params.depth(dip));
        let x = (vb - center).per_width(w, inv_w);
        let w = F::of(w);
        let x2 = x * x;
        let g = match dip {
            // The Gaussian of eq. negPeak: the same value the polynomial
            // gives for [1, 0, 0], three operations sooner.
            Dip::Negative => x2,
            // Estrin's order: four multiplications' latency instead of five.
            Dip::Positive => x2 * a1 + (x2 * x2) * (a2 + x2 * a3),
        };
        let g1 = x * (F::of(2.0) * a1 + x2 * (F::of(4.0) * a2 + x2 * F::of(6.0) * a3));
        let g2 = F::of(2.0) * a1 + x2 * (F::of(12.0) * a2 + x2 * F::of(30.0) * a3);
        // Far from the dip the term is below e^{−86}·|d| ≈ 10⁻³⁷ Hz, some 30
        // orders of magnitude under any Δf resolution: skip the exponential
        // (most samples are far from the other dip).
        if g > F::of(EXP_NEG_MAX) {
            return (F::of(0.0), F::of(0.0), F::of(0.0));
        }
        let e = g.exp_neg_times(d);
        (e, -e * g1 / w, e * (g1 * g1 - g2) / (w * w))
    }

    /// Δf(Vb) in Hz for dips at `dips`.
    #[inline]
    pub fn delta_f<F: SpectrumFloat>(&self, vb: F, dips: DipPositions) -> F {
        self.background(vb) + self.dips_sum(vb, dips)
    }

    /// The two dip terms of Δf(Vb), Hz (Δf without the background).
    #[inline(always)]
    pub fn dips_sum<F: SpectrumFloat>(&self, vb: F, dips: DipPositions) -> F {
        let (n, _, _) = self.dip_terms(Dip::Negative, vb, F::of(dips.v_neg));
        let (p, _, _) = self.dip_terms(Dip::Positive, vb, F::of(dips.v_pos));
        n + p
    }

    /// (Δf, dΔf/dVb, d²Δf/dVb²) at `vb` (f64).
    pub fn with_derivatives(&self, vb: f64, dips: DipPositions) -> (f64, f64, f64) {
        let p = &self.params;
        let (n0, n1, n2) = self.dip_terms(Dip::Negative, vb, dips.v_neg as f64);
        let (p0, p1, p2) = self.dip_terms(Dip::Positive, vb, dips.v_pos as f64);
        let c1 = p.c1 as f64;
        (
            self.background(vb) + n0 + p0,
            2.0 * c1 * vb + p.c2 as f64 + n1 + p1,
            2.0 * c1 + n2 + p2,
        )
    }

    /// The voltage where `dip` reaches its minimum (Δf′ = 0, Δf″ > 0) when
    /// the dips sit at `dips`. Newton's method from the dip parameter,
    /// kept inside ±1 dip width; fails if no minimum lies there.
    pub fn dip_minimum(&self, dip: Dip, dips: DipPositions) -> Result<f64, ParamError> {
        self.dip_minimum_from(dip, dips, 0.0)
    }

    /// [`Self::dip_minimum`] with Newton's method started `offset` V from the
    /// dip parameter (e.g. the previous pixel's minimum offset: two
    /// iterations instead of six when the map is scanned pixel by pixel).
    pub fn dip_minimum_from(
        &self,
        dip: Dip,
        dips: DipPositions,
        offset: f64,
    ) -> Result<f64, ParamError> {
        let center = dips.get(dip) as f64;
        let w = self.params.width(dip) as f64;
        let mut v = center + if offset.abs() < w { offset } else { 0.0 };
        for _ in 0..60 {
            let (_, d1, d2) = self.with_derivatives(v, dips);
            if d2 <= 0.0 {
                break;
            }
            let step = d1 / d2;
            v -= step;
            if (v - center).abs() > w {
                break;
            }
            // Newton converges quadratically: after a step of 10 nV the
            // error is ≈ |Δf‴/2Δf″|·step² < 10⁻¹⁴ V, so no confirming step.
            if step.abs() < 1e-8 {
                return Ok(v);
            }
        }
        Err(ParamError::new(
            match dip {
                Dip::Negative => "dips.v_neg",
                Dip::Positive => "dips.v_pos",
            },
            center as f32,
            Problem::NoDipMinimum,
        ))
    }

    /// The voltage on `dip`'s inner slope, between its minimum and the
    /// inner shoulder, where Δf equals `target` (bisection, f64). `None` if
    /// Δf does not reach `target` there.
    pub fn inner_crossing(&self, dip: Dip, dips: DipPositions, target: f64) -> Option<f64> {
        let vmin = self.dip_minimum(dip, dips).ok()?;
        let s = dip.inner_sign();
        // The shoulder: walk inwards until the slope changes sign (the dip
        // flattens into the background), at most 6 widths.
        let w = self.params.width(dip) as f64;
        let slope_sign = s; // Δf rises going inwards on the inner slope.
        let mut hi = vmin;
        let step = w / 64.0;
        for _ in 0..(6 * 64) {
            let next = hi + s * step;
            let (_, d1, _) = self.with_derivatives(next, dips);
            hi = next;
            if d1 * slope_sign <= 0.0 {
                break;
            }
        }
        let f_lo = self.delta_f(vmin, dips) - target;
        let f_hi = self.delta_f(hi, dips) - target;
        if f_lo > 0.0 || f_hi < 0.0 {
            return None;
        }
        let (mut a, mut b) = (vmin, hi);
        for _ in 0..80 {
            let m = 0.5 * (a + b);
            if self.delta_f(m, dips) - target < 0.0 {
                a = m;
            } else {
                b = m;
            }
        }
        Some(0.5 * (a + b))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn derivatives_match_finite_differences() {
        let s = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        for &v in &[-1.35f64, -1.31, -1.3, -1.28, 0.0, 4.2, 4.3, 4.38] {
            let (f, d1, d2) = s.with_derivatives(v, dips);
            let h = 1e-5;
            let fp = s.delta_f(v + h, dips);
            let fm = s.delta_f(v - h, dips);
            assert!((f - s.delta_f(v, dips)).abs() < 1e-12);
            assert!(
                ((fp - fm) / (2.0 * h) - d1).abs() < 1e-4 * (1.0 + d1.abs()),
                "d1 at {v}"
            );
            assert!(
                ((fp - 2.0 * f + fm) / (h * h) - d2).abs() < 1e-2 * (1.0 + d2.abs()),
                "d2 at {v}"
            );
        }
    }

    #[test]
    fn negative_minimum_is_pulled_left_by_the_background() {
        // Background slope at V⁻: 2·c1·V⁻ + c2 = 3.94 Hz/V; for a Gaussian
        // dip the shift is ≈ −slope·w²/(2|d|) = −0.87 mV.
        let s = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        let vmin = s.dip_minimum(Dip::Negative, dips).unwrap();
        let slope = 2.0 * -1.3 * -1.3 + 0.56;
        let approx = -slope * 0.022f64.powi(2) / (2.0 * 1.1);
        assert!(
            ((vmin + 1.3) - approx).abs() < 0.02e-3,
            "shift {}",
            vmin + 1.3
        );
        let (_, d1, d2) = s.with_derivatives(vmin, dips);
        assert!(d1.abs() < 1e-9 && d2 > 0.0);
        // Brute-force check that it is the minimum within ±w.
        let mut best = (f64::MAX, 0.0);
        for i in -2000..=2000 {
            let v = -1.3 + 0.022 * i as f64 / 2000.0;
            let f = s.delta_f(v, dips);
            if f < best.0 {
                best = (f, v);
            }
        }
        assert!((best.1 - vmin).abs() < 0.022 / 2000.0 * 1.01);
    }

    #[test]
    fn inner_crossing_is_on_the_inner_side() {
        let s = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        for dip in [Dip::Negative, Dip::Positive] {
            let vmin = s.dip_minimum(dip, dips).unwrap();
            let w = s.params().width(dip) as f64;
            let v_ref = vmin + dip.inner_sign() * 0.5 * w;
            let target = s.delta_f(v_ref, dips);
            let v = s.inner_crossing(dip, dips, target).unwrap();
            assert!((v - v_ref).abs() < 1e-9, "{dip:?}: {v} vs {v_ref}");
        }
        assert!(s.inner_crossing(Dip::Negative, dips, 100.0).is_none());
    }
}
