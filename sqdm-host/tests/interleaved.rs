//! The interleaved scan of both dips (`--scan-order interleaved`,
//! `emulate --line-repeats 2 --dwell`, `pil --scan-order interleaved`,
//! `ctl lock --interleaved`) as a newcomer meets it: every bad value is
//! refused in one line naming the flag, before any work; and against the
//! sequential scan (the second method) at equal total time: the same
//! image without drift, a far better Φ* with drift.
#![allow(clippy::unwrap_used)]

use sqdm_core::PotentialReference;
use sqdm_hal::emulation::Drift;
use sqdm_host::sim::run::{simulate, ScanOrder, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::{fails_with, fails_with_one_line, sqdm};

#[test]
fn bad_interleaving_options_are_refused_before_any_work() {
    let out = common::out_dir("interleaved", "refused");
    let o = out.to_str().unwrap();
    // A misspelt order: clap names the flag and the choices.
    let typo = sqdm(&["simulate", "--scan-order", "interleave", "--out", o]);
    fails_with(&typo, 2, &["--scan-order", "interleave"]);
    assert!(String::from_utf8_lossy(&typo.stderr).contains("sequential, interleaved"));
    // One dip cannot be interleaved.
    for dip in ["neg", "pos"] {
        let one = sqdm(&[
            "simulate",
            "--scan-order",
            "interleaved",
            "--dip",
            dip,
            "--out",
            o,
        ]);
        fails_with_one_line(&one, 1, &["--scan-order interleaved", "drop --dip"]);
    }
    // Too short for the rests: the scan time that leaves one sample per
    // pixel and pass after the 399 rests of 2.34 s (200 lines).
    let short = sqdm(&[
        "simulate",
        "--scan-order",
        "interleaved",
        "--scan-time",
        "10min",
        "--out",
        o,
    ]);
    fails_with_one_line(&short, 1, &["399 rests of 2.34 s", "--scan-time ≥ 868s"]);
    assert!(!out.exists(), "a refused run made {}", out.display());

    // The emulated scanner's multi-pass mode.
    fails_with(
        &sqdm(&["emulate", "--line-repeats", "3"]),
        2,
        &["--line-repeats", "3 is not in 1..=2"],
    );
    fails_with(
        &sqdm(&["emulate", "--line-repeats", "two"]),
        2,
        &["--line-repeats", "two"],
    );
    for bad in ["-1s", "0s", "nan", "1 parsec"] {
        let flag = format!("--dwell={bad}");
        fails_with(
            &sqdm(&["emulate", "--line-repeats", "2", &flag]),
            2,
            &["--dwell"],
        );
    }
    fails_with_one_line(
        &sqdm(&["emulate", "--line-repeats", "2", "--dwell", "2h"]),
        1,
        &["--dwell 7200 s", "0 s … 1 h"],
    );
    fails_with_one_line(
        &sqdm(&["emulate", "--dwell", "2s"]),
        1,
        &["--dwell", "--line-repeats 2"],
    );
    // PIL: both dips or the one of --dip.
    fails_with_one_line(
        &sqdm(&["pil", "--scan-order", "interleaved", "--dip", "pos"]),
        1,
        &["--dip", "drop --dip"],
    );
}

/// The island at 100 px, 1 h per dip map: sequential against interleaved
/// in the same total time, both dips, the tracker.
fn island(order: ScanOrder, drift: Drift) -> f64 {
    let sample = BuiltIn::Island
        .build(100, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(sample);
    cfg.scan_time_s = 3600.0;
    cfg.laws = vec!["tracker"];
    cfg.scan_order = order;
    cfg.drift = drift;
    let out = simulate(&cfg, &|_| {}).unwrap();
    let phi = &out.potentials[0].record;
    assert!(!phi.lost);
    phi.psnr_db
}

#[test]
fn interleaved_is_the_sequential_image_without_drift_and_far_better_with_it() {
    // Without drift the two orders differ only by the passes the rests
    // shorten (199 rests of 2.34 s in 2 h: 6.5 % less time per pass,
    // 0.3 dB of noise) and the noise drawn.
    let sequential = island(ScanOrder::Sequential, Drift::NONE);
    let interleaved = island(ScanOrder::Interleaved, Drift::NONE);
    assert!(
        (interleaved - sequential).abs() < 0.5,
        "sequential {sequential:.2} dB, interleaved {interleaved:.2} dB"
    );
    // With the drift, (0.5, 0.2) Å/min, the sequential V⁺ map is
    // of a sample moved (30, 12) Å = (5, 2) px on; the interleaved one
    // scans each line's V⁺ two 17 s passes and a rest after its V⁻:
    // 0.3 Å, 0.05 px. Measured: 77.07 / 76.63 dB without drift, 48.98 /
    // 59.17 dB with it (what remains is the drift within each map, which
    // both orders see).
    let drift = Drift::per_minute(0.5, 0.2);
    let sequential_d = island(ScanOrder::Sequential, drift);
    let interleaved_d = island(ScanOrder::Interleaved, drift);
    eprintln!(
        "Φ*: sequential {sequential:.2} / {sequential_d:.2} dB (drift), interleaved \
         {interleaved:.2} / {interleaved_d:.2} dB (drift)"
    );
    assert!(
        interleaved_d > sequential_d + 5.0,
        "with drift: sequential {sequential_d:.2} dB, interleaved {interleaved_d:.2} dB"
    );
}
