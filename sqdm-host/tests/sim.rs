//! Simulator tests against independent expectations.

use sqdm_core::{
    Dip, FeedbackParams, ImageReference, PlantParams, PotentialReference, Spectrum, SpectrumParams,
    Stc, StcParams,
};
use sqdm_host::io::Map2;
use sqdm_host::params::{paper_esc, ParamSet};
use sqdm_host::sim::experiments::shape_run;
use sqdm_host::sim::run::{simulate, SimConfig};
use sqdm_host::sim::sample::{BuiltIn, Sample};

fn constant_sample(n: usize) -> Sample {
    let m = 600e-10;
    let p = SpectrumParams::paper_positions();
    Sample {
        name: "constant".into(),
        v_neg: Map2::filled(n, n, p.v_neg as f64, m, m).unwrap(),
        v_pos: Map2::filled(n, n, p.v_pos as f64, m, m).unwrap(),
        phi: None,
    }
}

#[test]
fn noise_free_constant_map_is_reproduced_by_every_controller() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    for ff in [false, true] {
        let mut cfg = SimConfig::paper(constant_sample(12));
        cfg.plant = PlantParams {
            noise_sigma: 0.0,
            ..PlantParams::paper()
        };
        cfg.scan_time_s = 12.0 * 2.0 * 6.0; // 6 s per pass
        cfg.feedforward = ff;
        cfg.laws = FeedbackParams::NAMES.to_vec();
        let out = simulate(&cfg, &|_| {}).unwrap();
        assert_eq!(out.dips.len(), 6);
        for d in &out.dips {
            // Independent expectation: the spectrum minimum by Newton's
            // method on the model (the STC map has its offset removed).
            let vmin = spectrum.dip_minimum(d.dip, dips).unwrap();
            for &v in d.map.data() {
                assert!(
                    (v - vmin).abs() < 0.1e-3,
                    "{:?} {} ff {ff}: {v} vs {vmin}",
                    d.dip,
                    d.law
                );
            }
            if d.law == "stc" {
                let stc = Stc::<f32>::new(&StcParams::paper(d.dip), &spectrum, d.dip, dips, 5e-3)
                    .unwrap();
                let op = d.record.operating_point.unwrap();
                assert_eq!(
                    op.image,
                    ImageReference::Minimum {
                        offset: stc.offset()
                    }
                );
                assert_eq!(op.bias, stc.operating_point());
            }
        }
        // Φ* of a constant map at the reference point is 0 up to the
        // minima's offset from the dip parameters.
        let r = PotentialReference::paper();
        let vn = spectrum.dip_minimum(Dip::Negative, dips).unwrap();
        let vp = spectrum.dip_minimum(Dip::Positive, dips).unwrap();
        for p in &out.potentials {
            for &v in p.image.data() {
                assert!((v - r.phi_star(vn, vp)).abs() < 0.2e-3);
            }
        }
    }
}

#[test]
fn feedforward_lowers_the_potential_error_on_the_island() {
    // The paper's claim, with fixed seeds, on a reduced island scan.
    let r = PotentialReference::paper();
    let sample = BuiltIn::Island.build(100, 600.0, &r).unwrap();
    let mut mse = std::collections::HashMap::new();
    for ff in [false, true] {
        let mut cfg = SimConfig::paper(sample.clone());
        cfg.scan_time_s = 7200.0;
        cfg.feedforward = ff;
        cfg.seed = 3;
        let out = simulate(&cfg, &|_| {}).unwrap();
        for p in &out.potentials {
            mse.insert((p.law, ff), p.record.mse_v2);
        }
    }
    for c in ["esc", "stc"] {
        let (off, on) = (mse[&(c, false)], mse[&(c, true)]);
        assert!(on < off, "{c:?}: with FF {on} V², without {off} V²");
    }
}

#[test]
fn deeper_and_narrower_dips_make_the_esc_converge_faster() {
    let mut esc = paper_esc(Dip::Negative);
    esc.gain = 1e-5;
    let settle = |depth: f32, width: f32| {
        let mut plant = PlantParams::paper();
        plant.spectrum.d_neg *= depth;
        plant.spectrum.w_neg *= width;
        let (_, _, s) = shape_run(&plant, &esc, 5e-3, 0.011, 1).unwrap();
        s.unwrap()
    };
    let depths: Vec<f64> = [0.5, 1.0, 2.0].iter().map(|&m| settle(m, 1.0)).collect();
    let widths: Vec<f64> = [0.5, 1.0, 2.0].iter().map(|&m| settle(1.0, m)).collect();
    assert!(
        depths[0] > depths[1] && depths[1] > depths[2],
        "depth: {depths:?}"
    );
    assert!(
        widths[0] < widths[1] && widths[1] < widths[2],
        "width: {widths:?}"
    );
}

#[test]
fn bad_inputs_give_errors_not_panics() {
    let mut cfg = SimConfig::paper(constant_sample(12));
    cfg.scan_time_s = 1.0; // fewer samples than pixels per pass
    assert!(simulate(&cfg, &|_| {}).is_err());
    let mut cfg = SimConfig::paper(constant_sample(12));
    // Wrong sign for the negative dip.
    cfg.params.neg.set(FeedbackParams::Stc(StcParams {
        gain: -0.04,
        ..StcParams::paper(Dip::Negative)
    }));
    let e = simulate(&cfg, &|_| {}).unwrap_err().to_string();
    assert!(e.contains("stc.gain"), "{e}");
    let _ = ParamSet::paper();
}

