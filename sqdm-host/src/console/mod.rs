//! The tuning console and what `sqdm potential` computes.
//!
//! * [`tui`]: `sqdm console`, the terminal UI (a captured screen is in
//!   `sqdm-host/docs/console.txt`).
//! * [`mod@potential`]: Φ* from recorded dip images, scored against the truth.
//!
//! The command-line side (`sqdm ctl`, `sqdm emulate`, the options) is in
//! [`crate::cli`].

pub mod potential;
pub mod tui;

pub use potential::{potential, potential_with, PotentialOptions, PotentialOutcome};
pub use tui::Console;
