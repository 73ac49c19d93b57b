//! [`Map2`]: a 2-D scalar map (one value per pixel) with its physical size.
//!
//! Layout: `data` is row-major. A *row* is one scan line, rows are stored in
//! scan order (row 0 is the first line scanned); a *column* is an x pixel.
//! The value of pixel `(x, y)` is `data[y * width + x]`.
//!
//! Values may be NaN (e.g. a pixel where tracking was lost). The statistics
//! ([`Map2::min`], [`Map2::max`], [`Map2::mean`]) ignore non-finite values.

use thiserror::Error;

/// Errors building or combining [`Map2`] values.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum MapError {
    /// `width` or `height` is zero.
    #[error("map must be at least 1×1 pixels, got {width}×{height}")]
    EmptyShape {
        /// Requested width in pixels.
        width: usize,
        /// Requested height in pixels.
        height: usize,
    },
    /// `width * height` does not fit in `usize`.
    #[error("map shape {width}×{height} is too large")]
    ShapeOverflow {
        /// Requested width in pixels.
        width: usize,
        /// Requested height in pixels.
        height: usize,
    },
    /// The data vector does not have `width * height` elements.
    #[error("map shape {width}×{height} needs {expected} values, got {got}")]
    ShapeMismatch {
        /// Requested width in pixels.
        width: usize,
        /// Requested height in pixels.
        height: usize,
        /// `width * height`.
        expected: usize,
        /// Length of the data that was supplied.
        got: usize,
    },
    /// The physical size is not finite and strictly positive.
    #[error("physical map size must be finite and > 0, got {x_real_m} m × {y_real_m} m")]
    BadRealSize {
        /// Requested physical width in metres.
        x_real_m: f64,
        /// Requested physical height in metres.
        y_real_m: f64,
    },
    /// Two maps that must have the same pixel shape do not.
    #[error("maps differ in shape: {a_width}×{a_height} vs {b_width}×{b_height}")]
    Incompatible {
        /// Width of the first map.
        a_width: usize,
        /// Height of the first map.
        a_height: usize,
        /// Width of the second map.
        b_width: usize,
        /// Height of the second map.
        b_height: usize,
    },
}

/// A 2-D map of `f64` values (row-major, rows = scan lines in scan order)
/// covering `x_real_m × y_real_m` metres.
///
/// Invariants (checked by every constructor): `width >= 1`, `height >= 1`,
/// `data.len() == width * height`, and both physical sizes finite and `> 0`.
#[derive(Debug, Clone, PartialEq)]
pub struct Map2 {
    width: usize,
    height: usize,
    data: Vec<f64>,
    x_real_m: f64,
    y_real_m: f64,
}

fn check_real(x_real_m: f64, y_real_m: f64) -> Result<(), MapError> {
    let ok = |v: f64| v.is_finite() && v > 0.0;
    if ok(x_real_m) && ok(y_real_m) {
        Ok(())
    } else {
        Err(MapError::BadRealSize { x_real_m, y_real_m })
    }
}

fn checked_len(width: usize, height: usize) -> Result<usize, MapError> {
    if width == 0 || height == 0 {
        return Err(MapError::EmptyShape { width, height });
    }
    width
        .checked_mul(height)
        .ok_or(MapError::ShapeOverflow { width, height })
}

impl Map2 {
    /// Builds a map from row-major `data` (`data[y * width + x]`).
    ///
    /// Fails if the shape is empty, `data.len() != width * height`, or the
    /// physical size is not finite and positive.
    pub fn new(
        width: usize,
        height: usize,
        data: Vec<f64>,
        x_real_m: f64,
        y_real_m: f64,
    ) -> Result<Self, MapError> {
        let expected = checked_len(width, height)?;
        if data.len() != expected {
            return Err(MapError::ShapeMismatch {
                width,
                height,
                expected,
                got: data.len(),
            });
        }
        check_real(x_real_m, y_real_m)?;
        Ok(Self {
            width,
            height,
            data,
            x_real_m,
            y_real_m,
        })
    }

