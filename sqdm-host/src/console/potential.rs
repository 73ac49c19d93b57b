//! `sqdm potential`: Φ* from two dip images (a board's recording, or any
//! maps), scored against the truth when one is given.

use std::path::{Path, PathBuf};

use serde::Serialize;
use sqdm_core::PotentialReference;

use crate::io::{write_gsf, write_npy, GsfMeta, Map2};
use crate::sim::metrics::{error_stats, ErrorStats};
use crate::sim::register::{register, shifted, Registration};

/// What `sqdm potential` combines.
#[derive(Clone, Debug)]
pub struct PotentialOptions {
    /// The V⁻ image (`.npy`, `.gsf` or `.csv`), V: a recording's `neg.npy`.
    pub vneg: PathBuf,
    /// The V⁺ image, V.
    pub vpos: PathBuf,
    /// Output stem: STEM.npy, STEM.gsf, STEM.png.
    pub out: PathBuf,
    /// The reference of eq. (SQDM).
    pub reference: PotentialReference,
    /// Side of the scan along x, Å (CSV and NPY carry no size).
    pub size_angstrom: f64,
    /// A folder with the true spectrum minima `vneg.npy`, `vpos.npy` (as
    /// `sqdm emulate --truth` writes them) to score the images against.
    pub truth: Option<PathBuf>,
}

/// What `sqdm potential` produced.
#[derive(Clone, Debug, Serialize)]
pub struct PotentialOutcome {
    /// Pixels per line.
    pub pixels: usize,
    /// Lines.
    pub lines: usize,
    /// The Φ* range, V.
    pub range_v: Option<(f64, f64)>,
    /// Files written.
    pub files: Vec<PathBuf>,
    /// Φ* against the truth's Φ* (with `--truth`).
    pub phi_vs_truth: Option<ErrorStats>,
    /// V⁻ against the truth (with `--truth`).
    pub vneg_vs_truth: Option<ErrorStats>,
    /// V⁺ against the truth (with `--truth`; registered with `--register`).
    pub vpos_vs_truth: Option<ErrorStats>,
    /// The shift of the V⁺ map's features from the V⁻ map's, by which V⁺
    /// was moved back before combining (with `--register`); the pixels
    /// moved in from outside are NaN and left out of the figures.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub registration: Option<Registration>,
}

/// Reads a map: `.gsf` with its own size, `.npy`/`.csv`/`.txt` over
/// `size_angstrom` (see [`crate::sim::sample::read_map_file`]); pixels a
/// recording left empty (NaN) are kept.
pub fn read_any(path: &Path, size_angstrom: f64) -> Result<Map2, String> {
    let gsf = path
        .extension()
        .is_some_and(|e| e.eq_ignore_ascii_case("gsf"));
    let size = if gsf { None } else { Some(size_angstrom) };
    crate::sim::sample::read_map_file(path, size).map_err(|e| e.to_string())
}

/// The truth's first lines when `recorded` has fewer lines of the same
/// width (a recording of the first N lines of the frame: `ctl record
/// --lines N`); else the truth unchanged (the shape check then speaks).
fn first_lines(truth: Map2, recorded: &Map2) -> Map2 {
    let (w, h) = (recorded.width(), recorded.height());
    if truth.width() != w || truth.height() <= h {
        return truth;
    }
    let data = truth.data().get(..w * h).unwrap_or(&[]).to_vec();
    let y = truth.y_real_m() * h as f64 / truth.height() as f64;
    Map2::new(w, h, data, truth.x_real_m(), y).unwrap_or(truth)
}

fn same_shape(a: &Map2, pa: &Path, b: &Map2, pb: &Path) -> Result<(), String> {
    if a.shape() != b.shape() {
        return Err(format!(
            "{} is {}×{} but {} is {}×{}",
            pa.display(),
            a.width(),
            a.height(),
            pb.display(),
            b.width(),
            b.height()
        ));
    }
    Ok(())
}

/// Φ* of two dip images (eq. SQDM), written as `.npy`, `.gsf` and `.png`,
/// and its figures against the truth.
pub fn potential(a: &PotentialOptions) -> Result<(Map2, PotentialOutcome), String> {
    potential_with(a, false)
}

/// [`potential`], with `register`: V⁺ registered onto V⁻ before they are
/// combined (sequential scans of a drifting sample; see
/// [`crate::sim::register`]).
pub fn potential_with(
    a: &PotentialOptions,
    register_maps: bool,
) -> Result<(Map2, PotentialOutcome), String> {
    let reference = a.reference;
    let vneg = read_any(&a.vneg, a.size_angstrom)?;
    let vpos = read_any(&a.vpos, a.size_angstrom)?;
    same_shape(&vneg, &a.vneg, &vpos, &a.vpos)?;
    let (vpos, registration) = if register_maps {
        let pitch = vneg.x_real_m() * 1e10 / vneg.width().max(1) as f64;
        let r = register(&vneg, &vpos, pitch).map_err(|e| {
            format!(
                "--register {} onto {}: {e}",
                a.vpos.display(),
                a.vneg.display()
            )
        })?;
        (shifted(&vpos, r.dx_px, r.dy_px), Some(r))
    } else {
        (vpos, None)
    };
    let phi_of = |n: &Map2, p: &Map2| {
        n.zip_with(p, |n, p| reference.phi_star(n, p))
            .map_err(|e| e.to_string())
    };
    let phi = phi_of(&vneg, &vpos)?;
    let (mut phi_vs, mut vneg_vs, mut vpos_vs) = (None, None, None);
    if let Some(dir) = &a.truth {
        let (tn, tp) = (dir.join("vneg.npy"), dir.join("vpos.npy"));
        let truth_neg = first_lines(read_any(&tn, a.size_angstrom)?, &vneg);
        let truth_pos = first_lines(read_any(&tp, a.size_angstrom)?, &vpos);
        same_shape(&vneg, &a.vneg, &truth_neg, &tn)?;
        same_shape(&vpos, &a.vpos, &truth_pos, &tp)?;
        vneg_vs = Some(error_stats(&vneg, &truth_neg));
        vpos_vs = Some(error_stats(&vpos, &truth_pos));
        phi_vs = Some(error_stats(&phi, &phi_of(&truth_neg, &truth_pos)?));
    }
    let stem = a.out.clone();
    let with = |ext: &str| stem.with_extension(ext);
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    write_npy(with("npy"), &phi).map_err(|e| e.to_string())?;
    let what = if registration.is_some() {
        "(recorded, registered)"
    } else {
        "(recorded)"
    };
    write_gsf(with("gsf"), &phi, &GsfMeta::titled(format!("Phi* {what}")))
        .map_err(|e| e.to_string())?;
    let title = match &phi_vs {
        Some(s) => format!("Φ* {what}, PSNR {:.2} dB", s.psnr_db),
        None => format!("Φ* {what}"),
    };
    let plot = crate::io::MapPlot::new(&title, "mV", crate::io::Colormap::Viridis).z_scale(1e3);
    crate::io::render_map_with(&phi, with("png"), &plot).map_err(|e| e.to_string())?;
    let outcome = PotentialOutcome {
        pixels: phi.width(),
        lines: phi.height(),
        range_v: phi.finite_range(),
        files: vec![with("npy"), with("gsf"), with("png")],
        phi_vs_truth: phi_vs,
        vneg_vs_truth: vneg_vs,
        vpos_vs_truth: vpos_vs,
        registration,
    };
    Ok((phi, outcome))
}
