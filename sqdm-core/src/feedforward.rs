//! Feedforward from earlier scan passes (Sec. III-C).
//!
//! While a pass is scanned, Vb (without dither) is accumulated into bins of
//! the **measured** x position; when the pass ends, each bin's mean is
//! smoothed by a moving mean over `window` bins (the paper's mean filter)
//! and kept. During later passes [`Feedforward::predict`] interpolates that
//! smoothed line linearly at the current measured x, so a scan speed that
//! varies within a line is handled: the prediction follows position, not
//! time.
//!
//! # Which earlier pass
//!
//! Every line is scanned forward then backward. [`FeedforwardSource`]
//! chooses what a pass uses:
//!
//! * `PreviousPass`: the pass just completed, whichever direction (for a
//!   backward pass that is the forward pass of the same line; for a forward
//!   pass, the backward pass of the line before). The freshest data; its
//!   tracking lag points the other way.
//! * `SameDirection`: the last pass in the same direction (the paper's
//!   "previous line" read literally): same lag direction, one pass older.
//!   Learning its own direction's lagging bias, it feeds the lag forward
//!   too, and also what a pass got wrong: it needs a first line on the
//!   dip (a slow lead-in line of the scan, sqdm-hal's
//!   `ScanParams::lead_in_lines`), and a loss it learned it keeps.
//! * `BothPasses`: the mean of the last forward and last backward pass,
//!   whose opposite lags cancel to first order.
//! * `Predicted`: the multi-line predictor ([`crate::predictor`]) over
//!   every earlier pass, learning the law's lag-free on-point bias: a
//!   level and a line-to-line trend per bin, so a feature that moves or
//!   grows from line to line is predicted where it will be.
//!
//! The simulator measures the first three (`sqdm experiment` in
//! sqdm-host) and `sqdm experiment headline` the previous pass against
//! `Predicted`, and `SameDirection` and `Predicted` after a lead-in line.
//!
//! # Cost
//!
//! `record` and `predict` are O(1) per sample; the line's rate of change
//! for an adaptive loop bandwidth ([`Feedforward::rate_at_cached`]) is
//! O(span ≤ [`MAX_RATE_LOOKAHEAD_BINS`]) once per bin the tip enters and
//! O(1) otherwise. The smoothing runs once per pass, in
//! [`Feedforward::begin_pass`]: O(bins) additions and `bins` divisions (a
//! sliding window sum), bounded and allocation-free; with `Predicted` also
//! the predictor's update, O(bins) with no division per bin.
//!
//! A core too slow for that in one sample (ARMv6-M in `Fx`: 64-bit soft
//! divisions) spreads the turn: [`FeedforwardParams::turn_bins_per_sample`]
//! bins per sample, through [`Feedforward::continue_turn`], which the 2DOF
//! loop calls every sample. The finished pass's sums go to a second buffer
//! and its line is smoothed into a spare one; until the turn is done the
//! new pass predicts from the lines before it, then the finished line
//! takes over (the 2DOF loop's bumpless transfer on the change of
//! [`FeedforwardState::generation`]), the same to the bit as at once, only
//! later. A turn still running when the next pass begins is finished
//! there.

use crate::error::ParamError;
use crate::num::{coefficient, level, Accumulator, Real};
use crate::predictor::{LineUpdate, NoiseEstimate, Predictor, PredictorParams, PredictorState};

/// Scan direction of a pass.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Direction {
    /// x increasing.
    Forward,
    /// x decreasing.
    Backward,
}

impl Direction {
    /// The other direction.
    pub const fn reversed(self) -> Self {
        match self {
            Self::Forward => Self::Backward,
            Self::Backward => Self::Forward,
        }
    }
}

/// Which earlier pass the feedforward predicts from (see module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "snake_case"))]
pub enum FeedforwardSource {
    /// The most recently completed pass.
    #[default]
    PreviousPass,
    /// The last completed pass in the same direction.
    SameDirection,
    /// Mean of the last forward and the last backward pass.
    BothPasses,
    /// The multi-line predictor ([`crate::predictor`]) over every pass:
    /// each completed pass's bin means update it, and its prediction of
    /// the next pass, smoothed like a pass, feeds that pass. It learns
    /// what the law says the on-point bias was
    /// ([`crate::law::LawStep::on_point`]: free of the loop's lag, so the
    /// forward and backward passes measure the same thing and one
    /// predictor serves both; the bias itself for a law without an
    /// estimate), and nothing where the law cannot tell it; a bin without
    /// such a value in the last pass is left to its neighbours, as an
    /// unvisited bin is.
    Predicted,
}

/// Feedforward parameters.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct FeedforwardParams {
    /// x at the left edge of the first bin, Å.
    pub x_start: f32,
    /// x at the right edge of the last bin, Å (> `x_start`).
    pub x_end: f32,
    /// Number of position bins (1 ..= the buffer capacity `N`).
    pub bins: u16,
    /// Moving-mean window n, in bins (odd, 1 = no smoothing).
    pub window: u16,
    /// Which earlier pass to predict from.
    pub source: FeedforwardSource,
    /// Passes recorded before a switched-on feedforward contributes (the
    /// procedure's "switch the feedforward on after the first line(s)",
    /// done by the loop itself so every run engages it at the same pass;
    /// 0: as soon as an earlier pass exists).
    pub engage_after_passes: u16,
    /// Bins of a finished pass the turn processes per sample (the
    /// predictor's update, then the smoothing; the first sample of a
    /// smoothing also sums the window's first half). 0, the default: the
    /// whole turn in the sample the pass ends. A slow core sets it so that
    /// no sample overruns its period (ARMv6-M with `Fx`: see
    /// firmware-examples/README.md); until the turn is done the new pass
    /// predicts from the lines before it, and the finished line is the
    /// same to the bit, only later.
    #[cfg_attr(feature = "serde", serde(default))]
    pub turn_bins_per_sample: u16,
}

/// Passes the feedforward waits for by default: one line (a forward and a
/// backward pass), the paper's procedure step 5.
pub const ENGAGE_AFTER_PASSES: u16 = 2;

impl FeedforwardParams {
    /// Whether `other` bins a line the same (`x_start`, `x_end` to the
    /// bit, `bins`): kept passes and a line recorder's pixels mean the
    /// same under both.
    pub fn same_bins(&self, other: &Self) -> bool {
        self.x_start.to_bits() == other.x_start.to_bits()
            && self.x_end.to_bits() == other.x_end.to_bits()
            && self.bins == other.bins
    }

    /// Samples a pass turn spans ([`Self::turn_bins_per_sample`]): 1 at
    /// once; spread, `turn_bins_per_sample` bins of work per sample, the
    /// smoothing one per bin and the predictor's update as many again
    /// (source [`FeedforwardSource::Predicted`]). A pass shorter than this
    /// leaves the rest of its turn to the next pass's first sample, all at
    /// once: a host that knows the pass length refuses such a budget.
    pub fn turn_samples(&self) -> u32 {
        if self.turn_bins_per_sample == 0 {
            return 1;
        }
        self.turn_work()
            .div_ceil(u32::from(self.turn_bins_per_sample))
            .max(1)
    }

    /// A pass turn's work in bins: the smoothing's, and as many again for
    /// the predictor's update (source [`FeedforwardSource::Predicted`]);
    /// a turn spread over `s` samples needs `⌈turn_work / s⌉` bins per
    /// sample.
    pub fn turn_work(&self) -> u32 {
        let stages = if self.source == FeedforwardSource::Predicted {
            2
        } else {
            1
        };
        stages * u32::from(self.bins)
    }

