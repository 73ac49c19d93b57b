//! Protocol tests: the frame decoder fuzzed (proptest; the case count is
//! `SQDM_FUZZ_CASES`, default 2 000, CI runs 100 000), corruption of valid
//! frames, and the board handler against an emulated microscope.
#![allow(clippy::unwrap_used, clippy::float_cmp, clippy::indexing_slicing)]

extern crate std;

use std::vec::Vec;

use proptest::prelude::*;
use sqdm_core::{Dip, EscParams, FeedbackParams, Problem, SpectrumParams, StcParams};

use super::*;
use crate::emulation::{ConstantMap, PlantFrontEnd, ScanGenerator, ScanParams};
use crate::frontend::{BiasRange, LineDetector};
use crate::sample_loop::{ConverterFault, Events, HoldReason, LoopConfig, Mode, NoDeadline};

fn cases() -> u32 {
    std::env::var("SQDM_FUZZ_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(2_000)
}

fn frames_of(bytes: &[u8]) -> Vec<(Result<Header, FrameError>, Vec<u8>)> {
    let mut d = FrameDecoder::new();
    let mut out = Vec::new();
    for &b in bytes {
        if let Some(r) = d.push(b) {
            let p = if r.is_ok() {
                d.payload().to_vec()
            } else {
                Vec::new()
            };
            out.push((r, p));
        }
    }
    out
}

fn wire(channel: Channel, seq: u16, payload: &[u8]) -> Vec<u8> {
    let mut w = [0u8; MAX_WIRE];
    let n = encode_frame(
        Header {
            version: PROTOCOL_VERSION,
            channel,
            seq,
        },
        payload,
        &mut w,
    )
    .unwrap();
    w[..n].to_vec()
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    /// The fuzz target: any byte stream. Never panics; whatever it accepts
    /// is bounded and re-encodes to the same bytes.
    #[test]
    fn decoder_accepts_any_bytes(bytes in proptest::collection::vec(any::<u8>(), 0..1500)) {
        for (r, payload) in frames_of(&bytes) {
            if let Ok(h) = r {
                prop_assert!(payload.len() <= MAX_PAYLOAD);
                let again = wire(h.channel, h.seq, &payload);
                let back = frames_of(&again);
                prop_assert_eq!(back.len(), 1);
                prop_assert_eq!(&back[0].1, &payload);
            }
        }
    }

    /// A valid frame corrupted by 1–3 bit flips, a truncation or a dropped
    /// byte is never accepted as a different frame, and the clean frame
    /// after it is always decoded (resynchronisation).
    #[test]
    fn corruption_is_detected_and_the_next_frame_survives(
        payload in proptest::collection::vec(any::<u8>(), 0..MAX_PAYLOAD),
        seq in any::<u16>(),
        kind in 0u8..3,
        flips in proptest::collection::vec((any::<usize>(), 0u8..8), 1..4),
        cut in any::<usize>(),
    ) {
        let good = wire(Channel::Request, seq, &payload);
        let body = good.len() - 1; // without the delimiter
        let mut bad = good.clone();
        match kind {
            0 => {
                // Distinct bits, inside the encoded body.
                let mut seen = Vec::new();
                for (pos, bit) in flips {
                    let key = (pos % body, bit);
                    if !seen.contains(&key) {
                        seen.push(key);
                        bad[key.0] ^= 1 << key.1;
                    }
                }
            }
            1 => {
                bad.truncate(cut % body);
                bad.push(0);
            }
            _ => {
                bad.remove(cut % body);
            }
        }
        let next = wire(Channel::Request, seq.wrapping_add(1), b"next");
        let mut stream = bad.clone();
        stream.push(0); // the sender's leading delimiter
        stream.extend_from_slice(&next);
        let frames = frames_of(&stream);
        let accepted: Vec<_> = frames.iter().filter(|(r, _)| r.is_ok()).collect();
        let last = accepted.last().unwrap();
        prop_assert_eq!(last.0.unwrap().seq, seq.wrapping_add(1));
        prop_assert_eq!(&last.1, &b"next".to_vec());
        for (r, p) in &accepted[..accepted.len() - 1] {
            // Only the original frame itself may come through (a flip
            // that cancels out cannot happen with distinct bits, but a
            // flipped delimiter can leave the frame intact before it).
            let h = r.unwrap();
            prop_assert_eq!(h.seq, seq);
            prop_assert_eq!(p, &payload);
        }
    }

    /// Random bytes and random valid-CRC payloads into a running board:
    /// no panic, every request answered or counted, the loop keeps its
    /// mode and Vb stays inside the clamp.
    #[test]
    fn handler_survives_garbage(
        chunks in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..300), 1..6),
        payloads in proptest::collection::vec(proptest::collection::vec(any::<u8>(), 0..64), 0..6),
    ) {
        let mut b = TestBoard::new();
        b.request(Request::Start);
        b.run(50);
        let before = b.core.sample_loop().mode();
        for c in &chunks {
            b.feed(c);
            b.run(3);
        }
        for p in &payloads {
            // A random payload that happens to be a valid request is no garbage.
            if matches!(postcard::take_from_bytes::<Request>(p), Ok((_, []))) {
                continue;
            }
            let w = wire(Channel::Request, 9, p);
            b.feed(&w);
            b.run(3);
        }
        prop_assert_eq!(b.core.sample_loop().mode(), before);
        let vb = b.core.sample_loop().vb();
        prop_assert!((-3.0..=1.0).contains(&vb), "vb {}", vb);
        // The link still works.
        prop_assert_eq!(b.request(Request::Ping { nonce: 5 }), Response::Pong { nonce: 5 });
    }
}

