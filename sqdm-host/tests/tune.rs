//! `sqdm tune`: spectrum fit and controller derivation on synthetic sweeps
//! measured through the emulated PLL and noise (`sqdm_core::Plant`).

use proptest::prelude::*;
use rayon::prelude::*;
use sqdm_core::{
    Dip, DipPositions, Esc, EscParams, EscState, FeedbackParams, Plant, PlantParams, Spectrum,
    SpectrumParams, Stc, StcParams,
};

fn esc_of(laws: &LawSet) -> EscParams {
    match laws.get("esc") {
        Some(FeedbackParams::Esc(e)) => *e,
        other => panic!("no ESC: {other:?}"),
    }
}

fn stc_of(laws: &LawSet) -> StcParams {
    match laws.get("stc") {
        Some(FeedbackParams::Stc(s)) => *s,
        other => panic!("no STC: {other:?}"),
    }
}
use sqdm_host::params::{LawSet, ParamSet};
use sqdm_host::tune::fit::{SpectrumCurve, V_NEG, V_POS, W_NEG, W_POS};
use sqdm_host::tune::*;
use std::path::Path;

/// The paper's full spectrum, 2 mV spacing, 0.5 s (5/ω_PLL) per point.
const FULL: (f64, f64) = (-1.8, 4.8);
const FULL_POINTS: usize = 3301;
const DWELL: f64 = 0.5;

fn sweep(range: (f64, f64), points: usize, dwell: f64, seed: u64) -> Vec<(f64, f64)> {
    synthetic_sweep(
        &SpectrumParams::paper(),
        SpectrumParams::paper_positions(),
        range,
        points,
        dwell,
        &PlantParams::paper(),
        seed,
    )
    .unwrap()
}

fn opts(dwell: Option<f64>) -> TuneOptions {
    TuneOptions {
        fit: FitOptions {
            lag: dwell.map_or(0.0, |d| FitOptions::lag_of(10.0, d)),
            ..FitOptions::default()
        },
        ..TuneOptions::default()
    }
}

fn truth_minimum(dip: Dip) -> f64 {
    Spectrum::paper()
        .dip_minimum(dip, SpectrumParams::paper_positions())
        .unwrap()
}

/// (V⁻ error, V⁺ error, w⁻ rel. error, w⁺ rel. error) of a fit.
fn errors(f: &SpectrumFit) -> [f64; 4] {
    let t = SpectrumParams::paper();
    let p = SpectrumParams::paper_positions();
    [
        f.values[V_NEG] - p.v_neg as f64,
        f.values[V_POS] - p.v_pos as f64,
        f.values[W_NEG] / t.w_neg as f64 - 1.0,
        f.values[W_POS] / t.w_pos as f64 - 1.0,
    ]
}

#[test]
fn fixed_seed_full_sweep_recovers_tab_i() {
    let pts = sweep(FULL, FULL_POINTS, DWELL, 1);
    let r = tune(&pts, &opts(Some(DWELL)), "synthetic").unwrap();
    let f = &r.fit;
    assert_eq!(f.model, FitModel::BothDips);
    assert!(f.converged);
    let [dvn, dvp, dwn, dwp] = errors(f);
    println!(
        "seed 1: ΔV⁻ = {:.3} mV, ΔV⁺ = {:.3} mV, Δw⁻ = {:.2} %, Δw⁺ = {:.2} %",
        dvn * 1e3,
        dvp * 1e3,
        dwn * 100.0,
        dwp * 100.0
    );
    assert!(dvn.abs() < 1e-3 && dvp.abs() < 1e-3, "{dvn} {dvp}");
    assert!(dwn.abs() < 0.05 && dwp.abs() < 0.05, "{dwn} {dwp}");
    // The spectrum minima too.
    for dip in [Dip::Negative, Dip::Positive] {
        let e = f.vmin(dip).unwrap() - truth_minimum(dip);
        assert!(e.abs() < 1e-3, "{dip:?} minimum off by {e}");
    }
    // The rest of Tab. I, against the reported errors.
    let t = SpectrumCurve::from_params(&SpectrumParams::paper(), SpectrumParams::paper_positions());
    for (i, name) in PARAM_NAMES.iter().enumerate() {
        let se = f.stderr[i].unwrap();
        let z = (f.values[i] - t.p[i]) / se;
        assert!(
            z.abs() < 4.5,
            "{name}: {} vs {} (z = {z:.2})",
            f.values[i],
            t.p[i]
        );
    }
    // The noise σ is recovered.
    assert!((f.sigma_hat - 0.03).abs() < 0.002, "σ̂ = {}", f.sigma_hat);
}

