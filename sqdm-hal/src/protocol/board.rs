//! The board side: [`Core`] (what the sample interrupt owns) and
//! [`Handler`] (the link, in the main context).
//!
//! ```text
//! sample interrupt (every Ts)            main context (whenever bytes arrive)
//!   Core::tick(fe, deadline)               Handler::receive(bytes, lock, send)
//!     SampleLoop::tick                       FrameDecoder → Request
//!     sweep step (loop not running)          validate: TwoDof::new(...)   ← outside the lock
//!     line recorder (pixel means of Vb)      lock(|core| swap / start / read status)  ← µs
//!     telemetry ring: push or count drop     encode Response → send
//!                                          Handler::poll(lock, send)
//!                                            lock(|core| pop ≤ 12 samples) → Event frames
//! ```
//!
//! * The interrupt never parses, validates or waits: a request is decoded
//!   and its parameters built and checked by sqdm-core's constructors in
//!   the main context; only the finished [`TwoDof`] is handed over, by
//!   [`SampleLoop::swap`] inside one short critical section ([`Lock`]).
//!   A rejected set leaves the running loop untouched.
//! * Telemetry is a bounded ring filled by the tick; when the link is
//!   slower than the loop the tick **drops** the sample and counts it
//!   ([`TelemetryStatus::dropped`]), it never waits.
//! * Both sides are `no_std`, allocation-free and panic-free.

use core::marker::PhantomData;

use heapless::{Deque, Vec};
use sqdm_core::{DipPositions, Direction, ParamError, Real, Spectrum, TwoDof};

use super::frame::{
    encode_message, Channel, FrameDecoder, FrameError, Header, MAX_WIRE, PROTOCOL_VERSION,
};
use super::messages::{
    Applied, BoardParams, BoardStatus, Capabilities, Event, Identity, LineChunk, LineStatus,
    LinkCounters, PilBias, PilSample, Request, Response, StateCode, SweepChunk, SweepPoint,
    SweepRequest, SweepState, SweepStatus, TelemetrySample, TelemetryStatus, WireError, LINE_CHUNK,
    SWEEP_CHUNK, TELEMETRY_BATCH,
};
use super::pil::PilFrontEnd;
use crate::frontend::{AnalogFrontEnd, LineDetector};
use crate::sample_loop::{Deadline, Events, LoopConfig, Mode, NoDeadline, SampleLoop, TickReport};

/// Telemetry ring capacity, samples.
pub const TELEMETRY_RING: usize = 256;
/// Sweep capacity, points.
pub const SWEEP_CAPACITY: usize = 256;

/// Short exclusive access to the [`Core`] shared with the sample
/// interrupt: a critical section on the firmware, a mutex on the host.
pub trait Lock<C> {
    /// Runs `f` with the core locked (keep `f` short: the sample interrupt
    /// waits for it).
    fn with<R>(&mut self, f: impl FnOnce(&mut C) -> R) -> R;
}

/// Direct access (single-threaded tests, or a caller that already holds
/// the lock).
impl<C> Lock<C> for &mut C {
    fn with<R>(&mut self, f: impl FnOnce(&mut C) -> R) -> R {
        f(self)
    }
}

// ---- line recorder ----------------------------------------------------------

#[derive(Clone, Copy, Debug)]
struct Line<const N: usize> {
    pass: u32,
    direction: Direction,
    y: f32,
    pixels: u16,
    values: [f32; N],
}

impl<const N: usize> Line<N> {
    const EMPTY: Self = Self {
        pass: 0,
        direction: Direction::Forward,
        y: f32::NAN,
        pixels: 0,
        values: [f32::NAN; N],
    };
}

#[derive(Clone, Copy, Debug)]
struct Recording<const N: usize> {
    active: bool,
    pass: u32,
    direction: Direction,
    x_start: f32,
    span: f32,
    pixels: u16,
    y_sum: f64,
    y_count: u32,
    sum: [f64; N],
    count: [u32; N],
}

impl<const N: usize> Recording<N> {
    const IDLE: Self = Self {
        active: false,
        pass: 0,
        direction: Direction::Forward,
        x_start: 0.0,
        span: 1.0,
        pixels: 0,
        y_sum: 0.0,
        y_count: 0,
        sum: [0.0; N],
        count: [0; N],
    };
}

