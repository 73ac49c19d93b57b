//! The board side: [`Core`] (what the sample interrupt owns) and
//! [`Handler`] (the link, in the main context).
//!
//! ```text
//! sample interrupt (every Ts)            main context (whenever bytes arrive)
//!   Core::tick(fe, deadline)               Handler::receive(bytes, lock, send)
//!     SampleLoop::tick                       FrameDecoder → Request
//!     sweep step (loop not running)          validate: TwoDof::new(...)   ← outside the lock
//!     line recorder (pixel means of Vb)      lock(|core| swap / start / read status)  ← µs
//!     telemetry ring: push or count drop     encode Response → send
//!                                          Handler::poll(lock, send)
//!                                            lock(|core| pop ≤ 12 samples) → Event frames
//! ```
//!
//! * The interrupt never parses, validates or waits: a request is decoded
//!   and its parameters built and checked by sqdm-core's constructors in
//!   the main context; only the finished [`TwoDof`](sqdm_core::TwoDof) is handed over, by
//!   [`SampleLoop::swap`](crate::sample_loop::SampleLoop::swap) inside one short critical section ([`Lock`]).
//!   A rejected set leaves the running loop untouched.
//! * Telemetry is a bounded ring filled by the tick; when the link is
//!   slower than the loop the tick **drops** the sample and counts it
//!   ([`TelemetryStatus::dropped`](super::TelemetryStatus::dropped)), it never waits.
//! * Both sides are `no_std`, allocation-free and panic-free.

mod core;
mod handler;
mod lines;
mod sweep;

pub use self::core::Core;
pub use handler::{board, Handler, EVENTS_PER_POLL};

/// Telemetry ring capacity, samples.
pub const TELEMETRY_RING: usize = 256;
/// Sweep capacity, points.
pub const SWEEP_CAPACITY: usize = 256;

/// Short exclusive access to the [`Core`] shared with the sample
/// interrupt: a critical section on the firmware, a mutex on the host.
pub trait Lock<C> {
    /// Runs `f` with the core locked (keep `f` short: the sample interrupt
    /// waits for it).
    fn with<R>(&mut self, f: impl FnOnce(&mut C) -> R) -> R;
}

/// Direct access (single-threaded tests, or a caller that already holds
/// the lock).
impl<C> Lock<C> for &mut C {
    fn with<R>(&mut self, f: impl FnOnce(&mut C) -> R) -> R {
        f(self)
    }
}
