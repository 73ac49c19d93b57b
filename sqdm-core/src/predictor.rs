//! Multi-line prediction of the next scan line: a Gaussian process along the
//! slow axis, run as one local-linear-trend Kalman filter per bin in fixed
//! memory.
//!
//! The feedforward ([`crate::feedforward`]) predicts the bias along a line
//! from the previous line only. This predictor uses **all** previous lines:
//! per position bin `i` it estimates the level and the line-to-line trend of
//! the bin's value and predicts the next line as `level + trend`.
//!
//! # Model
//!
//! Per bin, with line index `k` as time and one line per step:
//!
//! ```text
//! x_k = [level_k, trend_k]ᵀ
//! x_{k+1} = F x_k + w_k,   F = [[1, 1], [0, 1]],   w_k ~ N(0, Q),  Q = q·[[1/3, 1/2], [1/2, 1]]
//! y_k     = level_k + v_k,                          v_k ~ N(0, r)
//! ```
//!
//! `Q` is the exact one-line discretisation of white-noise *acceleration* of
//! spectral density `q` (V² per line³): the level is an integrated Wiener
//! process in the line index, `y` is that process plus white measurement
//! noise of variance `r` (V²).
//!
//! # Why this is a Gaussian process along the slow axis
//!
//! An integrated Wiener process (with a diffuse initial level and trend) is
//! the Gaussian process with the cubic-spline covariance
//! `k(s, t) = q·(m³/3 + |t − s|·m²/2)`, `m = min(s, t)`, plus an unknown
//! straight line. Its state-space form is the model above, and the Kalman
//! filter on it computes exactly the GP regression posterior of the current
//! line given every earlier line of that bin (Hartikainen & Särkkä, 2010),
//! without storing them: O(1) per line instead of O(lines³). The prediction
//! `level + trend` is the GP posterior mean one line ahead. In steady state
//! the filter is the α-β tracker of Kalata's tracking index `Λ² = q/r`.
//!
//! # One covariance for all bins
//!
//! `F`, `Q`, `r` and the observation are the same for every bin, so every
//! bin updated at every line since its start has the same covariance `P`
//! and the same gain `K`: the Riccati step runs **once per line**, in units
//! of `r̂` (`P̃ = P/r̂`, so the gain depends on `q̂/r̂` only), with one
//! reciprocal `1/(P̃_pred,00 + 1)`; each bin then updates its `(level,
//! trend)` with the shared gain: two multiply-adds.
//!
//! # Noise levels from the data
//!
//! * **r**, by the method of moments on second differences along the slow
//!   axis, `d_k = y_k − 2y_{k−1} + y_{k−2}`. Under the model the second
//!   difference of the integrated Wiener process is MA(1) with variance
//!   `2q/3` and lag-1 covariance `q/6`, so `Var d = 6r + 2q/3` and
//!   `Cov(d_k, d_{k−1}) = −4r + q/6`, and `r = (Var d − 4·Cov(d_k,
//!   d_{k−1}))/22` **for any q**. Each line's mean of `d_k(d_k −
//!   4d_{k−1})/22` over the bins with four consecutive valid lines is
//!   averaged exponentially over lines ([`PredictorParams::r_rate`]). Why
//!   this rather than the spread between a bin and its two neighbours
//!   (`y_i − (y_{i−1} + y_{i+1})/2`, variance `1.5 r` for white noise): the
//!   neighbour estimate counts every curvature of the image *along* the
//!   line as noise, and an SQDM image's features span a few bins; the
//!   second differences along the slow axis are blind to anything static
//!   and to any linear drift, need no assumption about the fast axis, and
//!   do not depend on the filter (no loop between estimator and filter).
//!   Cost: three more values per bin.
//! * **q**, through `q̂/r̂`, from the whiteness of the innovations
//!   `e_k = y_k − (level + trend)` (Mehra, 1970): the innovations of the
//!   optimal gain are white; a too small `q̂` makes the filter lag, so
//!   successive innovations of a bin correlate positively, a too large one
//!   makes them anticorrelated. Each line the mean of `e_k·e_{k−1}/S` (`S =
//!   r̂(P̃_pred,00 + 1)`, the predicted innovation variance) over the bins
//!   drives `ln(q̂/r̂)` by a bounded step ([`PredictorParams::q_rate`]). The
//!   covariance-matching ratio, mean `e_k²/S` (1 when the noise levels fit
//!   the data), is kept and reported ([`NoiseEstimate::consistency`]) but
//!   does not drive `q̂`: the innovation variance is *minimal* at the
//!   optimal gain, so it reacts to a wrong `q̂` only to second order (in
//!   an f64 prototype, 200 bins, true `q/r = 10⁻²`, started 100× too
//!   high, a covariance-matching rule with the same step size was still
//!   ≈ 25× off after 400 lines; the whiteness rule is within 1.2× in the
//!   same case, test `noise_estimates_converge_on_synthetic_data`).
//!
//! Both estimates move by a bounded factor per line (every per-bin term and
//! every per-line mean is clamped) and stay within
//! [`PredictorParams::r_min`]…[`PredictorParams::r_max`] and
//! [`PredictorParams::ratio_min`]…[`PredictorParams::ratio_max`]: no NaN,
//! no negative variance, no runaway.
//!
//! # Cost and memory
//!
//! [`Predictor::update`] per line: the Riccati step (≈ 15 operations), two
//! reciprocals ([`Real::div_by`]: the gain's and `1/r̂`), three averages
//! ([`Real::div_count`]); per bin 10 multiplications and ≈ 20
//! additions and comparisons, no division. [`Predictor::predicted`] is
//! O(1), [`Predictor::predict_line`] O(bins). [`PredictorState`] holds, per
//! bin, six values of `T` and two bytes (28 bytes for `f32`, 56 for
//! [`crate::Fx`]), fixed at compile time by `N`; no allocation.
//!
//! # Approximations
//!
//! * A bin not visited in a line (`valid = false`, or a value rejected)
//!   gets only the time update (`level += trend`); it keeps using the
//!   shared gain afterwards, which ignores its larger uncertainty (its gain
//!   is too small for a few lines, so it catches up more slowly than an
//!   exact per-bin filter would). The same holds for a bin first seen after
//!   the others.
//! * Initialisation: a bin's first value sets `level = value, trend = 0`;
//!   the shared `P` then starts from that posterior with the trend's prior
//!   variance one line's process noise, `r̂·[[1, 0], [0, q̂/r̂]]`, and from
//!   the next line on every value goes through the shared gain. Not the
//!   exact diffuse prior (P → ∞, which sets the trend to the difference of
//!   the first two values): in the loop the first passes are the worst
//!   measured (the loop acquires the dip, a steep edge throws it off), and
//!   a trend taken from them at full weight was extrapolated into the
//!   next passes (the step sample fell to 31.8 dB at 30 min and lost the
//!   negative dip at 15 min, 17.8 dB; with the prior 56.2 and 50.1 dB). A
//!   second value after a gap starts the bin
//!   again from that value.
//! * The shared `P` runs with the current `q̂` and `r̂`, which change slowly
//!   from line to line.
//! * Bins are independent: nothing is shared along the fast axis but the
//!   noise levels.
//! * Level and trend are clamped to `±value_limit`; a long unvisited bin
//!   extrapolates its trend until the clamp.
//!
//! # In the loop
//!
//! [`crate::FeedforwardSource::Predicted`] runs one predictor over every
//! pass of a scan, fed with the law's on-point bias
//! ([`crate::law::LawStep::on_point`]). It first ran on the recorded bias,
//! one predictor per direction (each direction's bin means through one
//! predictor, its next line fed to the next pass in that direction): better
//! than the previous pass at 2 h and divergent at 30 min and faster. The
//! recorded bias is not a measurement of the dip alone: it is the
//! feedforward plus what the feedback corrected within the pass, so at fast
//! scans the line the predictor sees lags its own prediction, its
//! innovations correlate from line to line, the whiteness rule raises
//! `q̂/r̂`, and the loop across lines is unstable. The on-point bias removes
//! the loop's lag (and the PLL's), which is what makes the forward and
//! backward passes one measurement; the README's table compares the source
//! with the previous pass on every built-in sample.

