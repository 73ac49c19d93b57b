//! The 2DOF controller: feedback (ESC or STC) plus feedforward, with the
//! output clamp, anti-windup, slew limit and fault hold.
//!
//! ```text
//! Vb     = I + Vb_FF(x)              (for the image: no dither)
//! Vb_mod = clamp(Vb + dither)        (to the DAC)
//! I[n+1] = I[n] + ΔVb_feedback       (one integrator for both feedback laws)
//! ```
//!
//! * **One integrator.** ESC and STC each produce an increment per sample;
//!   the 2DOF controller owns the integral `I`, so anti-windup and bumpless
//!   transfer exist once.
//! * **Bumpless transfer.** Whenever the feedforward *source* changes —
//!   switched on or off, or a pass completed so predictions now come from a
//!   newer line — `I` absorbs the step so `Vb` is continuous. Changes of the
//!   prediction with x within a pass are the feedforward's job and pass
//!   through. Where the prediction has no data (an unvisited bin), the last
//!   feedforward value is held.
//! * **Clamp and slew.** `Vb` moves at most `slew_rate·Ts` per sample and
//!   stays in `[vb_min, vb_max]`; when either limit acts, `I` is set back to
//!   what the limited output implies (back-calculation), so it never winds
//!   up. `Vb_mod` is clamped to the same range.
//! * **Faults.** A Δf sample that is not finite or exceeds `delta_f_limit`,
//!   or a non-finite position, never reaches the output: the loop holds the
//!   last `Vb` (no dither) and latches a fault flag. It stays held until
//!   [`TwoDof::clear_faults`], after which it resumes from the held bias.

use crate::command::{Command, LoopView};
use crate::error::ParamError;
use crate::feedforward::{
    Direction, Feedforward, FeedforwardParams, FeedforwardState, PredictCache, RateCache,
};
use crate::law::{Feedback, FeedbackParams, FeedbackState, OperatingPoint};
use crate::num::{coefficient, level, Accumulator, Real};
use crate::spectrum::{Dip, DipPositions, Spectrum};

/// Output limits and input plausibility limits.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct LimitParams {
    /// Lowest bias the DAC may be given, V.
    pub vb_min: f32,
    /// Highest bias the DAC may be given, V.
    pub vb_max: f32,
    /// Largest bias rate of change, V/s.
    pub slew_rate: f32,
    /// Largest plausible |Δf|, Hz; beyond it a sample is a fault.
    pub delta_f_limit: f32,
}

impl LimitParams {
    /// ±10 V, 5 V/s, |Δf| ≤ 50 Hz.
    pub const fn default_limits() -> Self {
        Self {
            vb_min: -10.0,
            vb_max: 10.0,
            slew_rate: 5.0,
            delta_f_limit: 50.0,
        }
    }
}

impl Default for LimitParams {
    fn default() -> Self {
        Self::default_limits()
    }
}

/// Everything that configures the loop.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct ControllerParams {
    /// Sample period Ts, s (50 µs … 10 ms; paper 5 ms).
    pub ts: f32,
    /// The dip being tracked.
    pub dip: Dip,
    /// The feedback law.
    pub feedback: FeedbackParams,
    /// The feedforward line buffer.
    pub feedforward: FeedforwardParams,
    /// Output and input limits.
    pub limits: LimitParams,
}

/// Latched fault flags (bits).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Faults(pub u8);

impl Faults {
    /// A Δf sample was NaN or infinite.
    pub const DELTA_F_NOT_FINITE: u8 = 1 << 0;
    /// A Δf sample exceeded the configured limit.
    pub const DELTA_F_OUT_OF_RANGE: u8 = 1 << 1;
    /// A position sample was NaN or infinite.
    pub const POSITION_NOT_FINITE: u8 = 1 << 2;
    /// The law searched its whole re-acquisition range in vain and was set
    /// to stop then (`TrackerParams::hold_when_lost`): the loop holds
    /// until a host relocks it.
    pub const DIP_LOST: u8 = 1 << 3;

    /// Whether no fault is latched.
    pub fn is_clear(self) -> bool {
        self.0 == 0
    }