/// The last `L` completed passes, `N` pixels each (pixel means of the
/// image bias Vb over the samples whose measured x fell in the pixel).
#[derive(Clone, Debug)]
struct LineStore<const N: usize, const L: usize> {
    ring: [Line<N>; L],
    completed: u32,
    recording: Recording<N>,
}

impl<const N: usize, const L: usize> LineStore<N, L> {
    fn new() -> Self {
        Self {
            ring: [Line::EMPTY; L],
            completed: 0,
            recording: Recording::IDLE,
        }
    }

    /// Forgets every line in O(1): slots are only readable for passes
    /// completed since, all of which overwrote their slot.
    fn reset(&mut self) {
        self.completed = 0;
        self.recording.active = false;
    }

    fn oldest(&self) -> u32 {
        let kept = u32::try_from(L).unwrap_or(u32::MAX);
        self.completed.saturating_sub(kept)
    }

    fn begin(&mut self, pass: u32, direction: Direction, x_start: f32, x_end: f32, bins: u16) {
        self.finish();
        let pixels = bins.min(u16::try_from(N).unwrap_or(u16::MAX));
        let r = &mut self.recording;
        r.active = pixels > 0;
        r.pass = pass;
        r.direction = direction;
        r.x_start = x_start;
        r.span = x_end - x_start;
        r.pixels = pixels;
        r.y_sum = 0.0;
        r.y_count = 0;
        r.sum = [0.0; N];
        r.count = [0; N];
    }

    fn record(&mut self, x: f32, y: f32, vb: f32) {
        let r = &mut self.recording;
        if !(r.active && x.is_finite() && vb.is_finite()) {
            return;
        }
        // The pixel of x, as the scan generator computes it.
        let column = ((x - r.x_start) / r.span * f32::from(r.pixels)) as u32;
        let px = column.min(u32::from(r.pixels).saturating_sub(1)) as usize;
        if let (Some(s), Some(c)) = (r.sum.get_mut(px), r.count.get_mut(px)) {
            *s += f64::from(vb);
            *c += 1;
        }
        if y.is_finite() {
            r.y_sum += f64::from(y);
            r.y_count += 1;
        }
    }

    /// Closes the pass being recorded (if any) into the ring.
    fn finish(&mut self) {
        let r = &mut self.recording;
        if !r.active {
            return;
        }
        r.active = false;
        // Passes are completed in order; a pass that starts out of order
        // (after an arm) restarts the numbering.
        self.completed = r.pass.saturating_add(1).max(self.completed);
        let Some(slot) = self.ring.get_mut(r.pass as usize % L.max(1)) else {
            return;
        };
        slot.pass = r.pass;
        slot.direction = r.direction;
        slot.pixels = r.pixels;
        slot.y = if r.y_count > 0 {
            (r.y_sum / f64::from(r.y_count)) as f32
        } else {
            f32::NAN
        };
        for ((v, s), c) in slot.values.iter_mut().zip(&r.sum).zip(&r.count) {
            *v = if *c > 0 {
                (*s / f64::from(*c)) as f32
            } else {
                f32::NAN
            };
        }
    }

    fn get(&self, pass: u32) -> Option<&Line<N>> {
        if pass >= self.completed || pass < self.oldest() {
            return None;
        }
        self.ring
            .get(pass as usize % L.max(1))
            .filter(|l| l.pass == pass)
    }
}

// ---- sweep --------------------------------------------------------------------

#[derive(Clone, Copy, Debug, PartialEq)]
enum Phase {
    /// Write point `index` at the end of this tick.
    Write,
    /// Point written; discard `wait` more samples, then average.
    Measure {
        wait: u16,
        seen: u16,
        got: u16,
        sum: f32,
    },
}

#[derive(Clone, Debug)]
struct Sweep {
    state: SweepState,
    request: SweepRequest,
    points: [SweepPoint; SWEEP_CAPACITY],
    done: u16,
    vb: f32,
    phase: Phase,
    generation: u32,
}

impl Sweep {
    fn new() -> Self {
        Self {
            state: SweepState::None,
            request: SweepRequest {
                from: 0.0,
                to: 0.0,
                points: 0,
                settle: 0,
                average: 1,
            },
            points: [SweepPoint {
                index: 0,
                vb: f32::NAN,
                delta_f: f32::NAN,
            }; SWEEP_CAPACITY],
            done: 0,
            vb: f32::NAN,
            phase: Phase::Write,
            generation: 0,
        }
    }

