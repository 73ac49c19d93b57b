//! Issue 13, items 3–5 as a newcomer meets them: the tool's own files read
//! back (sweep CSV with a header into `tune`, `.gsf` into `simulate`, `tune
//! --json` into `--params`), bad input refused before any work with one
//! line naming the flag, file:line:column or pixel, the value and the
//! allowed range, a closed pipe ending quietly, and a `report.json` and
//! figures that explain themselves.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use sqdm_host::io::{write_gsf, write_npy, GsfMeta, Map2};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

mod common;
use common::sqdm;

fn dir(name: &str) -> PathBuf {
    common::out_dir("newcomer", name)
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Fails with exit `code` and exactly one line of stderr, `error: …`,
/// containing every one of `needles`.
fn fails_with(out: &Output, code: i32, needles: &[&str]) {
    common::fails_with_one_line(out, code, needles);
}

fn succeeds(out: &Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

fn report(out: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(out.join("report.json")).unwrap()).unwrap()
}

/// A small, quick simulation into `out` with extra `args` (1 min of the
/// tracker unless they give `--scan-time` or `--controller`).
fn small_run(out: &Path, args: &[&str]) -> Output {
    let mut all = vec!["simulate", "--out", s(out)];
    if !args.contains(&"--scan-time") {
        all.extend(["--scan-time", "1min"]);
    }
    if !args.contains(&"--controller") {
        all.extend(["--controller", "tracker"]);
    }
    all.extend_from_slice(args);
    sqdm(&all)
}

/// A map whose value at (x, y) is `f(x, y)`, `w`×`h` px over 600 Å.
fn map(w: usize, h: usize, f: impl Fn(usize, usize) -> f64) -> Map2 {
    let v = (0..h)
        .flat_map(|y| (0..w).map(move |x| (x, y)))
        .map(|(x, y)| f(x, y))
        .collect();
    Map2::new(w, h, v, 600e-10, 600e-10 * h as f64 / w as f64).unwrap()
}

#[test]
fn a_sweep_csv_with_a_header_reads_back_into_tune() {
    // `ctl sweep --csv` writes a `vb,delta_f` header; `tune --write-sweep`
    // writes none. Both must give the same fit.
    let d = dir("sweep");
    std::fs::create_dir_all(&d).unwrap();
    let plain = d.join("plain.csv");
    succeeds(&sqdm(&["tune", "--synthetic", "--write-sweep", s(&plain)]));
    let body = std::fs::read_to_string(&plain).unwrap();
    assert!(body.starts_with('-'), "no header: {}", &body[..40]);
    let headed = d.join("headed.csv");
    std::fs::write(&headed, format!("vb,delta_f\n{body}")).unwrap();
    let fit = |p: &Path| -> serde_json::Value {
        let o = sqdm(&["tune", "--sweep", s(p), "--json"]);
        serde_json::from_str::<serde_json::Value>(&succeeds(&o)).unwrap()["fit"].clone()
    };
    let (a, b) = (fit(&plain), fit(&headed));
    assert_eq!(a["points"], b["points"]);
    assert_eq!(a["v_neg"], b["v_neg"]);
    // The synthetic sweep's dips (paper: V⁻ ≈ −1.3 V, V⁺ ≈ 0.56 V).
    assert!((a["v_neg"].as_f64().unwrap() + 1.3).abs() < 0.01, "{a}");
}

#[test]
fn gsf_maps_read_back_into_simulate_with_their_own_size() {
    let d = dir("gsf");
    std::fs::create_dir_all(&d).unwrap();
    // A .gsf written here, 12×10 px over 300 Å: simulate takes its size.
    let (w, h) = (12, 10);
    let neg = map(w, h, |x, y| -1.3 + 0.001 * x as f64 + 0.0005 * y as f64);
    let pos = map(w, h, |x, _| 0.56 - 0.001 * x as f64);
    let (neg, pos) = (
        neg.with_real_size(300e-10, 250e-10).unwrap(),
        pos.with_real_size(300e-10, 250e-10).unwrap(),
    );
    write_gsf(d.join("n.gsf"), &neg, &GsfMeta::titled("V-")).unwrap();
    write_gsf(d.join("p.gsf"), &pos, &GsfMeta::titled("V+")).unwrap();
    let out = d.join("run1");
    succeeds(&small_run(
        &out,
        &["--vneg", s(&d.join("n.gsf")), "--vpos", s(&d.join("p.gsf"))],
    ));
    let r = report(&out);
    assert_eq!(r["pixels_per_line"], 12);
    assert_eq!(r["lines"], 10);
    assert!(
        (r["size_angstrom"].as_f64().unwrap() - 300.0).abs() < 1e-6,
        "{}",
        r["size_angstrom"]
    );
    // The .gsf files that run wrote read back in turn.
    let again = d.join("run2");
    succeeds(&small_run(
        &again,
        &[
            "--vneg",
            s(&out.join("neg_tracker_ff.gsf")),
            "--vpos",
            s(&out.join("pos_tracker_ff.gsf")),
        ],
    ));
    assert_eq!(report(&again)["pixels_per_line"], 12);
}

#[test]
fn tune_json_output_reads_back_as_params() {
    let d = dir("tune-json");
    std::fs::create_dir_all(&d).unwrap();
    let doc = succeeds(&sqdm(&["tune", "--synthetic", "--json"]));
    let file = d.join("tune.json");
    std::fs::write(&file, &doc).unwrap();
    let out = d.join("run");
    let o = small_run(&out, &["--pixels", "16", "--params", s(&file)]);
    succeeds(&o);
    // The run used the document's `params` as they are.
    let doc: serde_json::Value = serde_json::from_str(&doc).unwrap();
    assert_eq!(report(&out)["params"], doc["params"]);
    // The ESC and STC sections are not used by a tracker run: a warning.
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(
        err.contains("warning: ")
            && err.contains("neg.esc")
            && err.contains("pos.stc")
            && err.contains("not used"),
        "{err}"
    );
}

#[test]
fn unknown_keys_in_a_params_file_are_refused_at_their_position() {
    let d = dir("unknown-key");
    std::fs::create_dir_all(&d).unwrap();
    let good = d.join("good.json");
    succeeds(&sqdm(&["tune", "--synthetic", "--write-params", s(&good)]));
    let text = std::fs::read_to_string(&good).unwrap().replacen(
        "\"dither_amplitude\"",
        "\"dither_amplitud\"",
        1,
    );
    // Where the misspelled key is, found here from the text.
    let (line, l) = text
        .lines()
        .enumerate()
        .find(|(_, l)| l.contains("dither_amplitud\""))
        .unwrap();
    // serde_json points at the key's closing quote (1-based).
    let column = l.find("\":").unwrap() + 1;
    let bad = d.join("bad.json");
    std::fs::write(&bad, &text).unwrap();
    let out = d.join("run");
    for controller in ["esc", "tracker"] {
        let o = sqdm(&[
            "simulate",
            "--controller",
            controller,
            "--params",
            s(&bad),
            "--out",
            s(&out),
        ]);
        fails_with(
            &o,
            1,
            &[
                &format!("{}:{}:{column}: ", s(&bad), line + 1),
                "unknown field `dither_amplitud`",
                "`dither_amplitude`",
            ],
        );
    }
    assert!(!out.exists(), "refused before any work");
}

#[test]
fn the_adaptive_bandwidth_in_a_params_file_is_checked_before_any_work() {
    // The tracker's `adaptive` group: out of range, misspelt, incomplete,
    // of the wrong type: one line each, naming the field or its position,
    // and no output folder; `null` switches it off (a fixed bandwidth).
    let d = dir("adaptive-params");
    let mut tracker_file = tracker_files(&d);
    let mut write = |name: &str, adaptive: serde_json::Value| {
        let mut tracker = tracker_section();
        tracker["adaptive"] = adaptive;
        tracker_file(name, tracker)
    };
    let good = serde_json::json!({
        "bandwidth_min": 8.0, "lag_widths": 0.08, "lookahead_s": 0.2, "full_at_widths": 0.1
    });
    let with = |key: &str, value: serde_json::Value| {
        let mut a = good.clone();
        a[key] = value;
        a
    };
    let mut missing = good.clone();
    missing.as_object_mut().unwrap().remove("lag_widths");
    let out = d.join("run");
    let run = |file: &Path| simulate_neg_tracker(file, &out, "20");
    let cases: [(&str, serde_json::Value, Vec<String>); 6] = [
        (
            "above-max",
            with("bandwidth_min", 40.0.into()),
            vec![
                "tracker.adaptive.bandwidth_min = 40".into(),
                "[0.001, 32]".into(),
            ],
        ),
        (
            "negative-lag",
            with("lag_widths", (-0.1).into()),
            vec!["tracker.adaptive.lag_widths = -0.1".into()],
        ),
        (
            "huge-lookahead",
            with("lookahead_s", 1e9.into()),
            vec!["tracker.adaptive.lookahead_s".into(), "[0, 10]".into()],
        ),
        (
            "misspelt",
            with("lag", 1.0.into()),
            vec!["unknown field `lag`".into(), "`lag_widths`".into()],
        ),
        (
            "incomplete",
            missing,
            vec!["missing field `lag_widths`".into()],
        ),
        (
            "wrong-type",
            with("bandwidth_min", "eight".into()),
            vec!["invalid type: string \"eight\"".into()],
        ),
    ];
    for (name, adaptive, needles) in cases {
        let file = write(name, adaptive);
        let needles: Vec<&str> = needles.iter().map(String::as_str).collect();
        fails_with(&run(&file), 1, &needles);
        assert!(
            !out.exists(),
            "{name}: a refused run made {}",
            out.display()
        );
    }
    // Switched off: the run goes, at the fixed bandwidth given.
    let off = write("off", serde_json::Value::Null);
    succeeds(&run(&off));
    let r = report(&out);
    let neg = r["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["dip"] == "neg")
        .unwrap();
    assert_eq!(
        neg["feedback"]["tracker"]["adaptive"],
        serde_json::Value::Null,
        "{neg}"
    );
    assert_eq!(neg["feedback"]["tracker"]["bandwidth"], 32.0);
}

#[test]
fn the_turn_budget_in_a_params_file_and_on_pil_is_checked_before_any_work() {
    // `feedforward_turn_bins` (the feedforward's pass turn spread over
    // samples): negative, too large, a string, a fraction: one line naming
    // its position, the value and the range, and no output folder; a good
    // value runs and is reported.
    let d = dir("turn-bins");
    std::fs::create_dir_all(&d).unwrap();
    let base = d.join("base.json");
    succeeds(&sqdm(&["tune", "--synthetic", "--write-params", s(&base)]));
    let set: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&base).unwrap()).unwrap();
    let out = d.join("run");
    // `p` as the file `name`.json, simulated at 10 min on `pixels` px.
    let simulate = |name: &str, p: &serde_json::Value, pixels: &str| {
        let path = d.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_string_pretty(p).unwrap()).unwrap();
        let o = simulate_neg_tracker(&path, &out, pixels);
        (o, path)
    };
    let run = |name: &str, value: serde_json::Value| {
        let mut p = set.clone();
        p["feedforward_turn_bins"] = value;
        simulate(name, &p, "20")
    };
    for (name, value, says) in [
        (
            "negative",
            (-1).into(),
            "feedforward_turn_bins = -1: must lie in 0 … 65535",
        ),
        (
            "huge",
            70_000.into(),
            "feedforward_turn_bins = 70000: must lie in 0 … 65535",
        ),
        (
            "string",
            "16".into(),
            "expected a whole number of bins per sample, 0 … 65535",
        ),
        (
            "fraction",
            1.5.into(),
            "expected a whole number of bins per sample, 0 … 65535",
        ),
    ] {
        let (o, path) = run(name, value);
        // file:line:column of the value.
        let at = format!("{}:", path.display());
        fails_with(&o, 1, &[&at, says]);
        assert!(
            !out.exists(),
            "{name}: a refused run made {}",
            out.display()
        );
    }
    let (o, _) = run("good", 4.into());
    succeeds(&o);
    assert_eq!(report(&out)["params"]["feedforward_turn_bins"], 4);
    // Missing: the default, the whole turn at once.
    let mut p = set.clone();
    p.as_object_mut().unwrap().remove("feedforward_turn_bins");
    assert_eq!(
        serde_json::from_value::<sqdm_host::params::ParamSet>(p)
            .unwrap()
            .feedforward_turn_bins,
        0
    );

    // `sqdm pil --turn-bins-per-sample`: clap refuses, naming the flag.
    for bad in ["-1", "70000", "x", ""] {
        let flag = format!("--turn-bins-per-sample={bad}");
        let o = sqdm(&["pil", &flag]);
        assert_eq!(o.status.code(), Some(2), "{bad:?}: {o:?}");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(err.contains("--turn-bins-per-sample"), "{bad:?}: {err}");
    }

    // A budget too small for the pass: the turn would not end within it
    // (200 bins with the predictor, 1 per sample: 400 samples; a pass at
    // 10 min has 300), so the rest would be done at once after all. Said
    // with the least budget that fits, before any work; 2 runs.
    std::fs::remove_dir_all(&out).unwrap();
    let mut small = set.clone();
    small["feedforward_source"] = "predicted".into();
    small["feedforward_turn_bins"] = 1.into();
    let (o, path) = simulate("small", &small, "200");
    fails_with(
        &o,
        1,
        &[
            &format!("{}: feedforward_turn_bins = 1", path.display()),
            "takes 400 samples",
            "a pass has 300",
            "at least 2 bins per sample",
        ],
    );
    assert!(!out.exists());
    // The least budget it names runs.
    let mut two = small.clone();
    two["feedforward_turn_bins"] = 2.into();
    succeeds(&simulate("small", &two, "200").0);
    // PIL says it before it looks for QEMU or the firmware: 20 px at 1
    // sample per pixel and pass, the predictor's 40 samples of turn.
    let o = sqdm(&[
        "pil",
        "--pixels",
        "20",
        "--dwell",
        "1",
        "--feedforward-source",
        "predicted",
        "--turn-bins-per-sample",
        "1",
        "--elf",
        "/nonexistent.elf",
        "--qemu",
        "/nonexistent-qemu",
    ]);
    fails_with(
        &o,
        1,
        &[
            "--turn-bins-per-sample 1:",
            "takes 40 samples",
            "a pass has 20",
            "at least 2 bins per sample",
        ],
    );
}

