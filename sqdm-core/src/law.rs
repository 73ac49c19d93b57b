//! The feedback laws, listed once.
//!
//! [`FeedbackParams`] is the only list of laws in the project: the
//! simulator, the wire protocol, the board, the firmware, the console and
//! the reports all carry it unchanged, and ask this module (never a list of
//! their own) for a law's name, its defaults and its operating point.
//!
//! ```text
//! FeedbackParams ──Feedback::new──► Feedback<T>      (validated, in the loop's number type)
//!                                   FeedbackState<T>  (the running law's state only)
//! Feedback::step(state, Δf, LoopView) → LawStep { command, dither, error, estimate }
//!     command: Add(ΔVb) | Hold | MoveTo(V)   carried out by the 2DOF loop (crate::twodof)
//! ControllerParams::operating_point(spectrum, dips) → OperatingPoint   (the start bias, once)
//! ```
//!
//! # Adding a law
//!
//! Write its module (parameters, configuration, state, step and its own
//! special cases, as [`crate::tracker`] holds its dip-loss recovery), add
//! one arm to [`FeedbackParams`], [`Feedback`] and [`FeedbackState`] and
//! its entry in [`FeedbackParams::NAMES`], [`FeedbackParams::name`],
//! [`FeedbackParams::default_for`] and [`Feedback::operating_point`]. The
//! compiler lists every `match` that needs the new arm; none has a `_`
//! fallback that would silently pick another law's behaviour.

use crate::command::{Command, LoopView};
use crate::error::ParamError;
use crate::esc::{Esc, EscParams, EscState};
use crate::feedforward::FeedforwardSource;
use crate::num::Real;
use crate::spectrum::{Dip, DipPositions, Spectrum};
use crate::stc::{Stc, StcParams};
use crate::tracker::{Tracker, TrackerParams, TrackerState};

/// Which feedback law, with its parameters (the only list of laws).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum FeedbackParams {
    /// Extremum seeking (the paper's Sec. III-A).
    Esc(EscParams),
    /// Slope tracking (the paper's Sec. III-B).
    Stc(StcParams),
    /// Background-compensated slope tracking with a PLL-cancelling PI and
    /// dip-loss recovery (beyond the paper; see [`crate::tracker`]).
    Tracker(TrackerParams),
}

impl FeedbackParams {
    /// The laws' names, as [`Self::name`] gives them (and as serde names
    /// the variants).
    pub const NAMES: [&'static str; 3] = ["esc", "stc", "tracker"];

    /// What each law is, for help texts: `(name, description)`.
    pub const DESCRIPTIONS: [(&'static str, &'static str); 3] = [
        ("esc", "extremum seeking (the paper's Sec. III-A)"),
        ("stc", "slope tracking (the paper's Sec. III-B)"),
        (
            "tracker",
            "background-compensated slope tracking with dip-loss recovery (beyond the paper)",
        ),
    ];

    /// The law's name: `esc`, `stc` or `tracker`.
    pub const fn name(&self) -> &'static str {
        match self {
            FeedbackParams::Esc(_) => "esc",
            FeedbackParams::Stc(_) => "stc",
            FeedbackParams::Tracker(_) => "tracker",
        }
    }

    /// The default parameters of the law called `name` for `dip` at sample
    /// period `ts` (s): Tab. III for `esc` and `stc` (one setting for every
    /// scan speed), the tracker at its steepest point with its adaptive
    /// bandwidth ([`TrackerParams::adaptive`]: one setting for every
    /// sample and speed). `None` for an unknown name.
    pub fn default_for(name: &str, dip: Dip, ts: f32) -> Option<Self> {
        Some(match name {
            "esc" => FeedbackParams::Esc(EscParams::paper(dip)),
            "stc" => FeedbackParams::Stc(StcParams::paper(dip)),
            "tracker" => FeedbackParams::Tracker(TrackerParams::adaptive(dip, ts)),
            _ => return None,
        })
    }

    /// Whether the law tells its on-point bias (the tracker; as
    /// [`Feedback::tells_on_point`]), which a predicting feedforward then
    /// learns instead of the lagging bias.
    pub const fn tells_on_point(&self) -> bool {
        matches!(self, FeedbackParams::Tracker(_))
    }

    /// The feedforward source this law runs best with where none is
    /// given: the multi-line predictor ([`FeedforwardSource::Predicted`])
    /// for a law that tells its on-point bias, which the predictor learns
    /// free of the loop's lag; the previous pass for one that does not
    /// (the predictor would learn its lagging bias). The host's
    /// parameter sets leave the source to this unless a user gives one.
    pub const fn default_feedforward_source(&self) -> FeedforwardSource {
        if self.tells_on_point() {
            FeedforwardSource::Predicted
        } else {
            FeedforwardSource::PreviousPass
        }
    }