#[test]
fn fifty_seeds_all_pass_and_errors_match_the_scatter() {
    let fits: Vec<SpectrumFit> = (100..150u64)
        .into_par_iter()
        .map(|seed| {
            fit_spectrum(
                &sweep(FULL, FULL_POINTS, DWELL, seed),
                &opts(Some(DWELL)).fit,
            )
            .unwrap()
        })
        .collect();
    let mut worst = [0.0f64; 4];
    for (k, f) in fits.iter().enumerate() {
        let e = errors(f);
        for (w, x) in worst.iter_mut().zip(e) {
            *w = w.max(x.abs());
        }
        assert!(
            e[0].abs() < 1e-3 && e[1].abs() < 1e-3,
            "seed {}: V errors {e:?}",
            100 + k
        );
        assert!(
            e[2].abs() < 0.05 && e[3].abs() < 0.05,
            "seed {}: width errors {e:?}",
            100 + k
        );
        let en = f.vmin_neg.unwrap() - truth_minimum(Dip::Negative);
        assert!(en.abs() < 1e-3, "seed {}: V_min⁻ off by {en}", 100 + k);
    }
    println!(
        "50 seeds, worst: |ΔV⁻| = {:.3} mV, |ΔV⁺| = {:.3} mV, |Δw⁻| = {:.2} %, |Δw⁺| = {:.2} %",
        worst[0] * 1e3,
        worst[1] * 1e3,
        worst[2] * 100.0,
        worst[3] * 100.0
    );
    // Reported standard errors against the observed spread.
    let n = fits.len() as f64;
    let check =
        |name: &str, value: &dyn Fn(&SpectrumFit) -> f64, se: &dyn Fn(&SpectrumFit) -> f64| {
            let xs: Vec<f64> = fits.iter().map(value).collect();
            let mean = xs.iter().sum::<f64>() / n;
            let spread = (xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0)).sqrt();
            let reported = fits.iter().map(se).sum::<f64>() / n;
            let ratio = reported / spread;
            println!("{name:<9} spread {spread:.3e}, reported {reported:.3e}, ratio {ratio:.2}");
            assert!((0.5..=2.0).contains(&ratio), "{name}: ratio {ratio}");
        };
    for (i, name) in PARAM_NAMES.iter().enumerate() {
        check(name, &|f| f.values[i], &|f| f.stderr[i].unwrap());
    }
    check("vmin_neg", &|f| f.vmin_neg.unwrap(), &|f| {
        f.vmin_neg_stderr.unwrap()
    });
    check("vmin_pos", &|f| f.vmin_pos.unwrap(), &|f| {
        f.vmin_pos_stderr.unwrap()
    });
}

