//! The multi-line predictor on a board: `sqdm ctl set` switches to it and
//! warns when the law tells no on-point bias, `ctl status` reports its
//! noise estimates (protocol version 8), and a switch back reports none.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::{Duration, Instant};

use sqdm_host::cli::board::{ctl, CtlCommand};
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, Pace};
use sqdm_host::sim::sample::BuiltIn;

fn set(c: &mut Client, name: &str, value: &str) -> serde_json::Value {
    let v = ctl(
        c,
        &CtlCommand::Set {
            pairs: vec![name.into(), value.into()],
        },
    )
    .unwrap();
    assert_eq!(v["ok"], true, "{v}");
    v
}

#[test]
fn ctl_reports_the_boards_predictor_and_warns_on_a_blind_law() {
    // 20 px, 0.2 s per pass, as fast as the host can run it.
    let cfg = EmulatorConfig::small(BuiltIn::Island, 20, 0.2, Pace::Fast).unwrap();
    let mut board = EmulatedBoard::start(cfg).unwrap();
    let mut c = Client::connect(Box::new(board.connect_in_process())).unwrap();

    // The tracker tells its on-point bias: no warning.
    let v = set(&mut c, "feedforward.source", "predicted");
    assert!(v.get("warning").is_none(), "{v}");
    ctl(&mut c, &CtlCommand::Start).unwrap();
    // Passes go by; the predictor estimates its noise from them.
    let t = Instant::now();
    let status = loop {
        let v = ctl(&mut c, &CtlCommand::Status).unwrap();
        let p = v["status"]["predictor"].clone();
        if p["rms_innovation"].is_number() && v["status"]["passes"].as_u64().unwrap() > 12 {
            break v;
        }
        assert!(t.elapsed() < Duration::from_secs(60), "no estimate: {v}");
        std::thread::sleep(Duration::from_millis(20));
    };
    let p = &status["status"]["predictor"];
    // A measurement noise and a ratio within the predictor's bounds; the
    // innovations of the island's smooth lines well below a dip width.
    let r = p["r"].as_f64().unwrap();
    let ratio = p["ratio"].as_f64().unwrap();
    let rms = p["rms_innovation"].as_f64().unwrap();
    assert!(r > 0.0 && r.sqrt() < 0.01, "{p}");
    assert!(
        ratio >= f64::from(sqdm_core::predictor::FEEDFORWARD_RATIO_MIN) * 0.999,
        "{p}"
    );
    assert!(rms > 0.0 && rms < 0.02, "{p}");

    // ESC tells no on-point bias: the answer and stderr warn of it.
    let v = ctl(
        &mut c,
        &CtlCommand::Select {
            dip: sqdm_core::Dip::Negative,
            law: Some("esc"),
        },
    )
    .unwrap();
    let w = v["warning"].as_str().expect("no warning");
    assert!(
        w.starts_with("feedforward.source predicted: esc tells no on-point bias"),
        "{w}"
    );

    // Back to the previous pass: no predictor to report.
    set(&mut c, "feedforward.source", "previous_pass");
    let v = ctl(&mut c, &CtlCommand::Status).unwrap();
    assert!(v["status"]["predictor"].is_null(), "{v}");
}
