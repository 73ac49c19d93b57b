//! Host tests of the sample loop with mock converters: every converter
//! error, a NaN Δf, overruns and parameter swaps leave Vb inside the clamp
//! and produce the documented state; and end to end on the emulated
//! microscope, the loop tracks the negative dip with STC and ESC to within
//! 0.1 mV of independent expectations.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::cell::{Cell, RefCell};
use std::collections::VecDeque;
use std::rc::Rc;

use embedded_hal::spi::{ErrorKind, ErrorType, Operation, SpiDevice};
use proptest::prelude::*;
use sqdm_core::Direction;
use sqdm_core::{
    ControllerParams, Dip, EscParams, Faults, FeedbackParams, FeedforwardParams, Fx, LimitParams,
    PlantParams, Real, Spectrum, SpectrumParams, Status, Stc, StcParams, StcReference, TwoDof,
};
use sqdm_hal::drivers::ad5791::{Ad5791, Ad5791Bias, Ad5791Config};
use sqdm_hal::drivers::ads8688::{
    Ads8688, Ads8688Config, Ads8688Inputs, Channel, InputChannels, InputRange,
};
use sqdm_hal::emulation::{
    ConstantMap, Converters, Injection, PlantFrontEnd, ScanGenerator, ScanParams,
};
use sqdm_hal::frontend::{
    AxisCalibration, BiasError, BiasOutput, BiasRange, CodeScale, DeltaFCalibration, DeltaFInput,
    FrontEnd, LineDetector, Position, PositionCalibration, PositionInput, RangeEnd, ReadError,
    Signal,
};
use sqdm_hal::sample_loop::{
    ConfigError, ConverterFault, Events, HoldReason, LoopConfig, Mode, NoDeadline, OverrunPolicy,
    SampleLoop, TickReport,
};

const N: usize = 64;
const TS: f32 = 5e-3;

fn dac_scale() -> CodeScale<20> {
    CodeScale::from_end_codes(-10.0, 10.0).unwrap()
}

fn window() -> BiasRange {
    BiasRange::new(-5.0, 5.0, &dac_scale()).unwrap()
}

fn limits(vb_min: f32, vb_max: f32) -> LimitParams {
    LimitParams {
        vb_min,
        vb_max,
        ..LimitParams::default()
    }
}

fn params(feedback: FeedbackParams, limits: LimitParams) -> ControllerParams {
    ControllerParams {
        ts: TS,
        dip: Dip::Negative,
        feedback,
        // The paper's mean filter over 7 bins: without smoothing the
        // feedforward replays a start transient pass after pass.
        feedforward: FeedforwardParams::per_pixel(100.0, 20, 7),
        limits,
    }
}

fn stc(gain: f32) -> FeedbackParams {
    FeedbackParams::Stc(StcParams {
        reference: StcReference::DipWidths(1.0),
        gain,
    })
}

fn esc() -> FeedbackParams {
    FeedbackParams::Esc(EscParams::paper(Dip::Negative))
}

fn build<T: Real>(p: &ControllerParams) -> TwoDof<T> {
    TwoDof::new(p, &Spectrum::paper(), SpectrumParams::paper_positions(), N).unwrap()
}

fn config() -> LoopConfig {
    LoopConfig::new(window(), LineDetector::new(0.5).unwrap())
}

fn running(p: &ControllerParams, vb0: f32) -> SampleLoop<f32, N> {
    let mut l = SampleLoop::new(build(p), vb0, config()).unwrap();
    assert_eq!(l.resume(), Mode::Idle);
    l
}

// ---- a hand mock of the front end -------------------------------------

#[derive(Clone, Copy, Debug, PartialEq)]
struct Bus;

/// Δf from a static function of the DAC output (no PLL), x from a
/// function of the tick, one-shot scripted failures, and a log of every
/// accepted write.
struct Mock {
    delta_f: Box<dyn FnMut(f32) -> f32>,
    x: Box<dyn FnMut(u64) -> f32>,
    tick: u64,
    dac: f32,
    writes: Vec<(u64, f32)>,
    window: BiasRange,
    next_delta_f: Option<Result<f32, ReadError<Bus>>>,
    next_position: Option<Result<Position, ReadError<Bus>>>,
    next_write: Option<BiasError<Bus>>,
}

impl Mock {
    fn new(dac: f32, delta_f: impl FnMut(f32) -> f32 + 'static) -> Self {
        Self {
            delta_f: Box::new(delta_f),
            x: Box::new(|_| 50.0),
            tick: 0,
            dac,
            writes: Vec::new(),
            window: window(),
            next_delta_f: None,
            next_position: None,
            next_write: None,
        }
    }

    /// The negative dip of the paper's spectrum, seen without PLL lag.
    fn spectrum(dac: f32) -> Self {
        let s = Spectrum::paper();
        let dips = SpectrumParams::paper_positions();
        Self::new(dac, move |v| s.delta_f(v, dips))
    }

    fn writes_since(&self, tick: u64) -> Vec<f32> {
        self.writes
            .iter()
            .filter(|(t, _)| *t >= tick)
            .map(|&(_, v)| v)
            .collect()
    }
}

impl DeltaFInput for Mock {
    type Error = Bus;
    fn read_delta_f(&mut self) -> Result<f32, ReadError<Bus>> {
        self.tick += 1;
        self.next_delta_f
            .take()
            .unwrap_or_else(|| Ok((self.delta_f)(self.dac)))
    }
}

impl PositionInput for Mock {
    type Error = Bus;
    fn read_position(&mut self) -> Result<Position, ReadError<Bus>> {
        let x = (self.x)(self.tick - 1);
        self.next_position.take().unwrap_or(Ok(Position {
            x_angstrom: x,
            y_angstrom: 0.0,
        }))
    }
}

impl BiasOutput for Mock {
    type Error = Bus;
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<Bus>> {
        if let Some(e) = self.next_write.take() {
            return Err(e);
        }
        let v = self.window.check(volts)?;
        self.dac = v;
        self.writes.push((self.tick - 1, v));
        Ok(v)
    }
    fn bias_range(&self) -> BiasRange {
        self.window
    }
}

fn run(l: &mut SampleLoop<f32, N>, fe: &mut Mock, ticks: usize) -> TickReport {
    let mut last = None;
    for _ in 0..ticks {
        last = Some(l.tick(fe, &mut NoDeadline));
    }
    last.unwrap()
}

fn assert_in_clamp(v: f32, p: &ControllerParams) {
    assert!(
        v >= p.limits.vb_min && v <= p.limits.vb_max,
        "{v} outside [{}, {}]",
        p.limits.vb_min,
        p.limits.vb_max
    );
}

// ---- converter errors --------------------------------------------------

#[derive(Clone, Copy, Debug)]
enum Failure {
    DeltaFBus,
    DeltaFClipped,
    PositionBus,
    PositionClipped,
    BiasBus,
    BiasRefused,
}

fn arm(fe: &mut Mock, f: Failure) {
    let clipped = |signal| ReadError::Saturated {
        signal,
        end: RangeEnd::High,
        clipped: 10.0,
    };
    match f {
        Failure::DeltaFBus => fe.next_delta_f = Some(Err(ReadError::Converter(Bus))),
        Failure::DeltaFClipped => fe.next_delta_f = Some(Err(clipped(Signal::DeltaF))),
        Failure::PositionBus => fe.next_position = Some(Err(ReadError::Converter(Bus))),
        Failure::PositionClipped => fe.next_position = Some(Err(clipped(Signal::X))),
        Failure::BiasBus => fe.next_write = Some(BiasError::Converter(Bus)),
        Failure::BiasRefused => fe.next_write = Some(BiasError::NotANumber),
    }
}