    /// Whether `other` is the same law (whatever its parameters).
    pub fn same_law(&self, other: &Self) -> bool {
        core::mem::discriminant(self) == core::mem::discriminant(other)
    }
}

/// The feedback law in the loop's numeric type (built and validated from
/// [`FeedbackParams`] by [`Feedback::new`]).
#[derive(Clone, Copy, Debug, PartialEq)]
// A tag byte of its own (not a niche in a field): the per-sample dispatch
// on the law is then one byte compare, not a niche decoding.
#[repr(u8)]
pub enum Feedback<T> {
    /// Extremum seeking.
    Esc(Esc<T>),
    /// Slope tracking.
    Stc(Stc<T>),
    /// Background-compensated dip tracker.
    Tracker(Tracker<T>),
}

/// The running state of the active law only. `Fresh` until the first
/// sample (or after the law changed): the next step starts the law's
/// state from the loop's bias.
#[derive(Clone, Copy, Debug, PartialEq)]
// A tag byte of its own, as `Feedback`'s.
#[repr(u8)]
pub enum FeedbackState<T> {
    /// No state yet: the next step creates it.
    Fresh,
    /// Extremum seeking: dither phase and filters.
    Esc(EscState<T>),
    /// Slope tracking has no state of its own (the integrator is the
    /// loop's).
    Stc,
    /// The tracker: PLL models, PI memory and the dip-loss recovery.
    Tracker(TrackerState<T>),
}

impl<T: Real> FeedbackState<T> {
    /// Forgets the filter history (after a fault hold): the next sample
    /// re-primes the law.
    pub fn reprime(&mut self) {
        match self {
            FeedbackState::Esc(s) => s.reprime(),
            FeedbackState::Tracker(s) => s.reprime(),
            FeedbackState::Fresh | FeedbackState::Stc => {}
        }
    }

    /// The bias was set from outside (procedure step 2, a kick).
    pub fn bias_set(&mut self, vb: T) {
        if let FeedbackState::Tracker(s) = self {
            s.bias_set(vb);
        }
    }
}

/// What one step of a law produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LawStep<T> {
    /// What to do with the integrator.
    pub command: Command<T>,
    /// Dither to add to the written bias, V (ESC only; else 0).
    pub dither: T,
    /// ESC: gradient estimate ĝ, Hz/V; STC and tracker: control error, Hz.
    pub error: T,
    /// The law's own estimate of the dip parameter, V, if it has one.
    pub estimate: Option<T>,
    /// The bias that would have held the loop on its operating point, free
    /// of the loop's lag, V, where the law can tell (the tracker:
    /// [`crate::tracker::TrackerStep::on_point`]); a predicting feedforward
    /// learns from it.
    pub on_point: Option<T>,
    /// The sample is a re-acquisition, not a measurement (the feedforward
    /// does not learn from it).
    pub recovering: bool,
    /// The law has searched its whole re-acquisition range without finding
    /// the dip and searches on (a host may relock).
    pub lost: bool,
}

/// What the loop's image bias Vb stands for (see [`OperatingPoint`]).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum ImageReference {
    /// `Vb − offset` is the spectrum minimum next to the dip (ESC: offset
    /// 0; STC: its systematic offset e_STC at the first pixel).
    Minimum {
        /// V.
        offset: f32,
    },
    /// `Vb − offset` is the dip parameter V∓; the image is the model's
    /// spectrum minimum next to it (the tracker, whose operating point
    /// rides with the dip).
    DipParameter {
        /// V.
        offset: f32,
    },
}

impl ImageReference {
    /// The offset of Vb from what it stands for, V.
    pub fn offset(&self) -> f32 {
        match *self {
            ImageReference::Minimum { offset } | ImageReference::DipParameter { offset } => offset,
        }
    }
}

/// Where a law settles on the first pixel: the bias a loop starts at
/// (procedure step 2) and what its bias means for the image.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct OperatingPoint {
    /// The start bias, V.
    pub bias: f32,
    /// What Vb stands for.
    pub image: ImageReference,
}

impl<T: Real> Feedback<T> {
    /// Builds and validates the law of `params` for `dip` on the (fitted)
    /// `spectrum` with the dips at `dips` (the first pixel), at sample period
    /// `ts`.
    pub fn new(
        params: &FeedbackParams,
        spectrum: &Spectrum,
        dip: Dip,
        dips: DipPositions,
        ts: f32,
    ) -> Result<Self, ParamError> {
        Ok(match params {
            FeedbackParams::Esc(p) => Feedback::Esc(Esc::new(p, ts)?),
            FeedbackParams::Stc(p) => Feedback::Stc(Stc::new(p, spectrum, dip, dips, ts)?),
            FeedbackParams::Tracker(p) => {
                Feedback::Tracker(Tracker::new(p, spectrum, dip, dips, ts)?)
            }
        })
    }

