//! The fixed-point loop ([`Fx`]) against analytic values and against the
//! `f32` loop as a second implementation of the same algorithms:
//!
//! * the STC integrator has no dead band: a constant error e moves it by
//!   `K_STC·Ts·e` per sample (analytic), down to the rounding threshold
//!   the format analysis predicts;
//! * closed-loop equivalence: ESC+FF and STC+FF scanning a reduced island
//!   sample (moving dips, measurement noise) give Φ* images within 0.1 mV
//!   RMS of the `f32` images, with PSNRs within 0.5 dB;
//! * parameters that do not fit the format are rejected, naming the field.

use sqdm_core::feedforward::Direction;
use sqdm_core::num::Real;
use sqdm_core::*;

const N: usize = 64;
const TS: f32 = 5e-3;

fn stc_controller<T: Real>(ts: f32, gain: f32) -> (TwoDof<T>, Stc<f32>) {
    let dips = SpectrumParams::paper_positions();
    let spectrum = Spectrum::paper();
    let sp = StcParams {
        gain,
        ..StcParams::paper(Dip::Negative)
    };
    let p = ControllerParams {
        ts,
        dip: Dip::Negative,
        feedback: FeedbackParams::Stc(sp),
        feedforward: FeedforwardParams::per_pixel(600.0, 20, 1),
        limits: LimitParams::default(),
    };
    let ctrl = TwoDof::<T>::new(&p, &spectrum, dips, N).unwrap();
    let stc = Stc::<f32>::new(&sp, &spectrum, Dip::Negative, dips, ts).unwrap();
    (ctrl, stc)
}

/// Drives the fixed-point STC loop with a constant error `e` (Hz) for `n`
/// samples and returns the integrator's mean increment per sample, V.
fn stc_increment(e: f64, n: u32) -> f64 {
    let (ctrl, stc) = stc_controller::<Fx>(TS, 0.04);
    let mut st = TwoDofState::<Fx, N>::new(Fx::from_f32(-1.3));
    // The reference in the loop is the f32 value converted once; feeding
    // Δf = reference − e (exact fixed-point subtraction) makes the loop
    // error exactly Fx(e).
    let df = Fx::from_f32(stc.reference_hz()) - Fx::from_f64(e);
    let start = st.integrator();
    for _ in 0..n {
        let o = ctrl.step(&mut st, df, Fx::from_f32(300.0));
        assert!(o.status.0 == 0, "no limit may act: {:?}", o.status);
    }
    (st.integrator() - start).to_f64() / n as f64
}

#[test]
fn stc_integrator_has_no_dead_band() {
    let lsb = Fx::LSB.to_f64();
    let k_ts = 0.04 * 5e-3; // K_STC·Ts, analytic
                            // 1 mHz at K_STC = 0.04, Ts = 5 ms: K·Ts·e = 0.2 µV per sample, and
                            // 1 µHz: 0.2 nV per sample (the figure the issue quotes for the
                            // dead-band requirement), each over 10⁶ samples.
    for e in [1e-3f64, 1e-6] {
        let expected = k_ts * e;
        let measured = stc_increment(e, 1_000_000);
        // Bounds: the constant product rounds the same way every sample
        // (≤ ½ LSB), the f32 gain K·Ts carries ≤ 2⁻²⁴ relative error.
        let tol = 0.5 * lsb + expected * 2.0 * f32::EPSILON as f64;
        assert!(
            (measured - expected).abs() <= tol,
            "e = {e} Hz: {measured:e} V/sample vs K·Ts·e = {expected:e} (tol {tol:e})"
        );
    }
    // The residual dead band is where K·Ts·e rounds to zero: |e| < ½ LSB /
    // (K·Ts) ≈ 2.3 nHz. Just below it the integrator stands still, just
    // above it moves by exactly one LSB per sample.
    let threshold = 0.5 * lsb / k_ts;
    assert!(threshold < 3e-9, "dead band {threshold} Hz");
    assert_eq!(stc_increment(0.8 * threshold, 1000), 0.0);
    assert_eq!(stc_increment(1.2 * threshold, 1000), lsb);
    assert_eq!(stc_increment(-1.2 * threshold, 1000), -lsb);
}

