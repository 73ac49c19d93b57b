//! The board link over a real pseudo-terminal pair: every request
//! round-trips against the emulated board, and a scripted run sets
//! parameters, sweeps the spectrum, scans a small image and records it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::time::{Duration, Instant};

use sqdm_core::{Dip, Direction, FeedbackParams, Spectrum, Stc, StcParams};
use sqdm_hal::emulation::DipMap;
use sqdm_hal::protocol::{
    ControllerKind, Event, Request, Response, SweepRequest, SweepState, WireError, MAGIC,
};
use sqdm_hal::sample_loop::{HoldReason, Mode};
use sqdm_host::console::commands::{ctl, CtlCommand};
use sqdm_host::console::{potential, PotentialArgs};
use sqdm_host::link::{Client, DipGrid, EmulatedBoard, EmulatorConfig, Pace, SerialTransport};
use sqdm_host::sim::sample::BuiltIn;

fn board(pass_time: f32, pace: Pace) -> (EmulatedBoard, String) {
    let cfg = EmulatorConfig::small(BuiltIn::Island, 20, pass_time, pace).unwrap();
    let mut b = EmulatedBoard::start(cfg).unwrap();
    let path = b.serve_pty().unwrap();
    assert!(path.starts_with("/dev/"), "{path}");
    (b, path)
}

fn client(path: &str) -> Client {
    let t = SerialTransport::open(path, 115_200).unwrap();
    Client::connect(Box::new(t)).unwrap()
}