const N: usize = 32;
const L: usize = 8;

struct TestBoard {
    core: Core<f32, N, L>,
    handler: Handler<f32, N, L>,
    fe: PlantFrontEnd<ConstantMap>,
    out: Vec<u8>,
    seq: u16,
}

pub(crate) fn identity() -> Identity {
    Identity::of_board::<N, L>(
        "sqdm-test",
        [0, 1, 0],
        "unit test",
        Capabilities::SWEEP | Capabilities::TELEMETRY | Capabilities::LINES,
        "f32",
    )
}

fn stc(p: &BoardParams) -> StcParams {
    match p.controller.feedback {
        FeedbackParams::Stc(s) => s,
        other => panic!("not STC: {other:?}"),
    }
}

fn with_stc(mut p: BoardParams, f: impl FnOnce(&mut StcParams)) -> BoardParams {
    let mut s = stc(&p);
    f(&mut s);
    p.controller.feedback = FeedbackParams::Stc(s);
    p
}

fn params() -> BoardParams {
    let mut p = BoardParams::new(
        Dip::Negative,
        FeedbackParams::Stc(StcParams::paper(Dip::Negative)),
        100.0,
        10,
    );
    p.controller.limits.vb_min = -3.0;
    p.controller.limits.vb_max = 1.0;
    p
}

impl TestBoard {
    fn new() -> Self {
        Self::with_identity(identity())
    }

    fn with_identity(id: Identity) -> Self {
        let dac = *crate::drivers::ad5791::Ad5791Config::board()
            .unwrap()
            .scale();
        let window = BiasRange::new(-5.0, 5.0, &dac).unwrap();
        let config = LoopConfig::new(window, LineDetector::new(0.5).unwrap());
        let dips = SpectrumParams::paper_positions();
        let vb0 = -1.1;
        let (core, handler) = board::<f32, N, L>(params(), config, vb0, id).unwrap();
        let scan = ScanGenerator::new(ScanParams::new(100.0, 10, 3, 0.1), 5e-3).unwrap();
        let fe = PlantFrontEnd::new(
            &sqdm_core::PlantParams::paper(),
            7,
            vb0,
            scan,
            ConstantMap(dips),
            window,
        )
        .unwrap();
        Self {
            core,
            handler,
            fe,
            out: Vec::new(),
            seq: 0,
        }
    }

    fn feed(&mut self, bytes: &[u8]) {
        let out = &mut self.out;
        self.handler
            .receive(bytes, &mut self.core, &mut |f: &[u8]| {
                out.extend_from_slice(f);
                true
            });
    }

    fn run(&mut self, ticks: usize) {
        for _ in 0..ticks {
            self.core.tick(&mut self.fe, &mut NoDeadline);
        }
    }

    fn request(&mut self, r: Request) -> Response {
        self.seq = self.seq.wrapping_add(1);
        let mut w = [0u8; MAX_WIRE];
        let n = encode_message(
            Header {
                version: PROTOCOL_VERSION,
                channel: Channel::Request,
                seq: self.seq,
            },
            &r,
            &mut w,
        )
        .unwrap();
        self.out.clear();
        // Lead with a delimiter, as the host does: it ends any garbage.
        self.feed(&[0]);
        self.feed(&w[..n]);
        let frames = frames_of(&self.out);
        let (h, p) = frames
            .iter()
            .find(
                |(h, _)| matches!(h, Ok(h) if h.channel == Channel::Response && h.seq == self.seq),
            )
            .expect("no response");
        assert!(h.is_ok());
        postcard::from_bytes(p).unwrap()
    }

    fn events(&mut self) -> Vec<Event> {
        self.out.clear();
        let out = &mut self.out;
        while self.handler.poll(&mut self.core, &mut |f: &[u8]| {
            out.extend_from_slice(f);
            true
        }) > 0
        {}
        frames_of(&self.out)
            .into_iter()
            .filter(|(h, _)| matches!(h, Ok(h) if h.channel == Channel::Event))
            .map(|(_, p)| postcard::from_bytes(&p).unwrap())
            .collect()
    }
}

