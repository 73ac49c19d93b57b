//! The sample as the emulated microscope sees it: a grid of dip positions
//! V∓ per pixel ([`DipGrid`]), looked up under the tip by the scan's
//! position, nearest or interpolated along the line.

use std::sync::Arc;

use serde::Serialize;
use sqdm_core::DipPositions;
use sqdm_hal::emulation::{DipMap, ScanPoint};

use super::SimError;

/// How the dip positions vary between pixel centres.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Interpolation {
    /// Piecewise constant per pixel (the paper's simulation).
    #[default]
    Nearest,
    /// Linear in x between pixel centres along the line.
    Bilinear,
}

impl Interpolation {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 2] = ["nearest", "bilinear"];
}

impl std::str::FromStr for Interpolation {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "nearest" => Ok(Self::Nearest),
            "bilinear" => Ok(Self::Bilinear),
            _ => Err(format!("{s:?}: use nearest or bilinear")),
        }
    }
}

/// A dip map on a pixel grid (row-major, rows = lines in scan order).
#[derive(Clone, Debug)]
pub struct DipGrid {
    width: u16,
    height: u16,
    pitch: f32,
    interpolation: Interpolation,
    dips: Arc<Vec<DipPositions>>,
}

impl DipGrid {
    /// A grid of `width × height` dip positions (row-major) with pixel pitch
    /// `pitch` Å, nearest-pixel lookup.
    pub fn new(
        width: u16,
        height: u16,
        pitch: f32,
        dips: Vec<DipPositions>,
    ) -> Result<Self, SimError> {
        let n = usize::from(width) * usize::from(height);
        if width == 0 || height == 0 || dips.len() != n {
            return Err(SimError::Invalid(format!(
                "dip grid {width}×{height} needs {n} values, has {}",
                dips.len()
            )));
        }
        if !(pitch.is_finite() && pitch > 0.0) {
            return Err(SimError::Invalid(format!(
                "pixel pitch {pitch} Å: must be positive"
            )));
        }
        Ok(Self {
            width,
            height,
            pitch,
            interpolation: Interpolation::Nearest,
            dips: Arc::new(dips),
        })
    }

    /// The grid with every pixel from row `from_row` on shifted by `by`
    /// (a jump of the dips, e.g. a tip change: the fault `sqdm emulate
    /// --fault dip-jump` injects).
    pub fn with_jump(&self, from_row: u16, by: DipPositions) -> Self {
        let mut dips: Vec<DipPositions> = self.dips.as_ref().clone();
        let start = usize::from(from_row) * usize::from(self.width);
        for d in dips.iter_mut().skip(start) {
            d.v_neg += by.v_neg;
            d.v_pos += by.v_pos;
        }
        Self {
            dips: Arc::new(dips),
            ..self.clone()
        }
    }

    /// The grid with its interpolation set.
    pub fn with_interpolation(mut self, interpolation: Interpolation) -> Self {
        self.interpolation = interpolation;
        self
    }

    /// Width, pixels.
    pub fn width(&self) -> u16 {
        self.width
    }

    /// Height, lines.
    pub fn height(&self) -> u16 {
        self.height
    }

    /// The dips of pixel (`px`, `py`) (clamped to the grid).
    pub fn pixel(&self, px: u16, py: u16) -> DipPositions {
        let (x, y) = (
            usize::from(px.min(self.width - 1)),
            usize::from(py.min(self.height - 1)),
        );
        self.dips
            .get(y * usize::from(self.width) + x)
            .copied()
            .unwrap_or(sqdm_core::SpectrumParams::paper_positions())
    }

    /// Every pixel's dips, row-major.
    pub fn dips(&self) -> &[DipPositions] {
        &self.dips
    }
}

impl DipMap for DipGrid {
    #[inline]
    fn dips_at(&self, point: &ScanPoint) -> DipPositions {
        match self.interpolation {
            Interpolation::Nearest => self.pixel(point.px, point.py),
            Interpolation::Bilinear => {
                // Linear between the pixel centres around x, constant beyond
                // the first and last centre.
                let u = point.x / self.pitch - 0.5;
                let last = self.width - 1;
                let c0 = (u.floor().max(0.0) as u16).min(last);
                let c1 = (c0 + 1).min(last);
                let f = (u - f32::from(c0)).clamp(0.0, 1.0);
                let (a, b) = (self.pixel(c0, point.py), self.pixel(c1, point.py));
                DipPositions {
                    v_neg: a.v_neg + f * (b.v_neg - a.v_neg),
                    v_pos: a.v_pos + f * (b.v_pos - a.v_pos),
                }
            }
        }
    }

    fn pixel_only(&self) -> bool {
        // Bilinear lookups move with x inside a pixel.
        matches!(self.interpolation, Interpolation::Nearest)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqdm_core::Direction;

    fn at(x: f32, px: u16) -> ScanPoint {
        ScanPoint {
            x,
            y: 0.0,
            px,
            py: 0,
            pass: 0,
            direction: Direction::Forward,
            sample_in_pass: 0,
            finished: false,
        }
    }

    #[test]
    fn nearest_and_bilinear_lookup() {
        let d = |v| DipPositions {
            v_neg: v,
            v_pos: 4.3,
        };
        let g = DipGrid::new(3, 1, 10.0, vec![d(0.0), d(1.0), d(3.0)]).unwrap();
        assert_eq!(g.dips_at(&at(14.0, 1)).v_neg, 1.0);
        let b = g.with_interpolation(Interpolation::Bilinear);
        // Centres at 5, 15, 25 Å.
        assert_eq!(b.dips_at(&at(2.0, 0)).v_neg, 0.0);
        assert!((b.dips_at(&at(10.0, 1)).v_neg - 0.5).abs() < 1e-6);
        assert!((b.dips_at(&at(20.0, 1)).v_neg - 2.0).abs() < 1e-6);
        assert_eq!(b.dips_at(&at(29.0, 2)).v_neg, 3.0);
        assert!(DipGrid::new(2, 2, 1.0, vec![d(0.0)]).is_err());
    }
}
