//! `--drift VX,VY` on `simulate` and `emulate`, and `sqdm potential
//! --register`: bad values are one line naming the flag and its range,
//! before any work; a drifting simulation's V⁺ map is shifted from its V⁻
//! map by what the drift and the raster's timing give, registration finds
//! that shift and improves Φ*.

use std::path::{Path, PathBuf};
use std::process::Output;

mod common;
use common::{fails_with, sqdm};

fn out_dir(name: &str) -> PathBuf {
    common::out_dir("drift", name)
}

#[test]
fn bad_drifts_are_refused_before_any_work() {
    let out = out_dir("refused");
    let out_s = out.to_str().unwrap();
    for command in [&["simulate", "--out", out_s][..], &["emulate"]] {
        for value in [
            "1,x", "x,1", "1", "1,2,3", "", ",", "nan,0", "0,NaN", "inf,0", "0,-inf", "1001,0",
            "0,-1e4", "1e300,0",
        ] {
            let flag = format!("--drift={value}");
            let mut args = command.to_vec();
            args.push(&flag);
            fails_with(
                &sqdm(&args),
                2,
                &["--drift", "expected two numbers VX,VY in Å/min", "±1000"],
            );
        }
    }
    assert!(!out.exists(), "a refused run made {}", out.display());
    // The limits themselves and negative velocities are fine (emulate
    // parses them: check its config through a refused later flag).
    let ok = sqdm(&["emulate", "--drift", "-1000,1000", "--pixels", "1"]);
    fails_with(&ok, 1, &["--pixels 1"]);
}

fn json(out: &Output) -> serde_json::Value {
    assert!(out.status.success(), "{out:?}");
    serde_json::from_slice(&out.stdout).unwrap()
}

fn potential(dir: &Path, register: bool) -> serde_json::Value {
    let p = |f: &str| dir.join(f).to_str().unwrap().to_string();
    let (neg, pos, truth, out) = (
        p("neg_tracker_ff.npy"),
        p("pos_tracker_ff.npy"),
        p("truth"),
        p(if register { "phi_reg" } else { "phi" }),
    );
    let mut args = vec![
        "potential",
        "--vneg",
        &neg,
        "--vpos",
        &pos,
        "--truth",
        &truth,
        "--out",
        &out,
    ];
    if register {
        args.push("--register");
    }
    json(&sqdm(&args))
}

#[test]
fn a_drifting_scan_is_shifted_by_the_drift_and_registration_finds_it() {
    // The island at 100 px over 600 Å (pitch 6 Å), 30 min per dip map,
    // drifting 2 Å/min along x and −1 Å/min along y.
    let dir = out_dir("island");
    let d = dir.to_str().unwrap();
    let run = sqdm(&[
        "simulate",
        "--controller",
        "tracker",
        "--pixels",
        "100",
        "--scan-time",
        "30min",
        "--drift",
        "2,-1",
        "--out",
        d,
    ]);
    assert!(run.status.success(), "{run:?}");
    let text = String::from_utf8_lossy(&run.stdout);
    println!("{text}");
    assert!(text.contains("moved by (60.00, -30.00) Å"), "{text}");

    // Expected, from the geometry alone: the V⁺ scan starts T = 1800 s after
    // the V⁻ scan, so the sample has moved on by v·T = (60, −30) Å. Its row
    // r + k is scanned k line times T_line = 18 s after row r, while the
    // sample keeps moving: the V⁺ map matches the V⁻ map k rows on when
    //   k·pitch = vy·(T + k·T_line),   k = vy·T / (pitch − vy·T_line),
    // and along x the shift is vx·(T + k·T_line) / pitch.
    let (vx, vy) = (2.0 / 60.0, -1.0 / 60.0);
    let (t_map, t_line, pitch) = (1800.0, 18.0, 6.0);
    let k = vy * t_map / (pitch - vy * t_line);
    let expected = (vx * (t_map + k * t_line) / pitch, k);
    println!(
        "v·T_map = ({:.3}, {:.3}) px; with the slow axis's timing ({:.3}, {:.3}) px",
        vx * t_map / pitch,
        vy * t_map / pitch,
        expected.0,
        expected.1
    );

    let plain = potential(&dir, false);
    let reg = potential(&dir, true);
    let r = &reg["registration"];
    let (dx, dy) = (r["dx_px"].as_f64().unwrap(), r["dy_px"].as_f64().unwrap());
    println!("registration: {r}");
    assert!((dx - expected.0).abs() < 0.2, "dx {dx} vs {}", expected.0);
    assert!((dy - expected.1).abs() < 0.2, "dy {dy} vs {}", expected.1);
    assert!((r["dx_angstrom"].as_f64().unwrap() - dx * pitch).abs() < 1e-9);
    assert!(plain.get("registration").is_none());

    let psnr = |v: &serde_json::Value| v["phi_vs_truth"]["psnr_db"].as_f64().unwrap();
    let pixels = |v: &serde_json::Value| v["phi_vs_truth"]["pixels"].as_u64().unwrap();
    println!(
        "Φ* PSNR: sequential {:.2} dB ({} px), registered {:.2} dB ({} px)",
        psnr(&plain),
        pixels(&plain),
        psnr(&reg),
        pixels(&reg)
    );
    assert!(psnr(&reg) > psnr(&plain) + 6.0);
    // The pixels moved in from outside are left out.
    assert_eq!(pixels(&plain), 10_000);
    assert!(pixels(&reg) < 10_000 && pixels(&reg) > 8_000);
}

