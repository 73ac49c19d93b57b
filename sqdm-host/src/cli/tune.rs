//! `sqdm tune`: the command-line options and runner (the fit and the
//! derivation are in [`crate::tune`]).

use std::fmt::Write as _;
use std::path::PathBuf;

use serde_json::{json, Value};
use sqdm_core::plant::noise_sigma_for_asd;
use sqdm_core::{Dip, PlantParams, SpectrumParams};

use crate::io::spectrum::{SpectrumFormat, SpectrumMeta, SpectrumOptions};
use crate::tune::fit::FitOptions;
use crate::tune::{
    plot_fit, read_sweep_with, sweep_dwell, synthetic_sweep, tune, write_sweep, DeriveOptions,
    TuneError, TuneOptions, SWEEP_TS,
};

/// Which dip a one-dip sweep holds (`sqdm tune --dip`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum DipArg {
    /// The negative dip.
    Neg,
    /// The positive dip.
    Pos,
}

/// Options of `sqdm tune`.
#[derive(clap::Args, Debug, Clone)]
pub struct TuneArgs {
    /// Measured sweep: a Nanonis bias-spectroscopy .dat, a Createc .VERT,
    /// or CSV (Vb in V, Δf in Hz; with or without a header row; comma or
    /// whitespace separated), recognised from the content; rows in
    /// measurement order.
    #[arg(
        long,
        value_name = "FILE",
        required_unless_present = "synthetic",
        conflicts_with = "synthetic"
    )]
    pub sweep: Option<PathBuf>,
    /// The Δf column of --sweep: a Nanonis column name [default: "OC M1
    /// Freq. Shift (Hz)", its `[AVG]` variant if present], a Createc channel
    /// (DF, ADC1, …), a CSV header name or a CSV column number.
    #[arg(long, value_name = "NAME")]
    pub column: Option<String>,
    /// Read the backward sweep of --sweep (Nanonis `[bwd]` column; Createc
    /// VertSpecBack second half).
    #[arg(long)]
    pub bwd: bool,
    /// The format of --sweep [default: recognised from the content].
    #[arg(long, value_parser = super::choice::<SpectrumFormat>(&SpectrumFormat::NAMES))]
    pub format: Option<SpectrumFormat>,
    /// Generate and fit a synthetic sweep of the paper's spectrum (Tab. I,
    /// dips at −1.3 V and 4.3 V) through the emulated PLL and noise.
    #[arg(long)]
    pub synthetic: bool,
    /// Noise seed of the synthetic sweep [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Save the synthetic sweep as CSV.
    #[arg(long, value_name = "FILE")]
    pub write_sweep: Option<PathBuf>,
    /// Vb range of the synthetic sweep, `LO,HI` in V [default: -1.8,4.8].
    #[arg(long, value_name = "LO,HI", allow_hyphen_values = true)]
    pub range: Option<String>,
    /// Points of the synthetic sweep [default: 3301].
    #[arg(long)]
    pub points: Option<usize>,
    /// Dwell per point (e.g. 500ms). Synthetic: the sweep is generated
    /// with it [default: 500ms]. Both: the fit models the PLL lag of this
    /// dwell; without it a measured sweep is assumed settled (dwell ≥ 5/ω_PLL).
    #[arg(long, value_parser = crate::cli::parse_duration)]
    pub dwell: Option<f64>,
    /// PLL bandwidth ω_PLL, rad/s.
    #[arg(long, default_value_t = 10.0)]
    pub pll_omega: f64,
    /// Noise σ of Δf, Hz [default: estimated from the sweep; synthetic
    /// sweeps are generated with 0.03].
    #[arg(long)]
    pub noise_sigma: Option<f64>,
    /// Δf noise as a density, Hz/√Hz, instead of --noise-sigma: a
    /// synthetic sweep is generated with σ = asd·√(1/(2·5 ms)) per point
    /// (its plant's period), and the controller is derived for σ =
    /// asd·√(1/(2·Ts)) at its --ts; a measured sweep's σ is still
    /// estimated from it for the fit.
    #[arg(long, value_name = "HZ_PER_SQRT_HZ", conflicts_with = "noise_sigma",
          value_parser = crate::cli::parse_noise_asd)]
    pub noise_asd: Option<f64>,
    /// Loop sample period of the derived controller.
    #[arg(long, default_value = "5ms", value_parser = crate::cli::parse_duration)]
    pub ts: f64,
    /// Fit only this dip (for a local sweep whose dip is misidentified).
    #[arg(long, value_enum)]
    pub dip: Option<DipArg>,
    /// Print one JSON object (fit, params, derived) instead of the report.
    #[arg(long)]
    pub json: bool,
    /// Draw data, fit and residuals to a PNG.
    #[arg(long, value_name = "FILE.png")]
    pub plot: Option<PathBuf>,
    /// Write the derived parameter set (the `params` object) as JSON, for
    /// `sqdm simulate --params FILE`.
    #[arg(long, value_name = "FILE")]
    pub write_params: Option<PathBuf>,
}