    /// Builds a map by calling `f(x, y)` for every pixel, row by row
    /// (`y` = scan line index, `x` = pixel within the line).
    pub fn from_fn(
        width: usize,
        height: usize,
        x_real_m: f64,
        y_real_m: f64,
        mut f: impl FnMut(usize, usize) -> f64,
    ) -> Result<Self, MapError> {
        let len = checked_len(width, height)?;
        check_real(x_real_m, y_real_m)?;
        let mut data = Vec::with_capacity(len);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Ok(Self {
            width,
            height,
            data,
            x_real_m,
            y_real_m,
        })
    }

    /// Builds a map with every pixel set to `value`.
    pub fn filled(
        width: usize,
        height: usize,
        value: f64,
        x_real_m: f64,
        y_real_m: f64,
    ) -> Result<Self, MapError> {
        Self::from_fn(width, height, x_real_m, y_real_m, |_, _| value)
    }

    /// Builds a map from rows (each inner vector is one scan line).
    ///
    /// Fails on zero rows, an empty first row or ragged rows
    /// ([`MapError::ShapeMismatch`]).
    pub fn from_rows(rows: &[Vec<f64>], x_real_m: f64, y_real_m: f64) -> Result<Self, MapError> {
        let height = rows.len();
        let width = rows.first().map_or(0, Vec::len);
        let len = checked_len(width, height)?;
        let mut data = Vec::with_capacity(len);
        for row in rows {
            if row.len() != width {
                return Err(MapError::ShapeMismatch {
                    width,
                    height,
                    expected: len,
                    got: rows.iter().map(Vec::len).sum(),
                });
            }
            data.extend_from_slice(row);
        }
        Self::new(width, height, data, x_real_m, y_real_m)
    }

    /// Number of x pixels per scan line.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Number of scan lines.
    pub fn height(&self) -> usize {
        self.height
    }

    /// `(width, height)` in pixels.
    pub fn shape(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// Physical extent along x (along a scan line), metres.
    pub fn x_real_m(&self) -> f64 {
        self.x_real_m
    }

    /// Physical extent along y (across scan lines), metres.
    pub fn y_real_m(&self) -> f64 {
        self.y_real_m
    }

    /// Physical size of one pixel `(dx, dy)`, metres.
    pub fn pixel_size_m(&self) -> (f64, f64) {
        (
            self.x_real_m / self.width as f64,
            self.y_real_m / self.height as f64,
        )
    }

    /// Returns a copy with a different physical size (same pixels).
    pub fn with_real_size(mut self, x_real_m: f64, y_real_m: f64) -> Result<Self, MapError> {
        check_real(x_real_m, y_real_m)?;
        self.x_real_m = x_real_m;
        self.y_real_m = y_real_m;
        Ok(self)
    }

    /// All values, row-major.
    pub fn data(&self) -> &[f64] {
        &self.data
    }

    /// All values, row-major, mutable (the length cannot change).
    pub fn data_mut(&mut self) -> &mut [f64] {
        &mut self.data
    }

    /// Consumes the map and returns its row-major values.
    pub fn into_data(self) -> Vec<f64> {
        self.data
    }

    fn index(&self, x: usize, y: usize) -> Option<usize> {
        (x < self.width && y < self.height).then(|| y * self.width + x)
    }

    /// Value at pixel `(x, y)`, or `None` if out of bounds.
    pub fn get(&self, x: usize, y: usize) -> Option<f64> {
        self.index(x, y).map(|i| self.data[i])
    }

    /// Mutable reference to pixel `(x, y)`, or `None` if out of bounds.
    pub fn get_mut(&mut self, x: usize, y: usize) -> Option<&mut f64> {
        self.index(x, y).map(move |i| &mut self.data[i])
    }

    /// Sets pixel `(x, y)`; returns `false` (and changes nothing) if out of bounds.
    pub fn set(&mut self, x: usize, y: usize, value: f64) -> bool {
        match self.get_mut(x, y) {
            Some(p) => {
                *p = value;
                true
            }
            None => false,
        }
    }

    /// Scan line `y`, or `None` if out of bounds.
    pub fn row(&self, y: usize) -> Option<&[f64]> {
        let start = self.index(0, y)?;
        self.data.get(start..start + self.width)
    }

    /// Scan line `y`, mutable, or `None` if out of bounds.
    pub fn row_mut(&mut self, y: usize) -> Option<&mut [f64]> {
        let start = self.index(0, y)?;
        let w = self.width;
        self.data.get_mut(start..start + w)
    }

    /// Iterates over the scan lines in scan order.
    pub fn rows(&self) -> std::slice::ChunksExact<'_, f64> {
        self.data.chunks_exact(self.width)
    }