#[test]
fn every_request_is_answered() {
    let mut b = TestBoard::new();
    assert_eq!(
        b.request(Request::Ping { nonce: 1 }),
        Response::Pong { nonce: 1 }
    );
    let Response::Identity(id) = b.request(Request::Identify) else {
        panic!()
    };
    assert_eq!(id.magic, MAGIC);
    assert_eq!(b.request(Request::GetParams), Response::Params(params()));
    let p = with_stc(params(), |s| s.gain = 0.05);
    assert!(matches!(
        b.request(Request::SetParams(p)),
        Response::Applied(_)
    ));
    assert_eq!(b.request(Request::GetParams), Response::Params(p));
    assert_eq!(b.core.sample_loop().controller().params(), &p.controller);
    let mut esc = p;
    esc.controller.feedback = FeedbackParams::Esc(EscParams::paper(Dip::Negative));
    assert!(matches!(
        b.request(Request::SetParams(esc)),
        Response::Applied(_)
    ));
    assert_eq!(
        b.request(Request::Arm { vb: Some(-1.2) }),
        Response::Mode(Mode::Idle)
    );
    b.run(2);
    assert_eq!(b.fe.applied_bias(), -1.2);
    assert_eq!(b.request(Request::Start), Response::Mode(Mode::Running));
    assert_eq!(
        b.request(Request::SetFeedforward { enabled: true }),
        Response::Ack
    );
    assert_eq!(
        b.request(Request::Subscribe { decimation: 2 }),
        Response::Ack
    );
    b.run(40);
    let ev = b.events();
    let samples: usize = ev
        .iter()
        .map(|e| match e {
            Event::Telemetry { samples, .. } => samples.len(),
            _ => 0,
        })
        .sum();
    assert_eq!(samples, 20);
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(st.mode, Mode::Running);
    assert!(st.feedforward);
    assert_eq!(st.telemetry.sent, 20);
    assert_eq!(st.link.requests, 11);
    assert!(matches!(
        b.request(Request::Stop),
        Response::Mode(Mode::SafeHold(HoldReason::Commanded))
    ));
    // Some passes of 20 samples are complete, the current one is not.
    let completed = st.lines.completed;
    assert!(completed >= 1);
    assert!(matches!(
        b.request(Request::GetLine { pass: 0, offset: 0 }),
        Response::Line(_)
    ));
    assert_eq!(
        b.request(Request::GetLine {
            pass: completed,
            offset: 0
        }),
        Response::Error(WireError::LineUnavailable {
            pass: completed,
            oldest: 0,
            completed
        })
    );
    assert!(matches!(
        b.request(Request::GetSweep { offset: 0 }),
        Response::Sweep(_)
    ));
    assert_eq!(b.request(Request::AbortSweep), Response::Ack);
    assert_eq!(b.request(Request::ResetCounters), Response::Ack);
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(st.counters.ticks, 0);
    assert_eq!(st.link.requests, 1);
}

#[test]
fn a_rejected_set_names_the_field_and_leaves_the_loop_alone() {
    let mut b = TestBoard::new();
    b.request(Request::Start);
    b.run(100);
    let active = *b.core.sample_loop().controller().params();
    let mut p = params();
    p.controller.feedback = FeedbackParams::Esc(EscParams {
        dither_amplitude: 2.0,
        ..EscParams::paper(Dip::Negative)
    });
    let r = b.request(Request::SetParams(p));
    let Response::Error(WireError::Param {
        field,
        value,
        problem,
    }) = r
    else {
        panic!("{r:?}")
    };
    assert_eq!(field.as_str(), "esc.dither_amplitude");
    assert_eq!(value, 2.0);
    assert_eq!(
        problem,
        Problem::OutOfRange {
            min: 1e-6,
            max: 1.0
        }
    );
    // Gain of the wrong sign for the negative dip's inner slope.
    let p = with_stc(params(), |s| s.gain = -0.04);
    let Response::Error(WireError::Param { field, problem, .. }) = b.request(Request::SetParams(p))
    else {
        panic!()
    };
    assert_eq!(
        (field.as_str(), problem),
        ("stc.gain", Problem::WrongGainSign)
    );
    // A clamp that excludes the running bias: the loop's own check.
    let mut p = params();
    p.controller.limits.vb_min = 0.0;
    assert!(matches!(
        b.request(Request::SetParams(p)),
        Response::Error(WireError::BiasOutsideClamp { .. })
    ));
    // Ts while running.
    let mut p = params();
    p.controller.ts = 1e-3;
    assert!(matches!(
        b.request(Request::SetParams(p)),
        Response::Error(WireError::SamplePeriodChanged { .. })
    ));
    assert_eq!(*b.core.sample_loop().controller().params(), active);
    assert_eq!(b.core.sample_loop().mode(), Mode::Running);
    assert_eq!(b.request(Request::GetParams), Response::Params(params()));
    // Out-of-range requests of other kinds.
    assert_eq!(
        b.request(Request::Arm { vb: Some(0.0) }),
        Response::Error(WireError::NotWhileRunning)
    );
    let r = b.request(Request::Sweep(SweepRequest {
        from: -2.0,
        to: 0.0,
        points: 10,
        settle: 0,
        average: 1,
    }));
    assert_eq!(r, Response::Error(WireError::NotWhileRunning));
    b.request(Request::Stop);
    let r = b.request(Request::Sweep(SweepRequest {
        from: -9.0,
        to: 0.0,
        points: 10,
        settle: 0,
        average: 1,
    }));
    assert!(
        matches!(r, Response::Error(WireError::Param { ref field, .. }) if field.as_str() == "sweep.from")
    );
    let r = b.request(Request::Arm { vb: Some(7.0) });
    assert!(
        matches!(r, Response::Error(WireError::Param { ref field, .. }) if field.as_str() == "vb")
    );
    // Ts while stopped is accepted and rebuilds the loop in Idle.
    let mut p = params();
    p.controller.ts = 1e-3;
    let Response::Applied(a) = b.request(Request::SetParams(p)) else {
        panic!()
    };
    assert!(a.ts_changed);
    assert_eq!(b.core.ts(), 1e-3);
    assert_eq!(b.core.sample_loop().mode(), Mode::Idle);
}