    fn status(&self) -> SweepStatus {
        SweepStatus {
            state: self.state,
            done: self.done,
            total: self.request.points,
        }
    }

    fn target(&self, index: u16) -> f32 {
        let r = &self.request;
        let last = f32::from(r.points.saturating_sub(1).max(1));
        r.from + (r.to - r.from) * (f32::from(index) / last)
    }
}

// ---- core -----------------------------------------------------------------------

/// What the sample interrupt owns: the [`SampleLoop`] (feedforward and
/// line capacity `N`), the last `L` completed lines, the telemetry ring
/// and the sweep. Shared with the [`Handler`] through a [`Lock`].
#[derive(Clone, Debug)]
pub struct Core<T, const N: usize, const L: usize> {
    sample_loop: SampleLoop<T, N>,
    ticks: u64,
    dac_v: f32,
    pending_bias: Option<f32>,
    decimation: u16,
    decimation_count: u16,
    telemetry: Deque<TelemetrySample, TELEMETRY_RING>,
    telemetry_sent: u32,
    telemetry_dropped: u32,
    lines: LineStore<N, L>,
    sweep: Sweep,
    arms: u32,
    last_pil: Option<PilBias>,
}

impl<T: Real, const N: usize, const L: usize> Core<T, N, L> {
    /// A core around a loop (normally built by [`board`]).
    pub fn new(sample_loop: SampleLoop<T, N>) -> Self {
        Self {
            sample_loop,
            ticks: 0,
            dac_v: f32::NAN,
            pending_bias: None,
            decimation: 0,
            decimation_count: 0,
            telemetry: Deque::new(),
            telemetry_sent: 0,
            telemetry_dropped: 0,
            lines: LineStore::new(),
            sweep: Sweep::new(),
            arms: 0,
            last_pil: None,
        }
    }

    /// Processor in the loop: one [`Core::tick`] on a sample measured by
    /// the host (a [`PilFrontEnd`] over it, the loop's safe window, no
    /// deadline: the tick runs in lockstep with the host). A sample with
    /// the index of the one answered last is a retry and gets the same
    /// answer without a tick; `Arm` forgets the last answer.
    pub fn pil_tick(&mut self, sample: &PilSample) -> PilBias {
        if let Some(last) = self.last_pil.filter(|l| l.tick == sample.tick) {
            return last;
        }
        let mut fe = PilFrontEnd::new(*sample, self.sample_loop.config().window);
        let report = self.tick(&mut fe, &mut NoDeadline);
        let bias = PilBias {
            tick: sample.tick,
            wrote: fe.written().is_some(),
            vb_mod: self.dac_v,
            vb: report.vb,
            state: StateCode::of(report.mode, self.sweeping()),
            faults: report.faults.0,
            passes: report.passes,
        };
        self.last_pil = Some(bias);
        bias
    }

    /// One sample, called by the timer every Ts: the loop's tick, then the
    /// sweep step (if one runs), the line recorder and telemetry. Never
    /// blocks, never allocates, never panics.
    pub fn tick<F: AnalogFrontEnd, D: Deadline>(
        &mut self,
        fe: &mut F,
        deadline: &mut D,
    ) -> TickReport {
        let report = self.sample_loop.tick(fe, deadline);
        self.ticks = self.ticks.wrapping_add(1);
        if report.events.has(Events::WROTE) {
            self.dac_v = report.vb_mod;
        }
        let running = report.mode == Mode::Running;
        if !running {
            if let Some(vb) = self.pending_bias.take() {
                if let Ok(v) = fe.write_bias(vb) {
                    self.dac_v = v;
                }
            }
            if self.sweep.state == SweepState::Running {
                self.sweep_step(fe, report.delta_f);
            }
        } else {
            self.pending_bias = None;
        }

        if report.events.has(Events::PASS_START) {
            let layout = self.sample_loop.controller().params().feedforward;
            let direction = match self.sample_loop.detector().direction() {
                Some(crate::frontend::Direction::Backward) => Direction::Backward,
                _ => Direction::Forward,
            };
            self.lines.begin(
                report.passes.saturating_sub(1),
                direction,
                layout.x_start,
                layout.x_end,
                layout.bins,
            );
        }
        if report.events.has(Events::STEPPED) && !report.status.has(sqdm_core::Status::HOLDING) {
            self.lines.record(report.x, report.y, report.vb);
        }

        if self.decimation > 0 {
            self.decimation_count = self.decimation_count.saturating_add(1);
            if self.decimation_count >= self.decimation {
                self.decimation_count = 0;
                let sample = TelemetrySample {
                    tick: report.t as u32,
                    vb: report.vb,
                    vb_mod: report.vb_mod,
                    delta_f: report.delta_f,
                    x: report.x,
                    y: report.y,
                    error: report.error,
                    state: StateCode::of(report.mode, self.sweep.state == SweepState::Running),
                    faults: report.faults.0,
                };
                if self.telemetry.push_back(sample).is_err() {
                    self.telemetry_dropped = self.telemetry_dropped.saturating_add(1);
                }
            }
        }
        report
    }

