//! Dip tracking that survives real samples (beyond the paper).
//!
//! The paper's STC holds Δf at a fixed Δf_ref. When the potential moves the
//! dip by 0.1–0.2 V, the dip also slides along the background parabola
//! (≈ 3.9 Hz/V at V⁻): its level moves by ~0.5 Hz, the operating point
//! drifts along the slope, and for large moves Δf_ref is no longer reached
//! on the dip at all: the loop parks on the background, the dip is lost.
//! Two changes fix it:
//!
//! 1. **Background removal.** The fitted parabola `b(V) = c1V² + c2V + c3`
//!    is evaluated at the bias actually written, passed through the same
//!    PLL model the plant has (step-invariant first-order section, one
//!    sample delay), and subtracted from the measured Δf. What remains is
//!    the PLL-filtered dip term `D(Vb − V∓)` alone, so the operating point
//!    `Vb − V∓` is fixed by the dip shape and rides with the dip.
//! 2. **A PI whose zero cancels the PLL pole.** With `C(s) = Kp + Ki/s`,
//!    `Ki/Kp = ω_PLL`, the open loop is `Kp·S·ω_PLL/s` (S the dip slope at
//!    the operating point): a first-order closed loop whose bandwidth
//!    `λ = Ki·S` is chosen directly, instead of the second-order loop the
//!    PLL pole makes of a pure integrator. With the roll-off of point 3
//!    λ stays the velocity constant (a dip moving at v lags by v/λ) and
//!    the slowest closed-loop pole moves to 1.12·λ (the other two are
//!    real, at 14.8·λ and 24·λ).
//! 3. **A controller with a bandwidth of its own.** A bare proportional
//!    term passes every sample's Δf noise to the bias unfiltered: a kick
//!    of Kp·σ per sample (≈ 1.4 mV RMS on the negative dip), whose rate of
//!    change, Kp·σ/Ts, grows without bound as the sample period shrinks.
//!    The loop's output slew limit (there to stop the bias from jumping
//!    volts, not to filter noise) then clips the kicks, and the
//!    integrator's anti-windup turns the clipping into a bias: the loop
//!    degraded as Ts shrank and lost the dip at 200 µs. So the PI acts on
//!    the error low-passed twice at ω_r = 20·λ (at least 400 s⁻¹, [`rolloff_omega`]), a
//!    corner fixed in s⁻¹, not in samples:
//!    `C(s) = Ki·(1 + s/ω_PLL)/s · 1/(1 + s/ω_r)²` and the open loop
//!    `K/s · 1/(1 + s/ω_r)²`, K = Ki·S, the same continuous-time loop at
//!    every Ts (the roll-off discretised by backward Euler, whose delay is
//!    the continuous pole's).
//!    Two poles, not one, because the slew limit bounds a *rate*: white
//!    noise of density A through one pole has a derivative of unbounded
//!    variance (its per-sample step grows as 1/√Ts against a limit that
//!    shrinks as Ts: at 100 µs under a constant noise density every pixel
//!    of the negative dip was flagged recovering, Φ* 34.8 dB), through two poles a derivative of RMS A·√(ω_r³/8): with
//!    A = 3 mHz/√Hz, λ = 20 s⁻¹ (ω_r = 400 s⁻¹) and Kp ≈ 0.07 V/Hz about
//!    0.6 V/s, inside the 5 V/s limit at every sample rate.
//!
//! Per sample (velocity form, one integrator in [`crate::twodof`]):
//!
//! ```text
//! y  = Δf − PLL(b(Vb_written))          dip term, Hz
//! e  = y_ref − y
//! ē  = ē + b_r·(e − ē)                   low-pass at ω_r, b_r = ω_r·Ts/(1 + ω_r·Ts)
//! ê  = ê + b_r·(ē − ê)                   and again
//! ΔVb = Ki·Ts·ê + Kp·(ê − ê_prev)
//! ```
//!
//! The signal `y` also says whether the loop is on the dip at all: off the
//! dip it is ≈ 0 on either side. [`TrackerStep::off_dip`] flags that per
//! sample; the loss counts only once it has lasted [`DETECT_TIME_S`] (the
//! raw `y` carries each sample's noise: at 50 µs and 3 mHz/√Hz, σ = 0.3 Hz,
//! and one sample in 25 of a loop sitting on the dip looks off it), and
//! [`Tracker::law_step`] re-acquires the dip (hold, then a widening search
//! around where the previous pass had it; see its docs). The 2DOF loop
//! ([`crate::twodof`]) only carries out the [`Command`] it returns.

use crate::command::{Command, LoopView};
use crate::error::{ParamError, Problem};
use crate::filter::FirstOrder;
use crate::num::{coefficient, level, Real};
use crate::spectrum::{Dip, DipPositions, Spectrum};

/// Time constant of the recovery's anchor, s: the bias while on the dip,
/// low-passed, is the search base when no earlier pass predicts the dip.
/// Long against the ≈ 0.2 s a loop runs away before it flags the loss,
/// short against the time a scan moves the dip by a width.
pub const ANCHOR_TIME_S: f32 = 1.0;

/// How long the dip term must stay below the off-dip level before the
/// loop counts the dip as lost and holds, s: one sample from Ts = 500 µs
/// up (the decision as it was), 10 samples at 50 µs, where a single
/// sample's noise (σ = 0.3 Hz at 3 mHz/√Hz) crosses the level one time in
/// 25 and a per-sample decision held the loop on noise (ten in a row: one
/// time in 10¹⁴). Short, because at a real loss every sample of delay lets
/// the integrator run further: 5 ms cost the island at 40 px, 10 min,
/// 1.5 dB at 200 µs; filtering `y` through the roll-off instead cost the
/// step sample at 10 min 5.6 dB.
pub const DETECT_TIME_S: f32 = 0.5e-3;

/// Search steps of one dip-loss re-acquisition: the base, then ±1 … ±6
/// dip widths around it. A dip not found in them has moved further than
/// the loop can follow (a tip change, a jump of the sample's potential):
/// the tracker flags it ([`TrackerState::search_exhausted`], the loop's
/// `Status::DIP_LOST`) and searches on: the scan may bring the dip back
/// into range (an island edge between coarse pixels does), and a host may
/// relock.
pub const SEARCH_ATTEMPTS: u8 = 13;