use crate::error::ParamError;
use crate::num::{coefficient, level, Real};

/// How strongly the innovations' lag-1 correlation drives `ln(q̂/r̂)`: the
/// step per line is `q_rate·clamp(LAG1_GAIN·ρ₁, −1, 3)`.
const LAG1_GAIN: f32 = 8.0;
/// Bound on every per-bin term of the estimators (each has expectation
/// near 1 or 0 and a spread of ≈ 2): an outlier shifts a line's mean by
/// at most this over the bin count.
const TERM_LIMIT: f32 = 16.0;
/// Largest shared `P̃_pred,00` reached by time updates alone (lines without
/// any steadily tracked bin); beyond it the covariance stops growing.
const P_CAP: f32 = 1e5;

/// Predictor parameters: the noise levels to start from, how fast to adapt
/// them and their bounds. All variances in V² of the predicted quantity
/// (the bias).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct PredictorParams {
    /// Initial measurement noise variance r, V² (1e-12 ..= 1): the white
    /// noise of one bin's value in one line. Also the unit the estimators
    /// compute in (its square root normalises the innovations).
    pub r_initial: f32,
    /// Initial process noise q, V² per line³: the spectral density of the
    /// line-to-line acceleration; `q_initial/r_initial` must lie in
    /// `ratio_min ..= ratio_max`.
    pub q_initial: f32,
    /// Per-line adaptation rate of r̂ (0 ..= 0.25; 0 holds `r_initial`):
    /// the weight of the newest line in r̂'s exponential average (≈ 1/rate
    /// lines of memory).
    pub r_rate: f32,
    /// Per-line adaptation rate of q̂/r̂ (0 ..= 0.25; 0 holds the ratio, so
    /// the gain, at `q_initial/r_initial`, while q̂ follows r̂).
    pub q_rate: f32,
    /// Smallest r̂, V² (`r_initial`·10⁻⁶ ..= `r_initial`).
    pub r_min: f32,
    /// Largest r̂, V² (`r_initial` ..= `r_initial`·10⁶).
    pub r_max: f32,
    /// Smallest q̂/r̂, the squared tracking index Λ² (1e-9 ..= `ratio_max`):
    /// bounds how sluggish the gain can get.
    pub ratio_min: f32,
    /// Largest q̂/r̂ (`ratio_min` ..= 1e4): bounds how close to "previous
    /// line plus its slope" the prediction can get.
    pub ratio_max: f32,
    /// Values with a larger magnitude are rejected like invalid bins, V
    /// (1e-3 ..= 1e5); level and trend are clamped to it.
    pub value_limit: f32,
}

impl Default for PredictorParams {
    /// 1 mV noise (r = 10⁻⁶ V²), q = 10⁻⁸ V²/line³, adaptation rates 0.03
    /// (r) and 0.05 (q), r̂ in 10⁻¹²…10⁻² V², q̂/r̂ in 10⁻⁸…10⁴, values
    /// within ±100 V.
    fn default() -> Self {
        Self {
            r_initial: 1e-6,
            q_initial: 1e-8,
            r_rate: 0.03,
            q_rate: 0.05,
            r_min: 1e-12,
            r_max: 1e-2,
            ratio_min: 1e-8,
            ratio_max: 1e4,
            value_limit: 100.0,
        }
    }
}

impl PredictorParams {
    /// What [`crate::FeedforwardSource::Predicted`] runs: the defaults with
    /// the squared tracking index bounded below at [`FEEDFORWARD_RATIO_MIN`].
    pub fn for_feedforward() -> Self {
        Self {
            ratio_min: FEEDFORWARD_RATIO_MIN,
            ..Self::default()
        }
    }
}

/// The lowest q̂/r̂ of the feedforward's predictor. One q̂ serves every bin,
/// and on most samples most bins do not change from line to line: their
/// innovations drive q̂/r̂ down until the few bins that do change (an edge
/// that moves or steepens from line to line) lag further every line. On
/// the contrast sample at 15 min per map (`sqdm simulate --sample contrast
/// --scan-time 15min --controller tracker --params auto
/// --feedforward-source predicted`) the default bound 10⁻⁸ lost the
/// negative dip (Φ* 16.5 dB), 10⁻³ gives 58.9 dB, 3·10⁻³ 58.9 dB; with
/// q̂/r̂ held at 10⁻² 58.4 dB. A lower index averages more lines where
/// nothing changes: the flat sample at 15 min gives 69.9 dB at 10⁻⁸, 69.0
/// at 10⁻³, 68.4 at 3·10⁻³.
pub const FEEDFORWARD_RATIO_MIN: f32 = 1e-3;

/// The noise levels the predictor has estimated, for reports and for an
/// adaptive loop bandwidth.
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
pub struct NoiseEstimate {
    /// RMS innovation (value minus its prediction) of the last line over
    /// its steadily tracked bins, V; `None` if it had none.
    pub rms_innovation: Option<f32>,
    /// Estimated process noise q̂, V² per line³.
    pub q: f32,
    /// Estimated measurement noise variance r̂, V².
    pub r: f32,
    /// q̂/r̂, Kalata's squared tracking index Λ² (sets the gain).
    pub ratio: f32,
    /// Last line's mean squared innovation over its predicted variance
    /// `P_pred,00 + r̂` (1 when the noise levels fit the data); `None` if
    /// the line had no steadily tracked bin.
    pub consistency: Option<f32>,
}

/// Internal constants in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Consts<T> {
    third: T,
    half: T,
    two: T,
    four: T,
    inv_22: T,
    lag1_gain: T,
    term: T,
    p_cap: T,
}

/// Predictor configuration in the loop's numeric type.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Predictor<T> {
    /// `1/√r_initial`, 1/V: innovations and differences in units of the
    /// initial noise.
    inv_sigma0: T,
    r_rel_min: T,
    r_rel_max: T,
    ratio_initial: T,
    ratio_min: T,
    ratio_max: T,
    r_rate: T,
    q_rate: T,
    limit: T,
    c: Consts<T>,
    params: PredictorParams,
}

/// One bin's filter and estimator state.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Bin<T> {
    level: T,
    trend: T,
    /// The bin's last value, V.
    prev: T,
    /// Its last first difference `y_{k−1} − y_{k−2}`, V.
    diff: T,
    /// Its last second difference, in units of `√r_initial`.
    dd: T,
    /// Its last innovation, in units of `√r_initial`.
    innovation: T,
    /// Values seen (saturating): 0 none, 1 level only, ≥ 2 tracked.
    seen: u8,
    /// Consecutive lines with a value, up to the last one (saturating).
    run: u8,
}

