//! Measuring the PLL (the frequency-shift detector) from a recorded bias
//! step: [`fit_step`].
//!
//! # The model
//!
//! The PLL is taken to be a unity-DC-gain first-order lag with bandwidth
//! ω = ω_PLL (rad/s) behind a dead time d ≥ 0. The board records the step
//! at its own sample period `Ts`: it writes the new bias at the end of
//! sample 0, and the reading taken j samples later (time `t_j = j·Ts` after
//! the write) is
//!
//! ```text
//! y_j  = b + Δ·(1 − g(t_j)) + noise,
//! g(t) = exp(−ω·(t − d))  for t > d,    g(t) = 1  for t ≤ d.
//! ```
//!
//! The board averages `A` = [`StepRecord::average`] consecutive readings
//! per recorded point: response point k (0-based) is the mean of the
//! readings j = k·A+1 … k·A+A, i.e. `b + Δ·(1 − G_k)` with `G_k` the mean
//! of g over those readings (computed in closed form, a geometric sum, so
//! the cost does not grow with A). Before the step, the
//! [`StepRecord::baseline`] points (each also a mean of A readings) were
//! recorded at the settled old bias: their model value is b.
//!
//! # The fit
//!
//! b and Δ enter linearly; for given (ω, d) they are the closed-form
//! solution of a 2×2 linear least-squares problem over the baseline and
//! the response together (the baseline pins b, which is what makes a
//! sub-sample dead time measurable). The two nonlinear parameters are
//! searched as (ln ω, d·ω) on a coarse grid, refined by Nelder–Mead on the
//! projected residual, and polished by Levenberg–Marquardt on all four
//! parameters with the analytic Jacobian. The dead time is constrained to
//! `0 ≤ d ≤ min(3/ω, T/4)` (at most three time constants, at most a quarter
//! of the record's duration T). Standard errors come from the Jacobian of
//! the four-parameter model at the optimum, scaled by the residual σ.
//!
//! The noise reference is the baseline: its scatter per point σ_point
//! (sample standard deviation), per single reading `σ_point·√A`, and as
//! the one-sided amplitude spectral density of white noise
//! `σ_sample·√(2·Ts)` (the inverse of
//! [`sqdm_core::plant::noise_sigma_for_asd`]). A noise-free record has a
//! numerical floor of 10⁻⁹ of the signal level instead.
//!
//! # Errors
//!
//! Every refusal is a [`PllFitError`]:
//! * [`InvalidSamplePeriod`](PllFitError::InvalidSamplePeriod),
//!   [`ZeroAverage`](PllFitError::ZeroAverage): the record's header is
//!   unusable.
//! * [`TooFewBaseline`](PllFitError::TooFewBaseline) (< 8 points),
//!   [`TooFewResponse`](PllFitError::TooFewResponse) (< 16 points): too
//!   short to measure the noise or the response.
//! * [`NonFinite`](PllFitError::NonFinite): a NaN or infinite value; the
//!   error names the record (baseline or response) and the index.
//! * [`NoResponse`](PllFitError::NoResponse): the step moved Δf (the
//!   last quarter of the response against the baseline) by less than 10
//!   noise σ of a point: nothing to fit.
//! * [`NotSettled`](PllFitError::NotSettled): the last quarter of the
//!   response still drifts (its fitted linear trend over the quarter is
//!   more than 3 of its own standard errors and more than 1 % of the
//!   step): the final value is not known; record longer or average more.
//! * [`TooFast`](PllFitError::TooFast): 63 % of the step is reached before
//!   the 3rd recorded point, so the rise is not resolved; record with a
//!   smaller `average`.
//! * [`NotFirstOrder`](PllFitError::NotFirstOrder): the best first-order
//!   fit leaves a structured residual: residual variance more than 4 times
//!   the baseline noise variance (χ²_red > 4), a local misfit (the mean
//!   residual of a window of consecutive points beyond 5 of its standard
//!   errors) or an overshoot beyond the final value (5 standard errors of
//!   a window mean). A second-order or oscillating PLL is refused, not
//!   fitted.
//! * [`Degenerate`](PllFitError::Degenerate): the fit's normal matrix is
//!   singular, no standard errors exist.

use std::fmt::Write as _;

/// Fewest baseline points.
const MIN_BASELINE: usize = 8;
/// Fewest response points.
const MIN_RESPONSE: usize = 16;
/// A step must exceed this many noise σ of a point.
const MIN_STEP_SIGMAS: f64 = 10.0;
/// A drift of the last quarter beyond this many of its standard errors…
const SETTLE_SIGMAS: f64 = 3.0;
/// …and beyond this fraction of the step is "not settled".
const SETTLE_FRACTION: f64 = 0.01;
/// Largest χ²_red (residual variance over baseline noise variance).
const MAX_CHI2: f64 = 4.0;
/// Largest window-mean residual or overshoot, in its standard errors.
const MAX_WINDOW_SIGMAS: f64 = 5.0;
/// The 1 − 1/e fraction of the step that defines the time constant.
const RISE_FRACTION: f64 = 0.63;
/// Upper bound of the dead time in time constants.
const MAX_DELAY_TAUS: f64 = 3.0;
/// Relative noise floor of a noise-free record.
const NOISE_FLOOR: f64 = 1e-9;