#[test]
fn one_dip_local_sweeps_fit_the_reduced_model() {
    let p = SpectrumParams::paper_positions();
    let t = SpectrumParams::paper();
    // ±7 w⁻ around V⁻ at 1 mV; ±3.5 w⁺ around V⁺ at 1 mV.
    for (dip, range, points) in [
        (Dip::Negative, (-1.45, -1.15), 301),
        (Dip::Positive, (4.0, 4.6), 601),
    ] {
        for seed in [1u64, 2, 3] {
            let pts = sweep(range, points, DWELL, seed);
            let r = tune(&pts, &opts(Some(DWELL)), "local").unwrap();
            let f = &r.fit;
            let other = match dip {
                Dip::Negative => Dip::Positive,
                Dip::Positive => Dip::Negative,
            };
            assert!(
                f.model.has(dip) && !f.model.has(other),
                "{dip:?}: {:?}",
                f.model
            );
            let (v, w, v0, w0) = match dip {
                Dip::Negative => (V_NEG, W_NEG, p.v_neg, t.w_neg),
                Dip::Positive => (V_POS, W_POS, p.v_pos, t.w_pos),
            };
            let dv = f.get(v).unwrap() - v0 as f64;
            let dw = f.get(w).unwrap() / w0 as f64 - 1.0;
            let dm = f.vmin(dip).unwrap() - truth_minimum(dip);
            println!(
                "{dip:?} seed {seed}: ΔV = {:.3} mV, Δw = {:.2} %, ΔV_min = {:.3} mV (± {:.3})",
                dv * 1e3,
                dw * 100.0,
                dm * 1e3,
                f.vmin_stderr(dip).unwrap() * 1e3
            );
            assert!(dv.abs() < 1e-3 && dw.abs() < 0.05);
            assert!(dm.abs() < 4.0 * f.vmin_stderr(dip).unwrap().max(0.25e-3));
            // Absent in the API and as null in the JSON.
            assert!(f.vmin(other).is_none());
            let j = r.to_json();
            let absent: &[&str] = match dip {
                Dip::Negative => &["d_pos", "v_pos", "w_pos", "a1", "a2", "a3", "vmin_pos"],
                Dip::Positive => &["d_neg", "v_neg", "w_neg", "vmin_neg"],
            };
            for name in absent {
                assert!(j["fit"][name].is_null(), "{name} should be null");
                if !name.starts_with("vmin") {
                    assert!(j["fit"]["stderr"][name].is_null());
                }
            }
            assert!(j["fit"]["c1"].is_number());
            assert!(j["derived"][other.name()].is_null());
            assert_eq!(j["params_source"][other.name()], "paper");
            assert_eq!(j["params_source"][dip.name()], "fit");
            // The absent dip keeps the paper's parameters.
            assert_eq!(*r.derived.params.dip(other), *ParamSet::paper().dip(other));
        }
    }
}

#[test]
fn hard_sweeps_coarse_noise_free_and_noisy() {
    let run = |range, points, sigma: f32| {
        let plant = PlantParams {
            noise_sigma: sigma,
            ..PlantParams::paper()
        };
        let pts = synthetic_sweep(
            &SpectrumParams::paper(),
            SpectrumParams::paper_positions(),
            range,
            points,
            DWELL,
            &plant,
            1,
        )
        .unwrap();
        let o = opts(Some(DWELL));
        let f = fit_spectrum(&pts, &o.fit);
        if let Ok(f) = &f {
            derive_params(f, &o.derive).unwrap();
        }
        f
    };
    // 10 mV and 20 mV steps: the negative dip has 2–4 points per width.
    for points in [661, 331] {
        let f = run(FULL, points, 0.03).unwrap();
        let e = errors(&f);
        assert_eq!(f.model, FitModel::BothDips);
        assert!(
            e[0].abs() < 1e-3 && e[1].abs() < 1e-3 && e[2].abs() < 0.06,
            "{points}: {e:?}"
        );
    }
    // Noise-free (f32 rounding only): exact, and a dip's own tail is not
    // taken for the other dip.
    let f = run(FULL, 1001, 0.0).unwrap();
    assert!(
        errors(&f).iter().all(|e| e.abs() < 1e-5),
        "{:?}",
        errors(&f)
    );
    let f = run((-1.45, -1.15), 301, 0.0).unwrap();
    assert_eq!(f.model, FitModel::NegativeOnly);
    assert!((f.values[V_NEG] + 1.3).abs() < 1e-6);
    let f = run((4.0, 4.6), 301, 0.0).unwrap();
    assert_eq!(f.model, FitModel::PositiveOnly);
    assert!((f.values[W_POS] / 0.087 - 1.0).abs() < 1e-4);
    // σ = 1 Hz: the 1.1 Hz negative dip is below detection, the positive
    // dip is still fitted and tunable.
    let f = run(FULL, FULL_POINTS, 1.0).unwrap();
    assert_eq!(f.model, FitModel::PositiveOnly);
    assert!((f.values[V_POS] - 4.3).abs() < 3.0 * f.stderr[V_POS].unwrap());
    // Between the dips: nothing to fit.
    assert!(matches!(
        run((-1.0, 4.0), 2501, 0.03),
        Err(FitError::NoDip { .. })
    ));
}

