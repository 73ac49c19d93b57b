//! `sqdm grid` (issue 13): grid spectroscopy to V∓ and Φ* maps.
//!
//! Accuracy against independent truth: the fixture `grid.3ds` (written from
//! the published layout by another program) against its truth `.npy`
//! files, and `sqdm grid --synthetic` against minima computed here from the
//! sample map with the core's spectrum model. Failed pixels, `--fill
//! nearest`, `sqdm simulate` on the maps, and every newcomer mistake.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use sqdm_core::{Dip, PotentialReference, Spectrum};
use sqdm_host::grid::{synthetic_grid, SyntheticOptions};
use sqdm_host::io::grid3ds::{encode_3ds, write_3ds};
use sqdm_host::io::{read_npy, Map2};
use sqdm_host::sim::sample::BuiltIn;
use std::path::{Path, PathBuf};
use std::process::Command;

const L: f64 = 600e-10;

fn fixture(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nanonis/synthetic")
        .join(rel)
}

fn out_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("grid-tests")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn sqdm(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sqdm"))
        .args(args)
        .output()
        .unwrap()
}

fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

fn fails_with(out: &std::process::Output, needles: &[&str]) {
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    for n in needles {
        assert!(lines[0].contains(n), "{n:?} not in {err}");
    }
}

fn npy(dir: &Path, name: &str) -> Map2 {
    read_npy(dir.join(name), L, L).unwrap()
}

fn rms(a: &Map2, b: &Map2) -> f64 {
    assert_eq!(a.shape(), b.shape());
    let n = a.data().len() as f64;
    (a.data()
        .iter()
        .zip(b.data())
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f64>()
        / n)
        .sqrt()
}

fn report(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("report.json")).unwrap()).unwrap()
}

#[test]
fn fixture_grid_matches_its_truth() {
    let dir = out_dir("fixture");
    let g = fixture("grid.3ds");
    ok(&sqdm(&[
        "grid",
        g.to_str().unwrap(),
        "--out",
        dir.to_str().unwrap(),
    ]));
    let r = report(&dir);
    assert_eq!(r["format_version"], 1);
    assert_eq!(r["counts"]["pixels"], 256);
    assert_eq!(r["counts"]["failed_pixels"], 0);
    assert_eq!(r["grid"]["points"], 1400);
    for f in r["files"].as_array().unwrap() {
        assert!(dir.join(f.as_str().unwrap()).is_file(), "{f}");
    }
    let e = [
        rms(
            &npy(&dir, "vneg.npy"),
            &read_npy(fixture("grid_vneg_min.npy"), L, L).unwrap(),
        ),
        rms(
            &npy(&dir, "vpos.npy"),
            &read_npy(fixture("grid_vpos_min.npy"), L, L).unwrap(),
        ),
        rms(
            &npy(&dir, "vneg_param.npy"),
            &read_npy(fixture("grid_vneg_param.npy"), L, L).unwrap(),
        ),
        rms(
            &npy(&dir, "vpos_param.npy"),
            &read_npy(fixture("grid_vpos_param.npy"), L, L).unwrap(),
        ),
    ];
    println!(
        "fixture grid.3ds RMS: V_min⁻ {:.3} mV, V_min⁺ {:.3} mV, V⁻ {:.3} mV, V⁺ {:.3} mV",
        e[0] * 1e3,
        e[1] * 1e3,
        e[2] * 1e3,
        e[3] * 1e3
    );
    assert!(e[0] < 1e-3, "V_min⁻ RMS {} V", e[0]);
    assert!(e[1] < 2e-3, "V_min⁺ RMS {} V", e[1]);
    assert!(e[2] < 1e-3 && e[3] < 2e-3, "{e:?}");
    // The fitted standard errors are of the size of the errors (within 3×).
    let se = npy(&dir, "vneg_stderr.npy");
    let mean_se = se.data().iter().sum::<f64>() / 256.0;
    assert!(
        mean_se > e[0] / 3.0 && mean_se < 3.0 * e[0],
        "{mean_se} vs {}",
        e[0]
    );
}