#[test]
fn parameters_that_do_not_fit_are_rejected_by_name() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let esc = EscParams::paper(Dip::Negative);
    let base = ControllerParams {
        ts: TS,
        dip: Dip::Negative,
        feedback: FeedbackParams::Esc(esc),
        feedforward: FeedforwardParams::per_pixel(600.0, 20, 1),
        limits: LimitParams::default(),
    };
    let mut cases: Vec<(&str, ControllerParams)> = Vec::new();
    // ESC per-sample gain k·Ts·2/(a_d|G|) ≈ 2·10⁻¹⁰ < 2⁻³¹.
    let mut p = base;
    p.feedback = FeedbackParams::Esc(EscParams { gain: 2e-12, ..esc });
    cases.push(("esc.gain", p));
    // Gradient scale 2/(a_d|G|) ≈ 1.9·10⁷ > 2²³.
    let mut p = base;
    p.feedback = FeedbackParams::Esc(EscParams {
        dither_amplitude: 1e-6,
        ..esc
    });
    cases.push(("esc.dither_amplitude", p));
    // STC per-sample gain K·Ts = 5·10⁻¹¹.
    let mut p = base;
    p.feedback = FeedbackParams::Stc(StcParams {
        gain: 1e-8,
        ..StcParams::paper(Dip::Negative)
    });
    cases.push(("stc.gain", p));
    // Position beyond ±2²³ Å.
    let mut p = base;
    p.feedforward.x_start = -9e6;
    p.feedforward.x_end = 0.0;
    cases.push(("feedforward.x_start", p));
    // Slew step slew·Ts = 10⁻¹¹ V.
    let mut p = base;
    p.ts = 1e-5;
    p.feedback = FeedbackParams::Stc(StcParams::paper(Dip::Negative));
    p.limits.slew_rate = 1e-6;
    cases.push(("limits.slew_rate", p));
    // A low-pass corner with ω·Ts = 10⁻¹⁰.
    let mut p = base;
    p.ts = 1e-5;
    p.feedback = FeedbackParams::Esc(EscParams {
        lowpass_omega: 1e-5,
        ..esc
    });
    cases.push(("esc.lowpass_omega", p));
    for (field, p) in cases {
        // The f32 loop takes every one of these (they are in range) ...
        assert!(
            TwoDof::<f32>::new(&p, &spectrum, dips, N).is_ok(),
            "{field}: f32 must accept"
        );
        // ... the fixed-point loop cannot hold them and says which field.
        let e = TwoDof::<Fx>::new(&p, &spectrum, dips, N).unwrap_err();
        assert_eq!(
            (e.field, e.problem),
            (field, Problem::NotRepresentable),
            "{e}"
        );
    }
    // The paper's parameters fit.
    for dip in [Dip::Negative, Dip::Positive] {
        for feedback in [
            FeedbackParams::Esc(EscParams::paper(dip)),
            FeedbackParams::Stc(StcParams::paper(dip)),
        ] {
            let p = ControllerParams {
                dip,
                feedback,
                ..base
            };
            assert!(TwoDof::<Fx>::new(&p, &spectrum, dips, N).is_ok());
        }
    }
}

#[test]
fn raw_f32_faults_latch_in_fixed_point() {
    let (ctrl, _) = stc_controller::<Fx>(TS, 0.04);
    for (df, x, fault) in [
        (f32::NAN, 1.0, Faults::DELTA_F_NOT_FINITE),
        (f32::INFINITY, 1.0, Faults::DELTA_F_NOT_FINITE),
        (80.0, 1.0, Faults::DELTA_F_OUT_OF_RANGE),
        (1e30, f32::NAN, Faults::DELTA_F_OUT_OF_RANGE),
        (-1.0, f32::NAN, Faults::POSITION_NOT_FINITE),
        (-1.0, f32::NEG_INFINITY, Faults::POSITION_NOT_FINITE),
    ] {
        let mut st = TwoDofState::<Fx, N>::new(Fx::from_f32(-1.3));
        for _ in 0..10 {
            ctrl.step_f32(&mut st, -1.0, 1.0);
        }
        let held = st.vb();
        let o = ctrl.step_f32(&mut st, df, x);
        assert!(o.status.has(Status::HOLDING));
        assert_eq!(o.vb_mod, held);
        assert_eq!(st.faults().0, fault, "({df}, {x})");
        // The same inputs latch the same fault in the f32 loop.
        let (ctrl32, _) = stc_controller::<f32>(TS, 0.04);
        let mut st32 = TwoDofState::<f32, N>::new(-1.3);
        ctrl32.step(&mut st32, df, x);
        assert_eq!(st32.faults(), st.faults());
    }
    // A saturated fixed-point sample (a clipped ADC word) is a fault too.
    let mut st = TwoDofState::<Fx, N>::new(Fx::from_f32(-1.3));
    ctrl.step(&mut st, Fx::MAX, Fx::ZERO);
    assert!(st.faults().has(Faults::DELTA_F_NOT_FINITE));
}

