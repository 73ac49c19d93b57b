//! `sqdm ctl lock`: the procedure's set-up (Sec. V-B, steps 1, 2 and 5) as
//! one action on a board, and the relock after a lost dip.
//!
//! ```text
//! 1. measure the PLL   arm off the dips; record a bias step at the board's
//!                      rate (two Sweeps of one bias each); fit a first-order
//!                      lag with dead time (tune::pll): ω_PLL, delay, noise
//! 2. wide sweep        both dips and the background parabola (tune's fit,
//!                      its PLL-lag model from the measured ω_PLL)
//! 3. local sweep       ±span around the dip found (tune's fit, this dip only)
//! 4. check             a dip, one candidate, converged, inside the clamp
//!                      advise: the loop's predicted step response and
//!                      noise on the fitted plant (link::advise)
//! 5. engage            push the tracker (its PLL zero at the measured ω_PLL)
//!                      and the fitted model; arm at the operating point;
//!                      start; the feedforward on (it engages by itself after
//!                      the first line(s))
//! ```
//!
//! Every check comes before anything is pushed: a refusal leaves the
//! board's parameters as they were (and the board armed at the bias it
//! held before, so a step or a sweep leaves no trace but the time).
//! A relock ([`relock`]) repeats 3–5 around the last good bias without
//! re-arming: the model is pushed, and `Resume` starts the loop where the
//! scan paused, keeping the feedforward and the lines.

// `!(x >= y)` is deliberate: it is true for NaN, which is to be refused.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use std::time::{Duration, Instant};

use serde::Serialize;
use sqdm_core::{
    Dip, DipPositions, FeedbackParams, FeedforwardSource, Spectrum, SpectrumModel, SpectrumParams,
    TrackerParams,
};
use sqdm_hal::protocol::{BoardParams, Interleave, SweepRequest, SweepState};

use super::client::Client;
use super::error::LinkError;
use crate::tune::fit::{A1, A2, A3, D_NEG, D_POS, V_NEG, V_POS, W_NEG, W_POS};
use crate::tune::{
    fit_spectrum, fit_step, FitOptions, PllFit, PllFitError, SpectrumFit, StepRecord,
};

/// Options of [`lock`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LockOptions {
    /// The dip to lock on.
    pub dip: Dip,
    /// Where the dip is expected, V (default: the board's model).
    pub around: Option<f32>,
    /// Half-width of the local sweep, V (default: 10 widths of the dip).
    pub span: Option<f32>,
    /// Loop bandwidth λ of the tracker, s⁻¹ (default: sqdm-core's).
    pub bandwidth: Option<f32>,
    /// Image lines after which the feedforward engages (0: off).
    pub ff_after_lines: u16,
    /// Which earlier passes the feedforward predicts from. `None`: the
    /// board's own source if it already runs the tracker (a choice made
    /// for it is kept), else the tracker's own
    /// (`FeedbackParams::default_feedforward_source`: the predictor), as
    /// `sqdm simulate` and `BoardParams::new` give it.
    pub feedforward_source: Option<FeedforwardSource>,
    /// Start the loop after arming.
    pub start: bool,
    /// The tracker holds when its search for a lost dip is over
    /// (`TrackerParams::hold_when_lost`): for a host that relocks.
    pub hold_when_lost: bool,
    /// The scan's time per pass, s, if known: the advisor then predicts
    /// the noise-limited error of an image pixel.
    pub pass_time: Option<f64>,
    /// Skip the wide sweep: keep the board's model (the last lock's fit)
    /// for the background and the other dip, if the local sweep shows it
    /// still valid (else refused).
    pub reuse_model: bool,
    /// Lock both dips for an interleaved scan: `dip` first on every line,
    /// then the other, each located by its own local sweep, the PLL given
    /// ten of its measured time constants after every dip switch.
    pub interleaved: bool,
}

/// The second dip of an interleaved lock ([`LockReport::interleaved`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct InterleavedLock {
    /// The second dip.
    pub dip: Dip,
    /// Its local fit.
    pub fit: DipFit,
    /// Its operating point, V (where it is parked until its first pass).
    pub operating_point: f32,
    /// The PLL's settling after each ramp to a dip, s (ten time constants
    /// of the measured PLL).
    pub settle_s: f32,
    /// The rest the scanner must make at each line's start for the
    /// switch, s: the ramp between the two operating points at the slew
    /// limit, 20 % over (the dips move with the sample's potential), and
    /// the settling (`sqdm emulate --line-repeats 2 --dwell` at least this).
    pub rest_s: f32,
}