#[test]
fn every_converter_error_holds_vb_inside_the_clamp_until_resumed() {
    use ConverterFault::*;
    let cases = [
        (Failure::DeltaFBus, DeltaFRead),
        (Failure::DeltaFClipped, DeltaFSaturated),
        (Failure::PositionBus, PositionRead),
        (Failure::PositionClipped, PositionSaturated),
        (Failure::BiasBus, BiasWrite),
        (Failure::BiasRefused, BiasRefused),
    ];
    for (failure, kind) in cases {
        // ESC near the dip: Vb_mod carries the 1 mV dither, Vb does not.
        let p = params(esc(), limits(-1.4, -1.2));
        let mut l = running(&p, -1.295);
        let mut fe = Mock::spectrum(-1.295);
        let before = run(&mut l, &mut fe, 300);
        assert_eq!(before.mode, Mode::Running);
        let last_accepted = fe.dac;

        arm(&mut fe, failure);
        let t = fe.tick;
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert_eq!(
            r.mode,
            Mode::SafeHold(HoldReason::Converter(kind)),
            "{failure:?}"
        );
        assert!(r.events.has(Events::ENTERED_HOLD));
        assert!(r.status.has(Status::HOLDING));
        assert_eq!(
            r.events.has(Events::STEPPED),
            matches!(kind, BiasWrite | BiasRefused)
        );
        let c = *l.counters();
        let count = match kind {
            DeltaFRead => c.delta_f_errors,
            DeltaFSaturated => c.delta_f_saturations,
            PositionRead => c.position_errors,
            PositionSaturated => c.position_saturations,
            BiasWrite => c.bias_errors,
            BiasRefused => c.bias_refusals,
        };
        assert_eq!((count, c.holds), (1, 1), "{failure:?}: {c:?}");
        let held = l.vb();
        assert_in_clamp(held, &p);
        let entry = fe.writes_since(t);
        if kind == BiasWrite {
            // Not retried: the DAC keeps the last value it accepted.
            assert!(entry.is_empty(), "{failure:?}: {entry:?}");
            assert_eq!(fe.dac, last_accepted);
            assert_eq!(r.vb_mod, last_accepted);
        } else {
            // One write: the held Vb, without dither.
            assert_eq!(entry, [held], "{failure:?}");
            assert!((last_accepted - held).abs() > 1e-5, "dither removed");
            assert_eq!(r.vb_mod, held);
        }
        assert_in_clamp(fe.dac, &p);

        // Frozen: good samples change nothing and nothing is written.
        let t = fe.tick;
        let steps = l.counters().steps;
        let r = run(&mut l, &mut fe, 100);
        assert_eq!(r.mode, Mode::SafeHold(HoldReason::Converter(kind)));
        assert!(fe.writes_since(t).is_empty());
        assert_eq!((l.vb(), l.counters().steps), (held, steps));

        // Explicit resume: continues from the held bias.
        assert_eq!(l.resume(), Mode::SafeHold(HoldReason::Converter(kind)));
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert_eq!(r.mode, Mode::Running);
        let a_d = 1e-3;
        let max_step = p.limits.slew_rate * TS;
        assert!((r.vb - held).abs() <= max_step);
        assert!((r.vb_mod - held).abs() <= max_step + a_d * 1.001);
    }
}

#[test]
fn nan_delta_f_latches_a_fault_and_holds_at_the_clamp() {
    // STC pushed against vb_max (Δf far below the reference).
    let p = params(stc(0.04), limits(-1.4, -1.29));
    let mut l = running(&p, -1.295);
    let mut fe = Mock::new(-1.295, |_| -6.0);
    let r = run(&mut l, &mut fe, 200);
    assert!(r.status.has(Status::CLAMPED), "{r:?}");
    assert_eq!(r.vb, -1.29);
    let clamped = l.counters().clamped;
    assert!(clamped > 0);

    fe.next_delta_f = Some(Ok(f32::NAN));
    let t = fe.tick;
    let r = l.tick(&mut fe, &mut NoDeadline);
    let fault = Faults(Faults::DELTA_F_NOT_FINITE);
    assert_eq!(r.mode, Mode::SafeHold(HoldReason::Fault(fault)));
    assert!(r.faults.has(Faults::DELTA_F_NOT_FINITE));
    assert!(r.delta_f.is_nan());
    assert_eq!(l.counters().faults, 1);
    assert_eq!(fe.writes_since(t), [-1.29]);
    assert_in_clamp(fe.dac, &p);

    let t = fe.tick;
    let r = run(&mut l, &mut fe, 50);
    assert_eq!(r.mode, Mode::SafeHold(HoldReason::Fault(fault)));
    assert!(r.faults.has(Faults::DELTA_F_NOT_FINITE), "latched");
    assert!(fe.writes_since(t).is_empty());

    l.resume();
    let r = l.tick(&mut fe, &mut NoDeadline);
    assert_eq!(r.mode, Mode::Running);
    assert!(r.faults.is_clear());
    assert_eq!(r.vb, -1.29);
}

#[test]
fn implausible_inputs_fault_with_their_own_flag() {
    let cases: [(Option<f32>, Option<f32>, u8); 4] = [
        (Some(f32::INFINITY), None, Faults::DELTA_F_NOT_FINITE),
        (Some(1e3), None, Faults::DELTA_F_OUT_OF_RANGE),
        (None, Some(f32::NAN), Faults::POSITION_NOT_FINITE),
        (None, Some(f32::NEG_INFINITY), Faults::POSITION_NOT_FINITE),
    ];
    for (df, x, bit) in cases {
        let p = params(stc(0.04), limits(-1.4, -1.2));
        let mut l = running(&p, -1.28);
        let mut fe = Mock::spectrum(-1.28);
        run(&mut l, &mut fe, 20);
        let held_before = l.vb();
        if let Some(df) = df {
            fe.next_delta_f = Some(Ok(df));
        }
        if let Some(x) = x {
            fe.next_position = Some(Ok(Position {
                x_angstrom: x,
                y_angstrom: 0.0,
            }));
        }
        let t = fe.tick;
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert_eq!(
            r.mode,
            Mode::SafeHold(HoldReason::Fault(Faults(bit))),
            "{df:?} {x:?}"
        );
        assert_eq!(fe.writes_since(t), [held_before]);
        assert_eq!(l.counters().faults, 1);
    }
}

// ---- overruns -----------------------------------------------------------

/// A deadline that answers from a script (then "in time").
fn script(pattern: &[bool]) -> impl FnMut() -> bool {
    let mut q: VecDeque<bool> = pattern.iter().copied().collect();
    move || q.pop_front().unwrap_or(false)
}

