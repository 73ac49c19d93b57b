//! The board's link as the firmware runs it, on the host: bytes go into
//! the receive ring one at a time (as the UART interrupt pushes them),
//! `protocol::serve` moves them into the board's `Handler` (the same
//! framing, the same handler the STM32F4 and the PIL boards run) and the
//! frames it sends are decoded as the host's client decodes them. Split
//! frames, garbage between frames, an over-long frame, a CRC error, a ring
//! overflow and a full set-up session (the board unarmed until a model is
//! pushed, then armed, started, streaming telemetry, reporting its
//! longest tick) are driven through it and every answer is checked.
#![allow(
    clippy::unwrap_used,
    clippy::expect_used,
    clippy::panic,
    clippy::indexing_slicing
)]

use sqdm_core::{Dip, PlantParams, SpectrumParams};
use sqdm_hal::drivers::ad5791::Ad5791Config;
use sqdm_hal::emulation::{ConstantMap, PlantFrontEnd, ScanGenerator, ScanParams};
use sqdm_hal::frontend::{BiasRange, LineDetector};
use sqdm_hal::protocol::{
    board, encode_frame, encode_message, serve, BoardParams, Capabilities, Channel, Core, Event,
    FrameDecoder, Handler, Header, Identity, Request, Response, RxRing, WireError, MAGIC, MAX_WIRE,
    PROTOCOL_VERSION,
};
use sqdm_hal::sample_loop::{LoopConfig, Mode, NoDeadline};

const N: usize = 32;
const L: usize = 4;
/// The receive ring of the STM32F4 board has this capacity too.
const RING: usize = 1024;

/// A board as the STM32F4 firmware builds it: the tracker, unarmed until
/// a model is pushed, with its receive ring; the microscope is sqdm-hal's
/// emulated front end so that ticks have something to read.
struct Rig {
    core: Core<f32, N, L>,
    handler: Handler<f32, N, L>,
    fe: PlantFrontEnd<ConstantMap>,
    ring: RxRing<RING>,
    /// Everything the board sent, as the host's port would read it.
    wire: Vec<u8>,
    host: FrameDecoder,
    seq: u16,
}

/// A decoded frame the board sent.
#[derive(Debug)]
enum Frame {
    Response(u16, Response),
    Event(Event),
}

fn identity() -> Identity {
    Identity::of_board::<N, L>(
        "sqdm-board",
        [0, 1, 0],
        "host test",
        Capabilities::SWEEP | Capabilities::TELEMETRY | Capabilities::LINES,
        "f32",
    )
}

fn power_up() -> BoardParams {
    let mut p = BoardParams::tracker(Dip::Negative, 100.0, 10);
    p.controller.limits.vb_min = -5.0;
    p.controller.limits.vb_max = 5.0;
    p
}

impl Rig {
    fn new() -> Self {
        let dac = *Ad5791Config::board().unwrap().scale();
        let window = BiasRange::new(-5.0, 5.0, &dac).unwrap();
        let config = LoopConfig::new(window, LineDetector::new(0.5).unwrap());
        let (core, handler) = board::<f32, N, L>(power_up(), config, 0.0, identity()).unwrap();
        let scan = ScanGenerator::new(ScanParams::new(100.0, 10, 3, 0.1), 5e-3).unwrap();
        let fe = PlantFrontEnd::new(
            &PlantParams::paper(),
            11,
            0.0,
            scan,
            ConstantMap(SpectrumParams::paper_positions()),
            window,
        )
        .unwrap();
        Self {
            core,
            handler: handler.require_model(),
            fe,
            ring: RxRing::new(),
            wire: Vec::new(),
            host: FrameDecoder::new(),
            seq: 0,
        }
    }

    /// The board's main loop once: what the firmware does after a wake-up.
    fn step(&mut self) -> usize {
        let ring = &mut self.ring;
        let wire = &mut self.wire;
        let served = serve(
            &mut self.handler,
            &mut &mut self.core,
            |buf: &mut [u8]| ring.pop_into(buf),
            &mut |frame: &[u8]| {
                wire.extend_from_slice(frame);
                true
            },
        );
        served.sent
    }

    /// Bytes arriving one at a time, the board's loop running after each
    /// (the worst split: every frame arrives in as many pieces as it has
    /// bytes).
    fn bytes_one_by_one(&mut self, bytes: &[u8]) {
        for &b in bytes {
            assert!(self.ring.push(b), "ring full");
            self.step();
        }
    }

