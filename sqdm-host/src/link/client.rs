//! The host's client of the board protocol: requests with timeouts and
//! retries, typed answers, and the events that arrive in between.

use std::collections::VecDeque;
use std::time::{Duration, Instant};

use sqdm_hal::protocol::{
    encode_message, Applied, BoardParams, BoardStatus, Channel, Event, FrameDecoder, FrameError,
    Header, Identity, LineChunk, Request, Response, SweepChunk, SweepPoint, SweepRequest,
    SweepState, TelemetrySample, WireError, MAGIC, MAX_WIRE, PROTOCOL_VERSION,
};
use sqdm_hal::sample_loop::Mode;

use super::error::LinkError;
use super::transport::Transport;

/// Events kept when nobody takes them (oldest dropped first).
pub const EVENT_BACKLOG: usize = 1 << 18;

/// What the client saw on the link.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct ClientStats {
    /// Requests sent (retries included).
    pub sent: u64,
    /// Retries after a timeout.
    pub retries: u64,
    /// Responses matched to a request.
    pub responses: u64,
    /// Responses to an earlier attempt, ignored.
    pub stale: u64,
    /// Frames discarded (CRC, framing, oversize).
    pub corrupt: u64,
    /// Events received.
    pub events: u64,
    /// Event frames missing (gaps in the event sequence numbers).
    pub event_gaps: u64,
    /// Events dropped from a full backlog.
    pub backlog_dropped: u64,
    /// Bytes received.
    pub bytes: u64,
}

/// How a [`Client`]'s link was opened and runs ([`Client::settings`]).
#[derive(Clone, Debug, PartialEq)]
pub struct LinkSettings {
    /// The port as given (a device path or tcp://HOST:PORT).
    pub port: String,
    /// The serial baud rate, if the client was told it.
    pub baud: Option<u32>,
    /// Timeout per request attempt.
    pub timeout: Duration,
    /// Retries of idempotent requests after a timeout.
    pub retries: u32,
}

/// A full line fetched from the board.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Line {
    /// Pass index.
    pub pass: u32,
    /// Direction.
    pub direction: sqdm_core::Direction,
    /// Mean y, Å.
    pub y: f32,
    /// Pixel means of Vb, V.
    pub values: Vec<f32>,
    /// Samples of the pass the loop did not measure (re-acquiring, held,
    /// stopped): the pass is affected if any.
    pub interrupted: u32,
}

/// The transport of a closed client.
struct Closed(String);

impl Transport for Closed {
    fn read_some(&mut self, _: &mut [u8]) -> std::io::Result<usize> {
        Err(std::io::Error::new(
            std::io::ErrorKind::NotConnected,
            "closed",
        ))
    }
    fn write_all_bytes(&mut self, _: &[u8]) -> std::io::Result<()> {
        Err(std::io::Error::new(
            std::io::ErrorKind::NotConnected,
            "closed",
        ))
    }
    fn set_timeout(&mut self, _: Duration) -> std::io::Result<()> {
        Ok(())
    }
    fn clear_input(&mut self) -> std::io::Result<()> {
        Ok(())
    }
    fn name(&self) -> String {
        self.0.clone()
    }
}

/// A protocol client over any [`Transport`].
pub struct Client {
    transport: Box<dyn Transport>,
    /// The port as the user gave it and the baud rate it was opened at,
    /// if known ([`Self::set_opened_as`]).
    opened_as: Option<(String, u32)>,
    decoder: FrameDecoder,
    seq: u16,
    timeout: Duration,
    retries: u32,
    events: VecDeque<Event>,
    last_event_seq: Option<u16>,
    stats: ClientStats,
    port: String,
}

fn name_of(r: &Request) -> String {
    let text = format!("{r:?}");
    text.split(['(', ' ', '{'])
        .next()
        .unwrap_or("request")
        .to_string()
}

