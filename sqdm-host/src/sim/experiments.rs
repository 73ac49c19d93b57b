//! The paper's simulation experiments (Sec. IV), each writing PNG plots and
//! JSON:
//!
//! * `evolution`: Vb against the reference over time for ESC/STC with and
//!   without feedforward (Figs. Sim1_negDip/posDip);
//! * `images`: the Φ* and error images of ESC+FF and STC+FF (Figs. image_*);
//! * `table`: MSE/PSNR of those images (Tab. IV);
//! * `scan-time`: MSE/PSNR over T_scan = 2 h … 6 h (Fig. image_MSE_PSNR);
//! * `dip-shape`: ESC regaining the minimum after the bias is moved onto
//!   the right slope, for dips of scaled depth and width
//!   (Figs. influenceDipDepth/Width).

use super::output::{table, write_outcome, write_report};
use super::run::{simulate, RunRecord, SimConfig, SimOutcome};
use super::scan::{ScanSetup, TraceSpec};
use super::SimError;
use crate::io::{plot_lines, plot_sweep, Panel, Series, SeriesStyle};
use crate::laws::label;
use rayon::prelude::*;
use serde::Serialize;
use sqdm_core::{
    ControllerParams, Dip, DipPositions, EscParams, FeedbackParams, FeedforwardParams, LimitParams,
    PlantParams, Spectrum, TrackerParams,
};
use std::path::Path;

/// Which experiment.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Experiment {
    /// Time evolution of Vb (Figs. Sim1_negDip/posDip).
    Evolution,
    /// Φ* and error images (Figs. image_*).
    Images,
    /// MSE/PSNR table (Tab. IV).
    Table,
    /// Scan-time sweep 2 h … 6 h (Fig. image_MSE_PSNR).
    ScanTime,
    /// Dip depth and width influence (Figs. influenceDipDepth/Width).
    DipShape,
    /// The `sqdm` tracker against the paper's ESC and STC and against
    /// itself at a fixed bandwidth: every sample at 2 h, the island at 30
    /// and 15 min, the step at 10 min, and the noise floor on a flat
    /// sample at 2 h and 15 min.
    Headline,
    /// All of the above.
    All,
}

impl Experiment {
    /// The names, as the command line takes them.
    pub const NAMES: [&'static str; 7] = [
        "evolution",
        "images",
        "table",
        "scan-time",
        "dip-shape",
        "headline",
        "all",
    ];
}

impl std::str::FromStr for Experiment {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        Ok(match s {
            "evolution" => Self::Evolution,
            "images" => Self::Images,
            "table" => Self::Table,
            "scan-time" => Self::ScanTime,
            "dip-shape" => Self::DipShape,
            "headline" => Self::Headline,
            "all" => Self::All,
            _ => return Err(format!("{s:?}: use {}", Self::NAMES.join(", "))),
        })
    }
}

fn io_err(e: impl std::fmt::Display) -> SimError {
    SimError::Io(e.to_string())
}

fn mkdir(dir: &Path) -> Result<(), SimError> {
    std::fs::create_dir_all(dir).map_err(|e| SimError::Io(format!("{}: {e}", dir.display())))
}

/// The time window the evolution plots show: 600 s starting at the line
/// where the island begins (35 % of the map height).
pub fn evolution_window(cfg: &SimConfig) -> (f64, f64) {
    let lines = cfg.sample.v_neg.height() as f64;
    let line_time = 2.0 * cfg.pass_time_s();
    let start = (0.35 * lines).floor() * line_time;
    (start, start + 600.0)
}