fn wait_for(limit: Duration, mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < limit, "timed out");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn every_request_round_trips_over_a_pty() {
    let (b, path) = board(0.25, Pace::Speedup(20.0));
    let mut c = client(&path);
    let cfg = b.config().clone();

    assert_eq!(
        c.request(&Request::Ping { nonce: 77 }).unwrap(),
        Response::Pong { nonce: 77 }
    );
    let id = c.identify().unwrap();
    assert_eq!((id.magic, id.protocol), (MAGIC, 1));
    assert_eq!(c.get_params().unwrap(), cfg.params);

    // SetParams reaches the running controller.
    let mut p = cfg.params;
    p.stc.gain = 0.05;
    p.limits.slew_rate = 4.0;
    let applied = c.set_params(p).unwrap();
    assert!(!applied.ts_changed);
    assert_eq!(c.get_params().unwrap(), p);
    let active = b.with_core(|k| *k.sample_loop().controller().params());
    assert_eq!(active.feedback, FeedbackParams::Stc(p.stc));
    assert_eq!(active.limits.slew_rate, 4.0);

    // Select: ESC on the same dip.
    let r = c
        .request(&Request::Select {
            dip: Dip::Negative,
            controller: ControllerKind::Esc,
        })
        .unwrap();
    assert!(matches!(r, Response::Applied(_)), "{r:?}");
    assert!(matches!(
        b.with_core(|k| k.sample_loop().controller().params().feedback),
        FeedbackParams::Esc(_)
    ));
    c.request(&Request::Select {
        dip: Dip::Negative,
        controller: ControllerKind::Stc,
    })
    .unwrap();

    // Sweep at the parked tip: the spectrum model at the first pixel.
    let dips = cfg.map.dips_at(0, 0);
    let spectrum = Spectrum::new(cfg.plant.spectrum).unwrap();
    let req = SweepRequest {
        from: -2.0,
        to: -0.5,
        points: 16,
        settle: 100,
        average: 20,
    };
    let (state, points) = c.sweep(req, Duration::from_secs(30)).unwrap();
    assert_eq!(state, SweepState::Done);
    assert_eq!(points.len(), 16);
    for (i, pt) in points.iter().enumerate() {
        assert!((pt.vb - (-2.0 + 0.1 * i as f32)).abs() < 1e-5);
        let truth = spectrum.delta_f(pt.vb, dips);
        // σ = 30 mHz averaged over 20 samples, settled for 5 PLL time constants.
        assert!(
            (pt.delta_f - truth).abs() < 0.06,
            "{i}: {} vs {truth}",
            pt.delta_f
        );
    }
    let chunk = c.get_sweep(10).unwrap();
    assert_eq!(chunk.points[0], points[10]);
    assert_eq!(c.request(&Request::AbortSweep).unwrap(), Response::Ack);

    // Arm at the operating point, start, subscribe.
    let vb0 = cfg.vb0;
    assert_eq!(c.arm(vb0).unwrap(), Mode::Idle);
    wait_for(Duration::from_secs(2), || {
        b.with_core(|k| k.dac_volts()) == vb0
    });
    assert_eq!(c.start().unwrap(), Mode::Running);
    c.set_feedforward(true).unwrap();
    c.subscribe(4).unwrap();
    c.poll(Duration::from_millis(300)).unwrap();
    let (samples, _) = c.take_telemetry();
    assert!(samples.len() > 20, "{} samples", samples.len());
    for w in samples.windows(2) {
        assert_eq!(w[1].tick - w[0].tick, 4, "decimation");
    }
    assert!(samples
        .iter()
        .all(|s| s.state == 1 && (-10.0..=10.0).contains(&s.vb)));

    // Status: running, feedforward on, the link counted our requests.
    let st = c.status().unwrap();
    assert_eq!(st.mode, Mode::Running);
    assert!(st.feedforward);
    assert!(st.link.requests >= 15);
    assert_eq!(st.link.crc_errors + st.link.framing_errors, 0);

    // Lines.
    wait_for(Duration::from_secs(10), || {
        c.status().unwrap().lines.completed >= 3
    });
    let line = c.get_line(1).unwrap();
    assert_eq!(line.direction, Direction::Backward);
    assert_eq!(line.values.len(), 20);
    assert!(line.values[2..].iter().all(|v| v.is_finite()));
    let gone = c
        .request(&Request::GetLine {
            pass: 10_000,
            offset: 0,
        })
        .unwrap();
    assert!(matches!(
        gone,
        Response::Error(WireError::LineUnavailable { pass: 10_000, .. })
    ));
    let events = c.take_events();
    assert!(events
        .iter()
        .any(|e| matches!(e, Event::LineDone { pass: 0 })));

    assert_eq!(c.request(&Request::ResetCounters).unwrap(), Response::Ack);
    assert_eq!(c.status().unwrap().link.requests, 1);
    assert_eq!(c.stop().unwrap(), Mode::SafeHold(HoldReason::Commanded));
    assert_eq!(c.stats().corrupt, 0);
}

/// The STC operating point of every pixel of the map (independent of the
/// board: the spectrum model and sqdm-core's STC construction).
fn operating_points(cfg: &EmulatorConfig, dip: Dip, stc: &StcParams) -> Vec<f64> {
    let spectrum = Spectrum::new(cfg.plant.spectrum).unwrap();
    let n = cfg.map.width();
    let mut out = Vec::new();
    for py in 0..n {
        for px in 0..n {
            let d = cfg.map.dips_at(px, py);
            let s = Stc::<f32>::new(stc, &spectrum, dip, d, cfg.params.ts).unwrap();
            out.push(f64::from(s.operating_point()));
        }
    }
    out
}

/// A gentle Φ*: ±20 mV, one period over the image.
fn smooth_phi(px: u16, py: u16) -> f64 {
    let (x, y) = (f64::from(px) / 20.0, f64::from(py) / 20.0);
    0.02 * (std::f64::consts::TAU * x).sin() * (std::f64::consts::TAU * y).cos()
}