/// Corner of the error's low-pass in units of the loop bandwidth λ:
/// `ω_r = 20·λ`, twice. The two poles cost the open loop `λ/s` at its
/// crossover 2·atan(1/20) ≈ 6° of phase (closed-loop poles all real, at
/// 1.12, 14.8 and 24·λ) and cut the proportional path's noise above ω_r
/// by 40 dB per decade. Measured on the island (`sqdm simulate
/// --controller tracker`): against no roll-off, 2 h unchanged (76.0 dB),
/// 15 min 60.1 against 60.7 dB. A lower corner lags more at fast scans, a
/// higher one lets more noise into the bias' slew (∝ ω_r^1.5: 1.6 V/s at
/// 40·λ against 0.6 V/s). Where ω_r lies beyond Nyquist (at Ts = 10 ms,
/// ω_r·Ts = 4) the backward-Euler section passes the error nearly
/// unchanged: there the sampling itself limits the bandwidth.
pub const ROLLOFF_PER_BANDWIDTH: f32 = 20.0;

/// The default corner of [`TrackerStep::on_point`]'s correction low-pass
/// in units of the loop bandwidth λ ([`TrackerParams::on_point_corner`]).
/// Any unity-gain low-pass of the correction `e/S` added to `PLL(Vb)`
/// cancels a first-order loop's velocity lag
/// (`PLL(Vb) + LP(V − PLL(Vb))` misses the dip only by `s²/((s + λ)(s +
/// ω_c))`: acceleration), so the corner trades what is left of the lag
/// against the Δf noise the correction carries.
pub const ON_POINT_PER_BANDWIDTH: f32 = 1.0;

/// How far from the operating point, in dip widths, the on-point
/// correction is trusted: beyond it the dip's slope is no longer the
/// linear one `e/S` assumes, and off the dip `e` says nothing of where it
/// is ([`TrackerStep::on_point`] is then `None`).
pub const ON_POINT_RANGE_WIDTHS: f32 = 0.5;

/// The lowest roll-off corner, s⁻¹: 20·λ at the scheduled λ = 20 s⁻¹. A
/// slower loop keeps it (its Kp, ∝ λ, passes proportionally less noise,
/// so it needs no lower corner), because a corner near the PLL's pole
/// costs a slow loop its margin at the sample's edges: with 20·λ, λ = 1
/// ran off the negative dip on the island at 2 h (Φ* 54.6 → 47.5 dB, 782
/// pixels recovered), λ = 3 fell 67.1 → 65.9 dB.
pub const ROLLOFF_MIN_OMEGA: f32 = 400.0;

/// The roll-off's corner for loop bandwidth λ (s⁻¹):
/// `max(ROLLOFF_PER_BANDWIDTH·λ, ROLLOFF_MIN_OMEGA)`.
pub fn rolloff_omega(bandwidth: f32) -> f32 {
    (ROLLOFF_PER_BANDWIDTH * bandwidth).max(ROLLOFF_MIN_OMEGA)
}

/// Tracker parameters (units in the field docs).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct TrackerParams {
    /// Operating point: offset from the dip minimum in dip widths, on the
    /// inner slope (positive for the negative dip, negative for the
    /// positive dip).
    pub offset_widths: f32,
    /// Closed-loop bandwidth λ, s⁻¹.
    pub bandwidth: f32,
    /// PLL bandwidth ω_PLL of the plant, rad/s (the PI zero and the
    /// background's PLL model).
    pub pll_omega: f32,
    /// Background removal on (off: the PI runs on the raw Δf, as the STC).
    pub remove_background: bool,
    /// Fraction of the dip depth below which |y| counts as "off the dip".
    pub off_dip_fraction: f32,
    /// Time off the dip after which the 2DOF loop re-acquires it, s
    /// (0: never). It must exceed the PLL's settling (≈ 3/ω_PLL), or a
    /// search step is judged before the PLL shows where it landed.
    pub recover_after_s: f32,
    /// After a whole re-acquisition search in vain ([`SEARCH_ATTEMPTS`]
    /// steps): `true` holds the bias and latches `Faults::DIP_LOST`, for a
    /// host that relocks (`sqdm ctl lock --hold` sets it; the scan pauses
    /// with the loop); `false`, the default, searches on, flagging
    /// `Status::DIP_LOST` (with nobody to relock, the scan may bring the
    /// dip back: an island edge between coarse pixels does).
    #[cfg_attr(feature = "serde", serde(default))]
    pub hold_when_lost: bool,
    /// Adaptive bandwidth (see [`AdaptiveBandwidth`]); `None`: the loop
    /// runs at `bandwidth` always.
    #[cfg_attr(feature = "serde", serde(default))]
    pub adaptive: Option<AdaptiveBandwidth>,
    /// Corner of the on-point correction's low-pass
    /// ([`TrackerStep::on_point`], what a predicting feedforward learns),
    /// in units of `bandwidth`, 0.25 … 8 (default
    /// [`ON_POINT_PER_BANDWIDTH`], 1; a parameter file may leave it out).
    /// Higher follows a feedforward that is off at a sharp edge more
    /// closely and lets more Δf noise into what the predictor learns
    /// (README "A feedforward that predicts": 1.75 holds the step at 10
    /// min per map after a lead-in line on every seed, and costs scans of
    /// 60 px 1.1–1.3 dB). Added in protocol version 9.
    #[cfg_attr(feature = "serde", serde(default = "default_on_point_corner"))]
    pub on_point_corner: f32,
}

/// A parameter file without `on_point_corner`: the default.
#[cfg(feature = "serde")]
fn default_on_point_corner() -> f32 {
    ON_POINT_PER_BANDWIDTH
}

/// A loop bandwidth that follows what the scan needs, between
/// `bandwidth_min` and the tracker's `bandwidth` (its maximum here).
///
/// One bandwidth is a compromise: every unit of it lets Δf noise into the
/// bias, and every unit less lets the loop lag further behind a moving
/// dip (v/λ). On a smooth sample 10 s⁻¹ or less is best, at an edge 28
/// or more (measured with the simulator; see README). So the loop gain is scaled per sample
/// by the larger of two demands, each in `bandwidth_min … bandwidth`:
///
/// * **Predicted** (ahead of an edge): where the feedforward's line (the
///   previous pass) changes at r V/s within `lookahead_s` of the tip's
///   position ([`crate::Feedforward::rate_at`]), the loop needs
///   λ = r / (lag_widths·w) to stay within `lag_widths` dip widths of it.
/// * **Measured** (what the prediction missed): the filtered error,
///   low-passed at the maximum bandwidth and read as the distance from the
///   operating point, raises the bandwidth linearly from `bandwidth_min`
///   to the maximum at `full_at_widths` dip widths.
///
/// The gain scales the filtered error the PI acts on (its zero and the
/// roll-off stay where they are); it changes smoothly, the measured
/// demand through its low-pass, the predicted one with the line. Per
/// sample it costs one low-pass, three multiplications and two compares.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(deny_unknown_fields))]
pub struct AdaptiveBandwidth {
    /// The lowest bandwidth, s⁻¹ (where the loop keeps up).
    pub bandwidth_min: f32,
    /// The lag the loop may have behind the dip the feedforward predicts,
    /// in dip widths: a dip predicted to move at r V/s gets
    /// λ = r / (lag_widths·w) (within `bandwidth_min … bandwidth`).
    pub lag_widths: f32,
    /// How far ahead along the line the predicted rate is read, s.
    pub lookahead_s: f32,
    /// The tracking error, in dip widths, at which the bandwidth reaches
    /// the tracker's `bandwidth` (what the prediction missed; 0: off).
    pub full_at_widths: f32,
}