/// A recorded bias step (see the module docs).
#[derive(Clone, Debug, PartialEq)]
pub struct StepRecord {
    /// The board's sample period `Ts`, s.
    pub ts: f64,
    /// Readings averaged per recorded point (`A` ≥ 1).
    pub average: u32,
    /// Points recorded at the settled old bias before the step, Hz (each a
    /// mean of `average` readings).
    pub baseline: Vec<f64>,
    /// Points after the step, Hz: point k is the mean of the readings
    /// taken `k·A+1 … k·A+A` samples after the bias write.
    pub response: Vec<f64>,
}

/// The measured PLL: the result of [`fit_step`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct PllFit {
    /// PLL bandwidth ω_PLL, rad/s.
    pub omega: f64,
    /// Standard error of [`Self::omega`], rad/s.
    pub omega_stderr: f64,
    /// Dead time d ≥ 0, s.
    pub delay_s: f64,
    /// Standard error of [`Self::delay_s`], s.
    pub delay_stderr_s: f64,
    /// Δf before the step (b), Hz.
    pub before_hz: f64,
    /// Δf after the step, settled (b + Δ), Hz.
    pub after_hz: f64,
    /// RMS residual per recorded point (baseline and response, the
    /// residual sum of squares over `points − 4` degrees of freedom), Hz.
    pub residual_sigma_hz: f64,
    /// Noise σ of a single reading: the baseline points' scatter times √A,
    /// Hz.
    pub noise_sigma_per_sample_hz: f64,
    /// One-sided amplitude spectral density of the (white) reading noise,
    /// `σ_sample·√(2·Ts)`, Hz/√Hz.
    pub noise_asd: f64,
    /// Residual variance over the baseline noise variance per point (≈ 1
    /// for a first-order response).
    pub chi2_reduced: f64,
    /// Points fitted (baseline and response).
    pub points: usize,
}

/// Why a step record could not be fitted (see the module docs).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum PllFitError {
    /// The sample period is not a finite time > 0.
    #[error("sample period ts = {ts} s: must be a finite time greater than 0 s")]
    InvalidSamplePeriod {
        /// The given period, s.
        ts: f64,
    },
    /// `average` is 0.
    #[error(
        "average = 0 readings per point: every recorded point must average at least 1 reading"
    )]
    ZeroAverage,
    /// Too few baseline points to measure the noise.
    #[error(
        "only {found} baseline points before the step: at least {need} are needed to measure the noise"
    )]
    TooFewBaseline {
        /// Points given.
        found: usize,
        /// Points needed.
        need: usize,
    },
    /// Too few response points to fit the step.
    #[error(
        "only {found} response points after the step: at least {need} are needed to fit the step"
    )]
    TooFewResponse {
        /// Points given.
        found: usize,
        /// Points needed.
        need: usize,
    },
    /// A recorded value is NaN or infinite.
    #[error(
        "{record} point {index} is {value}: every recorded Δf must be a finite number of Hz \
         (a dropped or saturated reading?)"
    )]
    NonFinite {
        /// `"baseline"` or `"response"`.
        record: &'static str,
        /// Index of the point in that record (0-based).
        index: usize,
        /// The value.
        value: f64,
    },
    /// The step did not move Δf clearly above the noise.
    #[error(
        "no response to the bias step: the step moved Δf by {} Hz against noise {} Hz per point \
         (at least 10× the noise is needed); use a larger bias step",
        sig(*.step_hz), sig(*.noise_hz)
    )]
    NoResponse {
        /// The change of Δf (the last quarter of the response against the
        /// baseline), Hz.
        step_hz: f64,
        /// Noise σ per recorded point, Hz.
        noise_hz: f64,
    },
    /// The end of the response still drifts.
    #[error(
        "the response has not settled: over the last quarter of the record ({} s) Δf still drifts \
         by {} Hz ({} Hz would be noise); record longer or average more",
        sig(*.quarter_s), sig(*.drift_hz), sig(*.allowed_hz)
    )]
    NotSettled {
        /// The fitted linear trend over the last quarter, Hz.
        drift_hz: f64,
        /// The drift the noise explains (3 standard errors of the trend,
        /// or 1 % of the step if that is larger), Hz.
        allowed_hz: f64,
        /// Duration of the last quarter, s.
        quarter_s: f64,
    },
    /// The rise is over within the first two recorded points.
    #[error(
        "the response is too fast to resolve: {:.0} % of the step is reached at recorded point {} \
         (by {} ms after the bias write), before the 3rd point; record with a smaller `average` \
         (now {average} per point) so the rise spans several points",
        100.0 * .fraction, .point + 1, sig(1e3 * .time_s)
    )]
    TooFast {
        /// Fraction of the step reached at that point.
        fraction: f64,
        /// The point (0-based) at which 63 % is reached (0 or 1).
        point: usize,
        /// Time of that point's last reading after the bias write, s.
        time_s: f64,
        /// Readings per point.
        average: u32,
    },
    /// The best first-order fit leaves a structured residual.
    #[error(
        "the response is not first-order-like: residual RMS {} Hz against noise {} Hz \
         (χ²_red = {:.3}; largest local misfit {} Hz near t = {} s; overshoot {} Hz); \
         the PLL is not a first-order lag (a second-order or oscillating loop?)",
        sig(*.residual_rms_hz), sig(*.noise_hz), .chi2_reduced, sig(*.local_misfit_hz),
        sig(*.local_misfit_s), sig(*.overshoot_hz)
    )]
    NotFirstOrder {
        /// RMS residual per point, Hz.
        residual_rms_hz: f64,
        /// Baseline noise σ per point, Hz.
        noise_hz: f64,
        /// Residual variance over baseline noise variance.
        chi2_reduced: f64,
        /// Largest |mean residual| of a window of consecutive response
        /// points, Hz.
        local_misfit_hz: f64,
        /// Centre of that window, s after the bias write.
        local_misfit_s: f64,
        /// Largest window mean beyond the fitted final value, in the
        /// direction of the step, Hz (0 if none).
        overshoot_hz: f64,
    },
    /// The normal matrix at the optimum is singular.
    #[error(
        "the step does not determine ω_PLL and the dead time (singular fit); record a longer step \
         with more points on the rise"
    )]
    Degenerate,
}

