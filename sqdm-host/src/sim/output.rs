//! Files a simulation writes: figures, maps and the report.

use super::metrics::error_map;
use super::run::{potential_error, DipResult, PotentialResult, RunRecord, SimOutcome};
use super::SimError;
use crate::io::{render_map_with, write_gsf, write_npy, Colormap, GsfMeta, Map2, MapPlot};
use crate::laws::label;
use std::path::{Path, PathBuf};

fn io_err(e: impl std::fmt::Display) -> SimError {
    SimError::Io(e.to_string())
}

/// Writes a map as `.npy`, `.gsf` and a PNG with colour bar, titled
/// `title` with the `subtitle` line under it (the `.gsf` gets both as its
/// `Title`). Every file has the first scan line first: row 0 of the
/// `.npy`, the first row of the `.gsf` (Gwyddion draws it at the top) and
/// the top row of the PNG.
pub fn write_map_files(
    dir: &Path,
    stem: &str,
    map: &Map2,
    title: &str,
    subtitle: &str,
    colormap: Colormap,
) -> Result<Vec<PathBuf>, SimError> {
    let npy = dir.join(format!("{stem}.npy"));
    let gsf = dir.join(format!("{stem}.gsf"));
    let png = dir.join(format!("{stem}.png"));
    write_npy(&npy, map).map_err(io_err)?;
    let gsf_title = if subtitle.is_empty() {
        title.to_string()
    } else {
        format!("{title}; {subtitle}")
    };
    write_gsf(&gsf, map, &GsfMeta::titled(gsf_title)).map_err(io_err)?;
    let plot = MapPlot::new(title, "mV", colormap)
        .z_scale(1e3)
        .subtitle(subtitle);
    render_map_with(map, &png, &plot).map_err(io_err)?;
    Ok(vec![npy, gsf, png])
}

/// The file stem of a run.
pub fn stem(dip: &str, law: &str, feedforward: bool) -> String {
    format!("{dip}_{law}{}", if feedforward { "_ff" } else { "" })
}

/// A scan time as a title shows it (`2 h`, `30 min`, `20 s`).
fn scan_time(s: f64) -> String {
    if s >= 3600.0 {
        format!("{} h", round_to(s / 3600.0, 3))
    } else if s >= 60.0 {
        format!("{} min", round_to(s / 60.0, 3))
    } else {
        format!("{} s", round_to(s, 3))
    }
}

fn round_to(v: f64, digits: i32) -> f64 {
    let k = 10f64.powi(digits);
    (v * k).round() / k
}

/// The subtitle of a run's figures: sample, scan time, PSNR against the
/// spectrum minima, and whether a dip was lost.
pub fn subtitle(r: &RunRecord, what: &str) -> String {
    format!(
        "sample {}, {}×{} px, {} per dip map; {what}: PSNR {:.2} dB vs spectrum minima{}",
        r.sample,
        r.pixels_per_line,
        r.lines,
        scan_time(r.scan_time_s),
        r.psnr_db,
        if r.lost { ", DIP LOST" } else { "" }
    )
}

fn controller_label(law: &str, ff: bool) -> String {
    format!("{}{}", label(law), if ff { "+FF" } else { "" })
}

fn write_dip(dir: &Path, d: &DipResult, ff: bool) -> Result<Vec<PathBuf>, SimError> {
    let s = stem(d.dip.name(), d.law, ff);
    let name = if d.dip.name() == "neg" {
        "V⁻"
    } else {
        "V⁺"
    };
    let label = controller_label(d.law, ff);
    let sub = subtitle(&d.record, name);
    let mut files = write_map_files(
        dir,
        &s,
        &d.map,
        &format!("{name} map, {label}"),
        &sub,
        Colormap::Viridis,
    )?;
    let err = error_map(&d.map, &d.reference);
    files.extend(write_map_files(
        dir,
        &format!("{s}_error"),
        &err,
        &format!("{name} error (map − spectrum minima), {label}"),
        &sub,
        Colormap::Diverging,
    )?);
    Ok(files)
}

fn write_potential(dir: &Path, p: &PotentialResult, ff: bool) -> Result<Vec<PathBuf>, SimError> {
    let s = stem("phi", p.law, ff);
    let label = controller_label(p.law, ff);
    let sub = subtitle(&p.record, "Φ*");
    let mut files = write_map_files(
        dir,
        &s,
        &p.image,
        &format!("Φ*, {label}"),
        &sub,
        Colormap::Viridis,
    )?;
    files.extend(write_map_files(
        dir,
        &format!("{s}_error"),
        &potential_error(p),
        &format!("Φ* error (image − Φ* of the minima), {label}"),
        &sub,
        Colormap::Diverging,
    )?);
    Ok(files)
}

