//! Samples: Φ* maps and the dip-position maps V∓ that produce them.
//!
//! The built-in samples are synthetic but physical: every feature is a
//! vertical point dipole on a metal surface (a molecule or adatom with its
//! image), and Φ* is their potential seen from the quantum dot at height z:
//!
//! ```text
//! φ(ρ) = p · z / (ρ² + z²)^{3/2}
//! ```
//!
//! which integrates to `2π·p` over the plane, so a dense island of dipoles
//! (density 1/a²) shows a plateau of `2π·p/a²` with edges blurred over ~z.
//! The maps are then scaled to the total Φ* variation of the paper's Fig. 1
//! (≈ 190 mV). The dip maps follow from eq. (SQDM) inverted:
//!
//! ```text
//! V⁻ = V0⁻ · ΔV/ΔV0 − Φ*,   V⁺ = V⁻ + ΔV
//! ```
//!
//! with a dip separation ΔV that grows by 1 % over the island (the tip–
//! sample capacitance changes with the island's height), so the two maps
//! are not copies of each other.

use super::SimError;
use crate::io::{read_csv, read_gsf, read_npy, Map2, MapError};
use sqdm_core::noise::Pcg32;
use sqdm_core::PotentialReference;
use std::path::Path;

/// A sample ready to scan: the dip-position maps fed to the plant.
#[derive(Clone, Debug)]
pub struct Sample {
    /// Name for reports.
    pub name: String,
    /// V⁻ map (dip parameter of eq. negPeak), V.
    pub v_neg: Map2,
    /// V⁺ map, V.
    pub v_pos: Map2,
    /// The Φ* the maps were built from, V (None for user maps).
    pub phi: Option<Map2>,
}

impl Sample {
    /// The dip positions of every pixel (row-major, rows in scan order), as
    /// the plant takes them.
    pub fn dip_positions(&self) -> Vec<sqdm_core::DipPositions> {
        self.v_neg
            .data()
            .iter()
            .zip(self.v_pos.data())
            .map(|(&n, &p)| sqdm_core::DipPositions {
                v_neg: n as f32,
                v_pos: p as f32,
            })
            .collect()
    }
}

/// The map formats [`read_map_file`] reads, by extension.
pub const MAP_FORMATS: &str =
    ".npy (f64/f32), .gsf (Gwyddion), .csv or .txt (comma or whitespace separated)";

/// Reads a 2-D map by its extension: `.gsf` with its own size (`XReal`,
/// `YReal`) unless `size_angstrom` is given, `.npy` and `.csv`/`.txt` (no
/// size of their own) over `size_angstrom` (default 600 Å) along x, the y
/// size following from the pixel pitch. Rows are lines in scan order (the
/// first row is the first line scanned), as every file sqdm writes.
/// Non-finite pixels are kept (see [`read_map`] for dip maps).
pub fn read_map_file(path: &Path, size_angstrom: Option<f64>) -> Result<Map2, SimError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let x_m = size_angstrom.unwrap_or(600.0) * 1e-10;
    let map = match ext.as_str() {
        "csv" | "txt" => read_csv(path, x_m, x_m).map_err(|e| SimError::Io(e.to_string()))?,
        "npy" => read_npy(path, x_m, x_m).map_err(|e| SimError::Io(e.to_string()))?,
        "gsf" => {
            let map = read_gsf(path).map_err(|e| SimError::Io(e.to_string()))?.map;
            if size_angstrom.is_none() {
                return Ok(map);
            }
            map
        }
        _ => {
            return Err(SimError::Io(format!(
                "{}: unknown map format (use {MAP_FORMATS})",
                path.display()
            )))
        }
    };
    let y_m = x_m * map.height() as f64 / map.width().max(1) as f64;
    map.with_real_size(x_m, y_m)
        .map_err(|e| SimError::Io(format!("{}: {e}", path.display())))
}

/// Reads a dip map (see [`read_map_file`]); a non-finite pixel is an
/// error naming the file and the pixel.
pub fn read_map(path: &Path, size_angstrom: Option<f64>) -> Result<Map2, SimError> {
    let map = read_map_file(path, size_angstrom)?;
    if let Some(i) = map.data().iter().position(|v| !v.is_finite()) {
        let (x, y) = (i % map.width(), i / map.width());
        return Err(SimError::Io(format!(
            "{}: pixel (x, y) = ({x}, {y}) is {}: a dip map must be finite everywhere \
             (fill failed fits, e.g. with `sqdm grid --fill nearest`)",
            path.display(),
            map.data()[i]
        )));
    }
    Ok(map)
}