    /// One bin per pixel of an `pixels`-wide line of `length` Å, with the
    /// given window, from the previous pass, engaging after the first line.
    pub const fn per_pixel(length: f32, pixels: u16, window: u16) -> Self {
        Self {
            x_start: 0.0,
            x_end: length,
            bins: pixels,
            window,
            source: FeedforwardSource::PreviousPass,
            engage_after_passes: ENGAGE_AFTER_PASSES,
            turn_bins_per_sample: 0,
        }
    }
}

/// Feedforward configuration in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Feedforward<T> {
    x_start: T,
    bins_per_angstrom: T,
    half: T,
    bins: usize,
    half_window: usize,
    source: FeedforwardSource,
    engage_after: u32,
    /// How far ahead [`Self::rate_at`] looks, in samples (0: the bin's own
    /// rate only).
    lookahead_samples: u32,
    /// The multi-line predictor's configuration (source `Predicted`).
    predictor: Option<Predictor<T>>,
    /// Bins a turn processes per sample (`usize::MAX`: all at once).
    turn_bins: usize,
    params: FeedforwardParams,
}

/// The farthest [`Feedforward::rate_at`] looks to either side, bins: bounds
/// its cost, once per bin the tip enters, at O(span).
pub const MAX_RATE_LOOKAHEAD_BINS: usize = 16;

// The per-line scalars before the arrays (see `FeedforwardState`).
#[derive(Clone, Copy, Debug)]
#[repr(C)]
struct Line<T, const N: usize> {
    present: bool,
    /// The secants' span, bins, of [`Feedforward::rate_at`] on this line.
    rate_span: usize,
    /// V per `rate_span` bins to V per sample at the pass's own scan speed
    /// (0: too few samples or bins for a rate).
    rate_scale: T,
    value: [T; N],
    valid: [bool; N],
}

impl<T: Real, const N: usize> Line<T, N> {
    fn new() -> Self {
        Self {
            value: [T::ZERO; N],
            valid: [false; N],
            rate_span: 1,
            rate_scale: T::ZERO,
            present: false,
        }
    }
}

/// One pass's bin sums and counts.
#[derive(Clone, Debug)]
#[repr(C)]
struct PassSums<T, const N: usize> {
    /// The bins recorded into (`Feedforward::bins` when the pass began):
    /// the sums beyond are zero, so clearing them is clearing all.
    bins: usize,
    /// Samples recorded (saturating): with the bins they visited, the
    /// pass's scan speed in bins per sample.
    samples: u32,
    sum: [Accumulator<T>; N],
    count: [u16; N],
}

impl<T: Real, const N: usize> PassSums<T, N> {
    fn new() -> Self {
        Self {
            sum: [Accumulator::new(T::ZERO); N],
            count: [0; N],
            bins: 0,
            samples: 0,
        }
    }

    /// Bin `j`'s mean, `None` if the pass did not visit it or `j ≥ bins`.
    #[inline]
    fn mean(&self, j: usize, bins: usize) -> Option<T> {
        match (self.sum.get(j), self.count.get(j)) {
            (Some(s), Some(&c)) if c > 0 && j < bins => Some(s.value().div_count(c as u32)),
            _ => None,
        }
    }

    /// Whether the pass visited bin `j < bins`.
    #[inline]
    fn visited(&self, j: usize, bins: usize) -> bool {
        j < bins && self.count.get(j).is_some_and(|&c| c > 0)
    }
}

/// What a turn in progress does next ([`Feedforward::begin_pass`]).
#[derive(Clone, Copy, Debug)]
enum TurnStage<T> {
    /// The predictor takes the finished pass's bin means (source
    /// `Predicted`).
    Predict(LineUpdate<T>),
    /// The moving mean into the spare line, from bin `next` on; `acc`
    /// and `n` are the window's sum and count, `started` whether the
    /// window's first half is summed.
    Smooth {
        next: usize,
        acc: Accumulator<T>,
        n: u32,
        started: bool,
    },
}

/// A finished pass on its way into its direction's line.
#[derive(Clone, Copy, Debug)]
struct Turn<T> {
    done: Direction,
    /// Bins the pass visited (its speed, for the rate).
    visited: usize,
    stage: TurnStage<T>,
    /// Done within `begin_pass` (no budget): read from the recording
    /// sums before they are cleared, smoothed straight into the line.
    /// Else spread: from the finished sums into the spare line.
    at_once: bool,
}

impl<T: Real> TurnStage<T> {
    const SMOOTH: Self = TurnStage::Smooth {
        next: 0,
        acc: Accumulator::ZERO,
        n: 0,
        started: false,
    };
}

/// Feedforward running state: the pass being recorded and the smoothed
/// last forward and backward passes, `N` bins each (fixed capacity).
// In declaration order (`repr(C)`): the fields every sample reads first,
// the bin arrays after them, so they stay within the ARMv7-M FPU loads'
// 1 KB offset reach (5 instructions per sample on the an386; the order of
// sqdm-hal's `SampleLoop` is what matters most, see there).
#[derive(Clone, Debug)]
#[repr(C)]
pub struct FeedforwardState<T, const N: usize> {
    recording: Option<Direction>,
    last: Option<Direction>,
    generation: u32,
    completed: u32,
    /// Counts the changes of what a prediction reads (`generation` and
    /// `recording`, changed only by `begin_pass`, the end of a turn and
    /// `clear`): the key of a [`PredictCache`], one comparison.
    epoch: u32,
    /// The bin `record` filled last and its coordinate span `[lo, hi)`:
    /// the next sample usually falls in it again (a bin spans many).
    record_bin: usize,
    record_lo: T,
    record_hi: T,
    /// The turn in progress, if any.
    turn: Option<Turn<T>>,
    /// The pass being recorded.
    recording_sums: PassSums<T, N>,
    forward: Line<T, N>,
    backward: Line<T, N>,
    /// The finished pass a turn spread over samples reads (exchanged with
    /// the recording sums at the turn; unused by a turn done at once).
    finished_sums: PassSums<T, N>,
    /// The line a turn smooths into, swapped with its direction's line
    /// when it is done (the old line stays whole until then).
    spare: Line<T, N>,
    /// The multi-line predictor's state (source `Predicted`; empty
    /// otherwise).
    predictor: PredictorState<T, N>,
}

impl<T: Real, const N: usize> FeedforwardState<T, N> {
    /// An empty state (no pass recorded, nothing to predict from).
    pub fn new() -> Self {
        Self {
            recording_sums: PassSums::new(),
            finished_sums: PassSums::new(),
            recording: None,
            forward: Line::new(),
            backward: Line::new(),
            spare: Line::new(),
            turn: None,
            predictor: PredictorState::new(),
            last: None,
            generation: 0,
            completed: 0,
            epoch: 0,
            // An empty span: the first sample finds its bin.
            record_bin: 0,
            record_lo: T::from_index(1),
            record_hi: T::ZERO,
        }
    }

    /// Incremented whenever the data predictions come from changes (a pass
    /// was completed or the state was cleared); the 2DOF controller uses it
    /// for bumpless transfer.
    pub fn generation(&self) -> u32 {
        self.generation
    }

    /// Passes completed (recorded and kept) since the state was made or
    /// cleared (saturating).
    pub fn completed(&self) -> u32 {
        self.completed
    }