#[test]
fn synthetic_grid_recovers_the_minima() {
    let dir = out_dir("synthetic");
    let text = ok(&sqdm(&[
        "grid",
        "--synthetic",
        "--pixels",
        "16",
        "--points",
        "1400",
        "--noise",
        "0.03",
        "--seed",
        "3",
        "--out",
        dir.to_str().unwrap(),
    ]));
    assert!(text.contains("256 pixels"), "{text}");
    // The truth, computed here: the island sample's dip positions and the
    // core model's minima next to them.
    let r = PotentialReference::paper();
    let sample = BuiltIn::Island.build(16, 600.0, &r).unwrap();
    let s = Spectrum::paper();
    let minima = |dip| {
        let v: Vec<f64> = sample
            .dip_positions()
            .iter()
            .map(|d| s.dip_minimum(dip, *d).unwrap())
            .collect();
        Map2::new(16, 16, v, L, L).unwrap()
    };
    let (vneg, vpos) = (npy(&dir, "vneg.npy"), npy(&dir, "vpos.npy"));
    let en = rms(&vneg, &minima(Dip::Negative));
    let ep = rms(&vpos, &minima(Dip::Positive));
    let epn = rms(&npy(&dir, "vneg_param.npy"), &sample.v_neg);
    let epp = rms(&npy(&dir, "vpos_param.npy"), &sample.v_pos);
    println!(
        "synthetic 16×16, 1400 points, σ = 0.03 Hz: RMS V_min⁻ {:.3} mV, V_min⁺ {:.3} mV; V⁻ {:.3} mV, V⁺ {:.3} mV",
        en * 1e3,
        ep * 1e3,
        epn * 1e3,
        epp * 1e3
    );
    assert!(en < 1e-3, "V_min⁻ RMS {en} V");
    assert!(ep < 2e-3, "V_min⁺ RMS {ep} V");
    // Φ* is eq. (SQDM) of the minima, pixel by pixel.
    let phi = npy(&dir, "phi.npy");
    for ((p, n), q) in phi.data().iter().zip(vneg.data()).zip(vpos.data()) {
        assert!((p - r.phi_star(*n, *q)).abs() < 1e-12);
    }
    // The truth maps written beside the grid agree with the ones here.
    assert!(rms(&npy(&dir, "truth_vneg.npy"), &minima(Dip::Negative)) < 1e-12);
    assert!(dir.join("synthetic.3ds").is_file());
    assert!(report(&dir)["time"]["wall_per_pixel_s"].as_f64().unwrap() > 0.0);
}

/// A synthetic grid with pixel (2, 3) flat (no dips) and pixel (5, 1)
/// holding a NaN.
fn damaged_grid(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).unwrap();
    let opts = SyntheticOptions {
        pixels: 8,
        points: 1400,
        ..SyntheticOptions::default()
    };
    let (mut g, _) = synthetic_grid(&opts).unwrap();
    let per = g.points * g.channels.len();
    let df = |p: usize| p * per + g.points..(p + 1) * per;
    for v in &mut g.data[df(3 * 8 + 2)] {
        *v = -6.0;
    }
    g.data[df(8 + 5).start + 700] = f32::NAN;
    let path = dir.join("damaged.3ds");
    write_3ds(&path, &g).unwrap();
    path
}

