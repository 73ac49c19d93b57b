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

use crate::sim::SimError;
use clap::builder::{PossibleValuesParser, TypedValueParser};
use clap::{Parser, Subcommand};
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

/// Exit code of a command-line usage error (clap's convention), except
/// under `sqdm ctl`, where 2 means "the board refused" ([`CTL_USAGE`]).
pub const USAGE: u8 = 2;
/// Exit code of a command-line usage error under `sqdm ctl` (an unknown
/// flag, a missing value; `sqdm-host/docs/link.md` lists every code).
pub const CTL_USAGE: u8 = 4;

/// Parses the command line and runs the command; the process's exit code.
///
/// Output ends quietly when stdout is closed early (`sqdm … | head -1`):
/// see [`out`].
pub fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let usage = !matches!(
                e.kind(),
                clap::error::ErrorKind::DisplayHelp
                    | clap::error::ErrorKind::DisplayVersion
                    | clap::error::ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
            );
            // Help goes to stdout (a closed pipe ends quietly), errors to stderr.
            let _ = e.print();
            if !usage {
                return ExitCode::SUCCESS;
            }
            let ctl = std::env::args().nth(1).is_some_and(|a| a == "ctl");
            return ExitCode::from(if ctl { CTL_USAGE } else { USAGE });
        }
    };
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
            .map(|text| out(&text))
            .map_err(|e| SimError::Invalid(e.to_string())),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            error(&e);
            ExitCode::FAILURE
        }
    }
}

/// Writes `text` to stdout. A reader that closed the pipe (`| head -1`,
/// `| true`) ends the process quietly with exit status 0: what was asked
/// for has been done (files are written before the summary is printed),
/// and the reader wanted no more. Any other write error is reported on
/// stderr and exits 1.
pub fn out(text: &str) {
    use std::io::Write as _;
    let mut stdout = std::io::stdout().lock();
    let result = stdout
        .write_all(text.as_bytes())
        .and_then(|()| stdout.flush());
    match result {
        Ok(()) => {}
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => std::process::exit(0),
        Err(e) => {
            note(&format!("error: stdout: {e}"));
            std::process::exit(1);
        }
    }
}

/// [`out`] with a newline.
pub fn outln(text: &str) {
    out(&format!("{text}\n"));
}

/// Writes one line to stderr, ignoring failures (a closed stderr must not
/// end a run that is otherwise fine).
pub fn note(line: &str) {
    use std::io::Write as _;
    let _ = writeln!(std::io::stderr().lock(), "{line}");
}

/// `error: …` on stderr, one line.
pub fn error(e: &dyn std::fmt::Display) {
    note(&format!("error: {e}"));
}

/// A clap value parser for a named choice: the listed `names` (shown in
/// `--help` and in the error), parsed with the type's `FromStr`.
pub fn choice<T>(names: &'static [&'static str]) -> impl TypedValueParser<Value = T>
where
    T: std::str::FromStr<Err = String> + Clone + Send + Sync + 'static,
{
    PossibleValuesParser::new(names).try_map(|s: String| s.parse::<T>())
}

/// A feedforward source named on the command line (sqdm-core's
/// [`sqdm_core::FeedforwardSource`], by its parameter-file name).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct SourceArg(pub sqdm_core::FeedforwardSource);

impl SourceArg {
    /// The names, as in a parameter file's `feedforward_source`.
    pub const NAMES: [&'static str; 4] = {
        let t = crate::params::FEEDFORWARD_SOURCES;
        [t[0].0, t[1].0, t[2].0, t[3].0]
    };
}

impl std::str::FromStr for SourceArg {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        crate::params::feedforward_source_named(s)
            .map(Self)
            .ok_or_else(|| format!("{s:?}: use {}", Self::NAMES.join(", ")))
    }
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

/// Largest drift speed per axis `--drift` takes, Å/min (a scan of 600 Å
/// in 2 h moves 5 Å/min; thermal drift of a cold SPM is ≲ 1 Å/min).
pub const DRIFT_MAX_ANGSTROM_PER_MIN: f64 = 1000.0;

/// Parses `--drift VX,VY`: the sample's drift velocity under the tip,
/// Å/min, two finite numbers each within ±[`DRIFT_MAX_ANGSTROM_PER_MIN`];
/// the drift as the front end takes it (Å/s).
pub fn parse_drift(text: &str) -> Result<sqdm_hal::emulation::Drift, String> {
    let max = DRIFT_MAX_ANGSTROM_PER_MIN;
    let usage = format!("expected two numbers VX,VY in Å/min, each within ±{max}, e.g. 0.5,0.2");
    let parts: Vec<&str> = text.split(',').map(str::trim).collect();
    let [x, y] = parts.as_slice() else {
        return Err(usage);
    };
    let num = |s: &str| {
        s.parse::<f64>()
            .ok()
            .filter(|v| v.is_finite() && v.abs() <= max)
    };
    match (num(x), num(y)) {
        (Some(vx), Some(vy)) => Ok(sqdm_hal::emulation::Drift::per_minute(vx as f32, vy as f32)),
        _ => Err(usage),
    }
}

/// Largest `--noise-asd`, Hz/√Hz: 0.1 gives σ = 1 Hz per sample at 5 ms
/// and 10 Hz at 50 µs, already far beyond a working PLL.
pub const NOISE_ASD_MAX: f64 = 0.1;

/// Parses `--noise-asd`: the one-sided amplitude spectral density of the
/// Δf noise, Hz/√Hz, in [0, [`NOISE_ASD_MAX`]] (0: a noise-free plant).
pub fn parse_noise_asd(text: &str) -> Result<f64, String> {
    let v: f64 = text
        .trim()
        .parse()
        .map_err(|_| "expected a number of Hz/√Hz, e.g. 3e-3".to_string())?;
    if !(v.is_finite() && (0.0..=NOISE_ASD_MAX).contains(&v)) {
        return Err(format!(
            "must lie in [0, {NOISE_ASD_MAX}] Hz/√Hz (the paper's plant is 3e-3)"
        ));
    }
    Ok(v)
}

/// Checks a `--ts` sample period against `range` (s), before any work:
/// `--ts 1 h: must lie in 10 µs … 1 s`.
pub fn check_sample_period(ts: f64, range: (f64, f64)) -> Result<(), String> {
    use simulate::format_duration;
    if (range.0..=range.1).contains(&ts) {
        Ok(())
    } else {
        Err(format!(
            "--ts {}: must lie in {} … {}",
            format_duration(ts),
            format_duration(range.0),
            format_duration(range.1)
        ))
    }
}

/// `--ts` of a plant and loop on the host (simulate, tune): the core's
/// sample-period range, 10 µs … 1 s.
pub const HOST_TS_RANGE: (f64, f64) = (
    sqdm_core::filter::TS_RANGE.0 as f64,
    sqdm_core::filter::TS_RANGE.1 as f64,
);

/// `--ts` of the emulated board: 50 µs … 10 ms, the rates a DSP board
/// runs the loop at (and the tracker is tested at).
pub const BOARD_TS_RANGE: (f64, f64) = (50e-6, 10e-3);

pub use crate::progress::progress_bar;
pub use crate::sim::sample::{read_map, user_sample};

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
