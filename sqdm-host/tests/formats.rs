//! Spectrum files (issue 13): the Nanonis `.dat`, Createc `.VERT` and CSV
//! readers on the shipped fixtures (a real Nanonis file and synthetic
//! files written independently from the published layouts, with their
//! truth) and on files written here from the core's spectrum model, and
//! `sqdm tune --sweep` on all of them: the fit must find V∓ within 1 mV
//! and the widths within 5 % of the truth. Every newcomer mistake gets an
//! exit status and a one-line message, before any work starts.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use sqdm_core::noise::Gaussian;
use sqdm_core::{DipPositions, Spectrum, SpectrumParams};
use sqdm_host::io::spectrum::{
    parse_spectrum, read_spectrum, SpectrumFormat, SpectrumOptions, NANONIS_DF_COLUMN,
};
use std::path::{Path, PathBuf};
use std::process::Command;

fn data(rel: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/nanonis")
        .join(rel)
}

fn out_dir(name: &str) -> PathBuf {
    let d = PathBuf::from(env!("CARGO_TARGET_TMPDIR"))
        .join("formats-tests")
        .join(name);
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn sqdm(args: &[&str], files: &[&Path]) -> std::process::Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_sqdm"));
    c.args(args);
    for f in files {
        c.arg(f);
    }
    c.output().unwrap()
}

/// `sqdm tune --json --sweep FILE [extra]`, parsed.
fn tune_json(file: &Path, extra: &[&str]) -> serde_json::Value {
    let mut args = vec!["tune", "--json"];
    args.extend_from_slice(extra);
    args.push("--sweep");
    let out = sqdm(&args, &[file]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    serde_json::from_slice(&out.stdout).unwrap()
}

/// Asserts failure with status 1 and exactly one stderr line
/// `error: …` containing every `needle`; returns the line.
fn fails_with(out: &std::process::Output, needles: &[&str]) -> String {
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    let err = String::from_utf8_lossy(&out.stderr).to_string();
    let lines: Vec<&str> = err.lines().collect();
    assert_eq!(lines.len(), 1, "one line expected: {err}");
    assert!(lines[0].starts_with("error: "), "{err}");
    for n in needles {
        assert!(lines[0].contains(n), "{n:?} not in {err}");
    }
    assert!(out.stdout.is_empty(), "no output on failure");
    lines[0].to_string()
}

// ------------------------------------------------------------- the model

/// Tab. I with the dips at `dips`, on `points` bias values over `range`,
/// with white noise σ (seeded).
fn model_sweep(
    range: (f64, f64),
    points: usize,
    dips: DipPositions,
    sigma: f64,
    seed: u64,
) -> Vec<(f64, f64)> {
    let s = Spectrum::paper();
    let mut g = Gaussian::new(seed);
    (0..points)
        .map(|i| {
            let v = range.0 + (range.1 - range.0) * i as f64 / (points - 1) as f64;
            (v, s.delta_f::<f64>(v, dips) + sigma * f64::from(g.sample()))
        })
        .collect()
}

const PAPER_DIPS: DipPositions = SpectrumParams::paper_positions();

/// V∓ within 1 mV and w∓ within 5 % of the truth.
fn assert_fit(j: &serde_json::Value, v: (f64, f64), w: (f64, f64), what: &str) {
    let f = &j["fit"];
    let get = |k: &str| f[k].as_f64().unwrap_or(f64::NAN);
    let (dn, dp) = (get("v_neg") - v.0, get("v_pos") - v.1);
    let (rn, rp) = (get("w_neg") / w.0 - 1.0, get("w_pos") / w.1 - 1.0);
    println!(
        "{what}: ΔV⁻ = {:+.3} mV, ΔV⁺ = {:+.3} mV, Δw⁻ = {:+.2} %, Δw⁺ = {:+.2} %",
        dn * 1e3,
        dp * 1e3,
        rn * 100.0,
        rp * 100.0
    );
    assert!(dn.abs() < 1e-3 && dp.abs() < 1e-3, "{what}: {dn} {dp}");
    assert!(rn.abs() < 0.05 && rp.abs() < 0.05, "{what}: {rn} {rp}");
}

// ------------------------------------------------------------- Nanonis

const REAL_COLUMNS: [&str; 5] = [
    "Bias calc (V)",
    "Input 3 (A)",
    "Input 3 [bwd] (A)",
    "Input 3 (A) [filt]",
    "Input 3 (A) [bwd] [filt]",
];

#[test]
fn real_nanonis_file_reads_by_name() {
    let f = data("Bias-Spectroscopy002.dat");
    let o = |c: &str| SpectrumOptions {
        column: Some(c.into()),
        ..SpectrumOptions::default()
    };
    let d = read_spectrum(&f, &o("Input 3 (A)")).unwrap();
    assert_eq!(d.meta.format, SpectrumFormat::Nanonis);
    assert_eq!(d.meta.columns, REAL_COLUMNS);
    assert_eq!(d.meta.bias_column, "Bias calc (V)");
    assert_eq!(d.points.len(), 1024);
    // First and second data rows of the file, as printed there.
    assert_eq!(d.points[0], (-200.000e-3, -132.523e-12));
    assert_eq!(d.points[1], (-199.609e-3, -133.405e-12));
    assert!(d
        .meta
        .header
        .contains(&("Experiment".into(), "bias spectroscopy".into())));
    // The backward column, in its measurement order (last row first).
    let b = read_spectrum(&f, &o("Input 3 [bwd] (A)")).unwrap();
    assert!(b.meta.backward);
    assert_eq!(b.points.len(), 1024);
    assert_eq!(b.points[1023], (-200.000e-3, -150.893e-12));
    assert_eq!(b.points[0].0, d.points[1023].0);
    // The filtered column starts with NaN: refused at its place (line 18,
    // the first data row; field 4), never skipped.
    let e = read_spectrum(&f, &o("Input 3 (A) [filt]"))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("Bias-Spectroscopy002.dat:18:4: Input 3 (A) [filt] is NaN"),
        "{e}"
    );
}