/// A user sample from two dip maps of the same shape, V⁺ > V⁻ at every
/// pixel (a swapped pair is refused naming the first pixel where it is
/// not). `size_angstrom`: see [`read_map_file`].
pub fn user_sample(
    vneg: &Path,
    vpos: &Path,
    size_angstrom: Option<f64>,
) -> Result<Sample, SimError> {
    let v_neg = read_map(vneg, size_angstrom)?;
    let v_pos = read_map(vpos, size_angstrom)?;
    if v_neg.shape() != v_pos.shape() {
        return Err(SimError::Invalid(format!(
            "{} is {}×{} but {} is {}×{}: the maps must have the same shape",
            vneg.display(),
            v_neg.width(),
            v_neg.height(),
            vpos.display(),
            v_pos.width(),
            v_pos.height()
        )));
    }
    if let Some(i) = v_neg
        .data()
        .iter()
        .zip(v_pos.data())
        .position(|(n, p)| p <= n)
    {
        let (x, y) = (i % v_neg.width(), i / v_neg.width());
        return Err(SimError::Invalid(format!(
            "pixel (x, y) = ({x}, {y}): V⁺ = {} V ({}) is not above V⁻ = {} V ({}): \
             --vneg takes the negative dip's map, --vpos the positive one's (swapped?)",
            v_pos.data()[i],
            vpos.display(),
            v_neg.data()[i],
            vneg.display()
        )));
    }
    let name = vneg
        .file_stem()
        .and_then(|s| s.to_str())
        .unwrap_or("user")
        .to_string();
    Ok(Sample {
        name,
        v_neg,
        v_pos,
        phi: None,
    })
}

/// The built-in samples.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum BuiltIn {
    /// A molecular island of ~300 molecules, isolated molecules and
    /// adatoms; Φ* varies by ≈ 190 mV (the default).
    Island,
    /// The island with three times its dipoles (≈ 570 mV).
    Contrast,
    /// An abrupt substrate step of 60 mV over ~10 Å, with a few molecules.
    Step,
    /// A flat sample (Φ* = 0 everywhere): the noise floor of a method.
    Flat,
}

impl BuiltIn {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 4] = ["island", "contrast", "step", "flat"];
}

impl std::str::FromStr for BuiltIn {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "island" => Self::Island,
            "contrast" => Self::Contrast,
            "step" => Self::Step,
            "flat" => Self::Flat,
            _ => return Err(format!("{s:?}: use {}", Self::NAMES.join(", "))),
        })
    }
}

/// Height of the quantum dot above the surface, Å (paper: 20 Å).
pub const HEIGHT_ANGSTROM: f64 = 20.0;
/// Total Φ* variation of the island sample, V (paper: 190.5 mV).
pub const ISLAND_VARIATION_V: f64 = 0.1905;

#[derive(Clone, Copy)]
struct Dipole {
    x: f64,
    y: f64,
    p: f64,
}

fn dipole_potential(d: &[Dipole], x: f64, y: f64, z: f64) -> f64 {
    d.iter()
        .map(|m| {
            let r2 = (x - m.x).powi(2) + (y - m.y).powi(2) + z * z;
            m.p * z / (r2 * r2.sqrt())
        })
        .sum()
}

/// Island outline: an irregular blob centred right of the middle.
fn in_island(x: f64, y: f64, size: f64) -> bool {
    let (cx, cy) = (0.66 * size, 0.52 * size);
    let (dx, dy) = (x - cx, y - cy);
    let r = (dx * dx + dy * dy).sqrt();
    let th = dy.atan2(dx);
    let radius = 0.2 * size * (1.0 + 0.12 * (3.0 * th).sin() + 0.07 * (5.0 * th + 1.0).cos());
    r < radius
}