#[test]
fn the_tracker_and_its_model_travel_whole_and_are_validated_by_name() {
    let mut b = TestBoard::new();
    let mut p = BoardParams::tracker(Dip::Negative, 100.0, 10);
    p.controller.limits = params().controller.limits;
    // A fitted model that differs from Tab. I: the board builds on it.
    p.model.spectrum.c1 = -1.25;
    p.model.dips.v_neg = -1.31;
    assert!(matches!(
        b.request(Request::SetParams(p)),
        Response::Applied(_)
    ));
    assert_eq!(b.request(Request::GetParams), Response::Params(p));
    let active = b.core.sample_loop().controller();
    assert_eq!(active.params(), &p.controller);
    assert_eq!(active.feedback().name(), "tracker");
    // Arm without a bias: the tracker's operating point on the pushed
    // model, the one core function every tool uses.
    let expected = p.operating_point().unwrap().bias;
    assert_eq!(
        b.request(Request::Arm { vb: None }),
        Response::Mode(Mode::Idle)
    );
    assert_eq!(b.core.sample_loop().vb(), expected);
    let sqdm_core::ImageReference::DipParameter { offset } = p.operating_point().unwrap().image
    else {
        panic!("the tracker images the dip parameter")
    };
    assert_eq!(expected, -1.31 + offset);
    // A tracker parameter out of range: refused by name, nothing changed.
    let mut bad = p;
    let FeedbackParams::Tracker(mut t) = bad.controller.feedback else {
        panic!()
    };
    t.bandwidth = 1e6;
    bad.controller.feedback = FeedbackParams::Tracker(t);
    let r = b.request(Request::SetParams(bad));
    assert!(
        matches!(&r, Response::Error(WireError::Param { field, .. }) if field.as_str() == "tracker.bandwidth"),
        "{r:?}"
    );
    // A model the law cannot stand on: refused naming the model's field.
    let mut bad = p;
    bad.model.spectrum.w_neg = -0.01;
    let r = b.request(Request::SetParams(bad));
    assert!(
        matches!(&r, Response::Error(WireError::Param { field, .. }) if field.starts_with("spectrum.")),
        "{r:?}"
    );
    assert_eq!(b.request(Request::GetParams), Response::Params(p));
}

#[test]
fn a_law_switch_starts_the_new_law_afresh_without_a_jump() {
    let mut b = TestBoard::new();
    b.request(Request::Start);
    b.run(200);
    let before = b.core.sample_loop().vb();
    let mut p = BoardParams::tracker(Dip::Negative, 100.0, 10);
    p.controller.limits = params().controller.limits;
    let Response::Applied(a) = b.request(Request::SetParams(p)) else {
        panic!()
    };
    assert!(a.feedback_restarted);
    assert!(matches!(
        b.core.sample_loop().state().feedback(),
        sqdm_core::FeedbackState::Fresh
    ));
    b.run(1);
    assert!(matches!(
        b.core.sample_loop().state().feedback(),
        sqdm_core::FeedbackState::Tracker(_)
    ));
    // Bumpless: one sample later the bias has moved by at most a slew step.
    let after = b.core.sample_loop().vb();
    assert!(
        (after - before).abs() <= 5.0 * 5e-3 + 1e-6,
        "{before} -> {after}"
    );
}

#[test]
fn a_board_that_needs_a_model_refuses_to_arm_until_one_is_pushed() {
    let mut b = TestBoard::new();
    b.handler = b.handler.clone().require_model();
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert!(st.model_required);
    assert_eq!(
        b.request(Request::Arm { vb: None }),
        Response::Error(WireError::ModelRequired)
    );
    assert_eq!(
        b.request(Request::Start),
        Response::Error(WireError::ModelRequired)
    );
    assert!(matches!(
        b.request(Request::SetParams(params())),
        Response::Applied(_)
    ));
    assert_eq!(
        b.request(Request::Arm { vb: None }),
        Response::Mode(Mode::Idle)
    );
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert!(!st.model_required);
}

#[test]
fn older_hosts_get_the_typed_version_mismatch() {
    // A version-1 frame (the protocol before the tracker went on the
    // wire), a version-2 frame (before `BoardStatus::tick_cycles_max`) and
    // a version-3 frame (before `Resume` and `LineChunk::interrupted`) and
    // a version-4 frame (before the tracker's `adaptive` bandwidth) and a
    // version-5 frame (before the interleaved scan: `BoardParams::
    // interleave`, `BoardStatus::dip`, `Mode::Switching`) and a
    // version-7 frame (before `BoardStatus::predictor`) and a version-8
    // frame (before `Counters::late_turns`): their payloads would be
    // misread, so the board answers with the typed error and changes
    // nothing.
    let mut b = TestBoard::new();
    for (seq, version) in [
        (9u16, 1u8),
        (10, 2),
        (11, 3),
        (12, 4),
        (13, 5),
        (14, 7),
        (15, 8),
    ] {
        let mut w = [0u8; MAX_WIRE];
        let n = encode_message(
            Header {
                version,
                channel: Channel::Request,
                seq,
            },
            &Request::GetParams,
            &mut w,
        )
        .unwrap();
        b.out.clear();
        b.feed(&w[..n]);
        let frames = frames_of(&b.out);
        let (h, payload) = &frames[0];
        assert_eq!(h.unwrap().seq, seq);
        let r: Response = postcard::from_bytes(payload).unwrap();
        assert_eq!(
            r,
            Response::Error(WireError::VersionMismatch {
                board: PROTOCOL_VERSION,
                host: version
            })
        );
    }
    assert_eq!(PROTOCOL_VERSION, 9);
    assert_eq!(b.handler.link_counters().version_mismatch, 7);
}

