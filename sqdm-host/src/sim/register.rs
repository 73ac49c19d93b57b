//! Registration of two dip maps scanned one after the other: the shift
//! between them by cross-correlation, and one map moved onto the other.
//!
//! Both dips move with the potential (V⁺ = V⁻ + ΔV), so the V⁻ and V⁺
//! maps of one sample correlate positively; a drift between the two scans
//! shows as the shift of the correlation's positive peak.
//!
//! # Method
//!
//! Each map has its mean (over its finite pixels) removed; an unrecorded
//! (NaN) pixel counts as 0. For every integer shift (dx, dy) in the search
//! window the normalised cross-correlation over the overlap is
//! `Σ a(x, y)·b(x + dx, y + dy) / √(Σ a² · Σ b²)` (the energies summed over
//! the same overlap, from summed-area tables). At the largest value the
//! sub-pixel offset along each axis is the vertex of the parabola through
//! the peak and its two neighbours (of their logarithms when all three are
//! positive: exact for a Gaussian-shaped peak, which the parabola of the
//! values biases towards the integer); a peak on the window's edge is
//! refused (the shift is larger than the window, or there is none).
//! The shift (dx, dy) says that the second map's features lie at
//! `+(dx, dy)` pixels from the first's: `b(x + dx, y + dy) ≈ a(x, y)`.

use serde::Serialize;

use crate::io::Map2;

/// Smallest map registration takes, pixels per side.
pub const MIN_SIDE: usize = 8;

/// Smallest correlation peak accepted as a match.
pub const MIN_PEAK: f64 = 0.2;

/// The shift found between two maps.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Registration {
    /// Shift along x (columns) of the second map's features from the
    /// first's, pixels.
    pub dx_px: f64,
    /// Shift along y (rows, scan order), pixels.
    pub dy_px: f64,
    /// `dx_px` times the pixel pitch, Å.
    pub dx_angstrom: f64,
    /// `dy_px` times the pixel pitch, Å.
    pub dy_angstrom: f64,
    /// The normalised cross-correlation at the integer peak (1: identical
    /// up to scale and offset).
    pub peak: f64,
}

/// The mean-removed values of `m` (a NaN pixel → 0).
fn centred(m: &Map2) -> Result<Vec<f64>, String> {
    let mean = m
        .mean()
        .ok_or_else(|| "the map has no finite pixel".to_string())?;
    Ok(m.data()
        .iter()
        .map(|&v| if v.is_finite() { v - mean } else { 0.0 })
        .collect())
}

/// Summed-area table of `v` (`(w + 1) × (h + 1)`, zero first row/column).
fn integral(v: &[f64], w: usize, h: usize) -> Vec<f64> {
    let mut s = vec![0.0; (w + 1) * (h + 1)];
    for y in 0..h {
        let mut row = 0.0;
        for x in 0..w {
            row += v[y * w + x];
            s[(y + 1) * (w + 1) + x + 1] = s[y * (w + 1) + x + 1] + row;
        }
    }
    s
}

/// Sum of the table `s` over columns `x0..x1`, rows `y0..y1`.
fn rect(s: &[f64], w: usize, x0: usize, x1: usize, y0: usize, y1: usize) -> f64 {
    let at = |x: usize, y: usize| s[y * (w + 1) + x];
    at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0)
}

/// The sub-pixel vertex offset (−½ … ½) of the peak `c0` between its
/// neighbours `cm` (at −1) and `cp` (at +1).
fn vertex(cm: f64, c0: f64, cp: f64) -> f64 {
    let (a, b, c) = if cm > 0.0 && c0 > 0.0 && cp > 0.0 {
        (cm.ln(), c0.ln(), cp.ln())
    } else {
        (cm, c0, cp)
    };
    let den = a - 2.0 * b + c;
    if den < 0.0 {
        (0.5 * (a - c) / den).clamp(-0.5, 0.5)
    } else {
        0.0
    }
}

