//! Pass images: the pixel means of a value over one scan pass, binned by
//! the measured x. The board's line recorder and the host's simulator both
//! build their dip maps with [`PassRecorder`], so a pass recorded on a
//! board and the same pass simulated are the same numbers.
//!
//! A pixel's value is the mean, in `f64`, of the `f32` values whose
//! measured x fell in it ([`pixel_of`]), rounded to `f32`; a pixel without
//! a sample is NaN.

use sqdm_core::Direction;

use crate::scan::{pixel_of, pixels_per_angstrom};

/// One completed pass: `pixels` pixel means (of up to `N`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PassImage<const N: usize> {
    /// Pass index (as counted by the loop's line detector).
    pub pass: u32,
    /// Scan direction of the pass.
    pub direction: Direction,
    /// Mean measured y of the pass, Å (NaN without one).
    pub y: f32,
    /// Pixels of the line.
    pub pixels: u16,
    /// Pixel means (NaN: no sample in the pixel); the first `pixels` count.
    pub values: [f32; N],
    /// Samples of the pass the loop did not measure: re-acquiring a lost
    /// dip (the tracker's recovery) or not stepping (held, stopped). A pass
    /// with any is marked affected in a recording.
    pub interrupted: u32,
}

impl<const N: usize> PassImage<N> {
    /// An image of no pass.
    pub const EMPTY: Self = Self {
        pass: 0,
        direction: Direction::Forward,
        y: f32::NAN,
        pixels: 0,
        values: [f32::NAN; N],
        interrupted: 0,
    };

    /// The pixel means of the line, `pixels` of them.
    pub fn line(&self) -> &[f32] {
        self.values.get(..usize::from(self.pixels)).unwrap_or(&[])
    }
}

/// Accumulates one pass at a time into pixel means.
#[derive(Clone, Copy, Debug)]
pub struct PassRecorder<const N: usize> {
    active: bool,
    pass: u32,
    direction: Direction,
    x_start: f32,
    pixels_per_angstrom: f32,
    pixels: u16,
    /// The pixel of the last recorded x, and its column bin `[lo, hi)`:
    /// while `(x − x_start) · pixels_per_angstrom` stays inside it,
    /// [`pixel_of`] gives that pixel again (a pixel spans many samples).
    column: u16,
    column_lo: f32,
    column_hi: f32,
    y_sum: f64,
    y_count: u32,
    sum: [f64; N],
    count: [u32; N],
    interrupted: u32,
}

impl<const N: usize> Default for PassRecorder<N> {
    fn default() -> Self {
        Self::IDLE
    }
}

impl<const N: usize> PassRecorder<N> {
    /// A recorder with no pass under way.
    pub const IDLE: Self = Self {
        active: false,
        pass: 0,
        direction: Direction::Forward,
        x_start: 0.0,
        pixels_per_angstrom: 1.0,
        pixels: 0,
        column: 0,
        column_lo: f32::INFINITY,
        column_hi: f32::NEG_INFINITY,
        y_sum: 0.0,
        y_count: 0,
        sum: [0.0; N],
        count: [0; N],
        interrupted: 0,
    };

    /// Whether a pass is being recorded.
    pub fn is_active(&self) -> bool {
        self.active
    }

    /// Starts recording pass `pass` in `direction` over `bins` pixels
    /// (at most `N`) between `x_start` and `x_end` Å. A pass still under
    /// way is dropped: call [`Self::finish`] first to keep it.
    pub fn begin(&mut self, pass: u32, direction: Direction, x_start: f32, x_end: f32, bins: u16) {
        let pixels = bins.min(u16::try_from(N).unwrap_or(u16::MAX));
        // Only the pixels of a pass are ever recorded into, so the sums
        // beyond the larger of the last and the new pass's pixels are
        // zero already: clearing up to there clears all (a pass of few
        // pixels in a large buffer does not clear the whole buffer).
        let used = usize::from(pixels.max(self.pixels)).min(N);
        self.active = pixels > 0;
        self.pass = pass;
        self.direction = direction;
        self.x_start = x_start;
        self.pixels_per_angstrom = pixels_per_angstrom(pixels, x_end - x_start);
        self.pixels = pixels;
        // An empty bin: the first sample computes its pixel.
        self.column = 0;
        self.column_lo = f32::INFINITY;
        self.column_hi = f32::NEG_INFINITY;
        self.y_sum = 0.0;
        self.y_count = 0;
        self.interrupted = 0;
        if let (Some(sum), Some(count)) = (self.sum.get_mut(..used), self.count.get_mut(..used)) {
            sum.fill(0.0);
            count.fill(0);
        }
    }