#[test]
fn the_tick_cycles_are_reported_only_by_a_board_that_measures_them() {
    let mut b = TestBoard::new();
    let status = |b: &mut TestBoard| match b.request(Request::Status) {
        Response::Status(s) => s,
        other => panic!("{other:?}"),
    };
    // The test board, like the emulated and the QEMU boards, has no
    // cycle counter.
    assert_eq!(status(&mut b).tick_cycles_max, None);
    for cycles in [1200, 5300, 800] {
        b.run(1);
        b.core.record_tick_cycles(cycles);
    }
    assert_eq!(status(&mut b).tick_cycles_max, Some(5300));
    // ResetCounters starts a new worst case; a measuring board keeps
    // saying it measures.
    assert_eq!(b.request(Request::ResetCounters), Response::Ack);
    assert_eq!(status(&mut b).tick_cycles_max, Some(0));
    b.core.record_tick_cycles(900);
    assert_eq!(status(&mut b).tick_cycles_max, Some(900));
}

#[test]
fn sweep_measures_the_spectrum_and_returns_the_bias() {
    let mut b = TestBoard::new();
    let vb = b.core.sample_loop().vb();
    let req = SweepRequest {
        from: -2.0,
        to: 0.0,
        points: 21,
        settle: 100,
        average: 20,
    };
    assert_eq!(b.request(Request::Sweep(req)), Response::Ack);
    assert_eq!(
        b.request(Request::Start),
        Response::Error(WireError::SweepRunning)
    );
    b.run(21 * 120 + 5);
    let ev = b.events();
    let points: Vec<SweepPoint> = ev
        .iter()
        .filter_map(|e| match e {
            Event::Sweep(p) => Some(*p),
            _ => None,
        })
        .collect();
    assert_eq!(points.len(), 21);
    assert!(matches!(ev.last(), Some(Event::SweepEnd(s)) if s.state == SweepState::Done));
    let spectrum = sqdm_core::Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    for (i, p) in points.iter().enumerate() {
        assert_eq!(p.index as usize, i);
        assert!((p.vb - (-2.0 + 0.1 * i as f32)).abs() < 1e-5);
        // 100 samples = 0.5 s = 5 PLL time constants settled; 20-sample
        // mean of σ = 30 mHz noise: 4σ ≈ 27 mHz, plus e⁻⁵ of a step.
        let truth = spectrum.delta_f(p.vb, dips);
        assert!(
            (p.delta_f - truth).abs() < 0.06,
            "{i}: {} vs {truth}",
            p.delta_f
        );
    }
    let Response::Sweep(chunk) = b.request(Request::GetSweep { offset: 16 }) else {
        panic!()
    };
    assert_eq!(chunk.points.len(), 5);
    assert_eq!(chunk.points[0], points[16]);
    b.run(1);
    assert_eq!(b.fe.applied_bias(), vb);
}

#[test]
fn lines_are_recorded_and_fetched() {
    let mut b = TestBoard::new();
    b.request(Request::Start);
    // 3 lines × 2 passes × 20 samples.
    b.run(6 * 20);
    b.core.end_pass();
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(st.lines.completed, 6);
    let Response::Line(line) = b.request(Request::GetLine { pass: 1, offset: 0 }) else {
        panic!()
    };
    assert_eq!(line.pixels, 10);
    assert_eq!(line.direction, sqdm_core::Direction::Backward);
    assert!(line.values.iter().all(|v| (-3.0..=1.0).contains(v)));
    let Response::Line(part) = b.request(Request::GetLine { pass: 1, offset: 8 }) else {
        panic!()
    };
    assert_eq!(&part.values[..], &line.values[8..]);
    let ev = b.events();
    assert_eq!(
        ev.iter()
            .filter(|e| matches!(e, Event::LineDone { .. }))
            .count(),
        6
    );
}

#[test]
fn telemetry_drops_are_counted_not_waited_for() {
    let mut b = TestBoard::new();
    b.request(Request::Subscribe { decimation: 1 });
    b.run(TELEMETRY_RING + 100);
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(st.telemetry.dropped, 100);
    assert_eq!(st.telemetry.queued as usize, TELEMETRY_RING);
    let ev = b.events();
    let mut ticks = Vec::new();
    for e in ev {
        if let Event::Telemetry { dropped, samples } = e {
            assert_eq!(dropped, 100);
            ticks.extend(samples.iter().map(|s| s.tick));
        }
    }
    // The oldest samples were kept, in order, the newest dropped.
    assert_eq!(ticks, (0..TELEMETRY_RING as u32).collect::<Vec<_>>());
}