#[test]
fn overruns_are_counted_and_hold_after_the_configured_streak() {
    let p = params(esc(), limits(-1.4, -1.2));
    let cfg = LoopConfig {
        overruns: OverrunPolicy::HoldAfter(3),
        ..config()
    };
    let mut l = SampleLoop::<f32, N>::new(build(&p), -1.3, cfg).unwrap();
    l.resume();
    let mut fe = Mock::spectrum(-1.3);
    run(&mut l, &mut fe, 50);
    let mut late = script(&[true, false, true, true, false, true, true, true]);
    let mut modes = Vec::new();
    for _ in 0..8 {
        let r = l.tick(&mut fe, &mut late);
        modes.push(r.mode);
        // Every tick still wrote its own sample.
        assert!(r.events.has(Events::WROTE) && r.events.has(Events::STEPPED));
    }
    assert!(modes[..7].iter().all(|m| *m == Mode::Running), "{modes:?}");
    assert_eq!(modes[7], Mode::SafeHold(HoldReason::Overrun));
    assert_eq!(l.counters().overruns, 6);
    assert_eq!(l.counters().holds, 1);

    // The held bias is written at the next tick, then nothing.
    let held = l.vb();
    let t = fe.tick;
    let r = l.tick(&mut fe, &mut NoDeadline);
    assert!(!r.events.has(Events::STEPPED));
    assert_eq!(fe.writes_since(t), [held]);
    assert_in_clamp(held, &p);
    let t = fe.tick;
    let mut always_late = || true;
    for _ in 0..10 {
        let r = l.tick(&mut fe, &mut always_late);
        assert!(r.events.has(Events::OVERRUN));
        assert_eq!(r.mode, Mode::SafeHold(HoldReason::Overrun));
    }
    assert_eq!(l.counters().overruns, 16, "counted in hold too");
    assert!(fe.writes_since(t).is_empty());
    l.resume();
    assert_eq!(l.tick(&mut fe, &mut NoDeadline).mode, Mode::Running);
}

#[test]
fn count_only_policy_keeps_running() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let cfg = LoopConfig {
        overruns: OverrunPolicy::CountOnly,
        ..config()
    };
    let mut l = SampleLoop::<f32, N>::new(build(&p), -1.28, cfg).unwrap();
    l.resume();
    let mut fe = Mock::spectrum(-1.28);
    let mut late = || true;
    for _ in 0..100 {
        let r = l.tick(&mut fe, &mut late);
        assert_eq!(r.mode, Mode::Running);
        assert!(r.events.has(Events::OVERRUN));
    }
    assert_eq!(l.counters().overruns, 100);
    assert_eq!(fe.writes.len(), 100);
}

#[test]
fn commanded_hold_and_idle_write_nothing_but_the_entry() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = SampleLoop::<f32, N>::new(build(&p), -1.28, config()).unwrap();
    let mut fe = Mock::spectrum(-1.28);
    let r = run(&mut l, &mut fe, 20);
    assert_eq!(r.mode, Mode::Idle);
    assert!(fe.writes.is_empty(), "idle writes nothing");
    assert!(r.vb_mod.is_nan());
    assert_eq!(l.hold(), Mode::Idle, "hold does nothing when idle");
    l.resume();
    run(&mut l, &mut fe, 20);
    assert_eq!(l.hold(), Mode::SafeHold(HoldReason::Commanded));
    let held = l.vb();
    let t = fe.tick;
    run(&mut l, &mut fe, 10);
    assert_eq!(fe.writes_since(t), [held]);
}

// ---- parameter swaps ------------------------------------------------------

#[test]
fn swapping_gains_mid_run_is_bumpless_and_takes_effect_at_the_next_step() {
    // Constant Δf: every STC increment is K·Ts·e with the same e.
    let p1 = params(stc(0.02), limits(-1.4, -1.0));
    let mut l = running(&p1, -1.3);
    let mut fe = Mock::new(-1.3, |_| -5.0);
    let a = run(&mut l, &mut fe, 10).vb;
    let b = run(&mut l, &mut fe, 1).vb;
    let step1 = b - a;
    assert!(step1 > 0.0);

    let p2 = params(stc(0.04), limits(-1.4, -1.0));
    let report = l.swap(build(&p2)).unwrap();
    assert!(!report.feedforward_cleared && !report.feedback_restarted);
    assert_eq!(l.vb(), b, "the swap itself moves nothing");
    let c = l.tick(&mut fe, &mut NoDeadline).vb;
    let step2 = c - b;
    // (f32 rounding of a −1.3 V output: ~1e-7 V on ~1e-4 V steps)
    assert!((step2 / step1 - 2.0).abs() < 1e-2, "{step1} then {step2}");
    assert_eq!(l.counters().swaps, 1);
    assert_eq!(l.controller().params(), &p2);
}

#[test]
fn esc_swap_keeps_the_dither_phase() {
    let p = params(esc(), limits(-1.4, -1.2));
    let mut a = running(&p, -1.296);
    let mut b = running(&p, -1.296);
    let mut fa = Mock::spectrum(-1.296);
    let mut fb = Mock::spectrum(-1.296);
    run(&mut a, &mut fa, 500);
    run(&mut b, &mut fb, 500);
    let mut faster = EscParams::paper(Dip::Negative);
    faster.gain *= 2.0;
    let report = b
        .swap(build(&params(
            FeedbackParams::Esc(faster),
            limits(-1.4, -1.2),
        )))
        .unwrap();
    assert!(!report.feedback_restarted);
    let prev = a.vb();
    assert_eq!(b.vb(), prev);
    let (ra, rb) = (
        a.tick(&mut fa, &mut NoDeadline),
        b.tick(&mut fb, &mut NoDeadline),
    );
    // The same gradient estimate, twice the gain: twice the step, no jump.
    let (step_a, step_b) = (f64::from(ra.vb - prev), f64::from(rb.vb - prev));
    assert!(step_a.abs() > 1e-6);
    assert!((step_b / step_a - 2.0).abs() < 0.05, "{step_a} vs {step_b}");
    for _ in 0..20 {
        let ra = a.tick(&mut fa, &mut NoDeadline);
        let rb = b.tick(&mut fb, &mut NoDeadline);
        // The same dither, sample for sample.
        let (da, db) = (ra.vb_mod - ra.vb, rb.vb_mod - rb.vb);
        assert!((da - db).abs() < 1e-6, "dither {da} vs {db}");
    }
}

#[test]
fn switching_stc_to_esc_restarts_the_esc_without_a_jump() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = running(&p, -1.28);
    let mut fe = Mock::spectrum(-1.28);
    let before = run(&mut l, &mut fe, 100);
    let report = l.swap(build(&params(esc(), limits(-1.4, -1.2)))).unwrap();
    assert!(report.feedback_restarted && !report.feedforward_cleared);
    let after = l.tick(&mut fe, &mut NoDeadline);
    assert!(
        (after.vb - before.vb).abs() < 1e-6,
        "{} -> {}",
        before.vb,
        after.vb
    );
    assert!((after.vb_mod - after.vb).abs() <= 1e-3 * 1.001);
}

#[test]
fn changing_the_bin_layout_clears_the_feedforward_bumplessly() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = running(&p, -1.28);
    let mut fe = Mock::spectrum(-1.28);
    // A triangle scan over 0..100 Å, 100 samples per pass.
    fe.x = Box::new(|t| {
        let k = (t % 200) as f32;
        if k < 100.0 {
            k
        } else {
            200.0 - k
        }
    });
    l.set_feedforward(true);
    let r = run(&mut l, &mut fe, 450);
    assert!(l.state().feedforward().has_data());
    assert!(r.status.has(Status::FEEDFORWARD));
    let one_step = 0.04 * TS * 2.0; // |e| < 2 Hz here
    let before = r.vb;

    // A window-only change keeps the data.
    let mut smoother = p;
    smoother.feedforward.window = 5;
    let report = l.swap(build(&smoother)).unwrap();
    assert!(!report.feedforward_cleared);
    assert!(l.state().feedforward().has_data());

    let mut finer = smoother;
    finer.feedforward.bins = 40;
    let report = l.swap(build(&finer)).unwrap();
    assert!(report.feedforward_cleared);
    assert!(!l.state().feedforward().has_data());
    assert!(l.state().feedforward_enabled());
    let current = l.detector().direction().unwrap();
    assert_eq!(
        l.state().feedforward().recording(),
        Some(current),
        "recording restarts in the current pass"
    );
    let after = l.tick(&mut fe, &mut NoDeadline);
    assert!(
        (after.vb - before).abs() < one_step,
        "{before} -> {}",
        after.vb
    );

    // A source change clears it too, the predictor's state with it: what
    // it learned from the passes of one source is no state of another, and
    // switching back starts afresh.
    run(&mut l, &mut fe, 450);
    assert!(l.state().feedforward().has_data());
    for source in [
        sqdm_core::FeedforwardSource::Predicted,
        sqdm_core::FeedforwardSource::PreviousPass,
        sqdm_core::FeedforwardSource::Predicted,
    ] {
        let mut switched = finer;
        switched.feedforward.source = source;
        let report = l.swap(build(&switched)).unwrap();
        assert!(report.feedforward_cleared, "{source:?}");
        assert!(!l.state().feedforward().has_data());
        assert_eq!(l.state().feedforward().completed(), 0);
        run(&mut l, &mut fe, 450);
        assert!(l.state().feedforward().completed() >= 4, "{source:?}");
    }
}

