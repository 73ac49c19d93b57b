//! Image-quality figures: MSE, PSNR (Tab. IV), error extremes.
//!
//! PSNR = 10·log10(1 V² / MSE), as the paper's Tab. IV relates an MSE of
//! 0.427 mV² to 63.7 dB.

use crate::io::Map2;
use serde::Serialize;

/// Error statistics of an image against a reference.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct ErrorStats {
    /// Mean square error, V².
    pub mse_v2: f64,
    /// Mean square error, mV².
    pub mse_mv2: f64,
    /// 10·log10(1 V² / MSE), dB.
    pub psnr_db: f64,
    /// Smallest error (image − reference), V.
    pub err_min_v: f64,
    /// Largest error, V.
    pub err_max_v: f64,
    /// Mean error, V (a systematic offset shows here).
    pub err_mean_v: f64,
    /// Pixels compared (finite in both).
    pub pixels: usize,
}

/// PSNR in dB for an MSE in V².
pub fn psnr_db(mse_v2: f64) -> f64 {
    10.0 * (1.0 / mse_v2).log10()
}

/// Statistics of `image − reference` over the pixels finite in both.
pub fn error_stats(image: &Map2, reference: &Map2) -> ErrorStats {
    let mut n = 0usize;
    let (mut s1, mut s2) = (0.0f64, 0.0f64);
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for (&a, &b) in image.data().iter().zip(reference.data()) {
        let e = a - b;
        if e.is_finite() {
            n += 1;
            s1 += e;
            s2 += e * e;
            lo = lo.min(e);
            hi = hi.max(e);
        }
    }
    let mse = if n > 0 { s2 / n as f64 } else { f64::NAN };
    ErrorStats {
        mse_v2: mse,
        mse_mv2: mse * 1e6,
        psnr_db: psnr_db(mse),
        err_min_v: lo,
        err_max_v: hi,
        err_mean_v: if n > 0 { s1 / n as f64 } else { f64::NAN },
        pixels: n,
    }
}

/// The error image `image − reference`.
pub fn error_map(image: &Map2, reference: &Map2) -> Map2 {
    image
        .zip_with(reference, |a, b| a - b)
        .unwrap_or_else(|_| image.map_values(|_| f64::NAN))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tab_iv_relation() {
        // 0.427 mV² ↔ 63.7 dB and 0.346 mV² ↔ 64.6 dB.
        assert!((psnr_db(0.427e-6) - 63.7).abs() < 0.05);
        assert!((psnr_db(0.346e-6) - 64.6).abs() < 0.05);
    }

    #[test]
    fn stats_of_a_known_error() {
        let r = Map2::filled(4, 4, 1.0, 1e-9, 1e-9).unwrap();
        let img = Map2::from_fn(4, 4, 1e-9, 1e-9, |x, _| {
            1.0 + if x == 0 { 2e-3 } else { -1e-3 }
        })
        .unwrap();
        let s = error_stats(&img, &r);
        // 4 pixels at +2 mV, 12 at −1 mV: MSE = (4·4 + 12·1)/16 mV² = 1.75 mV².
        assert!((s.mse_mv2 - 1.75).abs() < 1e-9);
        assert!((s.err_max_v - 2e-3).abs() < 1e-12 && (s.err_min_v + 1e-3).abs() < 1e-12);
        assert_eq!(s.pixels, 16);
    }
}