#[test]
fn unknown_version_and_corrupt_frames_are_typed_or_counted() {
    let mut b = TestBoard::new();
    // Unknown request variant (index 200).
    b.out.clear();
    b.feed(&wire(Channel::Request, 3, &[200, 1]));
    let f = frames_of(&b.out);
    assert_eq!(
        postcard::from_bytes::<Response>(&f[0].1).unwrap(),
        Response::Error(WireError::UnknownRequest)
    );
    // Trailing bytes after a valid request.
    b.out.clear();
    b.feed(&wire(Channel::Request, 4, &[0, 7, 99]));
    let f = frames_of(&b.out);
    assert_eq!(
        postcard::from_bytes::<Response>(&f[0].1).unwrap(),
        Response::Error(WireError::UnknownRequest)
    );
    // Another protocol version (a newer one): answered with the seq.
    let newer = PROTOCOL_VERSION + 1;
    let body = [newer, 1, 5, 0, 0, 7];
    let mut raw = body.to_vec();
    raw.extend_from_slice(&crc16(&body).to_le_bytes());
    let mut enc = [0u8; 32];
    let n = cobs_encode(&raw, &mut enc).unwrap();
    let mut w = enc[..n].to_vec();
    w.push(0);
    b.out.clear();
    b.feed(&w);
    let f = frames_of(&b.out);
    assert_eq!(f[0].0.unwrap().seq, 5);
    assert_eq!(
        postcard::from_bytes::<Response>(&f[0].1).unwrap(),
        Response::Error(WireError::VersionMismatch {
            board: PROTOCOL_VERSION,
            host: newer
        })
    );
    // Wrong CRC, oversize, a response-channel frame: counted, not answered.
    let mut bad = wire(Channel::Request, 6, &[0, 7]);
    bad[2] ^= 0x10;
    b.out.clear();
    b.feed(&bad);
    b.feed(&[0x33; MAX_WIRE + 10]);
    b.feed(&[0]);
    b.feed(&wire(Channel::Response, 7, &[0, 7]));
    assert!(b.out.is_empty());
    let c = b.handler.link_counters();
    assert_eq!(
        (c.crc_errors, c.oversize, c.unknown, c.version_mismatch),
        (1, 1, 3, 1)
    );
}

// ---- processor in the loop ---------------------------------------------------

fn pil_board() -> TestBoard {
    let mut id = identity();
    id.capabilities |= Capabilities::PIL;
    TestBoard::with_identity(id)
}

#[test]
fn pil_samples_run_the_loop_the_front_end_runs() {
    use crate::emulation::Injection;
    use crate::frontend::BiasOutput;
    // Reference: sqdm-hal's SampleLoop directly on the emulated microscope.
    let reference_board = TestBoard::new();
    let mut fe_ref = reference_board.fe.clone();
    let controller = reference_board.handler.build(&params()).unwrap();
    let config = *reference_board.core.sample_loop().config();
    let mut sl = crate::sample_loop::SampleLoop::<f32, N>::new(controller, -1.1, config).unwrap();
    sl.resume();
    sl.set_feedforward(true);

    // PIL: the same microscope on the host side of the link, the loop in
    // the board's Core behind the Handler.
    let mut b = pil_board();
    let mut fe = b.fe.clone();
    assert_eq!(b.request(Request::Start), Response::Mode(Mode::Running));
    assert_eq!(
        b.request(Request::SetFeedforward { enabled: true }),
        Response::Ack
    );
    let mut passes = 0;
    for k in 0..240u32 {
        if k == 100 {
            // A failed Δf read: both loops hold with the same reason.
            fe.inject(Injection::DeltaFBusError);
            fe_ref.inject(Injection::DeltaFBusError);
        }
        if k == 110 {
            sl.resume();
            assert_eq!(b.request(Request::Start), Response::Mode(Mode::Running));
        }
        let r = sl.tick(&mut fe_ref, &mut NoDeadline);
        let sample = PilSample::read(&mut fe, k);
        let Response::PilBias(bias) = b.request(Request::PilSample(sample)) else {
            panic!("no PilBias at tick {k}")
        };
        assert_eq!(bias.tick, k);
        assert_eq!(bias.vb.to_bits(), r.vb.to_bits(), "vb at tick {k}");
        assert_eq!(bias.wrote, r.events.has(Events::WROTE), "write at tick {k}");
        assert_eq!(
            bias.state,
            StateCode::of(r.mode, false),
            "state at tick {k}"
        );
        assert_eq!(bias.passes, r.passes);
        if bias.wrote {
            let applied = fe.write_bias(bias.vb_mod).unwrap();
            assert_eq!(applied.to_bits(), r.vb_mod.to_bits(), "bias at tick {k}");
        }
        assert_eq!(fe.applied_bias().to_bits(), fe_ref.applied_bias().to_bits());
        passes = bias.passes;
    }
    // 3 lines forward and back: 6 passes, the frame ends within the run.
    assert_eq!(passes, 6);
    assert_eq!(sl.counters().delta_f_errors, 1);
    assert_eq!(b.core.sample_loop().counters().delta_f_errors, 1);
    assert_eq!(b.core.sample_loop().counters().holds, 1);

    // A retry of the last sample is answered again without a tick.
    let ticks = b.core.ticks();
    let again = PilSample::read(&mut fe.clone(), 239);
    let Response::PilBias(bias) = b.request(Request::PilSample(again)) else {
        panic!()
    };
    assert_eq!(bias.tick, 239);
    assert_eq!(b.core.ticks(), ticks);
}