// ---------------------------------------------------------------------
// Closed-loop equivalence on a reduced island sample.
// ---------------------------------------------------------------------

/// A reduced scan of an island sample at the paper's scan speed: lines of
/// `LENGTH` Å, `LINES` of them `SPACING` Å apart (the paper's 600 Å / 200
/// lines), each scanned forward and back at the speed of the T_scan = 2 h
/// scan (200 lines of 600 Å, forward and back, in 2 h: 33.3 Å/s). The
/// lines run from the flat background into a molecular island, so the
/// feedforward builds up line by line as in a full scan.
const PIXELS: usize = 48;
const LINES: usize = 24;
const LENGTH: f32 = 240.0;
const SPACING: f32 = 3.0;
const SPEED: f32 = 600.0 * 200.0 * 2.0 / 7200.0;

/// Φ* of the sample (V): the flank of an island, a Gaussian hill of
/// 60 mV (σ = 60 Å) centred 150 Å beyond the first line, on a sloped
/// background: the lines climb from the background up its flank.
fn phi(x: f64, y: f64) -> f64 {
    let r2 = (x - 120.0).powi(2) + (y - 150.0).powi(2);
    0.06 * (-r2 / (2.0 * 60.0f64.powi(2))).exp() + 0.02 * (x / 240.0) - 0.01 * (y / 240.0)
}

fn dips_at(x: f32, y: f32) -> DipPositions {
    let (v_neg, v_pos) = PotentialReference::paper().dips_for(phi(x as f64, y as f64), 5.6);
    DipPositions {
        v_neg: v_neg as f32,
        v_pos: v_pos as f32,
    }
}

/// What one scan produces.
struct Scan {
    /// Vb (V) at every sample.
    trace: Vec<f64>,
    /// Forward-pass image: mean Vb per pixel, corrected by the STC offset.
    image: Vec<f64>,
    /// The spectrum minimum next to the tracked dip at each pixel centre
    /// (what an ideal tracker images).
    minimum: Vec<f64>,
    /// Φ* averaged over the same samples.
    phi: Vec<f64>,
}

/// One scan of the reduced sample tracking `dip` with the loop in `T`.
fn scan<T: Real>(dip: Dip, feedback: FeedbackParams) -> Scan {
    let spectrum = Spectrum::paper();
    let start = dips_at(0.0, 0.0);
    let p = ControllerParams {
        ts: TS,
        dip,
        feedback,
        feedforward: FeedforwardParams::per_pixel(LENGTH, PIXELS as u16, 3),
        limits: LimitParams::default(),
    };
    let ctrl = TwoDof::<T>::new(&p, &spectrum, start, N).unwrap();
    // Procedure step 2: start at the operating point of the first pixel;
    // the STC image is corrected by its systematic offset e_STC.
    let (vb0, offset) = match ctrl.feedback() {
        Feedback::Esc(_) => (spectrum.dip_minimum(dip, start).unwrap() as f32, 0.0),
        Feedback::Stc(s) => (s.operating_point(), s.offset() as f64),
        Feedback::Tracker(t) => {
            let offset = t.operating_offset();
            (start.get(dip) + offset, offset as f64)
        }
    };
    let mut st = TwoDofState::<T, N>::new(T::from_f32(vb0));
    let mut plant = Plant::new(&PlantParams::paper(), TS, 2024, vb0, start).unwrap();
    let per_pass = (LENGTH / SPEED / TS).round() as usize;
    let pixels = PIXELS * LINES;
    let mut out = Scan {
        trace: Vec::with_capacity(LINES * 2 * per_pass),
        image: vec![0.0; pixels],
        minimum: (0..pixels)
            .map(|i| {
                let x = ((i % PIXELS) as f32 + 0.5) * LENGTH / PIXELS as f32;
                let y = (i / PIXELS) as f32 * SPACING;
                spectrum.dip_minimum(dip, dips_at(x, y)).unwrap()
            })
            .collect(),
        phi: vec![0.0; pixels],
    };
    let mut counts = vec![0u32; pixels];
    let mut df = plant.measure();
    for line in 0..LINES {
        let y = line as f32 * SPACING;
        for direction in [Direction::Forward, Direction::Backward] {
            ctrl.begin_pass(&mut st, direction);
            for n in 0..per_pass {
                let s = (n as f32 + 0.5) / per_pass as f32 * LENGTH;
                let x = match direction {
                    Direction::Forward => s,
                    Direction::Backward => LENGTH - s,
                };
                let o = ctrl.step_f32(&mut st, df, x);
                assert!(st.faults().is_clear());
                let vb = o.vb.to_f32() as f64;
                out.trace.push(vb);
                let dips = dips_at(x, y);
                if direction == Direction::Forward {
                    let px =
                        line * PIXELS + ((x / LENGTH * PIXELS as f32) as usize).min(PIXELS - 1);
                    out.image[px] += vb - offset;
                    out.phi[px] += phi(x as f64, y as f64);
                    counts[px] += 1;
                }
                df = plant.step(o.vb_mod.to_f32(), dips);
            }
        }
        // Feedforward from the second line on (procedure step 5).
        ctrl.set_feedforward(&mut st, true);
    }
    for (i, &c) in counts.iter().enumerate() {
        out.image[i] /= c as f64;
        out.phi[i] /= c as f64;
    }
    out
}