/// Time evolution: ESC/STC × feedforward on/off, both dips.
pub fn evolution(
    base: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<RunRecord>, SimError> {
    mkdir(dir)?;
    let (from, until) = evolution_window(base);
    let mut runs = Vec::new();
    let mut files = Vec::new();
    for dip in [Dip::Negative, Dip::Positive] {
        let outcomes: Vec<(bool, SimOutcome)> = [false, true]
            .into_par_iter()
            .map(|ff| {
                let mut cfg = base.clone();
                cfg.dips = vec![dip];
                cfg.feedforward = ff;
                cfg.trace = Some(TraceSpec {
                    every: 20,
                    until_s: until,
                });
                simulate(&cfg, progress).map(|o| (ff, o))
            })
            .collect::<Result<_, _>>()?;
        let mut reference: Vec<(f64, f64)> = Vec::new();
        // (name, colour, Vb points, error points, lost)
        let mut traces = Vec::new();
        let colours = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)];
        for (ff, outcome) in &outcomes {
            for d in &outcome.dips {
                // STC sits e_STC off the minimum by design: plot it corrected,
                // as the image is.
                let shift = f64::from(d.scan.operating_point.image.offset());
                let window = || d.scan.trace.iter().filter(|p| p.t >= from);
                if reference.is_empty() {
                    reference = window().map(|p| (p.t, p.reference as f64)).collect();
                }
                let pts: Vec<(f64, f64)> = window().map(|p| (p.t, p.vb as f64 - shift)).collect();
                let err: Vec<(f64, f64)> = window()
                    .map(|p| (p.t, (p.vb as f64 - shift - p.reference as f64) * 1e3))
                    .collect();
                let name = format!("{}{}", label(d.law), if *ff { "+FF" } else { "" });
                let colour = colours[traces.len() % colours.len()];
                traces.push((name, colour, pts, err, d.record.lost));
                runs.push(d.record.clone());
            }
        }
        // The y ranges follow the reference and the traces that kept their
        // dip; a run that lost it is clipped to that range and says so.
        let width = f64::from(base.plant.spectrum.width(dip));
        let kept = || traces.iter().filter(|t| !t.4);
        let ref_range = follow_range([reference.as_slice()], (-1.0, 1.0));
        let vb_range = follow_range(
            std::iter::once(reference.as_slice()).chain(kept().map(|t| t.2.as_slice())),
            (ref_range.0 - 3.0 * width, ref_range.1 + 3.0 * width),
        );
        let err_range = follow_range(kept().map(|t| t.3.as_slice()), (-3e3 * width, 3e3 * width));
        let mut series = vec![
            Series::new("reference (spectrum minimum)", reference.clone())
                .with_style(SeriesStyle::dashed().with_color(0, 0, 0)),
        ];
        let mut errors = Vec::new();
        for (name, (r, g, b), pts, err, lost) in &traces {
            let (pts, clipped_vb) = clip_to(pts, vb_range);
            let (err, clipped_err) = clip_to(err, err_range);
            let shown = trace_label(name, *lost, clipped_vb || clipped_err);
            series.push(
                Series::new(shown.clone(), pts)
                    .with_style(SeriesStyle::line().with_color(*r, *g, *b)),
            );
            errors.push(
                Series::new(shown, err).with_style(SeriesStyle::line().with_color(*r, *g, *b)),
            );
        }
        let label = if dip == Dip::Negative { "V⁻" } else { "V⁺" };
        let sample = &base.sample.name;
        plot_lines(
            dir.join(format!("evolution_{}.png", dip.name())),
            &format!(
                "{label}: Vb against the reference (sample {sample}, {} per dip map)",
                hours(base.scan_time_s)
            ),
            "t (s)",
            "Vb (V)",
            &series,
        )
        .map_err(io_err)?;
        plot_lines(
            dir.join(format!("evolution_{}_error.png", dip.name())),
            &format!(
                "{label}: Vb − reference (sample {sample}, {} per dip map)",
                hours(base.scan_time_s)
            ),
            "t (s)",
            "error (mV)",
            &errors,
        )
        .map_err(io_err)?;
        files.push(dir.join(format!("evolution_{}.png", dip.name())));
        files.push(dir.join(format!("evolution_{}_error.png", dip.name())));
    }
    write_report(
        dir,
        &runs,
        &files,
        serde_json::json!({ "experiment": "evolution", "window_s": [from, until] }),
    )?;
    Ok(runs)
}

/// The y range of a plot that follows `traces` (finite values only), with
/// 10 % margins; `fallback` when they hold no finite value.
pub fn follow_range<'a>(
    traces: impl IntoIterator<Item = &'a [(f64, f64)]>,
    fallback: (f64, f64),
) -> (f64, f64) {
    let mut r: Option<(f64, f64)> = None;
    for &(_, v) in traces.into_iter().flatten() {
        if v.is_finite() {
            r = Some(r.map_or((v, v), |(lo, hi)| (lo.min(v), hi.max(v))));
        }
    }
    let (lo, hi) = r.unwrap_or(fallback);
    let pad = ((hi - lo) * 0.1).max(1e-9);
    (lo - pad, hi + pad)
}

/// `pts` clamped into `range` (NaN kept: a gap), and whether any was
/// clamped.
pub fn clip_to(pts: &[(f64, f64)], (lo, hi): (f64, f64)) -> (Vec<(f64, f64)>, bool) {
    let mut clipped = false;
    let out = pts
        .iter()
        .map(|&(t, v)| {
            if v.is_nan() || (lo..=hi).contains(&v) {
                (t, v)
            } else {
                clipped = true;
                (t, v.clamp(lo, hi))
            }
        })
        .collect();
    (out, clipped)
}

/// The legend entry of a trace: a lost dip and a clipped trace say so.
pub fn trace_label(name: &str, lost: bool, clipped: bool) -> String {
    match (lost, clipped) {
        (true, true) => format!("{name}: DIP LOST, clipped at the axis"),
        (true, false) => format!("{name}: DIP LOST"),
        (false, true) => format!("{name}: clipped at the axis"),
        (false, false) => name.to_string(),
    }
}

fn hours(s: f64) -> String {
    format!("{} h", s / 3600.0)
}