#[test]
fn the_dip_hint_forces_a_one_dip_model_on_a_full_sweep() {
    let pts = sweep(FULL, FULL_POINTS, DWELL, 5);
    let mut o = opts(Some(DWELL));
    o.fit.only = Some(Dip::Positive);
    let f = fit_spectrum(&pts, &o.fit).unwrap();
    assert_eq!(f.model, FitModel::PositiveOnly);
    assert!((f.values[V_POS] - 4.3).abs() < 2e-3);
}

#[test]
fn pll_lag_biases_a_fast_sweep_unless_modelled() {
    // 20 ms per 2 mV point: r = e^{−0.2} = 0.82, a shift of ≈ 9 mV.
    let dwell = 0.02;
    let pts = sweep((-1.45, 4.6), 3026, dwell, 7);
    let settled = fit_spectrum(&pts, &opts(None).fit).unwrap();
    let modelled = fit_spectrum(&pts, &opts(Some(dwell)).fit).unwrap();
    let biased = errors(&settled);
    let fixed = errors(&modelled);
    println!(
        "fast sweep: settled model ΔV⁻ = {:.2} mV, ΔV⁺ = {:.2} mV; lag model {:.3} / {:.3} mV",
        biased[0] * 1e3,
        biased[1] * 1e3,
        fixed[0] * 1e3,
        fixed[1] * 1e3
    );
    assert!(biased[0] > 3e-3 && biased[1] > 3e-3, "{biased:?}");
    assert!(fixed[0].abs() < 1e-3 && fixed[1].abs() < 1e-3, "{fixed:?}");
    assert!(fixed[2].abs() < 0.05 && fixed[3].abs() < 0.05, "{fixed:?}");
}