    fn sweep_step<F: AnalogFrontEnd>(&mut self, fe: &mut F, delta_f: f32) {
        let s = &mut self.sweep;
        let mut write = false;
        match &mut s.phase {
            Phase::Write => write = true,
            Phase::Measure {
                wait,
                seen,
                got,
                sum,
            } => {
                if *wait > 0 {
                    *wait -= 1;
                } else {
                    *seen = seen.saturating_add(1);
                    if delta_f.is_finite() {
                        *got += 1;
                        *sum += delta_f;
                    }
                    if *seen >= s.request.average {
                        let mean = if *got > 0 {
                            *sum / f32::from(*got)
                        } else {
                            f32::NAN
                        };
                        let index = s.done;
                        if let Some(p) = s.points.get_mut(usize::from(index)) {
                            *p = SweepPoint {
                                index,
                                vb: s.vb,
                                delta_f: mean,
                            };
                        }
                        s.done = s.done.saturating_add(1);
                        if s.done >= s.request.points {
                            s.state = SweepState::Done;
                            self.return_bias(fe);
                            return;
                        }
                        write = true;
                    }
                }
            }
        }
        if write {
            let target = s.target(s.done);
            match fe.write_bias(target) {
                Ok(v) => {
                    s.vb = v;
                    self.dac_v = v;
                    s.phase = Phase::Measure {
                        wait: s.request.settle,
                        seen: 0,
                        got: 0,
                        sum: 0.0,
                    };
                }
                Err(_) => {
                    s.state = SweepState::Aborted;
                    self.return_bias(fe);
                }
            }
        }
    }

    /// After a sweep: the DAC back at the bias the loop resumes from.
    fn return_bias<F: AnalogFrontEnd>(&mut self, fe: &mut F) {
        if let Ok(v) = fe.write_bias(self.sample_loop.vb()) {
            self.dac_v = v;
        }
    }

    /// Closes the pass being recorded, e.g. when the scan frame ends (no
    /// turn follows the last pass, so the detector never starts another).
    pub fn end_pass(&mut self) {
        self.lines.finish();
    }

    /// The loop (read-only).
    pub fn sample_loop(&self) -> &SampleLoop<T, N> {
        &self.sample_loop
    }

    /// The sample period of the running configuration, s (a board whose
    /// timer can change it reads it after every `SetParams`).
    pub fn ts(&self) -> f32 {
        self.sample_loop.controller().params().ts
    }

    /// Ticks since boot.
    pub fn ticks(&self) -> u64 {
        self.ticks
    }

    /// How many times the board was armed (a scan generator restarts its
    /// frame when this changes).
    pub fn arms(&self) -> u32 {
        self.arms
    }

    /// The bias the DAC holds as far as the core knows, V.
    pub fn dac_volts(&self) -> f32 {
        self.dac_v
    }

    /// Whether a sweep runs.
    pub fn sweeping(&self) -> bool {
        self.sweep.state == SweepState::Running
    }

    fn abort_sweep(&mut self) {
        if self.sweep.state == SweepState::Running {
            self.sweep.state = SweepState::Aborted;
            // The DAC goes back at the next tick (the tick owns the front end).
            self.pending_bias = Some(self.sample_loop.vb());
        }
    }