/// Why a lock did not happen.
#[derive(Debug, thiserror::Error)]
pub enum LockError {
    /// The link failed or the board refused a request.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// A check failed; nothing was pushed.
    #[error("lock refused at {stage}: {reason}")]
    Refused {
        /// The step that failed (`pll step`, `wide sweep`, `local sweep`, `check`).
        stage: &'static str,
        /// What was wrong, in the user's terms.
        reason: String,
    },
}

fn refuse(stage: &'static str, reason: impl Into<String>) -> LockError {
    LockError::Refused {
        stage,
        reason: reason.into(),
    }
}

/// One sweep the lock made.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct SweepMade {
    /// What it was for.
    pub purpose: &'static str,
    /// First bias, V.
    pub from: f32,
    /// Last bias, V.
    pub to: f32,
    /// Points.
    pub points: u16,
    /// Samples settled per point.
    pub settle: u16,
    /// Samples averaged per point.
    pub average: u16,
    /// Board time it took, s (points · (settle + average) · Ts).
    pub board_seconds: f64,
}

/// The fitted dip the lock engaged on.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct DipFit {
    /// The spectrum minimum next to the dip (Δf′ = 0), V.
    pub v_min: f64,
    /// Its standard error, V.
    pub v_min_stderr: Option<f64>,
    /// The dip parameter V∓ of the model, V.
    pub position: f64,
    /// Its standard error, V.
    pub position_stderr: Option<f64>,
    /// Width w∓, V.
    pub width: f64,
    /// Its standard error, V.
    pub width_stderr: Option<f64>,
    /// Depth d∓, Hz.
    pub depth: f64,
    /// χ²/dof of the local fit with the measured noise.
    pub chi2_reduced: f64,
    /// Whether the solver converged.
    pub converged: bool,
}

/// What [`lock`] did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct LockReport {
    /// The loop was engaged.
    pub locked: bool,
    /// The dip.
    pub dip: Dip,
    /// The local fit of the dip.
    pub fit: DipFit,
    /// The measured PLL.
    pub pll: PllFit,
    /// The bias the board was armed at, V.
    pub operating_point: f32,
    /// The tracker's loop bandwidth λ, s⁻¹ (with `adaptive`, its maximum).
    pub bandwidth: f32,
    /// The tracker's adaptive bandwidth, if on (the default; a fixed
    /// `--bandwidth` turns it off).
    pub adaptive: Option<sqdm_core::AdaptiveBandwidth>,
    /// The loop was started.
    pub started: bool,
    /// Image lines after which the feedforward engages (0: off).
    pub ff_after_lines: u16,
    /// Which earlier passes the feedforward predicts from (its
    /// parameter-file name).
    pub feedforward_source: &'static str,
    /// The sweeps made.
    pub sweeps: Vec<SweepMade>,
    /// What the pushed parameters were predicted to do before engaging
    /// ([`super::advise`]; `None` if the prediction failed).
    pub advice: Option<super::advise::Advice>,
    /// Wall time of the whole lock, s.
    pub seconds: f64,
    /// The second dip of an interleaved lock.
    pub interleaved: Option<InterleavedLock>,
    /// The parameters pushed.
    #[serde(skip)]
    pub params: BoardParams,
}

/// Runs one sweep to its end; refuses an aborted one.
fn sweep(
    c: &mut Client,
    purpose: &'static str,
    req: SweepRequest,
    ts: f64,
    made: &mut Vec<SweepMade>,
) -> Result<Vec<(f64, f64)>, LockError> {
    let board_seconds = f64::from(req.points) * f64::from(req.settle + req.average) * ts;
    let bar = crate::progress::progress_bar(u64::from(req.points), purpose);
    let limit = Duration::from_secs_f64(board_seconds * 3.0 + 10.0);
    let (state, points) = c.sweep_with(req, limit, &mut |done, _| {
        bar.set_position(u64::from(done));
    })?;
    bar.finish_and_clear();
    made.push(SweepMade {
        purpose,
        from: req.from,
        to: req.to,
        points: req.points,
        settle: req.settle,
        average: req.average,
        board_seconds,
    });
    if state != SweepState::Done || points.len() < usize::from(req.points) {
        return Err(refuse(
            "sweep",
            format!(
                "the {purpose} ended {state:?} after {} of {} points (a bias write failed, or it \
                 timed out after {:.0} s)",
                points.len(),
                req.points,
                limit.as_secs_f64()
            ),
        ));
    }
    Ok(points
        .iter()
        .map(|p| (f64::from(p.vb), f64::from(p.delta_f)))
        .collect())
}

fn samples(seconds: f64, ts: f64) -> u16 {
    (seconds / ts).ceil().clamp(1.0, 10_000.0) as u16
}

