//! The spectrum sweep the sample interrupt steps (procedure step 1).

use crate::protocol::messages::{SweepPoint, SweepRequest, SweepState, SweepStatus};

use super::SWEEP_CAPACITY;

#[derive(Clone, Copy, Debug, PartialEq)]
pub(super) enum Phase {
    /// Write point `index` at the end of this tick.
    Write,
    /// Point written; discard `wait` more samples, then average.
    Measure {
        wait: u16,
        seen: u16,
        got: u16,
        sum: f32,
    },
}

#[derive(Clone, Debug)]
pub(super) struct Sweep {
    pub(super) state: SweepState,
    pub(super) request: SweepRequest,
    pub(super) points: [SweepPoint; SWEEP_CAPACITY],
    pub(super) done: u16,
    pub(super) vb: f32,
    pub(super) phase: Phase,
    pub(super) generation: u32,
}

impl Sweep {
    pub(super) fn new() -> Self {
        Self {
            state: SweepState::None,
            request: SweepRequest {
                from: 0.0,
                to: 0.0,
                points: 0,
                settle: 0,
                average: 1,
            },
            points: [SweepPoint {
                index: 0,
                vb: f32::NAN,
                delta_f: f32::NAN,
            }; SWEEP_CAPACITY],
            done: 0,
            vb: f32::NAN,
            phase: Phase::Write,
            generation: 0,
        }
    }

    pub(super) fn status(&self) -> SweepStatus {
        SweepStatus {
            state: self.state,
            done: self.done,
            total: self.request.points,
        }
    }

    pub(super) fn target(&self, index: u16) -> f32 {
        let r = &self.request;
        let last = f32::from(r.points.saturating_sub(1).max(1));
        r.from + (r.to - r.from) * (f32::from(index) / last)
    }
}