#[test]
fn pil_flags_are_the_converter_errors_and_boards_without_pil_refuse() {
    let sample = PilSample {
        tick: 0,
        delta_f: 0.0,
        x: 0.0,
        y: 0.0,
        flags: 0,
    };
    let mut plain = TestBoard::new();
    assert_eq!(
        plain.request(Request::PilSample(sample)),
        Response::Error(WireError::UnknownRequest)
    );
    assert_eq!(plain.core.ticks(), 0);

    for (flags, fault) in [
        (PilSample::DELTA_F_FAILED, ConverterFault::DeltaFRead),
        (
            PilSample::DELTA_F_SATURATED,
            ConverterFault::DeltaFSaturated,
        ),
        (PilSample::POSITION_FAILED, ConverterFault::PositionRead),
        (
            PilSample::POSITION_SATURATED,
            ConverterFault::PositionSaturated,
        ),
    ] {
        let mut b = pil_board();
        b.request(Request::Start);
        let ok = PilSample {
            delta_f: b.fe.true_delta_f(),
            x: 0.0,
            y: 50.0,
            ..sample
        };
        let Response::PilBias(first) = b.request(Request::PilSample(ok)) else {
            panic!()
        };
        assert!(first.wrote);
        assert_eq!(first.state, StateCode::RUNNING);
        let Response::PilBias(bias) = b.request(Request::PilSample(PilSample {
            tick: 1,
            flags,
            ..ok
        })) else {
            panic!()
        };
        assert_eq!(
            b.core.sample_loop().mode(),
            Mode::SafeHold(HoldReason::Converter(fault))
        );
        assert_eq!(bias.state, StateCode::HOLD);
        // The held bias is written on entry: the image bias, no dither.
        assert!(bias.wrote);
        assert_eq!(bias.vb_mod, first.vb);
    }

    // A bias outside the window is refused by the PIL front end.
    let window = BiasRange::new(
        -1.0,
        1.0,
        crate::drivers::ad5791::Ad5791Config::board()
            .unwrap()
            .scale(),
    )
    .unwrap();
    let mut fe = PilFrontEnd::new(sample, window);
    use crate::frontend::BiasOutput;
    assert!(fe.write_bias(2.0).is_err());
    assert_eq!(fe.written(), None);
    assert_eq!(fe.write_bias(0.5), Ok(0.5));
    assert_eq!(fe.written(), Some(0.5));
}