    /// Adds `value` at measured position (`x`, `y`) Å; non-finite x or
    /// values are not recorded.
    #[inline]
    pub fn record(&mut self, x: f32, y: f32, value: f32) {
        if !self.active {
            return;
        }
        // The pixel of x, as the scan generator computes it: `pixel_of`,
        // or the last pixel again while x stays inside its bin. The bins
        // are finite (`set_column`), so a coordinate inside one comes from
        // a finite x.
        let c = (x - self.x_start) * self.pixels_per_angstrom;
        if !(c >= self.column_lo && c < self.column_hi) {
            if !x.is_finite() {
                return;
            }
            self.set_column(x);
        }
        if !value.is_finite() {
            return;
        }
        let px = usize::from(self.column);
        if let (Some(s), Some(c)) = (self.sum.get_mut(px), self.count.get_mut(px)) {
            *s += f64::from(value);
            *c += 1;
        }
        if y.is_finite() {
            self.y_sum += f64::from(y);
            self.y_count += 1;
        }
    }

    /// Counts one sample of the pass the loop did not measure (see
    /// [`PassImage::interrupted`]).
    #[inline]
    pub fn interrupt(&mut self) {
        if self.active {
            self.interrupted = self.interrupted.saturating_add(1);
        }
    }

    /// The pixel of `x` by [`pixel_of`], and its bin: `[px, px + 1)`,
    /// reaching down to `f32::MIN` for the first pixel and up to `f32::MAX`
    /// for the last, where `pixel_of` clamps (finite bounds: a coordinate
    /// inside is finite; beyond them it is computed again).
    #[cold]
    fn set_column(&mut self, x: f32) {
        let px = pixel_of(x, self.x_start, self.pixels_per_angstrom, self.pixels);
        let last = self.pixels.saturating_sub(1);
        self.column = px;
        self.column_lo = if px == 0 { f32::MIN } else { f32::from(px) };
        self.column_hi = if px >= last {
            f32::MAX
        } else {
            f32::from(px) + 1.0
        };
    }

    /// Ends the pass under way into `image`; returns whether there was one.
    pub fn finish(&mut self, image: &mut PassImage<N>) -> bool {
        if !self.active {
            return false;
        }
        self.active = false;
        image.pass = self.pass;
        image.direction = self.direction;
        image.pixels = self.pixels;
        image.interrupted = self.interrupted;
        image.y = if self.y_count > 0 {
            (self.y_sum / f64::from(self.y_count)) as f32
        } else {
            f32::NAN
        };
        // Beyond the pass's pixels nothing was recorded (no count: NaN).
        let pixels = usize::from(self.pixels).min(N);
        let (line, beyond) = image
            .values
            .split_at_mut_checked(pixels)
            .unwrap_or((&mut [], &mut []));
        for ((v, s), c) in line.iter_mut().zip(&self.sum).zip(&self.count) {
            *v = if *c > 0 {
                (*s / f64::from(*c)) as f32
            } else {
                f32::NAN
            };
        }
        beyond.fill(f32::NAN);
        true
    }

    /// The pass under way (its index), if any.
    pub fn pass(&self) -> Option<u32> {
        self.active.then_some(self.pass)
    }
}

#[cfg(test)]
#[allow(clippy::float_cmp)]
mod tests {
    use super::*;

    #[test]
    fn pixel_means_of_the_measured_x() {
        let mut r = PassRecorder::<4>::IDLE;
        let mut img = PassImage::<4>::EMPTY;
        assert!(!r.finish(&mut img));
        r.begin(3, Direction::Backward, 0.0, 40.0, 4);
        for (x, v) in [
            (35.0, 1.0),
            (31.0, 2.0),
            (15.0, 4.0),
            (f32::NAN, 9.0),
            (5.0, f32::NAN),
        ] {
            r.record(x, 2.0, v);
        }
        assert!(r.finish(&mut img));
        assert_eq!(
            (img.pass, img.direction, img.pixels, img.y),
            (3, Direction::Backward, 4, 2.0)
        );
        assert!(img.values[0].is_nan());
        assert_eq!(img.values[1], 4.0);
        assert!(img.values[2].is_nan());
        assert_eq!(img.values[3], 1.5);
        assert!(!r.is_active());
    }
}
