//! sqdm-host: simulator, emulated board, serial client and tuning console.
#![forbid(unsafe_code)]
pub mod cli;
pub mod console;
pub mod grid;
pub mod io;
pub mod json;
pub mod laws;
pub mod link;
pub mod params;
pub mod progress;
pub mod sim;
pub mod tune;
