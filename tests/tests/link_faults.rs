//! Fault tests of the board link over a real pseudo-terminal: random
//! bytes, truncated frames, flipped bits, wrong CRC, unknown message
//! types, oversize frames, foreign versions, out-of-range parameters, and
//! a link that drops mid-scan and comes back. In every case: no panic, a
//! typed error or a counted drop, the loop keeps its state, Vb stays in
//! its clamp, and the recorded lines are retrievable after reconnection.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::time::{Duration, Instant};

use sqdm_core::Problem;
use sqdm_hal::protocol::{
    cobs_encode, crc16, encode_frame, encode_message, BoardStatus, Channel, Header, LinkCounters,
    Request, WireError, MAX_WIRE, PROTOCOL_VERSION,
};
use sqdm_hal::sample_loop::Mode;
use sqdm_host::link::{
    record, Client, EmulatedBoard, EmulatorConfig, LinkError, Pace, RecordOptions, SerialTransport,
    Transport,
};
use sqdm_host::sim::sample::BuiltIn;

fn board(pass_time: f32, pace: Pace) -> (EmulatedBoard, String) {
    let cfg = EmulatorConfig::small(BuiltIn::Island, 20, pass_time, pace).unwrap();
    let mut b = EmulatedBoard::start(cfg).unwrap();
    let path = b.serve_pty().unwrap();
    (b, path)
}

fn client(path: &str) -> Client {
    Client::connect(Box::new(SerialTransport::open(path, 115_200).unwrap())).unwrap()
}

fn frame(channel: Channel, seq: u16, payload: &[u8]) -> Vec<u8> {
    let mut w = [0u8; MAX_WIRE];
    let h = Header {
        version: PROTOCOL_VERSION,
        channel,
        seq,
    };
    let n = encode_frame(h, payload, &mut w).unwrap();
    w[..n].to_vec()
}

fn status_request(seq: u16) -> Vec<u8> {
    let mut w = [0u8; MAX_WIRE];
    let h = Header {
        version: PROTOCOL_VERSION,
        channel: Channel::Request,
        seq,
    };
    let n = encode_message(h, &Request::Status, &mut w).unwrap();
    w[..n].to_vec()
}

/// Raw bytes of a frame body (before COBS) with a chosen CRC.
fn cobs_frame(body: &[u8], crc: u16) -> Vec<u8> {
    let mut raw = body.to_vec();
    raw.extend_from_slice(&crc.to_le_bytes());
    let mut enc = [0u8; 2 * MAX_WIRE];
    let n = cobs_encode(&raw, &mut enc).unwrap();
    let mut w = enc[..n].to_vec();
    w.push(0);
    w
}

/// Sends `bytes`, lets the board digest them, and checks the loop is
/// still running inside its clamp. Returns the link counters after.
fn inject(c: &mut Client, b: &EmulatedBoard, bytes: &[u8]) -> (LinkCounters, BoardStatus) {
    c.send_raw(&[0]).unwrap();
    c.send_raw(bytes).unwrap();
    c.send_raw(&[0]).unwrap();
    c.poll(Duration::from_millis(50)).unwrap();
    let st = c.status().unwrap();
    assert_eq!(st.mode, Mode::Running, "the loop stopped");
    assert!(st.faults.is_clear());
    let (lo, hi) = b.with_core(|k| {
        let l = k.sample_loop().controller().params().limits;
        (l.vb_min, l.vb_max)
    });
    assert!(
        (lo..=hi).contains(&st.vb),
        "vb {} outside [{lo}, {hi}]",
        st.vb
    );
    assert_eq!(b.with_core(|k| k.sample_loop().mode()), Mode::Running);
    (st.link, st)
}