    fn status(&self, link: LinkCounters) -> BoardStatus {
        let l = &self.sample_loop;
        BoardStatus {
            mode: l.mode(),
            ticks: self.ticks,
            vb: l.vb(),
            dac_v: self.dac_v,
            faults: l.state().faults(),
            feedforward: l.state().feedforward_enabled(),
            passes: l.detector().pass_count(),
            counters: *l.counters(),
            link,
            telemetry: TelemetryStatus {
                decimation: self.decimation,
                queued: u16::try_from(self.telemetry.len()).unwrap_or(u16::MAX),
                sent: self.telemetry_sent,
                dropped: self.telemetry_dropped,
            },
            lines: LineStatus {
                completed: self.lines.completed,
                oldest: self.lines.oldest(),
            },
            sweep: self.sweep.status(),
        }
    }
}

// ---- handler --------------------------------------------------------------------

/// Builds a board: the [`Core`] at bias `vb0` (Idle) and its [`Handler`],
/// from validated `params`. `spectrum` and `dips` are the board's spectrum
/// model (the STC resolves its reference point against it).
pub fn board<T: Real, const N: usize, const L: usize>(
    params: BoardParams,
    spectrum: Spectrum,
    dips: DipPositions,
    config: LoopConfig,
    vb0: f32,
    identity: Identity,
) -> Result<(Core<T, N, L>, Handler<T, N, L>), WireError> {
    let handler = Handler::new(params, spectrum, dips, identity);
    let controller = handler.build(&params)?;
    let sample_loop = SampleLoop::new(controller, vb0, config)?;
    let mut core = Core::new(sample_loop);
    core.dac_v = vb0;
    Ok((core, handler))
}

/// Most event frames one [`Handler::poll`] sends (so requests stay
/// responsive under telemetry).
pub const EVENTS_PER_POLL: usize = 8;

/// The link side of the board: decodes frames, validates and applies
/// requests, answers, and streams events. Lives in the main context.
#[derive(Clone, Debug)]
pub struct Handler<T, const N: usize, const L: usize> {
    decoder: FrameDecoder,
    wire: [u8; MAX_WIRE],
    params: BoardParams,
    spectrum: Spectrum,
    dips: DipPositions,
    identity: Identity,
    link: LinkCounters,
    event_seq: u16,
    sweep_generation: u32,
    sweep_streamed: u16,
    sweep_ended: bool,
    lines_announced: u32,
    arms_seen: u32,
    numeric: PhantomData<T>,
}

fn bump(c: &mut u32) {
    *c = c.saturating_add(1);
}

impl<T: Real, const N: usize, const L: usize> Handler<T, N, L> {
    /// A handler whose active parameters are `params` (they must be the
    /// ones the core's loop was built from; [`board`] ensures it).
    pub fn new(
        params: BoardParams,
        spectrum: Spectrum,
        dips: DipPositions,
        identity: Identity,
    ) -> Self {
        Self {
            decoder: FrameDecoder::new(),
            wire: [0; MAX_WIRE],
            params,
            spectrum,
            dips,
            identity,
            link: LinkCounters::default(),
            event_seq: 0,
            sweep_generation: 0,
            sweep_streamed: 0,
            sweep_ended: true,
            lines_announced: 0,
            arms_seen: 0,
            numeric: PhantomData,
        }
    }

    /// Validates `params` with sqdm-core's constructors (outside any lock)
    /// and builds the selected law's controller. The ESC parameters are
    /// validated even while STC runs (their ranges do not depend on the
    /// dip); the STC parameters are validated against the dip they run on
    /// whenever STC is selected (a gain sign is only right for one dip).
    pub fn build(&self, params: &BoardParams) -> Result<TwoDof<T>, WireError> {
        let cp = params.controller_params();
        let controller = TwoDof::new(&cp, &self.spectrum, self.dips, N)?;
        sqdm_core::Esc::<T>::new(&params.esc, params.ts)?;
        Ok(controller)
    }

    /// The active parameters.
    pub fn params(&self) -> &BoardParams {
        &self.params
    }

    /// The link counters.
    pub fn link_counters(&self) -> LinkCounters {
        self.link
    }

    /// Counts a frame the transport could not send (for callers that send
    /// outside `receive`/`poll`).
    pub fn count_tx_drop(&mut self) {
        bump(&mut self.link.tx_dropped);
    }

