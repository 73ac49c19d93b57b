//! The tuning console and the scriptable commands.
//!
//! * [`commands`]: `sqdm emulate`, `sqdm ctl …` (one-shot, JSON on
//!   stdout) and `sqdm potential`.
//! * [`tui`]: `sqdm console`, the terminal UI (a captured screen is in
//!   `sqdm-host/docs/console.txt`).

pub mod commands;
pub mod tui;

pub use commands::potential;
pub use commands::{
    run_ctl, run_emulate, run_potential, CtlArgs, CtlCommand, EmulateArgs, PotentialArgs,
};
pub use tui::{run_console, Console, ConsoleArgs};