    /// The law's parameters.
    pub fn params(&self) -> FeedbackParams {
        match self {
            Feedback::Esc(e) => FeedbackParams::Esc(*e.params()),
            Feedback::Stc(s) => FeedbackParams::Stc(*s.params()),
            Feedback::Tracker(t) => FeedbackParams::Tracker(*t.params()),
        }
    }

    /// The law's name (as [`FeedbackParams::name`]).
    pub fn name(&self) -> &'static str {
        match self {
            Feedback::Esc(_) => "esc",
            Feedback::Stc(_) => "stc",
            Feedback::Tracker(_) => "tracker",
        }
    }

    /// Where the law settles at the first pixel `dips` of `spectrum`.
    pub fn operating_point(
        &self,
        spectrum: &Spectrum,
        dip: Dip,
        dips: DipPositions,
    ) -> Result<OperatingPoint, ParamError> {
        Ok(match self {
            Feedback::Esc(_) => OperatingPoint {
                bias: spectrum.dip_minimum(dip, dips)? as f32,
                image: ImageReference::Minimum { offset: 0.0 },
            },
            Feedback::Stc(s) => OperatingPoint {
                bias: s.operating_point(),
                image: ImageReference::Minimum { offset: s.offset() },
            },
            Feedback::Tracker(t) => OperatingPoint {
                bias: dips.get(dip) + t.operating_offset(),
                image: ImageReference::DipParameter {
                    offset: t.operating_offset(),
                },
            },
        })
    }

    /// A fresh state of this law at bias `vb`.
    pub fn initial_state(&self, vb: T) -> FeedbackState<T> {
        match self {
            Feedback::Esc(_) => FeedbackState::Esc(EscState::new()),
            Feedback::Stc(_) => FeedbackState::Stc,
            Feedback::Tracker(_) => FeedbackState::Tracker(TrackerState::new(vb)),
        }
    }

    fn owns(&self, state: &FeedbackState<T>) -> bool {
        matches!(
            (self, state),
            (Feedback::Esc(_), FeedbackState::Esc(_))
                | (Feedback::Stc(_), FeedbackState::Stc)
                | (Feedback::Tracker(_), FeedbackState::Tracker(_))
        )
    }

    /// Whether the law tells its on-point bias ([`LawStep::on_point`]; the
    /// tracker), so a predicting feedforward learns that instead of the
    /// bias (as [`FeedbackParams::tells_on_point`]).
    pub fn tells_on_point(&self) -> bool {
        matches!(self, Feedback::Tracker(_))
    }

    /// How far ahead, in samples, the law wants the feedforward's rate
    /// ([`LoopView::predicted_rate`]) to look; `None`: it does not read it
    /// (the loop then does not compute it).
    pub fn rate_lookahead_samples(&self) -> Option<u32> {
        match self {
            Feedback::Tracker(t) => t.rate_lookahead_samples(),
            Feedback::Esc(_) | Feedback::Stc(_) => None,
        }
    }

    /// One sample of the law: `delta_f` measured now, the loop as `view`
    /// shows it; `predict` gives the feedforward's prediction at this x for
    /// a law that needs it (asked rarely: the tracker's search base).
    #[inline]
    pub fn step(
        &self,
        state: &mut FeedbackState<T>,
        delta_f: T,
        view: &LoopView<T>,
        predict: impl FnOnce() -> Option<T>,
    ) -> LawStep<T> {
        if !self.owns(state) {
            // First sample, or the law changed: its state starts here.
            *state = self.initial_state(view.vb);
        }
        match (self, state) {
            (Feedback::Esc(esc), FeedbackState::Esc(s)) => {
                let s = esc.step(s, delta_f);
                LawStep {
                    command: Command::Add(s.dvb),
                    dither: s.dither,
                    error: s.gradient,
                    estimate: None,
                    on_point: None,
                    recovering: false,
                    lost: false,
                }
            }
            (Feedback::Stc(stc), _) => {
                let s = stc.step(delta_f);
                LawStep {
                    command: Command::Add(s.dvb),
                    dither: T::ZERO,
                    error: s.error,
                    estimate: None,
                    on_point: None,
                    recovering: false,
                    lost: false,
                }
            }
            (Feedback::Tracker(t), FeedbackState::Tracker(s)) => {
                let (command, step, recovering) = t.law_step(s, delta_f, view, predict);
                LawStep {
                    command,
                    dither: T::ZERO,
                    error: step.error,
                    estimate: Some(step.estimate),
                    on_point: step.on_point,
                    recovering,
                    lost: s.search_exhausted(),
                }
            }
            // `owns` made the state the law's own just above.
            (Feedback::Esc(_) | Feedback::Tracker(_), _) => LawStep {
                command: Command::Hold,
                dither: T::ZERO,
                error: T::ZERO,
                estimate: None,
                on_point: None,
                recovering: false,
                lost: false,
            },
        }
    }
}
