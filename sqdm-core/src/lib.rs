#![doc = include_str!("../README.md")]
#![no_std]
#![forbid(unsafe_code)]
// Nothing in the core may panic: no unwrap/expect/panic outside tests.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod command;
pub mod dither;
pub mod error;
pub mod esc;
pub mod exp;
pub mod feedforward;
pub mod filter;
pub mod fx;
pub mod law;
pub mod noise;
pub mod num;
pub mod plant;
pub mod potential;
pub mod predictor;
#[cfg(feature = "probe")]
pub mod probe;
pub mod spectrum;
pub mod stc;
pub mod tracker;
pub mod twodof;

pub use command::{Command, LoopView};
pub use error::{Guideline, Guidelines, ParamError, Problem};
pub use esc::{Esc, EscParams, EscState, GainCompensation};
pub use feedforward::{
    Direction, Feedforward, FeedforwardParams, FeedforwardSource, FeedforwardState, PredictCache,
    RateCache,
};
pub use filter::FirstOrder;
pub use fx::Fx;
pub use law::{Feedback, FeedbackParams, FeedbackState, ImageReference, LawStep, OperatingPoint};
pub use num::Real;
pub use plant::{Plant, PlantParams};
pub use potential::PotentialReference;
pub use spectrum::{Dip, DipPositions, Spectrum, SpectrumModel, SpectrumParams};
pub use stc::{Stc, StcParams, StcReference};
pub use tracker::{AdaptiveBandwidth, Tracker, TrackerParams, TrackerState};
pub use twodof::{ControllerParams, Faults, LimitParams, Output, Status, TwoDof, TwoDofState};