/// Where the dips are expected: the board's model, the chosen dip moved to
/// `around` (the other by the same shift: both move with the potential).
fn expected(p: &BoardParams, dip: Dip, around: Option<f32>) -> DipPositions {
    let mut d = p.model.dips;
    if let Some(a) = around {
        let shift = a - d.get(dip);
        d.v_neg += shift;
        d.v_pos += shift;
    }
    d
}

/// Step 1: a bias step on the background, off both dips, recorded at the
/// board's rate and fitted by a first-order lag with dead time. Leaves the
/// board armed at the step's lower bias.
pub fn measure_pll(
    c: &mut Client,
    p: &BoardParams,
    dips: DipPositions,
    made: &mut Vec<SweepMade>,
) -> Result<(PllFit, (f32, f32)), LockError> {
    let ts = f64::from(p.controller.ts);
    let limits = p.controller.limits;
    let s = p.model.spectrum;
    let lo = (dips.v_neg + 10.0 * s.w_neg).max(limits.vb_min);
    let hi = (dips.v_pos - 10.0 * s.w_pos).min(limits.vb_max);
    if !(hi - lo >= 0.2) {
        return Err(refuse(
            "pll step",
            format!(
                "no room for a bias step off the dips inside the safe range: between {lo:.3} and \
                 {hi:.3} V (10 widths from each dip, inside limits.vb_min/vb_max)"
            ),
        ));
    }
    // The pair a third of the room apart with the largest background
    // change (a step across the parabola's vertex shows nothing).
    let spectrum = Spectrum::new(s).map_err(|e| refuse("pll step", e.to_string()))?;
    let third = (hi - lo) / 3.0;
    let (v_lo, v_hi) = (0..=16)
        .map(|k| lo + (hi - lo - third) * k as f32 / 16.0)
        .map(|a| (a, a + third))
        .max_by(|a, b| {
            let d = |(x, y): (f32, f32)| (spectrum.background(y) - spectrum.background(x)).abs();
            d(*a).total_cmp(&d(*b))
        })
        .unwrap_or((lo, hi));
    // 256 points over ≈ 1.3 s first; longer if the response has not
    // settled, finer if it rose within a few points.
    let mut average = samples(1.28 / 256.0, ts).max(1);
    let points = 256u16;
    let mut last_error = String::new();
    for _ in 0..5 {
        c.arm(Some(v_lo))?;
        let at = |v: f32| SweepRequest {
            from: v,
            to: v,
            points,
            settle: 0,
            average,
        };
        let settle = sweep(c, "pll settle", at(v_lo), ts, made)?;
        let step = sweep(c, "pll step", at(v_hi), ts, made)?;
        let record = StepRecord {
            ts,
            average: u32::from(average),
            baseline: settle.iter().skip(192).map(|p| p.1).collect(),
            response: step.iter().map(|p| p.1).collect(),
        };
        match fit_step(&record) {
            Ok(fit) => return Ok((fit, (v_lo, v_hi))),
            Err(e) => {
                last_error = e.to_string();
                match e {
                    PllFitError::NotSettled { .. } if average < 2_500 => {
                        average = average.saturating_mul(4);
                    }
                    PllFitError::TooFast { .. } if average > 1 => {
                        average = (average / 8).max(1);
                    }
                    _ => break,
                }
            }
        }
    }
    Err(refuse(
        "pll step",
        format!("step {v_lo:.3} → {v_hi:.3} V: {last_error}"),
    ))
}

/// The sweep settings for a PLL of bandwidth `omega`: settle `k` time
/// constants, average one.
fn dwell(omega: f64, ts: f64, k: f64) -> (u16, u16) {
    let tau = 1.0 / omega;
    (samples(k * tau, ts), samples(tau, ts))
}

/// The fit's carry-over from one point to the next: the PLL's memory of
/// the previous bias, averaged over the window read.
fn carry_over(omega: f64, ts: f64, settle: u16, average: u16) -> f64 {
    let t0 = f64::from(settle) * ts;
    let ta = f64::from(average) * ts;
    let r = (-omega * t0).exp() * (-(-omega * ta).exp_m1()) / (omega * ta);
    if r.is_finite() {
        r.clamp(0.0, 0.99)
    } else {
        0.0
    }
}

