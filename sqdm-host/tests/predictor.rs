//! The multi-line predictor as the feedforward (`--feedforward-source
//! predicted`) as a newcomer meets it: every bad value is refused in one
//! line naming the flag or the file position, before any work; and against
//! the previous pass (the second method) on the island at 15 min per map,
//! where the predictor's lag-free, multi-pass line is the better
//! feedforward.
#![allow(clippy::unwrap_used)]

use sqdm_core::FeedforwardSource;
use sqdm_host::sim::run::simulate;
use sqdm_host::sim::sample::BuiltIn;

mod common;
use common::{fails_with, fails_with_one_line, sqdm};

#[test]
fn bad_feedforward_sources_are_refused_before_any_work() {
    let out = common::out_dir("predictor", "refused");
    let o = out.to_str().unwrap();
    // A misspelt or empty source: clap names the flag and the choices.
    for bad in ["predict", "", "Predicted", "3"] {
        let flag = format!("--feedforward-source={bad}");
        let typo = sqdm(&["simulate", &flag, "--out", o]);
        fails_with(&typo, 2, &["--feedforward-source"]);
        let stderr = String::from_utf8_lossy(&typo.stderr);
        assert!(
            stderr.contains("previous_pass, same_direction, both_passes, predicted"),
            "{stderr}"
        );
        fails_with(&sqdm(&["pil", &flag]), 2, &["--feedforward-source"]);
    }
    // A source for a feedforward that is off would be silently ignored.
    fails_with_one_line(
        &sqdm(&[
            "simulate",
            "--feedforward",
            "off",
            "--feedforward-source",
            "predicted",
            "--out",
            o,
        ]),
        1,
        &["--feedforward-source", "--feedforward off"],
    );
    // The same name in a parameter file: file:line:column and the choices.
    let dir = common::out_dir("predictor", "params");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("bad.json");
    let f = file.to_str().unwrap();
    // A misspelt name, another case, a number, a list: each named with
    // the choices (serde's own said "expected value" for a number).
    for bad in ["\"predictd\"", "\"Predicted\"", "3", "[\"predicted\"]"] {
        std::fs::write(&file, format!("{{\n  \"feedforward_source\": {bad}\n}}\n")).unwrap();
        fails_with_one_line(
            &sqdm(&["simulate", "--params", f, "--out", o]),
            1,
            &[
                "bad.json:2:",
                "previous_pass, same_direction, both_passes, predicted",
            ],
        );
    }
    assert!(!out.exists(), "a refused run made {}", out.display());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn the_predictor_on_a_law_without_an_on_point_bias_is_warned_about() {
    let out = common::out_dir("predictor", "warned");
    let o = out.to_str().unwrap();
    // `source`: the flag's or the parameter file's arguments.
    let run = |laws: &str, source: [&str; 2]| {
        let mut args = vec!["simulate", "--pixels", "8", "--scan-time", "10min"];
        args.extend(["--dip", "neg", "--controller", laws, "--out", o]);
        args.extend(source);
        let r = sqdm(&args);
        let _ = std::fs::remove_dir_all(&out);
        assert!(r.status.success(), "{r:?}");
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    let flag = ["--feedforward-source", "predicted"];
    let warned = run("esc,tracker", flag);
    assert!(
        warned.contains("warning: --feedforward-source predicted: esc tells no on-point bias"),
        "{warned}"
    );
    assert!(!run("tracker", flag).contains("warning"));
    // The same source from a parameter file: the warning names the file's
    // key, not a flag the user never typed.
    let dir = common::out_dir("predictor", "warned-params");
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("predicted.json");
    let mut params = sqdm_host::params::ParamSet::paper();
    params.feedforward_source = Some(FeedforwardSource::Predicted);
    std::fs::write(&file, serde_json::to_string_pretty(&params).unwrap()).unwrap();
    let warned = run("esc", ["--params", file.to_str().unwrap()]);
    let _ = std::fs::remove_dir_all(&dir);
    assert!(
        warned.contains("predicted.json: \"feedforward_source\": \"predicted\": esc tells no"),
        "{warned}"
    );
    assert!(!warned.contains("--feedforward-source"), "{warned}");
    // `sqdm pil` warns the same way before it starts QEMU (here a missing
    // ELF then fails the run).
    let pil = |law: &str| {
        let r = sqdm(&[
            "pil",
            "--controller",
            law,
            "--feedforward-source",
            "predicted",
            "--elf",
            "/nonexistent/sqdm-pil.elf",
        ]);
        assert!(!r.status.success(), "{r:?}");
        String::from_utf8_lossy(&r.stderr).into_owned()
    };
    let warned = pil("stc");
    assert!(
        warned.contains("warning: --feedforward-source predicted: stc tells no on-point bias"),
        "{warned}"
    );
    assert!(!pil("tracker").contains("warning"), "{}", pil("tracker"));
}

#[test]
fn the_predictor_beats_the_previous_pass_on_the_island_at_15_min() {
    // 100 px at 15 min per map (4.5 s per pass): measured 67.50 dB with
    // the previous pass, 69.46 dB with the predictor (200 px: 62.37 and
    // 63.96 dB, `sqdm experiment headline`). The bound leaves half of the
    // gain as margin for other seeds.
    let cfg = common::tracker_scan(BuiltIn::Island, 100, 900.0);
    let phi = |source| {
        let mut c = cfg.clone();
        c.params.feedforward_source = Some(source);
        let o = simulate(&c, &|_| {}).unwrap();
        let recovered = o.recovered_pixels();
        // The report carries what the predictor estimated, and only when
        // it ran: its gain never below the floor, its noise positive.
        for d in &o.dips {
            let noise = d.record.predictor_noise;
            assert_eq!(noise.is_some(), source == FeedforwardSource::Predicted);
            if let Some(n) = noise {
                assert!(
                    n.ratio >= sqdm_core::predictor::FEEDFORWARD_RATIO_MIN,
                    "{n:?}"
                );
                assert!(
                    n.r > 0.0 && n.q > 0.0 && n.rms_innovation.is_some(),
                    "{n:?}"
                );
            }
        }
        (o.potentials[0].record.clone(), recovered)
    };
    let (previous, _) = phi(FeedforwardSource::PreviousPass);
    let (predicted, recovered) = phi(FeedforwardSource::Predicted);
    eprintln!(
        "Φ*: previous pass {:.2} dB, predicted {:.2} dB",
        previous.psnr_db, predicted.psnr_db
    );
    assert!(
        !predicted.lost && recovered == 0,
        "{recovered} px recovered"
    );
    assert!(
        predicted.psnr_db > previous.psnr_db + 1.0,
        "predicted {:.2} dB against the previous pass's {:.2} dB",
        predicted.psnr_db,
        previous.psnr_db
    );
}

#[test]
fn a_higher_on_point_corner_holds_the_step_at_10_min_after_a_lead_in() {
    // The step at 10 min per map, 200 px, one lead-in line: with the
    // on-point correction's corner at 1·λ the predictor learns its own
    // error at the moving edge and the negative dip is re-acquired (the
    // headline's "lead-in, predicted" column: 198 px); at 1.75·λ nothing
    // is (measured 51.46 dB; README "A feedforward that predicts").
    let mut cfg = common::tracker_scan(BuiltIn::Step, 200, 600.0);
    cfg.lead_in_lines = 1;
    let run = |corner: f32| {
        let mut c = cfg.clone();
        for dip in [sqdm_core::Dip::Negative, sqdm_core::Dip::Positive] {
            c.params
                .dip_mut(dip)
                .set(sqdm_core::FeedbackParams::Tracker(
                    sqdm_core::TrackerParams {
                        on_point_corner: corner,
                        ..sqdm_core::TrackerParams::adaptive(dip, c.ts as f32)
                    },
                ));
        }
        let o = simulate(&c, &|_| {}).unwrap();
        (o.recovered_pixels(), o.potentials[0].record.clone())
    };
    let (recovered_default, default) = run(sqdm_core::tracker::ON_POINT_PER_BANDWIDTH);
    let (recovered, higher) = run(1.75);
    eprintln!(
        "corner 1·λ: {recovered_default} px recovered, {:.2} dB; 1.75·λ: {recovered} px, {:.2} dB",
        default.psnr_db, higher.psnr_db
    );
    assert!(recovered_default > 0, "the default recovered nothing");
    assert!(!higher.lost && recovered == 0, "{recovered} px recovered");
    assert!(higher.psnr_db > default.psnr_db + 2.0);
}
