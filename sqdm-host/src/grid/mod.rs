//! Grid spectroscopy to maps (`sqdm grid`).
//!
//! A Nanonis `.3ds` grid holds one Δf(Vb) spectrum per pixel. [`fit_grid`]
//! fits every pixel's spectrum with the `sqdm tune` fit
//! ([`fit_spectrum`]) on all cores (rayon) and collects, per pixel:
//!
//! - the spectrum minima next to each dip, V_min∓ (`vneg`, `vpos`: what
//!   images are judged against), and Φ* from them (`phi`, eq. SQDM with
//!   [`PotentialReference::paper`]);
//! - the fitted dip parameters V∓ (`vneg_param`, `vpos_param`: what the
//!   simulator's plant takes, so `sqdm simulate --vneg … --vpos …` can scan
//!   them);
//! - the fit's standard errors of all four.
//!
//! A pixel whose fit fails (no dip, one dip only, a non-finite value, the
//! solver) is NaN in the maps of the missing dip and counted, never
//! silently filled; [`fill_nearest`] (`--fill nearest`) fills such pixels
//! from their nearest fitted neighbours, and every filled pixel is listed.
//!
//! # No warm start
//!
//! [`fit_spectrum`] takes no starting point: [`FitOptions`] has none, and
//! the fit initialises itself from each spectrum (background, noise and dip
//! detection; see [`crate::tune::fit`]). So pixels are fitted
//! independently, which is also what lets them run in parallel without an
//! order. Adding a start to the fit API is outside this module.
//!
//! [`synthetic_grid`] makes a `.3ds` grid from a built-in sample map and
//! the core's spectrum model with Gaussian noise, for tests and demos.

use crate::io::grid3ds::{write_3ds, Grid3ds};
use crate::io::spectrum::{SpectrumError, DF_LIMIT, VB_LIMIT};
use crate::io::{
    plot::si_scale, render_map_with, write_gsf, write_npy, Colormap, GsfMeta, Map2, MapPlot,
};
use crate::sim::sample::BuiltIn;
use crate::tune::fit::{fit_spectrum, FitOptions, V_NEG, V_POS};
use rayon::prelude::*;
use serde_json::{json, Value};
use sqdm_core::noise::Gaussian;
use sqdm_core::{Dip, PotentialReference, Spectrum};
use std::path::{Path, PathBuf};
use std::time::Instant;

/// Version of the `report.json` layout.
pub const REPORT_VERSION: u32 = 1;

/// Why `sqdm grid` failed. One line, naming the file where one is involved.
#[derive(Debug, thiserror::Error)]
pub enum GridError {
    /// The grid file is malformed.
    #[error("{0}")]
    File(#[from] SpectrumError),
    /// A bad option or input, described.
    #[error("{0}")]
    Invalid(String),
    /// Writing an output failed.
    #[error("{0}")]
    Io(String),
}

/// How failed pixels are treated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Fill {
    /// Left NaN (the default).
    #[default]
    None,
    /// Filled from the nearest fitted pixels ([`fill_nearest`]).
    Nearest,
}

/// Options of [`fit_grid`].
#[derive(Clone, Debug, PartialEq)]
pub struct GridFitOptions {
    /// The Δf channel (default: `OC M1 Freq. Shift (Hz)`, `[AVG]` preferred).
    pub column: Option<String>,
    /// Fit the backward channel (`[bwd]`), in its measurement order.
    pub backward: bool,
    /// Noise σ of Δf in Hz, if known (else estimated per pixel).
    pub noise_sigma: Option<f64>,
    /// What to do with failed pixels.
    pub fill: Fill,
    /// Reference of eq. (SQDM) for Φ*.
    pub reference: PotentialReference,
}

impl Default for GridFitOptions {
    fn default() -> Self {
        Self {
            column: None,
            backward: false,
            noise_sigma: None,
            fill: Fill::None,
            reference: PotentialReference::paper(),
        }
    }
}