    fn send<M: serde::Serialize>(
        &mut self,
        channel: Channel,
        seq: u16,
        message: &M,
        send: &mut impl FnMut(&[u8]) -> bool,
    ) -> bool {
        let header = Header {
            version: PROTOCOL_VERSION,
            channel,
            seq,
        };
        let n = match encode_message(header, message, &mut self.wire) {
            Ok(n) => n,
            Err(_) => {
                match encode_message(
                    header,
                    &Response::Error(WireError::ResponseTooLarge),
                    &mut self.wire,
                ) {
                    Ok(n) => n,
                    Err(_) => return false,
                }
            }
        };
        let ok = send(self.wire.get(..n).unwrap_or(&[]));
        if ok {
            bump(&mut self.link.frames_sent);
        } else {
            bump(&mut self.link.tx_dropped);
        }
        ok
    }

    /// Feeds received bytes; every complete request is handled and
    /// answered through `send` (which returns `false` if it had to drop
    /// the frame). Corrupt frames are counted and skipped.
    pub fn receive<C: Lock<Core<T, N, L>>>(
        &mut self,
        bytes: &[u8],
        mut core: C,
        send: &mut impl FnMut(&[u8]) -> bool,
    ) {
        for &b in bytes {
            let Some(result) = self.decoder.push(b) else {
                continue;
            };
            match result {
                Ok(header) if header.channel == Channel::Request => {
                    let decoded = postcard::take_from_bytes::<Request>(self.decoder.payload());
                    let response = match decoded {
                        Ok((request, [])) => {
                            bump(&mut self.link.requests);
                            self.handle(request, &mut core)
                        }
                        _ => {
                            bump(&mut self.link.unknown);
                            Response::Error(WireError::UnknownRequest)
                        }
                    };
                    self.send(Channel::Response, header.seq, &response, send);
                }
                Ok(_) | Err(FrameError::Channel { .. }) => bump(&mut self.link.unknown),
                Err(FrameError::Crc) => bump(&mut self.link.crc_errors),
                Err(FrameError::Cobs | FrameError::TooShort) => bump(&mut self.link.framing_errors),
                Err(FrameError::Oversize) => bump(&mut self.link.oversize),
                Err(FrameError::Version { got, seq }) => {
                    bump(&mut self.link.version_mismatch);
                    let e = Response::Error(WireError::VersionMismatch {
                        board: PROTOCOL_VERSION,
                        host: got,
                    });
                    self.send(Channel::Response, seq, &e, send);
                }
            }
        }
    }

    /// Handles one decoded request (also usable without framing, e.g. by
    /// an in-process client).
    pub fn handle<C: Lock<Core<T, N, L>>>(&mut self, request: Request, core: &mut C) -> Response {
        match self.try_handle(request, core) {
            Ok(r) => r,
            Err(e) => Response::Error(e),
        }
    }

    fn apply<C: Lock<Core<T, N, L>>>(
        &mut self,
        params: BoardParams,
        core: &mut C,
    ) -> Result<Response, WireError> {
        // The slow part, outside the lock: Newton iterations, range checks.
        let controller = self.build(&params)?;
        let ts_changed = params.ts.to_bits() != self.params.ts.to_bits();
        let applied = core.with(|c| -> Result<Applied, WireError> {
            if c.sweeping() {
                return Err(WireError::SweepRunning);
            }
            if ts_changed && !c.sample_loop.mode().is_running() {
                // The timer is reprogrammed by the board; the loop restarts
                // in Idle at its bias.
                let config = fresh(c.sample_loop.config());
                let enabled = c.sample_loop.state().feedforward_enabled();
                let mut rebuilt = SampleLoop::new(controller, c.sample_loop.vb(), config)?;
                rebuilt.set_feedforward(enabled);
                c.sample_loop = rebuilt;
                return Ok(Applied {
                    feedforward_cleared: true,
                    feedback_restarted: true,
                    ts_changed: true,
                });
            }
            let r = c.sample_loop.swap(controller)?;
            Ok(Applied {
                feedforward_cleared: r.feedforward_cleared,
                feedback_restarted: r.feedback_restarted,
                ts_changed: false,
            })
        })?;
        self.params = params;
        Ok(Response::Applied(applied))
    }