/// The dipoles of the island sample; `scale` multiplies every dipole.
fn island_dipoles(size: f64, scale: f64) -> Vec<Dipole> {
    let mut rng = Pcg32::new(0x15_1a_4d, 7);
    let mut unit = move || rng.uniform_open0() as f64;
    let mut d = Vec::new();
    // Island: rectangular lattice with two molecules per cell (herringbone-
    // like), lattice 12.5 × 19 Å as for PTCDA, dipoles ±4 %.
    let (a, b) = (12.5 * size / 600.0, 19.0 * size / 600.0);
    let mut j = 0;
    while j as f64 * b < size {
        let mut i = 0;
        while i as f64 * a < size {
            for (ox, oy, pm) in [(0.0, 0.0, 1.0), (0.5, 0.5, 0.9)] {
                let x = (i as f64 + ox) * a;
                let y = (j as f64 + oy) * b;
                if in_island(x, y, size) {
                    d.push(Dipole {
                        x,
                        y,
                        p: scale * pm * (1.0 + 0.08 * (unit() - 0.5)),
                    });
                }
            }
            i += 1;
        }
        j += 1;
    }
    // Isolated molecules (left half) and adatoms (weaker, some inverted).
    for k in 0..7 {
        let (x, y) = (size * (0.06 + 0.34 * unit()), size * (0.08 + 0.84 * unit()));
        let p = if k < 5 { 1.6 } else { -1.1 };
        d.push(Dipole { x, y, p: scale * p });
    }
    for _ in 0..5 {
        let (x, y) = (size * (0.05 + 0.9 * unit()), size * (0.05 + 0.9 * unit()));
        if !in_island(x, y, size) {
            d.push(Dipole {
                x,
                y,
                p: scale * 0.7,
            });
        }
    }
    d
}

/// The potential of `dipoles` at the pixel centres of an `n×n` grid of
/// side `size` Å, seen from the dot's height.
fn potential_map(dipoles: &[Dipole], n: usize, size: f64) -> Result<Map2, MapError> {
    let m = size * 1e-10;
    let px = size / n as f64;
    Map2::from_fn(n, n, m, m, |i, j| {
        dipole_potential(
            dipoles,
            (i as f64 + 0.5) * px,
            (j as f64 + 0.5) * px,
            HEIGHT_ANGSTROM,
        )
    })
}

/// Φ* and the island mask (1 over the island, blurred over ~z) on an
/// `n×n` pixel grid of side `size` Å.
fn island_phi(n: usize, size: f64, scale: f64) -> Result<(Map2, Map2), MapError> {
    let d = island_dipoles(size, scale);
    let phi = potential_map(&d, n, size)?;
    // The island's height changes the dip separation smoothly: the same
    // dipole kernel over the island's molecules only, normalised to 1.
    let island: Vec<Dipole> = d
        .iter()
        .filter(|m| in_island(m.x, m.y, size))
        .map(|m| Dipole { p: 1.0, ..*m })
        .collect();
    let raw = potential_map(&island, n, size)?;
    let peak = raw.max().unwrap_or(1.0).max(1e-300);
    let mask = raw.map_values(|v| v / peak);
    Ok((phi, mask))
}

fn scale_to(phi: &Map2, variation: f64) -> Map2 {
    let (lo, hi) = phi.finite_range().unwrap_or((0.0, 1.0));
    let k = if hi > lo { variation / (hi - lo) } else { 0.0 };
    phi.map_values(|v| (v - lo) * k)
}

impl BuiltIn {
    /// Builds the sample on an `n×n` grid of side `size` Å.
    pub fn build(
        self,
        n: usize,
        size: f64,
        reference: &PotentialReference,
    ) -> Result<Sample, SimError> {
        self.build_maps(n, size, reference)
            .map_err(|e| SimError::Invalid(format!("sample {self:?}: {e}")))
    }

