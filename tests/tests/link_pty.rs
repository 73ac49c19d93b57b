//! The board link over a real pseudo-terminal pair: every request
//! round-trips against the emulated board, and a scripted run sets
//! parameters, sweeps the spectrum, scans a small image and records it.
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::float_cmp)]

use std::time::{Duration, Instant};

use sqdm_core::{Dip, Direction, FeedbackParams, Spectrum, StcParams};
use sqdm_hal::protocol::{
    Event, Request, Response, SweepRequest, SweepState, WireError, MAGIC, PROTOCOL_VERSION,
};
use sqdm_hal::sample_loop::{HoldReason, Mode};
use sqdm_host::cli::board::{ctl, CtlCommand};
use sqdm_host::console::{potential, PotentialOptions};
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace, SerialTransport};
use sqdm_host::sim::map::DipGrid;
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
    assert_eq!((id.magic, id.protocol), (MAGIC, PROTOCOL_VERSION));
    assert_eq!(c.get_params().unwrap(), cfg.params);
    // The emulated board runs the tracker by default.
    assert_eq!(cfg.params.controller.law(), "tracker");

    // SetParams reaches the running controller.
    let mut p = cfg.params;
    p.controller.feedback = FeedbackParams::Stc(StcParams {
        gain: 0.05,
        ..StcParams::paper(Dip::Negative)
    });
    p.controller.limits.slew_rate = 4.0;
    let applied = c.set_params(p).unwrap();
    assert!(!applied.ts_changed);
    assert_eq!(c.get_params().unwrap(), p);
    let active = b.with_core(|k| *k.sample_loop().controller().params());
    assert_eq!(active, p.controller);

    // Another law by name, as `sqdm ctl set law esc` does.
    c.set_field("law", "esc").unwrap();
    assert!(matches!(
        b.with_core(|k| k.sample_loop().controller().params().feedback),
        FeedbackParams::Esc(_)
    ));
    c.set_field("law", "tracker").unwrap();

    // Sweep at the parked tip: the spectrum model at the first pixel.
    let dips = cfg.microscope.map.pixel(0, 0);
    let spectrum = Spectrum::new(cfg.microscope.plant.spectrum).unwrap();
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
    assert_eq!(c.arm(None).unwrap(), Mode::Idle);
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
    // Running (1), or running and re-acquiring the dip (4: the 0.25 s
    // passes are fast for the tracker).
    assert!(samples
        .iter()
        .all(|s| matches!(s.state, 1 | 4) && (-10.0..=10.0).contains(&s.vb)));

    // Status: running, feedforward on, the link counted our requests.
    let st = c.status().unwrap();
    assert_eq!(st.mode, Mode::Running);
    assert!(st.feedforward);
    assert!(st.link.requests >= 15);
    assert_eq!(st.link.crc_errors + st.link.framing_errors, 0);
    // The emulated board has no cycle counter: it reports no tick cycles
    // (the STM32F4 board reports its DWT count), and `ctl status` says so.
    assert_eq!(st.tick_cycles_max, None);
    let json = ctl(&mut c, &CtlCommand::Status).unwrap();
    assert_eq!(
        json["status"].get("tick_cycles_max"),
        Some(&serde_json::Value::Null)
    );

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

/// A gentle Φ*: ±20 mV, one period over the image.
fn smooth_phi(px: u16, py: u16) -> f64 {
    let (x, y) = (f64::from(px) / 20.0, f64::from(py) / 20.0);
    0.02 * (std::f64::consts::TAU * x).sin() * (std::f64::consts::TAU * y).cos()
}