#[test]
fn every_kind_of_garbage_is_counted_and_the_loop_runs_on() {
    let (b, path) = board(1.0, Pace::Speedup(10.0));
    let mut c = client(&path);
    c.arm(Some(b.config().vb0)).unwrap();
    c.start().unwrap();
    let (base, _) = inject(&mut c, &b, &[]);

    // Random bytes (a fixed LCG stream, zeros included).
    let mut x = 0x2545_F491_4F6C_DD1Du64;
    let noise: Vec<u8> = (0..4000)
        .map(|_| {
            x = x
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (x >> 56) as u8
        })
        .collect();
    let (after, _) = inject(&mut c, &b, &noise);
    let bad = |l: &LinkCounters| l.crc_errors + l.framing_errors + l.oversize + l.unknown;
    assert!(bad(&after) > bad(&base) + 5, "{after:?}");

    // A truncated frame.
    let (base, _) = inject(&mut c, &b, &[]);
    let f = status_request(1000);
    let (after, _) = inject(&mut c, &b, &f[..f.len() / 2]);
    assert_eq!(bad(&after), bad(&base) + 1, "{after:?}");

    // A flipped bit (in the payload, not turned into a delimiter).
    let mut f = status_request(1001);
    let i = f.len() - 3;
    f[i] ^= if f[i] == 0x01 { 0x02 } else { 0x01 };
    let (base, _) = inject(&mut c, &b, &[]);
    let (after, _) = inject(&mut c, &b, &f);
    assert_eq!(bad(&after), bad(&base) + 1, "{after:?}");

    // A wrong CRC.
    let body = [PROTOCOL_VERSION, Channel::Request as u8, 0x10, 0x27, 14];
    let (base, _) = inject(&mut c, &b, &[]);
    let (after, _) = inject(&mut c, &b, &cobs_frame(&body, crc16(&body) ^ 0x5555));
    assert_eq!(after.crc_errors, base.crc_errors + 1);

    // Unknown message types: a request variant that does not exist, and
    // a frame on the response channel.
    let (base, _) = inject(&mut c, &b, &[]);
    let (after, _) = inject(&mut c, &b, &frame(Channel::Request, 1002, &[99, 1, 2, 3]));
    assert_eq!(after.unknown, base.unknown + 1);
    let (after2, _) = inject(&mut c, &b, &frame(Channel::Response, 1003, &[0, 1]));
    assert_eq!(after2.unknown, after.unknown + 1);

    // An oversize frame.
    let (base, _) = inject(&mut c, &b, &[]);
    let (after, _) = inject(&mut c, &b, &vec![0x42; 3 * MAX_WIRE]);
    assert_eq!(after.oversize, base.oversize + 1);

    // Another protocol version.
    let body = [PROTOCOL_VERSION + 1, Channel::Request as u8, 0x11, 0x27, 14];
    let (base, _) = inject(&mut c, &b, &[]);
    let (after, _) = inject(&mut c, &b, &cobs_frame(&body, crc16(&body)));
    assert_eq!(after.version_mismatch, base.version_mismatch + 1);

    // The client saw no garbage answers as responses, and still works.
    c.ping(7).unwrap();
    assert_eq!(b.with_core(|k| k.sample_loop().counters().faults), 0);
}

#[test]
fn out_of_range_parameters_are_refused_by_name_and_change_nothing() {
    let (b, path) = board(1.0, Pace::Speedup(10.0));
    let mut c = client(&path);
    c.arm(Some(b.config().vb0)).unwrap();
    c.start().unwrap();
    let before = c.get_params().unwrap();
    let active = b.with_core(|k| *k.sample_loop().controller().params());
    // The board runs the tracker: its parameters by name, and the model it
    // compensates.
    let cases: &[(&str, &str, &str)] = &[
        ("tracker.bandwidth", "1e6", "tracker.bandwidth"),
        ("tracker.bandwidth", "0", "tracker.bandwidth"),
        ("tracker.offset_widths", "-0.7", "tracker.offset_widths"),
        ("tracker.offset_widths", "5", "tracker.offset_widths"),
        ("tracker.pll_omega", "0", "tracker.pll_omega"),
        (
            "tracker.off_dip_fraction",
            "0.95",
            "tracker.off_dip_fraction",
        ),
        ("tracker.recover_after_s", "-1", "tracker.recover_after_s"),
        ("spectrum.w_neg", "-0.01", "spectrum.w_neg"),
        ("feedforward.window", "4", "feedforward.window"),
        ("limits.slew_rate", "0", "limits.slew_rate"),
        ("limits.vb_max", "200", "limits.vb_max"),
        ("limits.delta_f_limit", "1e9", "limits.delta_f_limit"),
        ("ts", "1e-9", "ts"),
    ];
    for (path, value, field) in cases {
        match c.set_field(path, value) {
            Err(LinkError::Board(WireError::Param {
                field: f, problem, ..
            })) => {
                assert_eq!(f.as_str(), *field, "{path} = {value}");
                assert_ne!(problem, Problem::NotFinite);
            }
            other => panic!("{path} = {value}: {other:?}"),
        }
    }
    // More bins than the board's buffers (sqdm-core checks the capacity
    // it is given), then the loop's own checks: a clamp that excludes the
    // running bias, Ts while running.
    assert!(matches!(
        c.set_field("feedforward.bins", "1000"),
        Err(LinkError::Board(WireError::Param { ref field, .. })) if field.as_str() == "feedforward.bins"
    ));
    let vb = c.status().unwrap().vb;
    assert!(matches!(
        c.set_field("limits.vb_min", &(vb + 0.5).to_string()),
        Err(LinkError::Board(WireError::BiasOutsideClamp { .. }))
    ));
    assert!(matches!(
        c.set_field("ts", "0.001"),
        Err(LinkError::Board(WireError::SamplePeriodChanged { .. }))
    ));
    // Host-side errors never reach the board: a type error, an unknown
    // name, a parameter of a law that is not running (named).
    assert!(matches!(
        c.set_field("tracker.bandwidth", "fast"),
        Err(LinkError::Invalid(_))
    ));
    assert!(matches!(
        c.set_field("tracker.nope", "1"),
        Err(LinkError::Invalid(_))
    ));
    match c.set_field("esc.gain", "1e-5") {
        Err(LinkError::Invalid(m)) => assert!(m.contains("runs the tracker law"), "{m}"),
        other => panic!("esc.gain while the tracker runs: {other:?}"),
    }

    assert_eq!(c.get_params().unwrap(), before);
    assert_eq!(
        b.with_core(|k| *k.sample_loop().controller().params()),
        active
    );
    let st = c.status().unwrap();
    assert_eq!(st.mode, Mode::Running);
    assert_eq!(st.counters.swaps, 0);
}

