//! `sqdm grid`: the command-line options and runner (the library logic is
//! in [`crate::grid`]).

use super::choice;
use crate::grid::{
    fit_grid, synthetic_grid, write_outputs, write_synthetic, Fill, GridError, GridFitOptions,
    SyntheticOptions,
};
use crate::io::grid3ds::read_3ds;
use crate::progress::progress_bar;
use crate::sim::sample::BuiltIn;
use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

/// `--fill` choices.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
#[value(rename_all = "lower")]
pub enum FillArg {
    /// Leave failed pixels NaN (counted in report.json).
    None,
    /// Fill failed pixels from their nearest fitted neighbours (counted and
    /// listed in report.json).
    Nearest,
}

/// Options of `sqdm grid`.
#[derive(clap::Args, Debug, Clone)]
pub struct GridArgs {
    /// Nanonis grid spectroscopy file (.3ds).
    #[arg(
        value_name = "FILE.3ds",
        required_unless_present = "synthetic",
        conflicts_with = "synthetic"
    )]
    pub file: Option<PathBuf>,
    /// Output directory (maps as .npy, .gsf, .png and report.json).
    #[arg(long, value_name = "DIR")]
    pub out: PathBuf,
    /// The Δf channel [default: "OC M1 Freq. Shift (Hz)", its `[AVG]`
    /// variant if present].
    #[arg(long, value_name = "NAME")]
    pub column: Option<String>,
    /// Fit the backward channel (`[bwd]`).
    #[arg(long)]
    pub bwd: bool,
    /// Noise σ of Δf, Hz [default: estimated per pixel].
    #[arg(long)]
    pub noise_sigma: Option<f64>,
    /// What to do with pixels whose fit failed.
    #[arg(long, value_enum, default_value_t = FillArg::None)]
    pub fill: FillArg,
    /// Worker threads [default: all cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Make a synthetic .3ds from a built-in sample (written to
    /// DIR/synthetic.3ds with its truth maps), then fit it.
    #[arg(long)]
    pub synthetic: bool,
    /// Synthetic: pixels per side [default: 16].
    #[arg(long)]
    pub pixels: Option<usize>,
    /// Synthetic: bias points per spectrum [default: 1400].
    #[arg(long)]
    pub points: Option<usize>,
    /// Synthetic: white noise σ of Δf, Hz [default: 0.03].
    #[arg(long)]
    pub noise: Option<f64>,
    /// Synthetic: noise seed [default: 1].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Synthetic: the sample [default: island].
    #[arg(long, value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
    pub sample: Option<BuiltIn>,
    /// Synthetic: bias range `LO,HI` in V [default: -1.6,4.6].
    #[arg(long, value_name = "LO,HI", allow_hyphen_values = true)]
    pub range: Option<String>,
}

fn invalid(m: impl Into<String>) -> GridError {
    GridError::Invalid(m.into())
}

fn parse_range(text: &str) -> Result<(f64, f64), GridError> {
    let bad = || {
        invalid(format!(
            "--range {text:?}: expected LO,HI in volts, e.g. -1.6,4.6"
        ))
    };
    let (a, b) = text.split_once(',').ok_or_else(bad)?;
    let a: f64 = a.trim().parse().map_err(|_| bad())?;
    let b: f64 = b.trim().parse().map_err(|_| bad())?;
    let lim = crate::io::spectrum::VB_LIMIT;
    if !(a.is_finite() && b.is_finite() && a != b && a.abs() <= lim && b.abs() <= lim) {
        return Err(invalid(format!(
            "--range {text:?}: need two different voltages within -{lim} … {lim} V"
        )));
    }
    Ok((a, b))
}