/// Steps 3–4: a local sweep of `span` V either side of `centre`, fitted
/// with this dip only; refuses no dip, two candidates, a fit that did not
/// converge or one at the sweep's edge. Returns the fit.
pub fn locate(
    c: &mut Client,
    p: &BoardParams,
    dip: Dip,
    centre: f32,
    span: f32,
    pll: &PllFit,
    made: &mut Vec<SweepMade>,
) -> Result<SpectrumFit, LockError> {
    let ts = f64::from(p.controller.ts);
    let limits = p.controller.limits;
    let from = (centre - span).max(limits.vb_min);
    let to = (centre + span).min(limits.vb_max);
    if !(centre >= limits.vb_min && centre <= limits.vb_max && to - from > 0.0) {
        return Err(refuse(
            "local sweep",
            format!(
                "the dip expected at {centre:.3} V lies outside the safe range {} … {} V \
                 (limits.vb_min, limits.vb_max)",
                limits.vb_min, limits.vb_max
            ),
        ));
    }
    let (settle, average) = dwell(pll.omega, ts, 5.0);
    let req = SweepRequest {
        from,
        to,
        points: 101,
        settle,
        average,
    };
    let points = sweep(c, "local sweep", req, ts, made)?;
    let opts = FitOptions {
        lag: carry_over(pll.omega, ts, settle, average),
        only: Some(dip),
        noise_sigma: Some(pll.noise_sigma_per_sample_hz / f64::from(average).sqrt()),
        ..FitOptions::default()
    };
    let fit = fit_spectrum(&points, &opts)
        .map_err(|e| refuse("local sweep", format!("{from:.3} … {to:.3} V: {e}")))?;
    if !fit.converged {
        return Err(refuse(
            "local sweep",
            format!(
                "the fit did not converge in {} iterations (χ²/dof {:.1})",
                fit.iterations, fit.chi2_reduced
            ),
        ));
    }
    let (Some(vmin), Some(width)) = (fit.vmin(dip), fit.width(dip)) else {
        return Err(refuse(
            "local sweep",
            format!("no {} dip in {from:.3} … {to:.3} V", dip.name()),
        ));
    };
    if vmin - f64::from(from) < 2.0 * width || f64::from(to) - vmin < 2.0 * width {
        return Err(refuse(
            "local sweep",
            format!(
                "the dip found at {vmin:.4} V lies at the edge of the sweep {from:.3} … {to:.3} V: \
                 sweep around it (--around {vmin:.3})"
            ),
        ));
    }
    if let Some(e) = fit.vmin_stderr(dip) {
        if !(e < 0.25 * width) {
            return Err(refuse(
                "local sweep",
                format!("the dip at {vmin:.4} V is uncertain by ±{e:.4} V (width {width:.4} V)"),
            ));
        }
    }
    // A second candidate: the residual (one point beyond 8 σ, or three
    // smoothed beyond 6 σ, and a tenth of the fitted dip) dips more than
    // three widths away. (A sweep over both dips fits the deeper one whatever
    // the dip asked for; this is what refuses it.)
    let depth = fit.depth(dip).unwrap_or(0.0).abs();
    let model = fit.predicted(&points.iter().map(|p| p.0).collect::<Vec<_>>());
    let residual: Vec<f64> = points.iter().zip(&model).map(|(p, m)| p.1 - m).collect();
    let floor = 0.1 * depth;
    let smoothed = residual.windows(3).map(|w| (w[0] + w[1] + w[2]) / 3.0);
    let candidates = residual
        .iter()
        .map(|r| (*r, 8.0 * fit.sigma))
        .zip(points.iter())
        .chain(
            smoothed
                .map(|r| (r, 6.0 * fit.sigma / 3f64.sqrt()))
                .zip(points.iter().skip(1)),
        );
    for ((r, noise), (v, _)) in candidates {
        let v = *v;
        if r < -floor.max(noise) && (v - vmin).abs() > 3.0 * width {
            return Err(refuse(
                "local sweep",
                format!(
                    "two candidates: besides the dip at {vmin:.4} V the sweep dips by {:.3} Hz at \
                     {v:.4} V; sweep a narrower range around the one to track (--around, --span)",
                    -r
                ),
            ));
        }
    }
    Ok(fit)
}

/// The model to push: the local fit, its other dip taken from the wide
/// fit when that found one.
fn model_of(local: &SpectrumFit, wide: Option<&SpectrumFit>, dip: Dip) -> SpectrumModel {
    let mut spectrum = local.spectrum_params();
    let mut dips = local.dip_positions();
    let other = match dip {
        Dip::Negative => Dip::Positive,
        Dip::Positive => Dip::Negative,
    };
    if let Some(w) = wide.filter(|w| w.model.has(other)) {
        let ws: SpectrumParams = w.spectrum_params();
        match other {
            Dip::Negative => {
                spectrum.d_neg = ws.d_neg;
                spectrum.w_neg = ws.w_neg;
                dips.v_neg = w.values[V_NEG] as f32;
            }
            Dip::Positive => {
                spectrum.d_pos = ws.d_pos;
                spectrum.w_pos = ws.w_pos;
                spectrum.a1 = w.values[A1] as f32;
                spectrum.a2 = w.values[A2] as f32;
                spectrum.a3 = w.values[A3] as f32;
                dips.v_pos = w.values[V_POS] as f32;
            }
        }
    }
    SpectrumModel { spectrum, dips }
}