    /// All bytes in the ring at once, then the loop until it is drained.
    fn bytes_at_once(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.ring.push(b);
        }
        while !self.ring.is_empty() {
            self.step();
        }
        self.step();
    }

    fn frame(&mut self, version: u8, request: &Request) -> Vec<u8> {
        self.seq = self.seq.wrapping_add(1);
        let mut w = [0u8; MAX_WIRE];
        let n = encode_message(
            Header {
                version,
                channel: Channel::Request,
                seq: self.seq,
            },
            request,
            &mut w,
        )
        .unwrap();
        w[..n].to_vec()
    }

    /// What the host has received since the last call, decoded.
    fn received(&mut self) -> Vec<Frame> {
        let mut out = Vec::new();
        for b in std::mem::take(&mut self.wire) {
            if let Some(r) = self.host.push(b) {
                let h = r.expect("the board sent a corrupt frame");
                match h.channel {
                    Channel::Response => out.push(Frame::Response(
                        h.seq,
                        postcard::from_bytes(self.host.payload()).unwrap(),
                    )),
                    Channel::Event => out.push(Frame::Event(
                        postcard::from_bytes(self.host.payload()).unwrap(),
                    )),
                    Channel::Request => panic!("the board sent a request"),
                }
            }
        }
        out
    }

    fn responses(&mut self) -> Vec<(u16, Response)> {
        self.received()
            .into_iter()
            .filter_map(|f| match f {
                Frame::Response(seq, r) => Some((seq, r)),
                Frame::Event(_) => None,
            })
            .collect()
    }

    /// One request byte by byte; its one answer.
    fn ask(&mut self, request: Request) -> Response {
        let f = self.frame(PROTOCOL_VERSION, &request);
        self.bytes_one_by_one(&f);
        let mut r = self.responses();
        assert_eq!(r.len(), 1, "{request:?}: {r:?}");
        let (seq, response) = r.remove(0);
        assert_eq!(seq, self.seq);
        response
    }

    fn status(&mut self) -> sqdm_hal::protocol::BoardStatus {
        match self.ask(Request::Status) {
            Response::Status(s) => s,
            other => panic!("{other:?}"),
        }
    }

    fn tick(&mut self, n: usize) {
        for _ in 0..n {
            self.core.tick(&mut self.fe, &mut NoDeadline);
        }
    }
}

#[test]
fn a_request_split_into_single_bytes_is_answered_once() {
    let mut rig = Rig::new();
    let Response::Identity(id) = rig.ask(Request::Identify) else {
        panic!("no identity")
    };
    assert_eq!((id.magic, id.protocol), (MAGIC, PROTOCOL_VERSION));
    assert_eq!(id.protocol, 9);
    assert_eq!(
        rig.ask(Request::Ping { nonce: 77 }),
        Response::Pong { nonce: 77 }
    );
    // Split at every position into two pieces, each piece a separate wake-up.
    let len = rig
        .frame(PROTOCOL_VERSION, &Request::Ping { nonce: 5 })
        .len();
    for cut in 1..len {
        let f = rig.frame(PROTOCOL_VERSION, &Request::Ping { nonce: 5 });
        rig.bytes_at_once(&f[..cut]);
        assert!(rig.responses().is_empty(), "answered a partial frame");
        rig.bytes_at_once(&f[cut..]);
        assert_eq!(
            rig.responses(),
            vec![(rig.seq, Response::Pong { nonce: 5 })]
        );
    }
    let c = rig.handler.link_counters();
    assert_eq!((c.crc_errors, c.framing_errors, c.oversize), (0, 0, 0));
}