/// Checks every option before any work; returns the synthetic options (if
/// `--synthetic`) and the fit options.
pub fn check_args(a: &GridArgs) -> Result<(Option<SyntheticOptions>, GridFitOptions), GridError> {
    if a.out.is_file() {
        return Err(invalid(format!(
            "--out {}: is a file; give a directory",
            a.out.display()
        )));
    }
    if let Some(s) = a.noise_sigma {
        if !(s.is_finite() && s > 0.0 && s <= 1e3) {
            return Err(invalid(format!(
                "--noise-sigma {s}: must be a positive number of Hz, at most 1000"
            )));
        }
    }
    if let Some(t) = a.threads {
        if !(1..=1024).contains(&t) {
            return Err(invalid(format!("--threads {t}: must lie in 1..=1024")));
        }
    }
    let synthetic_only = [
        ("--pixels", a.pixels.is_some()),
        ("--points", a.points.is_some()),
        ("--noise", a.noise.is_some()),
        ("--seed", a.seed.is_some()),
        ("--sample", a.sample.is_some()),
        ("--range", a.range.is_some()),
    ];
    let fit = GridFitOptions {
        column: a.column.clone(),
        backward: a.bwd,
        noise_sigma: a.noise_sigma,
        fill: match a.fill {
            FillArg::None => Fill::None,
            FillArg::Nearest => Fill::Nearest,
        },
        ..GridFitOptions::default()
    };
    if !a.synthetic {
        if let Some((flag, _)) = synthetic_only.iter().find(|(_, given)| *given) {
            return Err(invalid(format!("{flag} applies to --synthetic grids only")));
        }
        return Ok((None, fit));
    }
    let d = SyntheticOptions::default();
    let pixels = a.pixels.unwrap_or(d.pixels);
    if !(2..=256).contains(&pixels) {
        return Err(invalid(format!("--pixels {pixels}: must lie in 2..=256")));
    }
    let points = a.points.unwrap_or(d.points);
    if !(12..=100_000).contains(&points) {
        return Err(invalid(format!(
            "--points {points}: must lie in 12..=100000 (the fit needs at least 12)"
        )));
    }
    let noise = a.noise.unwrap_or(d.noise_sigma);
    if !(noise.is_finite() && (0.0..=10.0).contains(&noise)) {
        return Err(invalid(format!("--noise {noise}: must lie in 0 … 10 Hz")));
    }
    let range = match &a.range {
        Some(r) => parse_range(r)?,
        None => d.range,
    };
    Ok((
        Some(SyntheticOptions {
            pixels,
            points,
            noise_sigma: noise,
            seed: a.seed.unwrap_or(d.seed),
            sample: a.sample.unwrap_or(d.sample),
            range,
            ..d
        }),
        fit,
    ))
}

/// Runs `sqdm grid`; returns what it prints on stdout.
pub fn run_grid(a: &GridArgs) -> Result<String, GridError> {
    let (synthetic, opts) = check_args(a)?;
    let mut out = String::new();
    let file = match (&synthetic, &a.file) {
        (Some(s), _) => {
            let (g, truth) = synthetic_grid(s)?;
            let path = write_synthetic(&a.out, &g, &truth)?;
            let _ = writeln!(
                out,
                "synthetic grid: sample {:?}, {}×{} pixels, {} points over {} … {} V, σ = {} Hz, seed {} → {}",
                s.sample,
                s.pixels,
                s.pixels,
                s.points,
                s.range.0,
                s.range.1,
                s.noise_sigma,
                s.seed,
                path.display()
            );
            path
        }
        (None, Some(f)) => f.clone(),
        (None, None) => return Err(invalid("give FILE.3ds or --synthetic")),
    };
    let g = read_3ds(&file)?;
    crate::grid::check_grid(&file, &g, &opts)?;
    let bar = progress_bar((g.nx * g.ny) as u64, "fitting");
    // The shared bar counts samples; this one counts pixels.
    if let Ok(style) = indicatif::ProgressStyle::with_template(
        "{msg:>12} [{bar:40}] {percent:>3}% {human_pos}/{human_len} pixels, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    let run = || fit_grid(&file, &g, &opts, &|n| bar.inc(n));
    let fit = match a.threads {
        Some(t) => rayon::ThreadPoolBuilder::new()
            .num_threads(t)
            .build()
            .map_err(|e| invalid(format!("--threads {t}: {e}")))?
            .install(run)?,
        None => run()?,
    };
    bar.finish_and_clear();
    let files = write_outputs(&a.out, &file, &g, &fit, &opts)?;
    let px = fit.pixels();
    let _ = writeln!(
        out,
        "grid {}: {}×{} pixels, {} points, Δf from {:?}",
        file.display(),
        g.nx,
        g.ny,
        g.points,
        fit.channel
    );
    let _ = writeln!(
        out,
        "fitted {px} pixels in {:.2} s on {} thread{}: {:.2} ms per pixel (wall), {:.2} ms fit time per pixel",
        fit.wall_s,
        fit.threads,
        if fit.threads == 1 { "" } else { "s" },
        1e3 * fit.wall_s / px.max(1) as f64,
        1e3 * fit.fit_cpu_s / px.max(1) as f64
    );
    let _ = writeln!(
        out,
        "failed: {} pixels (V⁻ {}, V⁺ {}), NaN in the maps{}",
        fit.failed.len(),
        fit.failed_count("neg"),
        fit.failed_count("pos"),
        if opts.fill == Fill::Nearest {
            format!(
                "; {} map pixels filled from their nearest neighbours",
                fit.filled.len()
            )
        } else {
            String::new()
        }
    );
    let _ = writeln!(out, "{} files written to {}", files.len(), a.out.display());
    Ok(out)
}

/// Runs `sqdm grid` as the binary does: prints the summary, or `error: …`
/// on stderr with a failure status.
pub fn run_grid_cmd(a: GridArgs) -> ExitCode {
    match run_grid(&a) {
        Ok(text) => {
            super::out(&text);
            ExitCode::SUCCESS
        }
        Err(e) => {
            super::error(&e);
            ExitCode::FAILURE
        }
    }
}