    fn build_maps(
        self,
        n: usize,
        size: f64,
        reference: &PotentialReference,
    ) -> Result<Sample, MapError> {
        let (phi, mask) = match self {
            BuiltIn::Island | BuiltIn::Contrast => {
                // Both from the same dipoles: the island's scaling fixes the
                // dipole strength, `contrast` triples it.
                let (raw, mask) = island_phi(n, size, 1.0)?;
                let (lo, hi) = raw.finite_range().unwrap_or((0.0, 1.0));
                let k = ISLAND_VARIATION_V / (hi - lo).max(1e-300);
                let factor = if self == BuiltIn::Contrast { 3.0 } else { 1.0 };
                (raw.map_values(|v| (v - lo) * k * factor), mask)
            }
            BuiltIn::Flat => {
                let m = size * 1e-10;
                (
                    Map2::filled(n, n, 0.0, m, m)?,
                    Map2::filled(n, n, 0.0, m, m)?,
                )
            }
            BuiltIn::Step => {
                let m = size * 1e-10;
                let px = size / n as f64;
                let step = Map2::from_fn(n, n, m, m, |i, j| {
                    let (x, y) = ((i as f64 + 0.5) * px, (j as f64 + 0.5) * px);
                    let edge = 0.5 * size + 0.15 * (y - 0.5 * size);
                    // 60 mV rising over ~10 Å (10–90 % over 10 Å: tanh width 4.55 Å).
                    0.03 * (1.0 + ((x - edge) / 4.55).tanh())
                })?;
                let mut d = island_dipoles(size, 1.0);
                d.retain(|m| !in_island(m.x, m.y, size));
                let extra = potential_map(&d, n, size)?;
                let extra = scale_to(&extra, 0.03);
                let phi = step.zip_with(&extra, |a, b| a + b)?;
                (phi, Map2::filled(n, n, 0.0, m, m)?)
            }
        };
        let (v_neg, v_pos) = dip_maps(&phi, &mask, reference)?;
        Ok(Sample {
            name: format!("{self:?}").to_lowercase(),
            v_neg,
            v_pos,
            phi: Some(phi),
        })
    }
}

/// V⁻ and V⁺ maps for a Φ* map, with ΔV = ΔV0·(1 + 0.01·mask).
pub fn dip_maps(
    phi: &Map2,
    mask: &Map2,
    reference: &PotentialReference,
) -> Result<(Map2, Map2), MapError> {
    let dv0 = reference.dv0 as f64;
    let pairs: Vec<(f64, f64)> = phi
        .data()
        .iter()
        .zip(mask.data())
        .map(|(&p, &m)| reference.dips_for(p, dv0 * (1.0 + 0.01 * m)))
        .collect();
    let (w, h) = phi.shape();
    let (xr, yr) = (phi.x_real_m(), phi.y_real_m());
    let make = |f: fn(&(f64, f64)) -> f64| Map2::new(w, h, pairs.iter().map(f).collect(), xr, yr);
    Ok((make(|p| p.0)?, make(|p| p.1)?))
}

/// How many molecules the island sample has (for the README).
pub fn island_molecule_count(size: f64) -> usize {
    island_dipoles(size, 1.0).len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn island_has_the_papers_variation_and_recovers_phi() {
        let r = PotentialReference::paper();
        let s = BuiltIn::Island.build(100, 600.0, &r).unwrap();
        let phi = s.phi.as_ref().unwrap();
        let (lo, hi) = phi.finite_range().unwrap();
        assert!((hi - lo - ISLAND_VARIATION_V).abs() < 1e-9);
        for ((&vn, &vp), &p) in s.v_neg.data().iter().zip(s.v_pos.data()).zip(phi.data()) {
            assert!((r.phi_star(vn, vp) - p).abs() < 1e-9);
        }
        let n = island_molecule_count(600.0);
        assert!((200..=600).contains(&n), "{n} molecules");
    }

    #[test]
    fn contrast_triples_and_step_is_sixty_millivolts() {
        let r = PotentialReference::paper();
        let c = BuiltIn::Contrast.build(60, 600.0, &r).unwrap();
        let (lo, hi) = c.phi.as_ref().unwrap().finite_range().unwrap();
        assert!((hi - lo - 3.0 * ISLAND_VARIATION_V).abs() < 1e-9);
        let s = BuiltIn::Step.build(200, 600.0, &r).unwrap();
        let phi = s.phi.unwrap();
        // Across the step on the middle line: ~60 mV within ~4 pixels (12 Å).
        let row = phi.row(100).unwrap();
        let jump = row
            .windows(4)
            .map(|w| (w[3] - w[0]).abs())
            .fold(0.0f64, f64::max);
        assert!(jump > 0.045 && jump < 0.075, "step {jump}");
    }
}
