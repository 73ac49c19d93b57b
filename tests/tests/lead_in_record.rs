//! `ctl record --lead-in-lines` against the scanner's own lead-in: the
//! recorder reads where the scanner leaves its first line from the
//! passes' y and stops, naming the count the scanner made, when it is not
//! the one given; a wrong count would shift every image line or image the
//! lead-in. The expectation is the scan generator's own: its lead-in
//! repeats the frame's first line `lead_in_lines` times, every line is
//! `2 · repeats` passes.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;

use sqdm_core::{Dip, PotentialReference};
use sqdm_host::link::{Client, EmulatedBoard, EmulatorConfig, LinkError, Pace};
use sqdm_host::sim::run::{ScanOrder, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::set_up_and_record;

/// Records `lines` lines with `told` lead-in lines from a board whose
/// scanner makes `scanned`.
fn recorded(
    scanned: u16,
    told: u32,
    interleaved: bool,
    lines: u32,
) -> Result<sqdm_host::link::Recording, LinkError> {
    let pixels = 8;
    let sample = BuiltIn::Island
        .build(pixels, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = 2.0 * pixels as f64 * 2.0;
    cfg.laws = vec!["tracker"];
    cfg.lead_in_lines = scanned;
    // The lead-in at the frame's speed (its default, a 2 h map's, would
    // take longer than this frame).
    cfg.lead_in_pass_time_s = (scanned > 0).then_some(2.0);
    let emu = if interleaved {
        cfg.scan_order = ScanOrder::Interleaved;
        cfg.scan_time_s = 2.0 * pixels as f64 * 8.0;
        EmulatorConfig::from_sim_interleaved(&cfg, "tracker", Pace::Fast).unwrap()
    } else {
        EmulatorConfig::from_sim(&cfg, Dip::Negative, "tracker", Pace::Fast).unwrap()
    };
    assert_eq!(emu.microscope.scan.lead_in_lines, scanned);
    let dir = std::env::temp_dir().join(format!(
        "sqdm-lead-in-{scanned}-{told}-{interleaved}-{}",
        std::process::id()
    ));
    let mut board = EmulatedBoard::start(emu.clone()).unwrap();
    let mut c = Client::connect(Box::new(board.connect_in_process())).unwrap();
    c.set_timeout(Duration::from_secs(2));
    let r = set_up_and_record(
        &mut c,
        emu.params,
        &dir,
        lines,
        told,
        Duration::from_secs(120),
    );
    board.shutdown();
    let _ = std::fs::remove_dir_all(&dir);
    r
}

fn refusal(r: Result<sqdm_host::link::Recording, LinkError>) -> String {
    match r {
        Err(LinkError::Invalid(m)) => m,
        Err(other) => panic!("not the lead-in refusal: {other:?}"),
        Ok(rec) => panic!("recorded {} passes with a wrong lead-in", rec.passes),
    }
}

#[test]
fn the_lead_in_given_is_checked_against_the_scanners_and_a_wrong_one_stops_the_recording() {
    // Right: recorded whole, the lead-in's passes fetched and left out.
    let rec = recorded(1, 1, false, 8).unwrap();
    assert_eq!(rec.passes, 2 * (8 + 1));
    assert_eq!(recorded(0, 0, false, 8).unwrap().passes, 16);

    // Told one, the scanner made none: it leaves line 0 after 2 passes.
    let m = refusal(recorded(0, 1, false, 8));
    assert!(
        m.starts_with("--lead-in-lines 1: the scanner left its first line after 2 passes"),
        "{m}"
    );
    assert!(m.contains("give --lead-in-lines 0"), "{m}");
    assert!(m.contains("of the 18 wanted"), "{m}");

    // Told none, the scanner made two: after 6 passes.
    let m = refusal(recorded(2, 0, false, 8));
    assert!(m.contains("after 6 passes"), "{m}");
    assert!(m.contains("scanned 2 lead-in line(s) of 2 passes"), "{m}");
    assert!(m.contains("give --lead-in-lines 2"), "{m}");

    // Interleaved, lines of 4 passes: told 2, scanned 1.
    let rec = recorded(1, 1, true, 4).unwrap();
    assert_eq!(rec.passes, 4 * (4 + 1));
    let m = refusal(recorded(1, 2, true, 4));
    assert!(m.contains("after 8 passes"), "{m}");
    assert!(m.contains("give --lead-in-lines 1"), "{m}");
}