/// A pixel where (part of) the fit failed.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FailedPixel {
    /// Pixel within the grid line.
    pub x: usize,
    /// Grid line.
    pub y: usize,
    /// Which dips are missing (`neg`, `pos`).
    pub dips: Vec<&'static str>,
    /// Why.
    pub reason: String,
}

/// A pixel filled by [`fill_nearest`].
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct FilledPixel {
    /// The map (`vneg`, `vpos_param`, …).
    pub map: &'static str,
    /// Pixel within the grid line.
    pub x: usize,
    /// Grid line.
    pub y: usize,
    /// The value filled in, V.
    pub value: f64,
    /// Distance to the pixel(s) it came from, in pixels.
    pub distance: f64,
}

/// The maps of a grid fit (rows = grid lines, volts).
#[derive(Clone, Debug, PartialEq)]
pub struct GridMaps {
    /// Spectrum minimum next to the negative dip, V_min⁻.
    pub vneg: Map2,
    /// Spectrum minimum next to the positive dip, V_min⁺.
    pub vpos: Map2,
    /// Φ* from the minima.
    pub phi: Map2,
    /// Fitted negative-dip parameter V⁻.
    pub vneg_param: Map2,
    /// Fitted positive-dip parameter V⁺.
    pub vpos_param: Map2,
    /// Standard error of `vneg`.
    pub vneg_stderr: Map2,
    /// Standard error of `vpos`.
    pub vpos_stderr: Map2,
    /// Standard error of `vneg_param`.
    pub vneg_param_stderr: Map2,
    /// Standard error of `vpos_param`.
    pub vpos_param_stderr: Map2,
}

impl GridMaps {
    /// The maps with their file stems and titles, in output order.
    pub fn named(&self) -> [(&'static str, &'static str, &Map2); 9] {
        [
            ("vneg", "V_min⁻ (spectrum minimum)", &self.vneg),
            ("vpos", "V_min⁺ (spectrum minimum)", &self.vpos),
            ("phi", "Φ* from the minima", &self.phi),
            ("vneg_param", "V⁻ (fitted dip parameter)", &self.vneg_param),
            ("vpos_param", "V⁺ (fitted dip parameter)", &self.vpos_param),
            ("vneg_stderr", "standard error of V_min⁻", &self.vneg_stderr),
            ("vpos_stderr", "standard error of V_min⁺", &self.vpos_stderr),
            (
                "vneg_param_stderr",
                "standard error of V⁻",
                &self.vneg_param_stderr,
            ),
            (
                "vpos_param_stderr",
                "standard error of V⁺",
                &self.vpos_param_stderr,
            ),
        ]
    }
}

/// The result of [`fit_grid`].
#[derive(Clone, Debug, PartialEq)]
pub struct GridFit {
    /// The maps.
    pub maps: GridMaps,
    /// The Δf channel fitted.
    pub channel: String,
    /// Pixels with a failed dip, in scan order.
    pub failed: Vec<FailedPixel>,
    /// Pixels filled (empty unless [`Fill::Nearest`]).
    pub filled: Vec<FilledPixel>,
    /// Wall time of the fits, s.
    pub wall_s: f64,
    /// Sum of the per-pixel fit times (CPU time of the fits), s.
    pub fit_cpu_s: f64,
    /// Threads used.
    pub threads: usize,
}

impl GridFit {
    /// Number of pixels.
    pub fn pixels(&self) -> usize {
        self.maps.vneg.data().len()
    }

    /// Pixels whose `dip` failed.
    pub fn failed_count(&self, dip: &str) -> usize {
        self.failed.iter().filter(|f| f.dips.contains(&dip)).count()
    }
}

#[derive(Clone, Copy, Debug)]
struct PixelResult {
    v: [f64; 8],
    cpu_s: f64,
}

fn sweep_is_bias(signal: &str) -> bool {
    let s = signal.to_ascii_lowercase();
    s.contains("bias") && s.contains("(v)")
}