impl<T: Real> Bin<T> {
    const EMPTY: Self = Self {
        level: T::ZERO,
        trend: T::ZERO,
        prev: T::ZERO,
        diff: T::ZERO,
        dd: T::ZERO,
        innovation: T::ZERO,
        seen: 0,
        run: 0,
    };
}

/// Predictor running state: per bin level, trend and estimator history,
/// `N` bins (fixed capacity); the shared covariance and gain, the noise
/// estimates and the line count. A state belongs to one configuration:
/// [`PredictorState::clear`] it when the parameters or the bin layout
/// change.
#[derive(Clone, Debug, PartialEq)]
pub struct PredictorState<T, const N: usize> {
    bins: [Bin<T>; N],
    /// Bins ever given (at most `N`): the ones updated every line.
    extent: usize,
    /// Shared posterior covariance over r̂, `(p00, p01, p11)`; `None` until
    /// a bin has two values.
    p: Option<(T, T, T)>,
    /// The shared gain of the last update.
    gain: Option<(T, T)>,
    /// `(r̂/r_initial, q̂/r̂)`; `None` until the first line (then the
    /// configuration's initial values).
    noise: Option<(T, T)>,
    /// Last line's `(mean e²/S, S/r_initial)`.
    innovation: Option<(T, T)>,
    lines: u32,
}

impl<T: Real, const N: usize> PredictorState<T, N> {
    /// An empty state (no line seen, nothing to predict).
    pub fn new() -> Self {
        Self {
            bins: [Bin::EMPTY; N],
            extent: 0,
            p: None,
            gain: None,
            noise: None,
            innovation: None,
            lines: 0,
        }
    }

    /// Lines given to [`Predictor::update`] with at least one bin
    /// (saturating).
    pub fn lines(&self) -> u32 {
        self.lines
    }

    /// Drops everything learned (also the noise estimates).
    pub fn clear(&mut self) {
        *self = Self::new();
    }

    /// Forgets every bin's level and trend and the shared covariance,
    /// keeping the noise estimates (and the line count): the next line
    /// starts every bin afresh from its value, as a first line does. For
    /// a gap in the measurements that a trend must not be carried across
    /// (the loop held, a dip relocked elsewhere).
    pub fn forget_lines(&mut self) {
        *self = Self {
            extent: self.extent,
            noise: self.noise,
            lines: self.lines,
            ..Self::new()
        };
    }
}

impl<T: Real, const N: usize> Default for PredictorState<T, N> {
    fn default() -> Self {
        Self::new()
    }
}

/// One line's update in progress ([`Predictor::begin_line`]): the line's
/// shared gain and the estimators' sums over the bins done so far.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LineUpdate<T> {
    /// The predicted covariance `(m00, m01, m11)` over r̂; `None` before a
    /// bin had two values.
    predicted: Option<(T, T, T)>,
    gain: (T, T),
    /// `(1/S, 1/(22 r̂))` in units of r_initial.
    scales: (T, T),
    s: T,
    r_rel: T,
    ratio: T,
    sums: Sums<T>,
    next: usize,
}

impl<T> LineUpdate<T> {
    /// The next bin [`Predictor::update_some`] updates.
    pub fn next_bin(&self) -> usize {
        self.next
    }
}

/// Per-line sums of the estimators.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Sums<T> {
    innovation: T,
    n_innovation: u32,
    lag1: T,
    n_lag1: u32,
    r: T,
    n_r: u32,
    /// Bins that got the shared measurement update.
    tracked: u32,
    /// Bins that got their second value.
    started: u32,
}

impl<T: Real> Predictor<T> {
    /// Builds the predictor; `capacity` is the bin capacity `N` of the state
    /// it will run with (lines longer than `N` are cut, see
    /// [`Self::update`]; the estimators' per-line sums over `N` bins must
    /// fit `T`, which for [`crate::Fx`] bounds `N` at 2¹⁹). Names the bad
    /// field and its range.
    pub fn new(params: &PredictorParams, capacity: usize) -> Result<Self, ParamError> {
        let p = params;
        let cap = capacity as f32;
        level::<T>("predictor.capacity", cap, TERM_LIMIT * cap)?;
        ParamError::check("predictor.r_initial", p.r_initial, 1e-12, 1.0)?;
        ParamError::check("predictor.r_min", p.r_min, p.r_initial * 1e-6, p.r_initial)?;
        ParamError::check("predictor.r_max", p.r_max, p.r_initial, p.r_initial * 1e6)?;
        ParamError::check("predictor.ratio_min", p.ratio_min, 1e-9, 1e4)?;
        ParamError::check("predictor.ratio_max", p.ratio_max, p.ratio_min, 1e4)?;
        ParamError::check(
            "predictor.q_initial",
            p.q_initial,
            p.ratio_min * p.r_initial,
            p.ratio_max * p.r_initial,
        )?;
        ParamError::check("predictor.r_rate", p.r_rate, 0.0, 0.25)?;
        ParamError::check("predictor.q_rate", p.q_rate, 0.0, 0.25)?;
        ParamError::check("predictor.value_limit", p.value_limit, 1e-3, 1e5)?;
        let sigma0 = libm::sqrt(p.r_initial as f64);
        let ratio = (p.q_initial / p.r_initial).clamp(p.ratio_min, p.ratio_max);
        let constant = |x: f32| coefficient::<T>("predictor", x, x);
        let c = Consts {
            third: constant(1.0 / 3.0)?,
            half: constant(0.5)?,
            two: constant(2.0)?,
            four: constant(4.0)?,
            inv_22: constant(1.0 / 22.0)?,
            lag1_gain: constant(LAG1_GAIN)?,
            term: constant(TERM_LIMIT)?,
            p_cap: constant(P_CAP)?,
        };
        let rate = |field, x: f32| {
            if x == 0.0 {
                Ok(T::ZERO)
            } else {
                coefficient::<T>(field, x, x)
            }
        };
        Ok(Self {
            inv_sigma0: coefficient("predictor.r_initial", p.r_initial, (1.0 / sigma0) as f32)?,
            r_rel_min: coefficient("predictor.r_min", p.r_min, p.r_min / p.r_initial)?,
            r_rel_max: coefficient("predictor.r_max", p.r_max, p.r_max / p.r_initial)?,
            ratio_initial: coefficient("predictor.q_initial", p.q_initial, ratio)?,
            ratio_min: coefficient("predictor.ratio_min", p.ratio_min, p.ratio_min)?,
            ratio_max: coefficient("predictor.ratio_max", p.ratio_max, p.ratio_max)?,
            r_rate: rate("predictor.r_rate", p.r_rate)?,
            q_rate: rate("predictor.q_rate", p.q_rate)?,
            limit: level("predictor.value_limit", p.value_limit, p.value_limit)?,
            c,
            params: *params,
        })
    }

    /// The parameters this configuration was built from.
    pub fn params(&self) -> &PredictorParams {
        &self.params
    }

    /// Whether a value may enter the filter: a valid input of `T` (finite,
    /// not saturated) within `±value_limit`.
    #[inline]
    fn accepts(&self, v: T) -> bool {
        v.is_valid_input() && v.abs_val() <= self.limit
    }

