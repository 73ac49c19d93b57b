//! `--noise-asd` and `--ts` as a newcomer meets them on `simulate`,
//! `emulate` and `tune`: every bad value is one line naming the flag and
//! its range, before any work (no output directory, no board); a good
//! value reaches the plant as σ = asd·√(1/(2·Ts)).

use std::path::PathBuf;

mod common;
use common::{fails_with, sqdm};

fn out_dir(name: &str) -> PathBuf {
    common::out_dir("noise-and-rate", name)
}

#[test]
fn bad_noise_densities_are_refused_by_every_command_that_has_the_flag() {
    for command in [
        &["simulate"][..],
        &["emulate"],
        &["tune", "--synthetic"],
        &["pil"],
    ] {
        for (value, says) in [
            ("abc", "expected a number of Hz/√Hz"),
            ("", "expected a number of Hz/√Hz"),
            ("-1", "must lie in [0, 0.1] Hz/√Hz"),
            ("1", "must lie in [0, 0.1] Hz/√Hz"),
            ("1e300", "must lie in [0, 0.1] Hz/√Hz"),
            ("NaN", "must lie in [0, 0.1] Hz/√Hz"),
            ("inf", "must lie in [0, 0.1] Hz/√Hz"),
        ] {
            let flag = format!("--noise-asd={value}");
            let mut args = command.to_vec();
            args.push(&flag);
            // A usage error: clap's exit code 2, the flag and the value named.
            fails_with(&sqdm(&args), 2, &["--noise-asd", says]);
        }
    }
}

#[test]
fn tune_needs_a_positive_density_and_one_noise_flag() {
    fails_with(
        &sqdm(&["tune", "--synthetic", "--noise-asd", "0"]),
        1,
        &["--noise-asd 0: ", "must be positive"],
    );
    fails_with(
        &sqdm(&[
            "tune",
            "--synthetic",
            "--noise-asd",
            "3e-3",
            "--noise-sigma",
            "0.03",
        ]),
        2,
        &["--noise-asd", "cannot be used with", "--noise-sigma"],
    );
}

#[test]
fn sample_periods_out_of_range_are_refused_in_the_users_units() {
    let out = out_dir("ts");
    let o = out.to_str().unwrap();
    for (args, says) in [
        (
            vec!["simulate", "--ts", "1h", "--out", o],
            "--ts 1 h: must lie in 10 µs … 1 s",
        ),
        (
            vec!["simulate", "--ts", "1us", "--out", o],
            "--ts 1 µs: must lie in 10 µs … 1 s",
        ),
        (
            vec!["tune", "--synthetic", "--ts", "2s"],
            "--ts 2 s: must lie in 10 µs … 1 s",
        ),
        (
            vec!["emulate", "--ts", "20ms"],
            "--ts 20 ms: must lie in 50 µs … 10 ms",
        ),
        (
            vec!["emulate", "--ts", "10us"],
            "--ts 10 µs: must lie in 50 µs … 10 ms",
        ),
        // Before QEMU is looked for (an ELF that does not exist).
        (
            vec!["pil", "--ts", "20ms", "--elf", "/nonexistent"],
            "--ts 20 ms: must lie in 50 µs … 10 ms",
        ),
    ] {
        fails_with(&sqdm(&args), 1, &[says]);
    }
    assert!(!out.exists(), "nothing written before the check");
    fails_with(
        &sqdm(&["simulate", "--ts", "fast"]),
        2,
        &["--ts", "expected a number"],
    );
}

#[test]
fn a_noise_density_becomes_sigma_per_sample_at_the_runs_period() {
    // 3 mHz/√Hz at 1 ms: σ = 3e-3·√(1/(2·1e-3)) = 0.0671 Hz per sample
    // (at 5 ms it is the paper's 0.03 Hz).
    let out = out_dir("asd");
    let run = sqdm(&[
        "simulate",
        "--pixels",
        "16",
        "--scan-time",
        "1min",
        "--ts",
        "1ms",
        "--noise-asd",
        "3e-3",
        "--controller",
        "tracker",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        run.status.success(),
        "{}",
        String::from_utf8_lossy(&run.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap();
    let sigma = report["plant"]["noise_sigma"].as_f64().unwrap();
    assert!(
        (sigma - 3e-3 * (0.5f64 / 1e-3).sqrt()).abs() < 1e-6,
        "σ = {sigma}"
    );
    assert_eq!(report["noise_asd_hz_per_sqrt_hz"].as_f64(), Some(3e-3));
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(stdout.contains("Ts = 1 ms"), "{stdout}");

    // tune derives its controller for the σ the density gives at its --ts:
    // 4× the period, half the σ, and the same sweep.
    let derive = |ts: &str| -> serde_json::Value {
        let o = sqdm(&[
            "tune",
            "--synthetic",
            "--noise-asd",
            "3e-3",
            "--ts",
            ts,
            "--json",
        ]);
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        serde_json::from_slice(&o.stdout).unwrap()
    };
    let (fast, slow) = (derive("1ms"), derive("4ms"));
    assert_eq!(
        fast["fit"], slow["fit"],
        "the synthetic sweep does not depend on --ts"
    );
    let sigma = |d: &serde_json::Value| d["derived"]["noise_sigma"].as_f64().unwrap();
    assert!(
        (sigma(&fast) - 3e-3 * (0.5f64 / 1e-3).sqrt()).abs() < 1e-6,
        "{}",
        sigma(&fast)
    );
    assert!((sigma(&fast) / sigma(&slow) - 2.0).abs() < 1e-5);
}