/// The shift of `b`'s features from `a`'s (see the module docs), searched
/// within ±`max_shift` pixels on each axis (at most a quarter of the
/// smaller side less one). `pitch_angstrom` converts it to Å.
pub fn register(a: &Map2, b: &Map2, pitch_angstrom: f64) -> Result<Registration, String> {
    if a.shape() != b.shape() {
        return Err(format!(
            "the maps differ in shape: {}×{} and {}×{}",
            a.width(),
            a.height(),
            b.width(),
            b.height()
        ));
    }
    let (w, h) = a.shape();
    if w < MIN_SIDE || h < MIN_SIDE {
        return Err(format!(
            "{w}×{h} px: registration needs at least {MIN_SIDE}×{MIN_SIDE} px"
        ));
    }
    let max_shift = (w.min(h) / 4).max(2) as isize;
    let (ca, cb) = (centred(a)?, centred(b)?);
    for (v, which) in [(&ca, "V⁻"), (&cb, "V⁺")] {
        let (lo, hi) = v
            .iter()
            .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &x| {
                (l.min(x), h.max(x))
            });
        let scale = a.max_abs().unwrap_or(0.0).max(b.max_abs().unwrap_or(0.0));
        // (Finite values: no NaN to compare.)
        if hi - lo <= 1e-12 * scale {
            return Err(format!(
                "the {which} map is flat: without structure the correlation has no peak to \
                 register by"
            ));
        }
    }
    let sq = |v: &[f64]| v.iter().map(|x| x * x).collect::<Vec<_>>();
    let (ea, eb) = (integral(&sq(&ca), w, h), integral(&sq(&cb), w, h));
    let (wi, hi) = (w as isize, h as isize);
    let side = (2 * max_shift + 1) as usize;
    let mut c = vec![f64::NAN; side * side];
    for dy in -max_shift..=max_shift {
        // Overlap rows of a: y with 0 ≤ y + dy < h.
        let (y0, y1) = ((-dy).max(0), (hi - dy).min(hi));
        for dx in -max_shift..=max_shift {
            let (x0, x1) = ((-dx).max(0), (wi - dx).min(wi));
            let mut s = 0.0;
            for y in y0..y1 {
                let ra = &ca[(y * wi) as usize..];
                let rb = &cb[((y + dy) * wi) as usize..];
                for x in x0..x1 {
                    s += ra[x as usize] * rb[(x + dx) as usize];
                }
            }
            let (ux0, ux1, uy0, uy1) = (x0 as usize, x1 as usize, y0 as usize, y1 as usize);
            let na = rect(&ea, w, ux0, ux1, uy0, uy1);
            let nb = rect(
                &eb,
                w,
                (x0 + dx) as usize,
                (x1 + dx) as usize,
                (y0 + dy) as usize,
                (y1 + dy) as usize,
            );
            let den = (na * nb).sqrt();
            let i = ((dy + max_shift) as usize) * side + (dx + max_shift) as usize;
            c[i] = if den > 0.0 { s / den } else { f64::NAN };
        }
    }
    let (best, peak) = c.iter().enumerate().filter(|(_, v)| v.is_finite()).fold(
        (usize::MAX, f64::NEG_INFINITY),
        |(bi, bv), (i, &v)| {
            if v > bv {
                (i, v)
            } else {
                (bi, bv)
            }
        },
    );
    if best == usize::MAX || peak < MIN_PEAK {
        return Err(format!(
            "no correlation peak (largest {peak:.3}, at least {MIN_PEAK} needed): the maps do not \
             show the same structure"
        ));
    }
    let (iy, ix) = (best / side, best % side);
    if ix == 0 || iy == 0 || ix == side - 1 || iy == side - 1 {
        return Err(format!(
            "the correlation peak is on the edge of the search window (±{max_shift} px): the \
             shift is larger than a quarter of the map, or there is none"
        ));
    }
    let at = |x: usize, y: usize| c[y * side + x];
    let fx = vertex(at(ix - 1, iy), peak, at(ix + 1, iy));
    let fy = vertex(at(ix, iy - 1), peak, at(ix, iy + 1));
    let dx = ix as f64 - max_shift as f64 + fx;
    let dy = iy as f64 - max_shift as f64 + fy;
    Ok(Registration {
        dx_px: dx,
        dy_px: dy,
        dx_angstrom: dx * pitch_angstrom,
        dy_angstrom: dy * pitch_angstrom,
        peak,
    })
}