/// Writes every figure and map of `outcome` into `dir`; the files written.
pub fn write_outcome(
    dir: &Path,
    outcome: &SimOutcome,
    feedforward: bool,
) -> Result<Vec<PathBuf>, SimError> {
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(format!("{}: {e}", dir.display())))?;
    let mut files = Vec::new();
    for d in &outcome.dips {
        files.extend(write_dip(dir, d, feedforward)?);
    }
    for p in &outcome.potentials {
        files.extend(write_potential(dir, p, feedforward)?);
    }
    Ok(files)
}

/// The version of `report.json`'s layout (2: format, units, errors_against,
/// files, `pixels_per_line`/`lines`, resolved controllers).
pub const REPORT_VERSION: u32 = 2;

/// Writes `report.json` into `dir`: its format and version, the units, what
/// the errors are measured against, the `files` written (relative to `dir`,
/// `report.json` itself last), the `runs` and anything in `extra`. Every `f32` is
/// printed as its shortest decimal ([`crate::json`]).
pub fn write_report(
    dir: &Path,
    runs: &[RunRecord],
    files: &[PathBuf],
    extra: serde_json::Value,
) -> Result<PathBuf, SimError> {
    let path = dir.join("report.json");
    // Relative to the report's own folder, so the folder can be moved.
    let name = |f: &PathBuf| f.strip_prefix(dir).unwrap_or(f).display().to_string();
    let mut listed: Vec<String> = files.iter().map(name).collect();
    listed.push(name(&path));
    let mut report = serde_json::json!({
        "format": "sqdm report",
        "version": REPORT_VERSION,
        "units": {
            "*_v": "V", "*_mv2": "mV²", "*_v2": "V²", "*_db": "dB (10·log10(1 V² / MSE))",
            "*_s": "s", "*_angstrom": "Å", "maps": "V (.npy f64, .gsf f32), first row = first scan line",
            "params": "sqdm-core's units: V, Hz, s⁻¹ (rad/s), V/s, dip widths",
        },
        "errors_against": {
            "mse, psnr, err_* of a dip map": "the minimum of the plant's spectrum next to the dip at each pixel (the truth a lab would measure; the background moves it ≈ −0.9 mV from the dip parameter V⁻)",
            "... of a potential (Φ*)": "Φ* (eq. SQDM) of those minima",
            "vs_input": "the input maps: the dip parameters, or the sample's Φ*",
            "backward": "the backward passes' map against the minima",
        },
        "pixels": "pixels_per_line × lines per map; in error statistics `pixels` counts the pixels compared",
        "files": listed,
        "runs": crate::json::value(runs),
    });
    if let (Some(obj), serde_json::Value::Object(more)) =
        (report.as_object_mut(), crate::json::value(&extra))
    {
        obj.extend(more);
    }
    let text = crate::json::pretty(&report);
    std::fs::write(&path, text).map_err(|e| SimError::Io(format!("{}: {e}", path.display())))?;
    Ok(path)
}

/// The table the CLI prints (like Tab. IV).
pub fn table(runs: &[RunRecord]) -> String {
    let mut s = String::from(
        "map        controller  FF   MSE [mV²]  PSNR [dB]  err min [mV]  err max [mV]  off-dip  lost\n",
    );
    for r in runs {
        s.push_str(&format!(
            "{:<10} {:<11} {:<4} {:>9.4}  {:>9.2}  {:>12.3}  {:>12.3}  {:>7}  {}\n",
            r.dip,
            r.controller,
            if r.feedforward { "on" } else { "off" },
            r.mse_mv2,
            r.psnr_db,
            r.err_min_v * 1e3,
            r.err_max_v * 1e3,
            r.off_dip_fraction
                .map_or("".to_string(), |f| format!("{:.1}%", f * 100.0)),
            if r.lost { "LOST" } else { "no" }
        ));
    }
    // What the multi-line predictor learned of the sample's noise, per
    // dip map that ran it.
    for r in runs {
        if let Some(n) = &r.predictor_noise {
            s.push_str(&format!(
                "predictor  {:<10} {:<4} {}\n",
                r.dip,
                r.controller,
                predictor_noise_text(n)
            ));
        }
    }
    s
}

/// The multi-line predictor's noise estimates in one line, in mV: one
/// text for `sqdm simulate`'s table and the console's status line.
pub fn predictor_noise_text(n: &sqdm_core::predictor::NoiseEstimate) -> String {
    format!(
        "innovation RMS {} mV, measurement noise r̂^½ {:.3} mV, trend q̂^½ {:.4} mV/line^1.5, \
         q̂/r̂ {:.2e}",
        n.rms_innovation
            .map_or("—".to_string(), |v| format!("{:.3}", v * 1e3)),
        n.r.max(0.0).sqrt() * 1e3,
        n.q.max(0.0).sqrt() * 1e3,
        n.ratio
    )
}