    /// Iterates mutably over the scan lines in scan order.
    pub fn rows_mut(&mut self) -> std::slice::ChunksExactMut<'_, f64> {
        self.data.chunks_exact_mut(self.width)
    }

    /// Iterates over the finite values only.
    pub fn finite_values(&self) -> impl Iterator<Item = f64> + '_ {
        self.data.iter().copied().filter(|v| v.is_finite())
    }

    /// Number of non-finite (NaN or ±∞) values.
    pub fn non_finite_count(&self) -> usize {
        self.data.iter().filter(|v| !v.is_finite()).count()
    }

    /// Smallest finite value, or `None` if no value is finite.
    pub fn min(&self) -> Option<f64> {
        self.finite_values().reduce(f64::min)
    }

    /// Largest finite value, or `None` if no value is finite.
    pub fn max(&self) -> Option<f64> {
        self.finite_values().reduce(f64::max)
    }

    /// `(min, max)` of the finite values, or `None` if no value is finite.
    pub fn finite_range(&self) -> Option<(f64, f64)> {
        self.finite_values().fold(None, |acc, v| match acc {
            None => Some((v, v)),
            Some((lo, hi)) => Some((lo.min(v), hi.max(v))),
        })
    }

    /// Mean of the finite values, or `None` if no value is finite.
    ///
    /// Uses Kahan–Neumaier summation so that large maps keep full precision.
    pub fn mean(&self) -> Option<f64> {
        let mut sum = 0.0_f64;
        let mut comp = 0.0_f64;
        let mut n = 0_usize;
        for v in self.finite_values() {
            let t = sum + v;
            if sum.abs() >= v.abs() {
                comp += (sum - t) + v;
            } else {
                comp += (v - t) + sum;
            }
            sum = t;
            n += 1;
        }
        (n > 0).then(|| (sum + comp) / n as f64)
    }

    /// Largest finite `|value|`, or `None` if no value is finite.
    pub fn max_abs(&self) -> Option<f64> {
        self.finite_values().map(f64::abs).reduce(f64::max)
    }

    /// Returns a new map with `f` applied to every value.
    pub fn map_values(&self, f: impl FnMut(f64) -> f64) -> Self {
        Self {
            data: self.data.iter().copied().map(f).collect(),
            ..self.clone()
        }
    }

    /// Combines two maps of the same pixel shape pixel by pixel
    /// (e.g. `a.zip_with(&b, |a, b| a - b)` for an error image).
    /// The result keeps `self`'s physical size.
    pub fn zip_with(
        &self,
        other: &Self,
        mut f: impl FnMut(f64, f64) -> f64,
    ) -> Result<Self, MapError> {
        if self.shape() != other.shape() {
            return Err(MapError::Incompatible {
                a_width: self.width,
                a_height: self.height,
                b_width: other.width,
                b_height: other.height,
            });
        }
        Ok(Self {
            data: self
                .data
                .iter()
                .zip(&other.data)
                .map(|(&a, &b)| f(a, b))
                .collect(),
            ..self.clone()
        })
    }

    /// Returns the transposed map (x and y swapped, physical sizes swapped).
    pub fn transposed(&self) -> Self {
        let (w, h) = (self.width, self.height);
        let mut data = Vec::with_capacity(self.data.len());
        for x in 0..w {
            for y in 0..h {
                data.push(self.data[y * w + x]);
            }
        }
        Self {
            width: h,
            height: w,
            data,
            x_real_m: self.y_real_m,
            y_real_m: self.x_real_m,
        }
    }
}

