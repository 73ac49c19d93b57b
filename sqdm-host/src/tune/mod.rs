//! Automatic set-up from a local spectrum (`sqdm tune`).
//!
//! 1. A **sweep** is what a board measures when it steps Vb over a range,
//!    holds each value for a dwell and reads Δf at its end: `(Vb, Δf)`
//!    pairs in measurement order ([`read_sweep`], [`synthetic_sweep`]).
//! 2. [`fit`] fits the spectrum model of Sec. II-C (parabola + both dip
//!    shapes) by Levenberg–Marquardt with an analytic Jacobian and reports
//!    the parameters with standard errors and the spectrum minima V_min∓.
//!    A local sweep over one dip fits the reduced model (parabola + that
//!    dip); the other dip's parameters are reported as absent.
//! 3. [`derive`](mod@derive) turns the fit into controller parameters: the paper's
//!    guidelines plus gains from target loop rates, as a
//!    [`ParamSet`](crate::params::ParamSet) for `sqdm simulate --params`.
//!
//! # The PLL lag
//!
//! A sweep that is too fast is biased: the PLL (first order, ω_PLL) lags,
//! shifting the dips in the sweep direction by ≈ `ΔV·r/(1−r)` per point,
//! `r = exp(−ω_PLL·T_dwell)`. Two ways out, both supported:
//! * dwell ≥ 5/ω_PLL per point (0.5 s at ω_PLL = 10 s⁻¹): the lag is below
//!   1 % of a step and the sweep counts as settled (the default for
//!   `--sweep` without `--dwell`);
//! * give the dwell (`--dwell`, [`FitOptions::lag`]): the fit models the
//!   PLL exactly (`y_n = r·y_{n−1} + (1−r)·Δf(V_n)`), so fast sweeps are
//!   unbiased too — the rows must then be in measurement order.
//!
//! The synthetic sweeps step a real [`sqdm_core::Plant`] (PLL and noise)
//! with a dwell per point, so their lag is the plant's, not a model's.

pub mod derive;
pub mod fit;
pub mod pll;

pub use derive::{derive_params, DeriveError, DeriveOptions, Derived, DipTuning};
pub use fit::{fit_spectrum, FitError, FitModel, FitOptions, SpectrumFit, PARAM_NAMES};
pub use pll::{fit_step, PllFit, PllFitError, StepRecord};

use crate::io::csv::{CsvError, CsvPos};
use crate::io::spectrum::{read_spectrum, SpectrumData, SpectrumError, SpectrumOptions};
use crate::io::{plot_sweep, Panel, PlotError, Series, SeriesStyle};
use serde::Serialize;
use serde_json::{json, Map, Value};
use sqdm_core::{Dip, DipPositions, ParamError, Plant, PlantParams, SpectrumParams};
use std::fmt::Write as _;
use std::path::Path;

/// Sample period of the plant in [`synthetic_sweep`], s (the loop's 5 ms).
pub const SWEEP_TS: f64 = 5e-3;

