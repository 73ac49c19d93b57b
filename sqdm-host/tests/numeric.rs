//! `--numeric fixed` against `--numeric f32`: the fixed-point loop
//! (`sqdm_core::Fx`) must give the same Φ* images as the `f32` loop on the
//! island sample, to < 0.1 mV RMS and a PSNR within 0.5 dB (the `f32`
//! loop is the second, independent implementation of the same algorithms).

use sqdm_core::PotentialReference;
use sqdm_host::sim::run::{simulate, Numeric, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

#[test]
fn fixed_point_phi_images_match_f32_on_the_island() {
    // A reduced island scan at the speed of the paper's T_scan = 2 h scan
    // (18 s per line of 600 Å): 60 of the 200 lines' worth of time.
    let pixels = 60;
    let sample = BuiltIn::Island
        .build(pixels, 600.0, &PotentialReference::paper())
        .unwrap();
    let run = |numeric: Numeric| {
        let mut cfg = SimConfig::paper(sample.clone());
        cfg.scan_time_s = 7200.0 * pixels as f64 / 200.0;
        cfg.numeric = numeric;
        cfg.seed = 5;
        cfg.laws = sqdm_core::FeedbackParams::NAMES.to_vec();
        simulate(&cfg, &|_| {}).unwrap()
    };
    let (f, x) = (run(Numeric::F32), run(Numeric::Fixed));
    assert!(x.records().iter().all(|r| r.numeric == Numeric::Fixed));
    for kind in sqdm_core::FeedbackParams::NAMES {
        let pick = |o: &sqdm_host::sim::run::SimOutcome| {
            o.potentials
                .iter()
                .find(|p| p.law == kind)
                .map(|p| (p.image.data().to_vec(), p.record.psnr_db))
                .unwrap()
        };
        let ((a, pa), (b, pb)) = (pick(&f), pick(&x));
        let d: Vec<f64> = a
            .iter()
            .zip(&b)
            .map(|(u, v)| u - v)
            .filter(|e| e.is_finite())
            .collect();
        let rms = (d.iter().map(|e| e * e).sum::<f64>() / d.len() as f64).sqrt();
        eprintln!(
            "{kind}+FF: Φ* RMS difference {:.3} µV, PSNR {pa:.3} vs {pb:.3} dB",
            rms * 1e6
        );
        assert_eq!(d.len(), a.len(), "{kind:?}: non-finite pixels");
        assert!(rms < 0.1e-3, "{kind:?}: Φ* images differ by {rms} V RMS");
        assert!((pa - pb).abs() < 0.5, "{kind:?}: PSNR {pa} vs {pb}");
    }
}