#[test]
fn derived_parameters_build_follow_the_guidelines_and_hit_their_rates() {
    let pts = sweep(FULL, FULL_POINTS, DWELL, 3);
    let r = tune(&pts, &opts(Some(DWELL)), "synthetic").unwrap();
    let ts = 5e-3f32;
    let truth = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    for dip in [Dip::Negative, Dip::Positive] {
        let t = r.derived.dip(dip).unwrap();
        let p = r.derived.params.dip(dip);
        assert_eq!((esc_of(p), stc_of(p)), (t.esc, t.stc));
        // The paper's guidelines.
        let w = t.width as f32;
        assert!(esc_of(p).dither_amplitude <= 0.25 * w * 1.0001);
        let wd = esc_of(p).dither_omega;
        assert!((2.0 * 10.0..=10.0 * 10.0).contains(&wd));
        assert!(esc_of(p).highpass_omega >= 0.5 * wd);
        assert!((0.1 * wd..=0.5 * wd).contains(&esc_of(p).lowpass_omega));
        assert!(esc_of(p).guidelines(w, ts).is_empty());
        assert!(t.guidelines_broken.is_empty());
        // Builds against the fitted and against the true spectrum.
        let esc = Esc::<f32>::new(&esc_of(p), ts).unwrap();
        assert!(esc.check_rate(t.curvature as f32).is_none());
        let rate = esc.loop_rate(t.curvature as f32);
        assert!(
            (rate - 0.1 * esc_of(p).lowpass_omega).abs() < 1e-3,
            "ESC rate {rate}"
        );
        let fitted = Spectrum::new(r.fit.spectrum_params()).unwrap();
        for (s, d) in [(&fitted, r.fit.dip_positions()), (&truth, dips)] {
            let stc = Stc::<f32>::new(&stc_of(p), s, dip, d, ts).unwrap();
            // Inner slope, away from the minimum, critically damped.
            assert!(stc.offset() * dip.inner_sign() as f32 > 0.5 * w);
            assert!(
                (stc.loop_rate() - 2.5).abs() < 0.05,
                "STC rate {}",
                stc.loop_rate()
            );
        }
        assert!((t.stc_damping - 1.0).abs() < 1e-9);
        // The steepest point of the inner slope.
        let m = SpectrumCurve::from_params(truth.params(), dips);
        let slope = |v: f64| m.derivatives(v)[1].abs();
        let v = t.stc_v_ref;
        assert!(slope(v) >= slope(v - 0.05 * t.width) && slope(v) >= slope(v + 0.05 * t.width));
    }
}

/// Runs a bare ESC or STC loop on the paper's plant (noise σ = `sigma`)
/// from 0.5 w away for `seconds`; returns the mean and RMS deviation of Vb
/// over the last two thirds.
fn closed_loop(dip: Dip, params: &ParamSet, esc: bool, sigma: f32, seconds: f64) -> (f64, f64) {
    let ts = 5e-3f32;
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let w = spectrum.params().width(dip) as f64;
    let start = truth_minimum(dip) + dip.inner_sign() * 0.5 * w;
    let plant_params = PlantParams {
        noise_sigma: sigma,
        ..PlantParams::paper()
    };
    let mut plant = Plant::new(&plant_params, ts, 11, start as f32, dips).unwrap();
    let p = params.dip(dip);
    let e = Esc::<f32>::new(&esc_of(p), ts).unwrap();
    let s = Stc::<f32>::new(&stc_of(p), &spectrum, dip, dips, ts).unwrap();
    let mut st = EscState::new();
    let mut vb = start as f32;
    let mut vb_mod = vb;
    let n = (seconds / ts as f64) as usize;
    let mut kept = Vec::with_capacity(n);
    for i in 0..n {
        let df = plant.step(vb_mod, dips);
        if esc {
            let out = e.step(&mut st, df);
            vb += out.dvb;
            vb_mod = vb + out.dither;
        } else {
            vb += s.step(df).dvb;
            vb_mod = vb;
        }
        if i >= n / 3 {
            kept.push(vb as f64);
        }
    }
    let mean = kept.iter().sum::<f64>() / kept.len() as f64;
    let rms = (kept.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / kept.len() as f64).sqrt();
    (mean, rms)
}