#[test]
fn a_wrong_law_section_is_refused_even_when_the_run_does_not_use_it() {
    let d = dir("stc-section");
    std::fs::create_dir_all(&d).unwrap();
    let good = d.join("good.json");
    succeeds(&sqdm(&["tune", "--synthetic", "--write-params", s(&good)]));
    let mut p: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&good).unwrap()).unwrap();
    // The STC on the negative dip's outer slope (reference on the wrong side).
    p["neg"]["stc"]["reference"] = serde_json::json!({ "dip_widths": -1.0 });
    let bad = d.join("bad.json");
    std::fs::write(&bad, serde_json::to_string_pretty(&p).unwrap()).unwrap();
    let out = d.join("run");
    for controller in ["stc", "tracker"] {
        fails_with(
            &sqdm(&[
                "simulate",
                "--controller",
                controller,
                "--params",
                s(&bad),
                "--out",
                s(&out),
            ]),
            1,
            &[
                "STC on the neg dip",
                "stc.reference = -1",
                "outer slope",
                s(&bad),
            ],
        );
    }
    assert!(!out.exists());
}

#[test]
fn scan_sizes_beyond_the_stated_bounds_are_refused_before_any_work() {
    let d = dir("bounds");
    let o = s(&d);
    for (args, says) in [
        (
            vec!["--scan-time", "1e6h"],
            vec![
                "--scan-time 1e6h: ",
                "at most 4.29e9",
                "give --scan-time ≤ 5965h",
            ],
        ),
        (
            vec!["--scan-time", "1e30h"],
            vec!["--scan-time 1e30h: ", "at most 4.29e9"],
        ),
        (
            vec!["--pixels", "20", "--scan-time", "1s"],
            vec!["--scan-time 1s: ", "fewer than one per pixel"],
        ),
        (
            vec!["--pixels", "5000"],
            vec!["--pixels 5000: must lie in 2 … 1024"],
        ),
        (
            vec!["--pixels", "3"],
            vec!["--pixels 3: ", "spans 5 pixels", "--feedforward off"],
        ),
        (
            vec!["--size-angstrom", "1e9"],
            vec!["--size-angstrom 1000000000: ", "must lie in 0.001 … 1e7 Å"],
        ),
    ] {
        let mut all = vec!["simulate", "--out", o];
        all.extend(args);
        let started = Instant::now();
        fails_with(&sqdm(&all), 1, &says);
        assert!(started.elapsed() < Duration::from_secs(5));
    }
    assert!(!d.exists(), "nothing written");
}