/// The adaptive tracker's maximum bandwidth, s⁻¹ (capped at 0.2/Ts): for
/// the edges of the island at 15 min per map and the 60 mV step (README,
/// "A bandwidth that adapts").
pub const ADAPTIVE_BANDWIDTH_MAX: f32 = 32.0;

impl AdaptiveBandwidth {
    /// The default: 8 s⁻¹ where the loop keeps up, a lag of 0.08 widths
    /// (1.8 mV on the negative dip) allowed behind a predicted move, read
    /// 0.2 s ahead, the full bandwidth at a tracking error of 0.1 widths.
    /// One setting for every sample and scan speed, chosen from the
    /// measured grid in README ("A bandwidth that adapts") as the one that
    /// meets the island at 2 h and 15 min and the step at 2 h together.
    pub const DEFAULT: Self = Self {
        bandwidth_min: 8.0,
        lag_widths: 0.08,
        lookahead_s: 0.2,
        full_at_widths: 0.1,
    };
}

impl TrackerParams {
    /// Operating point at the steepest point of a Gaussian dip (1/√2 widths
    /// from its centre), bandwidth `bandwidth`, ω_PLL = 10 s⁻¹.
    pub const fn for_dip(dip: Dip, bandwidth: f32) -> Self {
        Self {
            offset_widths: match dip {
                Dip::Negative => 0.7,
                Dip::Positive => -0.7,
            },
            bandwidth,
            pll_omega: 10.0,
            remove_background: true,
            off_dip_fraction: 0.1,
            recover_after_s: 0.3,
            hold_when_lost: false,
            adaptive: None,
            on_point_corner: ON_POINT_PER_BANDWIDTH,
        }
    }

    /// sqdm's default tracker for `dip` at sample period `ts`: the
    /// steepest point, the [`AdaptiveBandwidth::DEFAULT`] between 8 s⁻¹
    /// and [`ADAPTIVE_BANDWIDTH_MAX`], both capped at what the sampling
    /// allows (0.2/Ts: 20 s⁻¹ at 10 ms).
    pub fn adaptive(dip: Dip, ts: f32) -> Self {
        let cap = if ts > 0.0 {
            0.2 / ts
        } else {
            ADAPTIVE_BANDWIDTH_MAX
        };
        let max = ADAPTIVE_BANDWIDTH_MAX.min(cap);
        Self {
            adaptive: Some(AdaptiveBandwidth {
                bandwidth_min: AdaptiveBandwidth::DEFAULT.bandwidth_min.min(max),
                ..AdaptiveBandwidth::DEFAULT
            }),
            ..Self::for_dip(dip, max)
        }
    }
}

/// Tracker configuration in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tracker<T> {
    c1: T,
    c2: T,
    c3: T,
    pll: FirstOrder<T>,
    /// The error's low-pass at ω_r = [`rolloff_omega`] (run twice).
    rolloff: FirstOrder<T>,
    /// The on-point correction's low-pass ([`TrackerParams::on_point_corner`]·λ).
    on_point_lp: FirstOrder<T>,
    /// `1/b` of the PLL model: its inverse, `x[n−1] = u[n−1] + (u[n] −
    /// u[n−1])/b`.
    pll_inverse_gain: T,
    /// Largest on-point correction trusted, V ([`ON_POINT_RANGE_WIDTHS`]
    /// dip widths).
    on_point_range: T,
    reference: T,
    /// Per-sample integral gain plus proportional gain: the increment is
    /// `pi_gain·e[n] − proportional_gain·e[n−1]` (= ki·Ts·e + kp·(e[n] − e[n−1])).
    pi_gain: T,
    proportional_gain: T,
    off_dip_level: T,
    width: T,
    inverse_slope: T,
    offset_t: T,
    slope: f32,
    operating_offset: f32,
    /// Samples off the dip before a search step (0: no recovery).
    recover_after: u32,
    /// Samples on the dip after which a search is over (four detection
    /// periods).
    settled_after: u32,
    /// Samples off the dip before the loss counts ([`DETECT_TIME_S`]).
    detect_after: u32,
    /// Per-sample gain of the anchor's low-pass, Ts / [`ANCHOR_TIME_S`].
    anchor_gain: T,
    adapt: Option<Adapt<T>>,
    params: TrackerParams,
}

/// [`AdaptiveBandwidth`] in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Adapt<T> {
    /// `bandwidth_min / bandwidth` (the largest gain is 1).
    gain_min: T,
    /// Gain per Hz of low-passed error: `(1 − gain_min) / (S·w·full_at_widths)`.
    gain_per_error: T,
    /// Gain per V/sample of predicted rate: `1 / (Ts·lag_widths·w·λ)`.
    gain_per_rate: T,
    /// [`AdaptiveBandwidth::lookahead_s`] in samples.
    lookahead_samples: u32,
    /// The error's low-pass at the maximum bandwidth.
    lowpass: FirstOrder<T>,
}

/// Tracker running state: the PI and background model, and the dip-loss
/// recovery.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerState<T> {
    background: T,
    bias: T,
    /// The error low-passed once at ω_r (ē), Hz.
    half_filtered_error: T,
    /// The error low-passed twice at ω_r (ê), Hz.
    filtered_error: T,
    /// ê at the previous sample, Hz.
    previous_error: T,
    /// ê low-passed for the adaptive bandwidth, Hz.
    lag_error: T,
    /// The PLL-inverted `e/S` low-passed for [`TrackerStep::on_point`], V.
    on_point_correction: T,
    /// `e/S` of the previous sample, V.
    previous_correction: T,
    /// The bias written the period before the last, V.
    previous_written: T,
    /// The on-point filter ran last sample (else it starts again).
    on_point_primed: bool,
    error_valid: bool,
    primed: bool,
    recovery: Recovery<T>,
}

/// The dip-loss recovery's state (see [`Tracker::supervise`]).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Recovery<T> {
    /// Consecutive samples off the dip (0 while on it).
    off_dip_samples: u32,
    /// Off the dip for [`DETECT_TIME_S`] or more: the loss is real.
    lost: bool,
    /// The bias the loop is moving to, if a search step is under way.
    target: Option<T>,
    /// The fixed centre of the current search.
    search_base: Option<T>,
    /// The on-dip bias, low-passed over [`ANCHOR_TIME_S`].
    anchor: T,
    /// Consecutive samples on the dip.
    on_dip_samples: u32,
    /// Search steps taken in the current search.
    attempt: u8,
    /// The current search has tried every step once.
    exhausted: bool,
}