impl Client {
    /// A client over `transport` (nothing is sent yet), with a 300 ms
    /// timeout and 3 retries for idempotent requests.
    pub fn new(transport: Box<dyn Transport>) -> Self {
        let port = transport.name();
        Self {
            transport,
            opened_as: None,
            decoder: FrameDecoder::new(),
            seq: 0,
            timeout: Duration::from_millis(300),
            retries: 3,
            events: VecDeque::new(),
            last_event_seq: None,
            stats: ClientStats::default(),
            port,
        }
    }

    /// Connects: discards stale input, identifies the board and checks
    /// that it is an sqdm board speaking this protocol version.
    pub fn connect(transport: Box<dyn Transport>) -> Result<Self, LinkError> {
        let mut c = Self::new(transport);
        c.transport.clear_input().map_err(|e| c.io(e))?;
        c.identify()?;
        Ok(c)
    }

    /// Closes the transport (the port can be opened again); every later
    /// request fails with an I/O error until the client is replaced.
    pub fn close(&mut self) {
        self.transport = Box::new(Closed(self.port.clone()));
    }

    /// Writes raw bytes to the link (fault injection in tests: noise,
    /// corrupt or foreign frames).
    pub fn send_raw(&mut self, bytes: &[u8]) -> Result<(), LinkError> {
        self.transport
            .write_all_bytes(bytes)
            .map_err(|e| self.io(e))
    }

    /// Per-attempt timeout.
    pub fn set_timeout(&mut self, timeout: Duration) {
        self.timeout = timeout;
    }

    /// Retries of idempotent requests after a timeout.
    pub fn set_retries(&mut self, retries: u32) {
        self.retries = retries;
    }

    /// Records how the transport was opened: the port as given (`tcp://`
    /// included, which the transport's own name drops) and the baud rate,
    /// for [`Self::settings`].
    pub fn set_opened_as(&mut self, spec: &str, baud: u32) {
        self.opened_as = Some((spec.to_string(), baud));
    }

    /// How this link was opened and runs: what a reconnection after a
    /// link failure opens again (without [`Self::set_opened_as`], the
    /// transport's name and no baud rate).
    pub fn settings(&self) -> LinkSettings {
        let (port, baud) = match &self.opened_as {
            Some((spec, baud)) => (spec.clone(), Some(*baud)),
            None => (self.port.clone(), None),
        };
        LinkSettings {
            port,
            baud,
            timeout: self.timeout,
            retries: self.retries,
        }
    }

    /// Link statistics.
    pub fn stats(&self) -> ClientStats {
        self.stats
    }

    /// The port or address.
    pub fn port(&self) -> &str {
        &self.port
    }

    fn io(&self, source: std::io::Error) -> LinkError {
        LinkError::Io {
            port: self.port.clone(),
            source,
        }
    }

    fn send(&mut self, request: &Request, seq: u16) -> Result<(), LinkError> {
        let mut wire = [0u8; MAX_WIRE + 1];
        let (lead, frame) = wire.split_at_mut(1);
        lead[0] = 0; // ends any partial frame (noise) at the board
        let frame: &mut [u8; MAX_WIRE] = frame
            .try_into()
            .map_err(|_| LinkError::Invalid("frame buffer".into()))?;
        let header = Header {
            version: PROTOCOL_VERSION,
            channel: Channel::Request,
            seq,
        };
        let n = encode_message(header, request, frame).map_err(|_| {
            LinkError::Invalid(format!("{} does not fit a frame", name_of(request)))
        })?;
        self.stats.sent += 1;
        self.transport
            .write_all_bytes(&wire[..n + 1])
            .map_err(|e| self.io(e))
    }

    fn push_event(&mut self, seq: u16, event: Event) {
        if let Some(last) = self.last_event_seq {
            let gap = seq.wrapping_sub(last).wrapping_sub(1);
            // A huge "gap" is a board restart, not a loss.
            if gap < 0x8000 {
                self.stats.event_gaps += u64::from(gap);
            }
        }
        self.last_event_seq = Some(seq);
        self.stats.events += 1;
        if self.events.len() >= EVENT_BACKLOG {
            self.events.pop_front();
            self.stats.backlog_dropped += 1;
        }
        self.events.push_back(event);
    }