#[test]
fn an_output_path_that_is_a_file_is_refused_before_the_simulation() {
    let d = dir("out-file");
    std::fs::create_dir_all(&d).unwrap();
    let file = d.join("afile");
    std::fs::write(&file, b"keep me").unwrap();
    // 500 h of 20 px would take minutes: the refusal comes at once.
    let started = Instant::now();
    fails_with(
        &sqdm(&[
            "simulate",
            "--pixels",
            "20",
            "--scan-time",
            "500h",
            "--out",
            s(&file),
        ]),
        1,
        &[&format!("--out {}: exists and is not a folder", s(&file))],
    );
    assert!(started.elapsed() < Duration::from_secs(5));
    assert_eq!(std::fs::read(&file).unwrap(), b"keep me");
    // A folder below a file.
    let below = file.join("sub");
    fails_with(
        &sqdm(&["simulate", "--out", s(&below)]),
        1,
        &[&format!("--out {}: ", s(&below)), "is a file, not a folder"],
    );
}

#[test]
fn bad_user_maps_are_refused_naming_the_pixel() {
    let d = dir("maps");
    std::fs::create_dir_all(&d).unwrap();
    let neg = map(8, 8, |x, _| -1.3 + 0.001 * x as f64);
    let pos = map(8, 8, |_, y| 0.56 + 0.001 * y as f64);
    let mut holed = neg.data().to_vec();
    holed[8 * 5 + 3] = f64::NAN; // (x, y) = (3, 5)
    let holed = Map2::new(8, 8, holed, 600e-10, 600e-10).unwrap();
    for (name, m) in [("neg", &neg), ("pos", &pos), ("holed", &holed)] {
        write_npy(d.join(format!("{name}.npy")), m).unwrap();
    }
    let (n, p, h) = (d.join("neg.npy"), d.join("pos.npy"), d.join("holed.npy"));
    let out = d.join("run");
    // Swapped: V⁺ below V⁻ at the first pixel.
    fails_with(
        &small_run(&out, &["--vneg", s(&p), "--vpos", s(&n)]),
        1,
        &["pixel (x, y) = (0, 0)", "is not above V⁻", "swapped?"],
    );
    fails_with(
        &small_run(&out, &["--vneg", s(&h), "--vpos", s(&p)]),
        1,
        &[
            &format!("{}: pixel (x, y) = (3, 5) is NaN", s(&h)),
            "must be finite",
        ],
    );
    for flag in [["--pixels", "16"], ["--sample", "island"]] {
        fails_with(
            &small_run(&out, &["--vneg", s(&n), "--vpos", s(&p), flag[0], flag[1]]),
            1,
            &[&format!("{} applies to built-in samples", flag[0])],
        );
    }
    // Beyond the stated bounds: 1 100 pixels per line.
    let (wide_n, wide_p) = (d.join("wide_n.npy"), d.join("wide_p.npy"));
    write_npy(&wide_n, &map(1100, 2, |_, _| -1.3)).unwrap();
    write_npy(&wide_p, &map(1100, 2, |_, _| 0.56)).unwrap();
    fails_with(
        &small_run(&out, &["--vneg", s(&wide_n), "--vpos", s(&wide_p)]),
        1,
        &[
            &format!("{}: 1100×2 px: ", s(&wide_n)),
            "2 … 1024 pixels per line",
        ],
    );
    assert!(!out.exists());
    // The same maps the right way round run.
    succeeds(&small_run(&out, &["--vneg", s(&n), "--vpos", s(&p)]));
}

