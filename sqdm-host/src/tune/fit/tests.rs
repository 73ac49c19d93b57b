//! Unit tests of the fit.
#![allow(clippy::unwrap_used)]

use super::*;

#[test]
fn gradient_matches_finite_differences() {
    let m = SpectrumCurve::from_params(&SpectrumParams::paper(), SpectrumParams::paper_positions());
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
    let m = SpectrumCurve::from_params(s.params(), dips);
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
    let m = SpectrumCurve::from_params(&SpectrumParams::paper(), SpectrumParams::paper_positions());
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