#[test]
fn scripted_run_sets_sweeps_scans_and_records_both_dips() {
    // 20 s per pass (4 000 samples): slow against the STC time constant
    // (≈ 0.5 s), so the tracking lag is a few mV; run as fast as possible.
    let mut cfg = EmulatorConfig::small(BuiltIn::Island, 20, 20.0, Pace::Fast).unwrap();
    let r = sqdm_core::PotentialReference::paper();
    let dips = (0..20u16)
        .flat_map(|py| (0..20u16).map(move |px| (px, py)))
        .map(|(px, py)| {
            let (v_neg, v_pos) = r.dips_for(smooth_phi(px, py), f64::from(r.dv0));
            sqdm_core::DipPositions {
                v_neg: v_neg as f32,
                v_pos: v_pos as f32,
            }
        })
        .collect();
    cfg.map = DipGrid::new(20, 20, dips).unwrap();
    cfg.vb0 = cfg.operating_point().unwrap();
    let mut b = EmulatedBoard::start(cfg.clone()).unwrap();
    let path = b.serve_pty().unwrap();
    let mut c = client(&path);
    let dir = std::env::temp_dir().join(format!("sqdm-link-pty-{}", std::process::id()));
    let run = |c: &mut Client, cmd: CtlCommand| ctl(c, &cmd).unwrap();

    for (dip, name) in [(Dip::Negative, "neg"), (Dip::Positive, "pos")] {
        // Tab. III, with the positive dip's gain ten times larger: its
        // loop (rate ≈ 0.15 s⁻¹ at −0.003) would lag this 20 s-per-pass
        // scan by tens of mV.
        let mut stc = StcParams::paper(dip);
        if dip == Dip::Positive {
            stc.gain *= 10.0;
        }
        run(&mut c, CtlCommand::Stop);
        // Parameters by name, as `sqdm ctl set` does; dip and STC together
        // (an STC reference is only valid on its own dip).
        let reference = match stc.reference {
            sqdm_core::StcReference::DipWidths(m) => m,
            sqdm_core::StcReference::DeltaF(_) => unreachable!(),
        };
        let pairs = [
            "dip",
            name,
            "stc.reference.dip_widths",
            &reference.to_string(),
            "stc.gain",
            &stc.gain.to_string(),
        ];
        let v = run(
            &mut c,
            CtlCommand::Set {
                pairs: pairs.iter().map(|s| s.to_string()).collect(),
            },
        );
        assert_eq!(v["ok"], true);
        let got = run(&mut c, CtlCommand::Get);
        assert_eq!(got["dip"], name);
        assert_eq!(got["stc"]["gain"].as_f64().unwrap() as f32, stc.gain);

        // Sweep around the dip at the first pixel: its minimum is where
        // the model puts it.
        let d0 = cfg.map.dips_at(0, 0);
        let centre = d0.get(dip);
        let w = cfg.plant.spectrum.width(dip);
        let sweep = run(
            &mut c,
            CtlCommand::Sweep {
                from: centre - 3.0 * w,
                to: centre + 3.0 * w,
                points: 31,
                settle: 100,
                average: 30,
                csv: Some(dir.with_extension(format!("{name}.sweep.csv"))),
            },
        );
        assert_eq!(sweep["state"], "done");
        let pts = sweep["points"].as_array().unwrap();
        let min = pts
            .iter()
            .min_by(|a, b| {
                a["delta_f"]
                    .as_f64()
                    .unwrap()
                    .total_cmp(&b["delta_f"].as_f64().unwrap())
            })
            .unwrap();
        let spectrum = Spectrum::new(cfg.plant.spectrum).unwrap();
        let true_min = spectrum.dip_minimum(dip, d0).unwrap();
        // Points 0.2 w apart; the noise of a 30-sample mean is far below
        // the dip's curvature over one step.
        let found = min["vb"].as_f64().unwrap();
        assert!(
            (found - true_min).abs() <= 0.3 * f64::from(w),
            "{min} vs {true_min}"
        );

        // Scan: arm at the STC operating point, start, record.
        let ops = operating_points(&cfg, dip, &stc);
        run(
            &mut c,
            CtlCommand::Arm {
                vb: Some(ops[0] as f32),
            },
        );
        let rec = run(
            &mut c,
            CtlCommand::Record {
                out: dir.clone(),
                lines: 20,
                telemetry: 10,
                start: true,
                limit: 120.0,
            },
        );
        assert_eq!(rec["passes"], 40, "{rec}");
        // 40 passes of 4 000 samples, every 10th (some dropped: the ring is
        // smaller than what the fast pace produces between polls).
        assert!(rec["telemetry_samples"].as_u64().unwrap() > 1000, "{rec}");
        let forward =
            sqdm_host::io::read_npy(dir.join(format!("{name}_forward.npy")), 6e-8, 6e-8).unwrap();
        assert_eq!(forward.shape(), (20, 20));
        // Each recorded pixel is the loop's Vb over the pixel: close to the
        // STC operating point of that pixel once the loop has settled
        // (skip the first line and the edge pixels of the detector delay).
        // The tracking lag (a few mV, opposite in the two directions)
        // cancels to first order in the mean of both passes.
        let backward =
            sqdm_host::io::read_npy(dir.join(format!("{name}_backward.npy")), 6e-8, 6e-8).unwrap();
        let (mut worst, mut worst_mean) = (0.0f64, 0.0f64);
        for y in 1..20 {
            for x in 1..19 {
                let (f, bw) = (forward.get(x, y).unwrap(), backward.get(x, y).unwrap());
                worst = worst.max((f - ops[y * 20 + x]).abs());
                worst_mean = worst_mean.max((0.5 * (f + bw) - ops[y * 20 + x]).abs());
            }
        }
        eprintln!("{name}: forward {worst} V, mean of passes {worst_mean} V");
        assert!(worst < 0.008, "{name}: worst pixel error {worst} V");
        assert!(
            worst_mean < 0.004,
            "{name}: worst mean-of-passes error {worst_mean} V"
        );
        let gsf = sqdm_host::io::read_gsf(dir.join(format!("{name}_forward.gsf"))).unwrap();
        assert_eq!(gsf.map.data(), forward.data());
        let _ = b.frame_done();
    }

    // Φ* from the two recorded maps.
    let (phi, files) = potential(&PotentialArgs {
        vneg: dir.join("neg_forward.npy"),
        vpos: dir.join("pos_forward.gsf"),
        out: dir.join("phi"),
        v0_neg: -1.3,
        dv0: 5.6,
        size_angstrom: 600.0,
    })
    .unwrap();
    assert_eq!(phi.shape(), (20, 20));
    assert!(files.iter().all(|f| f.exists()));
    let vneg = sqdm_host::io::read_npy(dir.join("neg_forward.npy"), 6e-8, 6e-8).unwrap();
    let vpos = sqdm_host::io::read_npy(dir.join("pos_forward.npy"), 6e-8, 6e-8).unwrap();
    let (x, y) = (7, 9);
    let expected = r.phi_star(vneg.get(x, y).unwrap(), vpos.get(x, y).unwrap());
    assert!((phi.get(x, y).unwrap() - expected).abs() < 1e-12);
    // The recorded Φ* is the sample's, up to the constant of the two STC
    // offsets: compare after removing the mean (first line and edge
    // pixels excluded, as above).
    let mut pairs = Vec::new();
    for y in 1..20 {
        for x in 1..19 {
            pairs.push((phi.get(x, y).unwrap(), smooth_phi(x as u16, y as u16)));
        }
    }
    let n = pairs.len() as f64;
    let (mr, mt) = pairs
        .iter()
        .fold((0.0, 0.0), |a, p| (a.0 + p.0 / n, a.1 + p.1 / n));
    let worst = pairs
        .iter()
        .map(|(a, t)| ((a - mr) - (t - mt)).abs())
        .fold(0.0, f64::max);
    eprintln!("phi {worst}");
    assert!(worst < 0.008, "Φ* off by {worst} V");
    let _ = std::fs::remove_dir_all(&dir);
}
