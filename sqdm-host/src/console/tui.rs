//! The tuning console (placeholder until the terminal UI lands).

use std::process::ExitCode;

use clap::Args;

use super::commands::PortArgs;
use crate::link::Pace;

/// Options of `sqdm console`.
#[derive(Args, Debug, Clone)]
pub struct ConsoleArgs {
    /// Serial device or tcp://HOST:PORT of the board.
    #[arg(long, required_unless_present = "emulated")]
    pub port: Option<String>,
    /// Run an emulated board in-process instead.
    #[arg(long)]
    pub emulated: bool,
    /// Pace of the in-process emulated board.
    #[arg(long, default_value = "real")]
    pub pace: Pace,
    /// Pixels per line of the in-process emulated board.
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
}

impl ConsoleArgs {
    /// The port options for a real board.
    pub fn port_args(&self, port: &str) -> PortArgs {
        PortArgs {
            port: port.to_string(),
            baud: 115_200,
            timeout_ms: 300,
            retries: 3,
        }
    }
}

/// Runs `sqdm console`.
pub fn run_console(_a: ConsoleArgs) -> ExitCode {
    eprintln!("error: the console is not built yet");
    ExitCode::FAILURE
}