/// `base` with the background and `dip`'s parameters of `local` (a local
/// fit of that dip): the other dip stays as `base` has it.
fn with_dip_of(base: SpectrumModel, local: &SpectrumModel, dip: Dip) -> SpectrumModel {
    let mut merged = base;
    merged.spectrum = SpectrumParams {
        c1: local.spectrum.c1,
        c2: local.spectrum.c2,
        c3: local.spectrum.c3,
        ..merged.spectrum
    };
    match dip {
        Dip::Negative => {
            merged.spectrum.d_neg = local.spectrum.d_neg;
            merged.spectrum.w_neg = local.spectrum.w_neg;
            merged.dips.v_neg = local.dips.v_neg;
        }
        Dip::Positive => {
            merged.spectrum.d_pos = local.spectrum.d_pos;
            merged.spectrum.w_pos = local.spectrum.w_pos;
            merged.spectrum.a1 = local.spectrum.a1;
            merged.spectrum.a2 = local.spectrum.a2;
            merged.spectrum.a3 = local.spectrum.a3;
            merged.dips.v_pos = local.dips.v_pos;
        }
    }
    merged
}

/// Whether the board's model still describes the spectrum a local sweep
/// measured: its background within 5 σ of a point (or 2 % of the dip's
/// depth) of the local fit's over the sweep. `Err` says by how much not.
fn still_valid(board: &SpectrumModel, local: &SpectrumFit, dip: Dip) -> Result<(), String> {
    let b = Spectrum::new(board.spectrum).map_err(|e| e.to_string())?;
    let l = Spectrum::new(local.spectrum_params()).map_err(|e| e.to_string())?;
    let (lo, hi) = local.vb_range;
    let depth = local.depth(dip).unwrap_or(0.0).abs();
    let allowed = (5.0 * local.sigma).max(0.02 * depth);
    let worst = (0..=20)
        .map(|k| lo + (hi - lo) * f64::from(k) / 20.0)
        .map(|v| f64::from((b.background(v as f32) - l.background(v as f32)).abs()))
        .fold(0.0, f64::max);
    if worst > allowed {
        return Err(format!(
            "the board's model no longer fits: its background differs by {worst:.3} Hz from this \
             sweep's (allowed {allowed:.3} Hz); lock without --reuse-model"
        ));
    }
    Ok(())
}

fn dip_fit(fit: &SpectrumFit, dip: Dip) -> DipFit {
    let (v, w, d) = match dip {
        Dip::Negative => (V_NEG, W_NEG, D_NEG),
        Dip::Positive => (V_POS, W_POS, D_POS),
    };
    DipFit {
        v_min: fit.vmin(dip).unwrap_or(f64::NAN),
        v_min_stderr: fit.vmin_stderr(dip),
        position: fit.values[v],
        position_stderr: fit.stderr[v],
        width: fit.values[w],
        width_stderr: fit.stderr[w],
        depth: fit.values[d],
        chi2_reduced: fit.chi2_reduced,
        converged: fit.converged,
    }
}

/// The board parameters of the tracker on the fitted model (`source`:
/// see [`LockOptions::feedforward_source`]).
fn tracked(
    p: &BoardParams,
    dip: Dip,
    model: SpectrumModel,
    pll: &PllFit,
    tracker: TrackerParams,
    ff_after_lines: u16,
    source: Option<FeedforwardSource>,
) -> Result<(BoardParams, f32), LockError> {
    let tracker = FeedbackParams::Tracker(TrackerParams {
        pll_omega: pll.omega as f32,
        ..tracker
    });
    let mut params = *p;
    // A board switched to the tracker from another law gets the tracker's
    // own source: the other law's (the previous pass for ESC and STC) is
    // not a choice made for the tracker.
    params.controller.feedforward.source = source.unwrap_or(match p.controller.feedback {
        FeedbackParams::Tracker(_) => p.controller.feedforward.source,
        _ => tracker.default_feedforward_source(),
    });
    params.controller.dip = dip;
    params.controller.feedback = tracker;
    params.controller.feedforward.engage_after_passes = ff_after_lines.saturating_mul(2);
    params.model = model;
    let op = params
        .operating_point()
        .map_err(|e| refuse("check", format!("the fitted model is not usable: {e}")))?;
    let l = p.controller.limits;
    if !(op.bias >= l.vb_min && op.bias <= l.vb_max) {
        return Err(refuse(
            "check",
            format!(
                "the operating point {:.4} V lies outside the safe range {} … {} V \
                 (limits.vb_min, limits.vb_max)",
                op.bias, l.vb_min, l.vb_max
            ),
        ));
    }
    Ok((params, op.bias))
}