/// Checks a grid before any fit: a bias sweep, the Δf channel, finite
/// sweep ends within ±[`VB_LIMIT`]. Returns the channel index.
pub fn check_grid(file: &Path, g: &Grid3ds, opts: &GridFitOptions) -> Result<usize, GridError> {
    if !sweep_is_bias(&g.sweep_signal) {
        return Err(GridError::Invalid(format!(
            "{}: the sweep signal is {:?}; sqdm grid fits Δf(Vb) spectra, the sweep must be a bias in V",
            file.display(),
            g.sweep_signal
        )));
    }
    let ch = g
        .df_channel(opts.column.as_deref(), opts.backward)
        .map_err(|m| GridError::Invalid(format!("{}: {m}", file.display())))?;
    if g.points < 12 {
        return Err(GridError::Invalid(format!(
            "{}: {} sweep points; the spectrum fit needs at least 12",
            file.display(),
            g.points
        )));
    }
    for y in 0..g.ny {
        for x in 0..g.nx {
            let s = g.sweep(x, y).unwrap_or_default();
            let (a, b) = (s.first().copied(), s.last().copied());
            let ok = |v: Option<f64>| v.is_some_and(|v| v.is_finite() && v.abs() <= VB_LIMIT);
            // A pixel with Sweep Start = Sweep End (not measured, e.g. in an
            // aborted grid) is not an error here: its fit fails and is counted.
            if !(ok(a) && ok(b)) {
                return Err(GridError::Invalid(format!(
                    "{}: pixel (x, y) = ({x}, {y}): sweep {} … {} V; the bias must be finite \
                     and within -{VB_LIMIT} … {VB_LIMIT} V",
                    file.display(),
                    a.unwrap_or(f64::NAN),
                    b.unwrap_or(f64::NAN)
                )));
            }
        }
    }
    Ok(ch)
}

fn fit_pixel(
    g: &Grid3ds,
    x: usize,
    y: usize,
    ch: usize,
    opts: &GridFitOptions,
) -> (PixelResult, Option<FailedPixel>) {
    let started = Instant::now();
    let nan = [f64::NAN; 8];
    let fail = |dips: Vec<&'static str>, reason: String, v: [f64; 8]| {
        (
            PixelResult {
                v,
                cpu_s: started.elapsed().as_secs_f64(),
            },
            Some(FailedPixel { x, y, dips, reason }),
        )
    };
    let (Some(vb), Some(df)) = (g.sweep(x, y), g.channel(x, y, ch)) else {
        return fail(vec!["neg", "pos"], "no data".into(), nan);
    };
    let mut points: Vec<(f64, f64)> = vb
        .iter()
        .zip(df)
        .map(|(&v, &f)| (v, f64::from(f)))
        .collect();
    if opts.backward {
        points.reverse();
    }
    if let Some((i, &(v, f))) = points
        .iter()
        .enumerate()
        .find(|(_, (_, f))| !(f.is_finite() && f.abs() <= DF_LIMIT))
    {
        return fail(
            vec!["neg", "pos"],
            format!(
                "point {i} (Vb = {v} V) has Δf = {f} Hz (must be finite, within ±{DF_LIMIT} Hz)"
            ),
            nan,
        );
    }
    let fo = FitOptions {
        noise_sigma: opts.noise_sigma,
        ..FitOptions::default()
    };
    match fit_spectrum(&points, &fo) {
        Err(e) => fail(vec!["neg", "pos"], e.to_string(), nan),
        Ok(f) => {
            let se = |i: usize| f.stderr[i].unwrap_or(f64::NAN);
            let neg = f.model.has(Dip::Negative) && f.vmin_neg.is_some();
            let pos = f.model.has(Dip::Positive) && f.vmin_pos.is_some();
            let pick = |ok: bool, v: f64| if ok { v } else { f64::NAN };
            let v = [
                pick(neg, f.vmin_neg.unwrap_or(f64::NAN)),
                pick(pos, f.vmin_pos.unwrap_or(f64::NAN)),
                pick(neg, f.values[V_NEG]),
                pick(pos, f.values[V_POS]),
                pick(neg, f.vmin_neg_stderr.unwrap_or(f64::NAN)),
                pick(pos, f.vmin_pos_stderr.unwrap_or(f64::NAN)),
                pick(neg, se(V_NEG)),
                pick(pos, se(V_POS)),
            ];
            let missing: Vec<&'static str> = [("neg", neg), ("pos", pos)]
                .iter()
                .filter(|(_, ok)| !ok)
                .map(|(n, _)| *n)
                .collect();
            if missing.is_empty() {
                (
                    PixelResult {
                        v,
                        cpu_s: started.elapsed().as_secs_f64(),
                    },
                    None,
                )
            } else {
                let reason = format!(
                    "the fit found only the {} dip",
                    if neg { "negative" } else { "positive" }
                );
                fail(missing, reason, v)
            }
        }
    }
}

