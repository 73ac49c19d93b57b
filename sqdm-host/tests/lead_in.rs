//! The lead-in (`--lead-in-lines`, `--lead-in-pass-time`) as a newcomer
//! meets it: every bad value is refused in one line naming the flag and
//! its range, before any work; its time is in the scan time; and on the
//! step at 10 min per map, where a scan without one loses the dip on its
//! first line (the feedback alone cannot follow the 60 mV edge there), a
//! slow lead-in line teaches the feedforward the edge before the frame.
#![allow(clippy::unwrap_used)]

use sqdm_core::FeedforwardSource;
use sqdm_host::sim::run::{simulate, LEAD_IN_SCAN_TIME_S};
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::{fails_with, fails_with_one_line, fails_within, sqdm};

#[test]
fn bad_lead_ins_are_refused_before_any_work() {
    let out = common::out_dir("lead_in", "refused");
    let o = out.to_str().unwrap();
    let simulate = |extra: &[&str]| {
        let mut args = vec!["simulate", "--scan-time", "10min", "--out", o];
        args.extend_from_slice(extra);
        sqdm(&args)
    };
    // Not a count, negative, beyond the range: clap names the flag.
    for bad in ["x", "-1", "2000", "1.5", ""] {
        let flag = format!("--lead-in-lines={bad}");
        fails_with(&simulate(&[&flag]), 2, &["--lead-in-lines"]);
        fails_with(&sqdm(&["emulate", &flag]), 2, &["--lead-in-lines"]);
        fails_with(&sqdm(&["pil", &flag]), 2, &["--lead-in-lines"]);
        // `sqdm ctl` exits 4 on a usage error.
        fails_with(
            &sqdm(&[
                "ctl",
                "--port",
                "/dev/null",
                "record",
                "--lines",
                "2",
                &flag,
            ]),
            4,
            &["--lead-in-lines"],
        );
    }
    fails_with(&simulate(&["--lead-in-lines", "2000"]), 2, &["0..=1024"]);
    // `ctl lock` takes it only for the recording of --hold.
    let lock = |extra: &[&str]| {
        let mut args = vec!["ctl", "--port", "/dev/null", "lock", "--dip", "neg"];
        args.extend_from_slice(extra);
        sqdm(&args)
    };
    fails_with(&lock(&["--lead-in-lines", "-3"]), 4, &["--lead-in-lines"]);
    fails_within(&lock(&["--lead-in-lines", "2"]), 4, 3, &["--hold"]);
    // A lead-in time without a lead-in would be silently ignored.
    fails_with_one_line(
        &simulate(&["--lead-in-pass-time", "18s"]),
        1,
        &["--lead-in-pass-time", "--lead-in-lines 0"],
    );
    fails_with_one_line(
        &sqdm(&["emulate", "--lead-in-pass-time", "18s"]),
        1,
        &["--lead-in-pass-time", "--lead-in-lines 0"],
    );
    // Not a duration.
    fails_with(
        &simulate(&["--lead-in-lines", "1", "--lead-in-pass-time", "slow"]),
        2,
        &["--lead-in-pass-time"],
    );
    // Faster than one sample per pixel (200 px at 5 ms need 1 s).
    fails_with_one_line(
        &simulate(&["--lead-in-lines", "1", "--lead-in-pass-time", "100ms"]),
        1,
        &["--lead-in-pass-time 100ms", "1s"],
    );
    fails_with_one_line(
        &sqdm(&[
            "emulate",
            "--lead-in-lines",
            "1",
            "--lead-in-pass-time",
            "1ms",
        ]),
        1,
        &["--lead-in-pass-time", "1 h"],
    );
    // A lead-in that takes the whole scan time.
    fails_with_one_line(
        &simulate(&["--lead-in-lines", "30", "--lead-in-pass-time", "10s"]),
        1,
        &["--lead-in-lines 30", "10min", "--scan-time"],
    );
    assert!(!out.exists(), "a refused run made {}", out.display());
}

#[test]
fn a_slow_lead_in_keeps_the_step_at_10_min_on_the_dip() {
    let mut cfg = common::tracker_scan(BuiltIn::Step, 200, 600.0);
    cfg.params.feedforward_source = Some(FeedforwardSource::SameDirection);
    let run = |lead_in_lines| {
        let mut c = cfg.clone();
        c.lead_in_lines = lead_in_lines;
        // Conservation of the scan time: the lead-in's passes at their own
        // speed and the frame's at theirs fill --scan-time.
        let g = c.microscope().unwrap().generator().unwrap();
        let spent = g.samples_per_frame() as f64 * c.ts;
        assert!((spent - c.scan_time_s).abs() < 1.0, "{spent} s");
        if lead_in_lines > 0 {
            let lead = LEAD_IN_SCAN_TIME_S / 400.0;
            assert_eq!(c.lead_in_pass_s(), lead);
            assert!((c.pass_time_s() - (600.0 - 2.0 * lead) / 400.0).abs() < 1e-12);
        }
        let o = simulate(&c, &|_| {}).unwrap();
        let recovered = o.recovered_pixels();
        let in_lead_in = o.lead_in_recovering_samples();
        (o.potentials[0].record.clone(), recovered, in_lead_in)
    };
    let (plain, plain_recovered, _) = run(0);
    let (led, recovered, in_lead_in) = run(1);
    eprintln!(
        "Φ*: without a lead-in {:.2} dB ({plain_recovered} px recovered), with one {:.2} dB \
         ({recovered} px)",
        plain.psnr_db, led.psnr_db
    );
    // Without it the first line loses the dip, and the same-direction
    // feedforward, which learns the loss, never lets go of it.
    assert!(plain_recovered > 1000 && plain.lost, "{plain_recovered} px");
    // With it nothing is lost, in the frame or in the lead-in, and the
    // image is that of a scan on the dip (measured 55.46 dB).
    assert_eq!((recovered, in_lead_in), (0, 0));
    assert!(!led.lost && led.psnr_db > 50.0, "{:.2} dB", led.psnr_db);
}