/// Locks the board on `o.dip` (see the module docs). The loop must not be
/// running. On a refusal the board is re-armed at the bias it held.
pub fn lock(c: &mut Client, o: &LockOptions) -> Result<LockReport, LockError> {
    let started = Instant::now();
    let p = c.get_params()?;
    let status = c.status()?;
    if status.mode.is_running() {
        return Err(refuse(
            "start",
            "the loop is running: stop it first (sqdm ctl stop)",
        ));
    }
    let tracker = tracker_for(o.dip, o.bandwidth, p.controller.ts)?;
    let before = status.vb;
    let result = lock_inner(c, o, &p, tracker, started);
    if matches!(result, Err(LockError::Refused { .. })) && before.is_finite() {
        // Back to where the board was (the step and the sweeps moved it).
        let _ = c.arm(Some(before));
    }
    result
}

/// The tracker a lock pushes on `dip`: the adaptive bandwidth by
/// default; a given one is fixed.
fn tracker_for(dip: Dip, bandwidth: Option<f32>, ts: f32) -> Result<TrackerParams, LockError> {
    match bandwidth {
        None => Ok(TrackerParams::adaptive(dip, ts)),
        Some(bandwidth) if bandwidth.is_finite() && bandwidth > 0.0 => {
            Ok(TrackerParams::for_dip(dip, bandwidth))
        }
        Some(bandwidth) => Err(refuse(
            "start",
            format!("--bandwidth {bandwidth}: must be a positive rate in s⁻¹"),
        )),
    }
}

/// The other dip.
fn other(dip: Dip) -> Dip {
    match dip {
        Dip::Negative => Dip::Positive,
        Dip::Positive => Dip::Negative,
    }
}

/// An interleaved lock's second dip: located by its own local sweep
/// around where `model` has it; its model is `model` with the local fit's
/// background and dip (as a lock of that dip alone would have it).
fn locate_second(
    c: &mut Client,
    o: &LockOptions,
    p: &BoardParams,
    model: SpectrumModel,
    pll: &PllFit,
    sweeps: &mut Vec<SweepMade>,
) -> Result<Option<(SpectrumFit, SpectrumModel)>, LockError> {
    if !o.interleaved {
        return Ok(None);
    }
    let dip = other(o.dip);
    let span = 10.0 * model.spectrum.width(dip);
    let local = locate(c, p, dip, model.dips.get(dip), span, pll, sweeps)?;
    let merged = with_dip_of(model, &model_of(&local, None, dip), dip);
    Ok(Some((local, merged)))
}

fn lock_inner(
    c: &mut Client,
    o: &LockOptions,
    p: &BoardParams,
    tracker: TrackerParams,
    started: Instant,
) -> Result<LockReport, LockError> {
    let ts = f64::from(p.controller.ts);
    let limits = p.controller.limits;
    let guess = expected(p, o.dip, o.around);
    let mut sweeps = Vec::new();
    let (pll, _) = measure_pll(c, p, guess, &mut sweeps)?;

    let s = p.model.spectrum;
    if o.reuse_model {
        // The last fit instead of the wide sweep, if the local sweep
        // confirms it.
        let centre = o.around.unwrap_or(guess.get(o.dip));
        let width = s.width(o.dip);
        let span = o.span.unwrap_or(10.0 * width);
        let local = locate(c, p, o.dip, centre, span, &pll, &mut sweeps)?;
        still_valid(&p.model, &local, o.dip).map_err(|e| refuse("check", e))?;
        let model = with_dip_of(p.model, &model_of(&local, None, o.dip), o.dip);
        let second = locate_second(c, o, p, model, &pll, &mut sweeps)?;
        return engage(c, o, p, local, model, second, pll, tracker, sweeps, started);
    }
    // The wide sweep: both dips and the background, 0.5 V beyond each dip.
    let from = (guess.v_neg - 0.5 - 5.0 * s.w_neg).max(limits.vb_min);
    let to = (guess.v_pos + 0.5 + 5.0 * s.w_pos).min(limits.vb_max);
    let (settle, average) = dwell(pll.omega, ts, 3.0);
    let req = SweepRequest {
        from,
        to,
        points: 128,
        settle,
        average,
    };
    let wide_points = sweep(c, "wide sweep", req, ts, &mut sweeps)?;
    let wide = fit_spectrum(
        &wide_points,
        &FitOptions {
            lag: carry_over(pll.omega, ts, settle, average),
            noise_sigma: Some(pll.noise_sigma_per_sample_hz / f64::from(average).sqrt()),
            ..FitOptions::default()
        },
    )
    .ok()
    .filter(|f| f.converged);
    let centre = o.around.map(f64::from).unwrap_or_else(|| {
        wide.as_ref()
            .and_then(|w| w.vmin(o.dip))
            .unwrap_or(f64::from(guess.get(o.dip)))
    }) as f32;
    let width = wide
        .as_ref()
        .and_then(|w| w.width(o.dip))
        .map(|w| w as f32)
        .unwrap_or(s.width(o.dip));
    let span = o.span.unwrap_or(10.0 * width);
    let local = locate(c, p, o.dip, centre, span, &pll, &mut sweeps)?;
    let model = model_of(&local, wide.as_ref(), o.dip);
    let second = locate_second(c, o, p, model, &pll, &mut sweeps)?;
    engage(c, o, p, local, model, second, pll, tracker, sweeps, started)
}