impl<T: Real> TrackerState<T> {
    /// A fresh state at bias `vb` (V; the recovery's first anchor), primed
    /// by the first sample.
    pub fn new(vb: T) -> Self {
        Self {
            background: T::ZERO,
            bias: T::ZERO,
            half_filtered_error: T::ZERO,
            filtered_error: T::ZERO,
            previous_error: T::ZERO,
            lag_error: T::ZERO,
            on_point_correction: T::ZERO,
            previous_correction: T::ZERO,
            previous_written: T::ZERO,
            on_point_primed: false,
            error_valid: false,
            primed: false,
            recovery: Recovery {
                off_dip_samples: 0,
                lost: false,
                target: None,
                search_base: None,
                anchor: vb,
                on_dip_samples: 0,
                attempt: 0,
                exhausted: false,
            },
        }
    }

    /// The bias was set from outside (procedure step 2, a kick): it is the
    /// recovery's anchor from now on.
    pub fn bias_set(&mut self, vb: T) {
        self.restart_recovery();
        self.recovery.anchor = vb;
    }

    /// A new start (a relock, a resumed hold): no loss, no search under way.
    fn restart_recovery(&mut self) {
        let r = &mut self.recovery;
        r.off_dip_samples = 0;
        r.lost = false;
        r.target = None;
        r.search_base = None;
        r.on_dip_samples = 0;
        r.attempt = 0;
        r.exhausted = false;
    }

    /// The current re-acquisition has tried all [`SEARCH_ATTEMPTS`] steps
    /// without finding the dip (it searches on).
    pub fn search_exhausted(&self) -> bool {
        self.recovery.exhausted
    }

    /// Whether the loop is off the dip or re-acquiring it (its bias is then
    /// no measurement).
    pub fn recovering(&self) -> bool {
        self.recovery.target.is_some() || self.recovery.lost
    }

    /// Forget the last error (after a hold or a jump of the bias), so the
    /// proportional term does not kick. The PLL models keep running: they
    /// follow the written bias, which is what the plant's PLL sees.
    pub fn reprime(&mut self) {
        self.error_valid = false;
        self.restart_recovery();
    }
}

/// What one tracker step produces.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackerStep<T> {
    /// Increment of the bias integrator, V.
    pub dvb: T,
    /// Control error e = y_ref − y, Hz.
    pub error: T,
    /// The dip term is below the off-dip level: the loop is not on the dip.
    pub off_dip: bool,
    /// Model-based estimate of the dip parameter V∓ (PLL-filtered), V:
    /// `PLL(Vb) − offset − e/S`, the bias the PLL is responding to,
    /// corrected by what the measured error says about the distance to the
    /// operating point. Unlike Vb it carries no loop lag (only the PLL's).
    pub estimate: T,
    /// The bias that would have held the loop on its operating point, V:
    /// the bias written plus the distance `e/S` says it had to the
    /// operating point, free of the loop's lag and of the PLL's: what a
    /// predicting feedforward learns from
    /// ([`crate::FeedforwardSource::Predicted`]). The PLL is inverted on
    /// `e/S` (its first-order model, then a low-pass at
    /// [`TrackerParams::on_point_corner`]·λ against the noise the inversion
    /// amplifies), so it refers to two samples back (the PLL's sample of
    /// delay and the inversion's). `None` where it cannot be trusted
    /// (off the dip, or more than [`ON_POINT_RANGE_WIDTHS`] from the
    /// operating point), and from a loop whose feedforward does not learn
    /// it ([`LoopView::on_point`]), which skips its filter.
    pub on_point: Option<T>,
}

