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

/// Writes a map as `.npy`, `.gsf` and a PNG with colour bar.
pub fn write_map_files(
    dir: &Path,
    stem: &str,
    map: &Map2,
    title: &str,
    colormap: Colormap,
) -> Result<Vec<PathBuf>, SimError> {
    let npy = dir.join(format!("{stem}.npy"));
    let gsf = dir.join(format!("{stem}.gsf"));
    let png = dir.join(format!("{stem}.png"));
    write_npy(&npy, map).map_err(io_err)?;
    write_gsf(&gsf, map, &GsfMeta::titled(title)).map_err(io_err)?;
    let plot = MapPlot::new(title, "mV", colormap).z_scale(1e3);
    render_map_with(map, &png, &plot).map_err(io_err)?;
    Ok(vec![npy, gsf, png])
}

/// The file stem of a run.
pub fn stem(dip: &str, law: &str, feedforward: bool) -> String {
    format!("{dip}_{law}{}", if feedforward { "_ff" } else { "" })
}

fn write_dip(dir: &Path, d: &DipResult, ff: bool) -> Result<(), SimError> {
    let s = stem(d.dip.name(), d.law, ff);
    let name = if d.dip.name() == "neg" {
        "V⁻"
    } else {
        "V⁺"
    };
    let label = label(d.law);
    write_map_files(
        dir,
        &s,
        &d.map,
        &format!("{name} map, {label}"),
        Colormap::Viridis,
    )?;
    let err = error_map(&d.map, &d.reference);
    write_map_files(
        dir,
        &format!("{s}_error"),
        &err,
        &format!("{name} error, {label}"),
        Colormap::Diverging,
    )?;
    Ok(())
}

fn write_potential(dir: &Path, p: &PotentialResult, ff: bool) -> Result<(), SimError> {
    let s = stem("phi", p.law, ff);
    let label = format!("{}{}", label(p.law), if ff { "+FF" } else { "" });
    write_map_files(
        dir,
        &s,
        &p.image,
        &format!("Φ*, {label}"),
        Colormap::Viridis,
    )?;
    write_map_files(
        dir,
        &format!("{s}_error"),
        &potential_error(p),
        &format!("Φ* error, {label}"),
        Colormap::Diverging,
    )?;
    Ok(())
}

/// Writes every figure and map of `outcome` into `dir`.
pub fn write_outcome(dir: &Path, outcome: &SimOutcome, feedforward: bool) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(format!("{}: {e}", dir.display())))?;
    for d in &outcome.dips {
        write_dip(dir, d, feedforward)?;
    }
    for p in &outcome.potentials {
        write_potential(dir, p, feedforward)?;
    }
    Ok(())
}

/// Writes `report.json` with the list `runs` (and anything in `extra`).
pub fn write_report(
    dir: &Path,
    runs: &[RunRecord],
    extra: serde_json::Value,
) -> Result<PathBuf, SimError> {
    let mut report = serde_json::json!({ "runs": runs });
    if let (Some(obj), serde_json::Value::Object(more)) = (report.as_object_mut(), extra) {
        obj.extend(more);
    }
    let path = dir.join("report.json");
    let text = serde_json::to_string_pretty(&report).map_err(io_err)?;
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
    s
}