/// The walkthrough of `sqdm-host/docs/link.md`, by its commands: the
/// emulated board (the tracker by default) on a smooth sample, per dip:
/// select the dip, sweep around it, arm at the operating point, record
/// with feedforward; then Φ* from the two recorded images, scored against
/// the truth the board scans.
#[test]
fn scripted_run_sets_sweeps_scans_and_records_both_dips() {
    // 20 s per pass (4 000 samples); run as fast as possible.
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
    cfg.microscope.map = DipGrid::new(20, 20, 30.0, dips).unwrap();
    cfg.params.model.dips = cfg.microscope.map.pixel(0, 0);
    cfg.vb0 = cfg.operating_point().unwrap();
    let (truth_neg, truth_pos) = cfg.truth().unwrap();
    let mut b = EmulatedBoard::start(cfg.clone()).unwrap();
    let path = b.serve_pty().unwrap();
    let mut c = client(&path);
    let dir = std::env::temp_dir().join(format!("sqdm-link-pty-{}", std::process::id()));
    let truth_dir = dir.join("truth");
    std::fs::create_dir_all(&truth_dir).unwrap();
    sqdm_host::io::write_npy(truth_dir.join("vneg.npy"), &truth_neg).unwrap();
    sqdm_host::io::write_npy(truth_dir.join("vpos.npy"), &truth_pos).unwrap();
    let run = |c: &mut Client, cmd: CtlCommand| ctl(c, &cmd).unwrap();

    for (dip, name, truth) in [
        (Dip::Negative, "neg", &truth_neg),
        (Dip::Positive, "pos", &truth_pos),
    ] {
        run(&mut c, CtlCommand::Stop);
        // By name, as `sqdm ctl set dip pos` does: the tracker's defaults
        // for that dip.
        let v = run(
            &mut c,
            CtlCommand::Set {
                pairs: vec!["dip".into(), name.into()],
            },
        );
        assert_eq!(v["ok"], true);
        let got = run(&mut c, CtlCommand::Get);
        assert_eq!(got["dip"], name);
        assert_eq!(got["law"], "tracker");
        let offset = got["tracker.offset_widths"].as_f64().unwrap();
        assert_eq!(offset.signum(), dip.inner_sign(), "inner slope of {name}");

        // Sweep around the dip at the first pixel: its minimum is where
        // the model puts it.
        let d0 = cfg.microscope.map.pixel(0, 0);
        let centre = d0.get(dip);
        let w = cfg.microscope.plant.spectrum.width(dip);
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
        let spectrum = Spectrum::new(cfg.microscope.plant.spectrum).unwrap();
        let true_min = spectrum.dip_minimum(dip, d0).unwrap();
        // Points 0.2 w apart; the noise of a 30-sample mean is far below
        // the dip's curvature over one step.
        let found = min["vb"].as_f64().unwrap();
        assert!(
            (found - true_min).abs() <= 0.3 * f64::from(w),
            "{min} vs {true_min}"
        );

        // Scan: arm at the operating point, feedforward on, record.
        run(&mut c, CtlCommand::Arm { vb: None });
        run(
            &mut c,
            CtlCommand::Ff {
                state: sqdm_host::cli::simulate::OnOff::On,
            },
        );
        let rec = run(
            &mut c,
            CtlCommand::Record {
                out: dir.clone(),
                lines: 20,
                lead_in_lines: 0,
                telemetry: 10,
                start: true,
                limit: 120.0,
            },
        );
        assert_eq!(rec["passes"], 40, "{rec}");
        assert_eq!(rec["law"], "tracker", "{rec}");
        // 40 passes of 4 000 samples, every 10th (some dropped: the ring is
        // smaller than what the fast pace produces between polls).
        assert!(rec["telemetry_samples"].as_u64().unwrap() > 1000, "{rec}");
        let image = sqdm_host::io::read_npy(dir.join(format!("{name}.npy")), 6e-8, 6e-8).unwrap();
        assert_eq!(image.shape(), (20, 20));
        // The recorded image is the spectrum minimum under each pixel (the
        // first line, before the feedforward engaged, and the edge pixels of
        // the detector delay left out).
        let mut worst = 0.0f64;
        for y in 1..20 {
            for x in 1..19 {
                worst = worst.max((image.get(x, y).unwrap() - truth.get(x, y).unwrap()).abs());
            }
        }
        eprintln!("{name}: worst pixel {worst} V");
        assert!(worst < 0.002, "{name}: worst pixel error {worst} V");
        // The .gsf stores f32: the same image to its precision.
        let gsf = sqdm_host::io::read_gsf(dir.join(format!("{name}.gsf"))).unwrap();
        for (a, b) in gsf.map.data().iter().zip(image.data()) {
            assert!((a - b).abs() < 1e-6, "{a} vs {b}");
        }
        assert!(dir.join(format!("{name}_basis.json")).exists());
        let _ = b.frame_done();
    }

    // Φ* from the two recorded images, scored against the truth.
    let (phi, outcome) = potential(&PotentialOptions {
        vneg: dir.join("neg.npy"),
        vpos: dir.join("pos.gsf"),
        out: dir.join("phi"),
        reference: r,
        size_angstrom: 600.0,
        truth: Some(truth_dir),
    })
    .unwrap();
    assert_eq!(phi.shape(), (20, 20));
    assert!(outcome.files.iter().all(|f| f.exists()));
    let vneg = sqdm_host::io::read_npy(dir.join("neg.npy"), 6e-8, 6e-8).unwrap();
    // V⁺ was given as the .gsf (f32).
    let vpos = sqdm_host::io::read_gsf(dir.join("pos.gsf")).unwrap().map;
    let (x, y) = (7, 9);
    let expected = r.phi_star(vneg.get(x, y).unwrap(), vpos.get(x, y).unwrap());
    assert!((phi.get(x, y).unwrap() - expected).abs() < 1e-12);
    let score = outcome.phi_vs_truth.unwrap();
    eprintln!("phi: {score:?}");
    assert!(score.psnr_db > 45.0, "Φ* PSNR {} dB", score.psnr_db);
    let _ = std::fs::remove_dir_all(&dir);
}