    /// The direction of the pass being recorded, if any.
    pub fn recording(&self) -> Option<Direction> {
        self.recording
    }

    /// Whether any completed pass is available.
    pub fn has_data(&self) -> bool {
        self.forward.present || self.backward.present
    }

    /// Whether a finished pass is still being turned into its line
    /// ([`FeedforwardParams::turn_bins_per_sample`]).
    pub fn turn_pending(&self) -> bool {
        self.turn.is_some()
    }

    /// Drops all recorded data (e.g. after changing the bin layout).
    pub fn clear(&mut self) {
        let generation = self.generation.wrapping_add(1);
        let epoch = self.epoch.wrapping_add(1);
        *self = Self::new();
        self.generation = generation;
        self.epoch = epoch;
    }

    #[inline]
    fn line(&self, d: Direction) -> &Line<T, N> {
        match d {
            Direction::Forward => &self.forward,
            Direction::Backward => &self.backward,
        }
    }
}

impl<T: Real, const N: usize> Default for FeedforwardState<T, N> {
    fn default() -> Self {
        Self::new()
    }
}

/// One linear piece of a prediction: `base + (u − lo)·slope` for bin
/// coordinates `lo ≤ u < hi`.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Piece<T> {
    lo: T,
    hi: T,
    base: T,
    slope: T,
}

/// The last rate read and where, for [`Feedforward::rate_at_cached`] (part
/// of a loop's running state; starts empty).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct RateCache<T> {
    entry: Option<((u32, usize), T)>,
}

impl<T> RateCache<T> {
    /// An empty cache.
    pub const fn new() -> Self {
        Self { entry: None }
    }
}

/// The last prediction's linear piece, for [`Feedforward::predict_cached`]
/// (part of a loop's running state; starts empty).
#[derive(Clone, Copy, Debug, PartialEq, Default)]
pub struct PredictCache<T> {
    key: u32,
    piece: Option<Piece<T>>,
}

impl<T> PredictCache<T> {
    /// An empty cache.
    pub const fn new() -> Self {
        Self {
            key: 0,
            piece: None,
        }
    }
}

impl<T: Real> Feedforward<T> {
    /// Builds the feedforward; `capacity` is the buffer size `N` of the
    /// state it will run with.
    pub fn new(params: &FeedforwardParams, capacity: usize) -> Result<Self, ParamError> {
        ParamError::check("feedforward.x_start", params.x_start, -1e7, 1e7)?;
        ParamError::check(
            "feedforward.x_end",
            params.x_end,
            params.x_start + 1e-3,
            params.x_start + 1e7,
        )?;
        let cap = capacity.min(u16::MAX as usize) as f32;
        ParamError::check("feedforward.bins", params.bins as f32, 1.0, cap)?;
        ParamError::check(
            "feedforward.window",
            params.window as f32,
            1.0,
            params.bins as f32,
        )?;
        if params.window % 2 == 0 {
            return Err(ParamError::new(
                "feedforward.window",
                params.window as f32,
                crate::error::Problem::NotOdd,
            ));
        }
        let bins = params.bins as usize;
        let per_angstrom = bins as f32 / (params.x_end - params.x_start);
        Ok(Self {
            x_start: level("feedforward.x_start", params.x_start, params.x_start)?,
            bins_per_angstrom: coefficient("feedforward.x_end", params.x_end, per_angstrom)?,
            half: level("feedforward.bins", params.bins as f32, 0.5)?,
            bins,
            half_window: (params.window / 2) as usize,
            source: params.source,
            engage_after: u32::from(params.engage_after_passes),
            lookahead_samples: 0,
            predictor: match params.source {
                FeedforwardSource::Predicted => Some(Predictor::new(
                    &PredictorParams::for_feedforward(),
                    capacity,
                )?),
                _ => None,
            },
            turn_bins: match params.turn_bins_per_sample {
                0 => usize::MAX,
                n => usize::from(n),
            },
            params: *params,
        })
    }