#[test]
fn a_reader_that_closes_the_pipe_first_ends_the_run_quietly() {
    for (i, args) in [
        vec!["demo"],
        vec!["tune", "--synthetic"],
        vec!["simulate", "--pixels", "16", "--scan-time", "1min"],
    ]
    .into_iter()
    .enumerate()
    {
        let out = dir(&format!("pipe-{i}"));
        let mut all = args.clone();
        if all[0] == "simulate" {
            all.extend(["--controller", "tracker", "--out", s(&out)]);
        }
        let mut child = Command::new(env!("CARGO_BIN_EXE_sqdm"))
            .args(&all)
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .unwrap();
        // Close the read end before the tool writes anything (`| true`).
        drop(child.stdout.take());
        let o = child.wait_with_output().unwrap();
        let err = String::from_utf8_lossy(&o.stderr);
        assert_eq!(o.status.code(), Some(0), "{args:?}: {err}");
        assert!(
            !err.contains("panicked") && !err.contains("Broken pipe"),
            "{err}"
        );
        if all[0] == "simulate" {
            // The work was done before the summary: the files are there.
            assert!(out.join("report.json").exists());
        }
    }
}

#[test]
fn report_json_explains_itself() {
    let out = dir("report");
    succeeds(&small_run(
        &out,
        &["--pixels", "16", "--controller", "esc,tracker"],
    ));
    let text = std::fs::read_to_string(out.join("report.json")).unwrap();
    let r: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(r["format"], "sqdm report");
    assert_eq!(r["version"], 2);
    assert!(r["units"]["*_mv2"].is_string() && r["units"]["maps"].is_string());
    assert!(r["errors_against"].as_object().unwrap().len() >= 3);
    // Every file listed exists, is listed once, and every file in the
    // folder (and in its `truth/`) is listed.
    let files: Vec<&str> = r["files"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f.as_str().unwrap())
        .collect();
    let mut on_disk: Vec<String> = Vec::new();
    for e in std::fs::read_dir(&out).unwrap() {
        let e = e.unwrap();
        let name = e.file_name().to_string_lossy().into_owned();
        if e.file_type().unwrap().is_dir() {
            for inner in std::fs::read_dir(e.path()).unwrap() {
                let inner = inner.unwrap().file_name().to_string_lossy().into_owned();
                on_disk.push(format!("{name}/{inner}"));
            }
        } else {
            on_disk.push(name);
        }
    }
    on_disk.sort();
    let mut listed: Vec<String> = files.iter().map(|f| f.to_string()).collect();
    listed.sort();
    assert_eq!(listed, on_disk);
    assert_eq!(files.last(), Some(&"report.json"));
    // One meaning of pixels: per line and lines, at the top and in runs.
    assert_eq!(
        (r["pixels_per_line"].as_u64(), r["lines"].as_u64()),
        (Some(16), Some(16))
    );
    for run in r["runs"].as_array().unwrap() {
        assert!(run.get("pixels").is_none(), "{run}");
        assert_eq!(run["pixels_per_line"], 16);
        assert_eq!(run["lines"], 16);
        if run["dip"] != "potential" {
            // The tracker's parameters for tracker runs, not null.
            let law = run["controller"].as_str().unwrap();
            assert!(run["feedback"][law].is_object(), "{run}");
        }
    }
    assert_eq!(
        r["controllers"]["neg"]["tracker"]["feedback"]["tracker"]["bandwidth"],
        32.0
    );
    assert_eq!(
        r["controllers"]["neg"]["tracker"]["feedback"]["tracker"]["adaptive"]["bandwidth_min"],
        8.0
    );
    // Tab. III's a_d = 1 mV is printed as 0.001 (shortest f32 decimal).
    assert_eq!(
        r["params"]["neg"]["esc"]["dither_amplitude"].to_string(),
        "0.001"
    );
    assert!(!text.contains("0000000"), "f32 noise in report.json");
}

