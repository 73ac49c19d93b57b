//! What the command-line tests share: running the `sqdm` binary and
//! judging a refusal the way a newcomer reads it (the first line of
//! stderr, `error: …`, naming the flag and its range).
// Each test crate uses some of these.
#![allow(dead_code)]

use std::path::PathBuf;

use sqdm_host::sim::run::SimConfig;
use sqdm_host::sim::sample::BuiltIn;
use std::process::{Command, Output};

/// Runs the `sqdm` binary of this build with `args`.
pub fn sqdm(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_sqdm"))
        .args(args)
        .output()
        .unwrap()
}

/// A fresh (removed, not created) folder `group/name` under the target's
/// test directory.
pub fn out_dir(group: &str, name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join(group)
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Fails with exit `code`, stderr starting `error: `, and every one of
/// `needles` in its first `lines` lines (clap names a missing flag on the
/// line after "required arguments", so some refusals need two).
pub fn fails_within(out: &Output, code: i32, lines: usize, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(code), "{out:?}");
    assert!(err.starts_with("error: "), "{err}");
    let said: String = err.lines().take(lines).collect::<Vec<_>>().join(" ");
    for n in needles {
        assert!(said.contains(n), "{n:?} not in {said:?}");
    }
}

/// [`fails_within`] its first line.
pub fn fails_with(out: &Output, code: i32, needles: &[&str]) {
    fails_within(out, code, 1, needles);
}

/// [`fails_with`], and stderr is that one line only.
pub fn fails_with_one_line(out: &Output, code: i32, needles: &[&str]) {
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(err.lines().count(), 1, "one line: {err}");
    fails_with(out, code, needles);
}

/// The paper's set-up on built-in `sample` at `pixels` px over 600 Å,
/// `scan_time_s` per dip map, the tracker alone.
pub fn tracker_scan(sample: BuiltIn, pixels: usize, scan_time_s: f64) -> SimConfig {
    let built = sample
        .build(pixels, 600.0, &sqdm_core::PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(built);
    cfg.scan_time_s = scan_time_s;
    cfg.laws = vec!["tracker"];
    cfg
}