fn sqdm_potential_mse(sample: BuiltIn, pixels: usize, scan_time_s: f64, seed: u64) -> (f64, bool) {
    tracker_potential_mse(sample, pixels, scan_time_s, seed, 5e-3)
}

fn tracker_potential_mse(
    sample: BuiltIn,
    pixels: usize,
    scan_time_s: f64,
    seed: u64,
    ts: f64,
) -> (f64, bool) {
    let s = sample
        .build(pixels, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(s);
    cfg.laws = vec!["tracker"];
    cfg.scan_time_s = scan_time_s;
    cfg.seed = seed;
    cfg.ts = ts;
    let out = simulate(&cfg, &|_| {}).unwrap();
    let p = &out.potentials[0].record;
    (p.mse_v2, p.lost)
}

#[test]
fn sqdm_mse_falls_as_the_scan_time_rises() {
    // The paper's Fig. image_MSE_PSNR trend, with the method that tracks
    // (the paper method's STC error is dominated by the background slide
    // and stays flat; see README).
    let mse: Vec<f64> = [7200.0, 14400.0, 21600.0]
        .iter()
        .map(|&t| sqdm_potential_mse(BuiltIn::Island, 100, t, 2).0)
        .collect();
    assert!(mse[0] > mse[1] && mse[1] > mse[2], "{mse:?}");
}

#[test]
fn the_tracker_works_at_every_sample_period() {
    // σ per sample fixed (the paper's plant): a faster loop averages more
    // samples, so it can only do better. Before the tracker's error had a
    // low-pass of its own, the slew limit clipped its per-sample noise:
    // on this map 500 µs lost 2 dB and 200 µs lost the negative dip; and
    // at 50 µs, before the dip's loss and return were decided over a time
    // rather than a sample, the recovery never finished (the map's edge
    // throws the negative loop off the dip: 24.5 dB, now 42.6 dB).
    let psnr = |ts: f64| {
        let (mse, lost) = tracker_potential_mse(BuiltIn::Island, 40, 600.0, 3, ts);
        assert!(!lost, "Ts = {ts} s: a dip was lost");
        sqdm_host::sim::metrics::psnr_db(mse)
    };
    let at_5ms = psnr(5e-3);
    for ts in [1e-3, 200e-6, 50e-6] {
        let p = psnr(ts);
        assert!(
            p >= at_5ms - 1.0,
            "Ts = {ts} s: {p:.2} dB, 5 ms: {at_5ms:.2} dB"
        );
    }
}

#[test]
fn the_adaptive_tracker_is_one_loop_at_every_sample_period() {
    // A constant noise density (how a PLL's output noise behaves): one
    // continuous-time loop gives the same image at every Ts. The adaptive
    // bandwidth first scaled the PI's increment, whose proportional part
    // then rectified the gain's own noise into a bias: on this map 75.7 dB
    // at 5 ms, 67.2 at 1 ms, 65.2 at 250 µs. It now scales the error the
    // PI acts on: 77.1, 77.2, 77.3 dB.
    let psnr = |ts: f64| {
        let s = BuiltIn::Island
            .build(100, 600.0, &PotentialReference::paper())
            .unwrap();
        let mut cfg = SimConfig::paper(s);
        cfg.laws = vec!["tracker"];
        cfg.scan_time_s = 3600.0;
        cfg.ts = ts;
        cfg.plant.noise_sigma = sqdm_core::plant::noise_sigma_for_asd(3e-3, ts as f32);
        let out = simulate(&cfg, &|_| {}).unwrap();
        let p = &out.potentials[0].record;
        assert!(!p.lost, "Ts = {ts} s: a dip was lost");
        sqdm_host::sim::metrics::psnr_db(p.mse_v2)
    };
    let at_5ms = psnr(5e-3);
    for ts in [1e-3, 250e-6] {
        let p = psnr(ts);
        assert!(
            (p - at_5ms).abs() < 1.0,
            "Ts = {ts} s: {p:.2} dB, 5 ms: {at_5ms:.2} dB"
        );
    }
}

#[test]
fn sqdm_meets_the_headline_on_the_island_at_2h() {
    // Issue target: ≥ 70 dB at 2 h on the island (200 px), no dip lost.
    let (mse, lost) = sqdm_potential_mse(BuiltIn::Island, 200, 7200.0, 1);
    let psnr = sqdm_host::sim::metrics::psnr_db(mse);
    assert!(!lost);
    assert!(psnr >= 70.0, "PSNR {psnr} dB");
}

#[test]
fn auto_params_fit_the_first_pixel_and_meet_the_headline() {
    // `--params auto`: the controllers only know a fit of a simulated sweep
    // at the first pixel; the images are still judged against the truth.
    let s = BuiltIn::Island
        .build(200, 600.0, &PotentialReference::paper())
        .unwrap();
    let mut cfg = SimConfig::paper(s);
    cfg.laws = vec!["tracker"];
    let first = cfg.sample.dip_positions()[0];
    let (params, model) =
        sqdm_host::tune::auto_params(first, &cfg.plant, cfg.seed + 100, &cfg.params).unwrap();
    // The fit is close to, but not, the plant's spectrum.
    let truth = cfg.plant.spectrum;
    assert!((model.spectrum.w_neg - truth.w_neg).abs() / truth.w_neg < 0.05);
    assert!(model.spectrum != truth);
    cfg.params = params;
    cfg.controller_model = Some(model);
    let out = simulate(&cfg, &|_| {}).unwrap();
    let p = &out.potentials[0].record;
    assert!(!p.lost);
    assert!(p.psnr_db >= 70.0, "PSNR {} dB", p.psnr_db);
}
