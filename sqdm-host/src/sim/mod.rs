//! The scan simulator: the paper's Sec. IV as a library.
//!
//! * [`sample`]: built-in samples (Φ* from dipoles above a metal) and the
//!   dip maps that produce them;
//! * [`map`]: the dip map under the tip (nearest or interpolated);
//! * [`scan`]: the scan of one dip map through sqdm-hal's sample loop on the
//!   emulated microscope, as a board runs it;
//! * [`image`]: per-pass maps to the image of a dip (one rule for every tool);
//! * [`run`]: whole simulations (both dips, any law, Φ* images);
//! * [`metrics`]: MSE, PSNR, error extremes;
//! * [`register`]: the shift between two maps scanned one after the other;
//! * [`output`]: PNG figures, `.npy`/`.gsf` maps and `report.json`.

pub mod experiments;
pub mod image;
pub mod map;
pub mod metrics;
pub mod output;
pub mod register;
pub mod run;
pub mod sample;
pub mod scan;

use sqdm_core::ParamError;

/// Why a simulation could not run.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// A controller or plant parameter was rejected by sqdm-core.
    #[error("invalid parameter: {0}")]
    Param(ParamError),
    /// A configuration or input problem, described.
    #[error("{0}")]
    Invalid(String),
    /// Reading or writing a file failed.
    #[error("{0}")]
    Io(String),
}

impl From<ParamError> for SimError {
    fn from(e: ParamError) -> Self {
        SimError::Param(e)
    }
}