/// Why `sqdm tune` failed.
#[derive(Debug, thiserror::Error)]
pub enum TuneError {
    /// The sweep CSV is malformed (`file:line:column: …`).
    #[error("{0}")]
    Csv(#[from] CsvError),
    /// The sweep CSV does not have two columns.
    #[error("{pos}: expected 2 columns (Vb in V, Δf in Hz), found {found}")]
    Columns {
        /// Where (line 1, the first missing or extra column).
        pos: CsvPos,
        /// Columns found.
        found: usize,
    },
    /// The sweep file could not be read (`file:line:column: …`).
    #[error("{0}")]
    Spectrum(#[from] SpectrumError),
    /// The sweep could not be fitted.
    #[error("{source_name}: {error}")]
    Fit {
        /// The sweep's name (file or `synthetic`).
        source_name: String,
        /// Why.
        error: FitError,
    },
    /// No controller parameters could be derived.
    #[error("{0}")]
    Derive(#[from] DeriveError),
    /// The synthetic plant rejected a parameter.
    #[error("invalid parameter: {0}")]
    Param(ParamError),
    /// A bad option.
    #[error("{0}")]
    Invalid(String),
    /// Writing an output failed.
    #[error("{0}")]
    Io(String),
    /// Drawing the figure failed.
    #[error("{0}")]
    Plot(#[from] PlotError),
}

/// Parses a sweep with the default [`SpectrumOptions`]: a Nanonis `.dat`,
/// a Createc `.VERT` or a CSV (two columns Vb in V, Δf in Hz, or columns
/// found by a header row), recognised from the content; rows in
/// measurement order. `source` names the input in errors.
pub fn parse_sweep(source: &Path, bytes: &[u8]) -> Result<Vec<(f64, f64)>, TuneError> {
    Ok(parse_sweep_with(source, bytes, &SpectrumOptions::default())?.points)
}

/// Parses a sweep with `opts` (the Δf column, the direction, the format;
/// see [`crate::io::spectrum`]), keeping the metadata.
pub fn parse_sweep_with(
    source: &Path,
    bytes: &[u8],
    opts: &SpectrumOptions,
) -> Result<SpectrumData, TuneError> {
    Ok(crate::io::spectrum::parse_spectrum(source, bytes, opts)?)
}

/// Reads a sweep file (see [`parse_sweep`]).
pub fn read_sweep(path: &Path) -> Result<Vec<(f64, f64)>, TuneError> {
    Ok(read_sweep_with(path, &SpectrumOptions::default())?.points)
}

/// Reads a sweep file with `opts` (see [`parse_sweep_with`]).
pub fn read_sweep_with(path: &Path, opts: &SpectrumOptions) -> Result<SpectrumData, TuneError> {
    Ok(read_spectrum(path, opts)?)
}

fn format_value(v: f64) -> String {
    let a = v.abs();
    if v == 0.0 || (1e-5..1e15).contains(&a) {
        format!("{v}")
    } else {
        format!("{v:e}")
    }
}

/// The sweep as CSV text (`Vb,Δf` per line, values that read back exactly).
pub fn sweep_csv(points: &[(f64, f64)]) -> String {
    let mut s = String::with_capacity(points.len() * 28);
    for &(v, f) in points {
        let _ = writeln!(s, "{},{}", format_value(v), format_value(f));
    }
    s
}

/// Writes a sweep as CSV to `path`.
pub fn write_sweep(path: &Path, points: &[(f64, f64)]) -> Result<(), TuneError> {
    if points
        .iter()
        .any(|(v, f)| !(v.is_finite() && f.is_finite()))
    {
        return Err(TuneError::Invalid(format!(
            "{}: refusing to write a non-finite sweep value",
            path.display()
        )));
    }
    std::fs::write(path, sweep_csv(points))
        .map_err(|e| TuneError::Io(format!("{}: {e}", path.display())))
}

/// The dwell [`synthetic_sweep`] actually uses for a requested `dwell`: a
/// whole number (≥ 1) of [`SWEEP_TS`] periods, s.
pub fn sweep_dwell(dwell: f64) -> f64 {
    sweep_steps(dwell) as f64 * SWEEP_TS
}

fn sweep_steps(dwell: f64) -> usize {
    let n = (dwell / SWEEP_TS).round();
    if n.is_finite() && n >= 1.0 {
        n.min(1e9) as usize
    } else {
        1
    }
}

/// A sweep as a board measures it: Vb stepped linearly over `range` (from
/// `range.0` to `range.1`, either direction) in `points` points, each held
/// for `dwell` s (rounded by [`sweep_dwell`]) in a [`Plant`] with the PLL
/// and noise of `plant` but the spectrum `spectrum` and the dips at
/// `dips`, read once at the end of each dwell. The PLL starts settled at
/// the first point; `seed` seeds the noise. Returns `(Vb, Δf)` in
/// measurement order (Vb as the plant's `f32` DAC value).
pub fn synthetic_sweep(
    spectrum: &SpectrumParams,
    dips: DipPositions,
    range: (f64, f64),
    points: usize,
    dwell: f64,
    plant: &PlantParams,
    seed: u64,
) -> Result<Vec<(f64, f64)>, TuneError> {
    let (a, b) = range;
    if !(a.is_finite() && b.is_finite() && a != b && a.abs() <= 1e3 && b.abs() <= 1e3) {
        return Err(TuneError::Invalid(format!(
            "sweep range {a} … {b} V: need two different finite voltages within ±1000 V"
        )));
    }
    if !(2..=10_000_000).contains(&points) {
        return Err(TuneError::Invalid(format!(
            "sweep points {points}: must lie in 2..=10000000"
        )));
    }
    if !(dwell.is_finite() && dwell > 0.0 && dwell <= 3600.0) {
        return Err(TuneError::Invalid(format!(
            "dwell {dwell} s: must lie in (0, 3600] s"
        )));
    }
    let params = PlantParams {
        spectrum: *spectrum,
        ..*plant
    };
    let steps = sweep_steps(dwell);
    let mut p =
        Plant::new(&params, SWEEP_TS as f32, seed, a as f32, dips).map_err(TuneError::Param)?;
    let mut out = Vec::with_capacity(points);
    for i in 0..points {
        let v = (a + (b - a) * i as f64 / (points - 1) as f64) as f32;
        for _ in 0..steps {
            p.apply(v, dips);
        }
        out.push((v as f64, p.measure() as f64));
    }
    Ok(out)
}

/// Options of [`tune`].
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct TuneOptions {
    /// Fit options.
    pub fit: FitOptions,
    /// Derivation options.
    pub derive: DeriveOptions,
}

/// A fit and the parameters derived from it.
#[derive(Clone, Debug, PartialEq)]
pub struct TuneReport {
    /// The fitted spectrum.
    pub fit: SpectrumFit,
    /// The derived controller parameters.
    pub derived: Derived,
}

/// Fits `points` and derives the controller parameters. `source_name`
/// names the sweep in errors.
pub fn tune(
    points: &[(f64, f64)],
    opts: &TuneOptions,
    source_name: &str,
) -> Result<TuneReport, TuneError> {
    let fit = fit_spectrum(points, &opts.fit).map_err(|error| TuneError::Fit {
        source_name: source_name.to_string(),
        error,
    })?;
    let derived = derive_params(&fit, &opts.derive)?;
    Ok(TuneReport { fit, derived })
}

fn named(values: impl Fn(usize) -> Option<f64>) -> Value {
    let mut m = Map::new();
    for (i, n) in PARAM_NAMES.iter().enumerate() {
        m.insert((*n).to_string(), values(i).map_or(Value::Null, Value::from));
    }
    Value::Object(m)
}

fn to_value<T: Serialize>(v: &T) -> Value {
    serde_json::to_value(v).unwrap_or(Value::Null)
}

impl TuneReport {
    /// The JSON form of `sqdm tune --json`: `fit` (the 12 parameters by
    /// the paper's names, `null` when absent, their standard errors under
    /// `stderr`, `vmin_neg`/`vmin_pos` and fit statistics), `params` (the
    /// `ParamSet` `sqdm simulate --params` reads), `params_source` (which
    /// dips were derived, which are `ParamSet::paper()` placeholders) and
    /// `derived` (the predictions and guideline checks per dip).
    pub fn to_json(&self) -> Value {
        let f = &self.fit;
        let mut fit = match named(|i| f.get(i)) {
            Value::Object(m) => m,
            _ => Map::new(),
        };
        let extra = json!({
            "stderr": named(|i| f.stderr.get(i).copied().flatten()),
            "vmin_neg": f.vmin_neg,
            "vmin_pos": f.vmin_pos,
            "vmin_neg_stderr": f.vmin_neg_stderr,
            "vmin_pos_stderr": f.vmin_pos_stderr,
            "model": f.model,
            "free_parameters": f.model.free_parameters(),
            "pos_shape_sum": f.model.has(Dip::Positive).then_some(fit::POS_SHAPE_SUM),
            "points": f.points,
            "dof": f.dof,
            "rss": f.rss,
            "sigma": f.sigma,
            "sigma_given": f.sigma_given,
            "sigma_hat": f.sigma_hat,
            "chi2_reduced": f.chi2_reduced,
            "iterations": f.iterations,
            "converged": f.converged,
            "lag": f.lag,
            "vb_range": [f.vb_range.0, f.vb_range.1],
            "initial": named(|i| f.present(i).then(|| f.initial.get(i).copied()).flatten()),
        });
        if let Value::Object(m) = extra {
            fit.extend(m);
        }
        let source = |d: Dip| if f.model.has(d) { "fit" } else { "paper" };
        json!({
            "fit": Value::Object(fit),
            "params": to_value(&self.derived.params),
            "params_source": { "neg": source(Dip::Negative), "pos": source(Dip::Positive) },
            "derived": {
                "neg": to_value(&self.derived.neg),
                "pos": to_value(&self.derived.pos),
                "noise_sigma": self.derived.noise_sigma,
                "options": to_value(&self.derived.options),
            },
        })
    }

    /// The human-readable report of `sqdm tune`.
    pub fn to_text(&self) -> String {
        let f = &self.fit;
        let mut s = String::new();
        let model = match f.model {
            FitModel::BothDips => "parabola + both dips",
            FitModel::NegativeOnly => "parabola + negative dip (positive dip not in the sweep)",
            FitModel::PositiveOnly => "parabola + positive dip (negative dip not in the sweep)",
        };
        let _ = writeln!(
            s,
            "fit: {model}; {} points, Vb {:.4} … {:.4} V; {} free parameters{}",
            f.points,
            f.vb_range.0,
            f.vb_range.1,
            f.model.free_parameters(),
            if f.model.has(Dip::Positive) {
                format!(" (gauge a1+a2+a3 = {:.2})", fit::POS_SHAPE_SUM)
            } else {
                String::new()
            }
        );
        let _ = writeln!(
            s,
            "     σ̂ = {:.4} Hz, σ = {:.4} Hz ({}), χ²/dof = {:.3}; {} iterations{}; PLL lag per point {}",
            f.sigma_hat,
            f.sigma,
            if f.sigma_given { "given" } else { "estimated" },
            f.chi2_reduced,
            f.iterations,
            if f.converged { "" } else { " (NOT converged)" },
            if f.lag > 0.0 {
                format!("r = {:.3e} (modelled)", f.lag)
            } else {
                "none (settled sweep assumed)".into()
            }
        );
        let units = [
            "Hz/V²", "Hz/V", "Hz", "", "", "", "Hz", "Hz", "V", "V", "V", "V",
        ];
        for (i, name) in PARAM_NAMES.iter().enumerate() {
            match (f.get(i), f.stderr.get(i).copied().flatten()) {
                (Some(v), Some(e)) => {
                    let _ = writeln!(s, "  {name:<6} = {v:>12.6} ± {e:<10.3e} {}", units[i]);
                }
                (Some(v), None) => {
                    let _ = writeln!(s, "  {name:<6} = {v:>12.6} ± ?          {}", units[i]);
                }
                _ => {
                    let _ = writeln!(s, "  {name:<6} = absent (dip not in the sweep)");
                }
            }
        }
        for dip in [Dip::Negative, Dip::Positive] {
            if let Some(v) = f.vmin(dip) {
                let e = f
                    .vmin_stderr(dip)
                    .map_or("?".to_string(), |e| format!("{e:<10.3e}"));
                let _ = writeln!(
                    s,
                    "  vmin_{} = {v:>10.6} ± {e} V (spectrum minimum)",
                    dip.name()
                );
            }
        }
        let d = &self.derived;
        let _ = writeln!(
            s,
            "controller parameters (ω_PLL = {} s⁻¹, Ts = {} ms, noise σ = {:.4} Hz):",
            d.options.pll_omega,
            d.options.ts * 1e3,
            d.noise_sigma
        );
        for dip in [Dip::Negative, Dip::Positive] {
            let Some(t) = d.dip(dip) else {
                let _ = writeln!(
                    s,
                    "  {} dip: not in the sweep; params.{} keeps Tab. III (ParamSet::paper())",
                    dip.name(),
                    dip.name()
                );
                continue;
            };
            let e = &t.esc;
            let optimum = t.dither_noise_optimal * 1e3;
            let choice = match t.dither_choice {
                derive::DitherChoice::NoiseOptimum => "the noise/bias optimum".to_string(),
                derive::DitherChoice::WidthCap => format!(
                    "capped at {}·w; noise/bias optimum {optimum:.3} mV",
                    d.options.dither_cap
                ),
                derive::DitherChoice::WidthFloor => format!(
                    "raised to {}·w; noise/bias optimum {optimum:.3} mV",
                    d.options.dither_floor
                ),
            };
            let _ = writeln!(
                s,
                "  {} dip (V_min = {:.5} V, w = {:.2} mV, Δf″ = {:.4e} Hz/V²):",
                dip.name(),
                t.vmin,
                t.width * 1e3,
                t.curvature
            );
            let _ = writeln!(
                s,
                "    ESC a_d = {:.3} mV ({choice}), ω_d = {} rad/s, ω_L = {} rad/s, ω_H = {} rad/s",
                e.dither_amplitude * 1e3,
                e.dither_omega,
                e.lowpass_omega,
                e.highpass_omega,
            );
            let _ = writeln!(
                s,
                "        k = {:.4e} V²/(Hz·s) → loop rate {:.3} s⁻¹ (limit 0.1·ω_L = {:.3}); predicted jitter {:.3} mV, dither bias {:.4} mV",
                e.gain,
                t.esc_loop_rate,
                t.esc_rate_limit,
                t.esc_predicted_jitter * 1e3,
                t.esc_predicted_bias * 1e3
            );
            let m = match t.stc.reference {
                sqdm_core::StcReference::DipWidths(m) | sqdm_core::StcReference::DeltaF(m) => m,
            };
            let _ = writeln!(
                s,
                "    STC reference {:+.3}·w (V_ref = {:.5} V, Δf_ref = {:.4} Hz, Δf′ = {:.2} Hz/V, e_STC = {:+.2} mV)",
                m,
                t.stc_v_ref,
                t.stc_delta_f_ref,
                t.stc_slope,
                t.stc_offset * 1e3
            );
            let _ = writeln!(
                s,
                "        K_STC = {:.4e} V/(Hz·s) → loop rate {:.3} s⁻¹, damping ζ = {:.2} with the PLL pole",
                t.stc.gain, t.stc_loop_rate, t.stc_damping
            );
            if t.guidelines_broken.is_empty() {
                let _ = writeln!(
                    s,
                    "    guidelines: all {} followed (a_d ≤ w, ω_d ∈ [2,10]·ω_PLL, ω_H ≥ 0.5·ω_d, ω_L ∈ [0.1,0.5]·ω_d, sampled dither, averaging limit)",
                    t.guidelines_checked.len()
                );
            } else {
                for g in &t.guidelines_broken {
                    let _ = writeln!(s, "    guideline broken: {g}");
                }
            }
        }
        s
    }
}

/// Draws the sweep, the fitted model and the residuals to `path` (PNG).
pub fn plot_fit(path: &Path, points: &[(f64, f64)], fit: &SpectrumFit) -> Result<(), TuneError> {
    let vb: Vec<f64> = points.iter().map(|p| p.0).collect();
    let predicted = fit.predicted(&vb);
    let model = fit.model_fn();
    let (lo, hi) = fit.vb_range;
    let n = 4000;
    let curve: Vec<(f64, f64)> = (0..=n)
        .map(|i| {
            let v = lo + (hi - lo) * i as f64 / n as f64;
            (v, model.value(v))
        })
        .collect();
    let residuals: Vec<(f64, f64)> = points
        .iter()
        .zip(&predicted)
        .map(|(&(v, f), p)| (v, f - p))
        .collect();
    let mut marker = SeriesStyle::markers().with_color(31, 119, 180);
    marker.width = 1;
    let panels = [
        Panel::new(
            "Δf (Hz)",
            vec![
                Series::new("sweep", points.to_vec()).with_style(marker),
                Series::new("fit", curve).with_style(SeriesStyle::line().with_color(214, 39, 40)),
            ],
        ),
        Panel::new(
            "residual (Hz)",
            vec![Series::new("data − fit", residuals).with_style(marker)],
        ),
    ];
    plot_sweep(path, "Spectrum fit", "Vb (V)", &panels)?;
    Ok(())
}

/// `--params auto`: procedure step 1 done by the program. A sweep of the
/// plant at the sample's first pixel `first` (Vb from 0.5 V below V⁻ to
/// 0.5 V above V⁺, 2 mV steps, 0.5 s per point, the plant's noise with
/// seed `seed`) is fitted, and the controllers get the fitted spectrum,
/// the fitted dip positions and the parameters derived from them; the
/// feedforward settings stay those of `base`. No hand-set number.
pub fn auto_params(
    first: DipPositions,
    plant: &PlantParams,
    seed: u64,
    base: &crate::params::ParamSet,
) -> Result<(crate::params::ParamSet, sqdm_core::SpectrumModel), TuneError> {
    let range = (first.v_neg as f64 - 0.5, first.v_pos as f64 + 0.5);
    let points = ((range.1 - range.0) / 2e-3).round() as usize + 1;
    let dwell = 0.5;
    let sweep = synthetic_sweep(&plant.spectrum, first, range, points, dwell, plant, seed)?;
    let opts = TuneOptions {
        fit: FitOptions {
            lag: FitOptions::lag_of(plant.pll_omega as f64, dwell),
            ..FitOptions::default()
        },
        ..TuneOptions::default()
    };
    let report = tune(&sweep, &opts, "first-pixel sweep")?;
    let mut params = report.derived.params;
    params.feedforward_window = base.feedforward_window;
    params.feedforward_source = base.feedforward_source;
    params.feedforward_after_lines = base.feedforward_after_lines;
    Ok((
        params,
        sqdm_core::SpectrumModel {
            spectrum: report.fit.spectrum_params(),
            dips: report.fit.dip_positions(),
        },
    ))
}