#[test]
fn garbage_between_frames_is_counted_and_the_next_frame_answered() {
    let mut rig = Rig::new();
    let ping = |rig: &mut Rig, nonce| rig.frame(PROTOCOL_VERSION, &Request::Ping { nonce });
    let mut stream = Vec::new();
    // Line noise before the first frame: not valid COBS.
    stream.extend_from_slice(&[0x05, 0x41, 0x00]);
    let a = ping(&mut rig, 1);
    stream.extend_from_slice(&a);
    // A burst of noise that happens to be valid COBS and long enough for
    // a header and a CRC: a CRC error.
    stream.extend_from_slice(&[0x08, 0x13, 0x37, 0x42, 0x17, 0x99, 0x01, 0x02, 0x00]);
    let b = ping(&mut rig, 2);
    stream.extend_from_slice(&b);
    // A lone delimiter and one byte too short for a header.
    stream.extend_from_slice(&[0x00, 0x02, 0x09, 0x00]);
    let c = ping(&mut rig, 3);
    stream.extend_from_slice(&c);
    rig.bytes_one_by_one(&stream);
    let seq = rig.seq;
    assert_eq!(
        rig.responses(),
        vec![
            (seq - 2, Response::Pong { nonce: 1 }),
            (seq - 1, Response::Pong { nonce: 2 }),
            (seq, Response::Pong { nonce: 3 }),
        ]
    );
    let l = rig.handler.link_counters();
    assert_eq!((l.framing_errors, l.crc_errors, l.requests), (2, 1, 3));
}

#[test]
fn an_over_long_frame_is_dropped_and_counted_and_the_link_recovers() {
    let mut rig = Rig::new();
    // No delimiter for longer than any frame can be (a sender that lost
    // its framing, or a stuck line).
    let long = vec![0x5Au8; MAX_WIRE + 40];
    rig.bytes_one_by_one(&long);
    rig.bytes_one_by_one(&[0x00]);
    assert!(rig.responses().is_empty());
    assert_eq!(rig.handler.link_counters().oversize, 1);
    assert_eq!(
        rig.ask(Request::Ping { nonce: 9 }),
        Response::Pong { nonce: 9 }
    );
}

#[test]
fn a_crc_error_is_not_answered_and_the_retry_is() {
    let mut rig = Rig::new();
    let good = rig.frame(PROTOCOL_VERSION, &Request::Ping { nonce: 4 });
    // Flip a bit inside the encoded body (not a delimiter, not a COBS code
    // byte: the first byte is the code, the frame's last is the delimiter).
    let mut bad = good.clone();
    bad[3] ^= 0x10;
    assert_ne!(bad[3], 0);
    rig.bytes_one_by_one(&bad);
    assert!(rig.responses().is_empty());
    assert_eq!(rig.handler.link_counters().crc_errors, 1);
    // The host's retry with the same seq is answered.
    rig.bytes_one_by_one(&good);
    assert_eq!(
        rig.responses(),
        vec![(rig.seq, Response::Pong { nonce: 4 })]
    );
    // Another protocol version: the typed error, with the seq.
    let old = rig.frame(2, &Request::Status);
    rig.bytes_one_by_one(&old);
    assert_eq!(
        rig.responses(),
        vec![(
            rig.seq,
            Response::Error(WireError::VersionMismatch {
                board: PROTOCOL_VERSION,
                host: 2
            })
        )]
    );
    // A CRC-valid frame whose payload is no request.
    let mut w = [0u8; MAX_WIRE];
    let header = Header {
        version: PROTOCOL_VERSION,
        channel: Channel::Request,
        seq: 700,
    };
    let n = encode_frame(header, &[200, 1], &mut w).unwrap();
    rig.bytes_one_by_one(&w[..n]);
    assert_eq!(
        rig.responses(),
        vec![(700, Response::Error(WireError::UnknownRequest))]
    );
}

#[test]
fn back_to_back_frames_in_one_read_are_answered_in_order() {
    let mut rig = Rig::new();
    let mut stream = Vec::new();
    for nonce in 0..6 {
        let f = rig.frame(PROTOCOL_VERSION, &Request::Ping { nonce });
        stream.extend_from_slice(&f);
    }
    rig.bytes_at_once(&stream);
    let r = rig.responses();
    let first = rig.seq - 5;
    let want: Vec<_> = (0..6)
        .map(|nonce| (first + nonce as u16, Response::Pong { nonce }))
        .collect();
    assert_eq!(r, want);
}

