//! The line recorder: pixel means of the image bias over each completed
//! pass ([`PassRecorder`]), the last `L` passes kept.

use crate::recorder::{PassImage, PassRecorder};
use sqdm_core::Direction;

/// The last `L` completed passes, `N` pixels each (pixel means of the
/// image bias Vb over the samples whose measured x fell in the pixel).
#[derive(Clone, Debug)]
pub(super) struct LineStore<const N: usize, const L: usize> {
    ring: [PassImage<N>; L],
    pub(super) completed: u32,
    recording: PassRecorder<N>,
}

impl<const N: usize, const L: usize> LineStore<N, L> {
    pub(super) fn new() -> Self {
        Self {
            ring: [PassImage::EMPTY; L],
            completed: 0,
            recording: PassRecorder::IDLE,
        }
    }

    /// Forgets every line in O(1): slots are only readable for passes
    /// completed since, all of which overwrote their slot.
    pub(super) fn reset(&mut self) {
        self.completed = 0;
        self.recording = PassRecorder::IDLE;
    }

    pub(super) fn oldest(&self) -> u32 {
        let kept = u32::try_from(L).unwrap_or(u32::MAX);
        self.completed.saturating_sub(kept)
    }

    pub(super) fn begin(
        &mut self,
        pass: u32,
        direction: Direction,
        x_start: f32,
        x_end: f32,
        bins: u16,
    ) {
        self.finish();
        self.recording.begin(pass, direction, x_start, x_end, bins);
    }

    pub(super) fn record(&mut self, x: f32, y: f32, vb: f32) {
        self.recording.record(x, y, vb);
    }

    /// A sample of the pass under way the loop did not measure.
    pub(super) fn interrupt(&mut self) {
        self.recording.interrupt();
    }

    /// Closes the pass being recorded (if any) into the ring.
    pub(super) fn finish(&mut self) {
        let Some(pass) = self.recording.pass() else {
            return;
        };
        // Passes are completed in order; a pass that starts out of order
        // (after an arm) restarts the numbering.
        self.completed = pass.saturating_add(1).max(self.completed);
        if let Some(slot) = self.ring.get_mut(pass as usize % L.max(1)) {
            self.recording.finish(slot);
        }
    }

    pub(super) fn get(&self, pass: u32) -> Option<&PassImage<N>> {
        if pass >= self.completed || pass < self.oldest() {
            return None;
        }
        self.ring
            .get(pass as usize % L.max(1))
            .filter(|l| l.pass == pass)
    }
}