#[test]
fn swaps_that_would_jump_or_break_the_loop_are_refused() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = running(&p, -1.28);
    let mut fe = Mock::spectrum(-1.28);
    run(&mut l, &mut fe, 10);
    let vb = l.vb();

    let mut other_ts = p;
    other_ts.ts = 1e-3;
    assert!(matches!(
        l.swap(build(&other_ts)),
        Err(ConfigError::SamplePeriodChanged { .. })
    ));
    assert!(matches!(
        l.swap(build(&params(stc(0.04), limits(-1.25, -1.0)))),
        Err(ConfigError::BiasOutsideClamp { .. })
    ));
    assert!(matches!(
        l.swap(build(&params(stc(0.04), limits(-6.0, -1.0)))),
        Err(ConfigError::ClampOutsideWindow { .. })
    ));
    let mut wide = p;
    wide.feedforward.bins = 200;
    let too_big = TwoDof::new(
        &wide,
        &Spectrum::paper(),
        SpectrumParams::paper_positions(),
        256,
    )
    .unwrap();
    assert_eq!(
        l.swap(too_big),
        Err(ConfigError::CapacityTooSmall {
            bins: 200,
            capacity: N
        })
    );
    // Nothing changed.
    assert_eq!(l.controller().params(), &p);
    assert_eq!((l.vb(), l.counters().swaps), (vb, 0));
    assert_eq!(l.mode(), Mode::Running);
}

#[test]
fn swap_in_hold_keeps_holding() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = running(&p, -1.28);
    let mut fe = Mock::spectrum(-1.28);
    run(&mut l, &mut fe, 10);
    fe.next_delta_f = Some(Err(ReadError::Converter(Bus)));
    run(&mut l, &mut fe, 1);
    let t = fe.tick;
    l.swap(build(&params(stc(0.02), limits(-1.4, -1.2))))
        .unwrap();
    let r = run(&mut l, &mut fe, 10);
    assert_eq!(
        r.mode,
        Mode::SafeHold(HoldReason::Converter(ConverterFault::DeltaFRead))
    );
    assert!(fe.writes_since(t).is_empty());
}

#[test]
fn construction_checks_capacity_window_and_initial_bias() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    assert!(matches!(
        SampleLoop::<f32, N>::new(build(&p), -1.1, config()),
        Err(ConfigError::BiasOutsideClamp { .. })
    ));
    assert!(matches!(
        SampleLoop::<f32, N>::new(build(&p), f32::NAN, config()),
        Err(ConfigError::BiasOutsideClamp { .. })
    ));
    let narrow = LoopConfig::new(
        BiasRange::new(-1.3, 0.0, &dac_scale()).unwrap(),
        LineDetector::new(0.5).unwrap(),
    );
    assert!(matches!(
        SampleLoop::<f32, N>::new(build(&p), -1.28, narrow),
        Err(ConfigError::ClampOutsideWindow { .. })
    ));
    assert!(matches!(
        SampleLoop::<f32, 8>::new(build(&p), -1.28, config()),
        Err(ConfigError::CapacityTooSmall {
            bins: 20,
            capacity: 8
        })
    ));
}

// ---- pass detection -----------------------------------------------------

#[test]
fn turns_start_passes_in_the_right_direction() {
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = running(&p, -1.28);
    let mut fe = Mock::spectrum(-1.28);
    fe.x = Box::new(|t| {
        let k = (t % 200) as f32;
        if k < 100.0 {
            k
        } else {
            200.0 - k
        }
    });
    let mut starts = Vec::new();
    for _ in 0..1000 {
        let r = l.tick(&mut fe, &mut NoDeadline);
        if r.events.has(Events::PASS_START) {
            let d = l.detector().direction().unwrap();
            let core = l.state().feedforward().recording().unwrap();
            assert_eq!(core, d);
            starts.push((r.t, d));
        }
    }
    // Detected once x moved more than the 0.5 Å hysteresis past a turn.
    let expected: Vec<(u64, Direction)> = (0..10)
        .map(|i| {
            let d = if i % 2 == 0 {
                Direction::Forward
            } else {
                Direction::Backward
            };
            (if i == 0 { 1 } else { 100 * i + 1 }, d)
        })
        .collect();
    assert_eq!(starts, expected);
    assert_eq!(l.counters().passes, 10);
}

// ---- end to end on the emulated microscope -------------------------------

fn emulated(noise: f32, vb0: f32, quantised: bool) -> PlantFrontEnd<ConstantMap> {
    // 8 lines of 16 pixels over 100 Å, 2 s per pass: 32 s, 6400 samples.
    emulated_at(2.0, noise, vb0, quantised)
}

/// [`emulated`] with `pass_s` seconds per pass.
fn emulated_at(pass_s: f32, noise: f32, vb0: f32, quantised: bool) -> PlantFrontEnd<ConstantMap> {
    let scan = ScanGenerator::new(ScanParams::new(100.0, 16, 8, pass_s), TS).unwrap();
    let plant = PlantParams {
        noise_sigma: noise,
        ..PlantParams::paper()
    };
    let map = ConstantMap(SpectrumParams::paper_positions());
    let fe = PlantFrontEnd::new(&plant, 7, vb0, scan, map, window()).unwrap();
    if !quantised {
        return fe;
    }
    let axis = AxisCalibration::new(10.0, 0.0).unwrap();
    let conv = Converters::ads8688_ad5791(
        DeltaFCalibration::new(1.0, 0.0).unwrap(),
        PositionCalibration::new(axis, axis),
    )
    .unwrap();
    fe.with_converters(conv).unwrap()
}

/// Runs a whole frame; returns Vb over the last line (its two passes).
fn scan_frame<T: Real>(
    p: &ControllerParams,
    vb0: f32,
    noise: f32,
    quantised: bool,
    feedforward: bool,
) -> Vec<f64> {
    let mut fe = emulated(noise, vb0, quantised);
    let mut l = SampleLoop::<T, N>::new(build::<T>(p), vb0, config()).unwrap();
    l.set_feedforward(feedforward);
    l.resume();
    let frame = fe.scan().samples_per_frame() as usize;
    let last_line = 2 * fe.scan().samples_per_pass() as usize;
    let mut vb = Vec::with_capacity(frame);
    for _ in 0..frame {
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert_eq!(r.mode, Mode::Running, "{r:?}");
        vb.push(f64::from(r.vb));
    }
    assert!(fe.scan().point().pass == fe.scan().passes() - 1);
    // Every turn was seen: 16 passes, the last backward one included.
    assert_eq!(l.counters().passes, 16);
    vb.split_off(frame - last_line)
}