    /// Reads for up to `wait`, queueing events; returns the response to
    /// `seq` if it arrives (`Err` for a version mismatch).
    fn pump(&mut self, wait: Duration, seq: Option<u16>) -> Result<Option<Response>, LinkError> {
        let deadline = Instant::now() + wait;
        let mut buf = [0u8; 4096];
        loop {
            let left = deadline.saturating_duration_since(Instant::now());
            self.transport
                .set_timeout(left.max(Duration::from_millis(1)))
                .map_err(|e| self.io(e))?;
            let n = self.transport.read_some(&mut buf).map_err(|e| self.io(e))?;
            self.stats.bytes += n as u64;
            let mut answer = None;
            for &b in &buf[..n] {
                match self.decoder.push(b) {
                    None => {}
                    Some(Ok(h)) => {
                        let payload = self.decoder.payload();
                        match h.channel {
                            Channel::Response => {
                                if Some(h.seq) == seq && answer.is_none() {
                                    match postcard::from_bytes::<Response>(payload) {
                                        Ok(r) => {
                                            self.stats.responses += 1;
                                            answer = Some(r);
                                        }
                                        Err(_) => self.stats.corrupt += 1,
                                    }
                                } else {
                                    self.stats.stale += 1;
                                }
                            }
                            Channel::Event => match postcard::from_bytes::<Event>(payload) {
                                Ok(e) => self.push_event(h.seq, e),
                                Err(_) => self.stats.corrupt += 1,
                            },
                            Channel::Request => self.stats.corrupt += 1,
                        }
                    }
                    Some(Err(FrameError::Version { got, seq: s })) if Some(s) == seq => {
                        return Err(LinkError::VersionMismatch {
                            board: got,
                            host: PROTOCOL_VERSION,
                        });
                    }
                    Some(Err(_)) => self.stats.corrupt += 1,
                }
            }
            if answer.is_some() {
                return Ok(answer);
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    /// Sends `request` and waits for its response (retrying idempotent
    /// requests after a timeout). A board refusal comes back as
    /// `Ok(Response::Error(..))`; see [`Client::call`].
    pub fn request(&mut self, request: &Request) -> Result<Response, LinkError> {
        let attempts = if request.is_idempotent() {
            self.retries + 1
        } else {
            1
        };
        for attempt in 0..attempts {
            if attempt > 0 {
                self.stats.retries += 1;
            }
            self.seq = self.seq.wrapping_add(1);
            let seq = self.seq;
            self.send(request, seq)?;
            if let Some(r) = self.pump(self.timeout, Some(seq))? {
                if let Response::Error(WireError::VersionMismatch { board, .. }) = r {
                    return Err(LinkError::VersionMismatch {
                        board,
                        host: PROTOCOL_VERSION,
                    });
                }
                return Ok(r);
            }
        }
        Err(LinkError::Timeout {
            port: self.port.clone(),
            request: name_of(request),
            timeout_ms: self.timeout.as_millis() as u64,
            attempts,
        })
    }

    /// As [`Client::request`], with a board refusal as
    /// [`LinkError::Board`].
    pub fn call(&mut self, request: &Request) -> Result<Response, LinkError> {
        match self.request(request)? {
            Response::Error(e) => Err(LinkError::Board(e)),
            r => Ok(r),
        }
    }

    fn unexpected(request: &Request, got: Response) -> LinkError {
        LinkError::Unexpected {
            request: name_of(request),
            got: format!("{got:?}"),
        }
    }

    /// Reads for up to `wait`, queueing the events that arrive.
    pub fn poll(&mut self, wait: Duration) -> Result<(), LinkError> {
        self.pump(wait, None).map(|_| ())
    }

    /// Takes every queued event.
    pub fn take_events(&mut self) -> Vec<Event> {
        self.events.drain(..).collect()
    }

    /// Takes the telemetry samples among the queued events (other events
    /// stay queued).
    pub fn take_telemetry(&mut self) -> (Vec<TelemetrySample>, u32) {
        let mut samples = Vec::new();
        let mut dropped = 0;
        self.events.retain(|e| match e {
            Event::Telemetry {
                samples: s,
                dropped: d,
            } => {
                samples.extend_from_slice(s);
                dropped = *d;
                false
            }
            _ => true,
        });
        (samples, dropped)
    }

    /// Ping: round trip with a nonce.
    pub fn ping(&mut self, nonce: u32) -> Result<(), LinkError> {
        let r = Request::Ping { nonce };
        match self.call(&r)? {
            Response::Pong { nonce: n } if n == nonce => Ok(()),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Identify, checking magic and version. A port that answers with
    /// bytes but no valid frame is reported as a wrong device.
    pub fn identify(&mut self) -> Result<Identity, LinkError> {
        let bytes_before = self.stats.bytes;
        let corrupt_before = self.stats.corrupt;
        let r = Request::Identify;
        match self.call(&r) {
            Ok(Response::Identity(id)) => {
                if id.magic != MAGIC {
                    return Err(LinkError::WrongDevice {
                        port: self.port.clone(),
                        detail: format!("identity magic {:#010x}", id.magic),
                    });
                }
                if id.protocol != PROTOCOL_VERSION {
                    return Err(LinkError::VersionMismatch {
                        board: id.protocol,
                        host: PROTOCOL_VERSION,
                    });
                }
                Ok(id)
            }
            Ok(got) => Err(LinkError::WrongDevice {
                port: self.port.clone(),
                detail: format!("answered Identify with {got:?}"),
            }),
            Err(LinkError::Timeout { .. }) if self.stats.bytes > bytes_before => {
                Err(LinkError::WrongDevice {
                    port: self.port.clone(),
                    detail: format!(
                        "{} bytes received, {} undecodable frames, no sqdm answer (wrong device or baud rate?)",
                        self.stats.bytes - bytes_before,
                        self.stats.corrupt - corrupt_before
                    ),
                })
            }
            Err(e) => Err(e),
        }
    }

    /// The active parameters.
    pub fn get_params(&mut self) -> Result<BoardParams, LinkError> {
        let r = Request::GetParams;
        match self.call(&r)? {
            Response::Params(p) => Ok(p),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Validates and applies a parameter set on the board.
    pub fn set_params(&mut self, params: BoardParams) -> Result<Applied, LinkError> {
        let r = Request::SetParams(params);
        match self.call(&r)? {
            Response::Applied(a) => Ok(a),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Sets one parameter by name ([`super::names`]: `tracker.bandwidth`,
    /// `limits.vb_max`, `law`, `stc.reference.delta_f`, …) to `value`
    /// (JSON, or a bare word for a string): get, change, set.
    pub fn set_field(&mut self, name: &str, value: &str) -> Result<Applied, LinkError> {
        let params = self.get_params()?;
        let changed = super::names::set(&params, name, value)?;
        self.set_params(changed)
    }

    fn mode_call(&mut self, r: Request) -> Result<Mode, LinkError> {
        match self.call(&r)? {
            Response::Mode(m) => Ok(m),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    fn ack_call(&mut self, r: Request) -> Result<(), LinkError> {
        match self.call(&r)? {
            Response::Ack => Ok(()),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Arm at bias `vb` (`None`: the law's operating point on the board's
    /// spectrum model).
    pub fn arm(&mut self, vb: Option<f32>) -> Result<Mode, LinkError> {
        self.mode_call(Request::Arm { vb })
    }

    /// Closes the pass being recorded (the frame ended).
    pub fn end_pass(&mut self) -> Result<(), LinkError> {
        self.ack_call(Request::EndPass)
    }

    /// Start or resume the loop.
    pub fn start(&mut self) -> Result<Mode, LinkError> {
        self.mode_call(Request::Start)
    }

    /// Relock: move the held or stopped loop to `vb` (`None`: the law's
    /// operating point on the board's model), clear its faults and start
    /// it, keeping the feedforward, the lines and the scan.
    pub fn resume(&mut self, vb: Option<f32>) -> Result<Mode, LinkError> {
        self.mode_call(Request::Resume { vb })
    }

    /// Stop (hold) the loop.
    pub fn stop(&mut self) -> Result<Mode, LinkError> {
        self.mode_call(Request::Stop)
    }

    /// Feedforward on or off.
    pub fn set_feedforward(&mut self, enabled: bool) -> Result<(), LinkError> {
        self.ack_call(Request::SetFeedforward { enabled })
    }

    /// Telemetry every `decimation`-th sample (0: off).
    pub fn subscribe(&mut self, decimation: u16) -> Result<(), LinkError> {
        self.ack_call(Request::Subscribe { decimation })
    }

    /// Zero the board's counters.
    pub fn reset_counters(&mut self) -> Result<(), LinkError> {
        self.ack_call(Request::ResetCounters)
    }

    /// Status.
    pub fn status(&mut self) -> Result<BoardStatus, LinkError> {
        let r = Request::Status;
        match self.call(&r)? {
            Response::Status(s) => Ok(s),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Starts a sweep (points arrive as events; see [`Client::sweep`]).
    pub fn start_sweep(&mut self, sweep: SweepRequest) -> Result<(), LinkError> {
        self.ack_call(Request::Sweep(sweep))
    }

    /// Sweep points from `offset`.
    pub fn get_sweep(&mut self, offset: u16) -> Result<SweepChunk, LinkError> {
        let r = Request::GetSweep { offset };
        match self.call(&r)? {
            Response::Sweep(s) => Ok(s),
            got => Err(Self::unexpected(&r, got)),
        }
    }

    /// Runs a sweep to the end (at most `limit`) and returns its points,
    /// fetched with `GetSweep` (so a lost event loses nothing).
    pub fn sweep(
        &mut self,
        sweep: SweepRequest,
        limit: Duration,
    ) -> Result<(SweepState, Vec<SweepPoint>), LinkError> {
        self.sweep_with(sweep, limit, &mut |_, _| {})
    }

    /// [`Self::sweep`], telling `progress` (points done, points in all)
    /// as the board measures.
    pub fn sweep_with(
        &mut self,
        sweep: SweepRequest,
        limit: Duration,
        progress: &mut dyn FnMut(u16, u16),
    ) -> Result<(SweepState, Vec<SweepPoint>), LinkError> {
        // A previous sweep's late events say nothing about this one: the
        // board's own sweep status decides when it is over.
        self.events
            .retain(|e| !matches!(e, Event::Sweep(_) | Event::SweepEnd(_)));
        self.start_sweep(sweep)?;
        let started = Instant::now();
        loop {
            self.poll(Duration::from_millis(20))?;
            let status = self.get_sweep(0)?.status;
            progress(status.done, status.total);
            if status.state != SweepState::Running || started.elapsed() > limit {
                break;
            }
        }
        self.events
            .retain(|e| !matches!(e, Event::Sweep(_) | Event::SweepEnd(_)));
        let mut points = Vec::new();
        let state = loop {
            let chunk = self.get_sweep(points.len() as u16)?;
            let n = chunk.points.len();
            points.extend_from_slice(&chunk.points);
            if n == 0 || points.len() >= usize::from(chunk.status.done) {
                break chunk.status.state;
            }
        };
        Ok((state, points))
    }

    /// Fetches a whole completed line (in chunks).
    pub fn get_line(&mut self, pass: u32) -> Result<Line, LinkError> {
        let mut values = Vec::new();
        let mut head: Option<LineChunk> = None;
        loop {
            let r = Request::GetLine {
                pass,
                offset: values.len() as u16,
            };
            let chunk = match self.call(&r)? {
                Response::Line(c) => c,
                got => return Err(Self::unexpected(&r, got)),
            };
            values.extend_from_slice(&chunk.values);
            let done = chunk.values.is_empty() || values.len() >= usize::from(chunk.pixels);
            head.get_or_insert(chunk);
            if done {
                break;
            }
        }
        let head = head.ok_or_else(|| LinkError::Invalid("empty line".into()))?;
        Ok(Line {
            pass: head.pass,
            direction: head.direction,
            y: head.y,
            interrupted: head.interrupted,
            values,
        })
    }
}
