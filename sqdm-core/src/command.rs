//! The interface between a feedback law and the 2DOF loop that runs it:
//! what a law sees of the loop at a sample ([`LoopView`]) and what it asks
//! the loop to do with its integrator ([`Command`]).
//!
//! A module of its own so the laws ([`crate::law`], [`crate::tracker`])
//! and the loop ([`crate::twodof`]) both depend on it and not on each
//! other.

/// What the 2DOF loop is to do with its feedback integrator this sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Command<T> {
    /// Add this increment, V (the ordinary feedback step).
    Add(T),
    /// Keep the integrator (the law holds the bias).
    Hold,
    /// Move the bias to this value, V, through the slew limit.
    MoveTo(T),
    /// The law cannot find its dip and is to stop: hold the bias and
    /// latch [`Faults::DIP_LOST`](crate::Faults::DIP_LOST) (until resumed
    /// or relocked).
    Lost,
}

/// The loop as a law sees it at a sample.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LoopView<T> {
    /// The image bias Vb after the previous sample, V.
    pub vb: T,
    /// The bias the DAC held during the last period (Vb_mod), V.
    pub vb_written: T,
    /// The slew limit per sample, V.
    pub max_step: T,
    /// The output clamp, V.
    pub vb_min: T,
    /// The output clamp, V.
    pub vb_max: T,
    /// How fast the feedforward's line changes here, V per sample
    /// ([`Feedforward::rate_at`](crate::Feedforward::rate_at); zero without
    /// a feedforward in use, or for a law that does not ask for it).
    pub predicted_rate: T,
    /// The feedforward learns the law's on-point bias
    /// ([`crate::law::LawStep::on_point`]): a law computes it only then.
    pub on_point: bool,
}