#[test]
fn register_refuses_flat_and_tiny_maps() {
    let dir = out_dir("flat");
    std::fs::create_dir_all(&dir).unwrap();
    let flat = dir.join("flat.csv");
    let rows: Vec<String> = (0..16).map(|_| vec!["-1.3"; 16].join(",")).collect();
    std::fs::write(&flat, rows.join("\n")).unwrap();
    let pos = dir.join("pos.csv");
    let rows: Vec<String> = (0..16)
        .map(|y| {
            (0..16)
                .map(|x| format!("{}", 4.3 + 1e-3 * ((x * y) % 7) as f64))
                .collect::<Vec<_>>()
                .join(",")
        })
        .collect();
    std::fs::write(&pos, rows.join("\n")).unwrap();
    let tiny = dir.join("tiny.csv");
    std::fs::write(&tiny, "-1.3,-1.2\n-1.2,-1.3\n").unwrap();
    let out = dir.join("phi");
    let (f, p, t, o) = (
        flat.to_str().unwrap(),
        pos.to_str().unwrap(),
        tiny.to_str().unwrap(),
        out.to_str().unwrap(),
    );
    let flat_run = sqdm(&[
        "potential",
        "--vneg",
        f,
        "--vpos",
        p,
        "--out",
        o,
        "--register",
    ]);
    fails_with(&flat_run, 1, &["--register", "flat", "no peak"]);
    let tiny_run = sqdm(&[
        "potential",
        "--vneg",
        t,
        "--vpos",
        t,
        "--out",
        o,
        "--register",
    ]);
    fails_with(&tiny_run, 1, &["--register", "at least 8×8"]);
}

#[test]
fn emulate_says_its_truth_is_the_sample_at_the_start_when_it_drifts() {
    let truth = out_dir("emulate-truth");
    let t = truth.to_str().unwrap();
    let out = sqdm(&[
        "emulate",
        "--truth",
        t,
        "--drift",
        "0.5,0.2",
        "--pace",
        "fast",
        "--duration",
        "0.2s",
    ]);
    assert!(out.status.success(), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(
        err.contains("warning: --truth with --drift")
            && err.contains("the sample at the board's start")
            && err.contains("0.539 Å/min"),
        "{err}"
    );
    assert!(truth.join("vneg.npy").exists() && truth.join("vpos.npy").exists());
    // Without drift, no such warning.
    let still = sqdm(&[
        "emulate",
        "--truth",
        t,
        "--pace",
        "fast",
        "--duration",
        "0.2s",
    ]);
    assert!(still.status.success(), "{still:?}");
    assert!(!String::from_utf8_lossy(&still.stderr).contains("--drift"));
}