/// `v` with about three significant digits, for messages.
fn sig(v: f64) -> String {
    let a = v.abs();
    let mut s = String::new();
    if a == 0.0 || !a.is_finite() {
        let _ = write!(s, "{v}");
    } else if (1e-4..1e6).contains(&a) {
        let decimals = (2.0 - a.log10().floor()).clamp(0.0, 8.0) as usize;
        let _ = write!(s, "{v:.decimals$}");
    } else {
        let _ = write!(s, "{v:.2e}");
    }
    s
}

/// The response shape for given (ω, d): `u_k = 1 − G_k` and its
/// derivatives, per point.
struct Shape {
    ts: f64,
    average: u64,
    points: usize,
}

impl Shape {
    /// Readings j ≥ 1 with `j·Ts ≤ d` (still at the old value).
    fn flat_readings(&self, d: f64) -> u64 {
        if d.is_nan() || d <= 0.0 {
            return 0;
        }
        let limit = (self.points as u64).saturating_mul(self.average);
        let mut j = (d / self.ts).floor().min(limit as f64) as u64;
        while j < limit && (j + 1) as f64 * self.ts <= d {
            j += 1;
        }
        while j > 0 && j as f64 * self.ts > d {
            j -= 1;
        }
        j
    }

    /// Fills `u[k] = 1 − G_k` and, if given, `du[k] = [∂u/∂ω, ∂u/∂d]`.
    fn fill(&self, omega: f64, d: f64, u: &mut [f64], mut du: Option<&mut [[f64; 2]]>) {
        let ts = self.ts;
        let a = self.average;
        let af = a as f64;
        let x = omega * ts;
        let one_minus_r = -(-x).exp_m1();
        let r = (-x).exp();
        let flat = self.flat_readings(d);
        for (k, uk) in u.iter_mut().enumerate() {
            let first = k as u64 * a + 1;
            let last = first + (a - 1);
            let (value, deriv) = if last <= flat {
                (0.0, [0.0, 0.0])
            } else {
                let start = first.max(flat + 1);
                let c = (last - start + 1) as f64;
                let tau = start as f64 * ts - d;
                let g = (-omega * tau).exp();
                // Σ_{i<c} rⁱ and Σ_{i<c} i·rⁱ.
                let q = -(-c * x).exp_m1() / one_minus_r;
                let s0 = g * q;
                let deriv = if du.is_some() {
                    let ri = r / one_minus_r * (q - c * (-(c - 1.0) * x).exp());
                    let s1 = g * (tau * q + ts * ri);
                    [s1 / af, -omega * s0 / af]
                } else {
                    [0.0, 0.0]
                };
                ((c - s0) / af, deriv)
            };
            *uk = value;
            if let Some(slot) = du.as_deref_mut().and_then(|du| du.get_mut(k)) {
                *slot = deriv;
            }
        }
    }
}

/// Everything the fit needs, allocated once.
struct Problem<'a> {
    shape: Shape,
    /// Baseline minus its mean.
    base: &'a [f64],
    /// Response minus the baseline mean.
    resp: &'a [f64],
    u: Vec<f64>,
    du: Vec<[f64; 2]>,
    omega_lo: f64,
    omega_hi: f64,
    span: f64,
}

impl Problem<'_> {
    fn max_delay(&self, omega: f64) -> f64 {
        (MAX_DELAY_TAUS / omega).min(0.25 * self.span)
    }

    /// The point (ω, d) of the search coordinates (ln ω, d·ω), clamped
    /// to the admissible box.
    fn search_point(&self, x: [f64; 2]) -> (f64, f64) {
        let omega = x[0].exp().clamp(self.omega_lo, self.omega_hi);
        let d = (x[1] / omega).clamp(0.0, self.max_delay(omega));
        (omega, d)
    }

    /// The closed-form (b, Δ) for `self.u` and the residual sum of squares.
    fn project(&self) -> (f64, f64, f64) {
        let n = (self.base.len() + self.resp.len()) as f64;
        let (mut su, mut suu, mut sy, mut suy) = (0.0, 0.0, 0.0, 0.0);
        for y in self.base {
            sy += y;
        }
        for (&u, &y) in self.u.iter().zip(self.resp) {
            su += u;
            suu += u * u;
            sy += y;
            suy += u * y;
        }
        let det = n * suu - su * su;
        if !(det.is_finite() && det > 1e-12 * n * suu.max(f64::MIN_POSITIVE)) {
            return (0.0, 0.0, f64::INFINITY);
        }
        let b = (suu * sy - su * suy) / det;
        let delta = (n * suy - su * sy) / det;
        (b, delta, self.rss(b, delta))
    }

    /// Residual sum of squares of (b, Δ) with `self.u`.
    fn rss(&self, b: f64, delta: f64) -> f64 {
        let mut s = 0.0;
        for y in self.base {
            s += (y - b) * (y - b);
        }
        for (&u, &y) in self.u.iter().zip(self.resp) {
            let r = y - b - delta * u;
            s += r * r;
        }
        if s.is_finite() {
            s
        } else {
            f64::INFINITY
        }
    }

    /// Projected residual at (ω, d): (b, Δ, RSS).
    fn eval(&mut self, omega: f64, d: f64) -> (f64, f64, f64) {
        self.shape.fill(omega, d, &mut self.u, None);
        self.project()
    }

    /// Full-model RSS at p = [b, Δ, ω, d].
    fn rss_full(&mut self, p: [f64; 4]) -> f64 {
        self.shape.fill(p[2], p[3], &mut self.u, None);
        self.rss(p[0], p[1])
    }

    /// Normal matrix JᵀJ and gradient Jᵀr of the full model at p.
    fn normal(&mut self, p: [f64; 4]) -> ([[f64; 4]; 4], [f64; 4]) {
        self.shape.fill(p[2], p[3], &mut self.u, Some(&mut self.du));
        let mut h = [[0.0; 4]; 4];
        let mut g = [0.0; 4];
        h[0][0] = self.base.len() as f64;
        for y in self.base {
            g[0] += y - p[0];
        }
        for ((&u, du), &y) in self.u.iter().zip(&self.du).zip(self.resp) {
            let row = [1.0, u, p[1] * du[0], p[1] * du[1]];
            let r = y - p[0] - p[1] * u;
            for ((hi, gi), ri) in h.iter_mut().zip(&mut g).zip(row) {
                *gi += ri * r;
                for (hij, rj) in hi.iter_mut().zip(row) {
                    *hij += ri * rj;
                }
            }
        }
        (h, g)
    }
}