/// Fits every pixel of `g` (see the module docs). `file` names the grid
/// in errors; `progress` is called with the number of pixels done since
/// its last call. Runs on the current rayon pool.
pub fn fit_grid(
    file: &Path,
    g: &Grid3ds,
    opts: &GridFitOptions,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<GridFit, GridError> {
    let ch = check_grid(file, g, opts)?;
    let started = Instant::now();
    let results: Vec<(PixelResult, Option<FailedPixel>)> = (0..g.nx * g.ny)
        .into_par_iter()
        .map(|p| {
            let r = fit_pixel(g, p % g.nx, p / g.nx, ch, opts);
            progress(1);
            r
        })
        .collect();
    let wall_s = started.elapsed().as_secs_f64();
    let (w, h) = (g.nx, g.ny);
    let (xr, yr) = g.size_m;
    let map = |k: usize| {
        Map2::new(w, h, results.iter().map(|(r, _)| r.v[k]).collect(), xr, yr)
            .map_err(|e| GridError::Invalid(format!("{}: {e}", file.display())))
    };
    let mut maps = GridMaps {
        vneg: map(0)?,
        vpos: map(1)?,
        phi: map(0)?,
        vneg_param: map(2)?,
        vpos_param: map(3)?,
        vneg_stderr: map(4)?,
        vpos_stderr: map(5)?,
        vneg_param_stderr: map(6)?,
        vpos_param_stderr: map(7)?,
    };
    let mut filled = Vec::new();
    if opts.fill == Fill::Nearest {
        for (name, m) in [
            ("vneg", &mut maps.vneg),
            ("vpos", &mut maps.vpos),
            ("vneg_param", &mut maps.vneg_param),
            ("vpos_param", &mut maps.vpos_param),
        ] {
            for (x, y, value, distance) in fill_nearest(m) {
                filled.push(FilledPixel {
                    map: name,
                    x,
                    y,
                    value,
                    distance,
                });
            }
        }
    }
    let r = opts.reference;
    maps.phi = maps
        .vneg
        .zip_with(&maps.vpos, |n, p| r.phi_star(n, p))
        .map_err(|e| GridError::Invalid(e.to_string()))?;
    Ok(GridFit {
        maps,
        channel: g.channels[ch].clone(),
        failed: results.iter().filter_map(|(_, f)| f.clone()).collect(),
        filled,
        wall_s,
        fit_cpu_s: results.iter().map(|(r, _)| r.cpu_s).sum(),
        threads: rayon::current_num_threads(),
    })
}

/// Fills every non-finite pixel of `map` with the mean of its nearest
/// finite pixels (Euclidean distance in pixels). Returns the filled pixels
/// `(x, y, value, distance)`; a map without any finite pixel is left as it
/// is.
pub fn fill_nearest(map: &mut Map2) -> Vec<(usize, usize, f64, f64)> {
    let (w, h) = map.shape();
    let src = map.clone();
    if src.finite_values().next().is_none() {
        return Vec::new();
    }
    let mut out = Vec::new();
    for y in 0..h {
        for x in 0..w {
            if src.get(x, y).is_some_and(f64::is_finite) {
                continue;
            }
            // Rings of growing Chebyshev radius; once a finite pixel is seen at
            // radius r, every closer one lies within radius ⌈r·√2⌉.
            let mut best = f64::INFINITY;
            let mut found: Vec<f64> = Vec::new();
            let mut limit = w.max(h);
            let mut r = 1;
            while r <= limit {
                let (x0, y0) = (x as i64 - r as i64, y as i64 - r as i64);
                let (x1, y1) = (x as i64 + r as i64, y as i64 + r as i64);
                for yy in y0..=y1 {
                    for xx in x0..=x1 {
                        let on_ring = yy == y0 || yy == y1 || xx == x0 || xx == x1;
                        if !on_ring || xx < 0 || yy < 0 {
                            continue;
                        }
                        let Some(v) = src.get(xx as usize, yy as usize).filter(|v| v.is_finite())
                        else {
                            continue;
                        };
                        let d = (((xx - x as i64).pow(2) + (yy - y as i64).pow(2)) as f64).sqrt();
                        if d < best - 1e-12 {
                            best = d;
                            found.clear();
                            found.push(v);
                        } else if (d - best).abs() <= 1e-12 {
                            found.push(v);
                        }
                    }
                }
                if !found.is_empty() && limit == w.max(h) {
                    limit = ((r as f64) * std::f64::consts::SQRT_2).ceil() as usize;
                }
                r += 1;
            }
            if !found.is_empty() {
                let v = found.iter().sum::<f64>() / found.len() as f64;
                map.set(x, y, v);
                out.push((x, y, v, best));
            }
        }
    }
    out
}

/// Writes every map as `.npy`, `.gsf` and `.png`, and `report.json`, to
/// `dir`. `source` names the grid, `g` describes it. Returns the files
/// written (report last).
pub fn write_outputs(
    dir: &Path,
    source: &Path,
    g: &Grid3ds,
    fit: &GridFit,
    opts: &GridFitOptions,
) -> Result<Vec<PathBuf>, GridError> {
    std::fs::create_dir_all(dir).map_err(|e| GridError::Io(format!("{}: {e}", dir.display())))?;
    let mut files = Vec::new();
    let io = |e: &dyn std::fmt::Display| GridError::Io(e.to_string());
    for (stem, title, m) in fit.maps.named() {
        let npy = dir.join(format!("{stem}.npy"));
        write_npy(&npy, m).map_err(|e| io(&e))?;
        files.push(npy);
        let gsf = dir.join(format!("{stem}.gsf"));
        write_gsf(&gsf, m, &GsfMeta::titled(title)).map_err(|e| io(&e))?;
        files.push(gsf);
        let png = dir.join(format!("{stem}.png"));
        let colormap = Colormap::Viridis;
        let span = m
            .finite_range()
            .map_or(1.0, |(lo, hi)| hi.abs().max(lo.abs()));
        let (scale, unit) = si_scale(span, "V");
        let opts_png = MapPlot::new(title, format!("{stem} ({unit})"), colormap).z_scale(scale);
        render_map_with(m, &png, &opts_png).map_err(|e| io(&e))?;
        files.push(png);
    }
    let report = dir.join("report.json");
    let pixels = fit.pixels();
    let mut names: Vec<String> = files
        .iter()
        .filter_map(|f| f.file_name().and_then(|n| n.to_str()).map(str::to_string))
        .collect();
    names.push("report.json".into());
    let j: Value = json!({
        "format_version": REPORT_VERSION,
        "source": source,
        "grid": {
            "nx": g.nx, "ny": g.ny, "points": g.points,
            "size_m": [g.size_m.0, g.size_m.1],
            "sweep_signal": g.sweep_signal,
            "channel": fit.channel,
            "backward": opts.backward,
        },
        "reference": {"v0_neg": opts.reference.v0_neg, "dv0": opts.reference.dv0},
        "counts": {
            "pixels": pixels,
            "fitted_both": pixels - fit.failed.len(),
            "failed_pixels": fit.failed.len(),
            "failed_neg": fit.failed_count("neg"),
            "failed_pos": fit.failed_count("pos"),
            "filled": fit.filled.len(),
        },
        "fill": opts.fill,
        "failed": fit.failed,
        "filled": fit.filled,
        "time": {
            "wall_s": fit.wall_s,
            "threads": fit.threads,
            "wall_per_pixel_s": fit.wall_s / pixels.max(1) as f64,
            "fit_cpu_per_pixel_s": fit.fit_cpu_s / pixels.max(1) as f64,
        },
        "files": names,
    });
    let text = serde_json::to_string_pretty(&j).map_err(|e| io(&e))?;
    std::fs::write(&report, text + "\n")
        .map_err(|e| GridError::Io(format!("{}: {e}", report.display())))?;
    files.push(report);
    Ok(files)
}

/// Options of [`synthetic_grid`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SyntheticOptions {
    /// Pixels per side.
    pub pixels: usize,
    /// Bias points per spectrum.
    pub points: usize,
    /// White noise σ of Δf, Hz.
    pub noise_sigma: f64,
    /// Noise seed.
    pub seed: u64,
    /// The sample map.
    pub sample: BuiltIn,
    /// Bias range, V (first, last).
    pub range: (f64, f64),
    /// Side of the grid, Å.
    pub size_angstrom: f64,
}