/// A transport that fails after `reads` reads (a cable pulled).
struct Flaky {
    inner: SerialTransport,
    reads: u32,
}

impl Transport for Flaky {
    fn read_some(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
        if self.reads == 0 {
            return Err(std::io::Error::new(
                std::io::ErrorKind::BrokenPipe,
                "cable pulled",
            ));
        }
        self.reads -= 1;
        self.inner.read_some(buf)
    }
    fn write_all_bytes(&mut self, bytes: &[u8]) -> std::io::Result<()> {
        self.inner.write_all_bytes(bytes)
    }
    fn set_timeout(&mut self, t: Duration) -> std::io::Result<()> {
        self.inner.set_timeout(t)
    }
    fn clear_input(&mut self) -> std::io::Result<()> {
        self.inner.clear_input()
    }
    fn name(&self) -> String {
        self.inner.name()
    }
}

#[test]
fn a_link_that_drops_mid_scan_comes_back_with_its_lines() {
    // 40 passes of 1 s at 10× real time: a 4 s frame.
    let (b, path) = board(1.0, Pace::Speedup(10.0));
    let mut c = client(&path);
    c.arm(Some(b.config().vb0)).unwrap();
    c.start().unwrap();
    c.subscribe(1).unwrap();
    let t = Instant::now();
    while c.status().unwrap().lines.completed < 4 {
        assert!(t.elapsed() < Duration::from_secs(20));
        c.poll(Duration::from_millis(20)).unwrap();
    }
    let early = c.get_line(2).unwrap();
    // The cable is pulled: the port is closed while telemetry streams.
    drop(c);
    let (lo, hi) = b.with_core(|k| {
        let l = k.sample_loop().controller().params().limits;
        (l.vb_min, l.vb_max)
    });
    let t = Instant::now();
    while !b.frame_done() {
        assert!(
            t.elapsed() < Duration::from_secs(30),
            "frame never finished"
        );
        let (mode, vb) = b.with_core(|k| (k.sample_loop().mode(), k.sample_loop().vb()));
        assert_eq!(mode, Mode::Running);
        assert!((lo..=hi).contains(&vb));
        std::thread::sleep(Duration::from_millis(10));
    }
    // Back again.
    let mut c = client(&path);
    let st = c.status().unwrap();
    assert_eq!(st.mode, Mode::Running);
    assert!(st.faults.is_clear());
    assert_eq!(st.lines.completed, 40);
    assert_eq!(st.counters.faults, 0);
    // Nobody read the telemetry meanwhile: dropped and counted, never
    // waited for.
    assert!(st.telemetry.dropped > 0 || st.link.tx_dropped > 0, "{st:?}");
    assert_eq!(c.get_line(2).unwrap(), early);
    for pass in 0..40 {
        let line = c.get_line(pass).unwrap();
        assert_eq!(line.values.len(), 20);
        assert!(line.values[1..19].iter().all(|v| (lo..=hi).contains(v)));
    }
    drop(c);

    // The recorder itself through a cable pull: reconnects and finishes.
    let flaky = Flaky {
        inner: SerialTransport::open(&path, 115_200).unwrap(),
        reads: 3,
    };
    let mut first = Client::new(Box::new(flaky));
    // The flaky link may or may not survive the identify itself.
    let _ = first.identify();
    let dir = std::env::temp_dir().join(format!("sqdm-link-faults-{}", std::process::id()));
    let opts = RecordOptions {
        out: dir.clone(),
        lines: 20,
        lead_in_lines: 0,
        decimation: 0,
        limit: Duration::from_secs(30),
        start: false,
    };
    let p = path.clone();
    let mut reconnect = || -> Result<Client, LinkError> {
        Client::connect(Box::new(SerialTransport::open(&p, 115_200)?))
    };
    let rec = record(&mut first, &mut reconnect, &opts).unwrap();
    assert_eq!(rec.reconnects, 1);
    assert_eq!(rec.passes, 40);
    assert_eq!(rec.forward.shape(), (20, 20));
    let row2: Vec<f64> = rec.forward.row(1).unwrap().to_vec();
    let fetched_pass2: Vec<f64> = early.values.iter().map(|v| f64::from(*v)).collect();
    assert_eq!(row2.len(), fetched_pass2.len());
    let _ = std::fs::remove_dir_all(&dir);
    let timing = b.timing();
    assert!(timing.ticks > 4000, "{timing:?}");
}