#[test]
fn an_interleaved_board_scans_both_dips_and_is_validated_by_name() {
    let mut b = TestBoard::new();
    // Both trackers inside the ±5 V window, 1 s for the PLL.
    let mut p = BoardParams::tracker(Dip::Negative, 100.0, 10);
    p.controller.limits.vb_min = -5.0;
    p.controller.limits.vb_max = 5.0;
    let second = FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(Dip::Positive, 5e-3));
    let both = p.interleaved(second, 1.0);
    // Refused by name: a settling out of range, the same dip twice, other
    // bins; nothing changes.
    let mut bad = both;
    bad.interleave.as_mut().unwrap().settle_s = 100.0;
    let r = b.request(Request::SetParams(bad));
    assert!(
        matches!(&r, Response::Error(WireError::Param { field, .. }) if field.as_str() == "interleave.settle_s"),
        "{r:?}"
    );
    let mut bad = both;
    bad.interleave.as_mut().unwrap().controller = p.controller;
    assert_eq!(
        b.request(Request::SetParams(bad)),
        Response::Error(WireError::InterleavedSameDip)
    );
    let mut bad = both;
    bad.interleave.as_mut().unwrap().controller.feedforward.bins = 9;
    assert_eq!(
        b.request(Request::SetParams(bad)),
        Response::Error(WireError::InterleavedLayoutDiffers)
    );
    assert_eq!(b.request(Request::GetParams), Response::Params(params()));
    // While stopped the board takes it whole, and arms on V⁻ with V⁺
    // parked at its operating point.
    assert!(matches!(
        b.request(Request::SetParams(both)),
        Response::Applied(Applied {
            feedforward_cleared: true,
            ..
        })
    ));
    assert_eq!(b.request(Request::GetParams), Response::Params(both));
    assert_eq!(
        b.request(Request::Arm { vb: None }),
        Response::Mode(Mode::Idle)
    );
    let (parked, state) = b.core.sample_loop().parked().unwrap();
    assert_eq!(parked.params().dip, Dip::Positive);
    assert_eq!(state.vb(), parked.operating_point().bias);
    // A scanner repeating each line, resting 2.5 s at the line's start.
    let scan = ScanParams {
        repeats: 2,
        dwell_time: 2.5,
        ..ScanParams::new(100.0, 10, 3, 0.5)
    };
    let dips = SpectrumParams::paper_positions();
    let vb0 = b.core.sample_loop().vb();
    let dac = *crate::drivers::ad5791::Ad5791Config::board()
        .unwrap()
        .scale();
    b.fe = PlantFrontEnd::new(
        &sqdm_core::PlantParams::paper(),
        7,
        vb0,
        ScanGenerator::new(scan, 5e-3).unwrap(),
        ConstantMap(dips),
        BiasRange::new(-5.0, 5.0, &dac).unwrap(),
    )
    .unwrap();
    assert_eq!(b.request(Request::Start), Response::Mode(Mode::Running));
    // Going from one dip to two (or back) needs a new loop: not while running.
    assert_eq!(
        b.request(Request::SetParams(p)),
        Response::Error(WireError::NotWhileRunning)
    );
    // …but either dip's parameters are swapped in while it runs.
    let mut retuned = both;
    let Some(Interleave { controller, .. }) = retuned.interleave.as_mut() else {
        panic!()
    };
    controller.limits.slew_rate = 6.0;
    assert!(matches!(
        b.request(Request::SetParams(retuned)),
        Response::Applied(_)
    ));
    assert_eq!(
        b.core
            .sample_loop()
            .parked()
            .unwrap()
            .0
            .params()
            .limits
            .slew_rate,
        6.0
    );
    // A new model of the second dip (a relock of it) is its controller
    // swapped in, running or parked, its state kept: not a new loop.
    let mut refitted = retuned;
    refitted.interleave.as_mut().unwrap().model.dips.v_pos += 0.002;
    let passes_before = b.core.sample_loop().counters().passes;
    assert!(matches!(
        b.request(Request::SetParams(refitted)),
        Response::Applied(Applied {
            feedforward_cleared: false,
            ..
        })
    ));
    assert_eq!(b.core.sample_loop().mode(), Mode::Running);
    assert_eq!(b.core.sample_loop().counters().passes, passes_before);
    assert_eq!(b.request(Request::GetParams), Response::Params(refitted));
    // Other bins for both dips change what the kept passes mean: stopped only.
    let mut rebinned = retuned;
    rebinned.controller.feedforward.bins = 9;
    rebinned
        .interleave
        .as_mut()
        .unwrap()
        .controller
        .feedforward
        .bins = 9;
    assert_eq!(
        b.request(Request::SetParams(rebinned)),
        Response::Error(WireError::NotWhileRunning)
    );
    let mut dips_seen = Vec::new();
    let frame = b.fe.scan().samples_per_frame();
    for _ in 0..frame {
        let r = b.core.tick(&mut b.fe, &mut NoDeadline);
        if r.events.has(Events::PASS_START) {
            dips_seen.push(b.core.sample_loop().controller().params().dip);
        }
        if r.mode == Mode::Switching {
            let Response::Status(s) = b.request(Request::Status) else {
                panic!()
            };
            assert_eq!(s.mode, Mode::Switching);
        }
    }
    b.core.end_pass();
    use Dip::{Negative as M, Positive as P};
    assert_eq!(dips_seen, [M, M, P, P, M, M, P, P, M, M, P, P]);
    let Response::Status(s) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(s.counters.dip_switches, 6);
    assert_eq!(s.lines.completed, 12);
    // The line recorder keeps the last 8 passes, none of them interrupted
    // by the switches, each on its dip's bias.
    assert_eq!(s.lines.oldest, 4);
    for pass in 4..12u32 {
        let Response::Line(l) = b.request(Request::GetLine { pass, offset: 0 }) else {
            panic!("pass {pass}")
        };
        assert_eq!(l.interrupted, 0, "pass {pass}");
        let dip = if (pass / 2) % 2 == 0 {
            dips.v_neg
        } else {
            dips.v_pos
        };
        for v in &l.values {
            assert!((v - dip).abs() < 0.1, "pass {pass}: {v} vs {dip}");
        }
    }
    // Held while V⁺ runs, `Resume` without a bias resumes V⁺ at its own
    // operating point (the first dip's would be 5.5 V off), and a bias
    // is checked against the running dip's clamp.
    // (The frame is over: the scanner starts another.)
    b.fe = PlantFrontEnd::new(
        &sqdm_core::PlantParams::paper(),
        8,
        b.core.sample_loop().vb(),
        ScanGenerator::new(scan, 5e-3).unwrap(),
        ConstantMap(dips),
        BiasRange::new(-5.0, 5.0, &dac).unwrap(),
    )
    .unwrap();
    for _ in 0..b.fe.scan().samples_per_frame() {
        let on_pos = b.core.sample_loop().controller().params().dip == Dip::Positive;
        if on_pos && b.core.sample_loop().mode() == Mode::Running {
            break;
        }
        b.core.tick(&mut b.fe, &mut NoDeadline);
    }
    assert_eq!(
        b.core.sample_loop().controller().params().dip,
        Dip::Positive
    );
    b.request(Request::Stop);
    let own = b.core.sample_loop().controller().operating_point().bias;
    assert!(own > 4.0, "{own}");
    assert_eq!(
        b.request(Request::Resume { vb: None }),
        Response::Mode(Mode::Running)
    );
    assert_eq!(
        b.core.sample_loop().controller().params().dip,
        Dip::Positive
    );
    assert_eq!(b.core.sample_loop().vb(), own);
    b.request(Request::Stop);
    assert!(matches!(
        b.request(Request::Resume { vb: Some(6.0) }),
        Response::Error(WireError::Param { .. })
    ));
}

#[test]
fn the_status_carries_the_running_predictors_noise_estimates() {
    // Protocol version 8: a board whose feedforward predicts from every
    // pass reports its predictor's noise estimates, exactly the core's;
    // any other source reports none.
    let mut b = TestBoard::new();
    let mut p = params();
    p.controller.feedforward.source = sqdm_core::FeedforwardSource::Predicted;
    assert!(matches!(
        b.request(Request::SetParams(p)),
        Response::Applied(_)
    ));
    b.request(Request::Start);
    // 8 lines × 2 passes × 20 samples: enough passes for the innovations.
    b.run(16 * 20);
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    let l = b.core.sample_loop();
    let core = l
        .controller()
        .feedforward()
        .predictor_noise(l.state().feedforward());
    assert!(core.is_some());
    assert_eq!(st.predictor, core);
    let n = st.predictor.unwrap();
    // A static sample: the innovations are the bins' noise, well below the
    // dip's 1 V scale, and the estimated noise is positive.
    let rms = n.rms_innovation.expect("no innovation after 8 lines");
    assert!(rms > 0.0 && rms < 0.05, "innovation RMS {rms} V");
    assert!(n.r > 0.0 && n.ratio > 0.0, "{n:?}");

    let mut b = TestBoard::new();
    b.request(Request::Start);
    b.run(16 * 20);
    let Response::Status(st) = b.request(Request::Status) else {
        panic!()
    };
    assert_eq!(st.predictor, None);
}