#[test]
fn map_titles_name_sample_controller_scan_time_and_psnr() {
    let out = dir("titles");
    succeeds(&small_run(&out, &["--pixels", "16"]));
    let r = report(&out);
    let phi = r["runs"]
        .as_array()
        .unwrap()
        .iter()
        .find(|x| x["dip"] == "potential")
        .unwrap()
        .clone();
    // The .gsf carries the figure's title and subtitle as its Title.
    let gsf = std::fs::read(out.join("phi_tracker_ff.gsf")).unwrap();
    let header = String::from_utf8_lossy(&gsf[..gsf.iter().position(|&b| b == 0).unwrap()]);
    let title = header
        .lines()
        .find_map(|l| l.strip_prefix("Title = "))
        .unwrap();
    let psnr = format!("PSNR {:.2} dB", phi["psnr_db"].as_f64().unwrap());
    for needle in [
        "Φ*",
        "tracker+FF",
        "sample island",
        "16×16 px",
        "1 min per dip map",
        &psnr,
    ] {
        assert!(title.contains(needle), "{needle:?} not in {title:?}");
    }
}

#[test]
fn ctl_exit_codes_are_distinct_per_cause() {
    // A command line that does not parse: 4 under ctl (2 is "the board
    // refused" there, sqdm-host/docs/link.md), clap's 2 elsewhere.
    let o = sqdm(&["ctl", "--port", "tcp://127.0.0.1:1", "--bogus", "status"]);
    assert_eq!(o.status.code(), Some(4), "{o:?}");
    assert!(String::from_utf8_lossy(&o.stderr).contains("'--bogus'"));
    assert_eq!(sqdm(&["simulate", "--bogus"]).status.code(), Some(2));
    // The link failed (nothing listens on port 1): 3, with the JSON.
    let o = sqdm(&["ctl", "--port", "tcp://127.0.0.1:1", "status"]);
    assert_eq!(o.status.code(), Some(3), "{o:?}");
    let v: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(v["error"]["kind"], "link");
    fails_with(&o, 3, &["cannot open 127.0.0.1:1"]);
    // Help is not an error.
    assert_eq!(sqdm(&["ctl", "--help"]).status.code(), Some(0));
}