fn parse_range(text: &str) -> Result<(f64, f64), TuneError> {
    let bad = || {
        TuneError::Invalid(format!(
            "--range {text:?}: expected LO,HI in volts, e.g. -1.45,-1.15"
        ))
    };
    let (a, b) = text
        .split_once(',')
        .or_else(|| text.split_once(':'))
        .ok_or_else(bad)?;
    let a: f64 = a.trim().parse().map_err(|_| bad())?;
    let b: f64 = b.trim().parse().map_err(|_| bad())?;
    Ok((a, b))
}

/// Runs `sqdm tune`; returns what it prints on stdout.
pub fn run_tune(a: &TuneArgs) -> Result<String, TuneError> {
    if !(a.pll_omega.is_finite() && a.pll_omega > 0.0) {
        return Err(TuneError::Invalid(format!(
            "--pll-omega {}: must be a positive rate in s⁻¹",
            a.pll_omega
        )));
    }
    crate::cli::check_sample_period(a.ts, crate::cli::HOST_TS_RANGE).map_err(TuneError::Invalid)?;
    if a.noise_asd == Some(0.0) {
        return Err(TuneError::Invalid(
            "--noise-asd 0: tune derives the controller for a noise level, so it must be positive (e.g. 3e-3)".into(),
        ));
    }
    if let Some(s) = a.noise_sigma {
        if !(s.is_finite() && s > 0.0) {
            return Err(TuneError::Invalid(format!(
                "--noise-sigma {s}: must be a positive number of Hz"
            )));
        }
    }
    if a.synthetic {
        let sweep_only = [
            ("--column", a.column.is_some()),
            ("--bwd", a.bwd),
            ("--format", a.format.is_some()),
        ];
        if let Some((flag, _)) = sweep_only.iter().find(|(_, given)| *given) {
            return Err(TuneError::Invalid(format!(
                "{flag} applies to a measured --sweep FILE only"
            )));
        }
    }
    if !a.synthetic {
        let synthetic_only = [
            ("--seed", a.seed.is_some()),
            ("--write-sweep", a.write_sweep.is_some()),
            ("--range", a.range.is_some()),
            ("--points", a.points.is_some()),
        ];
        if let Some((flag, _)) = synthetic_only.iter().find(|(_, given)| *given) {
            return Err(TuneError::Invalid(format!(
                "{flag} applies to --synthetic sweeps only"
            )));
        }
    }
    let mut notes = String::new();
    let mut sweep_meta: Option<SpectrumMeta> = None;
    let (points, name, lag) = if a.synthetic {
        let range = match &a.range {
            Some(r) => parse_range(r)?,
            None => (-1.8, 4.8),
        };
        let dwell = sweep_dwell(a.dwell.unwrap_or(0.5));
        let plant = PlantParams {
            pll_omega: a.pll_omega as f32,
            noise_sigma: match a.noise_asd {
                Some(asd) => noise_sigma_for_asd(asd as f32, SWEEP_TS as f32),
                None => a.noise_sigma.unwrap_or(0.03) as f32,
            },
            ..PlantParams::paper()
        };
        let seed = a.seed.unwrap_or(1);
        let pts = synthetic_sweep(
            &SpectrumParams::paper(),
            SpectrumParams::paper_positions(),
            range,
            a.points.unwrap_or(3301),
            dwell,
            &plant,
            seed,
        )?;
        let _ = writeln!(
            notes,
            "synthetic sweep: Tab. I spectrum, V⁻ = −1.3 V, V⁺ = 4.3 V, {} points over {} … {} V, \
             dwell {} s, ω_PLL = {} s⁻¹, σ = {} Hz, seed {seed}",
            pts.len(),
            range.0,
            range.1,
            dwell,
            plant.pll_omega,
            plant.noise_sigma
        );
        if let Some(path) = &a.write_sweep {
            write_sweep(path, &pts)?;
            let _ = writeln!(notes, "sweep written to {}", path.display());
        }
        (
            pts,
            "synthetic".to_string(),
            FitOptions::lag_of(a.pll_omega, dwell),
        )
    } else {
        let Some(path) = &a.sweep else {
            return Err(TuneError::Invalid(
                "give --sweep FILE or --synthetic".into(),
            ));
        };
        let opts = SpectrumOptions {
            column: a.column.clone(),
            backward: a.bwd,
            format: a.format,
        };
        let data = read_sweep_with(path, &opts)?;
        let _ = writeln!(
            notes,
            "sweep: {}, {} points, Vb from {:?}, Δf from {:?}{}",
            data.meta.format,
            data.points.len(),
            data.meta.bias_column,
            data.meta.column,
            if data.meta.backward {
                " (backward, in measurement order)"
            } else {
                ""
            }
        );
        sweep_meta = Some(data.meta);
        let pts = data.points;
        let lag = a.dwell.map_or(0.0, |d| FitOptions::lag_of(a.pll_omega, d));
        (pts, path.display().to_string(), lag)
    };
    let opts = TuneOptions {
        fit: FitOptions {
            noise_sigma: a.noise_sigma,
            lag,
            only: a.dip.map(|d| match d {
                DipArg::Neg => Dip::Negative,
                DipArg::Pos => Dip::Positive,
            }),
            ..FitOptions::default()
        },
        derive: DeriveOptions {
            pll_omega: a.pll_omega,
            ts: a.ts,
            noise_sigma: a
                .noise_asd
                .map(|asd| f64::from(noise_sigma_for_asd(asd as f32, a.ts as f32)))
                .or(a.noise_sigma),
            ..DeriveOptions::default()
        },
    };
    let report = tune(&points, &opts, &name)?;
    if let Some(path) = &a.plot {
        plot_fit(path, &points, &report.fit)?;
        let _ = writeln!(notes, "figure written to {}", path.display());
    }
    if let Some(path) = &a.write_params {
        let text = serde_json::to_string_pretty(&report.derived.params)
            .map_err(|e| TuneError::Io(e.to_string()))?;
        std::fs::write(path, text + "\n")
            .map_err(|e| TuneError::Io(format!("{}: {e}", path.display())))?;
        let _ = writeln!(notes, "parameter set written to {}", path.display());
    }
    if a.json {
        let mut j = report.to_json();
        if let (Some(m), Value::Object(o)) = (&sweep_meta, &mut j) {
            o.insert(
                "sweep".into(),
                json!({"file": m.file, "format": m.format, "bias_column": m.bias_column,
                       "column": m.column, "backward": m.backward}),
            );
        }
        let text = serde_json::to_string_pretty(&j).map_err(|e| TuneError::Io(e.to_string()))?;
        Ok(text + "\n")
    } else {
        Ok(format!("{notes}{}", report.to_text()))
    }
}
