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
fn a_drifting_sample_shifts_the_second_recording_by_the_drift() {
    let mut cfg = EmulatorConfig::small(BuiltIn::Island, 60, 2.0, Pace::Speedup(100.0)).unwrap();
    // −4 Å/min along x only (no row skew; the island, near the right
    // edge, moves into the map): the V⁺ map is the V⁻ map moved by vx·Δt,
    // Δt the board time between the two frames' starts (the V⁻ frame, the
    // V⁺ lock's sweeps and the host's requests in between). x100, not
    // fast: the drift runs on the board's clock, which at --pace fast
    // races on while the host waits. The shift is ≈ 4 px on an idle
    // machine; the registration searches ±15 px, so a host slowed to a
    // third of its pace still passes, and the expectation is the board's
    // own Δt either way. 60 px, not 40: at 40 px the island's V⁻ map
    // steps by 50 mV (2 dip widths) between neighbouring pixels near its
    // right edge, and the loop loses the dip there at any pass time (the
    // simulator alike: `sqdm simulate --sample island --pixels 40
    // --scan-time 960s --dip neg` recovers 95 px; at 60 px, 2 s per
    // pass, none), so the maps no longer showed the drift alone.
    let vx = -4.0f32;
    cfg.microscope.drift = Drift::per_minute(vx, 0.0);
    let pitch = f64::from(cfg.microscope.scan.length) / 60.0;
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
            feedforward_source: None,
            pass_time: None,
            reuse_model: false,
            no_start: false,
            interleaved: false,
            hold: true,
            record: Some(out.clone()),
            lines: 60,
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
    // At least the V⁻ frame (60 lines of 2 × 2 s) and the V⁺ lock's sweeps.
    assert!(dt > 240.0 + 100.0, "{dt} s between the frames");
    let expected = f64::from(vx) / 60.0 * dt / pitch;
    eprintln!("{dt:.1} s between the frames' starts: {expected:.2} px of drift");
    let r = register(&maps[0], &maps[1], pitch).unwrap();
    eprintln!(
        "registered ({:.2}, {:.2}) px, the drift over {dt:.1} s: {expected:.2} px",
        r.dx_px, r.dy_px
    );
    assert!(
        // Within 1 px (measured: 0.01 px on 2.47; under a load of two busy
        // loops on both cores the same, 2.46 on 2.45): a 60 px map of a
        // tracked island, each dip's own tracking lag at the edges.
        (r.dx_px - expected).abs() < 1.0 && r.dy_px.abs() < 0.5,
        "registered ({:.2}, {:.2}) px; the drift over {dt:.1} s is {expected:.2} px along x",
        r.dx_px,
        r.dy_px
    );
}