#[test]
fn experiments_check_their_output_folder_and_scan_time_first() {
    let d = dir("experiment");
    std::fs::create_dir_all(&d).unwrap();
    let file = d.join("afile");
    std::fs::write(&file, b"").unwrap();
    fails_with(
        &sqdm(&["experiment", "images", "--out", s(&file)]),
        1,
        &[&format!("--out {}: exists and is not a folder", s(&file))],
    );
    let out = d.join("run");
    fails_with(
        &sqdm(&[
            "experiment",
            "images",
            "--scan-time",
            "1e6h",
            "--out",
            s(&out),
        ]),
        1,
        &["--scan-time 1e6h: ", "at most 4.29e9"],
    );
    assert!(!out.exists());
}

#[test]
fn a_long_run_is_announced_before_it_starts() {
    // 1000 h of 20 px: ≈ 4e9 samples; the estimate comes first on stderr.
    let out = dir("long");
    let mut child = Command::new(env!("CARGO_BIN_EXE_sqdm"))
        .args([
            "simulate",
            "--pixels",
            "20",
            "--scan-time",
            "1000h",
            "--out",
        ])
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let mut line = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(child.stderr.take().unwrap()),
        &mut line,
    )
    .unwrap();
    child.kill().unwrap();
    child.wait().unwrap();
    assert!(
        line.starts_with("note: 6 scans of 7.20e8 samples each: about "),
        "{line}"
    );
}

