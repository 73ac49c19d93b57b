//! [`Handler`]: the link side of the board, in the main context.

use core::marker::PhantomData;

use heapless::Vec;
use sqdm_core::{ParamError, Real, TwoDof};

use super::core::Core;
use super::sweep::Phase;
use super::{Lock, SWEEP_CAPACITY};
use crate::frontend::LineDetector;
use crate::protocol::frame::{
    encode_message, Channel, FrameDecoder, FrameError, Header, MAX_WIRE, PROTOCOL_VERSION,
};
use crate::protocol::messages::{
    Applied, BoardParams, Capabilities, Event, Identity, LineChunk, LinkCounters, Request,
    Response, SweepChunk, SweepState, TelemetrySample, WireError, LINE_CHUNK, SWEEP_CHUNK,
    TELEMETRY_BATCH,
};
use crate::sample_loop::{LoopConfig, Mode, SampleLoop};

/// Builds a board: the [`Core`] at bias `vb0` (Idle) and its [`Handler`],
/// from validated `params` (the law and the spectrum model it is built on).
pub fn board<T: Real, const N: usize, const L: usize>(
    params: BoardParams,
    config: LoopConfig,
    vb0: f32,
    identity: Identity,
) -> Result<(Core<T, N, L>, Handler<T, N, L>), WireError> {
    let handler = Handler::new(params, identity);
    let sample_loop = handler.sample_loop(&params, vb0, config)?;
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
    identity: Identity,
    model_required: bool,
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
    pub fn new(params: BoardParams, identity: Identity) -> Self {
        Self {
            decoder: FrameDecoder::new(),
            wire: [0; MAX_WIRE],
            params,
            identity,
            model_required: false,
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

    /// A board that arms only after the host pushed a spectrum model
    /// (`SetParams`): until then `Arm` and `Start` are refused with
    /// [`WireError::ModelRequired`]. For a real instrument, whose
    /// background is whatever the fit of its own sweep says.
    pub fn require_model(mut self) -> Self {
        self.model_required = true;
        self
    }

    /// Whether `Arm` is refused until a model is pushed.
    pub fn model_required(&self) -> bool {
        self.model_required
    }

    /// Validates `params` with sqdm-core's constructors (outside any lock)
    /// and builds the law's controller on the params' own spectrum model.
    pub fn build(&self, params: &BoardParams) -> Result<TwoDof<T>, WireError> {
        let spectrum = params.model.build()?;
        Ok(TwoDof::new(
            &params.controller,
            &spectrum,
            params.model.dips,
            N,
        )?)
    }

    /// The second dip's controller of an interleaved scan, validated, and
    /// its settling in samples; `None` for one dip.
    fn build_second(&self, params: &BoardParams) -> Result<Option<(TwoDof<T>, u32)>, WireError> {
        let Some(i) = params.interleave else {
            return Ok(None);
        };
        let spectrum = i.model.build()?;
        let second = TwoDof::new(&i.controller, &spectrum, i.model.dips, N)?;
        Ok(Some((second, i.settle_samples(params.controller.ts)?)))
    }

    /// A loop (Idle) for `params` at bias `vb`: one dip, or both
    /// interleaved with the second parked at its operating point.
    pub fn sample_loop(
        &self,
        params: &BoardParams,
        vb: f32,
        config: LoopConfig,
    ) -> Result<SampleLoop<T, N>, WireError> {
        let controller = self.build(params)?;
        Ok(match self.build_second(params)? {
            None => SampleLoop::new(controller, vb, config)?,
            Some((second, settle)) => {
                let vb_second = second.operating_point().bias;
                SampleLoop::interleaved(controller, second, vb, vb_second, settle, config)?
            }
        })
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
        let second = self.build_second(&params)?;
        let ts_changed = params.controller.ts.to_bits() != self.params.controller.ts.to_bits();
        // One dip to two, two to one, the other order, another settling,
        // other bins for both: a new loop (as for another Ts), only while
        // stopped. A new model of either dip is that dip's controller
        // swapped in, running or parked, its state kept (a relock of the
        // second dip: the scan goes on where it stopped).
        let old = self.params.interleave;
        let shape_changed = match (old, params.interleave) {
            (None, None) => false,
            (Some(a), Some(b)) => {
                a.controller.dip != b.controller.dip || a.settle_s.to_bits() != b.settle_s.to_bits()
            }
            _ => true,
        } || (params.interleave.is_some()
            // Both dips' bins move together: a new loop, as the recorder
            // and both feedforwards change meaning.
            && !params
                .controller
                .feedforward
                .same_bins(&self.params.controller.feedforward));
        // The loop a rebuild would install, built outside the lock too.
        let rebuilt = if ts_changed || shape_changed {
            let config = core.with(|c| fresh(c.sample_loop.config()));
            let vb = core.with(|c| c.sample_loop.vb());
            Some(self.sample_loop(&params, vb, config))
        } else {
            None
        };
        let applied = core.with(|c| -> Result<Applied, WireError> {
            if c.sweeping() {
                return Err(WireError::SweepRunning);
            }
            if let Some(rebuilt) = rebuilt {
                if c.sample_loop.mode().is_running() {
                    if shape_changed {
                        return Err(WireError::NotWhileRunning);
                    }
                } else {
                    // The timer is reprogrammed by the board; the loop
                    // restarts in Idle at its bias.
                    let enabled = c.sample_loop.state().feedforward_enabled();
                    let mut rebuilt = rebuilt?;
                    rebuilt.set_feedforward(enabled);
                    c.sample_loop = rebuilt;
                    return Ok(Applied {
                        feedforward_cleared: true,
                        feedback_restarted: true,
                        ts_changed,
                    });
                }
            }
            let r = c.sample_loop.swap(controller)?;
            let mut applied = Applied {
                feedforward_cleared: r.feedforward_cleared,
                feedback_restarted: r.feedback_restarted,
                ts_changed: false,
            };
            if let Some((second, _)) = second {
                let r = c.sample_loop.swap(second)?;
                applied.feedforward_cleared |= r.feedforward_cleared;
                applied.feedback_restarted |= r.feedback_restarted;
            }
            Ok(applied)
        })?;
        self.params = params;
        // The host pushed its model: the board may arm on it now.
        self.model_required = false;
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
            Request::Arm { vb } => {
                if self.model_required {
                    return Err(WireError::ModelRequired);
                }
                let limits = self.params.controller.limits;
                let vb = match vb {
                    Some(vb) => vb,
                    None => self.params.operating_point()?.bias,
                };
                ParamError::check("vb", vb, limits.vb_min, limits.vb_max)?;
                let config = core.with(|c| fresh(c.sample_loop.config()));
                let sample_loop = self.sample_loop(&self.params, vb, config)?;
                core.with(|c| -> Result<(), WireError> {
                    if c.sample_loop.mode().is_running() {
                        return Err(WireError::NotWhileRunning);
                    }
                    if c.sweeping() {
                        return Err(WireError::SweepRunning);
                    }
                    c.sample_loop = sample_loop;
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
            Request::Start if self.model_required => return Err(WireError::ModelRequired),
            Request::Start => core.with(|c| {
                if c.sweeping() {
                    return Err(WireError::SweepRunning);
                }
                c.sample_loop.resume();
                Ok(Response::Mode(c.sample_loop.mode()))
            })?,
            Request::Resume { .. } if self.model_required => return Err(WireError::ModelRequired),
            Request::Resume { vb } => {
                core.with(|c| {
                    if c.sample_loop.mode().is_running() {
                        return Err(WireError::NotWhileRunning);
                    }
                    if c.sweeping() {
                        return Err(WireError::SweepRunning);
                    }
                    // The controller that resumes (an interleaved board's
                    // running dip, e.g. the second after its relock): its
                    // operating point and its clamp.
                    let running = c.sample_loop.controller();
                    let limits = running.params().limits;
                    let vb = match vb {
                        Some(vb) => vb,
                        None => running.operating_point().bias,
                    };
                    ParamError::check("vb", vb, limits.vb_min, limits.vb_max)?;
                    c.sample_loop.set_bias(vb);
                    c.sample_loop.resume();
                    c.pending_bias = None;
                    Ok(Response::Mode(c.sample_loop.mode()))
                })?
            }
            Request::Stop => core.with(|c| {
                c.abort_sweep();
                Response::Mode(c.sample_loop.hold())
            }),
            Request::SetFeedforward { enabled } => core.with(|c| {
                c.sample_loop.set_feedforward(enabled);
                Response::Ack
            }),
            Request::Sweep(r) => {
                let l = self.params.controller.limits;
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
                let model_required = self.model_required;
                core.with(|c| Response::Status(c.status(link, model_required)))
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
                    interrupted: line.interrupted,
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
                    // A measuring board keeps reporting a number (0 until
                    // the next tick), so `None` still means "not measured".
                    c.tick_cycles_max = c.tick_cycles_max.map(|_| 0);
                });
                Response::Ack
            }
            Request::EndPass => core.with(|c| {
                c.end_pass();
                Response::Ack
            }),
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