    fn try_handle<C: Lock<Core<T, N, L>>>(
        &mut self,
        request: Request,
        core: &mut C,
    ) -> Result<Response, WireError> {
        Ok(match request {
            Request::Ping { nonce } => Response::Pong { nonce },
            Request::Identify => Response::Identity(self.identity.clone()),
            Request::GetParams => Response::Params(self.params),
            Request::SetParams(p) => return self.apply(p, core),
            Request::Select { dip, controller } => {
                let p = BoardParams {
                    dip,
                    controller,
                    ..self.params
                };
                return self.apply(p, core);
            }
            Request::Arm { vb } => {
                ParamError::check(
                    "vb",
                    vb,
                    self.params.limits.vb_min,
                    self.params.limits.vb_max,
                )?;
                let controller = self.build(&self.params)?;
                core.with(|c| -> Result<(), WireError> {
                    if c.sample_loop.mode().is_running() {
                        return Err(WireError::NotWhileRunning);
                    }
                    if c.sweeping() {
                        return Err(WireError::SweepRunning);
                    }
                    let config = fresh(c.sample_loop.config());
                    c.sample_loop = SampleLoop::new(controller, vb, config)?;
                    c.pending_bias = Some(vb);
                    c.lines.reset();
                    c.sweep.state = SweepState::None;
                    c.sweep.done = 0;
                    c.telemetry.clear();
                    c.arms = c.arms.wrapping_add(1);
                    c.last_pil = None;
                    Ok(())
                })?;
                Response::Mode(Mode::Idle)
            }
            Request::Start => core.with(|c| {
                if c.sweeping() {
                    return Err(WireError::SweepRunning);
                }
                c.sample_loop.resume();
                Ok(Response::Mode(c.sample_loop.mode()))
            })?,
            Request::Stop => core.with(|c| {
                c.abort_sweep();
                Response::Mode(c.sample_loop.hold())
            }),
            Request::SetFeedforward { enabled } => core.with(|c| {
                c.sample_loop.set_feedforward(enabled);
                Response::Ack
            }),
            Request::Sweep(r) => {
                let l = self.params.limits;
                ParamError::check("sweep.from", r.from, l.vb_min, l.vb_max)?;
                ParamError::check("sweep.to", r.to, l.vb_min, l.vb_max)?;
                ParamError::check(
                    "sweep.points",
                    f32::from(r.points),
                    2.0,
                    SWEEP_CAPACITY as f32,
                )?;
                ParamError::check("sweep.settle", f32::from(r.settle), 0.0, 10_000.0)?;
                ParamError::check("sweep.average", f32::from(r.average), 1.0, 10_000.0)?;
                core.with(|c| {
                    if c.sample_loop.mode().is_running() {
                        return Err(WireError::NotWhileRunning);
                    }
                    if c.sweeping() {
                        return Err(WireError::SweepRunning);
                    }
                    let s = &mut c.sweep;
                    s.request = r;
                    s.state = SweepState::Running;
                    s.done = 0;
                    s.phase = Phase::Write;
                    s.generation = s.generation.wrapping_add(1);
                    c.pending_bias = None;
                    Ok(Response::Ack)
                })?
            }
            Request::AbortSweep => core.with(|c| {
                c.abort_sweep();
                Response::Ack
            }),
            Request::GetSweep { offset } => core.with(|c| {
                let s = &c.sweep;
                let mut points = Vec::new();
                let from = usize::from(offset);
                let to = usize::from(s.done).min(SWEEP_CAPACITY);
                for p in s
                    .points
                    .get(from..to)
                    .unwrap_or(&[])
                    .iter()
                    .take(SWEEP_CHUNK)
                {
                    let _ = points.push(*p);
                }
                Response::Sweep(SweepChunk {
                    status: s.status(),
                    offset,
                    points,
                })
            }),
            Request::Subscribe { decimation } => core.with(|c| {
                c.decimation = decimation;
                c.decimation_count = 0;
                Response::Ack
            }),
            Request::Status => {
                let link = self.link;
                core.with(|c| Response::Status(c.status(link)))
            }
            Request::GetLine { pass, offset } => core.with(|c| {
                let Some(line) = c.lines.get(pass) else {
                    return Err(WireError::LineUnavailable {
                        pass,
                        oldest: c.lines.oldest(),
                        completed: c.lines.completed,
                    });
                };
                let from = usize::from(offset);
                let to = usize::from(line.pixels).min(N);
                let mut values = Vec::new();
                for v in line
                    .values
                    .get(from..to)
                    .unwrap_or(&[])
                    .iter()
                    .take(LINE_CHUNK)
                {
                    let _ = values.push(*v);
                }
                Ok(Response::Line(LineChunk {
                    pass: line.pass,
                    direction: line.direction,
                    y: line.y,
                    pixels: line.pixels,
                    offset,
                    values,
                }))
            })?,
            Request::ResetCounters => {
                self.link = LinkCounters::default();
                core.with(|c| {
                    c.sample_loop.reset_counters();
                    c.telemetry_dropped = 0;
                    c.telemetry_sent = 0;
                });
                Response::Ack
            }
            Request::PilSample(sample) => {
                if self.identity.capabilities & Capabilities::PIL == 0 {
                    return Err(WireError::UnknownRequest);
                }
                core.with(|c| Response::PilBias(c.pil_tick(&sample)))
            }
        })
    }