impl Default for SyntheticOptions {
    fn default() -> Self {
        Self {
            pixels: 16,
            points: 1400,
            noise_sigma: 0.03,
            seed: 1,
            sample: BuiltIn::Island,
            range: (-1.6, 4.6),
            size_angstrom: 600.0,
        }
    }
}

/// The truth of a synthetic grid (rows = grid lines, V).
#[derive(Clone, Debug, PartialEq)]
pub struct SyntheticTruth {
    /// Dip parameters V⁻.
    pub vneg_param: Map2,
    /// Dip parameters V⁺.
    pub vpos_param: Map2,
    /// Spectrum minima V_min⁻.
    pub vneg: Map2,
    /// Spectrum minima V_min⁺.
    pub vpos: Map2,
}

/// A `.3ds` grid of `opts.sample` (see the module docs): Tab. I's spectrum
/// ([`Spectrum::paper`]) with the sample's dip positions at each pixel,
/// white Gaussian noise ([`Gaussian`], seeded), channels `Current (A)`
/// (zero) and `OC M1 Freq. Shift (Hz)`, the parameters Nanonis writes.
pub fn synthetic_grid(opts: &SyntheticOptions) -> Result<(Grid3ds, SyntheticTruth), GridError> {
    let sample = opts
        .sample
        .build(
            opts.pixels,
            opts.size_angstrom,
            &PotentialReference::paper(),
        )
        .map_err(|e| GridError::Invalid(e.to_string()))?;
    let spectrum = Spectrum::paper();
    let n = opts.pixels;
    let start = opts.range.0 as f32;
    let end = opts.range.1 as f32;
    let size_m = opts.size_angstrom * 1e-10;
    let dips = sample.dip_positions();
    let mut noise = Gaussian::new(opts.seed);
    let mut params = Vec::with_capacity(n * n * 8);
    let mut data = Vec::with_capacity(n * n * 2 * opts.points);
    let mut minima = Vec::with_capacity(n * n);
    for (p, d) in dips.iter().enumerate() {
        let (x, y) = ((p % n) as f64, (p / n) as f64);
        let pitch = size_m / n as f64;
        params.extend([
            start,
            end,
            ((x + 0.5) * pitch - size_m / 2.0) as f32,
            ((y + 0.5) * pitch - size_m / 2.0) as f32,
            -1.0e-8,
            0.0,
            5e-3,
            50e-3,
        ]);
        data.extend(std::iter::repeat_n(0.0f32, opts.points));
        let (a, b) = (f64::from(start), f64::from(end));
        for i in 0..opts.points {
            let vb = a + (b - a) * i as f64 / (opts.points - 1) as f64;
            let df = spectrum.delta_f::<f64>(vb, *d) + opts.noise_sigma * f64::from(noise.sample());
            data.push(df as f32);
        }
        let m = |dip| spectrum.dip_minimum(dip, *d).unwrap_or(f64::NAN);
        minima.push((m(Dip::Negative), m(Dip::Positive)));
    }
    let mk = |v: Vec<f64>| {
        Map2::new(n, n, v, size_m, size_m).map_err(|e| GridError::Invalid(e.to_string()))
    };
    let truth = SyntheticTruth {
        vneg_param: sample.v_neg.clone(),
        vpos_param: sample.v_pos.clone(),
        vneg: mk(minima.iter().map(|m| m.0).collect())?,
        vpos: mk(minima.iter().map(|m| m.1).collect())?,
    };
    let g = Grid3ds {
        nx: n,
        ny: n,
        center_m: (0.0, 0.0),
        size_m: (size_m, size_m),
        angle_deg: 0.0,
        sweep_signal: "Bias (V)".into(),
        fixed_parameters: vec!["Sweep Start".into(), "Sweep End".into()],
        experiment_parameters: [
            "X (m)",
            "Y (m)",
            "Z (m)",
            "Z offset (m)",
            "Settling time (s)",
            "Integration time (s)",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect(),
        points: opts.points,
        channels: vec!["Current (A)".into(), "OC M1 Freq. Shift (Hz)".into()],
        header: vec![
            ("Experiment".into(), "Grid Spectroscopy".into()),
            (
                "Comment".into(),
                format!(
                    "sqdm grid --synthetic: sample {:?}, sigma {} Hz, seed {}",
                    opts.sample, opts.noise_sigma, opts.seed
                ),
            ),
        ],
        params,
        data,
    };
    Ok((g, truth))
}

/// Writes a synthetic grid and its truth maps (`truth_vneg.npy`,
/// `truth_vpos.npy`, `truth_vneg_param.npy`, `truth_vpos_param.npy`) to
/// `dir`; returns the `.3ds` path.
pub fn write_synthetic(
    dir: &Path,
    g: &Grid3ds,
    truth: &SyntheticTruth,
) -> Result<PathBuf, GridError> {
    std::fs::create_dir_all(dir).map_err(|e| GridError::Io(format!("{}: {e}", dir.display())))?;
    let path = dir.join("synthetic.3ds");
    write_3ds(&path, g)?;
    for (stem, m) in [
        ("truth_vneg", &truth.vneg),
        ("truth_vpos", &truth.vpos),
        ("truth_vneg_param", &truth.vneg_param),
        ("truth_vpos_param", &truth.vpos_param),
    ] {
        write_npy(dir.join(format!("{stem}.npy")), m).map_err(|e| GridError::Io(e.to_string()))?;
    }
    Ok(path)
}

#[cfg(test)]
#[allow(clippy::unwrap_used)]
mod tests {
    use super::*;

    #[test]
    fn fill_takes_the_nearest_fitted_pixels() {
        let mut m = Map2::new(
            4,
            3,
            vec![
                1.0,
                2.0,
                3.0,
                4.0, //
                5.0,
                f64::NAN,
                7.0,
                8.0, //
                9.0,
                10.0,
                11.0,
                f64::NAN,
            ],
            1.0,
            1.0,
        )
        .unwrap();
        let f = fill_nearest(&mut m);
        // (1, 1): four neighbours at distance 1 (2, 5, 7, 10) → 6.
        assert_eq!(f[0], (1, 1, 6.0, 1.0));
        // (3, 2): 8 and 11 at distance 1 → 9.5.
        assert_eq!(f[1], (3, 2, 9.5, 1.0));
        assert_eq!(m.non_finite_count(), 0);
        let mut all_nan = Map2::filled(2, 2, f64::NAN, 1.0, 1.0).unwrap();
        assert!(fill_nearest(&mut all_nan).is_empty());
    }

    #[test]
    fn fill_is_euclidean_not_chebyshev() {
        // The finite pixel at (2, 0) is at Chebyshev 2 / Euclid 2 from (0, 0)... and
        // (1, 2) at Chebyshev 2 / Euclid √5: (2, 0) must win.
        let mut v = vec![f64::NAN; 9];
        v[2] = 1.0; // (2, 0)
        v[7] = 5.0; // (1, 2)
        let mut m = Map2::new(3, 3, v, 1.0, 1.0).unwrap();
        let f = fill_nearest(&mut m);
        assert_eq!(f[0], (0, 0, 1.0, 2.0));
    }
}