#[test]
fn a_full_ring_drops_and_counts_and_the_link_resynchronises() {
    let mut rig = Rig::new();
    let ping = |rig: &mut Rig| rig.frame(PROTOCOL_VERSION, &Request::Ping { nonce: 1 });
    let len = ping(&mut rig).len();
    // The link stalls while more than the ring holds arrives: the
    // interrupt drops what does not fit and never waits.
    let mut first = Vec::new();
    while first.len() <= RING + 100 {
        let f = ping(&mut rig);
        first.extend_from_slice(&f);
    }
    let dropped = first.iter().filter(|&&b| !rig.ring.push(b)).count() as u32;
    assert_eq!(dropped, (first.len() - RING) as u32);
    assert_eq!(rig.ring.dropped(), dropped);
    while !rig.ring.is_empty() {
        rig.step();
    }
    // Then the link keeps up again.
    let mut second = Vec::new();
    for _ in 0..5 {
        let f = ping(&mut rig);
        second.extend_from_slice(&f);
    }
    rig.bytes_one_by_one(&second);
    // The frames wholly in the ring are answered; the one cut by the
    // overflow runs into the next frame, and the two fail as one (counted);
    // the decoder resynchronises at that frame's delimiter.
    assert_eq!(rig.responses().len(), RING / len + 4);
    let l = rig.handler.link_counters();
    assert_eq!(l.crc_errors + l.framing_errors + l.oversize, 1, "{l:?}");
    assert_eq!(
        rig.ask(Request::Ping { nonce: 2 }),
        Response::Pong { nonce: 2 }
    );
}

#[test]
fn a_session_unarmed_until_a_model_is_pushed_then_streaming() {
    let mut rig = Rig::new();
    // Power-up: unarmed, the DAC at 0 V, Arm and Start refused.
    let st = rig.status();
    assert!(st.model_required);
    assert_eq!(st.mode, Mode::Idle);
    assert_eq!(st.dac_v, 0.0);
    assert_eq!(st.tick_cycles_max, None);
    assert_eq!(
        rig.ask(Request::Arm { vb: None }),
        Response::Error(WireError::ModelRequired)
    );
    assert_eq!(
        rig.ask(Request::Start),
        Response::Error(WireError::ModelRequired)
    );
    rig.tick(20);
    assert_eq!(rig.status().dac_v, 0.0, "an unarmed board wrote the DAC");
    // The host pushes its fitted model (here the paper's, as a fit of the
    // emulated plant would give it), arms at the law's operating point
    // and starts; a SetParams is the largest request, byte by byte.
    let params = power_up();
    assert!(matches!(
        rig.ask(Request::SetParams(params)),
        Response::Applied(_)
    ));
    assert_eq!(
        rig.ask(Request::Arm { vb: None }),
        Response::Mode(Mode::Idle)
    );
    rig.tick(1);
    let op = params.operating_point().unwrap().bias;
    assert!((rig.status().dac_v - op).abs() < 1e-4);
    assert_eq!(rig.ask(Request::Start), Response::Mode(Mode::Running));
    assert_eq!(rig.ask(Request::Subscribe { decimation: 1 }), Response::Ack);
    // The board's timer handler measures each tick and records it.
    for (i, cycles) in [2100u32, 4800, 2300]
        .into_iter()
        .cycle()
        .take(30)
        .enumerate()
    {
        rig.tick(1);
        rig.core.record_tick_cycles(cycles + i as u32);
    }
    // The 30 samples arrive as telemetry events (≤ 12 per frame), in
    // order, none dropped; the pass the scan completed is announced.
    while rig.step() > 0 {}
    let mut ticks = Vec::new();
    let mut lines = 0;
    for f in rig.received() {
        match f {
            Frame::Event(Event::Telemetry { dropped, samples }) => {
                assert_eq!(dropped, 0);
                assert!(samples.len() <= 12);
                ticks.extend(samples.iter().map(|s| s.tick));
            }
            Frame::Event(Event::LineDone { .. }) => lines += 1,
            other => panic!("{other:?}"),
        }
    }
    assert_eq!(ticks.len(), 30);
    assert!(ticks.windows(2).all(|w| w[1] == w[0] + 1), "{ticks:?}");
    assert_eq!(lines, 1);
    let st = rig.status();
    assert_eq!(st.mode, Mode::Running);
    assert_eq!(st.tick_cycles_max, Some(4800 + 28));
    assert_eq!(st.telemetry.dropped, 0);
    assert_eq!(st.telemetry.sent, 30);
    let l = st.link;
    assert_eq!(
        (l.crc_errors, l.framing_errors, l.oversize, l.unknown),
        (0, 0, 0, 0)
    );
}
