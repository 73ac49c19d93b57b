//! Scan passes from the measured x: pure logic, no hardware.

use super::error::{finite, CalibrationError, CalibrationField};
use sqdm_core::Direction;

/// The line detector's hysteresis on the emulated boards, the simulator
/// and the firmware, Å: well above the emulated x noise (ADC quantisation,
/// 6 mÅ), well below a pixel.
pub const DEFAULT_HYSTERESIS_ANGSTROM: f32 = 0.5;

/// A new scan pass, reported by [`LineDetector::update`].
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PassStart {
    /// Direction of the pass that starts.
    pub direction: Direction,
    /// 0-based index of the pass (the first direction found is pass 0).
    pub index: u32,
    /// x where the pass began, Å: the turning point (the extreme x of the
    /// previous pass), or the first sample for pass 0. The detection
    /// itself happens later, once x has moved `hysteresis` away from it.
    pub from_angstrom: f32,
}

impl PassStart {
    /// Whether this pass begins a new scan line: by convention a line is
    /// a forward pass followed by its backward retrace.
    pub fn starts_line(&self) -> bool {
        self.direction == Direction::Forward
    }
}

/// Detects scan direction and pass transitions from the stream of measured
/// x positions (pure logic, no hardware).
///
/// A turn is declared only once x has moved back from the running extreme
/// of the current pass by **more than `hysteresis_angstrom`**; likewise
/// the first direction is declared once x has left the first sample by
/// more than that. So position noise of peak-to-peak amplitude below the
/// hysteresis never counts as a turn. Choose it a few times the x noise
/// (peak-to-peak, Å) and well below the scan line length; the cost is
/// that a turn is reported `hysteresis_angstrom` of travel late
/// ([`PassStart::from_angstrom`] gives the true turning point).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LineDetector {
    hysteresis_angstrom: f32,
    state: State,
    passes: u32,
}

#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
enum State {
    /// No finite sample yet.
    Empty,
    /// Direction unknown; first finite sample, Å.
    Undecided { start: f32 },
    /// Moving in `direction`; `extreme` is the furthest x reached in it, Å.
    Moving { direction: Direction, extreme: f32 },
}

impl LineDetector {
    /// A detector with the given hysteresis, Å. Errors: `NotFinite` or
    /// `NotPositive` naming `HysteresisAngstrom`.
    pub fn new(hysteresis_angstrom: f32) -> Result<Self, CalibrationError> {
        if finite(hysteresis_angstrom, CalibrationField::HysteresisAngstrom)? <= 0.0 {
            return Err(CalibrationError::NotPositive(
                CalibrationField::HysteresisAngstrom,
            ));
        }
        Ok(Self {
            hysteresis_angstrom,
            state: State::Empty,
            passes: 0,
        })
    }

    /// The hysteresis, Å.
    pub fn hysteresis_angstrom(&self) -> f32 {
        self.hysteresis_angstrom
    }

    /// Current direction, or `None` until the first pass is detected.
    pub fn direction(&self) -> Option<Direction> {
        match self.state {
            State::Moving { direction, .. } => Some(direction),
            State::Empty | State::Undecided { .. } => None,
        }
    }

    /// Number of passes started so far (0 until a direction is known).
    pub fn pass_count(&self) -> u32 {
        self.passes
    }

    /// Forgets all history (e.g. when a new frame is started elsewhere).
    pub fn reset(&mut self) {
        self.state = State::Empty;
        self.passes = 0;
    }

    /// Feeds one measured x sample, Å; returns the pass that starts with
    /// it, if any. Non-finite samples are ignored (they carry no position).
    #[inline]
    pub fn update(&mut self, x_angstrom: f32) -> Option<PassStart> {
        // The sample of almost every tick: moving, and either further along
        // (the new extreme) or not yet back by the hysteresis. An infinite
        // x is no position (NaN fails every comparison): it changes nothing.
        if let State::Moving { direction, extreme } = &mut self.state {
            // Further along, and finite: beyond a finite extreme, only the
            // infinity of that side remains to exclude.
            let (further, finite, retreat) = match direction {
                Direction::Forward => (
                    x_angstrom > *extreme,
                    x_angstrom < f32::INFINITY,
                    *extreme - x_angstrom,
                ),
                Direction::Backward => (
                    x_angstrom < *extreme,
                    x_angstrom > f32::NEG_INFINITY,
                    x_angstrom - *extreme,
                ),
            };
            if further {
                if finite {
                    *extreme = x_angstrom;
                }
                return None;
            }
            if retreat > self.hysteresis_angstrom {
                return self.update_other(x_angstrom);
            }
            return None;
        }
        self.update_other(x_angstrom)
    }

    /// [`Self::update`] at a turn, or before the first pass (out of line:
    /// a few samples per pass).
    #[cold]
    #[inline(never)]
    fn update_other(&mut self, x_angstrom: f32) -> Option<PassStart> {
        if !x_angstrom.is_finite() {
            return None;
        }
        let h = self.hysteresis_angstrom;
        match self.state {
            State::Empty => {
                self.state = State::Undecided { start: x_angstrom };
                None
            }
            State::Undecided { start } => {
                let direction = if x_angstrom - start > h {
                    Direction::Forward
                } else if start - x_angstrom > h {
                    Direction::Backward
                } else {
                    return None;
                };
                Some(self.start_pass(direction, start, x_angstrom))
            }
            State::Moving { direction, extreme } => {
                let (further, retreat) = match direction {
                    Direction::Forward => (x_angstrom > extreme, extreme - x_angstrom),
                    Direction::Backward => (x_angstrom < extreme, x_angstrom - extreme),
                };
                if further {
                    self.state = State::Moving {
                        direction,
                        extreme: x_angstrom,
                    };
                    None
                } else if retreat > h {
                    Some(self.start_pass(direction.reversed(), extreme, x_angstrom))
                } else {
                    None
                }
            }
        }
    }

    fn start_pass(&mut self, direction: Direction, from: f32, now: f32) -> PassStart {
        let index = self.passes;
        self.passes = self.passes.saturating_add(1);
        self.state = State::Moving {
            direction,
            extreme: now,
        };
        PassStart {
            direction,
            index,
            from_angstrom: from,
        }
    }
}