#[cfg(test)]
#[allow(clippy::unwrap_used, clippy::expect_used)]
mod tests {
    use super::*;

    const L: f64 = 600e-10;

    #[test]
    fn new_checks_shape() {
        assert!(Map2::new(2, 3, vec![0.0; 6], L, L).is_ok());
        assert_eq!(
            Map2::new(2, 3, vec![0.0; 5], L, L),
            Err(MapError::ShapeMismatch {
                width: 2,
                height: 3,
                expected: 6,
                got: 5
            })
        );
        assert!(matches!(
            Map2::new(0, 3, vec![], L, L),
            Err(MapError::EmptyShape { .. })
        ));
        assert!(matches!(
            Map2::new(usize::MAX, 3, vec![], L, L),
            Err(MapError::ShapeOverflow { .. })
        ));
        for bad in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                Map2::new(1, 1, vec![0.0], bad, L),
                Err(MapError::BadRealSize { .. })
            ));
        }
    }

    #[test]
    fn from_fn_is_row_major() {
        let m = Map2::from_fn(3, 2, L, L, |x, y| (10 * y + x) as f64).unwrap();
        assert_eq!(m.data(), &[0.0, 1.0, 2.0, 10.0, 11.0, 12.0]);
        assert_eq!(m.get(2, 1), Some(12.0));
        assert_eq!(m.get(3, 0), None);
        assert_eq!(m.get(0, 2), None);
        assert_eq!(m.row(1), Some(&[10.0, 11.0, 12.0][..]));
        assert_eq!(m.row(2), None);
        let rows: Vec<_> = m.rows().collect();
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0], &[0.0, 1.0, 2.0]);
        let t = m.transposed();
        assert_eq!(t.shape(), (2, 3));
        assert_eq!(t.get(1, 2), Some(12.0));
    }

    #[test]
    fn stats_ignore_nan() {
        let m = Map2::new(2, 2, vec![1.0, f64::NAN, -3.0, 6.0], L, L).unwrap();
        assert_eq!(m.min(), Some(-3.0));
        assert_eq!(m.max(), Some(6.0));
        assert_eq!(m.mean(), Some(4.0 / 3.0));
        assert_eq!(m.max_abs(), Some(6.0));
        assert_eq!(m.non_finite_count(), 1);
        let all_nan = Map2::filled(2, 2, f64::NAN, L, L).unwrap();
        assert_eq!(all_nan.min(), None);
        assert_eq!(all_nan.mean(), None);
        assert_eq!(all_nan.finite_range(), None);
    }

    #[test]
    fn from_rows_and_zip() {
        let a = Map2::from_rows(&[vec![1.0, 2.0], vec![3.0, 4.0]], L, L).unwrap();
        let b = Map2::filled(2, 2, 1.0, L, L).unwrap();
        let d = a.zip_with(&b, |a, b| a - b).unwrap();
        assert_eq!(d.data(), &[0.0, 1.0, 2.0, 3.0]);
        assert!(Map2::from_rows(&[vec![1.0, 2.0], vec![3.0]], L, L).is_err());
        assert!(Map2::from_rows(&[], L, L).is_err());
        let c = Map2::filled(1, 2, 0.0, L, L).unwrap();
        assert!(matches!(
            a.zip_with(&c, |a, _| a),
            Err(MapError::Incompatible { .. })
        ));
    }

    #[test]
    fn set_and_mutate() {
        let mut m = Map2::filled(2, 2, 0.0, L, L).unwrap();
        assert!(m.set(1, 1, 5.0));
        assert!(!m.set(2, 1, 5.0));
        if let Some(r) = m.row_mut(0) {
            r[0] = 7.0;
        }
        assert_eq!(m.data(), &[7.0, 0.0, 0.0, 5.0]);
        assert_eq!(m.pixel_size_m(), (L / 2.0, L / 2.0));
    }
}
