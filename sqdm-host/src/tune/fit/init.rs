//! The initialisation: background, noise, dip candidates.

#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

use super::*;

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

pub(super) fn median(v: &mut [f64]) -> f64 {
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
pub(super) fn quadratic_fit(vb: &[f64], df: &[f64], mask: &[bool]) -> Option<[f64; 3]> {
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

pub(super) fn moving_average(r: &[f64], k: usize) -> Vec<f64> {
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
pub(super) fn shape_crossing(a: [f64; 3], level: f64) -> f64 {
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
pub(super) fn classify(guess: &DipGuess, bg: [f64; 3], hint: Option<Dip>) -> Dip {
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