    /// `(r̂/r_initial, q̂/r̂)` of `state`.
    #[inline]
    fn noise_of<const N: usize>(&self, state: &PredictorState<T, N>) -> (T, T) {
        state.noise.unwrap_or((T::ONE, self.ratio_initial))
    }

    /// Takes one completed line: `values[i]` is bin `i`'s value, used where
    /// `valid[i]` (a missing `valid` entry counts as `false`) and the value
    /// is a valid input ([`Real::is_valid_input`]) within `±value_limit`.
    /// Bins `≥ N` are ignored; bins not given this line (also those beyond
    /// `values.len()` that an earlier line had) get the time update only.
    /// An empty line changes nothing. O(bins): see the [module docs](self).
    pub fn update<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        values: &[T],
        valid: &[bool],
    ) {
        let inputs = values
            .iter()
            .zip(valid.iter().chain(core::iter::repeat(&false)))
            .map(|(&v, &ok)| ok.then_some(v));
        self.update_bins(state, values.len(), inputs);
    }

    /// [`Self::update`] for a line read as `f32` (from a host or a file):
    /// a NaN or infinite value is rejected *before* the conversion to `T`,
    /// which would map NaN to zero.
    pub fn update_f32<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        values: &[f32],
        valid: &[bool],
    ) {
        let inputs = values
            .iter()
            .zip(valid.iter().chain(core::iter::repeat(&false)))
            .map(|(&v, &ok)| (ok && v.is_finite()).then(|| T::from_f32(v)));
        self.update_bins(state, values.len(), inputs);
    }

    /// [`Self::update`] with each bin's value given as an `Option` (`None`:
    /// not visited), `len` of them: the feedforward's line turn, which
    /// computes its bin means on the fly instead of storing them.
    pub fn update_bins<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        len: usize,
        values: impl Iterator<Item = Option<T>>,
    ) {
        self.update_from(state, len, values);
    }

    /// The line turn of [`Self::update`]: `inputs` yields each bin's
    /// accepted value (or `None`), `len` of them.
    fn update_from<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        len: usize,
        inputs: impl Iterator<Item = Option<T>>,
    ) {
        if let Some(mut line) = self.begin_line(state, len) {
            self.update_some(state, &mut line, usize::MAX, inputs);
            self.end_line(state, line);
        }
    }

    /// Starts the update by one line of `len` bins, to be given bin by
    /// bin to [`Self::update_some`] and closed by [`Self::end_line`]:
    /// [`Self::update_bins`] in pieces, so a slow core can spread a line's
    /// bins over several samples (the result is the same to the bit).
    /// Runs the shared Riccati time update and gain; `None` (nothing to
    /// do) for an empty line. The state must not be updated otherwise
    /// until the line is ended.
    pub fn begin_line<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        len: usize,
    ) -> Option<LineUpdate<T>> {
        if len == 0 || N == 0 {
            return None;
        }
        let c = self.c;
        let (r_rel, ratio) = self.noise_of(state);
        state.noise = Some((r_rel, ratio));
        state.lines = state.lines.saturating_add(1);
        state.extent = state.extent.max(len.min(N));

        // The shared Riccati time update and gain (in units of r̂).
        let predicted = state.p.map(|(p00, p01, p11)| {
            let m11 = p11 + ratio;
            let m01 = p01 + p11 + ratio * c.half;
            let m00 = p00 + c.two * p01 + p11 + ratio * c.third;
            (m00, m01, m11)
        });
        let (k0, k1, s, inv) = match predicted {
            Some((m00, m01, _)) => {
                let s = m00 + T::ONE;
                let inv = T::ONE.div_by(s);
                (m00 * inv, m01 * inv, s, inv)
            }
            None => (T::ZERO, T::ZERO, T::ONE, T::ONE),
        };
        // 1/r̂ and 1/S (S = r̂·s, the predicted innovation variance), both in
        // units of r_initial.
        let inv_r = T::ONE.div_by(r_rel);
        let inv_s = inv_r * inv;
        let inv_r22 = inv_r * c.inv_22;
        Some(LineUpdate {
            predicted,
            gain: (k0, k1),
            scales: (inv_s, inv_r22),
            s,
            r_rel,
            ratio,
            sums: Sums {
                innovation: T::ZERO,
                n_innovation: 0,
                lag1: T::ZERO,
                n_lag1: 0,
                r: T::ZERO,
                n_r: 0,
                tracked: 0,
                started: 0,
            },
            next: 0,
        })
    }

    /// Updates up to `count` more bins of `line`, from
    /// [`LineUpdate::next_bin`] on: `inputs` yields their values (`None`:
    /// not visited) from that bin on, and ends after the line's last bin
    /// (the bins beyond, that an earlier line had, get the time update
    /// only). Returns whether every bin is done. O(count).
    pub fn update_some<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        line: &mut LineUpdate<T>,
        count: usize,
        inputs: impl Iterator<Item = Option<T>>,
    ) -> bool {
        let extent = state.extent;
        let end = line.next.saturating_add(count).min(extent);
        let inputs = inputs
            .map(|v| v.filter(|&v| self.accepts(v)))
            .chain(core::iter::repeat(None));
        let bins = state.bins.iter_mut().take(end).skip(line.next);
        for (bin, y) in bins.zip(inputs) {
            self.update_bin(bin, y, line.gain, line.scales, &mut line.sums);
        }
        line.next = end;
        end >= extent
    }

    /// Ends `line` (every bin updated, [`Self::update_some`] returned
    /// `true`): the shared measurement update and the noise estimates'
    /// step.
    pub fn end_line<const N: usize>(&self, state: &mut PredictorState<T, N>, line: LineUpdate<T>) {
        let c = self.c;
        let (k0, k1) = line.gain;
        let sums = &line.sums;
        if let Some((m00, m01, m11)) = line.predicted {
            if sums.tracked > 0 {
                let p11 = m11 - k1 * m01;
                state.p = Some((k0, k1, p11.clamp_to(T::ZERO, c.p_cap)));
                state.gain = Some((k0, k1));
            } else if m00 <= c.p_cap {
                state.p = Some((m00, m01, m11));
            }
        } else if sums.started > 0 {
            // The posterior after one value: level = y₁ (variance r), the
            // trend from its prior, 0 with the variance of one line's
            // process noise (q), uncorrelated.
            state.p = Some((T::ONE, T::ZERO, line.ratio));
        }
        self.adapt(state, line.r_rel, line.ratio, line.s, sums);
    }

    /// One bin's update (see [`Self::update`]).
    #[inline]
    fn update_bin(
        &self,
        b: &mut Bin<T>,
        y: Option<T>,
        (k0, k1): (T, T),
        (inv_s, inv_r22): (T, T),
        sums: &mut Sums<T>,
    ) {
        let c = &self.c;
        let lim = self.limit;
        let Some(y) = y else {
            b.level = (b.level + b.trend).clamp_to(-lim, lim);
            b.run = 0;
            return;
        };
        match b.seen {
            0 => {
                (b.level, b.trend, b.seen) = (y, T::ZERO, 1);
                sums.started += 1;
            }
            1 if b.run == 0 => {
                // The second value after a gap: start again from it.
                (b.level, b.trend) = (y, T::ZERO);
            }
            _ => {
                let lp = b.level + b.trend;
                let e = y - lp;
                b.level = (lp + k0 * e).clamp_to(-lim, lim);
                b.trend = (b.trend + k1 * e).clamp_to(-lim, lim);
                sums.tracked += 1;
                let z = e * self.inv_sigma0;
                if b.run > 0 {
                    let zs = z * inv_s;
                    sums.innovation = sums.innovation + (zs * z).clamp_to(T::ZERO, c.term);
                    sums.n_innovation += 1;
                    if b.seen >= 3 {
                        sums.lag1 = sums.lag1 + (zs * b.innovation).clamp_to(-c.term, c.term);
                        sums.n_lag1 += 1;
                    }
                }
                b.innovation = z;
                b.seen = b.seen.saturating_add(1);
            }
        }
        // Second differences along the slow axis, for r̂.
        if b.run >= 2 {
            let zd = ((y - b.prev) - b.diff) * self.inv_sigma0;
            if b.run >= 3 {
                let t = (zd * inv_r22) * (zd - c.four * b.dd);
                sums.r = sums.r + t.clamp_to(-c.term, c.term);
                sums.n_r += 1;
            }
            b.dd = zd;
        }
        if b.run >= 1 {
            b.diff = y - b.prev;
        }
        b.prev = y;
        b.run = b.run.saturating_add(1);
    }

    /// The per-line steps of the noise estimates (module docs).
    fn adapt<const N: usize>(
        &self,
        state: &mut PredictorState<T, N>,
        r_rel: T,
        ratio: T,
        s: T,
        sums: &Sums<T>,
    ) {
        let one = T::ONE;
        let mut r_new = r_rel;
        if sums.n_r > 0 {
            // The line's r estimate over r̂, bounded symmetrically about 1.
            let rho = sums
                .r
                .div_count(sums.n_r)
                .clamp_to(-(one + one), one + one + one + one);
            r_new = (r_rel + r_rel * (self.r_rate * (rho - one)))
                .clamp_to(self.r_rel_min, self.r_rel_max);
        }
        let mut ratio_new = ratio;
        if sums.n_lag1 > 0 {
            let rho1 = sums.lag1.div_count(sums.n_lag1);
            let step = (self.c.lag1_gain * rho1).clamp_to(-one, one + one + one);
            ratio_new =
                (ratio + ratio * (self.q_rate * step)).clamp_to(self.ratio_min, self.ratio_max);
        }
        state.noise = Some((r_new, ratio_new));
        state.innovation = (sums.n_innovation > 0)
            .then(|| (sums.innovation.div_count(sums.n_innovation), r_rel * s));
    }

    /// The prediction for the next line at bin `i`: `level + trend`, within
    /// `±value_limit`; `None` before bin `i` had a value (or for `i ≥ N`).
    /// O(1).
    #[inline]
    pub fn predicted<const N: usize>(&self, state: &PredictorState<T, N>, i: usize) -> Option<T> {
        state.bins.get(i).and_then(|b| self.prediction(b))
    }

    #[inline]
    fn prediction(&self, b: &Bin<T>) -> Option<T> {
        (b.seen > 0).then(|| (b.level + b.trend).clamp_to(-self.limit, self.limit))
    }

    /// Writes the predicted next line into `values` and `valid` (as
    /// [`Self::predicted`] per bin; bins beyond `N` are invalid, zero).
    /// O(bins).
    pub fn predict_line<const N: usize>(
        &self,
        state: &PredictorState<T, N>,
        values: &mut [T],
        valid: &mut [bool],
    ) {
        let bins = state.bins.iter().map(Some).chain(core::iter::repeat(None));
        for ((v, ok), b) in values.iter_mut().zip(valid.iter_mut()).zip(bins) {
            let p = b.and_then(|b| self.prediction(b));
            *ok = p.is_some();
            *v = p.unwrap_or(T::ZERO);
        }
    }

    /// The shared gain `(α, β)` (level, trend) of the last update, `None`
    /// before any bin had two values.
    pub fn gain<const N: usize>(&self, state: &PredictorState<T, N>) -> Option<(T, T)> {
        state.gain
    }

    /// The RMS innovation of the last line and the estimated q and r (in
    /// `f32`: for reports, and for a loop that adapts its bandwidth once per
    /// line).
    pub fn noise<const N: usize>(&self, state: &PredictorState<T, N>) -> NoiseEstimate {
        let r0 = self.params.r_initial;
        let (r_rel, ratio) = self.noise_of(state);
        let r = r_rel.to_f32() * r0;
        let ratio = ratio.to_f32();
        NoiseEstimate {
            rms_innovation: state
                .innovation
                .map(|(m, s)| libm::sqrtf((m.to_f32() * s.to_f32() * r0).max(0.0))),
            q: ratio * r,
            r,
            ratio,
            consistency: state.innovation.map(|(m, _)| m.to_f32()),
        }
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::fx::Fx;
    use crate::noise::Gaussian;
    use std::vec::Vec;

    fn fixed(q: f32, r: f32) -> PredictorParams {
        PredictorParams {
            r_initial: r,
            q_initial: q,
            r_rate: 0.0,
            q_rate: 0.0,
            ..PredictorParams::default()
        }
    }

    fn line<T: Real, const B: usize>(v: &[f32; B]) -> [T; B] {
        core::array::from_fn(|i| T::from_f32(v[i]))
    }

    /// Kalata's steady state for the white-noise-acceleration Q: α and β
    /// with β²/(1−α) = Λ² and α² = β(2−α) − β²/6, by bisection on α.
    fn kalata(lambda2: f64) -> (f64, f64) {
        let beta = |a: f64| 3.0 * ((2.0 - a) - ((2.0 - a) * (2.0 - a) - 2.0 * a * a / 3.0).sqrt());
        let (mut lo, mut hi) = (0.0f64, 1.0f64);
        for _ in 0..200 {
            let a = 0.5 * (lo + hi);
            let b = beta(a);
            if b * b / (1.0 - a) < lambda2 {
                lo = a;
            } else {
                hi = a;
            }
        }
        let a = 0.5 * (lo + hi);
        (a, beta(a))
    }

    /// The 2×2 DARE of the model (r = 1) in f64, iterated from a large P.
    fn dare(lambda2: f64) -> (f64, f64) {
        let (mut p00, mut p01, mut p11) = (1e6, 0.0, 1e6);
        let (mut k0, mut k1) = (0.0, 0.0);
        for _ in 0..100_000 {
            let m00 = p00 + 2.0 * p01 + p11 + lambda2 / 3.0;
            let m01 = p01 + p11 + lambda2 / 2.0;
            let m11 = p11 + lambda2;
            let s = m00 + 1.0;
            (k0, k1) = (m00 / s, m01 / s);
            (p00, p01, p11) = (m00 / s, m01 / s, m11 - m01 * m01 / s);
        }
        (k0, k1)
    }

    fn steady_gain<T: Real>(lambda2: f32) -> (f64, f64) {
        let mut g = Gaussian::new(11);
        let r = 1e-6f32;
        let pred = Predictor::<T>::new(&fixed(lambda2 * r, r), 8).unwrap();
        let mut s = PredictorState::<T, 8>::new();
        for _ in 0..3000 {
            let v: [f32; 8] = core::array::from_fn(|_| -1.3 + 1e-3 * g.sample());
            pred.update(&mut s, &line::<T, 8>(&v), &[true; 8]);
        }
        let (a, b) = pred.gain(&s).unwrap();
        (a.to_f32() as f64, b.to_f32() as f64)
    }

    #[test]
    fn steady_state_gain_is_kalatas_alpha_beta() {
        for lambda2 in [1e-6f32, 1e-4, 1e-2, 1.0, 100.0] {
            let (ka, kb) = kalata(lambda2 as f64);
            let (da, db) = dare(lambda2 as f64);
            // The two independent references agree.
            assert!(
                (ka - da).abs() < 1e-9 && (kb - db).abs() < 1e-9,
                "{lambda2}"
            );
            for (name, (a, b)) in [
                ("f32", steady_gain::<f32>(lambda2)),
                ("Fx", steady_gain::<Fx>(lambda2)),
            ] {
                std::println!(
                    "Λ²={lambda2:e} {name}: gain ({a:.7}, {b:.7}) Kalata ({ka:.7}, {kb:.7}) \
                     error ({:.1e}, {:.1e})",
                    a - ka,
                    b - kb
                );
                assert!(
                    (a - ka).abs() < 1e-4 && (b - kb).abs() < 1e-4,
                    "{name} {lambda2}"
                );
            }
        }
    }

    /// Synthetic scan: every bin an independent integrated random walk in
    /// the line index (exact samples of the model with `q`) around
    /// −1.3 V, plus white noise of variance `r`. Returns (r̂/r, q̂/q) after
    /// 100, 200 and 400 lines.
    fn converge<T: Real>(q: f64, r: f64, q0: f32, r0: f32, seed: u64) -> [(f64, f64); 3] {
        const B: usize = 200;
        let params = PredictorParams {
            r_initial: r0,
            q_initial: q0,
            r_min: r0 * 1e-4,
            r_max: r0 * 1e4,
            ..PredictorParams::default()
        };
        let pred = Predictor::<T>::new(&params, 256).unwrap();
        let mut s = PredictorState::<T, 256>::new();
        let mut g = Gaussian::new(seed);
        let mut truth = [(-1.3f64, 0.0f64); B];
        let (sq, sr) = (q.sqrt(), r.sqrt());
        let mut out = [(0.0, 0.0); 3];
        for k in 1..=400 {
            let mut v = [T::ZERO; B];
            for (x, (lev, tr)) in v.iter_mut().zip(truth.iter_mut()) {
                // w = chol(q·[[1/3, 1/2], [1/2, 1]])·n.
                let (n1, n2) = (g.sample() as f64, g.sample() as f64);
                *lev += *tr + sq * (n1 / 3f64.sqrt());
                *tr += sq * (n1 * 3f64.sqrt() / 2.0 + n2 / 2.0);
                *x = T::from_f32((*lev + sr * g.sample() as f64) as f32);
            }
            pred.update(&mut s, &v, &[true; B]);
            if let Some(slot) = [100, 200, 400].iter().position(|&n| n == k) {
                let e = pred.noise(&s);
                out[slot] = (e.r as f64 / r, e.q as f64 / q);
            }
        }
        out
    }

    #[test]
    fn noise_estimates_converge_on_synthetic_data() {
        // (true q, true r, initial q, initial r): started right, and 100×
        // and 10× off either way.
        let cases = [
            (1e-8, 1e-6, 1e-8f32, 1e-6f32),
            (1e-8, 1e-6, 1e-10, 1e-5),
            (1e-8, 1e-6, 1e-6, 1e-7),
            (1e-6, 1e-6, 1e-8, 1e-6),
            (1e-10, 1e-6, 1e-8, 1e-6),
        ];
        for (i, &(q, r, q0, r0)) in cases.iter().enumerate() {
            for (name, est) in [
                ("f32", converge::<f32>(q, r, q0, r0, 40 + i as u64)),
                ("Fx", converge::<Fx>(q, r, q0, r0, 40 + i as u64)),
            ] {
                std::println!(
                    "q={q:e} r={r:e} from ({q0:e}, {r0:e}) {name}: r̂/r, q̂/q after 100, 200, 400 \
                     lines: {:.3}/{:.3}, {:.3}/{:.3}, {:.3}/{:.3}",
                    est[0].0,
                    est[0].1,
                    est[1].0,
                    est[1].1,
                    est[2].0,
                    est[2].1
                );
                let (r_err, q_err) = est[2];
                assert!((r_err - 1.0).abs() < 0.2, "{name} case {i}: r̂/r = {r_err}");
                assert!(
                    (0.5..2.0).contains(&q_err),
                    "{name} case {i}: q̂/q = {q_err}"
                );
            }
        }
    }

    /// RMS over lines `from..lines` of (predictor, previous-line) errors
    /// against `target(k, i)` when line `k` is `value(k, i)` (f32).
    fn compare(
        lines: usize,
        from: usize,
        value: impl Fn(usize, usize, &mut Gaussian) -> (f32, f32),
    ) -> (f64, f64) {
        const B: usize = 100;
        let pred = Predictor::<f32>::new(&PredictorParams::default(), B).unwrap();
        let mut s = PredictorState::<f32, B>::new();
        let mut g = Gaussian::new(5);
        let mut prev = [0.0f32; B];
        let (mut sum_p, mut sum_l, mut n) = (0.0f64, 0.0f64, 0usize);
        for k in 0..lines {
            let mut v = [0.0f32; B];
            let mut target = [0.0f32; B];
            for (i, (x, t)) in v.iter_mut().zip(target.iter_mut()).enumerate() {
                (*x, *t) = value(k, i, &mut g);
            }
            if k >= from {
                for i in 0..B {
                    let p = pred.predicted(&s, i).unwrap() as f64;
                    sum_p += (p - target[i] as f64).powi(2);
                    sum_l += (prev[i] as f64 - target[i] as f64).powi(2);
                    n += 1;
                }
            }
            pred.update(&mut s, &v, &[true; B]);
            prev = v;
        }
        ((sum_p / n as f64).sqrt(), (sum_l / n as f64).sqrt())
    }

    #[test]
    fn beats_the_previous_line_on_drift_and_on_noise() {
        // A profile drifting by 1 mV per line under the tip, 0.1 mV noise;
        // errors against the noise-free next line, after 20 lines.
        let drift = 1e-3f32;
        let (ours, last) = compare(60, 20, |k, i, g| {
            let t = -1.3 + 0.01 * (i as f32 / 10.0).sin() + drift * k as f32;
            (t + 1e-4 * g.sample(), t)
        });
        std::println!("drift 1 mV/line: RMS error {ours:.3e} V, previous line {last:.3e} V");
        assert!(last > 0.9 * drift as f64);
        assert!(ours < 0.1 * last, "{ours} vs {last}");
        // Pure noise (1 mV) around a constant: mean square error against
        // the measured next line, whose previous-line value is 2r.
        let r = 1e-6f64;
        let (ours, last) = compare(500, 100, |_, i, g| {
            let v = -1.3 + 1e-3 * i as f32 / 100.0 + 1e-3 * g.sample();
            (v, v)
        });
        let (ours, last) = (ours * ours / r, last * last / r);
        std::println!("pure noise: MSE {ours:.3} r, previous line {last:.3} r");
        assert!((last - 2.0).abs() < 0.1);
        assert!(ours < 1.3, "{ours} r");
    }

    #[test]
    fn f32_and_fixed_point_agree() {
        const B: usize = 200;
        let params = PredictorParams::default();
        let pf = Predictor::<f32>::new(&params, B).unwrap();
        let px = Predictor::<Fx>::new(&params, B).unwrap();
        let (mut sf, mut sx) = (
            PredictorState::<f32, B>::new(),
            PredictorState::<Fx, B>::new(),
        );
        let mut g = Gaussian::new(9);
        let mut worst = 0.0f64;
        for k in 0..100 {
            let v: [f32; B] = core::array::from_fn(|i| {
                let (x, y) = (i as f32 / 15.0, k as f32 / 30.0);
                -1.3 + 0.02 * (x + y).sin() + 1e-3 * g.sample()
            });
            let ok: [bool; B] = core::array::from_fn(|i| (i + k) % 37 != 0);
            pf.update(&mut sf, &v, &ok);
            px.update(&mut sx, &line::<Fx, B>(&v), &ok);
            for i in 0..B {
                match (pf.predicted(&sf, i), px.predicted(&sx, i)) {
                    (Some(a), Some(b)) => worst = worst.max((a as f64 - b.to_f64()).abs()),
                    (a, b) => assert!(a.is_none() && b.is_none(), "line {k} bin {i}"),
                }
            }
        }
        let (nf, nx) = (pf.noise(&sf), px.noise(&sx));
        let ulp = f32::EPSILON as f64 * 1.3;
        std::println!(
            "f32 vs Fx over 100 lines: worst prediction difference {worst:.2e} V = {:.1} f32 \
             ulp at 1.3 V; r̂ {:e} / {:e}, q̂ {:e} / {:e}",
            worst / ulp,
            nf.r,
            nx.r,
            nf.q,
            nx.q
        );
        // A 20-bit DAC over ±10 V has a 19 µV LSB; stay below a tenth.
        assert!(worst < 2e-6, "{worst}");
        assert!((nf.r / nx.r - 1.0).abs() < 1e-3 && (nf.q / nx.q - 1.0).abs() < 1e-3);
    }

    /// A line of `B` values around −1.3 V with 1 mV noise and a drift.
    fn noisy<const B: usize>(g: &mut Gaussian, k: usize) -> [f32; B] {
        core::array::from_fn(|i| -1.3 + 1e-4 * (k + i) as f32 + 1e-3 * g.sample())
    }

    fn bounded<T: Real, const B: usize>(p: &Predictor<T>, s: &PredictorState<T, B>) {
        let e = p.noise(s);
        let prm = p.params();
        assert!(
            e.r >= prm.r_min * 0.999 && e.r <= prm.r_max * 1.001,
            "{e:?}"
        );
        assert!(e.ratio >= prm.ratio_min * 0.999 && e.ratio <= prm.ratio_max * 1.001);
        assert!(e.q.is_finite() && e.q >= 0.0);
        assert!(e.rms_innovation.is_none_or(|x| x.is_finite() && x >= 0.0));
        for i in 0..B {
            if let Some(v) = p.predicted(s, i) {
                assert!(v.to_f32().is_finite() && v.to_f32().abs() <= prm.value_limit);
            }
        }
    }

    #[test]
    fn invalid_bins_get_the_time_update_only_and_are_never_read() {
        const B: usize = 16;
        let p = Predictor::<f32>::new(&PredictorParams::default(), B).unwrap();
        let (mut a, mut b) = (
            PredictorState::<f32, B>::new(),
            PredictorState::<f32, B>::new(),
        );
        let mut g = Gaussian::new(1);
        for k in 0..40 {
            let v = noisy::<B>(&mut g, k);
            // Bin 3 is skipped for lines 10..20, bin 7 is never valid, bin
            // 9 only in line 0.
            let ok: [bool; B] = core::array::from_fn(|i| {
                !(i == 3 && (10..20).contains(&k)) && i != 7 && (i != 9 || k == 0)
            });
            // What an invalid bin holds must not matter.
            let mut w = v;
            for i in 0..B {
                if !ok[i] {
                    w[i] = [f32::NAN, 1e30, -7.0][k % 3];
                }
            }
            let before = (p.predicted(&a, 3), a.bins[3].trend);
            p.update(&mut a, &v, &ok);
            p.update(&mut b, &w, &ok);
            assert_eq!(a, b, "line {k}");
            if (10..20).contains(&k) {
                // Time update: the prediction advances by the trend.
                let (pred, trend) = (before.0.unwrap(), before.1);
                assert_eq!(p.predicted(&a, 3), Some(pred + trend));
            }
        }
        assert_eq!(p.predicted(&a, 7), None);
        let v0 = p.predicted(&a, 9).unwrap();
        assert!((v0 + 1.3).abs() < 0.01, "{v0}"); // its only value, trend 0
        bounded(&p, &a);
    }

    #[test]
    fn empty_line_changes_nothing() {
        const B: usize = 16;
        let p = Predictor::<Fx>::new(&PredictorParams::default(), B).unwrap();
        let mut s = PredictorState::<Fx, B>::new();
        let before = s.clone();
        p.update(&mut s, &[], &[]);
        assert_eq!(s, before);
        assert_eq!(p.predicted(&s, 0), None);
        let mut g = Gaussian::new(2);
        for k in 0..5 {
            p.update(&mut s, &line::<Fx, B>(&noisy::<B>(&mut g, k)), &[true; B]);
        }
        let before = s.clone();
        p.update(&mut s, &[], &[true; B]);
        assert_eq!(s, before);
        assert_eq!(s.lines(), 5);
        // A line whose bins are all invalid is a line without values: the
        // time update only.
        p.update(&mut s, &[Fx::ZERO; B], &[false; B]);
        assert_eq!(s.lines(), 6);
        assert_eq!(s.noise, before.noise);
        bounded(&p, &s);
    }

    #[test]
    fn lines_longer_than_the_capacity_are_cut() {
        const B: usize = 8;
        let p = Predictor::<f32>::new(&PredictorParams::default(), B).unwrap();
        let mut s = PredictorState::<f32, B>::new();
        let mut g = Gaussian::new(3);
        for k in 0..10 {
            let v = noisy::<20>(&mut g, k);
            // `valid` shorter than `values`: the missing entries are false.
            p.update(&mut s, &v, &[true; 12]);
        }
        assert!(p.predicted(&s, B - 1).is_some());
        assert_eq!(p.predicted(&s, B), None);
        assert_eq!(p.predicted(&s, usize::MAX), None);
        let (mut out, mut ok) = ([1.0f32; 20], [true; 20]);
        p.predict_line(&s, &mut out, &mut ok);
        assert!(ok[..B].iter().all(|&x| x) && ok[B..].iter().all(|&x| !x));
        assert!(out[B..].iter().all(|&x| x == 0.0));
        for (i, &x) in out.iter().enumerate().take(B) {
            assert_eq!(Some(x), p.predicted(&s, i));
        }
        // Shorter output slices than the line: filled as far as they go.
        let (mut out, mut ok) = ([0.0f32; 3], [false; 5]);
        p.predict_line(&s, &mut out, &mut ok);
        assert!(ok[..3].iter().all(|&x| x) && !ok[3]);
        // A zero-capacity state is inert.
        let mut z = PredictorState::<f32, 0>::new();
        p.update(&mut z, &[1.0], &[true]);
        assert_eq!(p.predicted(&z, 0), None);
        bounded(&p, &s);
    }

    fn rejects_non_finite_and_huge<T: Real>(bad: [f32; 5]) {
        const B: usize = 16;
        let p = Predictor::<T>::new(&PredictorParams::default(), B).unwrap();
        let (mut a, mut b) = (PredictorState::<T, B>::new(), PredictorState::<T, B>::new());
        let mut g = Gaussian::new(4);
        for k in 0..60 {
            let v = noisy::<B>(&mut g, k);
            // Bad values in every bin of a few lines and in one bin of
            // every line: the same as marking them invalid.
            let hit = |i: usize| k % 7 == 3 || i == k % B;
            let w: [f32; B] = core::array::from_fn(|i| if hit(i) { bad[k % 5] } else { v[i] });
            let ok: [bool; B] = core::array::from_fn(|i| !hit(i));
            p.update_f32(&mut a, &w, &[true; B]);
            p.update(&mut b, &line::<T, B>(&v), &ok);
            assert_eq!(a, b, "line {k}");
            bounded(&p, &a);
        }
    }

    #[test]
    fn non_finite_and_out_of_limit_values_are_skipped() {
        let bad = [f32::NAN, f32::INFINITY, f32::NEG_INFINITY, 1e30, -100.5];
        rejects_non_finite_and_huge::<f32>(bad);
        rejects_non_finite_and_huge::<Fx>(bad);
        // `update` on raw f32 values (no conversion) rejects them too.
        const B: usize = 16;
        let p = Predictor::<f32>::new(&PredictorParams::default(), B).unwrap();
        let (mut a, mut b) = (
            PredictorState::<f32, B>::new(),
            PredictorState::<f32, B>::new(),
        );
        let mut g = Gaussian::new(4);
        for k in 0..30 {
            let v = noisy::<B>(&mut g, k);
            let mut w = v;
            w[k % B] = bad[k % 5];
            let ok: [bool; B] = core::array::from_fn(|i| i != k % B);
            p.update(&mut a, &w, &[true; B]);
            p.update(&mut b, &v, &ok);
            assert_eq!(a, b, "line {k}");
        }
        // Fixed point: a saturated conversion is not a valid input.
        let p = Predictor::<Fx>::new(&PredictorParams::default(), B).unwrap();
        let (mut a, mut b) = (
            PredictorState::<Fx, B>::new(),
            PredictorState::<Fx, B>::new(),
        );
        for k in 0..30 {
            let v = line::<Fx, B>(&noisy::<B>(&mut g, k));
            let mut w = v;
            w[k % B] = [Fx::MAX, Fx::MIN][k % 2];
            let ok: [bool; B] = core::array::from_fn(|i| i != k % B);
            p.update(&mut a, &w, &[true; B]);
            p.update(&mut b, &v, &ok);
            assert_eq!(a, b, "line {k}");
        }
    }

    fn survives_spikes<T: Real>() {
        const B: usize = 64;
        let prm = PredictorParams::default();
        let p = Predictor::<T>::new(&prm, B).unwrap();
        let mut s = PredictorState::<T, B>::new();
        let mut g = Gaussian::new(6);
        let mut noise = Vec::new();
        for k in 0..300 {
            let mut v = noisy::<B>(&mut g, 0);
            if k == 100 {
                v = [99.0; B]; // a huge (but admitted) line
            }
            if k % 50 == 25 && k < 200 {
                v[k % B] = -99.0; // and single huge values
            }
            let before = p.noise(&s);
            p.update(&mut s, &line::<T, B>(&v), &[true; B]);
            let after = p.noise(&s);
            // Each estimate moves by a bounded factor per line.
            assert!(after.r <= before.r * (1.0 + 3.0 * prm.r_rate) * 1.001);
            assert!(after.r >= before.r * (1.0 - 3.0 * prm.r_rate) * 0.999);
            assert!(after.ratio <= before.ratio * (1.0 + 3.0 * prm.q_rate) * 1.001);
            assert!(after.ratio >= before.ratio * (1.0 - prm.q_rate) * 0.999);
            bounded(&p, &s);
            noise.push(after);
        }
        // It recovers (100 lines after the last spike): the noise estimate
        // back near 1 mV², the prediction back near −1.3 V.
        let last = noise.last().unwrap();
        std::println!("after spikes: {last:?}");
        assert!((0.5e-6..2e-6).contains(&last.r), "{last:?}");
        for i in 0..B {
            let v = p.predicted(&s, i).unwrap().to_f32();
            assert!((v + 1.3).abs() < 0.01, "{i}: {v}");
        }
    }

    #[test]
    fn huge_values_keep_every_estimate_bounded() {
        survives_spikes::<f32>();
        survives_spikes::<Fx>();
        // Garbage anywhere in ±value_limit for many lines: no panic, every
        // estimate within its bounds.
        for seed in 0..3 {
            let p = Predictor::<Fx>::new(&PredictorParams::default(), 32).unwrap();
            let pf = Predictor::<f32>::new(&PredictorParams::default(), 32).unwrap();
            let mut s = PredictorState::<Fx, 32>::new();
            let mut sf = PredictorState::<f32, 32>::new();
            let mut rng = crate::noise::Pcg32::new(seed, 1);
            for _ in 0..2000 {
                let v: [f32; 32] = core::array::from_fn(|_| 100.0 * rng.uniform_signed());
                let ok: [bool; 32] = core::array::from_fn(|_| rng.next_u32() % 4 != 0);
                p.update(&mut s, &line::<Fx, 32>(&v), &ok);
                pf.update(&mut sf, &v, &ok);
            }
            bounded(&p, &s);
            bounded(&pf, &sf);
        }
    }

    #[test]
    fn rejects_bad_parameters_by_name() {
        let field = |f: fn(&mut PredictorParams)| {
            let mut p = PredictorParams::default();
            f(&mut p);
            Predictor::<Fx>::new(&p, 256).unwrap_err().field
        };
        assert_eq!(field(|p| p.r_initial = f32::NAN), "predictor.r_initial");
        assert_eq!(field(|p| p.r_initial = 0.0), "predictor.r_initial");
        assert_eq!(field(|p| p.r_min = 1e-20), "predictor.r_min");
        assert_eq!(field(|p| p.r_max = 1e-7), "predictor.r_max");
        assert_eq!(field(|p| p.q_initial = 1.0), "predictor.q_initial");
        assert_eq!(field(|p| p.q_rate = 0.5), "predictor.q_rate");
        assert_eq!(field(|p| p.r_rate = -0.1), "predictor.r_rate");
        assert_eq!(field(|p| p.ratio_max = 1e5), "predictor.ratio_max");
        assert_eq!(field(|p| p.ratio_min = 0.0), "predictor.ratio_min");
        assert_eq!(field(|p| p.value_limit = 1e9), "predictor.value_limit");
        let e = Predictor::<Fx>::new(&PredictorParams::default(), 1 << 20).unwrap_err();
        assert_eq!(e.field, "predictor.capacity");
        assert!(Predictor::<f32>::new(&PredictorParams::default(), 1 << 20).is_ok());
        assert!(Predictor::<Fx>::new(&PredictorParams::default(), 0).is_ok());
    }
}