/// Φ* images of ESC+FF and STC+FF (and, in `table`, their figures).
pub fn images(
    base: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<RunRecord>, SimError> {
    mkdir(dir)?;
    let mut cfg = base.clone();
    cfg.feedforward = true;
    let outcome = simulate(&cfg, progress)?;
    let files = write_outcome(dir, &outcome, true)?;
    let runs = outcome.records();
    write_report(
        dir,
        &runs,
        &files,
        serde_json::json!({ "experiment": "images" }),
    )?;
    Ok(runs)
}

/// Tab. IV: the Φ* figures next to the paper's.
pub fn table_experiment(
    base: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<RunRecord>, String), SimError> {
    let runs = images(base, dir, progress)?;
    let mut text = String::from("Tab. IV (Φ* images)   MSE [mV²]  PSNR [dB]   paper: MSE  PSNR\n");
    for r in runs.iter().filter(|r| r.dip == "potential") {
        // The paper's Tab. IV has its two laws only.
        let (pm, pp) = match r.controller.as_str() {
            "esc" => (0.427, 63.7),
            "stc" => (0.346, 64.6),
            _ => continue,
        };
        text.push_str(&format!(
            "{:<21} {:>10.4} {:>10.2}   {:>10.3} {:>5.1}{}\n",
            format!("{}+FF", label(&r.controller)),
            r.mse_mv2,
            r.psnr_db,
            pm,
            pp,
            if r.lost { "   (dip lost)" } else { "" }
        ));
    }
    std::fs::write(dir.join("table.txt"), &text).map_err(io_err)?;
    Ok((runs, text))
}

/// MSE/PSNR of the Φ* images over scan times.
pub fn scan_time(
    base: &SimConfig,
    dir: &Path,
    times_h: &[f64],
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<RunRecord>, SimError> {
    mkdir(dir)?;
    let results: Vec<Vec<RunRecord>> = times_h
        .par_iter()
        .map(|&h| {
            let mut cfg = base.clone();
            cfg.scan_time_s = h * 3600.0;
            cfg.feedforward = true;
            simulate(&cfg, progress).map(|o| o.records())
        })
        .collect::<Result<_, _>>()?;
    let runs: Vec<RunRecord> = results.into_iter().flatten().collect();
    let mut mse = Vec::new();
    let mut psnr = Vec::new();
    for (kind, name, (r, g, b)) in [
        ("esc", "ESC+FF", (31, 119, 180)),
        ("stc", "STC+FF", (214, 39, 40)),
        ("tracker", "tracker+FF", (44, 160, 44)),
    ] {
        let pts: Vec<&RunRecord> = runs
            .iter()
            .filter(|x| x.dip == "potential" && x.controller == kind)
            .collect();
        if pts.is_empty() {
            continue;
        }
        let style = SeriesStyle::line_markers().with_color(r, g, b);
        mse.push(
            Series::new(
                name,
                pts.iter()
                    .map(|x| (x.scan_time_s / 3600.0, x.mse_mv2))
                    .collect(),
            )
            .with_style(style),
        );
        psnr.push(
            Series::new(
                name,
                pts.iter()
                    .map(|x| (x.scan_time_s / 3600.0, x.psnr_db))
                    .collect(),
            )
            .with_style(style),
        );
    }
    // Runs that lost a dip: a black marker over their point.
    let lost: Vec<&RunRecord> = runs
        .iter()
        .filter(|x| x.dip == "potential" && x.lost)
        .collect();
    if !lost.is_empty() {
        let style = SeriesStyle::markers().with_color(0, 0, 0);
        let at = |f: fn(&RunRecord) -> f64| -> Vec<(f64, f64)> {
            lost.iter()
                .map(|x| (x.scan_time_s / 3600.0, f(x)))
                .collect()
        };
        mse.push(Series::new("dip lost", at(|x| x.mse_mv2)).with_style(style));
        psnr.push(Series::new("dip lost", at(|x| x.psnr_db)).with_style(style));
    }
    plot_sweep(
        dir.join("scan_time.png"),
        &format!(
            "Φ* image quality over scan time per dip map (sample {})",
            base.sample.name
        ),
        "T_scan (h)",
        &[
            Panel::new("MSE (mV²)", mse).log_y(),
            Panel::new("PSNR (dB)", psnr),
        ],
    )
    .map_err(io_err)?;
    write_report(
        dir,
        &runs,
        &[dir.join("scan_time.png")],
        serde_json::json!({ "experiment": "scan-time", "times_h": times_h }),
    )?;
    Ok(runs)
}

/// One dip-shape run: ESC on the negative dip at a fixed position.
#[derive(Clone, Debug, Serialize)]
pub struct ShapeRun {
    /// `depth` or `width`.
    pub scaled: String,
    /// The scale factor m.
    pub m: f64,
    /// Time after the kick until the 0.5 s mean of Vb − V_min first falls
    /// below kick/e, s (None: not within the run).
    pub settle_s: Option<f64>,
    /// Vb over time (decimated), V.
    pub trace: Vec<(f64, f64)>,
    /// The spectrum minimum, V.
    pub v_min: f64,
}

/// A dip-shape run's result: the (t, Vb) trace, the spectrum minimum and
/// the settling time after the kick.
pub type ShapeTrace = (Vec<(f64, f64)>, f64, Option<f64>);

/// Kick time and run length of the dip-shape experiment, s.
pub const SHAPE_KICK_S: f64 = 10.0;
/// Run length of the dip-shape experiment, s.
pub const SHAPE_RUN_S: f64 = 60.0;

/// ESC with gain `k` on the negative dip of `plant`, fixed dips, started at
/// the minimum and moved by `kick` V at t = 10 s; the same noise seed for
/// every call (the paper uses one noise realization for all curves).
pub fn shape_run(
    plant: &PlantParams,
    esc: &EscParams,
    ts: f64,
    kick: f64,
    seed: u64,
) -> Result<ShapeTrace, SimError> {
    let dips = DipPositions {
        v_neg: -1.3,
        v_pos: 4.3,
    };
    let spectrum = Spectrum::new(plant.spectrum)?;
    let v_min = spectrum.dip_minimum(Dip::Negative, dips)?;
    // A one-pixel "scan" over the run: the tip stays over the same dips,
    // and the loop is the one every scan and board runs.
    let controller = ControllerParams {
        ts: ts as f32,
        dip: Dip::Negative,
        feedback: FeedbackParams::Esc(*esc),
        feedforward: FeedforwardParams::per_pixel(600.0, 1, 1),
        limits: LimitParams::default(),
    };
    let setup = ScanSetup::parked(*plant, dips, controller, seed, SHAPE_RUN_S as f32)?;
    let mut fe = setup.front_end(v_min as f32)?;
    let mut sl = setup.sample_loop::<f32, 1>(v_min as f32)?;
    let steps = (SHAPE_RUN_S / ts).round() as usize;
    let kick_at = (SHAPE_KICK_S / ts).round() as usize;
    let mut trace = Vec::new();
    // Settling: the first time after the kick that the 0.5 s moving mean
    // of the error falls below kick/e (noise makes "stays within" useless
    // at these gains; the mean follows the loop's own decay).
    let window = (0.5 / ts).round().max(1.0) as usize;
    let mut recent = std::collections::VecDeque::with_capacity(window);
    let mut sum = 0.0f64;
    let mut settle = None;
    for n in 0..steps {
        if n == kick_at {
            sl.set_bias((v_min + kick) as f32);
        }
        let out = sl.tick(&mut fe, &mut sqdm_hal::sample_loop::NoDeadline);
        let t = n as f64 * ts;
        if n % 10 == 0 {
            trace.push((t, out.vb as f64));
        }
        if n >= kick_at {
            let e = out.vb as f64 - v_min;
            recent.push_back(e);
            sum += e;
            if recent.len() > window {
                sum -= recent.pop_front().unwrap_or(0.0);
            }
            if settle.is_none()
                && recent.len() == window
                && (sum / window as f64).abs() < kick.abs() / std::f64::consts::E
            {
                // The moving mean lags its window by half.
                settle = Some(t - SHAPE_KICK_S - 0.5 * window as f64 * ts);
            }
        }
    }
    Ok((trace, v_min, settle))
}

/// Depth and width influence: m·d⁻ and m·w⁻ for m in `factors`; ESC gain
/// k = 10⁻⁵ (the paper's figure), bias moved half a width onto the right
/// slope at t = 10 s.
pub fn dip_shape(base: &SimConfig, dir: &Path, factors: &[f64]) -> Result<Vec<ShapeRun>, SimError> {
    mkdir(dir)?;
    let mut esc = match base
        .params
        .neg
        .resolve("esc", Dip::Negative, base.ts as f32)
    {
        Ok(FeedbackParams::Esc(e)) => e,
        _ => crate::params::paper_esc(Dip::Negative),
    };
    esc.gain = 1e-5;
    let jobs: Vec<(&str, f64)> = ["depth", "width"]
        .iter()
        .flat_map(|&s| factors.iter().map(move |&m| (s, m)))
        .collect();
    let runs: Vec<ShapeRun> = jobs
        .par_iter()
        .map(|&(scaled, m)| {
            let mut plant = base.plant;
            if scaled == "depth" {
                plant.spectrum.d_neg *= m as f32;
            } else {
                plant.spectrum.w_neg *= m as f32;
            }
            let kick = 0.5 * base.plant.spectrum.w_neg as f64;
            let (trace, v_min, settle_s) = shape_run(&plant, &esc, base.ts, kick, base.seed)?;
            Ok(ShapeRun {
                scaled: scaled.into(),
                m,
                settle_s,
                trace,
                v_min,
            })
        })
        .collect::<Result<_, SimError>>()?;
    for scaled in ["depth", "width"] {
        let series: Vec<Series> = runs
            .iter()
            .filter(|r| r.scaled == scaled)
            .map(|r| {
                Series::new(
                    format!("m = {}", r.m),
                    r.trace
                        .iter()
                        .map(|&(t, v)| (t, (v - r.v_min) * 1e3))
                        .collect(),
                )
            })
            .collect();
        plot_lines(
            dir.join(format!("dip_{scaled}.png")),
            &format!("ESC (k = 1e-5) after a kick at t = 10 s, dip {scaled} × m"),
            "t (s)",
            "Vb − V_min (mV)",
            &series,
        )
        .map_err(io_err)?;
    }
    let text = serde_json::to_string_pretty(
        &serde_json::json!({ "experiment": "dip-shape", "runs": runs }),
    )
    .map_err(io_err)?;
    std::fs::write(dir.join("report.json"), text).map_err(io_err)?;
    Ok(runs)
}

/// Runs `which` into `dir` (sub-folders per experiment for `all`).
pub fn run_experiment(
    which: Experiment,
    base: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<String, SimError> {
    let mut summary = String::new();
    let all = which == Experiment::All;
    let sub = |name: &str| {
        if all {
            dir.join(name)
        } else {
            dir.to_path_buf()
        }
    };
    if all || which == Experiment::Evolution {
        let runs = evolution(base, &sub("evolution"), progress)?;
        summary.push_str(&format!(
            "evolution (dip maps of the runs):\n{}",
            table(&runs)
        ));
    }
    if all || which == Experiment::Images {
        images(base, &sub("images"), progress)?;
        summary.push_str("images: written\n");
    }
    if all || which == Experiment::Table {
        let (_, text) = table_experiment(base, &sub("table"), progress)?;
        summary.push_str(&text);
    }
    if all || which == Experiment::ScanTime {
        let runs = scan_time(
            base,
            &sub("scan-time"),
            &[2.0, 3.0, 4.0, 5.0, 6.0],
            progress,
        )?;
        let pot: Vec<RunRecord> = runs.into_iter().filter(|r| r.dip == "potential").collect();
        summary.push_str("scan time (Φ*):\n");
        for r in &pot {
            summary.push_str(&format!(
                "  {:>4} h {}: MSE {:.4} mV², PSNR {:.2} dB{}\n",
                r.scan_time_s / 3600.0,
                r.controller,
                r.mse_mv2,
                r.psnr_db,
                if r.lost { " (dip lost)" } else { "" }
            ));
        }
    }
    if which == Experiment::Headline {
        let (_, text) = headline(base, dir, progress)?;
        summary.push_str(&text);
    }
    if all || which == Experiment::DipShape {
        let runs = dip_shape(base, &sub("dip-shape"), &[0.5, 0.75, 1.0, 1.5, 2.0])?;
        summary.push_str("dip shape (ESC settling time after the kick):\n");
        for r in &runs {
            summary.push_str(&format!(
                "  {} × {:<4}: {}\n",
                r.scaled,
                r.m,
                r.settle_s
                    .map_or("not settled".to_string(), |s| format!("{s:.2} s"))
            ));
        }
    }
    Ok(summary)
}

/// One row of the headline comparison.
#[derive(Clone, Debug, Serialize)]
pub struct HeadlineRow {
    /// Sample name.
    pub sample: String,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Φ* records of the paper method (ESC+FF, STC+FF).
    pub paper: Vec<RunRecord>,
    /// Φ* record of the sqdm method (tracker with its adaptive bandwidth,
    /// FF).
    pub sqdm: RunRecord,
    /// Φ* record of the tracker at the fixed bandwidth it had before the
    /// adaptive one ([`FIXED_BANDWIDTH`], FF).
    pub sqdm_fixed: RunRecord,
    /// Pixels touched by a dip-loss recovery (both dips of the sqdm run).
    pub sqdm_recovered_pixels: usize,
}

/// The fixed tracker bandwidth the headline compares the adaptive one
/// with, s⁻¹: the default before it (and, at every scan speed from 2 h per
/// map up, the old speed schedule's).
pub const FIXED_BANDWIDTH: f32 = 20.0;

/// The `sqdm` tracker against the paper's ESC and STC on the built-in
/// samples, and against itself at a fixed bandwidth.
pub fn headline(
    base: &SimConfig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<HeadlineRow>, String), SimError> {
    use super::sample::BuiltIn;
    mkdir(dir)?;
    let n = base.pixels();
    let size = base.size_angstrom();
    let cases: Vec<(BuiltIn, f64)> = vec![
        (BuiltIn::Island, 7200.0),
        (BuiltIn::Contrast, 7200.0),
        (BuiltIn::Step, 7200.0),
        (BuiltIn::Island, 1800.0),
        (BuiltIn::Island, 900.0),
        (BuiltIn::Step, 600.0),
        (BuiltIn::Flat, 7200.0),
        (BuiltIn::Flat, 900.0),
    ];
    let rows: Vec<HeadlineRow> = cases
        .par_iter()
        .map(|&(sample, t)| {
            let built = sample.build(n, size, &base.reference)?;
            let mut paper = base.clone();
            paper.sample = built.clone();
            paper.scan_time_s = t;
            paper.feedforward = true;
            paper.laws = vec!["esc", "stc"];
            paper.trace = None;
            let mut sq = paper.clone();
            sq.laws = vec!["tracker"];
            let mut fixed = sq.clone();
            for dip in [Dip::Negative, Dip::Positive] {
                fixed
                    .params
                    .dip_mut(dip)
                    .set(FeedbackParams::Tracker(TrackerParams::for_dip(
                        dip,
                        FIXED_BANDWIDTH,
                    )));
            }
            let p = simulate(&paper, progress)?;
            let s = simulate(&sq, progress)?;
            let f = simulate(&fixed, progress)?;
            let pot = |o: &SimOutcome| -> Vec<RunRecord> {
                o.potentials.iter().map(|p| p.record.clone()).collect()
            };
            let first = |o: &SimOutcome| {
                pot(o)
                    .into_iter()
                    .next()
                    .ok_or_else(|| SimError::Invalid("no Φ* image".into()))
            };
            let sqdm = first(&s)?;
            let sqdm_fixed = first(&f)?;
            Ok(HeadlineRow {
                sample: built.name.clone(),
                scan_time_s: t,
                paper: pot(&p),
                sqdm,
                sqdm_fixed,
                sqdm_recovered_pixels: s.recovered_pixels(),
            })
        })
        .collect::<Result<_, SimError>>()?;
    let mut text = String::from(
        "Φ* PSNR [dB] (lost?)  sample    T_scan   paper ESC+FF    paper STC+FF    sqdm λ=20    sqdm         recovered px\n",
    );
    let cell = |r: &RunRecord| {
        format!(
            "{:>7.2}{}",
            r.psnr_db,
            if r.lost { " LOST" } else { "     " }
        )
    };
    for r in &rows {
        let find = |c: &str| {
            r.paper
                .iter()
                .find(|x| x.controller == c)
                .map(cell)
                .unwrap_or_default()
        };
        text.push_str(&format!(
            "                      {:<9} {:>6} min {:<15} {:<15} {:<11} {:<11} {}\n",
            r.sample,
            r.scan_time_s / 60.0,
            find("esc"),
            find("stc"),
            cell(&r.sqdm_fixed),
            cell(&r.sqdm),
            r.sqdm_recovered_pixels
        ));
    }
    let orders = scan_orders(base, progress)?;
    text.push_str(&scan_order_text(&orders));
    let sources = feedforward_sources(base, progress)?;
    text.push_str(&feedforward_source_text(&sources));
    std::fs::write(dir.join("headline.txt"), &text).map_err(io_err)?;
    let json = serde_json::to_string_pretty(&serde_json::json!({
        "experiment": "headline",
        "rows": rows,
        "scan_orders": orders,
        "feedforward_sources": sources,
    }))
    .map_err(io_err)?;
    std::fs::write(dir.join("headline.json"), json).map_err(io_err)?;
    Ok((rows, text))
}

/// `base` scanning `sample` in `scan_time_s` per map with the tracker and
/// its feedforward, no trace: the run the scan-order and feedforward
/// comparisons vary.
fn tracker_scan(base: &SimConfig, sample: &super::sample::Sample, scan_time_s: f64) -> SimConfig {
    let mut cfg = base.clone();
    cfg.sample = sample.clone();
    cfg.scan_time_s = scan_time_s;
    cfg.feedforward = true;
    cfg.laws = vec!["tracker"];
    cfg.trace = None;
    cfg
}

/// The drift of the scan-order comparison, Å/min (the issue's).
pub const ORDER_DRIFT_PER_MIN: (f32, f32) = (0.5, 0.2);

/// One row of the scan-order comparison: the island's Φ* scanned
/// sequentially (raw, and with V⁺ registered onto V⁻) and interleaved, in
/// the same total time, the tracker.
#[derive(Clone, Debug, Serialize)]
pub struct ScanOrderRow {
    /// Scan time per dip map, s (an interleaved frame takes twice this).
    pub scan_time_s: f64,
    /// Drift, Å/min.
    pub drift_per_min: (f32, f32),
    /// Φ* of the sequential scan.
    pub sequential: RunRecord,
    /// Φ* PSNR of the sequential scan with V⁺ registered onto V⁻, dB, and
    /// the pixels scored (those moved in from outside are left out);
    /// `None` without drift.
    pub registered: Option<(f64, usize)>,
    /// Φ* of the interleaved scan.
    pub interleaved: RunRecord,
}

/// The scan orders on the island at 2 h and 30 min per map, without and
/// with [`ORDER_DRIFT_PER_MIN`].
pub fn scan_orders(
    base: &SimConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<ScanOrderRow>, SimError> {
    use super::run::ScanOrder;
    use super::sample::BuiltIn;
    use sqdm_hal::emulation::Drift;
    let island = BuiltIn::Island.build(base.pixels(), base.size_angstrom(), &base.reference)?;
    let (vx, vy) = ORDER_DRIFT_PER_MIN;
    let cases: Vec<(f64, Drift)> = [7200.0, 1800.0]
        .into_iter()
        .flat_map(|t| [(t, Drift::NONE), (t, Drift::per_minute(vx, vy))])
        .collect();
    cases
        .par_iter()
        .map(|&(t, drift)| {
            let mut cfg = tracker_scan(base, &island, t);
            cfg.drift = drift;
            let sequential = simulate(&cfg, progress)?;
            let mut il = cfg.clone();
            il.scan_order = ScanOrder::Interleaved;
            let interleaved = simulate(&il, progress)?;
            let phi = |o: &SimOutcome| {
                o.potentials
                    .first()
                    .cloned()
                    .ok_or_else(|| SimError::Invalid("no Φ* image".into()))
            };
            let seq = phi(&sequential)?;
            let registered = if drift.is_still() {
                None
            } else {
                let map = |d: Dip| {
                    sequential
                        .dips
                        .iter()
                        .find(|r| r.dip == d)
                        .map(|r| r.map.clone())
                        .ok_or_else(|| SimError::Invalid("no dip map".into()))
                };
                let (neg, pos) = (map(Dip::Negative)?, map(Dip::Positive)?);
                let pitch = cfg.size_angstrom() / cfg.pixels() as f64;
                let r = super::register::register(&neg, &pos, pitch).map_err(SimError::Invalid)?;
                let moved = super::register::shifted(&pos, r.dx_px, r.dy_px);
                let reference = cfg.reference;
                let image = neg
                    .zip_with(&moved, |n, p| reference.phi_star(n, p))
                    .map_err(|e| SimError::Invalid(e.to_string()))?;
                let scored = image
                    .data()
                    .iter()
                    .zip(seq.reference.data())
                    .filter(|(a, b)| a.is_finite() && b.is_finite())
                    .count();
                let stats = super::metrics::error_stats(&image, &seq.reference);
                Some((stats.psnr_db, scored))
            };
            Ok(ScanOrderRow {
                scan_time_s: t,
                drift_per_min: if drift.is_still() {
                    (0.0, 0.0)
                } else {
                    (vx, vy)
                },
                sequential: seq.record,
                registered,
                interleaved: phi(&interleaved)?.record,
            })
        })
        .collect()
}

/// One row of the feedforward comparison: the tracker's Φ* with the
/// previous pass, with the multi-line predictor and with the mean of both
/// last passes as its feedforward, then after a lead-in line ([`LEAD_IN_LINES`] at the default lead-in
/// speed) with the same-direction pass and with the predictor, the last
/// also with the tracker's on-point corner at [`LEAD_IN_CORNER`].
#[derive(Clone, Debug, Serialize)]
pub struct SourceRow {
    /// Sample name.
    pub sample: String,
    /// Scan time per dip map, s.
    pub scan_time_s: f64,
    /// Φ* with `FeedforwardSource::PreviousPass` (the default), and the
    /// pixels of both dips a dip-loss recovery touched.
    pub previous_pass: (RunRecord, usize),
    /// Φ* with `FeedforwardSource::Predicted`, and its recovered pixels.
    pub predicted: (RunRecord, usize),
    /// Φ* with `FeedforwardSource::BothPasses`, and its recovered pixels.
    pub both_passes: (RunRecord, usize),
    /// Φ* with `FeedforwardSource::SameDirection` after a lead-in.
    pub lead_in_same_direction: (RunRecord, usize),
    /// Φ* with `FeedforwardSource::Predicted` after a lead-in.
    pub lead_in_predicted: (RunRecord, usize),
    /// The same with `TrackerParams::on_point_corner` at
    /// [`LEAD_IN_CORNER`] in both dips.
    pub lead_in_predicted_corner: (RunRecord, usize),
}

/// Lead-in lines of the headline's lead-in columns.
pub const LEAD_IN_LINES: u16 = 1;

/// The on-point corner of the last lead-in column (`tracker.on_point_corner`,
/// in units of λ): where the step at 10 min per map recovers nothing (README
/// "A feedforward that predicts").
pub const LEAD_IN_CORNER: f32 = 1.75;

/// Every built-in sample at 2 h, 30, 15 and 10 min per map, the tracker
/// with each feedforward source of [`SourceRow`].
pub fn feedforward_sources(
    base: &SimConfig,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<Vec<SourceRow>, SimError> {
    use super::sample::BuiltIn;
    use sqdm_core::FeedforwardSource;
    let cases: Vec<(BuiltIn, f64)> = [
        BuiltIn::Island,
        BuiltIn::Step,
        BuiltIn::Contrast,
        BuiltIn::Flat,
    ]
    .into_iter()
    .flat_map(|s| [7200.0, 1800.0, 900.0, 600.0].map(|t| (s, t)))
    .collect();
    cases
        .par_iter()
        .map(|&(sample, t)| {
            let built = sample.build(base.pixels(), base.size_angstrom(), &base.reference)?;
            let run = |source,
                       lead_in_lines,
                       corner: Option<f32>|
             -> Result<(RunRecord, usize), SimError> {
                let mut cfg = tracker_scan(base, &built, t);
                cfg.params.feedforward_source = Some(source);
                cfg.lead_in_lines = lead_in_lines;
                if let Some(corner) = corner {
                    for dip in [sqdm_core::Dip::Negative, sqdm_core::Dip::Positive] {
                        let laws = cfg.params.dip_mut(dip);
                        let ts = cfg.ts as f32;
                        if let sqdm_core::FeedbackParams::Tracker(t) = laws
                            .resolve("tracker", dip, ts)
                            .map_err(|e| SimError::Invalid(e.to_string()))?
                        {
                            laws.set(sqdm_core::FeedbackParams::Tracker(
                                sqdm_core::TrackerParams {
                                    on_point_corner: corner,
                                    ..t
                                },
                            ));
                        }
                    }
                }
                let o = simulate(&cfg, progress)?;
                let phi = o
                    .potentials
                    .first()
                    .map(|p| p.record.clone())
                    .ok_or_else(|| SimError::Invalid("no Φ* image".into()))?;
                let recovered = o.recovered_pixels();
                Ok((phi, recovered))
            };
            Ok(SourceRow {
                sample: built.name.clone(),
                scan_time_s: t,
                previous_pass: run(FeedforwardSource::PreviousPass, 0, None)?,
                predicted: run(FeedforwardSource::Predicted, 0, None)?,
                both_passes: run(FeedforwardSource::BothPasses, 0, None)?,
                lead_in_same_direction: run(FeedforwardSource::SameDirection, LEAD_IN_LINES, None)?,
                lead_in_predicted: run(FeedforwardSource::Predicted, LEAD_IN_LINES, None)?,
                lead_in_predicted_corner: run(
                    FeedforwardSource::Predicted,
                    LEAD_IN_LINES,
                    Some(LEAD_IN_CORNER),
                )?,
            })
        })
        .collect()
}

/// The feedforward table as the headline prints it.
pub fn feedforward_source_text(rows: &[SourceRow]) -> String {
    let mut text = format!(
        "\nΦ* PSNR [dB], tracker  sample    T_scan   previous pass (recovered px)  predicted (recovered px)  \
         both passes (recovered px)  lead-in, same direction   lead-in, predicted        lead-in, predicted, corner {LEAD_IN_CORNER}\n",
    );
    let cell = |(r, px): &(RunRecord, usize)| {
        format!(
            "{:>7.2}{} ({px})",
            r.psnr_db,
            if r.lost { " LOST" } else { "" }
        )
    };
    for r in rows {
        text.push_str(&format!(
            "                        {:<9} {:>6} min {:<29} {:<25} {:<27} {:<25} {:<25} {}\n",
            r.sample,
            r.scan_time_s / 60.0,
            cell(&r.previous_pass),
            cell(&r.predicted),
            cell(&r.both_passes),
            cell(&r.lead_in_same_direction),
            cell(&r.lead_in_predicted),
            cell(&r.lead_in_predicted_corner)
        ));
    }
    text
}

/// The scan-order table as the headline prints it.
pub fn scan_order_text(rows: &[ScanOrderRow]) -> String {
    let mut text = String::from(
        "\nΦ* PSNR [dB], island, tracker  T_scan   drift [Å/min]  sequential  registered         interleaved\n",
    );
    for r in rows {
        let registered = r
            .registered
            .map_or("—".to_string(), |(db, px)| format!("{db:.2} ({px} px)"));
        text.push_str(&format!(
            "                                {:>4} min  {:>4.1}, {:<4.1}     {:>7.2}     {:<18} {:>7.2}{}\n",
            r.scan_time_s / 60.0,
            r.drift_per_min.0,
            r.drift_per_min.1,
            r.sequential.psnr_db,
            registered,
            r.interleaved.psnr_db,
            if r.interleaved.lost { " LOST" } else { "" }
        ));
    }
    text
}

#[cfg(test)]
mod tests {
    use super::{clip_to, follow_range, trace_label};

    #[test]
    fn the_y_range_follows_the_kept_traces_and_a_runaway_is_clipped_and_marked() {
        let reference = [(0.0, -1.30), (1.0, -1.30)];
        let kept = [(0.0, -1.31), (1.0, -1.29)];
        let runaway = [(0.0, -1.30), (1.0, 7.5), (2.0, f64::NAN)];
        // The runaway is left out of the range: -1.31 … -1.29 plus 10 %.
        let (lo, hi) = follow_range([&reference[..], &kept[..]], (-9.0, 9.0));
        assert!(
            (lo + 1.312).abs() < 1e-12 && (hi + 1.288).abs() < 1e-12,
            "{lo} {hi}"
        );
        let (pts, clipped) = clip_to(&runaway, (lo, hi));
        assert!(clipped);
        assert_eq!(pts[0], (0.0, -1.30));
        assert_eq!(pts[1], (1.0, hi));
        assert!(pts[2].1.is_nan(), "a gap stays a gap");
        assert!(!clip_to(&kept, (lo, hi)).1);
        assert_eq!(
            trace_label("ESC", true, true),
            "ESC: DIP LOST, clipped at the axis"
        );
        assert_eq!(trace_label("ESC", false, true), "ESC: clipped at the axis");
        assert_eq!(trace_label("tracker", false, false), "tracker");
        // Nothing finite: the fallback, padded.
        let (lo, hi) = follow_range([&[(0.0, f64::NAN)][..]], (-1.0, 1.0));
        assert!((lo + 1.2).abs() < 1e-12 && (hi - 1.2).abs() < 1e-12);
    }
}