#[test]
fn png_and_gsf_put_the_first_scan_line_at_the_top() {
    // Rows 0 … 3 (the first lines scanned) high, rows 4 … 11 low.
    let d = dir("orientation");
    std::fs::create_dir_all(&d).unwrap();
    let m = map(12, 12, |_, y| if y < 4 { 1.0 } else { 0.0 });
    sqdm_host::sim::output::write_map_files(
        &d,
        "m",
        &m,
        "orientation",
        "",
        sqdm_host::io::Colormap::Viridis,
    )
    .unwrap();
    // The .gsf holds row 0 first (Gwyddion draws it at the top).
    let gsf = sqdm_host::io::read_gsf(d.join("m.gsf")).unwrap().map;
    assert_eq!(gsf.data()[0], 1.0);
    assert_eq!(gsf.data()[12 * 11], 0.0);
    // The PNG: down the middle column, viridis' top colour (high) above
    // its bottom colour (low), a third of the map's height against two.
    let png = image::open(d.join("m.png")).unwrap().to_rgb8();
    let x = png.width() / 2;
    let near = |p: &image::Rgb<u8>, c: [i32; 3]| {
        p.0.iter()
            .zip(c)
            .all(|(&a, b)| (i32::from(a) - b).abs() < 30)
    };
    let rows = |c: [i32; 3]| -> Vec<u32> {
        (0..png.height())
            .filter(|&y| near(png.get_pixel(x, y), c))
            .collect()
    };
    let (high, low) = (rows([253, 231, 37]), rows([68, 1, 84]));
    assert!(!high.is_empty() && !low.is_empty());
    assert!(high.last() < low.first(), "high {high:?} low {low:?}");
    let ratio = low.len() as f64 / high.len() as f64;
    assert!((ratio - 2.0).abs() < 0.2, "{ratio}");
}

#[test]
fn potential_reads_what_simulate_and_recordings_write() {
    let d = dir("potential");
    let run = d.join("run");
    succeeds(&small_run(&run, &["--pixels", "16", "--scan-time", "5min"]));
    let phi = sqdm_host::io::read_npy(run.join("phi_tracker_ff.npy"), 1.0, 1.0).unwrap();
    let potential = |neg: &Path, pos: &Path, stem: &str| -> Map2 {
        let out = d.join(stem);
        succeeds(&sqdm(&[
            "potential",
            "--vneg",
            s(neg),
            "--vpos",
            s(pos),
            "--out",
            s(&out),
        ]));
        sqdm_host::io::read_npy(out.with_extension("npy"), 1.0, 1.0).unwrap()
    };
    // From the .npy maps: simulate's own Φ*, to the bit.
    let n = run.join("neg_tracker_ff.npy");
    let p = run.join("pos_tracker_ff.npy");
    assert_eq!(potential(&n, &p, "from_npy").data(), phi.data());
    // From the .gsf maps (f32): within f32 rounding of ~0.2 V.
    let g = potential(
        &run.join("neg_tracker_ff.gsf"),
        &run.join("pos_tracker_ff.gsf"),
        "from_gsf",
    );
    let worst = g
        .data()
        .iter()
        .zip(phi.data())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 1e-6, "{worst}");
    // From numpy.savetxt's default layout ("%.18e", space separated).
    let txt = |src: &Path, name: &str| -> PathBuf {
        let m = sqdm_host::io::read_npy(src, 1.0, 1.0).unwrap();
        let text: String = m
            .data()
            .chunks(m.width())
            .map(|row| {
                let cells: Vec<String> = row.iter().map(|v| format!("{v:.18e}")).collect();
                cells.join(" ") + "\n"
            })
            .collect();
        let path = d.join(name);
        std::fs::write(&path, text).unwrap();
        path
    };
    let t = potential(&txt(&n, "n.txt"), &txt(&p, "p.txt"), "from_txt");
    assert_eq!(t.data(), phi.data());
    // A recording's empty pixel (NaN) stays empty, the rest is computed.
    let mut holed = sqdm_host::io::read_npy(&n, 600e-10, 600e-10)
        .unwrap()
        .data()
        .to_vec();
    holed[16 * 2 + 7] = f64::NAN;
    let holed_path = d.join("holed.npy");
    write_npy(
        &holed_path,
        &Map2::new(16, 16, holed, 600e-10, 600e-10).unwrap(),
    )
    .unwrap();
    let h = potential(&holed_path, &p, "from_recording");
    assert!(h.data()[16 * 2 + 7].is_nan());
    assert_eq!(h.data()[0], phi.data()[0]);
}

