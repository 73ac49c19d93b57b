//! Drift on the emulated board, end to end: two dip recordings made one
//! after the other (`ctl lock --hold` on each) see the sample moved by
//! the drift over the board time between their starts, and `sqdm
//! potential --register`'s registration finds that shift.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::PathBuf;

use sqdm_core::Dip;
use sqdm_hal::emulation::Drift;
use sqdm_host::cli::board::{run_lock, CtlCommand};
use sqdm_host::console::potential::read_any;
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace};
use sqdm_host::sim::register::register;
use sqdm_host::sim::sample::BuiltIn;

fn dir(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("sqdm-drift-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
#[ignore = "timing-dependent: the drift runs on the emulated board's clock, which races on while \
            the host waits, so on a loaded machine the shift outgrows the registration window \
            (failed once on a clean CI clone); run with --ignored"]
fn a_drifting_sample_shifts_the_second_recording_by_the_drift() {
    let mut cfg = EmulatorConfig::small(BuiltIn::Island, 40, 2.0, Pace::Speedup(100.0)).unwrap();
    // −8 Å/min along x only (no row skew; the island, near the right
    // edge, moves into the map): the V⁺ map is the V⁻ map moved by vx·Δt,
    // Δt the board time between the two frames' starts (the V⁻ frame, the
    // V⁺ lock's sweeps and the host's requests in between). x100, not
    // fast: the drift runs on the board's clock, which at --pace fast
    // races on while the host waits.
    let vx = -8.0f32;
    cfg.microscope.drift = Drift::per_minute(vx, 0.0);
    let pitch = f64::from(cfg.microscope.scan.length) / 40.0;
    let mut b = EmulatedBoard::start(cfg).unwrap();
    let mut c = Client::connect(Box::new(b.connect_in_process())).unwrap();
    let mut starts = Vec::new();
    let mut maps = Vec::new();
    for (dip, name) in [(Dip::Negative, "neg"), (Dip::Positive, "pos")] {
        let out = dir(name);
        c.stop().unwrap();
        let cmd = CtlCommand::Lock {
            dip,
            around: None,
            span: None,
            bandwidth: None,
            ff_after: 1,
            pass_time: None,
            reuse_model: false,
            no_start: false,
            interleaved: false,
            hold: true,
            record: Some(out.clone()),
            lines: 40,
            lead_in_lines: 0,
            limit: 600.0,
        };
        let (v, code) = run_lock(&mut c, &cmd);
        assert_eq!(code, 0, "{v:#}");
        starts.push(b.frame_started_at());
        maps.push(read_any(&out.join(format!("{name}.npy")), 600.0).unwrap());
    }
    drop(c);
    let dt = starts[1] - starts[0];
    // At least the V⁻ frame (40 lines of 2 × 2 s) and the V⁺ lock's sweeps.
    assert!(dt > 160.0 + 100.0, "{dt} s between the frames");
    let expected = f64::from(vx) / 60.0 * dt / pitch;
    let r = register(&maps[0], &maps[1], pitch).unwrap();
    eprintln!(
        "registered ({:.2}, {:.2}) px, the drift over {dt:.1} s: {expected:.2} px",
        r.dx_px, r.dy_px
    );
    assert!(
        // Within 1 px (measured: 0.46 px on 5.4): a 40 px map of a
        // tracked island, each dip's own tracking lag at the edges.
        (r.dx_px - expected).abs() < 1.0 && r.dy_px.abs() < 0.5,
        "registered ({:.2}, {:.2}) px; the drift over {dt:.1} s is {expected:.2} px along x",
        r.dx_px,
        r.dy_px
    );
}