fn worst(vb: &[f64], target: f64) -> f64 {
    vb.iter().fold(0.0f64, |a, v| a.max((v - target).abs()))
}

fn mean_error(vb: &[f64], target: f64) -> f64 {
    vb.iter().map(|v| v - target).sum::<f64>() / vb.len() as f64
}

#[test]
fn esc_tracks_the_dip_minimum_over_a_scan() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    // Independent expectation: Newton on Δf′ of the model.
    let vmin = spectrum.dip_minimum(Dip::Negative, dips).unwrap();
    let p = params(esc(), limits(-1.4, -1.2));
    let vb0 = (vmin + 2e-3) as f32;
    for quantised in [false, true] {
        let vb = scan_frame::<f32>(&p, vb0, 0.0, quantised, false);
        let w = worst(&vb, vmin);
        assert!(w < 0.1e-3, "quantised {quantised}: worst error {w}");
    }
    // With the paper's 0.03 Hz noise the paper-tuned ESC wanders by
    // ~1–2 mV (its gradient noise is integrated at a 0.23 s⁻¹ loop rate),
    // but keeps the dip (22 mV wide).
    let noisy = scan_frame::<f32>(&p, vb0, 0.03, true, false);
    let w = worst(&noisy, vmin);
    assert!(w < 5e-3, "noisy: worst error {w}");
}

#[test]
fn stc_tracks_its_operating_point_over_a_scan() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    // Independent expectations: the minimum plus one dip width, and the
    // operating point the STC itself reports.
    let v_ref = spectrum.dip_minimum(Dip::Negative, dips).unwrap() + 0.022;
    let sp = StcParams::paper(Dip::Negative);
    let op = Stc::<f32>::new(&sp, &spectrum, Dip::Negative, dips, TS)
        .unwrap()
        .operating_point() as f64;
    assert!((op - v_ref).abs() < 1e-6);
    let p = params(FeedbackParams::Stc(sp), limits(-1.4, -1.2));
    let vb0 = (v_ref + 5e-3) as f32;
    for feedforward in [false, true] {
        for quantised in [false, true] {
            let vb = scan_frame::<f32>(&p, vb0, 0.0, quantised, feedforward);
            let w = worst(&vb, op);
            assert!(w < 0.1e-3, "ff {feedforward} q {quantised}: worst {w}");
        }
        // With the paper's noise: on average, and never far.
        let vb = scan_frame::<f32>(&p, vb0, 0.03, true, feedforward);
        let (m, w) = (mean_error(&vb, op), worst(&vb, op));
        assert!(
            m.abs() < 0.1e-3 && w < 0.5e-3,
            "ff {feedforward}: mean {m}, worst {w}"
        );
    }
}

#[test]
fn the_fixed_point_loop_tracks_too() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let vmin = spectrum.dip_minimum(Dip::Negative, dips).unwrap();
    let sp = StcParams::paper(Dip::Negative);
    let p = params(FeedbackParams::Stc(sp), limits(-1.4, -1.2));
    let stc = scan_frame::<Fx>(&p, (vmin + 0.027) as f32, 0.0, true, true);
    let w = worst(&stc, vmin + 0.022);
    assert!(w < 0.1e-3, "STC: {w}");
    let p = params(esc(), limits(-1.4, -1.2));
    let esc = scan_frame::<Fx>(&p, (vmin + 2e-3) as f32, 0.0, true, false);
    let w = worst(&esc, vmin);
    assert!(w < 0.1e-3, "ESC: {w}");
}

#[test]
fn injected_failures_on_the_emulator_hold_and_resume() {
    let p = params(esc(), limits(-1.4, -1.2));
    let mut fe = emulated(0.03, -1.3, true);
    let mut l = SampleLoop::<f32, N>::new(build(&p), -1.3, config()).unwrap();
    l.resume();
    for _ in 0..100 {
        l.tick(&mut fe, &mut NoDeadline);
    }
    fe.inject(Injection::DeltaFNotANumber);
    let r = l.tick(&mut fe, &mut NoDeadline);
    assert_eq!(
        r.mode,
        Mode::SafeHold(HoldReason::Fault(Faults(Faults::DELTA_F_NOT_FINITE)))
    );
    assert_eq!(fe.applied_bias(), r.vb_mod);
    assert!(
        (fe.applied_bias() - l.vb()).abs() <= 20.0 / 1_048_575.0,
        "held, DAC-rounded"
    );
    for _ in 0..50 {
        l.tick(&mut fe, &mut NoDeadline);
    }
    assert_eq!(
        fe.applied_bias(),
        r.vb_mod,
        "the DAC holds while the plant runs on"
    );
    l.resume();
    fe.inject(Injection::BiasBusError);
    let r = l.tick(&mut fe, &mut NoDeadline);
    assert_eq!(
        r.mode,
        Mode::SafeHold(HoldReason::Converter(ConverterFault::BiasWrite))
    );
    l.resume();
    assert_eq!(l.tick(&mut fe, &mut NoDeadline).mode, Mode::Running);
}

/// A resume from SafeHold starts the feedforward's predictor afresh: the
/// pass after it has no bin the filter tracks (no innovation), the next
/// one has; running on without a hold, every pass after the second has
/// one. (What the restart is for: a dip relocked elsewhere during the
/// hold, `tests/tests/lock.rs`.)
#[test]
fn a_resume_from_a_hold_restarts_the_predictor() {
    let mut p = params(
        FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(Dip::Negative, TS)),
        limits(-1.4, -1.2),
    );
    p.feedforward.source = sqdm_core::FeedforwardSource::Predicted;
    let vb0 = p
        .operating_point(&Spectrum::paper(), SpectrumParams::paper_positions())
        .unwrap()
        .bias;
    // Whether the predictor had a tracked bin in its last line, after each
    // of the frame's passes; `hold_after` passes then a hold and resume.
    let tracked = |hold_after: Option<u32>| {
        let mut fe = emulated(0.03, vb0, false);
        let mut l = SampleLoop::<f32, N>::new(build(&p), vb0, config()).unwrap();
        l.set_feedforward(true);
        l.resume();
        let mut seen = Vec::new();
        let mut passes = 0;
        for _ in 0..fe.scan().samples_per_frame() {
            let r = l.tick(&mut fe, &mut NoDeadline);
            if r.events.has(Events::PASS_START) {
                passes += 1;
                let noise = l
                    .controller()
                    .feedforward()
                    .predictor_noise(l.state().feedforward());
                seen.push(noise.unwrap().rms_innovation.is_some());
                if Some(passes) == hold_after {
                    l.hold();
                    l.tick(&mut fe, &mut NoDeadline);
                    assert!(matches!(l.mode(), Mode::SafeHold(_)));
                    l.resume();
                }
            }
        }
        seen
    };
    let kept = tracked(None);
    assert!(kept[3..].iter().all(|&t| t), "{kept:?}");
    let restarted = tracked(Some(6));
    // Turn 6 is the last before the hold; turn 7 updates a restarted
    // predictor (a first line: nothing tracked); turn 8 tracks again.
    assert_eq!(restarted[..6], kept[..6], "{restarted:?}");
    assert!(!restarted[6] && restarted[7], "{restarted:?}");
}

