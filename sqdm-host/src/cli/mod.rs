//! The `sqdm` command line. Every clap type of the project lives in this
//! module; the library modules take plain options. The binary
//! (`src/bin/sqdm.rs`) only calls [`main`].
//!
//! * [`simulate`]: `sqdm demo`, `simulate`, `experiment`;
//! * [`board`]: `sqdm emulate`, `ctl`, `console`, `potential`;
//! * [`pil`]: `sqdm pil`;
//! * here: the command tree and the helpers the subcommands share
//!   (durations, named choices, map loading, progress bars).

pub mod board;
pub mod grid;
pub mod pil;
pub mod simulate;
pub mod tune;

use crate::io::{read_csv, read_npy, Map2};
use crate::sim::sample::Sample;
use crate::sim::SimError;
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use std::path::Path;
use std::process::ExitCode;

/// Scanning quantum dot microscopy: simulate, tune and drive the control loop.
#[derive(Parser)]
#[command(name = "sqdm", version, about)]
pub struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Short demonstration of the core loop: every feedback law acquires
    /// both dips of the paper's spectrum (Tab. I) from 0.5 dip widths away.
    Demo,
    /// Simulate whole scans (Sec. IV): dip maps, Φ* images, MSE/PSNR.
    Simulate(simulate::SimulateArgs),
    /// Run one of the paper's experiments (or all), writing PNG and JSON.
    Experiment(simulate::ExperimentArgs),
    /// Run an emulated board (controller, plant and scan) on a pseudo-terminal or TCP port.
    Emulate(board::EmulateArgs),
    /// One-shot board commands that print JSON (status, get, set, sweep, start, stop, record, …).
    Ctl(board::CtlArgs),
    /// The tuning console: live plots, sweep view, parameter editing.
    Console(board::ConsoleArgs),
    /// Φ* image from recorded V⁻ and V⁺ images (eq. SQDM), scored against a truth.
    Potential(board::PotentialArgs),
    /// Processor in the loop: the controller on QEMU's emulated Cortex-M,
    /// the microscope here, every sample over the emulated UART; compared
    /// with the simulator's run of the same scan, with the UART's throughput.
    Pil(pil::PilArgs),
    /// Fit the spectrum model to a Δf(Vb) sweep and derive every controller
    /// parameter (ESC, STC) from it.
    Tune(tune::TuneArgs),
    /// Fit every pixel of a grid spectroscopy file (Nanonis .3ds) and write
    /// V∓ and Φ* maps (.npy, .gsf, .png) with report.json.
    Grid(grid::GridArgs),
}

/// Parses the command line and runs the command; the process's exit code.
pub fn main() -> ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo => simulate::demo(),
        Command::Simulate(a) => simulate::simulate_cmd(a),
        Command::Experiment(a) => simulate::experiment_cmd(a),
        Command::Emulate(a) => return board::run_emulate(a),
        Command::Ctl(a) => return board::run_ctl(a),
        Command::Console(a) => return board::run_console(a),
        Command::Potential(a) => return board::run_potential(a),
        Command::Pil(a) => return pil::run_pil_cmd(a),
        Command::Grid(a) => return grid::run_grid_cmd(a),
        Command::Tune(a) => tune::run_tune(&a)
            .map(|text| print!("{text}"))
            .map_err(|e| SimError::Invalid(e.to_string())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// A clap value parser for a named choice: the listed `names` (shown in
/// `--help` and in the error), parsed with the type's `FromStr`.
pub fn choice<T>(names: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: std::str::FromStr<Err = String> + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(names).try_map(|s: String| s.parse::<T>())
}

/// Parses a duration such as `2h`, `30min`, `1.5h`, `90s`, `5ms`, `50us`
/// into seconds.
pub fn parse_duration(text: &str) -> Result<f64, String> {
    let t = text.trim();
    let split = t
        .find(|c: char| !(c.is_ascii_digit() || c == '.' || c == 'e' || c == '-' || c == '+'))
        .unwrap_or(t.len());
    let (num, unit) = t.split_at(split);
    let value: f64 = num.parse().map_err(|_| {
        format!("{text:?}: expected a number followed by a unit (h, min, s, ms, us)")
    })?;
    let scale = match unit.trim() {
        "h" => 3600.0,
        "min" | "m" => 60.0,
        "s" | "" => 1.0,
        "ms" => 1e-3,
        "us" | "µs" => 1e-6,
        other => {
            return Err(format!(
                "{text:?}: unknown unit {other:?} (use h, min, s, ms, us)"
            ))
        }
    };
    let seconds = value * scale;
    if !(seconds.is_finite() && seconds > 0.0) {
        return Err(format!("{text:?}: must be a positive duration"));
    }
    Ok(seconds)
}

/// Reads a map from `.csv` or `.npy` (by extension) for a scan of side
/// `size_angstrom` along x; the y size follows from the pixel pitch.
pub fn read_map(path: &Path, size_angstrom: f64) -> Result<Map2, SimError> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let x_m = size_angstrom * 1e-10;
    let map = match ext.as_str() {
        "csv" => read_csv(path, x_m, x_m).map_err(|e| SimError::Io(e.to_string()))?,
        "npy" => read_npy(path, x_m, x_m).map_err(|e| SimError::Io(e.to_string()))?,
        _ => {
            return Err(SimError::Io(format!(
                "{}: unknown map format (use .csv or .npy)",
                path.display()
            )))
        }
    };
    if let Some(i) = map.data().iter().position(|v| !v.is_finite()) {
        let (x, y) = (i % map.width(), i / map.width());
        return Err(SimError::Io(format!(
            "{}: pixel (x, y) = ({x}, {y}) is {}: a dip map must be finite everywhere \
             (fill failed fits, e.g. with `sqdm grid --fill nearest`)",
            path.display(),
            map.data()[i]
        )));
    }
    let y_m = x_m * map.height() as f64 / map.width() as f64;
    map.with_real_size(x_m, y_m)
        .map_err(|e| SimError::Io(format!("{}: {e}", path.display())))
}

/// A user sample from two dip maps of the same shape.
pub fn user_sample(vneg: &Path, vpos: &Path, size_angstrom: f64) -> Result<Sample, SimError> {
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

/// A progress bar over `total` samples (hidden when stderr is not a terminal).
pub fn progress_bar(total: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(total);
    if let Ok(style) = ProgressStyle::with_template(
        "{msg:>12} [{bar:40}] {percent:>3}% {human_pos}/{human_len} samples, eta {eta}",
    ) {
        bar.set_style(style.progress_chars("=> "));
    }
    bar.set_message(what.to_string());
    bar
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations() {
        assert_eq!(parse_duration("2h"), Ok(7200.0));
        assert_eq!(parse_duration("30min"), Ok(1800.0));
        assert_eq!(parse_duration("1.5h"), Ok(5400.0));
        assert_eq!(parse_duration("5ms"), Ok(0.005));
        assert!((parse_duration("50us").unwrap() - 50e-6).abs() < 1e-18);
        assert_eq!(parse_duration("90"), Ok(90.0));
        assert!(parse_duration("2 fortnights").is_err());
        assert!(parse_duration("-1h").is_err());
        assert!(parse_duration("h").is_err());
    }
}