#[test]
fn tune_refuses_the_current_spectrum_listing_its_columns() {
    let f = data("Bias-Spectroscopy002.dat");
    let out = sqdm(&["tune", "--sweep"], &[&f]);
    let quoted: Vec<String> = REAL_COLUMNS.iter().map(|c| format!("{c:?}")).collect();
    let mut needles: Vec<&str> = vec![
        "Bias-Spectroscopy002.dat:17: no column \"OC M1 Freq. Shift (Hz)\"",
        "is this a Δf spectrum?",
    ];
    needles.extend(quoted.iter().map(String::as_str));
    fails_with(&out, &needles);
    // A column asked for by name that is not there: the same list.
    let out = sqdm(&["tune", "--column", "Current (A)", "--sweep"], &[&f]);
    fails_with(
        &out,
        &["no column \"Current (A)\"", "\"Input 3 [bwd] (A)\""],
    );
}

#[test]
fn synthetic_fixture_spectrum_fits_within_tolerance() {
    // Truth: truth.json (positions) and the fixture README (w∓ = 28/75 mV).
    let truth: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(data("synthetic/truth.json")).unwrap())
            .unwrap();
    let t = &truth["nanonis_dat"];
    let v = (t["vneg"].as_f64().unwrap(), t["vpos"].as_f64().unwrap());
    let f = data("synthetic/spectrum.dat");
    let d = read_spectrum(&f, &SpectrumOptions::default()).unwrap();
    assert_eq!(d.points.len(), 3501);
    assert_eq!(d.meta.column, NANONIS_DF_COLUMN);
    for bwd in [false, true] {
        let j = tune_json(&f, if bwd { &["--bwd"] } else { &[] });
        assert_eq!(j["sweep"]["backward"], bwd);
        assert_fit(
            &j,
            v,
            (0.028, 0.075),
            if bwd { "fixture [bwd]" } else { "fixture" },
        );
        let vmin = |k: &str| j["fit"][k].as_f64().unwrap();
        assert!((vmin("vmin_neg") - t["vneg_min"].as_f64().unwrap()).abs() < 1e-3);
        assert!((vmin("vmin_pos") - t["vpos_min"].as_f64().unwrap()).abs() < 1e-3);
    }
}