/// A pass turn spread over more samples than the scanner's pass has
/// (`FeedforwardParams::turn_samples` against the pass's samples, the
/// independent rule) is finished at once by the next pass's first sample,
/// and the board counts it (`Counters::late_turns`): of the 16 pass
/// starts, the first ends no pass and the second begins the first turn,
/// so 14 find one pending; the last turn no pass follows. A budget within
/// the pass, or a turn at once, counts none.
#[test]
fn turns_longer_than_the_pass_are_counted_late() {
    // 80 ms per pass (the scan's shortest): 16 samples; 20 bins.
    let pass_s = 0.08;
    for source in [
        sqdm_core::FeedforwardSource::PreviousPass,
        sqdm_core::FeedforwardSource::Predicted,
    ] {
        for budget in [0u16, 1, 8] {
            let mut p = params(
                FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(Dip::Negative, TS)),
                limits(-1.4, -1.2),
            );
            p.feedforward.source = source;
            p.feedforward.turn_bins_per_sample = budget;
            let vb0 = p
                .operating_point(&Spectrum::paper(), SpectrumParams::paper_positions())
                .unwrap()
                .bias;
            let mut fe = emulated_at(pass_s, 0.0, vb0, false);
            let per_pass = fe.scan().samples_per_pass();
            let mut l = SampleLoop::<f32, N>::new(build(&p), vb0, config()).unwrap();
            l.set_feedforward(true);
            l.resume();
            for _ in 0..fe.scan().samples_per_frame() {
                l.tick(&mut fe, &mut NoDeadline);
            }
            let c = l.counters();
            assert_eq!(c.passes, 16, "{source:?} {budget}");
            let late = p.feedforward.turn_samples() > per_pass;
            assert_eq!(late, budget == 1, "{source:?} {budget}: the cases as meant");
            let expected = if late { c.passes - 2 } else { 0 };
            assert_eq!(
                c.late_turns, expected,
                "{source:?}, {budget} bins per sample"
            );
        }
    }
}

// ---- on the real drivers, over a fake SPI bus ---------------------------

/// An ADS8688 stand-in: answers every `MAN_Ch_n` frame with the code of
/// the previously selected channel; fails every transaction while `fail`.
struct FakeAdc {
    codes: [u16; 8],
    selected: usize,
    fail: Rc<Cell<bool>>,
}

impl ErrorType for FakeAdc {
    type Error = ErrorKind;
}

impl SpiDevice for FakeAdc {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
        if self.fail.get() {
            return Err(ErrorKind::Other);
        }
        for op in ops {
            if let Operation::TransferInPlace(buf) = op {
                if buf.len() != 4 {
                    continue;
                }
                let [hi, lo] = self.codes[self.selected].to_be_bytes();
                if buf[0] & 0xC0 == 0xC0 {
                    self.selected = usize::from((buf[0] - 0xC0) >> 2);
                }
                buf[2] = hi;
                buf[3] = lo;
            }
        }
        Ok(())
    }
}

/// An AD5791 stand-in that logs every 24-bit frame.
struct FakeDac {
    frames: Rc<RefCell<Vec<u32>>>,
}

impl ErrorType for FakeDac {
    type Error = ErrorKind;
}