/// Checks the parameters of `model`, advises, pushes, arms, starts.
#[allow(clippy::too_many_arguments)]
fn engage(
    c: &mut Client,
    o: &LockOptions,
    p: &BoardParams,
    local: SpectrumFit,
    model: SpectrumModel,
    second: Option<(SpectrumFit, SpectrumModel)>,
    pll: PllFit,
    tracker: TrackerParams,
    sweeps: Vec<SweepMade>,
    started: Instant,
) -> Result<LockReport, LockError> {
    let held = |tracker| TrackerParams {
        hold_when_lost: o.hold_when_lost,
        ..tracker
    };
    // Each dip on its own model: its local fit's background and dip, the
    // other dip as the first dip's model has it.
    let (mut params, op) = tracked(
        p,
        o.dip,
        model,
        &pll,
        held(tracker),
        o.ff_after_lines,
        o.feedforward_source,
    )?;
    // One dip, unless this lock is interleaved (whatever the board had).
    params.interleave = None;
    let mut interleaved = None;
    if let Some((fit, model_b)) = &second {
        let dip = other(o.dip);
        let tracker = tracker_for(dip, o.bandwidth, p.controller.ts)?;
        let (b, op_b) = tracked(
            p,
            dip,
            *model_b,
            &pll,
            held(tracker),
            o.ff_after_lines,
            o.feedforward_source,
        )?;
        let settle_s = (10.0 / pll.omega) as f32;
        let l = params.controller.limits;
        let rest_s = 1.2 * (op_b - op).abs() / l.slew_rate + settle_s;
        params.interleave = Some(sqdm_hal::protocol::Interleave {
            controller: b.controller,
            model: b.model,
            settle_s,
        });
        interleaved = Some(InterleavedLock {
            dip,
            fit: dip_fit(fit, dip),
            operating_point: op_b,
            settle_s,
            rest_s,
        });
    }
    let advice = super::advise::advise(
        &params.controller,
        &params.model,
        pll.omega as f32,
        pll.noise_sigma_per_sample_hz as f32,
        o.pass_time
            .map(|t| t / f64::from(params.controller.feedforward.bins.max(1))),
    )
    .ok();

    c.set_params(params)?;
    c.arm(None)?;
    if o.start {
        c.start()?;
    }
    c.set_feedforward(o.ff_after_lines > 0)?;
    Ok(LockReport {
        locked: true,
        dip: o.dip,
        fit: dip_fit(&local, o.dip),
        pll,
        operating_point: op,
        bandwidth: tracker.bandwidth,
        adaptive: tracker.adaptive,
        started: o.start,
        ff_after_lines: o.ff_after_lines,
        feedforward_source: crate::params::feedforward_source_name(
            params.controller.feedforward.source,
        ),
        sweeps,
        advice,
        seconds: started.elapsed().as_secs_f64(),
        interleaved,
        params,
    })
}

/// Where a relock sweeps, in dip widths from the last good bias: windows
/// of ±10 widths, nearest first, each overlapping the next by half, so a
/// dip up to 35 widths off is at most 5 widths from some window's centre
/// (at a window's edge the local fit misses it; up to 40 widths off it
/// is still inside the last window).
pub const RELOCK_WINDOWS: [f32; 7] = [0.0, 10.0, -10.0, 20.0, -20.0, 30.0, -30.0];