#[test]
fn malformed_inputs_name_their_position_once() {
    let d = dir("malformed");
    std::fs::create_dir_all(&d).unwrap();
    let out = d.join("run");
    let syn = d.join("syn.json");
    std::fs::write(&syn, "{\"neg\": {,}").unwrap();
    let o = sqdm(&["simulate", "--params", s(&syn), "--out", s(&out)]);
    fails_with(&o, 1, &[&format!("{}:1:10: key must be a string", s(&syn))]);
    // The position once, as file:line:column, not again in serde's words.
    assert!(!String::from_utf8_lossy(&o.stderr).contains(" at line "));
    let csv = d.join("m.csv");
    std::fs::write(&csv, "1,2\n3,x\n").unwrap();
    fails_with(
        &sqdm(&[
            "simulate",
            "--vneg",
            s(&csv),
            "--vpos",
            s(&csv),
            "--out",
            s(&out),
        ]),
        1,
        &[&format!("{}:2:2: \"x\" is not a number", s(&csv))],
    );
    let other = d.join("m.xyz");
    std::fs::write(&other, "").unwrap();
    fails_with(
        &sqdm(&[
            "simulate",
            "--vneg",
            s(&other),
            "--vpos",
            s(&other),
            "--out",
            s(&out),
        ]),
        1,
        &[
            &format!("{}: unknown map format (use .npy", s(&other)),
            ".gsf",
            ".txt",
        ],
    );
    let missing = d.join("missing.json");
    fails_with(
        &sqdm(&["simulate", "--params", s(&missing), "--out", s(&out)]),
        1,
        &[&format!("{}: No such file", s(&missing))],
    );
    assert!(!out.exists());
}

#[test]
fn the_on_point_corner_in_a_params_file_is_checked_before_any_work() {
    // `tracker.on_point_corner`: out of range, of the wrong type: one
    // line naming it (and its range), no output folder; left out, the
    // default 1; given, what the run reports.
    let d = dir("on-point-corner");
    let mut tracker_file = tracker_files(&d);
    let mut write = |name: &str, corner: Option<serde_json::Value>| {
        let mut tracker = tracker_section();
        if let Some(c) = corner {
            tracker["on_point_corner"] = c;
        }
        tracker_file(name, tracker)
    };
    let out = d.join("run");
    let run = |file: &Path| simulate_neg_tracker(file, &out, "20");
    for (name, value, needles) in [
        (
            "zero",
            serde_json::json!(0.0),
            &["tracker.on_point_corner = 0", "[0.25, 8]"][..],
        ),
        (
            "huge",
            serde_json::json!(1e9),
            &["tracker.on_point_corner", "[0.25, 8]"][..],
        ),
        (
            "wrong-type",
            serde_json::json!("fast"),
            &["invalid type: string \"fast\""][..],
        ),
    ] {
        fails_with(&run(&write(name, Some(value))), 1, needles);
        assert!(
            !out.exists(),
            "{name}: a refused run made {}",
            out.display()
        );
    }
    let corner = |file: &Path| {
        succeeds(&run(file));
        let r = report(&out);
        let _ = std::fs::remove_dir_all(&out);
        r["runs"]
            .as_array()
            .unwrap()
            .iter()
            .find(|x| x["dip"] == "neg")
            .unwrap()["feedback"]["tracker"]["on_point_corner"]
            .as_f64()
            .unwrap()
    };
    assert_eq!(corner(&write("absent", None)), 1.0);
    assert_eq!(corner(&write("given", Some(serde_json::json!(1.75)))), 1.75);
    let _ = std::fs::remove_dir_all(&d);
}

/// The tracker section the parameter-file tests start from: sqdm-core's
/// defaults at a fixed bandwidth of 32 s⁻¹.
fn tracker_section() -> serde_json::Value {
    serde_json::json!({
        "offset_widths": 0.7, "bandwidth": 32.0, "pll_omega": 10.0,
        "remove_background": true, "off_dip_fraction": 0.1,
        "recover_after_s": 0.3
    })
}

/// Parameter files in `d`: `sqdm tune --synthetic --write-params`'s, with
/// the negative dip's `tracker` section replaced by the one given, one
/// member per line (so a position names its line).
fn tracker_files(d: &Path) -> impl FnMut(&str, serde_json::Value) -> PathBuf {
    std::fs::create_dir_all(d).unwrap();
    let base = d.join("base.json");
    succeeds(&sqdm(&["tune", "--synthetic", "--write-params", s(&base)]));
    let mut set: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&base).unwrap()).unwrap();
    let d = d.to_path_buf();
    move |name, tracker| {
        set["neg"]["tracker"] = tracker;
        let path = d.join(format!("{name}.json"));
        std::fs::write(&path, serde_json::to_string_pretty(&set).unwrap()).unwrap();
        path
    }
}

/// `sqdm simulate` of the negative dip's tracker, `pixels` px at 10 min
/// per map, with the parameter file `file`, into `out`.
fn simulate_neg_tracker(file: &Path, out: &Path, pixels: &str) -> Output {
    sqdm(&[
        "simulate",
        "--controller",
        "tracker",
        "--dip",
        "neg",
        "--pixels",
        pixels,
        "--scan-time",
        "10min",
        "--params",
        s(file),
        "--out",
        s(out),
    ])
}