/// Solves `(H + λ·diag(H))·x = g` over the parameters in `free` (the
/// others stay 0) by Cholesky on the diagonally scaled system.
fn solve_damped(h: &[[f64; 4]; 4], g: &[f64; 4], free: [bool; 4], lambda: f64) -> Option<[f64; 4]> {
    let mut idx = [0usize; 4];
    let mut n = 0;
    for (i, row) in h.iter().enumerate() {
        if free[i] && row[i] > 0.0 {
            idx[n] = i;
            n += 1;
        }
    }
    let idx = &idx[..n];
    let mut a = [[0.0; 4]; 4];
    let mut rhs = [0.0; 4];
    let mut scale = [0.0; 4];
    for (ii, &i) in idx.iter().enumerate() {
        scale[ii] = h[i][i].sqrt();
    }
    for (ii, &i) in idx.iter().enumerate() {
        for (jj, &j) in idx.iter().enumerate() {
            a[ii][jj] = h[i][j] / (scale[ii] * scale[jj]);
        }
        a[ii][ii] += lambda;
        rhs[ii] = g[i] / scale[ii];
    }
    let z = cholesky_solve(&mut a, &mut rhs, n)?;
    let mut x = [0.0; 4];
    for (ii, &i) in idx.iter().enumerate() {
        x[i] = z[ii] / scale[ii];
    }
    Some(x)
}

/// Solves the leading n×n block of `a·x = b` in place (a symmetric positive
/// definite); `None` if it is not.
fn cholesky_solve(a: &mut [[f64; 4]; 4], b: &mut [f64; 4], n: usize) -> Option<[f64; 4]> {
    for j in 0..n {
        let s = a[j][j] - a[j][..j].iter().map(|v| v * v).sum::<f64>();
        if !(s.is_finite() && s > 1e-14) {
            return None;
        }
        let l = s.sqrt();
        a[j][j] = l;
        for i in j + 1..n {
            let s = a[i][j]
                - a[i][..j]
                    .iter()
                    .zip(&a[j][..j])
                    .map(|(x, y)| x * y)
                    .sum::<f64>();
            a[i][j] = s / l;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i][k] * b[k];
        }
        b[i] = s / a[i][i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k][i] * b[k];
        }
        b[i] = s / a[i][i];
    }
    Some(*b)
}

/// The inverse of the 4×4 symmetric positive definite `h`; `None` if it is
/// singular.
fn inverse(h: &[[f64; 4]; 4]) -> Option<[[f64; 4]; 4]> {
    if h.iter()
        .enumerate()
        .any(|(i, row)| row[i].is_nan() || row[i] <= 0.0)
    {
        return None;
    }
    let mut out = [[0.0; 4]; 4];
    for col in 0..4 {
        let mut e = [0.0; 4];
        e[col] = 1.0;
        let x = solve_damped(h, &e, [true; 4], 0.0)?;
        for (row, v) in x.iter().enumerate() {
            out[row][col] = *v;
        }
    }
    Some(out)
}