#[test]
fn failed_pixels_are_nan_counted_and_filled_only_on_request() {
    let base = out_dir("damaged");
    let grid = damaged_grid(&base);
    let plain = base.join("plain");
    ok(&sqdm(&[
        "grid",
        grid.to_str().unwrap(),
        "--out",
        plain.to_str().unwrap(),
    ]));
    let r = report(&plain);
    assert_eq!(r["counts"]["failed_pixels"], 2);
    assert_eq!(r["counts"]["filled"], 0);
    let failed: Vec<(u64, u64)> = r["failed"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| (f["x"].as_u64().unwrap(), f["y"].as_u64().unwrap()))
        .collect();
    assert_eq!(failed, vec![(5, 1), (2, 3)]);
    assert!(r["failed"][0]["reason"].as_str().unwrap().contains("NaN"));
    let vneg = read_npy(plain.join("vneg.npy"), L, L).unwrap();
    assert!(vneg.get(2, 3).unwrap().is_nan() && vneg.get(5, 1).unwrap().is_nan());
    assert_eq!(vneg.non_finite_count(), 2);
    // Filled: the mean of the four nearest neighbours, listed.
    let filled = base.join("filled");
    ok(&sqdm(&[
        "grid",
        grid.to_str().unwrap(),
        "--fill",
        "nearest",
        "--out",
        filled.to_str().unwrap(),
    ]));
    let r = report(&filled);
    assert_eq!(r["counts"]["failed_pixels"], 2);
    assert_eq!(r["counts"]["filled"], 8, "2 pixels × 4 maps");
    let v = read_npy(filled.join("vneg.npy"), L, L).unwrap();
    let g = |x, y| vneg.get(x, y).unwrap();
    let want = (g(1, 3) + g(3, 3) + g(2, 2) + g(2, 4)) / 4.0;
    assert!((v.get(2, 3).unwrap() - want).abs() < 1e-12);
    assert_eq!(v.non_finite_count(), 0);
    // The standard errors are not invented for the filled pixels.
    let se = read_npy(filled.join("vneg_stderr.npy"), L, L).unwrap();
    assert!(se.get(2, 3).unwrap().is_nan());
}

#[test]
fn simulate_takes_the_maps_and_refuses_nan() {
    let base = out_dir("simulate");
    let grid = damaged_grid(&base);
    let maps = base.join("maps");
    ok(&sqdm(&[
        "grid",
        grid.to_str().unwrap(),
        "--out",
        maps.to_str().unwrap(),
    ]));
    let (n, p) = (maps.join("vneg_param.npy"), maps.join("vpos_param.npy"));
    let sim = |n: &Path, p: &Path| {
        sqdm(&[
            "simulate",
            "--vneg",
            n.to_str().unwrap(),
            "--vpos",
            p.to_str().unwrap(),
            "--scan-time",
            "1min",
            "--out",
            base.join("sim").to_str().unwrap(),
        ])
    };
    fails_with(
        &sim(&n, &p),
        &["vneg_param.npy: pixel (x, y) = (5, 1) is NaN"],
    );
    let filled = base.join("filled");
    ok(&sqdm(&[
        "grid",
        grid.to_str().unwrap(),
        "--fill",
        "nearest",
        "--out",
        filled.to_str().unwrap(),
    ]));
    let text = ok(&sim(
        &filled.join("vneg_param.npy"),
        &filled.join("vpos_param.npy"),
    ));
    assert!(text.contains("8×8 px"), "{text}");
}