#[test]
fn derived_parameters_track_the_paper_plant_as_predicted() {
    let pts = sweep(FULL, FULL_POINTS, DWELL, 4);
    let r = tune(&pts, &opts(Some(DWELL)), "synthetic").unwrap();
    let dips = SpectrumParams::paper_positions();
    for dip in [Dip::Negative, Dip::Positive] {
        let t = r.derived.dip(dip).unwrap();
        // ESC, noise-free: settles at the minimum plus the predicted dither
        // bias (the fitted model's sine average).
        let (v, _) = closed_loop(dip, &r.derived.params, true, 0.0, 45.0);
        let e = v - truth_minimum(dip);
        println!(
            "{dip:?} ESC noise-free: offset {:.4} mV, predicted bias {:.4} mV",
            e * 1e3,
            t.esc_predicted_bias * 1e3
        );
        assert!(
            (e - t.esc_predicted_bias).abs() < 0.03e-3,
            "{dip:?} ESC offset {e}"
        );
        // ESC with σ = 0.03 Hz: the jitter is as predicted.
        let (v, rms) = closed_loop(dip, &r.derived.params, true, 0.03, 150.0);
        println!(
            "{dip:?} ESC σ = 0.03: offset {:.3} mV, jitter {:.3} mV (predicted {:.3})",
            (v - truth_minimum(dip)) * 1e3,
            rms * 1e3,
            t.esc_predicted_jitter * 1e3
        );
        let ratio = rms / t.esc_predicted_jitter;
        assert!((0.6..1.6).contains(&ratio), "{dip:?} jitter ratio {ratio}");
        assert!(
            (v - truth_minimum(dip) - t.esc_predicted_bias).abs() < 3.0 * t.esc_predicted_jitter
        );
        // STC: settles at its operating point on the true spectrum.
        let stc = Stc::<f32>::new(
            &stc_of(r.derived.params.dip(dip)),
            &Spectrum::paper(),
            dip,
            dips,
            5e-3,
        )
        .unwrap();
        let (v, rms) = closed_loop(dip, &r.derived.params, false, 0.03, 15.0);
        let e = v - stc.operating_point() as f64;
        println!(
            "{dip:?} STC σ = 0.03: offset {:.3} mV, jitter {:.3} mV",
            e * 1e3,
            rms * 1e3
        );
        assert!(e.abs() < 0.2e-3, "{dip:?} STC error {e}");
    }
}