/// Nelder–Mead minimisation of `f` over two coordinates from the simplex
/// `start`; returns the best vertex and its value.
fn nelder_mead(mut f: impl FnMut([f64; 2]) -> f64, start: [[f64; 2]; 3]) -> ([f64; 2], f64) {
    let mut s = start;
    let mut v = [f(s[0]), f(s[1]), f(s[2])];
    let lerp =
        |a: [f64; 2], b: [f64; 2], t: f64| [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
    for _ in 0..400 {
        // Order: s[0] best, s[2] worst.
        let mut order = [0usize, 1, 2];
        order.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
        s = [s[order[0]], s[order[1]], s[order[2]]];
        v = [v[order[0]], v[order[1]], v[order[2]]];
        let size = (0..2)
            .map(|c| (s[1][c] - s[0][c]).abs().max((s[2][c] - s[0][c]).abs()))
            .fold(0.0, f64::max);
        if size < 1e-11 || (v[2] - v[0]).abs() <= 1e-15 * v[0].abs() + f64::MIN_POSITIVE {
            break;
        }
        let centre = lerp(s[0], s[1], 0.5);
        let reflected = lerp(centre, s[2], -1.0);
        let fr = f(reflected);
        if fr < v[0] {
            let expanded = lerp(centre, s[2], -2.0);
            let fe = f(expanded);
            if fe < fr {
                (s[2], v[2]) = (expanded, fe);
            } else {
                (s[2], v[2]) = (reflected, fr);
            }
        } else if fr < v[1] {
            (s[2], v[2]) = (reflected, fr);
        } else {
            let (towards, ft) = if fr < v[2] {
                (lerp(centre, s[2], -0.5), fr)
            } else {
                (lerp(centre, s[2], 0.5), v[2])
            };
            let fc = f(towards);
            if fc < ft {
                (s[2], v[2]) = (towards, fc);
            } else {
                for i in 1..3 {
                    s[i] = lerp(s[0], s[i], 0.5);
                    v[i] = f(s[i]);
                }
            }
        }
    }
    let best = (0..3).fold(0, |b, i| if v[i] < v[b] { i } else { b });
    (s[best], v[best])
}

fn mean(xs: &[f64]) -> f64 {
    xs.iter().sum::<f64>() / xs.len() as f64
}

/// Fits the first-order-plus-dead-time model of the module docs to a
/// recorded bias step, or says why the record cannot be fitted.
pub fn fit_step(record: &StepRecord) -> Result<PllFit, PllFitError> {
    let ts = record.ts;
    if !(ts.is_finite() && ts > 0.0) {
        return Err(PllFitError::InvalidSamplePeriod { ts });
    }
    if record.average == 0 {
        return Err(PllFitError::ZeroAverage);
    }
    let (nb, nr) = (record.baseline.len(), record.response.len());
    if nb < MIN_BASELINE {
        return Err(PllFitError::TooFewBaseline {
            found: nb,
            need: MIN_BASELINE,
        });
    }
    if nr < MIN_RESPONSE {
        return Err(PllFitError::TooFewResponse {
            found: nr,
            need: MIN_RESPONSE,
        });
    }
    for (name, xs) in [
        ("baseline", &record.baseline),
        ("response", &record.response),
    ] {
        if let Some((index, &value)) = xs.iter().enumerate().find(|(_, v)| !v.is_finite()) {
            return Err(PllFitError::NonFinite {
                record: name,
                index,
                value,
            });
        }
    }
    let average = record.average;
    let af = average as f64;
    let point_s = af * ts;

    // The noise reference and the step seen in the raw data.
    let b0 = mean(&record.baseline);
    let base: Vec<f64> = record.baseline.iter().map(|y| y - b0).collect();
    let resp: Vec<f64> = record.response.iter().map(|y| y - b0).collect();
    let sigma_point = (base.iter().map(|y| y * y).sum::<f64>() / (nb - 1) as f64).sqrt();
    let nq = nr / 4;
    let tail = &resp[nr - nq..];
    let step0 = mean(tail);
    let level = b0.abs().max((b0 + step0).abs()).max(step0.abs());
    let sigma = sigma_point.max(NOISE_FLOOR * level).max(f64::MIN_POSITIVE);
    if step0.abs() <= MIN_STEP_SIGMAS * sigma {
        return Err(PllFitError::NoResponse {
            step_hz: step0,
            noise_hz: sigma_point,
        });
    }

    // Settled: the linear trend of the last quarter.
    let xm = (nq - 1) as f64 / 2.0;
    let (mut sxx, mut sxy) = (0.0, 0.0);
    for (i, y) in tail.iter().enumerate() {
        let dx = i as f64 - xm;
        sxx += dx * dx;
        sxy += dx * (y - step0);
    }
    let slope = sxy / sxx;
    let drift = slope * (nq - 1) as f64;
    // The tail's own scatter about its trend, if larger than the
    // baseline's (a baseline that happens to look quiet must not turn
    // the noise of the tail into "drift").
    let tail_sigma = (tail
        .iter()
        .enumerate()
        .map(|(i, y)| (y - step0 - slope * (i as f64 - xm)).powi(2))
        .sum::<f64>()
        / (nq - 2) as f64)
        .sqrt();
    let drift_sigma = sigma.max(tail_sigma) * (nq - 1) as f64 / sxx.sqrt();
    let allowed = (SETTLE_SIGMAS * drift_sigma).max(SETTLE_FRACTION * step0.abs());
    if drift.abs() > allowed {
        return Err(PllFitError::NotSettled {
            drift_hz: drift,
            allowed_hz: allowed,
            quarter_s: nq as f64 * point_s,
        });
    }

    // Too fast: 63 % reached at the 1st or 2nd point.
    let too_fast = |fractions: [f64; 2]| {
        (0..2)
            .find(|&k| fractions[k] >= RISE_FRACTION)
            .map(|point| PllFitError::TooFast {
                fraction: fractions[point],
                point,
                time_s: (point + 1) as f64 * point_s,
                average,
            })
    };
    if let Some(e) = too_fast([resp[0] / step0, resp[1] / step0]) {
        return Err(e);
    }

    // The fit.
    let span = nr as f64 * point_s;
    let mut pb = Problem {
        shape: Shape {
            ts,
            average: average as u64,
            points: nr,
        },
        base: &base,
        resp: &resp,
        u: vec![0.0; nr],
        du: vec![[0.0; 2]; nr],
        omega_lo: 0.1 / span,
        omega_hi: 5.0 / ts,
        span,
    };
    let (ln_lo, ln_hi) = (pb.omega_lo.ln(), pb.omega_hi.ln());
    let steps = ((ln_hi - ln_lo) / 0.2).ceil().clamp(16.0, 200.0) as usize;
    let spacing = (ln_hi - ln_lo) / steps as f64;
    let mut best = ([ln_lo, 0.0], f64::INFINITY);
    for i in 0..=steps {
        let ln_w = ln_lo + spacing * i as f64;
        for delay_taus in [0.0, 0.25, 0.5, 1.0, 1.5, 2.0, 3.0] {
            let (omega, d) = pb.search_point([ln_w, delay_taus]);
            let rss = pb.eval(omega, d).2;
            if rss < best.1 {
                best = ([ln_w, d * omega], rss);
            }
        }
    }
    let x0 = best.0;
    let (x, _) = {
        let pb = &mut pb;
        nelder_mead(
            |x| {
                let (omega, d) = pb.search_point(x);
                pb.eval(omega, d).2
            },
            [x0, [x0[0] + spacing, x0[1]], [x0[0], x0[1] + 0.25]],
        )
    };
    let (omega, d) = pb.search_point(x);
    let (b, delta, _) = pb.eval(omega, d);
    let mut p = [b, delta, omega, d];

    // Levenberg–Marquardt polish on all four parameters.
    let mut rss = pb.rss_full(p);
    let mut lambda = 1e-3;
    'outer: for _ in 0..200 {
        let (h, g) = pb.normal(p);
        loop {
            let mut free = [true; 4];
            let mut step = solve_damped(&h, &g, free, lambda);
            let d_max = pb.max_delay(p[2]);
            if let Some(s) = step {
                if (p[3] <= 0.0 && s[3] < 0.0) || (p[3] >= d_max && s[3] > 0.0) {
                    free[3] = false;
                    step = solve_damped(&h, &g, free, lambda);
                }
            }
            let candidate = step.map(|s| {
                let omega = (p[2] + s[2]).clamp(pb.omega_lo, pb.omega_hi);
                let d = (p[3] + s[3]).clamp(0.0, pb.max_delay(omega));
                [p[0] + s[0], p[1] + s[1], omega, d]
            });
            if let Some(c) = candidate {
                let rss_new = pb.rss_full(c);
                if rss_new < rss {
                    let gain = rss - rss_new;
                    p = c;
                    rss = rss_new;
                    lambda = (lambda * 0.1).max(1e-12);
                    if gain <= 1e-13 * rss_new {
                        break 'outer;
                    }
                    break;
                }
            }
            lambda *= 10.0;
            if lambda > 1e12 {
                break 'outer;
            }
        }
    }
    let [b, delta, omega, delay] = p;
    // The final model (pb.u) and its residuals.
    rss = pb.rss_full(p);
    let n = nb + nr;
    let sigma_hat = (rss / (n - 4) as f64).sqrt();
    let chi2 = (sigma_hat / sigma).powi(2);

    // The model's own rise must be resolved too.
    if let Some(e) = too_fast([pb.u[0], pb.u[1]]) {
        return Err(e);
    }

    // Structure: χ², local misfit, overshoot.
    let reference = sigma.max(sigma_hat);
    let window = (nr / 32).max(4);
    let sign = delta.signum();
    let (mut misfit, mut misfit_s, mut misfit_z, mut overshoot, mut overshoot_z) =
        (0.0, 0.0, 0.0f64, 0.0f64, 0.0f64);
    let se = reference / (window as f64).sqrt();
    for (w, (ys, us)) in resp.chunks(window).zip(pb.u.chunks(window)).enumerate() {
        if ys.len() < window {
            break;
        }
        let m = ys
            .iter()
            .zip(us)
            .map(|(y, u)| y - b - delta * u)
            .sum::<f64>()
            / window as f64;
        if (m / se).abs() > misfit_z {
            misfit_z = (m / se).abs();
            misfit = m;
            misfit_s = (w as f64 * window as f64 + window as f64 / 2.0) * point_s;
        }
        let over = sign * (mean(ys) - b - delta);
        if over / se > overshoot_z {
            overshoot_z = over / se;
            overshoot = over;
        }
    }
    if chi2 > MAX_CHI2 || misfit_z > MAX_WINDOW_SIGMAS || overshoot_z > MAX_WINDOW_SIGMAS {
        return Err(PllFitError::NotFirstOrder {
            residual_rms_hz: sigma_hat,
            noise_hz: sigma_point,
            chi2_reduced: chi2,
            local_misfit_hz: misfit,
            local_misfit_s: misfit_s,
            overshoot_hz: overshoot,
        });
    }

    let (h, _) = pb.normal(p);
    let cov = inverse(&h).ok_or(PllFitError::Degenerate)?;
    let stderr = |i: usize| sigma_hat * cov[i][i].max(0.0).sqrt();
    let sample_sigma = sigma_point * af.sqrt();
    Ok(PllFit {
        omega,
        omega_stderr: stderr(2),
        delay_s: delay,
        delay_stderr_s: stderr(3),
        before_hz: b0 + b,
        after_hz: b0 + b + delta,
        residual_sigma_hz: sigma_hat,
        noise_sigma_per_sample_hz: sample_sigma,
        noise_asd: sample_sigma * (2.0 * ts).sqrt(),
        chi2_reduced: chi2,
        points: n,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use sqdm_core::noise::Gaussian;
    use sqdm_core::{Plant, PlantParams, SpectrumParams};

    /// A record synthesised reading by reading, straight from the module
    /// docs' definition: `frac(t)` is the fraction of the step reached
    /// `t` s after the write; every reading gets N(0, noise²).
    #[allow(clippy::too_many_arguments)]
    fn synth(
        ts: f64,
        average: u32,
        baseline: usize,
        response: usize,
        before: f64,
        step: f64,
        noise: f64,
        seed: u64,
        frac: impl Fn(f64) -> f64,
    ) -> StepRecord {
        let mut rng = Gaussian::new(seed);
        let mut reading = |v: f64| v + noise * rng.sample() as f64;
        let a = average as usize;
        let baseline = (0..baseline)
            .map(|_| (0..a).map(|_| reading(before)).sum::<f64>() / a as f64)
            .collect();
        let response = (0..response)
            .map(|k| {
                (k * a + 1..=k * a + a)
                    .map(|j| reading(before + step * frac(j as f64 * ts)))
                    .sum::<f64>()
                    / a as f64
            })
            .collect();
        StepRecord {
            ts,
            average,
            baseline,
            response,
        }
    }

    fn first_order(omega: f64, d: f64) -> impl Fn(f64) -> f64 {
        move |t| {
            if t > d {
                1.0 - (-omega * (t - d)).exp()
            } else {
                0.0
            }
        }
    }

    #[test]
    fn noise_free_first_order_steps_are_recovered_exactly() {
        let r = synth(5e-3, 1, 32, 256, -1.0, -2.5, 0.0, 1, first_order(10.0, 0.0));
        let f = fit_step(&r).unwrap();
        assert!((f.omega / 10.0 - 1.0).abs() < 1e-6, "{f:?}");
        assert!(f.delay_s < 1e-6, "{f:?}");
        assert!((f.before_hz + 1.0).abs() < 1e-9 && (f.after_hz + 3.5).abs() < 1e-9);
        assert_eq!(f.points, 288);

        let r = synth(5e-3, 3, 32, 256, 0.5, 1.5, 0.0, 1, first_order(10.0, 12e-3));
        let f = fit_step(&r).unwrap();
        assert!((f.omega / 10.0 - 1.0).abs() < 1e-6, "{f:?}");
        assert!((f.delay_s - 12e-3).abs() < 1e-8, "{f:?}");
        assert!((f.before_hz - 0.5).abs() < 1e-9 && (f.after_hz - 2.0).abs() < 1e-9);
    }

    /// The bias step 0.7 V → 1.7 V of the real plant (background only),
    /// recorded as the module docs describe.
    fn plant_record(ts: f64, average: u32, seed: u64) -> StepRecord {
        let dips = SpectrumParams::paper_positions();
        let (v0, v1) = (0.7f32, 1.7f32);
        let mut plant = Plant::new(&PlantParams::paper(), ts as f32, seed, v0, dips).unwrap();
        let a = average as usize;
        let baseline = (0..32)
            .map(|_| (0..a).map(|_| plant.measure() as f64).sum::<f64>() / a as f64)
            .collect();
        let response = (0..256)
            .map(|_| (0..a).map(|_| plant.step(v1, dips) as f64).sum::<f64>() / a as f64)
            .collect();
        StepRecord {
            ts,
            average,
            baseline,
            response,
        }
    }

    /// ω_PLL of the plant (10 s⁻¹, no dead time) from one record per
    /// sampling scheme. The 10 % bound on the noise estimate is tight for
    /// 32 baseline points (its scatter is 12.7 %, so about 60 % of seeds
    /// meet it; seed 0 does for both records); the seed-independent check
    /// of the estimate is the next test.
    #[test]
    fn the_plant_pll_is_measured() {
        for (ts, average, seed) in [(5e-3, 1, 0), (50e-6, 100, 0)] {
            let f = fit_step(&plant_record(ts, average, seed)).unwrap();
            let err = f.omega / 10.0 - 1.0;
            println!(
                "Ts = {ts} s, A = {average}: ω = {:.4} ± {:.4} s⁻¹ (error {:+.3} %), d = {:.3e} ± {:.1e} s, \
                 σ_sample = {:.4} Hz, ASD = {:.3e} Hz/√Hz, χ² = {:.3}",
                f.omega,
                f.omega_stderr,
                100.0 * err,
                f.delay_s,
                f.delay_stderr_s,
                f.noise_sigma_per_sample_hz,
                f.noise_asd,
                f.chi2_reduced
            );
            assert!(err.abs() < 0.05, "{f:?}");
            assert!(f.delay_s <= 2.0 * ts, "{f:?}");
            assert!(
                (f.noise_sigma_per_sample_hz / 0.03 - 1.0).abs() < 0.1,
                "{f:?}"
            );
            // The ω error is consistent with its standard error.
            assert!((f.omega - 10.0).abs() < 5.0 * f.omega_stderr, "{f:?}");
        }
    }

    /// The same over 64 seeds each: no refusal, every ω within 5 %, and
    /// the noise estimate unbiased (its mean within 4 % of 0.03 Hz: one
    /// 32-point estimate scatters by 1/√(2·31) = 12.7 %, the mean of 64
    /// by 1.6 %).
    #[test]
    fn the_plant_pll_is_measured_for_every_seed() {
        for (ts, average) in [(5e-3, 1), (50e-6, 100)] {
            let (mut worst, mut worst_delay, mut sigma_sum) = (0.0f64, 0.0f64, 0.0);
            let seeds = 64;
            for seed in 100..100 + seeds {
                let f = fit_step(&plant_record(ts, average, seed))
                    .unwrap_or_else(|e| panic!("Ts = {ts}, seed {seed}: {e}"));
                worst = worst.max((f.omega / 10.0 - 1.0).abs());
                // At A = 100 a point lasts 100·Ts: the dead time is
                // resolved to its standard error (≈ Ts), not to 2·Ts.
                assert!(
                    f.delay_s <= (2.0 * ts).max(4.0 * f.delay_stderr_s),
                    "seed {seed}: {f:?}"
                );
                worst_delay = worst_delay.max(f.delay_s / ts);
                sigma_sum += f.noise_sigma_per_sample_hz;
            }
            let sigma_mean = sigma_sum / seeds as f64;
            println!(
                "Ts = {ts} s, A = {average}, {seeds} seeds: largest ω error {:.3} %, largest d {worst_delay:.2}·Ts, \
                 mean σ_sample {sigma_mean:.5} Hz",
                100.0 * worst
            );
            assert!(worst < 0.05);
            assert!((sigma_mean / 0.03 - 1.0).abs() < 0.04);
        }
    }

    #[test]
    fn second_order_and_oscillating_responses_are_refused() {
        let w = 20.0;
        let critically_damped = move |t: f64| 1.0 - (1.0 + w * t) * (-w * t).exp();
        let r = synth(5e-3, 1, 32, 256, -1.0, -2.5, 0.01, 3, critically_damped);
        let e = fit_step(&r).unwrap_err();
        assert!(matches!(e, PllFitError::NotFirstOrder { .. }), "{e}");
        assert!(e.to_string().contains("not first-order-like"), "{e}");
        println!("{e}");

        let (wn, zeta) = (20.0, 0.3);
        let wd = wn * f64::sqrt(1.0 - zeta * zeta);
        let underdamped = move |t: f64| {
            1.0 - (-zeta * wn * t).exp()
                * ((wd * t).cos() + zeta / (1.0 - zeta * zeta).sqrt() * (wd * t).sin())
        };
        let r = synth(5e-3, 1, 32, 256, -1.0, -2.5, 0.01, 4, underdamped);
        let e = fit_step(&r).unwrap_err();
        assert!(
            matches!(e, PllFitError::NotFirstOrder { overshoot_hz, .. } if overshoot_hz > 0.5),
            "{e}"
        );
        println!("{e}");
    }

    #[test]
    fn bad_records_are_refused_with_their_reason() {
        let ok = |seed| {
            synth(
                5e-3,
                1,
                32,
                256,
                -1.0,
                -2.5,
                0.03,
                seed,
                first_order(10.0, 0.0),
            )
        };
        assert!(fit_step(&ok(5)).is_ok());

        let r = synth(5e-3, 1, 32, 256, -1.0, 0.0, 0.03, 5, first_order(10.0, 0.0));
        let e = fit_step(&r).unwrap_err();
        assert!(matches!(e, PllFitError::NoResponse { .. }), "{e}");
        println!("{e}");

        let r = synth(5e-3, 1, 32, 256, -1.0, -2.5, 0.03, 6, first_order(0.2, 0.0));
        let e = fit_step(&r).unwrap_err();
        assert!(matches!(e, PllFitError::NotSettled { .. }), "{e}");
        assert!(
            e.to_string().contains("record longer or average more"),
            "{e}"
        );
        println!("{e}");

        let r = synth(
            5e-3,
            4,
            32,
            256,
            -1.0,
            -2.5,
            0.03,
            7,
            first_order(5000.0, 0.0),
        );
        let e = fit_step(&r).unwrap_err();
        assert!(matches!(e, PllFitError::TooFast { point: 0, .. }), "{e}");
        assert!(e.to_string().contains("smaller `average`"), "{e}");
        println!("{e}");

        let mut r = ok(8);
        r.response[17] = f64::NAN;
        let e = fit_step(&r).unwrap_err();
        assert!(
            matches!(e, PllFitError::NonFinite { record: "response", index: 17, value } if value.is_nan()),
            "{e}"
        );
        assert!(e.to_string().starts_with("response point 17 is NaN"), "{e}");
        println!("{e}");
        let mut r = ok(8);
        r.baseline[3] = f64::INFINITY;
        let e = fit_step(&r).unwrap_err();
        assert!(e.to_string().starts_with("baseline point 3 is inf"), "{e}");

        for ts in [0.0, -5e-3, f64::NAN, f64::INFINITY] {
            let r = StepRecord { ts, ..ok(9) };
            let e = fit_step(&r).unwrap_err();
            assert!(matches!(e, PllFitError::InvalidSamplePeriod { .. }), "{e}");
        }
        println!(
            "{}",
            fit_step(&StepRecord { ts: 0.0, ..ok(9) }).unwrap_err()
        );
        let e = fit_step(&StepRecord {
            average: 0,
            ..ok(9)
        })
        .unwrap_err();
        assert_eq!(e, PllFitError::ZeroAverage);
        println!("{e}");

        let mut r = ok(10);
        r.baseline.truncate(7);
        let e = fit_step(&r).unwrap_err();
        assert_eq!(e, PllFitError::TooFewBaseline { found: 7, need: 8 });
        let mut r = ok(10);
        r.response.truncate(15);
        let e = fit_step(&r).unwrap_err();
        assert_eq!(
            e,
            PllFitError::TooFewResponse {
                found: 15,
                need: 16
            }
        );
        println!("{e}");
    }
}