/// A Nanonis bias-spectroscopy file in the published layout: header
/// `key<TAB>value<TAB>`, blank line, `[DATA]`, names, rows; CRLF.
fn write_nanonis(path: &Path, columns: &[&str], rows: &[Vec<f64>]) {
    let mut s = String::new();
    for (k, v) in [
        ("Experiment", "bias spectroscopy"),
        ("Date", "17.12.2026 10:11:12"),
        ("User", ""),
        ("X (m)", "-19.4904E-9"),
        ("Settling time (s)", "500E-3"),
        ("Z-Ctrl hold", "TRUE"),
    ] {
        s.push_str(&format!("{k}\t{v}\t\r\n"));
    }
    s.push_str("\r\n[DATA]\r\n");
    s.push_str(&columns.join("\t"));
    s.push_str("\r\n");
    for r in rows {
        let f: Vec<String> = r.iter().map(|v| format!("{v:.6E}")).collect();
        s.push_str(&f.join("\t"));
        s.push_str("\r\n");
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn tune_on_a_written_nanonis_file_prefers_avg() {
    let dir = out_dir("nanonis");
    let good = model_sweep((-1.8, 4.8), 3301, PAPER_DIPS, 0.03, 7);
    // A single sweep with the dips 40 mV off: picking it would fail the test.
    let off = DipPositions {
        v_neg: -1.26,
        v_pos: 4.34,
    };
    let single = model_sweep((-1.8, 4.8), 3301, off, 0.03, 8);
    let rows: Vec<Vec<f64>> = good
        .iter()
        .zip(&single)
        .map(|(&(v, f), &(_, s))| vec![v, 1e-12, s, f])
        .collect();
    let path = dir.join("Bias-Spectroscopy-df.dat");
    write_nanonis(
        &path,
        &[
            "Bias calc (V)",
            "Current (A)",
            "OC M1 Freq. Shift [00001] (Hz)",
            "OC M1 Freq. Shift [AVG] (Hz)",
        ],
        &rows,
    );
    let j = tune_json(&path, &[]);
    assert_eq!(j["sweep"]["column"], "OC M1 Freq. Shift [AVG] (Hz)");
    assert_eq!(j["sweep"]["format"], "nanonis");
    let p = SpectrumParams::paper();
    assert_fit(
        &j,
        (-1.3, 4.3),
        (f64::from(p.w_neg), f64::from(p.w_pos)),
        "written Nanonis [AVG]",
    );
    // The single sweep by name: its own (shifted) dips.
    let j = tune_json(&path, &["--column", "OC M1 Freq. Shift [00001] (Hz)"]);
    assert_fit(
        &j,
        (-1.26, 4.34),
        (f64::from(p.w_neg), f64::from(p.w_pos)),
        "written Nanonis [00001]",
    );
}

// ------------------------------------------------------------- Createc

/// A Createc `.VERT` file in the published layout: `[ParVERT32]`, header
/// `key=value`, `DATA`, the statistics line (points, x, y, channel code),
/// then tab-separated rows idx, V (mV), Z, a third DAC column, and the
/// channels of `code` in bit order; CRLF, a tab after the last value.
fn write_vert(path: &Path, points: &[(f64, f64)], back: bool) {
    // Channels: I (1), ADC1 (16), DF (128).
    let code = 1 + 16 + 128;
    let mut s = String::from("[ParVERT32]\r\n");
    for (k, v) in [
        ("DAC-Type", "20bit"),
        ("Titel / Titel", "sqdm test"),
        ("Biasvolt[mV]", "-1800"),
        ("Vertmandelay", "25000"),
        ("VertSpecBack", if back { "1" } else { "0" }),
        ("ZPiezoconst", "19.2"),
    ] {
        s.push_str(&format!("{k}={v}\r\n"));
    }
    s.push_str("DATA\r\n");
    s.push_str(&format!(
        "    {}     512    -312    {code}    0    0    3\r\n",
        points.len()
    ));
    for (i, &(v, f)) in points.iter().enumerate() {
        s.push_str(&format!(
            "{i}\t{:.4}\t{:.3}\t0\t{:.1}\t{:.1}\t{:.6}\t\r\n",
            v * 1e3,
            0.25,
            1234.0,
            -77.0,
            f
        ));
    }
    std::fs::write(path, s).unwrap();
}

#[test]
fn tune_on_a_written_createc_vert() {
    let dir = out_dir("createc");
    let pts = model_sweep((-1.8, 4.8), 3301, PAPER_DIPS, 0.03, 11);
    let path = dir.join("A261217.101112.VERT");
    write_vert(&path, &pts, false);
    let d = read_spectrum(&path, &SpectrumOptions::default()).unwrap();
    assert_eq!(d.meta.format, SpectrumFormat::Createc);
    assert_eq!(d.meta.column, "DF");
    assert_eq!(d.points.len(), 3301);
    // mV → V, Δf as written (6 decimals).
    assert!((d.points[5].0 - pts[5].0).abs() < 1e-7);
    assert!((d.points[5].1 - pts[5].1).abs() < 1e-6);
    let j = tune_json(&path, &[]);
    assert_eq!(j["sweep"]["format"], "createc");
    let p = SpectrumParams::paper();
    assert_fit(
        &j,
        (-1.3, 4.3),
        (f64::from(p.w_neg), f64::from(p.w_pos)),
        "written Createc .VERT",
    );
    // A forward + backward file (VertSpecBack=1): the backward half.
    let mut both = pts.clone();
    both.extend(pts.iter().rev().map(|&(v, f)| (v, f + 0.01)));
    let path2 = dir.join("both.VERT");
    write_vert(&path2, &both, true);
    let fwd = read_spectrum(&path2, &SpectrumOptions::default()).unwrap();
    let bwd = read_spectrum(
        &path2,
        &SpectrumOptions {
            backward: true,
            ..SpectrumOptions::default()
        },
    )
    .unwrap();
    assert_eq!(fwd.points.len(), 3301);
    assert!(
        (bwd.points[0].0 - 4.8).abs() < 1e-9 && (bwd.points[0].1 - pts[3300].1 - 0.01).abs() < 1e-6
    );
    // ADC1 by name.
    let adc = read_spectrum(
        &path,
        &SpectrumOptions {
            column: Some("ADC1".into()),
            ..SpectrumOptions::default()
        },
    )
    .unwrap();
    assert_eq!(adc.points[0].1, -77.0);
}

// ------------------------------------------------------------- CSV

#[test]
fn csv_with_or_without_header_comma_or_whitespace() {
    let dir = out_dir("csv");
    let pts = model_sweep((-1.8, 4.8), 3301, PAPER_DIPS, 0.03, 5);
    // What `sqdm ctl sweep --csv` writes.
    let mut ctl = String::from("vb,delta_f\n");
    // numpy.savetxt(f, a) and numpy.savetxt(f, a, header="vb delta_f").
    let mut savetxt = String::new();
    let mut savetxt_h = String::from("# vb delta_f\n");
    for &(v, f) in &pts {
        ctl.push_str(&format!("{v},{f}\n"));
        savetxt.push_str(&format!("{v:.18e} {f:.18e}\n"));
        savetxt_h.push_str(&format!("{v:.18e} {f:.18e}\n"));
    }
    for (name, text) in [
        ("ctl.csv", &ctl),
        ("savetxt.txt", &savetxt),
        ("savetxt_h.txt", &savetxt_h),
    ] {
        let path = dir.join(name);
        std::fs::write(&path, text).unwrap();
        let d = read_spectrum(&path, &SpectrumOptions::default()).unwrap();
        assert_eq!(d.meta.format, SpectrumFormat::Csv, "{name}");
        assert_eq!(d.points.len(), pts.len(), "{name}");
        for (a, b) in d.points.iter().zip(&pts) {
            assert!(
                (a.0 - b.0).abs() < 1e-15 && (a.1 - b.1).abs() < 1e-15,
                "{name}"
            );
        }
    }
    let j = tune_json(&dir.join("savetxt.txt"), &[]);
    let p = SpectrumParams::paper();
    assert_fit(
        &j,
        (-1.3, 4.3),
        (f64::from(p.w_neg), f64::from(p.w_pos)),
        "numpy.savetxt CSV",
    );
    // Columns by header name, in any order, with extra columns.
    let swapped = "delta_f,current,vb\n-2,0,-1\n-1,0,0\n-3,0,1\n";
    let d = parse_spectrum(
        Path::new("x.csv"),
        swapped.as_bytes(),
        &SpectrumOptions::default(),
    )
    .unwrap();
    assert_eq!(d.points, vec![(-1.0, -2.0), (0.0, -1.0), (1.0, -3.0)]);
}

// ------------------------------------------------------------- mistakes

#[test]
fn newcomer_mistakes_get_one_line_errors_before_any_work() {
    let dir = out_dir("mistakes");
    let params = dir.join("params.json");
    let write = |name: &str, text: &[u8]| {
        let p = dir.join(name);
        std::fs::write(&p, text).unwrap();
        p
    };
    let tune = |file: &Path| {
        sqdm(
            &[
                "tune",
                "--write-params",
                params.to_str().unwrap(),
                "--sweep",
            ],
            &[file],
        )
    };
    // Empty file.
    let f = write("empty.csv", b"");
    fails_with(&tune(&f), &["empty.csv: the file is empty (no data rows)"]);
    // Bias in mV (huge values): the value and the allowed range.
    let f = write("mv.csv", b"-1800,-6.2\n-1798,-6.1\n");
    fails_with(
        &tune(&f),
        &["mv.csv:1:1: Vb = -1800 V", "outside -100 … 100 V", "in mV?"],
    );
    // The frequency instead of its shift.
    let f = write("f0.csv", b"-1.8,31245.2\n-1.79,31245.3\n");
    fails_with(
        &tune(&f),
        &["f0.csv:1:2: Δf = 31245.2 Hz", "outside -10000 … 10000 Hz"],
    );
    // Swapped columns.
    let f = write(
        "swapped.csv",
        b"-6.2,-1.8\n-6.1,-1.7\n-6.3,-1.6\n-6.0,-1.5\n",
    );
    fails_with(&tune(&f), &["swapped.csv: ", "are the columns swapped?"]);
    // NaN in Δf.
    let f = write("nan.csv", b"vb,delta_f\n-1.8,-6.2\n-1.7,NaN\n");
    fails_with(&tune(&f), &["nan.csv:3:2: delta_f is NaN"]);
    // Wrong type: text where a number belongs.
    let f = write("text.csv", b"-1.8,-6.2\n-1.7,abc\n");
    fails_with(&tune(&f), &["text.csv:2:2: Δf \"abc\" is not a number"]);
    // Missing column (CSV header without Δf).
    let f = write("nodf.csv", b"vb,current\n-1.8,1e-12\n");
    fails_with(
        &tune(&f),
        &["nodf.csv:1: no Δf column", "\"vb\", \"current\""],
    );
    // Nanonis: a missing --column is listed.
    let pts = model_sweep((-1.8, 4.8), 101, PAPER_DIPS, 0.03, 1);
    let dat = dir.join("s.dat");
    let rows: Vec<Vec<f64>> = pts.iter().map(|&(v, f)| vec![v, f]).collect();
    write_nanonis(&dat, &["Bias calc (V)", "OC M1 Freq. Shift (Hz)"], &rows);
    let out = sqdm(
        &["tune", "--column", "OC M2 Freq. Shift (Hz)", "--sweep"],
        &[&dat],
    );
    fails_with(
        &out,
        &[
            "s.dat:9: no column \"OC M2 Freq. Shift (Hz)\"",
            "\"Bias calc (V)\", \"OC M1 Freq. Shift (Hz)\"",
        ],
    );
    let out = sqdm(&["tune", "--bwd", "--sweep"], &[&dat]);
    fails_with(&out, &["no backward column"]);
    // Createc: truncated, no backward sweep, no DF channel.
    let vert = dir.join("t.VERT");
    write_vert(&vert, &pts, false);
    let text = std::fs::read_to_string(&vert).unwrap();
    let cut: String = text.lines().take(40).map(|l| format!("{l}\n")).collect();
    let f = write("cut.VERT", cut.as_bytes());
    fails_with(
        &tune(&f),
        &["cut.VERT:9: the file announces 101 points but holds 31 rows"],
    );
    fails_with(
        &sqdm(&["tune", "--bwd", "--sweep"], &[&vert]),
        &["t.VERT: no backward sweep in this file (VertSpecBack = 0)"],
    );
    let nodf = text.replace("    145    ", "    17    ");
    let nodf = nodf.replace("\t-77.0\t", "\t");
    let f = write("nodf.VERT", nodf.as_bytes());
    fails_with(
        &tune(&f),
        &["nodf.VERT:9:4: no Δf channel: the channel code 17 lacks bit 128"],
    );
    // Files of the wrong kind.
    let f = write("x.npy", b"\x93NUMPY\x01\x00\x10\x00{}");
    fails_with(&tune(&f), &["x.npy: this is a NumPy .npy array"]);
    fails_with(
        &tune(&data("synthetic/grid.3ds")),
        &["use `sqdm grid FILE.3ds --out DIR`"],
    );
    let f = write("bin.csv", b"\x00\x01\x02\x03binary");
    fails_with(&tune(&f), &["bin.csv: binary data"]);
    // Missing file.
    fails_with(&tune(&dir.join("nope.dat")), &["nope.dat: "]);
    // None of the failures wrote anything.
    assert!(!params.exists());
    // An unknown format is clap's error (status 2); --column without
    // --sweep is refused.
    let out = sqdm(&["tune", "--format", "xyz", "--sweep"], &[&dat]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("invalid value 'xyz' for '--format"));
    let out = sqdm(&["tune", "--synthetic", "--column", "x"], &[]);
    fails_with(&out, &["--column applies to a measured --sweep FILE only"]);
    // A forced format that does not fit: a CSV read as Nanonis.
    let f = write("plain.csv", b"-1.8,-6.2\n");
    fails_with(
        &sqdm(&["tune", "--format", "nanonis", "--sweep"], &[&f]),
        &["plain.csv: no [DATA] line"],
    );
}