/// What a [`relock`] did.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct RelockReport {
    /// The dip relocked (an interleaved board's: the one that ran).
    pub dip: Dip,
    /// The bias the search started from (the last good one), V.
    pub around: f32,
    /// The new fit of the dip.
    pub fit: DipFit,
    /// The bias the loop resumed at, V.
    pub resumed_at: f32,
    /// The sweeps made.
    pub sweeps: Vec<SweepMade>,
    /// Wall time, s.
    pub seconds: f64,
}

/// Relocks a loop that lost its dip, without re-arming: a local sweep
/// around `around` (the last good bias: the dip's minimum there), wider
/// if the dip is not in it, the new model pushed with the PLL measured at
/// the lock, and `Resume` at the new operating point. The feedforward, the
/// recorded lines and the scan position are kept. On an interleaved board
/// the dip that runs (`BoardStatus::dip`, the one lost) is relocked, on
/// its own model, and the other dip's controller and model are kept.
pub fn relock(
    c: &mut Client,
    original: &BoardParams,
    pll: &PllFit,
    around: f32,
) -> Result<(RelockReport, BoardParams), LockError> {
    let started = Instant::now();
    // An interleaved board lost the dip that runs: relock that one, as a
    // board of its own (its controller and model), and give the other
    // back as it was.
    let lost = c.status()?.dip;
    let (single, second_lost) = match original.interleave {
        Some(i) if i.controller.dip == lost => (
            BoardParams {
                controller: i.controller,
                model: i.model,
                interleave: None,
            },
            true,
        ),
        _ => (
            BoardParams {
                interleave: None,
                ..*original
            },
            false,
        ),
    };
    let params = &single;
    let dip = params.controller.dip;
    c.stop()?;
    let width = params.model.spectrum.width(dip);
    let mut sweeps = Vec::new();
    let mut last = None;
    let mut fit = None;
    // Sweeps of ±10 widths: around the last good bias, then on either
    // side of it (`RELOCK_WINDOWS`), nearest first. One sweep of ±30
    // widths, as before, spans volts of background
    // for the wide V⁺ dip, which the local model does not follow: V⁺ 10.7
    // widths away failed to converge there (χ²/dof 3–5) on 4 runs in 6
    // and was 8 mV off on the others.
    for offset in RELOCK_WINDOWS {
        let centre = around + offset * width;
        match locate(c, params, dip, centre, 10.0 * width, pll, &mut sweeps) {
            Ok(f) => {
                fit = Some((f, offset != 0.0));
                break;
            }
            Err(e @ LockError::Link(_)) => return Err(e),
            Err(e) => last = Some(e),
        }
    }
    let Some((mut fit, off_centre)) = fit else {
        return Err(last.unwrap_or_else(|| refuse("relock", "no dip found")));
    };
    // Found in a window beside the last good bias: fitted again over the
    // window centred on it, so the dip is not at the fit's edge.
    if off_centre {
        if let Some(found) = fit.vmin(dip).filter(|v| v.is_finite()) {
            match locate(c, params, dip, found as f32, 10.0 * width, pll, &mut sweeps) {
                Ok(f) => fit = f,
                Err(e @ LockError::Link(_)) => return Err(e),
                // The first fit stands.
                Err(_) => {}
            }
        }
    }
    let model = model_of(&fit, None, dip);
    let ff_lines = params.controller.feedforward.engage_after_passes / 2;
    // The tracker as it ran, its hold included (another law: the default
    // tracker, which does not hold).
    let tracker = match params.controller.feedback {
        FeedbackParams::Tracker(t) => t,
        _ => TrackerParams {
            hold_when_lost: false,
            ..TrackerParams::adaptive(dip, params.controller.ts)
        },
    };
    // Keep the model's other dip: only the tracked one moved.
    let merged = with_dip_of(params.model, &model, dip);
    let (relocked, op) = tracked(
        params, dip, merged, pll, tracker, ff_lines,
        // A relock keeps the source the lock gave (the board runs the
        // tracker).
        None,
    )?;
    let new_params = match (original.interleave, second_lost) {
        (Some(i), true) => BoardParams {
            interleave: Some(Interleave {
                controller: relocked.controller,
                model: relocked.model,
                ..i
            }),
            ..*original
        },
        (interleave, _) => BoardParams {
            interleave,
            ..relocked
        },
    };
    c.set_params(new_params)?;
    c.resume(Some(op))?;
    Ok((
        RelockReport {
            dip,
            around,
            fit: dip_fit(&fit, dip),
            resumed_at: op,
            sweeps,
            seconds: started.elapsed().as_secs_f64(),
        },
        new_params,
    ))
}