#[test]
fn json_has_the_documented_shape_and_params_round_trip() {
    let pts = sweep(FULL, FULL_POINTS, DWELL, 9);
    let r = tune(&pts, &opts(Some(DWELL)), "synthetic").unwrap();
    let j = r.to_json();
    for name in PARAM_NAMES.iter().chain(&["vmin_neg", "vmin_pos"]) {
        assert!(j["fit"][name].is_number(), "fit.{name}");
    }
    for name in PARAM_NAMES {
        assert!(
            j["fit"]["stderr"][name].as_f64().unwrap() > 0.0,
            "stderr.{name}"
        );
    }
    let back: ParamSet = serde_json::from_value(j["params"].clone()).unwrap();
    assert_eq!(back, r.derived.params);
    // What `sqdm simulate --params FILE` reads.
    let dir = std::env::temp_dir().join(format!("sqdm-tune-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("params.json");
    std::fs::write(&file, serde_json::to_string_pretty(&j["params"]).unwrap()).unwrap();
    assert_eq!(ParamSet::from_file(&file).unwrap(), r.derived.params);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn sweep_csv_round_trips_and_plots() {
    let pts = sweep((-1.45, -1.15), 301, DWELL, 2);
    let dir = std::env::temp_dir().join(format!("sqdm-tune-csv-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let file = dir.join("sweep.csv");
    write_sweep(&file, &pts).unwrap();
    assert_eq!(read_sweep(&file).unwrap(), pts);
    let f = fit_spectrum(&pts, &FitOptions::default()).unwrap();
    let png = dir.join("fit.png");
    plot_fit(&png, &pts, &f).unwrap();
    assert!(std::fs::metadata(&png).unwrap().len() > 1000);
    std::fs::remove_dir_all(&dir).ok();
}

fn parse_err(text: &str) -> String {
    parse_sweep(Path::new("sweep.csv"), text.as_bytes())
        .unwrap_err()
        .to_string()
}

#[test]
fn garbage_csv_errors_name_file_line_column() {
    // A header row is read (issue 13); one that names no bias column is not.
    let with_header = parse_sweep(Path::new("sweep.csv"), b"Vb,df\n1,2\n").unwrap();
    assert_eq!(with_header, vec![(1.0, 2.0)]);
    assert!(parse_err("a,b,c\n1,2,3\n").starts_with("sweep.csv:1: no bias column"));
    assert_eq!(
        parse_err("1,2,3\n4,5,6\n"),
        "sweep.csv:1:3: expected 2 columns (Vb in V, Δf in Hz), found 3"
    );
    assert_eq!(
        parse_err("1\n2\n"),
        "sweep.csv:1:2: expected 2 columns (Vb in V, Δf in Hz), found 1"
    );
    assert!(parse_err("1,2\n3,4\n5,x\n").starts_with("sweep.csv:3:2:"));
    assert!(parse_err("1,2\n3,4,5\n").starts_with("sweep.csv:2:"));
    assert!(parse_err("1,2\n3,nan\n").starts_with("sweep.csv:2:2:"));
    assert!(parse_err("").starts_with("sweep.csv"));
    let missing = read_sweep(Path::new("/nonexistent/sweep.csv")).unwrap_err();
    assert!(missing.to_string().starts_with("/nonexistent/sweep.csv"));
}

#[test]
fn sweeps_without_a_dip_get_clear_errors() {
    // A pure parabola with noise.
    let plant = PlantParams::paper();
    let flat = SpectrumParams {
        d_neg: 0.0,
        d_pos: 0.0,
        ..SpectrumParams::paper()
    };
    let pts = synthetic_sweep(
        &flat,
        SpectrumParams::paper_positions(),
        FULL,
        1001,
        DWELL,
        &plant,
        1,
    )
    .unwrap();
    let e = tune(&pts, &TuneOptions::default(), "flat.csv").unwrap_err();
    let msg = e.to_string();
    assert!(msg.starts_with("flat.csv: no dip found"), "{msg}");
    // Noise-free straight line, constant Δf, constant Vb, too few points.
    let line: Vec<(f64, f64)> = (0..100)
        .map(|i| (i as f64 * 0.01, 0.5 * i as f64))
        .collect();
    assert!(matches!(
        fit_spectrum(&line, &FitOptions::default()),
        Err(FitError::NoDip { .. })
    ));
    let constant: Vec<(f64, f64)> = (0..100).map(|i| (i as f64 * 0.01, 1.0)).collect();
    assert!(fit_spectrum(&constant, &FitOptions::default()).is_err());
    let same_vb: Vec<(f64, f64)> = (0..100).map(|i| (1.0, i as f64)).collect();
    assert!(matches!(
        fit_spectrum(&same_vb, &FitOptions::default()),
        Err(FitError::NoRange(_))
    ));
    assert!(matches!(
        fit_spectrum(&line[..5], &FitOptions::default()),
        Err(FitError::TooFewPoints { .. })
    ));
    let nan = vec![(f64::NAN, 1.0); 50];
    assert!(matches!(
        fit_spectrum(&nan, &FitOptions::default()),
        Err(FitError::NotFinite { .. })
    ));
    let bad_lag = FitOptions {
        lag: 1.5,
        ..FitOptions::default()
    };
    assert!(matches!(
        fit_spectrum(&line, &bad_lag),
        Err(FitError::Option(_))
    ));
}

#[test]
fn synthetic_sweep_rejects_bad_arguments() {
    let s = SpectrumParams::paper();
    let d = SpectrumParams::paper_positions();
    let p = PlantParams::paper();
    assert!(synthetic_sweep(&s, d, (1.0, 1.0), 10, 0.5, &p, 1).is_err());
    assert!(synthetic_sweep(&s, d, (f64::NAN, 1.0), 10, 0.5, &p, 1).is_err());
    assert!(synthetic_sweep(&s, d, (0.0, 1.0), 1, 0.5, &p, 1).is_err());
    assert!(synthetic_sweep(&s, d, (0.0, 1.0), 10, -1.0, &p, 1).is_err());
    let bad = PlantParams {
        pll_omega: -1.0,
        ..p
    };
    assert!(synthetic_sweep(&s, d, (0.0, 1.0), 10, 0.5, &bad, 1).is_err());
    // Same seed, same sweep; a descending sweep runs the other way.
    let a = synthetic_sweep(&s, d, (-1.4, -1.2), 50, 0.5, &p, 3).unwrap();
    assert_eq!(
        a,
        synthetic_sweep(&s, d, (-1.4, -1.2), 50, 0.5, &p, 3).unwrap()
    );
    let b = synthetic_sweep(&s, d, (-1.2, -1.4), 50, 0.5, &p, 3).unwrap();
    assert!(b[0].0 > b[49].0);
    assert_eq!(sweep_dwell(0.5), 100.0 * SWEEP_TS);
    assert_eq!(sweep_dwell(0.0), SWEEP_TS);
}

#[test]
fn cli_synthetic_json_and_errors() {
    let exe = env!("CARGO_BIN_EXE_sqdm");
    let out = std::process::Command::new(exe)
        .args(["tune", "--synthetic", "--seed", "2", "--json"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!((j["fit"]["v_neg"].as_f64().unwrap() + 1.3).abs() < 1e-3);
    assert!((j["fit"]["w_pos"].as_f64().unwrap() / 0.087 - 1.0).abs() < 0.05);
    let _: ParamSet = serde_json::from_value(j["params"].clone()).unwrap();
    // Text report, local sweep written and read back.
    let dir = std::env::temp_dir().join(format!("sqdm-tune-cli-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let csv = dir.join("local.csv");
    let out = std::process::Command::new(exe)
        .args([
            "tune",
            "--synthetic",
            "--range=-1.45,-1.15",
            "--points",
            "301",
        ])
        .arg("--write-sweep")
        .arg(&csv)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(text.contains("parabola + negative dip"), "{text}");
    let out = std::process::Command::new(exe)
        .args(["tune", "--json", "--sweep"])
        .arg(&csv)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let j: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert!(j["fit"]["v_pos"].is_null() && j["fit"]["v_neg"].is_number());
    // A malformed file: error naming file:line:column, failure status.
    let bad = dir.join("bad.csv");
    std::fs::write(&bad, "-1.3,0.1\n-1.2,zz\n").unwrap();
    let out = std::process::Command::new(exe)
        .args(["tune", "--sweep"])
        .arg(&bad)
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.csv:2:2:"), "{err}");
    // Synthetic-only options are refused with a measured sweep.
    let out = std::process::Command::new(exe)
        .args(["tune", "--seed", "3", "--sweep"])
        .arg(&csv)
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--seed applies to --synthetic"));
    std::fs::remove_dir_all(&dir).ok();
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        if let Ok(points) = parse_sweep(Path::new("fuzz.csv"), &bytes) {
            let _ = tune(&points, &TuneOptions::default(), "fuzz.csv");
        }
    }

    #[test]
    fn arbitrary_points_never_panic(
        points in proptest::collection::vec((-1e3f64..1e3, -1e3f64..1e3), 0..80),
        lag in 0.0f64..0.99,
    ) {
        let o = TuneOptions {
            fit: FitOptions { lag, ..FitOptions::default() },
            ..TuneOptions::default()
        };
        let _ = tune(&points, &o, "fuzz");
    }

    #[test]
    fn random_dips_never_panic(
        v in -1.5f64..1.5,
        w in 0.005f64..0.2,
        d in -5.0f64..-0.05,
        seed in 0u64..1000,
    ) {
        let spectrum = SpectrumParams {
            d_pos: 0.0,
            d_neg: d as f32,
            w_neg: w as f32,
            ..SpectrumParams::paper()
        };
        let dips = DipPositions { v_neg: v as f32, v_pos: 4.3 };
        let plant = PlantParams::paper();
        let pts = synthetic_sweep(&spectrum, dips, (v - 0.3, v + 0.3), 200, 0.5, &plant, seed)
            .unwrap();
        let _ = tune(&pts, &TuneOptions::default(), "random");
    }
}