    /// Streams pending events through `send`: telemetry batches, sweep
    /// points and ends, completed lines (at most [`EVENTS_PER_POLL`]
    /// frames). Returns the number of frames handed to `send`.
    pub fn poll<C: Lock<Core<T, N, L>>>(
        &mut self,
        mut core: C,
        send: &mut impl FnMut(&[u8]) -> bool,
    ) -> usize {
        let mut frames = 0;
        // Lines and sweep first: rare and small.
        let (arms, completed, generation, done, sweep_status) = core.with(|c| {
            (
                c.arms,
                c.lines.completed,
                c.sweep.generation,
                c.sweep.done,
                c.sweep.status(),
            )
        });
        if arms != self.arms_seen {
            self.arms_seen = arms;
            self.lines_announced = 0;
        }
        while self.lines_announced < completed && frames < EVENTS_PER_POLL {
            let pass = self.lines_announced;
            self.lines_announced += 1;
            let seq = self.next_event_seq();
            self.send(Channel::Event, seq, &Event::LineDone { pass }, send);
            frames += 1;
        }
        if generation != self.sweep_generation {
            self.sweep_generation = generation;
            self.sweep_streamed = 0;
            self.sweep_ended = false;
        }
        while self.sweep_streamed < done && frames < EVENTS_PER_POLL {
            let index = self.sweep_streamed;
            let point = core.with(|c| c.sweep.points.get(usize::from(index)).copied());
            self.sweep_streamed += 1;
            if let Some(p) = point {
                let seq = self.next_event_seq();
                self.send(Channel::Event, seq, &Event::Sweep(p), send);
                frames += 1;
            }
        }
        if !self.sweep_ended
            && self.sweep_streamed >= done
            && matches!(sweep_status.state, SweepState::Done | SweepState::Aborted)
            && frames < EVENTS_PER_POLL
        {
            self.sweep_ended = true;
            let seq = self.next_event_seq();
            self.send(Channel::Event, seq, &Event::SweepEnd(sweep_status), send);
            frames += 1;
        }
        while frames < EVENTS_PER_POLL {
            let (samples, dropped) = core.with(|c| {
                let mut batch: Vec<TelemetrySample, TELEMETRY_BATCH> = Vec::new();
                while batch.len() < TELEMETRY_BATCH {
                    match c.telemetry.pop_front() {
                        Some(s) => {
                            let _ = batch.push(s);
                        }
                        None => break,
                    }
                }
                c.telemetry_sent = c
                    .telemetry_sent
                    .saturating_add(u32::try_from(batch.len()).unwrap_or(0));
                (batch, c.telemetry_dropped)
            });
            if samples.is_empty() {
                break;
            }
            let seq = self.next_event_seq();
            self.send(
                Channel::Event,
                seq,
                &Event::Telemetry { dropped, samples },
                send,
            );
            frames += 1;
        }
        frames
    }

    fn next_event_seq(&mut self) -> u16 {
        let s = self.event_seq;
        self.event_seq = self.event_seq.wrapping_add(1);
        s
    }
}

/// The loop config with a fresh line detector (a restarted loop starts
/// counting passes again).
fn fresh(config: &LoopConfig) -> LoopConfig {
    let mut c = *config;
    if let Ok(d) = LineDetector::new(config.detector.hysteresis_angstrom()) {
        c.detector = d;
    }
    c
}
