//! `sqdm ctl lock` and `sqdm emulate --fault` as a newcomer meets them:
//! every bad value is one line naming the flag and the allowed range,
//! before a port is opened or a board started.

use std::process::Output;

mod common;
use common::sqdm;

/// Fails with exit `code` and an error naming `needles` in its first two
/// lines.
fn fails_with(out: &Output, code: i32, needles: &[&str]) {
    common::fails_within(out, code, 2, needles);
}

#[test]
fn bad_lock_flags_are_refused_before_the_port_is_opened() {
    // A port that does not exist: a flag error must come first.
    let port = "/dev/sqdm-no-such-port";
    for (args, says) in [
        (&["--dip", "up"][..], &["--dip", "use neg or pos"][..]),
        (&["--dip", "neg", "--span", "0"], &["--span", "(0, 20] V"]),
        (&["--dip", "neg", "--span", "-1"], &["--span", "(0, 20] V"]),
        (&["--dip", "neg", "--span", "1e9"], &["--span", "(0, 20] V"]),
        (
            &["--dip", "neg", "--span", "wide"],
            &["--span", "half-width in volts"],
        ),
        (
            &["--dip", "neg", "--around", "NaN"],
            &["--around", "±100 V"],
        ),
        (
            &["--dip", "neg", "--around", "x"],
            &["--around", "bias in volts"],
        ),
        (
            &["--dip", "neg", "--bandwidth", "0"],
            &["--bandwidth", "0.1 … 1000"],
        ),
        (
            &["--dip", "neg", "--bandwidth", ""],
            &["--bandwidth", "rate in s⁻¹"],
        ),
        (&["--dip", "neg", "--ff-after", "-1"], &["--ff-after"]),
        (&["--dip", "neg", "--record", "d"], &["--hold"]),
        (&["--dip", "neg", "--hold"], &["--record"]),
        (&["--dip", "neg", "--limit", "soon"], &["--limit"]),
        (
            &["--dip", "neg", "--pass-time", "0s"],
            &["--pass-time", "positive duration"],
        ),
        (
            &["--dip", "neg", "--pass-time", "10us"],
            &["--pass-time", "1 ms … 1 h"],
        ),
        (
            &["--dip", "neg", "--pass-time", "2h"],
            &["--pass-time", "1 ms … 1 h"],
        ),
        (
            &["--dip", "neg", "--pass-time", "soon"],
            &["--pass-time", "unit"],
        ),
        (&[], &["--dip"]),
        (
            &["--dip", "neg", "--feedforward-source", "predict"],
            &[
                "--feedforward-source",
                "previous_pass, same_direction, both_passes, predicted",
            ],
        ),
        (
            &["--dip", "neg", "--feedforward-source", ""],
            &["--feedforward-source"],
        ),
        // A source for a feedforward that stays off would be ignored.
        (
            &[
                "--dip",
                "neg",
                "--ff-after",
                "0",
                "--feedforward-source",
                "predicted",
            ],
            &["--feedforward-source", "--ff-after 0"],
        ),
    ] {
        let mut full = vec!["ctl", "--port", port, "lock"];
        full.extend_from_slice(args);
        let out = sqdm(&full);
        // `sqdm ctl`'s exit code for a command line that does not parse.
        fails_with(&out, 4, says);
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(
            !err.contains("no-such-port"),
            "{args:?}: the port was tried: {err}"
        );
    }
    // A good command line reaches the port, which does not exist: exit 3,
    // the JSON on stdout says why.
    let out = sqdm(&["ctl", "--port", port, "lock", "--dip", "pos"]);
    assert_eq!(out.status.code(), Some(3), "{out:?}");
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["ok"], false);
}

#[test]
fn bad_faults_are_refused_before_the_board_starts() {
    for (value, says) in [
        ("dip-jump:5", "dip-jump:LINE:WIDTHS"),
        ("dip-jump", "dip-jump:LINE:WIDTHS"),
        ("dip-jump:5:10:2", "dip-jump:LINE:WIDTHS"),
        ("tip-crash:1:2", "no fault I can inject"),
        ("", "no fault I can inject"),
        (
            "dip-jump:x:10",
            "line \"x\": must be a line number 0 … 65535",
        ),
        ("dip-jump:-1:10", "must be a line number"),
        ("dip-jump:5:ten", "widths \"ten\""),
        ("dip-jump:5:0", "non-zero"),
        ("dip-jump:5:inf", "within ±1000"),
        ("dip-jump:5:1e6", "within ±1000"),
    ] {
        let flag = format!("--fault={value}");
        let out = sqdm(&["emulate", "--duration", "1s", &flag]);
        fails_with(&out, 2, &["--fault", says]);
    }
    // In range for the parser, beyond the scan: the board's own check.
    let out = sqdm(&["emulate", "--pixels", "20", "--fault", "dip-jump:25:3"]);
    fails_with(&out, 1, &["dip-jump:25:3", "lines 0 … 19", "--pixels 20"]);
}