fn rms(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    (a.iter().zip(b).map(|(x, y)| (x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt()
}

/// PSNR (dB) of `image` against `truth` with a 1 V peak, as the paper's
/// Tab. IV (an MSE of 0.427 mV² is 63.7 dB).
fn psnr(image: &[f64], truth: &[f64]) -> f64 {
    -20.0 * rms(image, truth).log10()
}

/// Scans both dips with `feedback(dip)` in f32 and in fixed point and
/// compares the bias traces and the Φ* images.
fn equivalence(name: &str, feedback: impl Fn(Dip) -> FeedbackParams) {
    let reference = PotentialReference::paper();
    let mut runs = Vec::new();
    for (label, fixed) in [("f32", false), ("fixed", true)] {
        let by_dip: Vec<Scan> = [Dip::Negative, Dip::Positive]
            .into_iter()
            .map(|dip| {
                if fixed {
                    scan::<Fx>(dip, feedback(dip))
                } else {
                    scan::<f32>(dip, feedback(dip))
                }
            })
            .collect();
        let phi_star: Vec<f64> = by_dip[0]
            .image
            .iter()
            .zip(&by_dip[1].image)
            .map(|(&vn, &vp)| reference.phi_star(vn, vp))
            .collect();
        let truth = &by_dip[0].phi;
        eprintln!(
            "{name} {label}: V⁻ RMS error {:.3} mV, V⁺ {:.3} mV; Φ* RMS error {:.3} mV, PSNR {:.2} dB",
            rms(&by_dip[0].image, &by_dip[0].minimum) * 1e3,
            rms(&by_dip[1].image, &by_dip[1].minimum) * 1e3,
            rms(&phi_star, truth) * 1e3,
            psnr(&phi_star, truth)
        );
        runs.push((by_dip, phi_star));
    }
    let truth = &runs[0].0[0].phi;
    let (f32_run, fx_run) = (&runs[0], &runs[1]);
    for (d, dip) in ["V⁻", "V⁺"].iter().enumerate() {
        let diff = rms(&f32_run.0[d].trace, &fx_run.0[d].trace);
        eprintln!("{name} {dip}: Vb trace RMS difference {:.3} µV", diff * 1e6);
        assert!(diff < 0.1e-3, "{name} {dip}: trace differs by {diff} V RMS");
    }
    let diff = rms(&f32_run.1, &fx_run.1);
    let dpsnr = psnr(&fx_run.1, truth) - psnr(&f32_run.1, truth);
    eprintln!(
        "{name}: Φ* image RMS difference {:.3} µV, ΔPSNR {dpsnr:.5} dB",
        diff * 1e6
    );
    assert!(diff < 0.1e-3, "{name}: Φ* images differ by {diff} V RMS");
    assert!(dpsnr.abs() < 0.5, "{name}: PSNR differs by {dpsnr} dB");
    // Both loops stay on their dips (a loop that lost a dip would make the
    // comparison meaningless): each image within a quarter dip width RMS
    // of the spectrum minima.
    let spectrum = Spectrum::paper();
    for (label, run) in [("f32", f32_run), ("fixed", fx_run)] {
        for (d, dip) in [Dip::Negative, Dip::Positive].into_iter().enumerate() {
            let err = rms(&run.0[d].image, &run.0[d].minimum);
            let w = spectrum.params().width(dip) as f64;
            assert!(
                err < 0.25 * w,
                "{name} {label} {dip:?}: tracking error {err} V RMS"
            );
        }
    }
}

#[test]
fn esc_ff_fixed_point_matches_f32_on_a_reduced_island_scan() {
    equivalence("ESC+FF", |dip| FeedbackParams::Esc(EscParams::paper(dip)));
}

#[test]
fn stc_ff_fixed_point_matches_f32_on_a_reduced_island_scan() {
    equivalence("STC+FF", |dip| FeedbackParams::Stc(StcParams::paper(dip)));
}