impl SpiDevice for FakeDac {
    fn transaction(&mut self, ops: &mut [Operation<'_, u8>]) -> Result<(), ErrorKind> {
        for op in ops {
            if let Operation::Write(bytes) = op {
                let w = bytes.iter().fold(0u32, |a, &b| a << 8 | u32::from(b));
                self.frames.borrow_mut().push(w);
            }
        }
        Ok(())
    }
}

#[test]
fn an_spi_failure_through_the_real_drivers_holds_the_dac() {
    let fail = Rc::new(Cell::new(false));
    let frames = Rc::new(RefCell::new(Vec::new()));
    let adc_config =
        Ads8688Config::with_internal_reference([InputRange::PlusMinus2_5Vref; 8]).unwrap();
    let adc_scale = *adc_config.scale(Channel::Ch0);
    // Δf channel at −5 Hz (1 Hz/V), x at 50 Å (10 Å/V).
    let code = |v: f32| adc_scale.to_code(v).unwrap().raw() as u16;
    let mut codes = [code(0.0); 8];
    codes[0] = code(-5.0);
    codes[1] = code(5.0);
    let adc = Ads8688::new(
        FakeAdc {
            codes,
            selected: 0,
            fail: fail.clone(),
        },
        adc_config,
    );
    let axis = AxisCalibration::new(10.0, 0.0).unwrap();
    let inputs = Ads8688Inputs::new(
        adc,
        InputChannels {
            delta_f: Channel::Ch0,
            x: Channel::Ch1,
            y: Channel::Ch2,
        },
        DeltaFCalibration::new(1.0, 0.0).unwrap(),
        PositionCalibration::new(axis, axis),
    );
    let dac = Ad5791::new(
        FakeDac {
            frames: frames.clone(),
        },
        Ad5791Config::new(10.0, -10.0).unwrap(),
    );
    let mut bias = Ad5791Bias::new(dac, window()).unwrap();
    bias.init(-1.28).unwrap();
    let mut fe = FrontEnd::new(inputs, bias);
    let p = params(stc(0.04), limits(-1.4, -1.2));
    let mut l = SampleLoop::<f32, N>::new(build(&p), -1.28, config()).unwrap();
    l.resume();
    for _ in 0..20 {
        assert_eq!(l.tick(&mut fe, &mut NoDeadline).mode, Mode::Running);
    }
    let dac_volts = |w: u32| dac_scale().to_volts(sqdm_hal::frontend::Code::<20>::from_low_bits(w));
    let written = frames.borrow().len();
    fail.set(true);
    let r = l.tick(&mut fe, &mut NoDeadline);
    assert_eq!(
        r.mode,
        Mode::SafeHold(HoldReason::Converter(ConverterFault::DeltaFRead))
    );
    // Both reads failed on the shared failure; one DAC frame: the held Vb.
    assert_eq!(
        (l.counters().delta_f_errors, l.counters().position_errors),
        (1, 1)
    );
    let new: Vec<u32> = frames.borrow()[written..].to_vec();
    assert_eq!(new.len(), 1);
    assert_eq!(new[0] >> 20, 0b001, "a DAC register write");
    let held = dac_volts(new[0]);
    assert!((held - l.vb()).abs() <= 20.0 / 1_048_575.0);
    assert_in_clamp(held, &p);
    for _ in 0..20 {
        l.tick(&mut fe, &mut NoDeadline);
    }
    assert_eq!(frames.borrow().len(), written + 1, "nothing more written");
    assert_eq!(l.counters().delta_f_errors, 21, "still counted while held");
}

// ---- property: whatever happens, the DAC never leaves the clamp ----------

#[derive(Clone, Copy, Debug)]
enum Step {
    Good,
    Fail(u8),
    NanDeltaF,
    HugeDeltaF,
    NanX,
    Late,
    Resume,
    Hold,
    Swap { gain: f32, lo: f32, hi: f32 },
}

fn step_strategy() -> impl Strategy<Value = Step> {
    prop_oneof![
        10 => Just(Step::Good),
        2 => (0u8..6).prop_map(Step::Fail),
        1 => Just(Step::NanDeltaF),
        1 => Just(Step::HugeDeltaF),
        1 => Just(Step::NanX),
        2 => Just(Step::Late),
        3 => Just(Step::Resume),
        1 => Just(Step::Hold),
        1 => (0.005f32..0.08, -1.5f32..-1.3, -1.25f32..-1.1)
            .prop_map(|(gain, lo, hi)| Step::Swap { gain, lo, hi }),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn writes_stay_in_the_clamp_and_holds_write_at_most_once(
        steps in proptest::collection::vec(step_strategy(), 1..400),
    ) {
        let p = params(stc(0.04), limits(-1.4, -1.2));
        let mut l = SampleLoop::<f32, N>::new(build(&p), -1.28, config()).unwrap();
        let mut fe = Mock::spectrum(-1.28);
        fe.x = Box::new(|t| (t % 100) as f32);
        let mut writes_in_this_hold = 0usize;
        for step in steps {
            let mut late = false;
            match step {
                Step::Good => {}
                Step::Fail(k) => arm(&mut fe, [
                    Failure::DeltaFBus, Failure::DeltaFClipped, Failure::PositionBus,
                    Failure::PositionClipped, Failure::BiasBus, Failure::BiasRefused,
                ][usize::from(k)]),
                Step::NanDeltaF => fe.next_delta_f = Some(Ok(f32::NAN)),
                Step::HugeDeltaF => fe.next_delta_f = Some(Ok(-1e4)),
                Step::NanX => fe.next_position = Some(Ok(Position { x_angstrom: f32::NAN, y_angstrom: 0.0 })),
                Step::Late => late = true,
                Step::Resume => { l.resume(); }
                Step::Hold => { l.hold(); }
                Step::Swap { gain, lo, hi } => {
                    let _ = l.swap(build(&params(stc(gain), limits(lo, hi))));
                }
            }
            let start = l.mode();
            let n_before = fe.writes.len();
            let r = l.tick(&mut fe, &mut || late);
            let new = &fe.writes[n_before..];
            prop_assert!(new.len() <= 1);
            let lim = l.controller().params().limits;
            for &(_, v) in new {
                prop_assert!(v >= lim.vb_min && v <= lim.vb_max, "{} outside [{}, {}]", v, lim.vb_min, lim.vb_max);
            }
            match start {
                Mode::Idle => prop_assert!(new.is_empty()),
                Mode::SafeHold(_) => {
                    writes_in_this_hold += new.len();
                    prop_assert!(writes_in_this_hold <= 1);
                    for &(_, v) in new {
                        prop_assert_eq!(v, l.vb());
                    }
                }
                Mode::Running => writes_in_this_hold = 0,
                // No second dip here.
                Mode::Switching => prop_assert!(false, "switching without a second dip"),
            }
            if r.mode == Mode::Running {
                prop_assert!(r.faults.is_clear());
            }
        }
    }
}

// ---- an interleaved scan of both dips ------------------------------------

/// The tracker on `dip` over a 16-pixel line of 100 Å, clamped to the ±5 V
/// test window.
fn tracker_on(dip: Dip) -> ControllerParams {
    ControllerParams {
        dip,
        ..params(
            FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(dip, TS)),
            limits(-5.0, 5.0),
        )
    }
}

/// A noise-free microscope scanning each of `lines` lines twice (2 s per
/// pass), resting `dwell` s at the line's start before each forward pass.
fn repeated(lines: u16, dwell: f32, vb0: f32) -> PlantFrontEnd<ConstantMap> {
    let scan = ScanParams {
        repeats: 2,
        dwell_time: dwell,
        ..ScanParams::new(100.0, 16, lines, 2.0)
    };
    let plant = PlantParams {
        noise_sigma: 0.0,
        ..PlantParams::paper()
    };
    let map = ConstantMap(SpectrumParams::paper_positions());
    let generator = ScanGenerator::new(scan, TS).unwrap();
    PlantFrontEnd::new(&plant, 7, vb0, generator, map, window()).unwrap()
}

fn start_bias(p: &ControllerParams) -> f32 {
    p.operating_point(&Spectrum::paper(), SpectrumParams::paper_positions())
        .unwrap()
        .bias
}

#[test]
fn an_interleaved_scan_switches_dips_at_the_line_start_and_resumes_bumplessly() {
    let (neg, pos) = (tracker_on(Dip::Negative), tracker_on(Dip::Positive));
    let (vb_neg, vb_pos) = (start_bias(&neg), start_bias(&pos));
    // The ramp across the dips at 5 V/s takes 1.12 s; 1 s to settle (ten
    // time constants of the 10 s⁻¹ PLL).
    let settle = 200;
    let dwell = 2.3;
    let lines = 4;
    let mut fe = repeated(lines, dwell, vb_neg);
    let mut l = SampleLoop::<f32, N>::interleaved(
        build(&neg),
        build(&pos),
        vb_neg,
        vb_pos,
        settle,
        config(),
    )
    .unwrap();
    l.set_feedforward(true);
    l.resume();
    let step = 5.0 * TS;
    let frame = fe.scan().samples_per_frame();
    let (mut last_dac, mut was) = (vb_neg, Mode::Running);
    let mut parked_bias = f32::NAN;
    let mut resuming = false;
    let mut switches = Vec::new();
    for _ in 0..frame {
        let pass_before = fe.scan().point().pass;
        let r = l.tick(&mut fe, &mut NoDeadline);
        if r.events.has(Events::DIP_SWITCH) {
            // Never late: during the rest, or the backward pass's end.
            assert!(!r.events.has(Events::PASS_START), "{r:?}");
            assert_eq!(pass_before % 2, 1, "{r:?}");
            switches.push((r.t, l.controller().params().dip));
            parked_bias = l.state().vb();
            resuming = true;
        }
        if r.events.has(Events::PASS_START) {
            // The pass count decides the dip: 4j, 4j+1 on V⁻, then V⁺.
            let index = r.passes - 1;
            let dip = if (index / 2) % 2 == 0 {
                Dip::Negative
            } else {
                Dip::Positive
            };
            assert_eq!(l.controller().params().dip, dip, "pass {index}");
            // The rest was long enough: the ramp and settling are over.
            assert_eq!(r.mode, Mode::Running, "pass {index}");
        }
        if r.mode == Mode::Switching || was == Mode::Switching {
            // The ramp moves at most the slew rate per sample.
            assert!(
                (r.vb_mod - last_dac).abs() <= step * 1.0001,
                "{} → {}",
                last_dac,
                r.vb_mod
            );
        }
        if was == Mode::Switching && r.mode == Mode::Running {
            // The switch's last tick writes the target only: one write per
            // tick; the controller steps from the next.
            assert!(!r.events.has(Events::STEPPED));
        }
        if was == Mode::Running && r.mode == Mode::Running && resuming {
            resuming = false;
            // Bumpless: the incoming controller steps on from the bias it
            // was parked at (the tracker has no dither).
            assert!(r.events.has(Events::STEPPED));
            // Ten PLL time constants: the transient is down by e⁻¹⁰ (a
            // 0.3 s settle leaves 7 mV, 0.5 s 0.8 mV, 1 s 5 µV).
            assert!(
                (r.vb - parked_bias).abs() < 5e-5,
                "{} vs {}",
                r.vb,
                parked_bias
            );
        }
        last_dac = r.vb_mod;
        was = r.mode;
    }
    // One switch after each dip's backward pass, the frame's last too (the
    // loop cannot know the frame ends: back on V⁻, where a next one starts).
    assert_eq!(switches.len(), 2 * usize::from(lines));
    assert_eq!(l.counters().dip_switches, 2 * u32::from(lines));
    assert_eq!(l.counters().passes, 4 * u32::from(lines));
    let dips: Vec<Dip> = switches.iter().map(|s| s.1).collect();
    assert!(dips.iter().enumerate().all(|(i, d)| *d
        == if i % 2 == 0 {
            Dip::Positive
        } else {
            Dip::Negative
        }));
    // Each dip's tracker ends on its dip: its bias and its parked partner's
    // are the operating points of a settled loop (noise-free, constant map).
    let (other, other_state) = l.parked().unwrap();
    assert_eq!(other.params().dip, Dip::Positive);
    assert!((l.vb() - vb_neg).abs() < 2e-3, "V⁻ at {}", l.vb());
    assert!(
        (other_state.vb() - vb_pos).abs() < 2e-3,
        "V⁺ at {}",
        other_state.vb()
    );
}

#[test]
fn an_interleaved_scan_without_a_rest_switches_at_the_turn_and_refuses_bad_pairs() {
    let (neg, pos) = (tracker_on(Dip::Negative), tracker_on(Dip::Positive));
    let (vb_neg, vb_pos) = (start_bias(&neg), start_bias(&pos));
    let mut fe = repeated(2, 0.0, vb_neg);
    let mut l =
        SampleLoop::<f32, N>::interleaved(build(&neg), build(&pos), vb_neg, vb_pos, 20, config())
            .unwrap();
    l.resume();
    let mut dips_at_turns = Vec::new();
    for _ in 0..fe.scan().samples_per_frame() {
        let r = l.tick(&mut fe, &mut NoDeadline);
        if r.events.has(Events::PASS_START) {
            dips_at_turns.push(l.controller().params().dip);
        }
    }
    // Without a rest the backward pass still reaches the line's start (the
    // switch comes there), and the pass count keeps the dips in step.
    use Dip::{Negative as M, Positive as P};
    assert_eq!(dips_at_turns, [M, M, P, P, M, M, P, P]);
    assert_eq!(l.counters().dip_switches, 4);
    let same =
        SampleLoop::<f32, N>::interleaved(build(&neg), build(&neg), vb_neg, vb_neg, 0, config());
    assert_eq!(same.unwrap_err(), ConfigError::InterleavedSameDip);
    let coarse = ControllerParams {
        feedforward: FeedforwardParams::per_pixel(100.0, 10, 7),
        ..pos
    };
    let differs =
        SampleLoop::<f32, N>::interleaved(build(&neg), build(&coarse), vb_neg, vb_pos, 0, config());
    assert_eq!(differs.unwrap_err(), ConfigError::InterleavedLayoutDiffers);
    let outside =
        SampleLoop::<f32, N>::interleaved(build(&neg), build(&pos), vb_neg, 6.0, 0, config());
    assert!(matches!(
        outside.unwrap_err(),
        ConfigError::BiasOutsideClamp { .. }
    ));
}

/// An interleaved loop of `neg` and `pos` (1 s of settling) over two
/// repeated lines, 40 samples (0.2 s: 1 V) into the ramp of its first dip
/// switch, and the DAC's bias there.
fn on_the_first_ramp(
    neg: &ControllerParams,
    pos: &ControllerParams,
) -> (PlantFrontEnd<ConstantMap>, SampleLoop<f32, N>, f32) {
    let (vb_neg, vb_pos) = (start_bias(neg), start_bias(pos));
    let mut fe = repeated(2, 2.3, vb_neg);
    let mut l =
        SampleLoop::<f32, N>::interleaved(build(neg), build(pos), vb_neg, vb_pos, 200, config())
            .unwrap();
    l.resume();
    while l.mode() != Mode::Switching {
        l.tick(&mut fe, &mut NoDeadline);
    }
    for _ in 0..40 {
        l.tick(&mut fe, &mut NoDeadline);
    }
    let on_ramp = l.dac_volts();
    assert!(
        on_ramp > vb_neg + 0.9 && on_ramp < vb_pos - 3.0,
        "{on_ramp}"
    );
    (fe, l, on_ramp)
}

#[test]
fn a_hold_during_a_dip_switch_holds_the_ramp_and_resumes_it() {
    let (neg, pos) = (tracker_on(Dip::Negative), tracker_on(Dip::Positive));
    let vb_pos = start_bias(&pos);
    let (mut fe, mut l, on_ramp) = on_the_first_ramp(&neg, &pos);
    // A hold in the middle of the ramp keeps the DAC where the ramp was:
    // neither back on V⁻ nor on at V⁺.
    assert_eq!(l.hold(), Mode::SafeHold(HoldReason::Commanded));
    for _ in 0..100 {
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert_eq!(r.vb_mod, on_ramp);
    }
    // Resumed, the switch goes on from there at the slew limit, to a bias
    // moved meanwhile (a `Resume { vb }`), and then the V⁺ controller runs.
    l.set_bias(vb_pos + 0.01);
    assert_eq!(l.resume(), Mode::SafeHold(HoldReason::Commanded));
    assert_eq!(l.mode(), Mode::Switching);
    let (mut last, mut ramped) = (on_ramp, 0);
    while l.mode() == Mode::Switching {
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert!(!r.events.has(Events::STEPPED));
        assert!((r.vb_mod - last).abs() <= 5.0 * TS * 1.0001);
        last = r.vb_mod;
        ramped += 1;
    }
    // From −0.26 V to 4.26 V: 180 steps of 25 mV, then the 200 samples of
    // settling at the target (the first of them the step onto it).
    assert!((last - (vb_pos + 0.01)).abs() < 1e-6, "{last}");
    assert_eq!(ramped, 180 + 200, "{ramped}");
    assert_eq!(l.controller().params().dip, Dip::Positive);
}

#[test]
fn a_swap_during_a_dip_switch_takes_the_ramp_under_its_limits() {
    // The incoming controller runs the ramp, so a swap of its dip during
    // the switch governs the rest of it: a lower slew limit slows the
    // ramp from the next sample, and a clamp that excludes where the ramp
    // is now (the DAC) is refused like one that excludes a running loop's
    // bias, nothing changed; the DAC never leaves the clamp in force.
    let (neg, pos) = (tracker_on(Dip::Negative), tracker_on(Dip::Positive));
    let vb_pos = start_bias(&pos);
    let (mut fe, mut l, on_ramp) = on_the_first_ramp(&neg, &pos);
    assert_eq!(l.controller().params().dip, Dip::Positive);

    // A clamp above where the ramp is, below its target: refused.
    let above = ControllerParams {
        limits: LimitParams {
            vb_min: on_ramp + 0.5,
            ..pos.limits
        },
        ..pos
    };
    assert!(matches!(
        l.swap(build(&above)),
        Err(ConfigError::BiasOutsideClamp { vb, .. }) if vb == on_ramp
    ));
    assert_eq!(l.controller().params().limits, pos.limits);

    // Half the slew limit: the ramp goes on at 12.5 mV per sample.
    let slower = ControllerParams {
        limits: LimitParams {
            slew_rate: pos.limits.slew_rate / 2.0,
            ..pos.limits
        },
        ..pos
    };
    l.swap(build(&slower)).unwrap();
    assert_eq!(l.mode(), Mode::Switching);
    let step = slower.limits.slew_rate * TS;
    let mut last = l.dac_volts();
    let mut ramped = 0;
    while l.mode() == Mode::Switching {
        let r = l.tick(&mut fe, &mut NoDeadline);
        assert!(
            (r.vb_mod - last).abs() <= step * 1.0001,
            "{last} → {}",
            r.vb_mod
        );
        let lim = l.controller().params().limits;
        assert!(r.vb_mod >= lim.vb_min && r.vb_mod <= lim.vb_max);
        last = r.vb_mod;
        ramped += 1;
    }
    assert!((last - vb_pos).abs() < 1e-6, "{last}");
    // The rest of the ramp at the new rate, then the 200 samples of
    // settling (the first of them the step onto the target).
    let rest = ((vb_pos - on_ramp) / step).ceil() as usize;
    assert_eq!(ramped, rest - 1 + 200, "{rest} steps of ramp");
}