    /// The same feedforward, with [`Self::rate_at`] looking `samples`
    /// samples ahead (and behind): the loop that reads the rate sets it to
    /// the time it needs to respond.
    pub fn with_rate_lookahead(mut self, samples: u32) -> Self {
        self.lookahead_samples = samples;
        self
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &FeedforwardParams {
        &self.params
    }

    /// Whether the loop should record the law's on-point bias
    /// ([`crate::law::LawStep::on_point`]) rather than the bias (source
    /// `Predicted`).
    #[inline]
    pub fn learns_on_point(&self) -> bool {
        self.predictor.is_some()
    }

    /// The noise levels the predictor has estimated (source `Predicted`;
    /// `None` for the other sources).
    pub fn predictor_noise<const N: usize>(
        &self,
        state: &FeedforwardState<T, N>,
    ) -> Option<NoiseEstimate> {
        let p = self.predictor.as_ref()?;
        Some(p.noise(&state.predictor))
    }

    /// Whether enough passes are recorded for the feedforward to contribute
    /// ([`FeedforwardParams::engage_after_passes`]).
    #[inline]
    pub fn engaged<const N: usize>(&self, state: &FeedforwardState<T, N>) -> bool {
        state.completed >= self.engage_after
    }

    /// Position in bin units, `(x − x_start)·bins/length`.
    #[inline]
    fn bin_coordinate(&self, x: T) -> T {
        (x - self.x_start) * self.bins_per_angstrom
    }

    /// Ends the pass being recorded (smoothing it into the kept line of its
    /// direction: at once, or over the next samples with
    /// [`FeedforwardParams::turn_bins_per_sample`]) and starts recording a
    /// pass in `direction`.
    pub fn begin_pass<const N: usize>(
        &self,
        state: &mut FeedforwardState<T, N>,
        direction: Direction,
    ) {
        // A turn still in progress ends now: its pass's sums are about to
        // be recorded over.
        self.turn_some(state, usize::MAX);
        let bins = self.bins.min(N);
        if let Some(done) = state.recording {
            let visited = state
                .recording_sums
                .count
                .iter()
                .take(bins)
                .filter(|&&c| c > 0)
                .count();
            if visited > 0 {
                // With the predictor, the pass's means are its measurement
                // and its next line is what gets smoothed.
                let stage = self
                    .predictor
                    .as_ref()
                    .and_then(|p| p.begin_line(&mut state.predictor, bins))
                    .map_or(TurnStage::SMOOTH, TurnStage::Predict);
                let at_once = self.turn_bins == usize::MAX;
                state.turn = Some(Turn {
                    done,
                    visited,
                    stage,
                    at_once,
                });
                if at_once {
                    self.turn_some(state, usize::MAX);
                } else {
                    core::mem::swap(&mut state.recording_sums, &mut state.finished_sums);
                }
            }
        }
        // Only bins below `bins` are recorded into: beyond the larger of
        // that pass's and this layout's bins the sums are zero already.
        let recording = &mut state.recording_sums;
        let dirty = recording.bins.max(self.bins);
        let slots = recording.sum.iter_mut().zip(recording.count.iter_mut());
        for (sum, count) in slots.take(dirty) {
            sum.set(T::ZERO);
            *count = 0;
        }
        recording.bins = self.bins;
        recording.samples = 0;
        state.recording = Some(direction);
        state.epoch = state.epoch.wrapping_add(1);
    }

    /// Goes on with a turn in progress ([`FeedforwardParams::
    /// turn_bins_per_sample`] bins); the loop calls it every sample. One
    /// comparison when there is none.
    #[inline]
    pub fn continue_turn<const N: usize>(&self, state: &mut FeedforwardState<T, N>) {
        if state.turn.is_some() {
            self.turn_some(state, self.turn_bins);
        }
    }

    /// Finishes a turn in progress now (before the configuration that
    /// began it is replaced: a new window would smooth half a line with
    /// the old one's sums).
    pub fn complete_turn<const N: usize>(&self, state: &mut FeedforwardState<T, N>) {
        self.turn_some(state, usize::MAX);
    }

    /// After a gap in the scan (the loop held, a dip relocked elsewhere):
    /// the predictor (source `Predicted`) finishes a turn in progress and
    /// starts afresh from the next finished pass, its noise estimates kept
    /// ([`PredictorState::forget_lines`]). A trend it learned before the
    /// gap would otherwise carry a jump across it into many lines (a dip
    /// relocked 10 widths away was 4–5 mV off three lines later); the
    /// other sources need nothing, their next pass replaces what they
    /// hold.
    pub fn restart_prediction<const N: usize>(&self, state: &mut FeedforwardState<T, N>) {
        if self.predictor.is_some() {
            self.turn_some(state, usize::MAX);
            state.predictor.forget_lines();
        }
    }

    /// Up to `budget` bins of the turn in progress; at its end the line
    /// replaces its direction's and the predictions read it.
    #[cold]
    #[inline(never)]
    fn turn_some<const N: usize>(&self, state: &mut FeedforwardState<T, N>, mut budget: usize) {
        let Some(mut turn) = state.turn.take() else {
            return;
        };
        let bins = self.bins.min(N);
        let h = self.half_window;
        let FeedforwardState {
            recording_sums,
            finished_sums,
            predictor,
            forward,
            backward,
            spare,
            turn: pending,
            ..
        } = state;
        // A turn at once smooths into the line itself (nothing reads it
        // meanwhile), a spread one into the spare line.
        let (finished, target) = if turn.at_once {
            let line = match turn.done {
                Direction::Forward => forward,
                Direction::Backward => backward,
            };
            (&*recording_sums, line)
        } else {
            (&*finished_sums, spare)
        };
        let samples = finished.samples;
        let mean = |j: usize| finished.mean(j, bins);
        loop {
            if budget == 0 {
                *pending = Some(turn);
                return;
            }
            match (turn.stage, &self.predictor) {
                (TurnStage::Predict(mut line), Some(p)) => {
                    let from = line.next_bin();
                    let all = p.update_some(predictor, &mut line, budget, (from..bins).map(mean));
                    budget = budget.saturating_sub(line.next_bin().saturating_sub(from).max(1));
                    turn.stage = if all {
                        p.end_line(predictor, line);
                        TurnStage::SMOOTH
                    } else {
                        TurnStage::Predict(line)
                    };
                }
                (
                    TurnStage::Smooth {
                        mut next,
                        mut acc,
                        mut n,
                        started,
                    },
                    p,
                ) => {
                    // With the predictor its next line is smoothed (a bin
                    // without a measurement in this pass is left out, as
                    // an unvisited one).
                    let predictor = &*predictor;
                    let value = |j: usize| match p {
                        Some(p) => finished
                            .visited(j, bins)
                            .then(|| p.predicted(predictor, j))
                            .flatten(),
                        None => mean(j),
                    };
                    if !started {
                        for m in (0..h.min(bins)).filter_map(value) {
                            acc.add(m);
                            n += 1;
                        }
                    }
                    let end = next.saturating_add(budget).min(bins);
                    budget = budget.saturating_sub(end.saturating_sub(next).max(1));
                    let slots = target.valid.iter_mut().zip(target.value.iter_mut());
                    for (i, (valid, v)) in slots.enumerate().take(end).skip(next) {
                        if let Some(m) = value(i + h) {
                            acc.add(m);
                            n += 1;
                        }
                        if let Some(m) = i.checked_sub(h + 1).and_then(value) {
                            acc.add(-m);
                            n = n.saturating_sub(1);
                        }
                        *valid = n > 0;
                        *v = acc.value().div_count(n);
                    }
                    next = end;
                    if next >= bins {
                        break;
                    }
                    turn.stage = TurnStage::Smooth {
                        next,
                        acc,
                        n,
                        started: true,
                    };
                }
                // A predicting stage without a predictor cannot be made
                // (`begin_pass` makes one only with it): smooth instead.
                (TurnStage::Predict(_), None) => turn.stage = TurnStage::SMOOTH,
            }
        }
        // Done: a spread turn's spare line is the direction's now.
        self.finish_rate(target, turn.visited, samples);
        target.present = true;
        if !turn.at_once {
            let line = match turn.done {
                Direction::Forward => &mut state.forward,
                Direction::Backward => &mut state.backward,
            };
            core::mem::swap(line, &mut state.spare);
        }
        state.last = Some(turn.done);
        state.generation = state.generation.wrapping_add(1);
        state.completed = state.completed.saturating_add(1);
        state.epoch = state.epoch.wrapping_add(1);
    }

    /// The line's rate settings: the secants' span, the lookahead converted
    /// from samples to bins at the pass's speed (at least 1, at most
    /// [`MAX_RATE_LOOKAHEAD_BINS`]), and the factor from V per span to V
    /// per sample. O(1) at the pass turn: the rate itself is computed
    /// where it is read, once per bin the tip enters
    /// ([`Self::rate_at_cached`]), so the turn does not carry it (on
    /// ARMv6-M, computed for every bin at the turn it took the tick to
    /// 61 % of the 5 ms period).
    fn finish_rate<const N: usize>(&self, line: &mut Line<T, N>, visited: usize, samples: u32) {
        if samples == 0 || visited < 2 {
            line.rate_span = 1;
            line.rate_scale = T::ZERO;
            return;
        }
        let reach = (u64::from(self.lookahead_samples) * visited as u64)
            .div_ceil(u64::from(samples))
            .min(MAX_RATE_LOOKAHEAD_BINS as u64) as usize;
        // Secants over `span` bins, not neighbouring steps: a bin's mean
        // carries the noise of its few samples (at 15 min per map about two
        // per bin), which neighbouring differences read as a fast dip.
        let span = reach.max(1);
        line.rate_span = span;
        // Bins per sample / span: one factor for the pass.
        line.rate_scale = T::from_index(visited as i32)
            .div_count(samples)
            .div_count(span as u32);
    }

    /// The rate of `line` at bin `i`: the steepest secant
    /// |v[j + span] − v[j]| with both ends known, over j in [i − span, i],
    /// times the line's scale. O(span).
    fn line_rate<const N: usize>(&self, line: &Line<T, N>, i: usize) -> T {
        if !line.present {
            return T::ZERO;
        }
        let bins = self.bins.min(N);
        let span = line.rate_span;
        let mut m = T::ZERO;
        for j in i.saturating_sub(span)..=i {
            if j + span >= bins {
                break;
            }
            if let (Some(true), Some(true), Some(&a), Some(&b)) = (
                line.valid.get(j),
                line.valid.get(j + span),
                line.value.get(j),
                line.value.get(j + span),
            ) {
                let d = (b - a).abs_val();
                if d > m {
                    m = d;
                }
            }
        }
        m * line.rate_scale
    }

    /// The bin [`Self::rate_at`] reads at measured position `x`.
    #[inline]
    fn rate_bin<const N: usize>(&self, x: T) -> usize {
        let u = self.bin_coordinate(x);
        if u <= T::ZERO {
            0
        } else {
            (u.to_index() as usize).min(self.bins.min(N).saturating_sub(1))
        }
    }

    /// How fast the bias of the line predictions come from changes around
    /// measured position `x`, V per sample (≥ 0): its steepest secant
    /// within the lookahead ([`Self::with_rate_lookahead`]), at the speed
    /// that line was scanned. Zero where no earlier pass is known.
    /// O(span ≤ [`MAX_RATE_LOOKAHEAD_BINS`]); a loop reads it through
    /// [`Self::rate_at_cached`].
    pub fn rate_at<const N: usize>(&self, state: &FeedforwardState<T, N>, x: T) -> T {
        let i = self.rate_bin::<N>(x);
        let of = |d: Direction| self.line_rate(state.line(d), i);
        match self.source {
            FeedforwardSource::PreviousPass | FeedforwardSource::Predicted => {
                state.last.map_or(T::ZERO, of)
            }
            FeedforwardSource::SameDirection => of(state.recording.unwrap_or(Direction::Forward)),
            FeedforwardSource::BothPasses => {
                let (f, b) = (of(Direction::Forward), of(Direction::Backward));
                if f > b {
                    f
                } else {
                    b
                }
            }
        }
    }

    /// [`Self::rate_at`] through `cache`: computed when the tip enters
    /// another bin or the lines change (the cache is keyed to the change
    /// count of the data, like [`PredictCache`]), else one comparison.
    #[inline]
    pub fn rate_at_cached<const N: usize>(
        &self,
        state: &FeedforwardState<T, N>,
        cache: &mut RateCache<T>,
        x: T,
    ) -> T {
        let key = (state.epoch, self.rate_bin::<N>(x));
        match cache.entry {
            Some((k, r)) if k == key => r,
            _ => {
                let r = self.rate_at(state, x);
                cache.entry = Some((key, r));
                r
            }
        }
    }

    /// Records the bias `vb` (without dither) at measured position `x`.
    /// Positions outside the bin range are not recorded.
    #[inline]
    pub fn record<const N: usize>(&self, state: &mut FeedforwardState<T, N>, x: T, vb: T) {
        if state.recording.is_none() {
            return;
        }
        let u = self.bin_coordinate(x);
        // In the last bin's span, `to_index` gives that bin again: for
        // `i ≤ u < i + 1`, `u ≥ 0` truncates to `i`.
        let i = if u >= state.record_lo && u < state.record_hi {
            state.record_bin
        } else {
            if u < T::ZERO {
                return;
            }
            let i = u.to_index() as usize;
            if i >= self.bins {
                return;
            }
            state.record_bin = i;
            state.record_lo = T::from_index(i as i32);
            state.record_hi = T::from_index(i as i32 + 1);
            i
        };
        let recording = &mut state.recording_sums;
        recording.samples = recording.samples.saturating_add(1);
        if let (Some(sum), Some(count)) = (recording.sum.get_mut(i), recording.count.get_mut(i)) {
            if *count < u16::MAX {
                sum.add(vb);
                *count += 1;
            }
        }
    }

    /// The prediction from `line` at bin coordinate `u` (bin centres at
    /// i + 1/2, already shifted by −1/2) and, where the prediction is one
    /// linear piece over the whole bin interval around `u`, that piece.
    #[inline]
    fn predict_piece<const N: usize>(
        &self,
        line: &Line<T, N>,
        u: T,
    ) -> (Option<T>, Option<Piece<T>>) {
        if !line.present {
            return (None, None);
        }
        let bins = self.bins.min(N).max(1);
        // Bin centres sit at i + 1/2; interpolate between the two around u.
        let (i0, frac, interior) = if u <= T::ZERO {
            (0, T::ZERO, false)
        } else {
            let i = u.to_index() as usize;
            if i >= bins - 1 {
                (bins - 1, T::ZERO, false)
            } else {
                (i, u - T::from_index(i as i32), true)
            }
        };
        let i1 = (i0 + 1).min(bins - 1);
        let at = |i: usize| match (line.valid.get(i), line.value.get(i)) {
            (Some(true), Some(&v)) => Some(v),
            _ => None,
        };
        let (value, base, slope) = match (at(i0), at(i1)) {
            (Some(v0), Some(v1)) => {
                let slope = v1 - v0;
                (Some(v0 + frac * slope), v0, slope)
            }
            (Some(v), None) | (None, Some(v)) => (Some(v), v, T::ZERO),
            (None, None) => return (None, None),
        };
        // Between two bin centres the prediction is base + (u − i)·slope for
        // every u in [i, i + 1): the same operations, so the same bits.
        let piece = interior.then(|| Piece {
            lo: T::from_index(i0 as i32),
            hi: T::from_index(i0 as i32 + 1),
            base,
            slope,
        });
        (value, piece)
    }

    #[inline]
    fn predict_line<const N: usize>(&self, line: &Line<T, N>, x: T) -> Option<T> {
        self.predict_piece(line, self.bin_coordinate(x) - self.half)
            .0
    }

    /// [`Self::predict`] through `cache`: while `x` stays between the same
    /// two bin centres of the same data, the prediction is one linear
    /// piece, evaluated from the cache with the full path's own operations
    /// (bit-identical); the full lookup runs once per bin and pass. The
    /// cache is keyed to a count of the changes of the data and of the
    /// pass being recorded, so it never serves a stale line. `BothPasses` is not
    /// cached (its mean of two lines rounds differently).
    #[inline(always)]
    pub fn predict_cached<const N: usize>(
        &self,
        state: &FeedforwardState<T, N>,
        cache: &mut PredictCache<T>,
        x: T,
    ) -> Option<T> {
        let u = self.bin_coordinate(x) - self.half;
        let key = state.epoch;
        if let Some(p) = &cache.piece {
            if cache.key == key && u >= p.lo && u < p.hi {
                return Some(p.base + (u - p.lo) * p.slope);
            }
        }
        let line = match self.source {
            FeedforwardSource::PreviousPass | FeedforwardSource::Predicted => {
                state.last.map(|d| state.line(d))
            }
            FeedforwardSource::SameDirection => {
                Some(state.line(state.recording.unwrap_or(Direction::Forward)))
            }
            FeedforwardSource::BothPasses => {
                cache.piece = None;
                return self.predict(state, x);
            }
        };
        let Some(line) = line else {
            cache.piece = None;
            return None;
        };
        let (value, piece) = self.predict_piece(line, u);
        cache.key = key;
        cache.piece = piece;
        value
    }

    /// The feedforward bias at measured position `x` for the pass being
    /// recorded, or `None` if no usable earlier pass covers `x`.
    #[inline]
    pub fn predict<const N: usize>(&self, state: &FeedforwardState<T, N>, x: T) -> Option<T> {
        let current = state.recording.unwrap_or(Direction::Forward);
        match self.source {
            FeedforwardSource::PreviousPass | FeedforwardSource::Predicted => {
                self.predict_line(state.line(state.last?), x)
            }
            FeedforwardSource::SameDirection => self.predict_line(state.line(current), x),
            FeedforwardSource::BothPasses => {
                match (
                    self.predict_line(&state.forward, x),
                    self.predict_line(&state.backward, x),
                ) {
                    (Some(f), Some(b)) => Some(self.half * (f + b)),
                    (Some(v), None) | (None, Some(v)) => Some(v),
                    (None, None) => None,
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const N: usize = 64;

    fn ff(window: u16, source: FeedforwardSource) -> Feedforward<f32> {
        Feedforward::new(
            &FeedforwardParams {
                x_start: 0.0,
                x_end: 600.0,
                bins: 60,
                window,
                source,
                engage_after_passes: 0,
                turn_bins_per_sample: 0,
            },
            N,
        )
        .unwrap()
    }

    #[test]
    fn cached_prediction_equals_the_full_lookup() {
        // Every source, passes with gaps (unvisited bins), positions swept
        // both ways, jumping and outside the range: the cache must give
        // exactly what `predict` gives, also right after each new pass.
        for source in [
            FeedforwardSource::PreviousPass,
            FeedforwardSource::SameDirection,
            FeedforwardSource::BothPasses,
            FeedforwardSource::Predicted,
        ] {
            let f = ff(3, source);
            let mut s = FeedforwardState::<f32, N>::new();
            let mut cache = PredictCache::new();
            let mut checked = 0;
            for pass in 0..6 {
                let dir = if pass % 2 == 0 {
                    Direction::Forward
                } else {
                    Direction::Backward
                };
                f.begin_pass(&mut s, dir);
                let xs = (0..4000).map(|k| match k % 1000 {
                    // A sweep, then jumps across the line and beyond it.
                    n if n < 700 => -20.0 + n as f32 * 0.92,
                    n => ((n * 7919) % 700) as f32 - 30.0,
                });
                for (k, x) in xs.enumerate() {
                    let expected = f.predict(&s, x);
                    let got = f.predict_cached(&s, &mut cache, x);
                    assert_eq!(
                        got.map(f32::to_bits),
                        expected.map(f32::to_bits),
                        "{source:?} pass {pass} x {x}"
                    );
                    checked += usize::from(got.is_some());
                    // Record with a hole at 250..300 Å on odd passes.
                    if !(pass % 2 == 1 && (250.0..300.0).contains(&x)) && k < 700 {
                        f.record(&mut s, x, 0.01 * pass as f32 + (x / 50.0).sin());
                    }
                }
            }
            assert!(checked > 10_000, "{source:?}: only {checked} predictions");
        }
    }

    #[test]
    fn a_spread_turn_spans_the_samples_its_params_say() {
        // Counted against the turn itself: passes over every bin, then
        // continue_turn until nothing is pending.
        for source in [
            FeedforwardSource::PreviousPass,
            FeedforwardSource::Predicted,
        ] {
            for bins in [1u16, 2, 7, 60] {
                for budget in [1u16, 3, 16, 60, 1000] {
                    let params = FeedforwardParams {
                        bins,
                        window: if bins > 2 { 3 } else { 1 },
                        turn_bins_per_sample: budget,
                        ..*ff(1, source).params()
                    };
                    let f = Feedforward::<f32>::new(&params, N).unwrap();
                    let mut st = FeedforwardState::<f32, N>::new();
                    for (pass, dir) in [Direction::Forward, Direction::Backward, Direction::Forward]
                        .into_iter()
                        .enumerate()
                    {
                        f.begin_pass(&mut st, dir);
                        let mut samples = 0u32;
                        while st.turn_pending() && samples < 10_000 {
                            f.continue_turn(&mut st);
                            samples += 1;
                        }
                        if pass > 0 {
                            assert_eq!(
                                samples,
                                params.turn_samples(),
                                "{source:?}, {bins} bins, {budget} per sample"
                            );
                        }
                        for k in 0..u32::from(bins) * 2 {
                            let x = 600.0 * (k as f32 + 0.5) / (2.0 * f32::from(bins));
                            f.record(&mut st, x, 1.0 + x * 1e-3);
                        }
                    }
                }
            }
        }
        let mut at_once = *ff(5, FeedforwardSource::Predicted).params();
        assert_eq!(at_once.turn_samples(), 1);
        at_once.turn_bins_per_sample = 16;
        assert_eq!(
            at_once.turn_samples(),
            8,
            "60 bins, 16 per sample, two stages"
        );
        at_once.bins = 200;
        assert_eq!(
            at_once.turn_samples(),
            25,
            "200 bins, 16 per sample, two stages"
        );
    }

    #[test]
    fn a_spread_turn_gives_the_same_lines_only_later() {
        // The same passes into a feedforward that turns at once and one
        // that turns 7 bins per sample (`turn_bins_per_sample`): while the
        // spread turn runs, its predictions are those of the lines before
        // the turn; once it is done, its lines equal the immediate ones to
        // the bit, for every source. A turn still running when the next
        // pass begins is finished there (the short last pass).
        for source in [
            FeedforwardSource::PreviousPass,
            FeedforwardSource::SameDirection,
            FeedforwardSource::BothPasses,
            FeedforwardSource::Predicted,
        ] {
            let at_once = ff(5, source);
            let mut spread_params = *at_once.params();
            spread_params.turn_bins_per_sample = 7;
            let spread = Feedforward::<f32>::new(&spread_params, N).unwrap();
            let mut a = FeedforwardState::<f32, N>::new();
            let mut b = FeedforwardState::<f32, N>::new();
            let xs: [f32; 61] = core::array::from_fn(|k| 5.0 + 9.8 * k as f32);
            for pass in 0..12usize {
                let dir = if pass % 2 == 0 {
                    Direction::Forward
                } else {
                    Direction::Backward
                };
                let before = a.clone();
                at_once.begin_pass(&mut a, dir);
                spread.begin_pass(&mut b, dir);
                let mut samples = 0;
                while b.turn_pending() {
                    // What a pending turn predicts from: the lines before
                    // it (the same-direction line is not the one turned).
                    let old = if source == FeedforwardSource::SameDirection {
                        &a
                    } else {
                        &before
                    };
                    for &x in &xs {
                        assert_eq!(
                            spread.predict(&b, x).map(f32::to_bits),
                            at_once.predict(old, x).map(f32::to_bits),
                            "{source:?} pass {pass} x {x} while turning"
                        );
                    }
                    spread.continue_turn(&mut b);
                    samples += 1;
                    // The last pass is cut short: its next begin_pass
                    // finishes the turn.
                    if pass == 10 && samples == 3 {
                        break;
                    }
                }
                if pass > 0 && pass != 10 {
                    // 60 bins, 7 per sample: 9 samples to smooth, with the
                    // predictor 9 more for its update.
                    let expected = if source == FeedforwardSource::Predicted {
                        18
                    } else {
                        9
                    };
                    assert_eq!(spread_params.turn_samples(), expected, "{source:?}");
                    assert_eq!(samples, expected, "{source:?} pass {pass}");
                }
                if pass != 10 {
                    assert_eq!(a.generation(), b.generation());
                    assert_eq!(a.completed(), b.completed());
                    for &x in &xs {
                        assert_eq!(
                            spread.predict(&b, x).map(f32::to_bits),
                            at_once.predict(&a, x).map(f32::to_bits),
                            "{source:?} pass {pass} x {x}"
                        );
                        assert_eq!(
                            spread.rate_at(&b, x).to_bits(),
                            at_once.rate_at(&a, x).to_bits()
                        );
                    }
                }
                for (k, &x) in xs.iter().enumerate() {
                    let v = 0.002 * pass as f32 + (x / 40.0).sin() * 0.05 + 1e-4 * k as f32;
                    // A gap on some passes: unvisited bins.
                    if !(pass % 3 == 1 && (200.0..260.0).contains(&x)) {
                        at_once.record(&mut a, x, v);
                        spread.record(&mut b, x, v);
                    }
                }
            }
            assert_eq!(
                at_once.predictor_noise(&a),
                spread.predictor_noise(&b),
                "{source:?}"
            );
        }
    }

    #[test]
    fn the_predicted_source_extrapolates_a_pass_to_pass_trend() {
        // A linear profile rising 1 mV per pass, scanned forward and
        // backward: a linear sequence per bin, which the predictor's level
        // + trend continues exactly (to rounding) once its trend has
        // converged, while the previous pass stays one pass behind. Bins
        // 20 … 24 get no value in the last pass (the law could not tell
        // it): they have no prediction, like bins the pass did not visit.
        let profile = |x: f32, pass: usize| -1.3 + 1e-4 * x + 1e-3 * pass as f32;
        let sources = [
            FeedforwardSource::Predicted,
            FeedforwardSource::PreviousPass,
        ];
        let fs = sources.map(|source| ff(1, source));
        let mut states = sources.map(|_| FeedforwardState::<f32, N>::new());
        let passes = 400;
        for pass in 0..=passes {
            let dir = if pass % 2 == 0 {
                Direction::Forward
            } else {
                Direction::Backward
            };
            for (f, s) in fs.iter().zip(states.iter_mut()) {
                f.begin_pass(s, dir);
                if pass == passes {
                    continue;
                }
                for n in 0..600 {
                    let x = n as f32 + 0.5;
                    let x = if dir == Direction::Forward {
                        x
                    } else {
                        600.0 - x
                    };
                    if pass + 1 == passes && (200.0..250.0).contains(&x) {
                        continue;
                    }
                    f.record(s, x, profile(x, pass));
                }
            }
        }
        // Inside the gap there is no prediction (the loop holds its last).
        assert_eq!(fs[0].predict(&states[0], 225.0), None);
        let outside_gap = |x: &f32| !(195.0..255.0).contains(x);
        for x in (1..59).map(|i| 10.0 * i as f32 + 5.0).filter(outside_gap) {
            let expected = profile(x, passes);
            let predicted = fs[0].predict(&states[0], x).unwrap();
            let previous = fs[1].predict(&states[1], x).unwrap();
            assert!(
                (predicted - expected).abs() < 5e-5,
                "x {x}: predicted {predicted}, the next pass is {expected}"
            );
            assert!(
                ((expected - previous) - 1e-3).abs() < 2e-5,
                "x {x}: {previous}"
            );
        }
        // The predictor reports its noise levels; the other sources have none.
        assert!(fs[0].predictor_noise(&states[0]).is_some());
        assert!(fs[1].predictor_noise(&states[1]).is_none());
        assert!(fs[0].learns_on_point() && !fs[1].learns_on_point());
    }

    /// Scans one pass of `profile` with a non-uniform speed profile.
    fn scan(
        f: &Feedforward<f32>,
        s: &mut FeedforwardState<f32, N>,
        dir: Direction,
        profile: impl Fn(f32) -> f32,
    ) {
        f.begin_pass(s, dir);
        let steps = 5000;
        for n in 0..steps {
            // x(t) with speed varying 0.5x … 1.5x along the line.
            let t = n as f32 / steps as f32;
            let p = t - 0.5 * (core::f32::consts::TAU * t).sin() / core::f32::consts::TAU;
            let x = match dir {
                Direction::Forward => 600.0 * p,
                Direction::Backward => 600.0 * (1.0 - p),
            };
            f.record(s, x, profile(x));
        }
    }

    /// One forward pass of `profile` at constant speed, `per_bin` samples
    /// in each of the 60 bins, then the turn (which keeps it).
    fn uniform_pass(
        f: &Feedforward<f32>,
        s: &mut FeedforwardState<f32, N>,
        per_bin: u32,
        profile: impl Fn(f32) -> f32,
    ) {
        f.begin_pass(s, Direction::Forward);
        let samples = 60 * per_bin;
        for n in 0..samples {
            let x = 600.0 * (n as f32 + 0.5) / samples as f32;
            f.record(s, x, profile(x));
        }
        f.begin_pass(s, Direction::Backward);
    }

    /// After a gap (`restart_prediction`) the predictor takes the next
    /// pass as a first one: a dip that jumped is predicted where it is,
    /// while without the restart the trend it learned before, and the
    /// jump taken for one, carry on.
    #[test]
    fn a_restarted_prediction_starts_from_the_next_pass() {
        let predicted_after = |restart: bool| {
            let f = ff(1, FeedforwardSource::Predicted);
            let mut s = FeedforwardState::<f32, N>::new();
            // Eight passes rising 1 mV per pass, then the dip 0.2 V away.
            for k in 0..8 {
                uniform_pass(&f, &mut s, 2, |_| 1e-3 * k as f32);
            }
            if restart {
                f.restart_prediction(&mut s);
            }
            uniform_pass(&f, &mut s, 2, |_| 0.2);
            f.predict(&s, 300.0).unwrap()
        };
        let restarted = predicted_after(true);
        assert!((restarted - 0.2).abs() < 1e-6, "{restarted}");
        let carried = predicted_after(false);
        assert!((carried - 0.2).abs() > 0.01, "{carried}");
        // The other sources hold no history to restart: nothing changes.
        let f = ff(1, FeedforwardSource::PreviousPass);
        let mut s = FeedforwardState::<f32, N>::new();
        uniform_pass(&f, &mut s, 2, |x| 1e-4 * x);
        let before = f.predict(&s, 300.0);
        f.restart_prediction(&mut s);
        assert_eq!(f.predict(&s, 300.0), before);
    }

    #[test]
    fn the_rate_is_the_lines_slope_at_its_scan_speed() {
        // A ramp of 1 mV/Å over 10 Å bins, 4 samples per bin: 10 mV per
        // bin, 2.5 mV per sample, wherever the tip is and however far
        // ahead the rate looks (a ramp's secants are all its slope).
        for lookahead in [0, 4, 40, 10_000] {
            let f = ff(1, FeedforwardSource::PreviousPass).with_rate_lookahead(lookahead);
            let mut s = FeedforwardState::<f32, N>::new();
            assert_eq!(f.rate_at(&s, 300.0), 0.0, "nothing recorded yet");
            uniform_pass(&f, &mut s, 4, |x| 1e-3 * x);
            for x in [5.0, 155.0, 300.0, 595.0] {
                let r = f.rate_at(&s, x);
                assert!(
                    (r - 2.5e-3).abs() < 1e-7,
                    "lookahead {lookahead}, x {x}: {r}"
                );
            }
        }
    }

    #[test]
    fn the_cached_rate_equals_the_direct_one() {
        // Through passes in both directions (each turn changes the line the
        // rate is read from) and for every source, sample by sample.
        for source in [
            FeedforwardSource::PreviousPass,
            FeedforwardSource::SameDirection,
            FeedforwardSource::BothPasses,
        ] {
            let f = ff(3, source).with_rate_lookahead(30);
            let mut s = FeedforwardState::<f32, N>::new();
            let mut cache = RateCache::new();
            let profile = |x: f32| 1e-4 * x + if x > 310.0 { 0.05 } else { 0.0 };
            let mut compared = 0;
            for (pass, dir) in [Direction::Forward, Direction::Backward]
                .into_iter()
                .cycle()
                .take(5)
                .enumerate()
            {
                f.begin_pass(&mut s, dir);
                for n in 0..3000 {
                    let p = (n as f32 + 0.5) / 3000.0;
                    let x = match dir {
                        Direction::Forward => 600.0 * p,
                        Direction::Backward => 600.0 * (1.0 - p),
                    };
                    let cached = f.rate_at_cached(&s, &mut cache, x);
                    assert_eq!(cached, f.rate_at(&s, x), "{source:?} pass {pass} x {x}");
                    compared += usize::from(cached > 0.0);
                    f.record(&mut s, x, profile(x));
                }
            }
            assert!(compared > 1000, "{source:?}: only {compared} nonzero rates");
        }
    }

    #[test]
    fn the_rate_of_a_step_reaches_as_far_as_the_lookahead() {
        // A 60 mV step between bins 29 and 30, 5 samples per bin. Looking
        // 0 samples ahead: only the two bins beside the step see it, at
        // 60 mV / 5 samples. Looking 10 samples (2 bins) ahead: the secants
        // span 2 bins (30 mV per bin) and every bin centre within 2 bins
        // of the step (at 29.5 + ½ in bin units) sees it: bins 28 … 31.
        let step = |x: f32| if x < 300.0 { 0.0 } else { 0.06 };
        let bin = |i: usize| 10.0 * i as f32 + 5.0;
        let f = ff(1, FeedforwardSource::PreviousPass);
        let mut s = FeedforwardState::<f32, N>::new();
        uniform_pass(&f, &mut s, 5, step);
        for i in 0..60 {
            let r = f.rate_at(&s, bin(i));
            let expect = if i == 29 || i == 30 { 0.06 / 5.0 } else { 0.0 };
            assert!((r - expect).abs() < 1e-7, "bin {i}: {r}");
        }
        let f = f.with_rate_lookahead(10);
        let mut s = FeedforwardState::<f32, N>::new();
        uniform_pass(&f, &mut s, 5, step);
        for i in 0..60 {
            let r = f.rate_at(&s, bin(i));
            let expect = if (28..=31).contains(&i) {
                0.03 / 5.0
            } else {
                0.0
            };
            assert!((r - expect).abs() < 1e-7, "bin {i}: {r}");
        }
        // Outside the line: the nearest bin's rate, never a panic.
        assert_eq!(f.rate_at(&s, -1e6), f.rate_at(&s, 5.0));
        assert_eq!(f.rate_at(&s, 1e6), f.rate_at(&s, 595.0));
    }

    #[test]
    fn predicts_previous_line_at_arbitrary_x_and_speed() {
        let f = ff(1, FeedforwardSource::PreviousPass);
        let mut s = FeedforwardState::<f32, N>::new();
        assert_eq!(f.predict(&s, 100.0), None);
        // A linear profile: bin means are the profile at bin centres (up to
        // the speed change within a bin, which shifts a bin's mean position
        // by < 1 % of its width here), and linear interpolation between
        // centres is exact for a line.
        let profile = |x: f32| -1.3 + 1e-4 * x;
        scan(&f, &mut s, Direction::Forward, profile);
        f.begin_pass(&mut s, Direction::Backward);
        for &x in &[7.0f32, 123.4, 300.0, 512.5, 594.0] {
            let p = f.predict(&s, x).unwrap();
            let tol = 0.01 * 1e-4 * 10.0;
            assert!((p - profile(x)).abs() < tol, "x={x}: {p} vs {}", profile(x));
        }
        // Beyond the ends: the edge bin centres' values.
        assert!((f.predict(&s, -50.0).unwrap() - profile(5.0)).abs() < 1e-5);
        assert!((f.predict(&s, 900.0).unwrap() - profile(595.0)).abs() < 1e-5);
    }

    #[test]
    fn moving_mean_matches_direct_computation() {
        let window = 7u16;
        let f = ff(window, FeedforwardSource::PreviousPass);
        let mut s = FeedforwardState::<f32, N>::new();
        let profile = |x: f32| (x / 40.0).sin() * 0.05 + if x > 300.0 { 0.06 } else { 0.0 };
        scan(&f, &mut s, Direction::Forward, profile);
        // Reference: bin means computed directly, then a truncated window.
        let mut sum = [0.0f64; 60];
        let mut cnt = [0u32; 60];
        let steps = 5000;
        for n in 0..steps {
            let t = n as f32 / steps as f32;
            let p = t - 0.5 * (core::f32::consts::TAU * t).sin() / core::f32::consts::TAU;
            let x = 600.0 * p;
            let i = (x / 10.0) as usize;
            if i < 60 {
                sum[i] += profile(x) as f64;
                cnt[i] += 1;
            }
        }
        f.begin_pass(&mut s, Direction::Backward);
        for i in 0..60usize {
            let lo = i.saturating_sub(3);
            let hi = (i + 3).min(59);
            let vals: f64 = (lo..=hi).map(|j| sum[j] / cnt[j] as f64).sum();
            let expected = vals / (hi - lo + 1) as f64;
            let got = f.predict(&s, 10.0 * i as f32 + 5.0).unwrap() as f64;
            assert!(
                (got - expected).abs() < 1e-6,
                "bin {i}: {got} vs {expected}"
            );
        }
    }

    #[test]
    fn sources_pick_the_documented_pass() {
        let mut s = FeedforwardState::<f32, N>::new();
        let prev = ff(1, FeedforwardSource::PreviousPass);
        let same = ff(1, FeedforwardSource::SameDirection);
        let both = ff(1, FeedforwardSource::BothPasses);
        scan(&prev, &mut s, Direction::Forward, |_| 1.0);
        scan(&prev, &mut s, Direction::Backward, |_| 2.0);
        // Now recording a forward pass (begin_pass inside scan finished the
        // backward one).
        prev.begin_pass(&mut s, Direction::Forward);
        assert_eq!(prev.predict(&s, 300.0), Some(2.0));
        assert_eq!(same.predict(&s, 300.0), Some(1.0));
        assert_eq!(both.predict(&s, 300.0), Some(1.5));
    }

    #[test]
    fn generation_counts_completed_passes() {
        let f = ff(3, FeedforwardSource::PreviousPass);
        let mut s = FeedforwardState::<f32, N>::new();
        let g0 = s.generation();
        f.begin_pass(&mut s, Direction::Forward); // nothing recorded yet
        assert_eq!(s.generation(), g0);
        f.record(&mut s, 10.0, 1.0);
        f.begin_pass(&mut s, Direction::Backward);
        assert_eq!(s.generation(), g0 + 1);
    }

    #[test]
    fn rejects_bad_layout() {
        let mut p = FeedforwardParams::per_pixel(600.0, 60, 5);
        p.bins = 65;
        assert_eq!(
            Feedforward::<f32>::new(&p, N).unwrap_err().field,
            "feedforward.bins"
        );
        let p = FeedforwardParams::per_pixel(600.0, 60, 4);
        assert_eq!(
            Feedforward::<f32>::new(&p, N).unwrap_err().field,
            "feedforward.window"
        );
        let mut p = FeedforwardParams::per_pixel(600.0, 60, 5);
        p.x_end = -1.0;
        assert_eq!(
            Feedforward::<f32>::new(&p, N).unwrap_err().field,
            "feedforward.x_end"
        );
    }
}