impl<T: Real> Tracker<T> {
    /// Builds the tracker for `dip` on the (fitted) `spectrum`, with the
    /// dips at `dips` (the first pixel), at sample period `ts`.
    pub fn new(
        params: &TrackerParams,
        spectrum: &Spectrum,
        dip: Dip,
        dips: DipPositions,
        ts: f32,
    ) -> Result<Self, ParamError> {
        ParamError::check("tracker.offset_widths", params.offset_widths, -3.0, 3.0)?;
        if (params.offset_widths as f64) * dip.inner_sign() <= 0.0 {
            return Err(ParamError::new(
                "tracker.offset_widths",
                params.offset_widths,
                Problem::OuterSlope,
            ));
        }
        ParamError::check("tracker.bandwidth", params.bandwidth, 1e-3, 0.2 / ts)?;
        ParamError::check(
            "tracker.off_dip_fraction",
            params.off_dip_fraction,
            0.0,
            0.9,
        )?;
        ParamError::check(
            "tracker.recover_after_s",
            params.recover_after_s,
            0.0,
            100.0,
        )?;
        ParamError::check("tracker.on_point_corner", params.on_point_corner, 0.25, 8.0)?;
        let pll = FirstOrder::<T>::new("tracker.pll_omega", params.pll_omega, ts)?;
        // Backward Euler: its delay is the continuous pole's at every Ts.
        let rolloff =
            FirstOrder::backward_euler("tracker.bandwidth", rolloff_omega(params.bandwidth), ts)?;
        let pll_inverse_gain = coefficient(
            "tracker.pll_omega",
            params.pll_omega,
            1.0 / pll.input_gain().to_f32(),
        )?;
        let on_point_lp = FirstOrder::backward_euler(
            "tracker.on_point_corner",
            params.on_point_corner * params.bandwidth,
            ts,
        )?;
        let recover_after = if params.recover_after_s > 0.0 {
            ((params.recover_after_s / ts) as u32).max(1)
        } else {
            0
        };
        let vmin = spectrum.dip_minimum(dip, dips)?;
        let w = spectrum.params().width(dip) as f64;
        let v_ref = vmin + params.offset_widths as f64 * w;
        let center = dips.get(dip) as f64;
        let (y_ref, slope, _) = if params.remove_background {
            spectrum.dip_terms(dip, v_ref, center)
        } else {
            spectrum.with_derivatives(v_ref, dips)
        };
        if slope * dip.inner_sign() <= 0.0 {
            return Err(ParamError::new(
                "tracker.offset_widths",
                params.offset_widths,
                Problem::OuterSlope,
            ));
        }
        // λ is the loop's velocity constant (a dip moving at v lags by
        // v/λ, what the bandwidth schedule trades against noise).
        let ki = params.bandwidth as f64 / slope;
        let kp = ki / params.pll_omega as f64;
        let p = spectrum.params();
        let (c1, c2, c3) = if params.remove_background {
            (p.c1, p.c2, p.c3)
        } else {
            (0.0, 0.0, 0.0)
        };
        let depth = p.depth(dip).abs();
        let adapt = match params.adaptive {
            None => None,
            Some(a) => {
                ParamError::check(
                    "tracker.adaptive.bandwidth_min",
                    a.bandwidth_min,
                    1e-3,
                    params.bandwidth,
                )?;
                ParamError::check(
                    "tracker.adaptive.full_at_widths",
                    a.full_at_widths,
                    0.0,
                    1.0,
                )?;
                ParamError::check("tracker.adaptive.lag_widths", a.lag_widths, 1e-4, 1.0)?;
                ParamError::check("tracker.adaptive.lookahead_s", a.lookahead_s, 0.0, 10.0)?;
                let gain_min = a.bandwidth_min / params.bandwidth;
                let per = if a.full_at_widths > 0.0 {
                    (1.0 - gain_min) as f64 / (slope.abs() * w * a.full_at_widths as f64)
                } else {
                    0.0
                };
                let per_rate =
                    1.0 / (ts as f64 * a.lag_widths as f64 * w * params.bandwidth as f64);
                Some(Adapt {
                    gain_min: coefficient(
                        "tracker.adaptive.bandwidth_min",
                        a.bandwidth_min,
                        gain_min,
                    )?,
                    gain_per_error: coefficient(
                        "tracker.adaptive.full_at_widths",
                        a.full_at_widths,
                        per as f32,
                    )?,
                    gain_per_rate: coefficient(
                        "tracker.adaptive.lag_widths",
                        a.lag_widths,
                        per_rate as f32,
                    )?,
                    lookahead_samples: libm::roundf(a.lookahead_s / ts) as u32,
                    lowpass: FirstOrder::backward_euler("tracker.bandwidth", params.bandwidth, ts)?,
                })
            }
        };
        Ok(Self {
            adapt,
            c1: coefficient("spectrum.c1", c1, c1)?,
            c2: coefficient("spectrum.c2", c2, c2)?,
            c3: level("spectrum.c3", c3, c3)?,
            pll,
            rolloff,
            on_point_lp,
            pll_inverse_gain,
            on_point_range: level("spectrum.width", w as f32, ON_POINT_RANGE_WIDTHS * w as f32)?,
            reference: level("tracker.offset_widths", params.offset_widths, y_ref as f32)?,
            pi_gain: coefficient(
                "tracker.bandwidth",
                params.bandwidth,
                (ki * ts as f64 + kp) as f32,
            )?,
            proportional_gain: coefficient("tracker.bandwidth", params.bandwidth, kp as f32)?,
            off_dip_level: level(
                "tracker.off_dip_fraction",
                params.off_dip_fraction,
                params.off_dip_fraction * depth,
            )?,
            width: level(
                "spectrum.width",
                w as f32,
                w as f32 * dip.inner_sign() as f32,
            )?,
            inverse_slope: coefficient(
                "tracker.offset_widths",
                params.offset_widths,
                (1.0 / slope) as f32,
            )?,
            offset_t: level(
                "tracker.offset_widths",
                params.offset_widths,
                (v_ref - center) as f32,
            )?,
            slope: slope as f32,
            operating_offset: (v_ref - center) as f32,
            recover_after,
            detect_after: (libm::roundf(DETECT_TIME_S / ts) as u32).max(1),
            settled_after: 4 * recover_after,
            anchor_gain: coefficient("tracker.recover_after_s", ts, ts / ANCHOR_TIME_S)?,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &TrackerParams {
        &self.params
    }

    /// Slope of the tracked signal at the operating point, Hz/V.
    pub fn slope(&self) -> f32 {
        self.slope
    }

    /// The operating point relative to the dip parameter V∓, V: the image
    /// of the dip parameter is `Vb − operating_offset`.
    pub fn operating_offset(&self) -> f32 {
        self.operating_offset
    }

    /// The search step of the dip-loss recovery: one dip width towards the
    /// dip's inner side (+ for V⁻, − for V⁺), V. A loop that lost its dip
    /// ran off down the outer slope, so the dip lies on the inner side of
    /// where the bias ended up.
    pub fn search_step(&self) -> T {
        self.width
    }

    /// The background parabola at `v`.
    #[inline]
    fn background(&self, v: T) -> T {
        (self.c1 * v + self.c2) * v + self.c3
    }

    /// One sample: `delta_f` measured now, `vb_written` the bias the DAC
    /// held during the last period (what the PLL is responding to).
    #[inline]
    pub fn step(&self, state: &mut TrackerState<T>, delta_f: T, vb_written: T) -> TrackerStep<T> {
        self.step_at_rate(state, delta_f, vb_written, T::ZERO)
    }

    /// [`Self::step`] with the feedforward's predicted rate of the dip, V
    /// per sample ([`LoopView::predicted_rate`]), for the adaptive
    /// bandwidth.
    #[inline]
    pub fn step_at_rate(
        &self,
        state: &mut TrackerState<T>,
        delta_f: T,
        vb_written: T,
        predicted_rate: T,
    ) -> TrackerStep<T> {
        self.step_with(state, delta_f, vb_written, predicted_rate, true)
    }

    /// [`Self::step_at_rate`], computing [`TrackerStep::on_point`] only if
    /// `on_point` (a loop whose feedforward does not learn it skips its
    /// filter: `None`).
    #[inline]
    fn step_with(
        &self,
        state: &mut TrackerState<T>,
        delta_f: T,
        vb_written: T,
        predicted_rate: T,
        on_point: bool,
    ) -> TrackerStep<T> {
        let b = self.background(vb_written);
        if !state.primed {
            state.background = b;
            state.bias = vb_written;
            state.previous_error = T::ZERO;
        }
        let b_seen = self.pll.lowpass(&mut state.background, b);
        let vb_seen = self.pll.lowpass(&mut state.bias, vb_written);
        // e = y_ref − y, with Δf entering last: the simulated loop waits for
        // this result every sample.
        let error = (self.reference + b_seen) - delta_f;
        state.primed = true;
        let fresh = !state.error_valid;
        if fresh {
            // A fresh start (or after a hold or a jump): the filters start
            // at the present error and the proportional term does not kick
            // (`previous_error` is set to this sample's below).
            state.half_filtered_error = error;
            state.filtered_error = error;
            state.lag_error = error;
            state.error_valid = true;
        }
        let half_filtered = self
            .rolloff
            .lowpass_current(&mut state.half_filtered_error, error);
        let filtered = self
            .rolloff
            .lowpass_current(&mut state.filtered_error, half_filtered);
        // The adaptive bandwidth scales the error the PI acts on, not the
        // PI's increment: a gain that varies from sample to sample times
        // the proportional increment Kp·(ê − ê_prev) rectifies the error's
        // noise into a bias (with a constant noise density the island at
        // 2 h lost 10 dB at Ts = 1 ms, `sqdm-host/tests/sim.rs`); scaling ê
        // keeps the loop one continuous-time loop at every Ts.
        let mut scaled = filtered;
        if let Some(a) = &self.adapt {
            let lag = a.lowpass.lowpass_current(&mut state.lag_error, filtered);
            let from_error = a.gain_min + a.gain_per_error * lag.abs_val();
            let from_rate = a.gain_per_rate * predicted_rate;
            let gain = if from_rate > from_error {
                from_rate
            } else {
                from_error
            };
            scaled = gain.clamp_to(a.gain_min, T::ONE) * filtered;
        }
        if fresh {
            state.previous_error = scaled;
        }
        let dvb = self.pi_gain * scaled - self.proportional_gain * state.previous_error;
        state.previous_error = scaled;
        let off_dip = (delta_f - b_seen).abs_val() < self.off_dip_level;
        // e = y_ref − y ≈ −S·(PLL(Vb) − V∓ − offset)  ⇒  V∓ ≈ PLL(Vb) − offset + e/S
        let correction = error * self.inverse_slope;
        let on_point = if on_point {
            self.on_point(state, correction, vb_written, fresh, off_dip)
        } else {
            state.on_point_primed = false;
            None
        };
        TrackerStep {
            dvb,
            error,
            off_dip,
            estimate: vb_seen - self.offset_t + correction,
            on_point,
        }
    }

    /// The on-point bias of this sample ([`TrackerStep::on_point`]) from
    /// the correction `e/S`.
    #[inline]
    fn on_point(
        &self,
        state: &mut TrackerState<T>,
        correction: T,
        vb_written: T,
        fresh: bool,
        off_dip: bool,
    ) -> Option<T> {
        if fresh || !state.on_point_primed {
            state.on_point_correction = correction;
            state.previous_correction = correction;
            state.previous_written = vb_written;
            state.on_point_primed = true;
        }
        // `e/S` is the PLL's response to (dip + offset − written bias): its
        // inverse gives that distance for the period before last, whose
        // written bias is `previous_written`.
        let distance = state.previous_correction
            + (correction - state.previous_correction) * self.pll_inverse_gain;
        state.previous_correction = correction;
        let smoothed = self
            .on_point_lp
            .lowpass_current(&mut state.on_point_correction, distance);
        let on_point = (smoothed.abs_val() <= self.on_point_range && !off_dip)
            .then(|| state.previous_written + smoothed);
        state.previous_written = vb_written;
        on_point
    }

    /// How far ahead the adaptive bandwidth reads the feedforward's rate,
    /// samples; `None` without the adaptive bandwidth.
    pub fn rate_lookahead_samples(&self) -> Option<u32> {
        self.adapt.map(|a| a.lookahead_samples)
    }

    /// Whether the dip-loss recovery is on (`recover_after_s > 0`).
    pub fn recovers(&self) -> bool {
        self.recover_after > 0
    }

    /// One sample of the tracker as a feedback law: the PI step
    /// ([`Self::step`]) under the dip-loss recovery (below).
    /// `predict` gives where the previous pass had the dip at this x, asked
    /// only when a search starts. Returns what the loop is to do, the PI
    /// step and whether the sample is a re-acquisition (no measurement).
    #[inline]
    pub fn law_step(
        &self,
        state: &mut TrackerState<T>,
        delta_f: T,
        view: &LoopView<T>,
        predict: impl FnOnce() -> Option<T>,
    ) -> (Command<T>, TrackerStep<T>, bool) {
        let s = self.step_with(
            state,
            delta_f,
            view.vb_written,
            view.predicted_rate,
            view.on_point,
        );
        // A predicted branch, not a data dependency: the loop's next
        // sample waits for `dvb`.
        let command = if self.recover_after > 0 {
            self.supervise(state, s.off_dip, view, predict)
                .unwrap_or(Command::Add(s.dvb))
        } else {
            Command::Add(s.dvb)
        };
        (command, s, state.recovering())
    }

    /// Dip-loss detection and re-acquisition. Off the dip the tracked dip
    /// term is ≈ 0 on either side, so the loop cannot tell which way to go;
    /// after `recover_after_s` of such samples it moves the bias to where
    /// the previous pass had the dip at this x (`predict`, the feedforward's
    /// prediction even if the feedforward is switched off; without one, the
    /// recent on-dip bias, low-passed over [`ANCHOR_TIME_S`]), then ±1, ±2,
    /// … ±6 dip widths around it on later attempts, inner side first,
    /// through the loop's slew limit. The scan goes on; the samples
    /// meanwhile are flagged recovering. After [`SEARCH_ATTEMPTS`] steps
    /// without the dip it flags the search exhausted and searches on. Returns the command that replaces
    /// the PI increment (hold, or move to a search target), or `None` to let
    /// the PI step through.
    fn supervise(
        &self,
        state: &mut TrackerState<T>,
        off_dip: bool,
        view: &LoopView<T>,
        predict: impl FnOnce() -> Option<T>,
    ) -> Option<Command<T>> {
        let r = &mut state.recovery;
        if let Some(target) = r.target {
            if (view.vb - target).abs_val() <= view.max_step {
                r.target = None;
                r.off_dip_samples = 0;
                r.lost = false;
                state.error_valid = false;
            } else {
                // Head for the target; the slew limit paces the move.
                return Some(Command::MoveTo(target));
            }
        }
        let r = &mut state.recovery;
        if off_dip {
            r.off_dip_samples = r.off_dip_samples.saturating_add(1);
            // One noisy sample is not a lost dip: the PI steps on until the
            // dip term has been gone for DETECT_TIME_S.
            r.lost |= r.off_dip_samples >= self.detect_after;
            if r.lost {
                r.on_dip_samples = 0;
            }
        } else {
            r.on_dip_samples = r.on_dip_samples.saturating_add(1);
            // Nor is one noisy sample near the dip's tail the dip back: a
            // lost dip is found again once it has been there for
            // DETECT_TIME_S (else at 50 µs a flicker every few hundred
            // samples restarted the count to the search forever).
            if !r.lost || r.on_dip_samples >= self.detect_after {
                r.off_dip_samples = 0;
                r.lost = false;
            }
        }
        if !r.lost {
            // The search base when no earlier pass is known: the bias
            // while on the dip, averaged over ANCHOR_TIME_S, so it still
            // sits near where the dip was after the few tenths of a second
            // the loop runs away before it notices the loss.
            r.anchor = r.anchor + self.anchor_gain * (view.vb - r.anchor);
            // Landing on the dip's outer slope looks "on the dip" briefly
            // before the loop runs off it again: the search only ends after
            // the loop has stayed on the dip for four detection periods.
            if r.on_dip_samples > self.settled_after {
                r.attempt = 0;
                r.exhausted = false;
                r.search_base = None;
            }
            return None;
        }
        // Off the dip the error says nothing about the direction: hold the
        // bias instead of letting the integrator run away.
        if r.off_dip_samples <= self.recover_after {
            return Some(Command::Hold);
        }
        // Search around one fixed base: where the previous pass had the dip
        // at this x, else where the loop last was on it.
        let base = match r.search_base {
            Some(b) => b,
            None => {
                let b = predict().unwrap_or(r.anchor);
                r.search_base = Some(b);
                b
            }
        };
        // A widening search: 0, +1, −1, +2, −2, … ±6 dip widths, then again
        // (flagged exhausted), each step first towards the inner side
        // (`search_step`'s sign).
        if r.attempt >= SEARCH_ATTEMPTS {
            r.exhausted = true;
            if self.params.hold_when_lost {
                return Some(Command::Lost);
            }
        }
        let attempt = r.attempt % SEARCH_ATTEMPTS;
        let mut offset = T::ZERO;
        for _ in 0..attempt.div_ceil(2) {
            offset = offset + self.search_step();
        }
        if attempt % 2 == 0 {
            offset = -offset;
        }
        r.attempt = (r.attempt % SEARCH_ATTEMPTS).wrapping_add(1);
        r.off_dip_samples = 0;
        let target = (base + offset).clamp_to(view.vb_min, view.vb_max);
        r.target = Some(target);
        Some(Command::MoveTo(target))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::plant::{Plant, PlantParams};
    use crate::spectrum::SpectrumParams;

    /// Closed loop on the noise-free plant with the dip at `dips`.
    fn settle(dips: DipPositions, dip: Dip, remove_background: bool) -> f64 {
        let spectrum = Spectrum::paper();
        let mut p = TrackerParams::for_dip(dip, 10.0);
        p.remove_background = remove_background;
        let t = Tracker::<f32>::new(&p, &spectrum, dip, SpectrumParams::paper_positions(), 5e-3)
            .unwrap();
        let plant_p = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let v0 = dips.get(dip) + t.operating_offset();
        let mut plant = Plant::new(&plant_p, 5e-3, 1, v0, dips).unwrap();
        let mut st = TrackerState::new(v0);
        let mut vb = v0;
        for _ in 0..4000 {
            let df = plant.measure();
            vb += t.step(&mut st, df, vb).dvb;
            plant.apply(vb, dips);
        }
        vb as f64 - dips.get(dip) as f64 - t.operating_offset() as f64
    }

    #[test]
    fn operating_point_rides_with_the_dip() {
        // Move the negative dip 0.2 V down the parabola: with background
        // removal the bias keeps its offset from the dip parameter; the
        // paper's fixed reference does not.
        let moved = DipPositions {
            v_neg: -1.5,
            v_pos: 4.3,
        };
        let with = settle(moved, Dip::Negative, true);
        let without = settle(moved, Dip::Negative, false);
        assert!(with.abs() < 1e-5, "with removal {with}");
        assert!(without.abs() > 1e-3, "without removal {without}");
        let home = settle(SpectrumParams::paper_positions(), Dip::Positive, true);
        assert!(home.abs() < 1e-5, "{home}");
    }

    #[test]
    fn closed_loop_rate_is_the_chosen_bandwidth() {
        // The PI zero cancels the PLL pole: the loop is K/(s·(1 + s/ω_r)²)
        // with K = λ, whose step response decays at its slowest pole,
        // the root of s·(1 + s/ω_r)² + λ in (−2λ, −λ) (found by bisection
        // here; 1.12·λ for ω_r = 20·λ).
        let lambda = 8.0f32;
        // e(t) ≈ e0·exp(−λt): measured between 0.1 s and 0.2 s.
        let r1 = decay_rate(&TrackerParams::for_dip(Dip::Negative, lambda), 0.0);
        let slowest = slowest_pole(lambda as f64, rolloff_omega(lambda) as f64);
        assert!(
            (r1 / slowest - 1.0).abs() < 0.05,
            "rate {r1}, slowest pole {slowest}"
        );
    }

    /// The decay rate of a 1 mV offset under a tracker whose step sees a
    /// constant predicted rate `rate` (V per sample), noise-free plant,
    /// between 0.1 and 0.2 s.
    fn decay_rate(p: &TrackerParams, rate: f32) -> f64 {
        let errs = response(p, rate);
        (errs[39] / errs[19]).ln() / -0.1
    }

    /// The bias' distance from the operating point, V, over the first
    /// second after a 1 mV offset (200 samples at 5 ms; see `decay_rate`).
    fn response(p: &TrackerParams, rate: f32) -> [f64; 200] {
        let spectrum = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        let t = Tracker::<f32>::new(p, &spectrum, Dip::Negative, dips, 5e-3).unwrap();
        let plant_p = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        let target = dips.v_neg + t.operating_offset();
        let v0 = target + 1e-3;
        let mut plant = Plant::new(&plant_p, 5e-3, 1, v0, dips).unwrap();
        let mut st = TrackerState::new(v0);
        let mut vb = v0;
        let mut errs = [0.0f64; 200];
        for e in errs.iter_mut() {
            let df = plant.measure();
            vb += t.step_at_rate(&mut st, df, vb, rate).dvb;
            plant.apply(vb, dips);
            *e = (vb - target) as f64;
        }
        errs
    }

    /// The slowest root of s·(1 + s/ω_r)² + λ (bisection).
    fn slowest_pole(lambda: f64, omega_r: f64) -> f64 {
        let characteristic = |s: f64| s * (1.0 + s / omega_r).powi(2) + lambda;
        let (mut lo, mut hi) = (-2.0 * lambda, -lambda);
        for _ in 0..60 {
            let mid = 0.5 * (lo + hi);
            if characteristic(mid) > 0.0 {
                hi = mid;
            } else {
                lo = mid;
            }
        }
        -0.5 * (lo + hi)
    }

    #[test]
    fn the_adaptive_bandwidth_runs_between_its_bounds() {
        // Only the predicted rate (the error's share off): with no rate the
        // loop is the first-order loop at bandwidth_min, with a rate far
        // above lag_widths·w·λ·Ts it is the one at the maximum, both
        // with the roll-off of the maximum.
        let mut p = TrackerParams::adaptive(Dip::Negative, 5e-3);
        let a = AdaptiveBandwidth {
            full_at_widths: 0.0,
            ..AdaptiveBandwidth::DEFAULT
        };
        p.adaptive = Some(a);
        let omega_r = rolloff_omega(p.bandwidth) as f64;
        let slow = decay_rate(&p, 0.0);
        let expect_slow = slowest_pole(a.bandwidth_min as f64, omega_r);
        assert!(
            (slow / expect_slow - 1.0).abs() < 0.05,
            "{slow} vs {expect_slow}"
        );
        // Saturated, the gain is exactly 1: the fixed loop at the maximum.
        // (At λ·Ts = 0.14 the sampled loop with its one-sample delay is
        // slower than the continuous pole, 17.6 against 31 s⁻¹.)
        let fast = decay_rate(&p, 1.0);
        let fixed = decay_rate(&TrackerParams::for_dip(Dip::Negative, p.bandwidth), 0.0);
        assert_eq!(fast, fixed);
        assert!(fast > 1.5 * slow, "{fast} vs {slow}");
        // In between: a rate that asks for λ = r/(lag·w) = 15 s⁻¹ runs
        // between the two, and as the fixed loop at 15 with the maximum's
        // roll-off (the analytic pole, λ·Ts = 0.075).
        let w = SpectrumParams::paper().w_neg;
        let r = 15.0 * a.lag_widths * w * 5e-3;
        let mid = decay_rate(&p, r);
        assert!(slow < mid && mid < fast, "{slow} {mid} {fast}");
        let expect_mid = slowest_pole(15.0, omega_r);
        assert!(
            (mid / expect_mid - 1.0).abs() < 0.1,
            "{mid} vs {expect_mid}"
        );
        // Without the adaptive bandwidth the rate is ignored.
        p.adaptive = None;
        assert_eq!(decay_rate(&p, 0.0), decay_rate(&p, 1.0));
    }

    #[test]
    fn the_error_raises_the_adaptive_bandwidth() {
        // No predicted rate: a 1 mV offset (0.045 widths, against the full
        // bandwidth at 0.1) is corrected faster than by the fixed loop at
        // the minimum bandwidth and slower than at the maximum, and both
        // settle on the operating point. (The gain falls with the error,
        // so the decay is no exponential: it is compared by the time the
        // offset takes to halve.)
        let p = TrackerParams::adaptive(Dip::Negative, 5e-3);
        let a = p.adaptive.unwrap();
        let halved = |errs: &[f64; 200]| errs.iter().position(|e| e.abs() < 0.5e-3).unwrap();
        let adaptive = response(&p, 0.0);
        let slow = response(&TrackerParams::for_dip(Dip::Negative, a.bandwidth_min), 0.0);
        let fast = response(&TrackerParams::for_dip(Dip::Negative, p.bandwidth), 0.0);
        let (t, t_slow, t_fast) = (halved(&adaptive), halved(&slow), halved(&fast));
        assert!(
            t < t_slow && t > t_fast,
            "{t} samples, fixed min {t_slow}, max {t_fast}"
        );
        assert!(adaptive[199].abs() < 1e-5, "{}", adaptive[199]);
    }

    /// Builds the default tracker changed by `change`: the field a
    /// refusal names.
    fn refused_field(change: impl Fn(&mut TrackerParams)) -> Result<(), &'static str> {
        let mut p = TrackerParams::adaptive(Dip::Negative, 5e-3);
        change(&mut p);
        Tracker::<f32>::new(
            &p,
            &Spectrum::paper(),
            Dip::Negative,
            SpectrumParams::paper_positions(),
            5e-3,
        )
        .map(|_| ())
        .map_err(|e| e.field)
    }

    #[test]
    fn an_on_point_corner_out_of_range_is_named() {
        let build = |corner: f32| refused_field(|p| p.on_point_corner = corner);
        for ok in [0.25, ON_POINT_PER_BANDWIDTH, 1.75, 8.0] {
            assert_eq!(build(ok), Ok(()), "{ok}");
        }
        for bad in [0.0, 0.2, 8.5, -1.0, f32::NAN, f32::INFINITY] {
            assert_eq!(build(bad), Err("tracker.on_point_corner"), "{bad}");
        }
    }

    #[test]
    fn adaptive_parameters_out_of_range_are_named() {
        let build = |a: AdaptiveBandwidth| refused_field(|p| p.adaptive = Some(a));
        let d = AdaptiveBandwidth::DEFAULT;
        assert_eq!(build(d), Ok(()));
        for (a, field) in [
            (
                AdaptiveBandwidth {
                    bandwidth_min: 40.0,
                    ..d
                },
                "tracker.adaptive.bandwidth_min",
            ),
            (
                AdaptiveBandwidth {
                    bandwidth_min: f32::NAN,
                    ..d
                },
                "tracker.adaptive.bandwidth_min",
            ),
            (
                AdaptiveBandwidth {
                    bandwidth_min: 0.0,
                    ..d
                },
                "tracker.adaptive.bandwidth_min",
            ),
            (
                AdaptiveBandwidth {
                    lag_widths: 0.0,
                    ..d
                },
                "tracker.adaptive.lag_widths",
            ),
            (
                AdaptiveBandwidth {
                    lag_widths: -1.0,
                    ..d
                },
                "tracker.adaptive.lag_widths",
            ),
            (
                AdaptiveBandwidth {
                    lookahead_s: -0.1,
                    ..d
                },
                "tracker.adaptive.lookahead_s",
            ),
            (
                AdaptiveBandwidth {
                    lookahead_s: f32::INFINITY,
                    ..d
                },
                "tracker.adaptive.lookahead_s",
            ),
            (
                AdaptiveBandwidth {
                    full_at_widths: 2.0,
                    ..d
                },
                "tracker.adaptive.full_at_widths",
            ),
        ] {
            assert_eq!(build(a), Err(field), "{a:?}");
        }
    }

    #[test]
    fn the_default_fits_the_sample_period() {
        let p = TrackerParams::adaptive(Dip::Negative, 5e-3);
        assert_eq!(p.bandwidth, ADAPTIVE_BANDWIDTH_MAX);
        // At 10 ms the sampling allows 20 s⁻¹: the default is built.
        let slow = TrackerParams::adaptive(Dip::Negative, 10e-3);
        assert!((slow.bandwidth - 20.0).abs() < 1e-3, "{}", slow.bandwidth);
        // At 0.1 s it allows 2: the minimum follows the maximum down.
        let slowest = TrackerParams::adaptive(Dip::Negative, 0.1);
        assert_eq!(slowest.adaptive.unwrap().bandwidth_min, slowest.bandwidth);
        for ts in [5e-3, 10e-3, 0.1] {
            let p = TrackerParams::adaptive(Dip::Negative, ts);
            assert!(Tracker::<f32>::new(
                &p,
                &Spectrum::paper(),
                Dip::Negative,
                SpectrumParams::paper_positions(),
                ts
            )
            .is_ok());
        }
    }

    #[test]
    fn outer_slope_is_rejected() {
        let e = Tracker::<f32>::new(
            &TrackerParams::for_dip(Dip::Positive, 5.0),
            &Spectrum::paper(),
            Dip::Negative,
            SpectrumParams::paper_positions(),
            5e-3,
        )
        .unwrap_err();
        assert_eq!(
            (e.field, e.problem),
            ("tracker.offset_widths", Problem::OuterSlope)
        );
    }
}