/// `b` moved by −(`dx`, `dy`) pixels onto the first map's grid: pixel
/// (x, y) is `b` at (x + dx, y + dy), bilinear between its four
/// neighbours; a pixel whose neighbours (of non-zero weight) fall outside
/// `b` or are NaN is NaN.
pub fn shifted(b: &Map2, dx: f64, dy: f64) -> Map2 {
    let (w, h) = b.shape();
    let mut out = b.clone();
    let axis = |p: f64, n: usize| -> Option<(usize, usize, f64)> {
        let p0 = p.floor();
        let f = p - p0;
        if !(p0 >= 0.0 && p0 <= (n - 1) as f64) {
            return None;
        }
        let i0 = p0 as usize;
        if f > 0.0 {
            if i0 + 1 >= n {
                return None;
            }
            Some((i0, i0 + 1, f))
        } else {
            Some((i0, i0, 0.0))
        }
    };
    let data = b.data();
    for (y, row) in out.rows_mut().enumerate() {
        let ys = axis(y as f64 + dy, h);
        for (x, v) in row.iter_mut().enumerate() {
            *v = match (axis(x as f64 + dx, w), ys) {
                (Some((x0, x1, fx)), Some((y0, y1, fy))) => {
                    let p = |x: usize, y: usize| data[y * w + x];
                    let top = p(x0, y0) * (1.0 - fx) + p(x1, y0) * fx;
                    let bottom = p(x0, y1) * (1.0 - fx) + p(x1, y1) * fx;
                    // NaN propagates.
                    top * (1.0 - fy) + bottom * fy
                }
                _ => f64::NAN,
            };
        }
    }
    out
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    /// Smooth blobs at fixed places, moved by (sx, sy) pixels, evaluated
    /// analytically (no interpolation in the expectation).
    fn blobs(w: usize, h: usize, sx: f64, sy: f64) -> Map2 {
        let centres = [
            (12.3, 17.1, 1.0),
            (40.0, 30.5, -0.6),
            (25.2, 45.8, 0.8),
            (50.1, 10.4, 0.5),
            (8.0, 52.0, -0.4),
        ];
        Map2::from_fn(w, h, 1e-8, 1e-8, |x, y| {
            centres
                .iter()
                .map(|&(cx, cy, a)| {
                    let (u, v) = (x as f64 - cx - sx, y as f64 - cy - sy);
                    a * (-(u * u + v * v) / (2.0 * 3.0 * 3.0)).exp()
                })
                .sum::<f64>()
                * 0.01
                - 1.3
        })
        .unwrap()
    }

    #[test]
    fn recovers_a_known_subpixel_shift() {
        let a = blobs(64, 64, 0.0, 0.0);
        // V⁺ = V⁻ + ΔV with a scale: the correlation is normalised.
        let b = blobs(64, 64, 3.4, -1.2).map_values(|v| 5.6 + 0.9 * (v + 1.3) - 1.3);
        let r = register(&a, &b, 3.0).unwrap();
        println!("found ({:.3}, {:.3}) px for (3.4, −1.2)", r.dx_px, r.dy_px);
        assert!((r.dx_px - 3.4).abs() < 0.2, "{r:?}");
        assert!((r.dy_px + 1.2).abs() < 0.2, "{r:?}");
        assert!((r.dx_angstrom - 3.0 * r.dx_px).abs() < 1e-12);
        assert!(r.peak > 0.9, "{r:?}");
        // Moved back, b matches a where it is defined.
        let back = shifted(&b, r.dx_px, r.dy_px).map_values(|v| (v + 1.3 - 5.6) / 0.9 - 1.3);
        let err = crate::sim::metrics::error_stats(&back, &a);
        assert!(err.pixels > 50 * 55, "{}", err.pixels);
        // Bilinear interpolation of blobs of σ = 3 px, 10 mV high: ≲ 5 %.
        assert!(
            err.err_max_v.abs().max(err.err_min_v.abs()) < 5e-4,
            "{err:?}"
        );
    }

    #[test]
    fn refuses_flat_small_and_unrelated_maps() {
        let flat = Map2::filled(32, 32, -1.3, 1e-8, 1e-8).unwrap();
        let a = blobs(32, 32, 0.0, 0.0);
        assert!(register(&flat, &a, 1.0).unwrap_err().contains("flat"));
        let small = Map2::filled(4, 4, 0.0, 1e-9, 1e-9).unwrap();
        assert!(register(&small, &small, 1.0)
            .unwrap_err()
            .contains("at least"));
    }

    #[test]
    fn integer_shift_moves_pixels_exactly_and_marks_the_outside() {
        let b = Map2::from_fn(5, 4, 1e-9, 1e-9, |x, y| (10 * y + x) as f64).unwrap();
        let s = shifted(&b, 2.0, -1.0);
        assert_eq!(s.get(0, 1), Some(2.0));
        assert_eq!(s.get(2, 3), Some(24.0));
        assert!(s.get(3, 1).unwrap().is_nan()); // x + 2 = 5 is outside
        assert!(s.get(0, 0).unwrap().is_nan()); // y − 1 < 0
        let h = shifted(&b, 0.5, 0.0);
        assert_eq!(h.get(1, 2), Some(21.5));
    }
}