    /// Whether `bit` is latched.
    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// Per-sample status flags (bits; not latched).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct Status(pub u8);

impl Status {
    /// The output clamp limited Vb or Vb_mod.
    pub const CLAMPED: u8 = 1 << 0;
    /// The slew limit acted.
    pub const SLEW_LIMITED: u8 = 1 << 1;
    /// The loop is holding (a fault is latched).
    pub const HOLDING: u8 = 1 << 2;
    /// The feedforward contributed this sample.
    pub const FEEDFORWARD: u8 = 1 << 3;
    /// The loop had left the dip and is re-acquiring it (the tracker's
    /// recovery); the sample's bias is not a measurement.
    pub const RECOVERING: u8 = 1 << 4;
    /// The law searched its whole re-acquisition range without finding the
    /// dip (the tracker's recovery, [`crate::tracker::SEARCH_ATTEMPTS`]
    /// steps) and searches on: a host may relock.
    pub const DIP_LOST: u8 = 1 << 5;

    /// Whether `bit` is set.
    pub fn has(self, bit: u8) -> bool {
        self.0 & bit != 0
    }
}

/// What one step produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Output<T> {
    /// Bias for the image (feedback + feedforward, no dither), V.
    pub vb: T,
    /// Bias for the DAC (with dither, clamped), V.
    pub vb_mod: T,
    /// Feedforward part of `vb`, V.
    pub feedforward: T,
    /// ESC: gradient estimate ĝ (Hz/V); STC: error e_f (Hz).
    pub error: T,
    /// The loop's estimate of the dip parameter V∓ for the image, V: the
    /// tracker's model-based estimate; for ESC and STC the image bias `vb`.
    pub estimate: T,
    /// Status flags of this sample.
    pub status: Status,
}

/// 2DOF configuration in the loop's numeric type (immutable while running;
/// a new one can be swapped in between samples, bumplessly).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TwoDof<T> {
    feedback: Feedback<T>,
    feedforward: Feedforward<T>,
    vb_min: T,
    vb_max: T,
    max_step: T,
    delta_f_limit: T,
    operating_point: OperatingPoint,
    params: ControllerParams,
}

/// 2DOF running state with an `N`-bin feedforward buffer.
// In declaration order (`repr(C)`): the loop's scalars and the law's
// state first, the feedforward's bins last (see `SampleLoop`).
#[derive(Clone, Debug)]
#[repr(C)]
pub struct TwoDofState<T, const N: usize> {
    vb_mod: T,
    vb: T,
    integrator: Accumulator<T>,
    ff_value: T,
    ff_generation: u32,
    ff_enabled: bool,
    ff_was_used: bool,
    faults: Faults,
    ff_cache: PredictCache<T>,
    /// The feedforward's rate where it was last read.
    rate_cache: RateCache<T>,
    feedback: FeedbackState<T>,
    feedforward: FeedforwardState<T, N>,
}

impl<T: Real, const N: usize> TwoDofState<T, N> {
    /// A state holding bias `vb0` (V), feedforward off and empty.
    pub fn new(vb0: T) -> Self {
        Self {
            feedback: FeedbackState::Fresh,
            feedforward: FeedforwardState::new(),
            integrator: Accumulator::new(vb0),
            vb: vb0,
            ff_value: T::ZERO,
            ff_cache: PredictCache::new(),
            rate_cache: RateCache::new(),
            ff_generation: 0,
            ff_enabled: false,
            ff_was_used: false,
            vb_mod: vb0,
            faults: Faults::default(),
        }
    }

    /// The bias for the image (no dither), V.
    pub fn vb(&self) -> T {
        self.vb
    }

    /// Latched faults.
    pub fn faults(&self) -> Faults {
        self.faults
    }

    /// Whether the feedforward is switched on.
    pub fn feedforward_enabled(&self) -> bool {
        self.ff_enabled
    }

    /// The feedforward buffers.
    pub fn feedforward(&self) -> &FeedforwardState<T, N> {
        &self.feedforward
    }

    /// The feedback integrator I (Vb without feedforward), V.
    pub fn integrator(&self) -> T {
        self.integrator.value()
    }

    /// The running law's state.
    pub fn feedback(&self) -> &FeedbackState<T> {
        &self.feedback
    }