#[test]
fn newcomer_mistakes_get_one_line_errors_before_any_work() {
    let base = out_dir("mistakes");
    std::fs::create_dir_all(&base).unwrap();
    let out = base.join("out");
    let o = out.to_str().unwrap();
    let write = |name: &str, bytes: &[u8]| {
        let p = base.join(name);
        std::fs::write(&p, bytes).unwrap();
        p
    };
    let grid = |f: &Path, extra: &[&str]| {
        let mut a = vec!["grid", f.to_str().unwrap(), "--out", o];
        a.extend_from_slice(extra);
        sqdm(&a)
    };
    let fx = fixture("grid.3ds");
    let bytes = std::fs::read(&fx).unwrap();
    // Truncated binary: the incomplete pixel is named.
    let cut = write("cut.3ds", &bytes[..bytes.len() - 5000]);
    fails_with(
        &grid(&cut, &[]),
        &[
            "cut.3ds: truncated grid",
            "pixel (x 15, y 15) is incomplete",
        ],
    );
    // Empty file, a spectrum instead of a grid, a missing file.
    fails_with(
        &grid(&write("empty.3ds", b""), &[]),
        &["empty.3ds: no :HEADER_END: line"],
    );
    let dat =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/nanonis/Bias-Spectroscopy002.dat");
    fails_with(
        &grid(&dat, &[]),
        &["Bias-Spectroscopy002.dat: no :HEADER_END: line"],
    );
    fails_with(&grid(&base.join("nope.3ds"), &[]), &["nope.3ds: "]);
    // A missing channel: the channels are listed.
    fails_with(
        &grid(&fx, &["--column", "OC M2 Freq. Shift (Hz)"]),
        &[
            "no column \"OC M2 Freq. Shift (Hz)\"",
            "\"Current (A)\", \"OC M1 Freq. Shift (Hz)\"",
        ],
    );
    fails_with(&grid(&fx, &["--bwd"]), &["no backward column"]);
    // Header values out of range, wrong type.
    let text = String::from_utf8_lossy(&bytes[..600]).to_string();
    let header_end = text.find(":HEADER_END:").unwrap();
    let with_header = |h: &str| {
        let mut b = h.as_bytes().to_vec();
        b.extend_from_slice(&bytes[header_end..]);
        b
    };
    let h = &text[..header_end];
    let huge = write(
        "huge.3ds",
        &with_header(&h.replace("16 x 16", "99999 x 16")),
    );
    fails_with(
        &grid(&huge, &[]),
        &["huge.3ds:1: Grid dim = \"99999 x 16\"", "1 … 4096 pixels"],
    );
    let word = write(
        "word.3ds",
        &with_header(&h.replace("Points=1400", "Points=many")),
    );
    fails_with(
        &grid(&word, &[]),
        &["word.3ds:9: Points = \"many\" is not a whole number"],
    );
    let z = write(
        "z.3ds",
        &with_header(&h.replace("Sweep Signal=\"Bias (V)\"", "Sweep Signal=\"Z (m)\"")),
    );
    fails_with(&grid(&z, &[]), &["z.3ds: the sweep signal is \"Z (m)\""]);
    // Nothing was written by any of them.
    assert!(!out.exists());
    // Options: range checks, synthetic-only options, clap's type errors.
    let syn = |extra: &[&str]| {
        let mut a = vec!["grid", "--synthetic", "--out", o];
        a.extend_from_slice(extra);
        sqdm(&a)
    };
    fails_with(
        &syn(&["--pixels", "1"]),
        &["--pixels 1: must lie in 2..=256"],
    );
    fails_with(
        &syn(&["--pixels", "100000"]),
        &["--pixels 100000: must lie in 2..=256"],
    );
    fails_with(
        &syn(&["--points", "5"]),
        &["--points 5: must lie in 12..=100000"],
    );
    fails_with(
        &syn(&["--noise=-1"]),
        &["--noise -1: must lie in 0 … 10 Hz"],
    );
    fails_with(
        &syn(&["--noise", "NaN"]),
        &["--noise NaN: must lie in 0 … 10 Hz"],
    );
    fails_with(
        &syn(&["--range", "5,5"]),
        &["--range \"5,5\": need two different voltages"],
    );
    fails_with(&syn(&["--range", "-1600,4600"]), &["within -100 … 100 V"]);
    fails_with(
        &syn(&["--noise-sigma", "0"]),
        &["--noise-sigma 0: must be a positive number"],
    );
    fails_with(
        &grid(&fx, &["--pixels", "8"]),
        &["--pixels applies to --synthetic grids only"],
    );
    assert!(!out.exists());
    let bad_type = syn(&["--pixels", "abc"]);
    assert_eq!(bad_type.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad_type.stderr).contains("invalid value 'abc' for '--pixels"));
    let both = sqdm(&["grid", fx.to_str().unwrap(), "--synthetic", "--out", o]);
    assert_eq!(both.status.code(), Some(2));
    // --out naming a file.
    let file = write("file.txt", b"x");
    fails_with(
        &sqdm(&[
            "grid",
            fx.to_str().unwrap(),
            "--out",
            file.to_str().unwrap(),
        ]),
        &["is a file; give a directory"],
    );
}

#[test]
fn written_grid_reads_back_bit_for_bit() {
    let (g, _) = synthetic_grid(&SyntheticOptions {
        pixels: 3,
        points: 20,
        ..SyntheticOptions::default()
    })
    .unwrap();
    let b = encode_3ds(&g);
    let back = sqdm_host::io::grid3ds::parse_3ds(Path::new("x.3ds"), &b).unwrap();
    assert_eq!((back.params, back.data), (g.params, g.data));
    assert_eq!((back.nx, back.ny, back.points), (3, 3, 20));
    assert_eq!(back.channels, g.channels);
    assert_eq!(back.size_m, g.size_m);
}