    /// Forgets the law's state: the next step starts it afresh from the
    /// current bias (a swap to another law).
    pub fn restart_feedback(&mut self) {
        self.feedback = FeedbackState::Fresh;
    }
}

impl<T: Real> TwoDof<T> {
    /// Builds and validates the loop. `spectrum` and `dips` (the dip
    /// positions at the first pixel) resolve the law's operating point (the
    /// STC reference, the tracker's background); the feedforward buffer
    /// capacity `capacity` is the `N` of the state.
    pub fn new(
        params: &ControllerParams,
        spectrum: &Spectrum,
        dips: DipPositions,
        capacity: usize,
    ) -> Result<Self, ParamError> {
        let ts = params.ts;
        ParamError::check(
            "ts",
            ts,
            crate::filter::TS_RANGE.0,
            crate::filter::TS_RANGE.1,
        )?;
        let feedback = Feedback::new(&params.feedback, spectrum, params.dip, dips, ts)?;
        let feedforward = Feedforward::new(&params.feedforward, capacity)?
            .with_rate_lookahead(feedback.rate_lookahead_samples().unwrap_or(0));
        let l = &params.limits;
        ParamError::check("limits.vb_min", l.vb_min, -100.0, 100.0)?;
        ParamError::check("limits.vb_max", l.vb_max, l.vb_min + 1e-3, 100.0)?;
        ParamError::check("limits.slew_rate", l.slew_rate, 1e-6, 1e6)?;
        ParamError::check("limits.delta_f_limit", l.delta_f_limit, 1e-3, 1e6)?;
        Ok(Self {
            feedback,
            feedforward,
            vb_min: level("limits.vb_min", l.vb_min, l.vb_min)?,
            vb_max: level("limits.vb_max", l.vb_max, l.vb_max)?,
            max_step: coefficient("limits.slew_rate", l.slew_rate, l.slew_rate * ts)?,
            delta_f_limit: level("limits.delta_f_limit", l.delta_f_limit, l.delta_f_limit)?,
            operating_point: feedback.operating_point(spectrum, params.dip, dips)?,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &ControllerParams {
        &self.params
    }

    /// The feedback law.
    pub fn feedback(&self) -> &Feedback<T> {
        &self.feedback
    }

    /// The feedforward learns the law's on-point bias: it predicts
    /// ([`crate::FeedforwardSource::Predicted`]) and the law tells it.
    #[inline]
    fn learns_on_point(&self) -> bool {
        self.feedforward.learns_on_point() && self.feedback.tells_on_point()
    }

    /// Where the law settles at the first pixel the loop was built for:
    /// the start bias (procedure step 2) and what Vb stands for.
    pub fn operating_point(&self) -> OperatingPoint {
        self.operating_point
    }

    /// The feedforward configuration.
    pub fn feedforward(&self) -> &Feedforward<T> {
        &self.feedforward
    }

    /// Starts a new scan pass in `direction` (ends the recording of the
    /// previous one). Call at every turn of the fast scan axis.
    pub fn begin_pass<const N: usize>(&self, state: &mut TwoDofState<T, N>, direction: Direction) {
        self.feedforward
            .begin_pass(&mut state.feedforward, direction);
    }

    /// Finishes a pass turn still spread over samples
    /// ([`crate::FeedforwardParams::turn_bins_per_sample`]) now: before
    /// this configuration is replaced by one that keeps the state.
    pub fn complete_turn<const N: usize>(&self, state: &mut TwoDofState<T, N>) {
        self.feedforward.complete_turn(&mut state.feedforward);
    }

    /// After a gap in the scan: the feedforward's predictor starts afresh
    /// from the next pass ([`Feedforward::restart_prediction`]).
    pub fn restart_prediction<const N: usize>(&self, state: &mut TwoDofState<T, N>) {
        self.feedforward.restart_prediction(&mut state.feedforward);
    }

    /// Switches the feedforward on or off (bumpless).
    pub fn set_feedforward<const N: usize>(&self, state: &mut TwoDofState<T, N>, enabled: bool) {
        state.ff_enabled = enabled;
    }

    /// Clears latched faults; the loop resumes from the held bias.
    pub fn clear_faults<const N: usize>(&self, state: &mut TwoDofState<T, N>) {
        state.faults = Faults::default();
        state.feedback.reprime();
    }

    /// Sets the bias (e.g. procedure step 2: move to the reference point),
    /// keeping the feedforward part as it is.
    pub fn set_bias<const N: usize>(&self, state: &mut TwoDofState<T, N>, vb: T) {
        let vb = vb.clamp_to(self.vb_min, self.vb_max);
        state.integrator.set(vb - state.ff_value);
        state.vb = vb;
        state.feedback.bias_set(vb);
    }

    fn hold<const N: usize>(&self, state: &mut TwoDofState<T, N>, fault: u8) -> Output<T> {
        state.faults.0 |= fault;
        let held = state.vb.clamp_to(self.vb_min, self.vb_max);
        Output {
            vb: held,
            vb_mod: held,
            feedforward: state.ff_value,
            error: T::ZERO,
            estimate: held,
            status: Status(Status::HOLDING),
        }
    }

    /// One sample from raw `f32` readings (a simulator, an `f32` front-end):
    /// the readings are checked for finiteness **before** they are
    /// converted to `T`, so a fixed-point loop latches the same faults as
    /// the `f32` loop (a NaN would otherwise convert to zero). Then as
    /// [`Self::step`].
    #[inline]
    pub fn step_f32<const N: usize>(
        &self,
        state: &mut TwoDofState<T, N>,
        delta_f: f32,
        x: f32,
    ) -> Output<T> {
        if !delta_f.is_finite() {
            return self.hold(state, Faults::DELTA_F_NOT_FINITE);
        }
        let delta_f = T::from_f32(delta_f);
        if !x.is_finite() {
            // Same precedence as `step`: an out-of-range Δf is reported first.
            if delta_f.abs_val() > self.delta_f_limit {
                return self.hold(state, Faults::DELTA_F_OUT_OF_RANGE);
            }
            return self.hold(state, Faults::POSITION_NOT_FINITE);
        }
        self.step(state, delta_f, T::from_f32(x))
    }

    /// One sample: `delta_f` (Hz) measured now and the measured fast-axis
    /// position `x` (Å). Returns the biases to image and to write.
    #[inline]
    pub fn step<const N: usize>(
        &self,
        state: &mut TwoDofState<T, N>,
        delta_f: T,
        x: T,
    ) -> Output<T> {
        if !delta_f.is_valid_input() {
            return self.hold(state, Faults::DELTA_F_NOT_FINITE);
        }
        if delta_f.abs_val() > self.delta_f_limit {
            return self.hold(state, Faults::DELTA_F_OUT_OF_RANGE);
        }
        if !x.is_valid_input() {
            return self.hold(state, Faults::POSITION_NOT_FINITE);
        }
        if !state.faults.is_clear() {
            return self.hold(state, 0);
        }

        // A pass turn spread over samples goes on before anything reads
        // the lines.
        self.feedforward.continue_turn(&mut state.feedforward);
        let ff_on = state.ff_enabled && self.feedforward.engaged(&state.feedforward);
        let view = LoopView {
            vb: state.vb,
            vb_written: state.vb_mod,
            max_step: self.max_step,
            vb_min: self.vb_min,
            vb_max: self.vb_max,
            predicted_rate: if ff_on && self.feedback.rate_lookahead_samples().is_some() {
                self.feedforward
                    .rate_at_cached(&state.feedforward, &mut state.rate_cache, x)
            } else {
                T::ZERO
            },
            on_point: self.learns_on_point(),
        };
        let (feedforward, ff_state) = (&self.feedforward, &state.feedforward);
        let law = self.feedback.step(&mut state.feedback, delta_f, &view, || {
            feedforward.predict(ff_state, x)
        });
        let dvb = match law.command {
            Command::Add(dvb) => dvb,
            Command::Hold => T::ZERO,
            Command::Lost => return self.hold(state, Faults::DIP_LOST),
            Command::MoveTo(target) => {
                state.integrator.set(target - state.ff_value);
                T::ZERO
            }
        };
        let (dither, error, estimate) = (law.dither, law.error, law.estimate);

        // Feedforward with bumpless transfer on every change of source.
        let mut status = 0u8;
        let prediction = if ff_on {
            self.feedforward
                .predict_cached(&state.feedforward, &mut state.ff_cache, x)
        } else {
            None
        };
        let used = state.ff_enabled && (prediction.is_some() || state.ff_was_used);
        let ff = match prediction {
            Some(p) => p,
            None if used => state.ff_value, // hold over an unvisited bin
            None => T::ZERO,
        };
        let generation = state.feedforward.generation();
        if used != state.ff_was_used || (used && generation != state.ff_generation) {
            state.integrator.add(state.ff_value - ff);
        }
        state.ff_generation = generation;
        state.ff_was_used = used;
        state.ff_value = ff;
        if used {
            status |= Status::FEEDFORWARD;
        }

        state.integrator.add(dvb);
        let wanted = state.integrator.value() + ff;
        // `ff + dither` first, so the written bias is one addition after the
        // integrator (the loop's next sample waits for it); equal to
        // `wanted + dither` up to one rounding, and exactly without dither.
        let wanted_mod = state.integrator.value() + (ff + dither);
        // Nothing limits the output (the common case): one predicted
        // branch, so the bias does not wait for the compares; the loop's
        // next sample depends on it.
        let within = wanted >= state.vb - self.max_step
            && wanted <= state.vb + self.max_step
            && wanted >= self.vb_min
            && wanted <= self.vb_max
            && wanted_mod >= self.vb_min
            && wanted_mod <= self.vb_max;
        let (vb, vb_mod) = if within {
            (wanted, wanted_mod)
        } else {
            self.limit(state, wanted, ff, dither, &mut status)
        };
        state.vb = vb;
        state.vb_mod = vb_mod;
        if law.lost {
            status |= Status::DIP_LOST;
        }
        if law.recovering {
            status |= Status::RECOVERING;
        } else {
            // Only measured biases teach the feedforward; a predicting one
            // learns the law's lag-free on-point bias where the law has
            // one (the bias itself for a law without an estimate), and
            // nothing from a sample the law cannot tell it for (far from
            // the operating point, where the lagging bias would teach the
            // next pass its lag).
            let learned = if self.learns_on_point() {
                law.on_point
            } else {
                Some(vb)
            };
            if let Some(v) = learned {
                self.feedforward.record(&mut state.feedforward, x, v);
            }
        }
        Output {
            vb,
            vb_mod,
            feedforward: ff,
            error,
            estimate: estimate.unwrap_or(vb),
            status: Status(status),
        }
    }

    /// Slew limit, then clamp to the safe range, with back-calculation of
    /// the integrator; returns `(vb, vb_mod)`. Out of line: most samples
    /// need none of it.
    #[cold]
    #[inline(never)]
    fn limit<const N: usize>(
        &self,
        state: &mut TwoDofState<T, N>,
        wanted: T,
        ff: T,
        dither: T,
        status: &mut u8,
    ) -> (T, T) {
        let lo = state.vb - self.max_step;
        let hi = state.vb + self.max_step;
        let mut vb = wanted.clamp_to(lo, hi);
        if vb != wanted {
            *status |= Status::SLEW_LIMITED;
        }
        let slewed = vb;
        vb = vb.clamp_to(self.vb_min, self.vb_max);
        if vb != slewed {
            *status |= Status::CLAMPED;
        }
        if vb != wanted {
            // Back-calculation: the integral is what the limited output implies.
            state.integrator.set(vb - ff);
        }
        let wanted_mod = vb + dither;
        let vb_mod = wanted_mod.clamp_to(self.vb_min, self.vb_max);
        if vb_mod != wanted_mod {
            *status |= Status::CLAMPED;
        }
        (vb, vb_mod)
    }
}

impl ControllerParams {
    /// Where this loop settles at the first pixel `dips` of `spectrum` (the
    /// start bias and what its bias stands for): the one place every
    /// simulator, board, firmware and host tool gets it from.
    pub fn operating_point(
        &self,
        spectrum: &Spectrum,
        dips: DipPositions,
    ) -> Result<OperatingPoint, ParamError> {
        Feedback::<f32>::new(&self.feedback, spectrum, self.dip, dips, self.ts)?
            .operating_point(spectrum, self.dip, dips)
    }

    /// The law's name.
    pub fn law(&self) -> &'static str {
        self.feedback.name()
    }
}
