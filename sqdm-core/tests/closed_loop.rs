//! Closed-loop tests of the 2DOF controller on the plant model, against
//! independent expectations: the spectrum minimum found by Newton's method,
//! the linearised loop rate, the STC operating point.

use sqdm_core::feedforward::Direction;
use sqdm_core::spectrum::Spectrum;
use sqdm_core::*;

const N: usize = 256;

fn plant_params(noise: f32) -> PlantParams {
    PlantParams {
        noise_sigma: noise,
        ..PlantParams::paper()
    }
}

fn params(dip: Dip, feedback: FeedbackParams, ts: f32) -> ControllerParams {
    ControllerParams {
        ts,
        dip,
        feedback,
        feedforward: FeedforwardParams::per_pixel(600.0, 200, 5),
        limits: LimitParams::default(),
    }
}

/// Runs the loop at a fixed position for `seconds`, returning Vb (image
/// bias) at every sample.
fn run_fixed(p: &ControllerParams, vb0: f32, seconds: f32, noise: f32) -> Vec<f32> {
    let dips = SpectrumParams::paper_positions();
    let spectrum = Spectrum::paper();
    let ctrl = TwoDof::<f32>::new(p, &spectrum, dips, N).unwrap();
    let mut st = TwoDofState::<f32, N>::new(vb0);
    let mut plant = Plant::new(&plant_params(noise), p.ts, 11, vb0, dips).unwrap();
    let steps = (seconds / p.ts) as usize;
    let mut out = Vec::with_capacity(steps);
    let mut vb_mod = vb0;
    for _ in 0..steps {
        let df = plant.step(vb_mod, dips);
        let o = ctrl.step(&mut st, df, 300.0);
        vb_mod = o.vb_mod;
        out.push(o.vb);
    }
    out
}

/// Decay rate of |e| between two error levels, by least squares on ln|e|.
fn decay_rate(errors: &[f64], ts: f64, hi: f64, lo: f64) -> f64 {
    let pts: Vec<(f64, f64)> = errors
        .iter()
        .enumerate()
        .skip_while(|(_, e)| e.abs() > hi)
        .take_while(|(_, e)| e.abs() > lo)
        .map(|(i, e)| (i as f64 * ts, e.abs().ln()))
        .collect();
    assert!(
        pts.len() > 20,
        "too few points in [{lo}, {hi}]: {}",
        pts.len()
    );
    let n = pts.len() as f64;
    let (sx, sy) = pts.iter().fold((0.0, 0.0), |a, p| (a.0 + p.0, a.1 + p.1));
    let (mx, my) = (sx / n, sy / n);
    let (num, den) = pts.iter().fold((0.0, 0.0), |a, p| {
        (a.0 + (p.0 - mx) * (p.1 - my), a.1 + (p.0 - mx).powi(2))
    });
    -num / den
}

#[test]
fn esc_converges_to_the_spectrum_minimum_at_the_linearised_rate() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let vmin = spectrum.dip_minimum(Dip::Negative, dips).unwrap();
    // The background pulls the minimum ≈ −0.9 mV off the dip parameter.
    assert!((vmin + 1.3 + 0.87e-3).abs() < 0.05e-3, "vmin {vmin}");
    let (_, _, curvature) = spectrum.with_derivatives(vmin, dips);
    let w = 0.022;
    for &ts in &[5e-3f32, 50e-6, 10e-3] {
        for side in [1.0f64, -1.0] {
            let esc = EscParams::paper(Dip::Negative);
            let p = params(Dip::Negative, FeedbackParams::Esc(esc), ts);
            let vb0 = (vmin + side * 0.5 * w) as f32;
            let vb = run_fixed(&p, vb0, 80.0, 0.0);
            let err: Vec<f64> = vb.iter().map(|&v| v as f64 - vmin).collect();
            // Converged and stays: the last 20 s within 0.05 mV.
            let tail = (20.0 / ts) as usize;
            let worst = err[err.len() - tail..]
                .iter()
                .fold(0.0f64, |a, e| a.max(e.abs()));
            assert!(worst < 0.05e-3, "ts {ts} side {side}: tail error {worst}");
            // Rate of the linearised loop k·Δf″ within 20 %.
            let expected = esc.gain as f64 * curvature;
            let rate = decay_rate(&err, ts as f64, 2e-3, 0.1e-3);
            assert!(
                (rate / expected - 1.0).abs() < 0.2,
                "ts {ts} side {side}: rate {rate} vs k·h'' = {expected}"
            );
        }
    }
}

#[test]
fn esc_on_the_positive_dip_finds_its_minimum() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let vmin = spectrum.dip_minimum(Dip::Positive, dips).unwrap();
    let p = params(
        Dip::Positive,
        FeedbackParams::Esc(EscParams::paper(Dip::Positive)),
        5e-3,
    );
    // The positive dip is wide and shallow in curvature: k·Δf″ ≈ 0.05 s⁻¹,
    // a 20 s time constant (the paper's ESC is slow there).
    let vb = run_fixed(&p, (vmin - 0.3 * 0.087) as f32, 400.0, 0.0);
    let last = *vb.last().unwrap() as f64;
    assert!((last - vmin).abs() < 0.05e-3, "{last} vs {vmin}");
    let (_, _, curvature) = spectrum.with_derivatives(vmin, dips);
    let err: Vec<f64> = vb.iter().map(|&v| v as f64 - vmin).collect();
    let rate = decay_rate(&err, 5e-3, 2e-3, 0.1e-3);
    let expected = 6e-5 * curvature;
    assert!(
        (rate / expected - 1.0).abs() < 0.2,
        "rate {rate} vs {expected}"
    );
}

#[test]
fn stc_converges_to_its_reference_point() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    for dip in [Dip::Negative, Dip::Positive] {
        let sp = StcParams::paper(dip);
        let stc = Stc::<f32>::new(&sp, &spectrum, dip, dips, 5e-3).unwrap();
        let v_ref = stc.operating_point() as f64;
        let w = spectrum.params().width(dip) as f64;
        let p = params(dip, FeedbackParams::Stc(sp), 5e-3);
        // Start a quarter width further from the minimum than the reference.
        let vb0 = v_ref + dip.inner_sign() * 0.25 * w;
        let vb = run_fixed(&p, vb0 as f32, 40.0, 0.0);
        let err: Vec<f64> = vb.iter().map(|&v| v as f64 - v_ref).collect();
        let last = *err.last().unwrap();
        assert!(last.abs() < 0.01e-3, "{dip:?}: {last}");
        let rate = decay_rate(&err, 5e-3, 0.2 * w, 1e-3 * w);
        let expected = stc.loop_rate() as f64;
        // The PLL pole (10 s⁻¹) is in the loop: for the slower positive-dip
        // loop the rate matches K·Δf′; the negative one is slowed by it.
        let pll = 10.0;
        let second_order = pll / 2.0 * (1.0 - (1.0 - 4.0 * expected / pll).max(0.0).sqrt());
        assert!(
            (rate / second_order - 1.0).abs() < 0.2,
            "{dip:?}: rate {rate} vs {second_order} (K·Δf′ = {expected})"
        );
    }
}

#[test]
fn enabling_feedforward_is_bumpless() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let sp = StcParams::paper(Dip::Negative);
    let mut p = params(Dip::Negative, FeedbackParams::Stc(sp), 5e-3);
    // Engage as soon as one pass exists (the default waits for a line).
    p.feedforward.engage_after_passes = 0;
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, dips, N).unwrap();
    let mut st = TwoDofState::<f32, N>::new(-1.28);
    // Record a pass at a bias far from the current one, then enable.
    ctrl.begin_pass(&mut st, Direction::Forward);
    for i in 0..600 {
        ctrl.step(&mut st, -1.6, i as f32);
    }
    ctrl.begin_pass(&mut st, Direction::Backward);
    let prior = ctrl.step(&mut st, -1.6, 300.0).vb;
    let before = ctrl.step(&mut st, -1.6, 300.0).vb;
    // A constant error: every STC increment is the same.
    let one_step = (before - prior).abs() * 1.001 + 1e-7;
    ctrl.set_feedforward(&mut st, true);
    let after = ctrl.step(&mut st, -1.6, 300.0);
    assert!(after.status.has(Status::FEEDFORWARD));
    assert!(after.feedforward.abs() > 0.1, "ff {}", after.feedforward);
    // One STC increment, no jump by the feedforward value.
    assert!(
        (after.vb - before).abs() < one_step,
        "{before} -> {}",
        after.vb
    );
    // And off again.
    ctrl.set_feedforward(&mut st, false);
    let off = ctrl.step(&mut st, -1.6, 300.0);
    assert!((off.vb - after.vb).abs() < one_step);
}

#[test]
fn a_switched_on_feedforward_engages_after_the_configured_passes() {
    // Switched on from the start, the default waits for one line (two
    // passes) before it contributes, then takes over bumplessly.
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let p = params(
        Dip::Negative,
        FeedbackParams::Stc(StcParams::paper(Dip::Negative)),
        5e-3,
    );
    assert_eq!(p.feedforward.engage_after_passes, 2);
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, dips, N).unwrap();
    let mut st = TwoDofState::<f32, N>::new(-1.28);
    ctrl.set_feedforward(&mut st, true);
    let mut contributed = [false; 3];
    for (pass, used) in contributed.iter_mut().enumerate() {
        let d = if pass % 2 == 0 {
            Direction::Forward
        } else {
            Direction::Backward
        };
        ctrl.begin_pass(&mut st, d);
        for i in 0..600 {
            let x = if pass % 2 == 0 { i } else { 599 - i } as f32;
            let out = ctrl.step(&mut st, -1.6, x);
            *used |= out.status.has(Status::FEEDFORWARD);
        }
    }
    assert_eq!(contributed, [false, false, true]);
}

#[test]
fn non_finite_input_holds_and_latches_until_cleared() {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let p = params(
        Dip::Negative,
        FeedbackParams::Esc(EscParams::paper(Dip::Negative)),
        5e-3,
    );
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, dips, N).unwrap();
    let mut st = TwoDofState::<f32, N>::new(-1.3);
    for _ in 0..100 {
        ctrl.step(&mut st, -1.0, 1.0);
    }
    let held = st.vb();
    let o = ctrl.step(&mut st, f32::NAN, 1.0);
    assert_eq!(o.vb_mod, held);
    assert!(st.faults().has(Faults::DELTA_F_NOT_FINITE));
    // Good samples do not release the hold.
    for _ in 0..10 {
        let o = ctrl.step(&mut st, -1.0, 1.0);
        assert!(o.status.has(Status::HOLDING));
        assert_eq!(o.vb_mod, held);
    }
    ctrl.clear_faults(&mut st);
    let o = ctrl.step(&mut st, -1.0, 1.0);
    assert!(!o.status.has(Status::HOLDING));
    assert!((o.vb - held).abs() < 1e-4);
}

/// Runs the tracker on the noisy plant; the dip at `start` jumps by `jump`
/// at sample 400. Returns the mean bias over the last 500 of 4000 samples
/// minus the new operating point, and the samples flagged `RECOVERING`.
fn jump_and_recover(dip: Dip, jump: f32, recover: bool, seed: u64) -> (f32, usize) {
    let spectrum = Spectrum::paper();
    let start = SpectrumParams::paper_positions();
    let mut jumped = start;
    match dip {
        Dip::Negative => jumped.v_neg += jump,
        Dip::Positive => jumped.v_pos += jump,
    }
    let mut tp = TrackerParams::for_dip(dip, 20.0);
    if !recover {
        tp.recover_after_s = 0.0;
    }
    let p = params(dip, FeedbackParams::Tracker(tp), 5e-3);
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, start, N).unwrap();
    let offset = match ctrl.feedback() {
        Feedback::Tracker(t) => t.operating_offset(),
        _ => unreachable!(),
    };
    let vb0 = start.get(dip) + offset;
    let mut st = TwoDofState::<f32, N>::new(vb0);
    let mut plant = Plant::new(&plant_params(0.03), 5e-3, seed, vb0, start).unwrap();
    let mut recovering = 0;
    let mut late = 0.0f64;
    for n in 0..4000 {
        let dips = if n < 400 { start } else { jumped };
        let o = ctrl.step(&mut st, plant.measure(), 300.0);
        plant.apply(o.vb_mod, dips);
        recovering += o.status.has(Status::RECOVERING) as usize;
        if n >= 3500 {
            late += o.vb as f64;
        }
    }
    (
        (late / 500.0) as f32 - (jumped.get(dip) + offset),
        recovering,
    )
}

#[test]
fn tracker_recovers_a_dip_that_jumped_off_the_loop() {
    // The dip jumps ≈ 4.5 widths either way, so the bias is left off the
    // dip, on its outer side when the dip jumped inwards, where the loop
    // alone runs away down the slope. With no earlier pass to predict the
    // dip, the tracker detects the loss, holds, searches around its recent
    // on-dip bias (inner side first) and re-acquires its operating point:
    // on every one of 20 noise seeds.
    for (dip, jump) in [
        (Dip::Negative, 0.1),
        (Dip::Negative, -0.1),
        (Dip::Positive, 0.4),
        (Dip::Positive, -0.4),
    ] {
        for seed in 1..=20 {
            let (err, recovering) = jump_and_recover(dip, jump, true, seed);
            assert!(
                err.abs() < 1e-3,
                "{dip:?} jump {jump} seed {seed}: settled {err} V from the operating point"
            );
            if jump * dip.inner_sign() as f32 > 0.0 {
                assert!(recovering > 0, "{dip:?} jump {jump} seed {seed}");
            }
        }
    }
    // Without recovery, the inward jump loses the dip.
    for seed in 1..=5 {
        let (err, recovering) = jump_and_recover(Dip::Negative, 0.1, false, seed);
        assert!(
            err.abs() > 0.05,
            "without recovery the loop should be lost: error {err}"
        );
        assert_eq!(recovering, 0);
    }
}

/// A jump further than the search reaches (±6 widths): after one whole
/// search the tracker flags the dip lost (`Status::DIP_LOST`, for a host
/// to relock) and searches on, the loop never holding; with
/// `hold_when_lost` it holds and latches `Faults::DIP_LOST` instead. A
/// jump inside the range is found, never flagged.
#[test]
fn tracker_flags_the_dip_lost_after_one_whole_search_and_searches_on() {
    let spectrum = Spectrum::paper();
    let start = SpectrumParams::paper_positions();
    let w = SpectrumParams::paper().w_neg;
    for (widths, lost, hold) in [
        (10.0f32, true, false),
        (-10.0, true, false),
        (3.0, false, false),
        (10.0, true, true),
        (3.0, false, true),
    ] {
        let mut jumped = start;
        jumped.v_neg += widths * w;
        let tp = TrackerParams {
            hold_when_lost: hold,
            ..TrackerParams::for_dip(Dip::Negative, 20.0)
        };
        let p = params(Dip::Negative, FeedbackParams::Tracker(tp), 5e-3);
        let ctrl = TwoDof::<f32>::new(&p, &spectrum, start, N).unwrap();
        let offset = match ctrl.feedback() {
            Feedback::Tracker(t) => t.operating_offset(),
            _ => unreachable!(),
        };
        let vb0 = start.v_neg + offset;
        let mut st = TwoDofState::<f32, N>::new(vb0);
        let mut plant = Plant::new(&plant_params(0.03), 5e-3, 3, vb0, start).unwrap();
        // Two whole searches: 13 steps of recover_after_s plus the moves.
        let searched = 2.0
            * (f32::from(sqdm_core::tracker::SEARCH_ATTEMPTS) + 2.0)
            * (tp.recover_after_s + 0.1);
        let n_total = 400 + (searched / 5e-3) as usize;
        let mut first_lost = None;
        let mut held = 0;
        let mut last = vb0;
        for n in 0..n_total {
            let dips = if n < 400 { start } else { jumped };
            let o = ctrl.step(&mut st, plant.measure(), 300.0);
            plant.apply(o.vb_mod, dips);
            if o.status.has(Status::DIP_LOST) && first_lost.is_none() {
                first_lost = Some(n);
            }
            held += o.status.has(Status::HOLDING) as usize;
            last = o.vb;
        }
        if hold && lost {
            // Set to stop: it holds from the end of the search on, the
            // fault latched until a host resumes it.
            assert!(held > 0, "{widths} widths: never held");
            assert!(st.faults().has(Faults::DIP_LOST), "{:?}", st.faults());
            continue;
        }
        assert_eq!(held, 0, "{widths} widths: the loop held");
        assert!(st.faults().is_clear());
        if lost {
            let n = first_lost.expect("the whole search should flag the dip lost");
            // Not before the search had time to try every step.
            let t = (n - 400) as f32 * 5e-3;
            let least = f32::from(sqdm_core::tracker::SEARCH_ATTEMPTS) * tp.recover_after_s;
            assert!(
                t >= least,
                "flagged after {t} s, the search takes ≥ {least} s"
            );
        } else {
            assert!(
                first_lost.is_none(),
                "{widths} widths: flagged at {first_lost:?}"
            );
            assert!((last - (jumped.v_neg + offset)).abs() < 2e-3, "at {last}");
        }
    }
}

#[test]
fn tracker_runs_the_same_in_fixed_point() {
    // One implementation, two number types: the tracker's loop on the noisy
    // plant with the dip moving gives the same bias in Fx as in f32.
    let spectrum = Spectrum::paper();
    let start = SpectrumParams::paper_positions();
    let p = params(
        Dip::Negative,
        FeedbackParams::Tracker(TrackerParams::for_dip(Dip::Negative, 20.0)),
        5e-3,
    );
    fn run<T: Real>(p: &ControllerParams, spectrum: &Spectrum, start: DipPositions) -> Vec<f32> {
        let ctrl = TwoDof::<T>::new(p, spectrum, start, N).unwrap();
        let offset = match ctrl.feedback() {
            Feedback::Tracker(t) => t.operating_offset(),
            _ => unreachable!(),
        };
        let vb0 = start.v_neg + offset;
        let mut st = TwoDofState::<T, N>::new(T::from_f32(vb0));
        let mut plant = Plant::new(&plant_params(0.03), 5e-3, 9, vb0, start).unwrap();
        (0..6000)
            .map(|n| {
                // A 60 mV ramp of the dip over 10 s.
                let dips = DipPositions {
                    v_neg: start.v_neg - 0.06 * (n as f32 / 2000.0).min(1.0),
                    v_pos: start.v_pos,
                };
                let o = ctrl.step_f32(&mut st, plant.measure(), 300.0);
                plant.apply(o.vb_mod.to_f32(), dips);
                o.vb.to_f32()
            })
            .collect()
    }
    let a = run::<f32>(&p, &spectrum, start);
    let b = run::<Fx>(&p, &spectrum, start);
    let rms = (a
        .iter()
        .zip(&b)
        .map(|(x, y)| ((x - y) as f64).powi(2))
        .sum::<f64>()
        / a.len() as f64)
        .sqrt();
    assert!(rms < 1e-6, "RMS difference {rms} V");
    // And it tracked the ramp: the end is at the moved dip's operating point.
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, start, N).unwrap();
    let offset = match ctrl.feedback() {
        Feedback::Tracker(t) => t.operating_offset(),
        _ => unreachable!(),
    };
    // The mean over the last 5 s (one sample carries the bias noise,
    // ≈ 0.3 mV RMS).
    let last = &a[a.len() - 1000..];
    let end = last.iter().sum::<f32>() / last.len() as f32;
    assert!(
        (end - (start.v_neg - 0.06 + offset)).abs() < 0.1e-3,
        "{end} against {}",
        start.v_neg - 0.06 + offset
    );
}

/// The tracker on the plant with per-sample noise σ, from `offset_mv` mV
/// off its operating point, for `seconds` at period `ts`. Returns Vb − the
/// operating point (V) at every sample and the samples the slew limit
/// acted on.
fn tracker_run(ts: f32, seconds: f32, noise: f32, offset_mv: f32) -> (Vec<f64>, usize, usize) {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let p = params(
        Dip::Negative,
        FeedbackParams::Tracker(TrackerParams::for_dip(Dip::Negative, 20.0)),
        ts,
    );
    let ctrl = TwoDof::<f32>::new(&p, &spectrum, dips, N).unwrap();
    let offset = match ctrl.feedback() {
        Feedback::Tracker(t) => t.operating_offset(),
        _ => unreachable!(),
    };
    let target = dips.v_neg + offset;
    let vb0 = target + offset_mv * 1e-3;
    let mut st = TwoDofState::<f32, N>::new(vb0);
    let mut plant = Plant::new(&plant_params(noise), ts, 5, vb0, dips).unwrap();
    let mut vb_mod = vb0;
    let mut slewed = 0;
    let mut recovering = 0;
    let errors = (0..(seconds / ts).round() as usize)
        .map(|_| {
            let o = ctrl.step(&mut st, plant.step(vb_mod, dips), 300.0);
            vb_mod = o.vb_mod;
            slewed += o.status.has(Status::SLEW_LIMITED) as usize;
            recovering += o.status.has(Status::RECOVERING) as usize;
            (o.vb - target) as f64
        })
        .collect();
    (errors, slewed, recovering)
}

/// The tracker's continuous-time design, integrated by RK4 in f64: bias
/// error x, the PLL's view of it q (rate ω_PLL) and the error's low-pass z
/// (corner ω_r), with C(s) = Ki·(1 + s/ω_PLL)/s on z:
/// `x' = −λ·(z + z'/ω_PLL)`, `q' = ω_PLL·(x − q)`, `z' = ω_r·(q − z)`,
/// all from x = q = z = e0 (the plant's PLL and the tracker settled at the
/// start bias). Returns x at `t`.
fn continuous_tracker(e0: f64, lambda: f64, omega_pll: f64, omega_r: f64, t: f64) -> f64 {
    // x: the loop's bias error, q: the PLL's output, z1, z2: the error's
    // two low-pass stages at ω_r (the controller sees z2).
    let f = |s: [f64; 4]| {
        let [x, q, z1, z2] = s;
        let dz2 = omega_r * (z1 - z2);
        [
            -lambda * (z2 + dz2 / omega_pll),
            omega_pll * (x - q),
            omega_r * (q - z1),
            dz2,
        ]
    };
    let steps = 100_000;
    let h = t / steps as f64;
    let mut s = [e0; 4];
    let add = |s: [f64; 4], k: [f64; 4], c: f64| core::array::from_fn(|i| s[i] + c * k[i]);
    for _ in 0..steps {
        let k1 = f(s);
        let k2 = f(add(s, k1, h / 2.0));
        let k3 = f(add(s, k2, h / 2.0));
        let k4 = f(add(s, k3, h));
        for i in 0..4 {
            s[i] += h / 6.0 * (k1[i] + 2.0 * k2[i] + 2.0 * k3[i] + k4[i]);
        }
    }
    s[0]
}

#[test]
fn the_tracker_is_one_continuous_time_loop_at_every_sample_period() {
    // Noise-free, 2 mV off: at 50 µs as at 10 ms the sampled loop follows
    // its continuous-time design (λ = 20 s⁻¹, ω_PLL = 10 s⁻¹, two poles at
    // ω_r = 20·λ),
    // compared at the same times; the sample period only changes the
    // discretisation. (The plant's one-sample delay is matched by the one
    // in the tracker's PLL model, so the design has none.) Within 2 % of
    // the start offset (measured: ≤ 0.5 % up to 1 ms, 1.3 % at
    // 5 ms, 2.7 % at 10 ms).
    let lambda = 20.0f64;
    let omega_r = sqdm_core::tracker::rolloff_omega(lambda as f32) as f64;
    for ts in [50e-6f32, 200e-6, 1e-3, 5e-3, 10e-3] {
        let (e, _, _) = tracker_run(ts, 0.3, 0.0, 2.0);
        // At 10 ms ω_r·Ts = 4: the roll-off's corner and the two fast
        // closed-loop poles (14.8·λ, 24·λ) lie at or above Nyquist, where
        // no discretisation follows them: 3 % there.
        let tolerance = if ts > 5e-3 { 0.03 } else { 0.02 };
        for t in [0.01f64, 0.03, 0.05, 0.1, 0.15, 0.2] {
            let i = (t / ts as f64).round() as usize - 1;
            let expected = continuous_tracker(2e-3, lambda, 10.0, omega_r, t);
            assert!(
                (e[i] - expected).abs() < tolerance * 2e-3,
                "Ts = {ts} s, t = {t} s: error {:.4} mV, continuous design {:.4} mV",
                e[i] * 1e3,
                expected * 1e3
            );
        }
    }
}

#[test]
fn noise_never_reaches_the_slew_limit_and_a_faster_loop_is_quieter() {
    // σ = 0.03 Hz per sample at every Ts: a faster loop averages more
    // samples per unit time, so Vb's noise falls about as √Ts (white noise
    // through the same continuous-time loop). The slew limit (5 V/s) is for
    // jumps, never for the noise: it must not act once.
    let mut sd = Vec::new();
    for ts in [50e-6f32, 200e-6, 1e-3, 5e-3] {
        let (e, slewed, _) = tracker_run(ts, 4.0, 0.03, 0.0);
        assert_eq!(
            slewed, 0,
            "Ts = {ts} s: the slew limit acted on {slewed} samples"
        );
        let late = &e[e.len() / 4..];
        let mean = late.iter().sum::<f64>() / late.len() as f64;
        let var = late.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / late.len() as f64;
        sd.push((ts, var.sqrt()));
    }
    let at_5ms = sd[3].1;
    for &(ts, s) in &sd[..3] {
        let sqrt_ratio = (ts as f64 / 5e-3).sqrt();
        assert!(
            s < 2.0 * sqrt_ratio * at_5ms,
            "Ts = {ts} s: Vb noise {:.4} mV against {:.4} mV at 5 ms (√Ts scaling: {:.4})",
            s * 1e3,
            at_5ms * 1e3,
            sqrt_ratio * at_5ms * 1e3
        );
    }
}

#[test]
fn noise_of_a_constant_density_never_reaches_the_slew_limit_nor_looks_like_a_loss() {
    // A PLL's output noise has a constant density (3 mHz/√Hz, the paper's
    // 0.03 Hz per sample at 5 ms): per sample σ grows as 1/√Ts, 0.3 Hz at
    // 50 µs. Through the tracker's two roll-off poles the bias moves at
    // ≈ Kp·A·√(ω_r³/8) ≈ 0.6 V/s RMS whatever Ts, so the 5 V/s slew limit
    // must not act once. (With one pole the per-sample step grows as
    // 1/√Ts against a limit that shrinks as Ts: it acted at 100 µs.)
    for ts in [50e-6f32, 100e-6, 200e-6, 1e-3, 5e-3, 10e-3] {
        let sigma = sqdm_core::plant::noise_sigma_for_asd(3e-3, ts);
        let (_, slewed, recovering) = tracker_run(ts, 2.0, sigma, 0.0);
        assert_eq!(
            slewed, 0,
            "Ts = {ts} s, σ = {sigma} Hz: the slew limit acted on {slewed} samples"
        );
        // Nor does the noise look like a lost dip (a per-sample decision
        // held the loop on one sample in 25 at 50 µs).
        assert_eq!(
            recovering, 0,
            "Ts = {ts} s, σ = {sigma} Hz: {recovering} samples flagged recovering"
        );
    }
}

/// The tracker's on-point bias is free of the loop's lag: with the dip
/// moving at a constant rate, the bias lags by the velocity error v/λ,
/// while `on_point` (the PLL inverted on `e/S`, added to the bias it
/// refers to) sits on the moving operating point.
#[test]
fn the_on_point_bias_carries_no_loop_lag_on_a_moving_dip() {
    use sqdm_core::tracker::{Tracker, TrackerState};
    let ts = 5e-3;
    let lambda = 20.0;
    let rate = 0.1; // V/s: a lag of v/λ = 5 mV
    let spectrum = Spectrum::paper();
    let dips0 = SpectrumParams::paper_positions();
    let params = TrackerParams::for_dip(Dip::Negative, lambda);
    let tracker = Tracker::<f32>::new(&params, &spectrum, Dip::Negative, dips0, ts).unwrap();
    let offset = tracker.operating_offset();
    let dips_at = |n: usize| {
        let shift = rate * ts * n as f32;
        DipPositions {
            v_neg: dips0.v_neg + shift,
            v_pos: dips0.v_pos + shift,
        }
    };
    let mut vb = dips0.v_neg + offset;
    let mut state = TrackerState::new(vb);
    let mut plant = Plant::new(&plant_params(0.0), ts, 3, vb, dips0).unwrap();
    let (mut lag, mut miss, mut n_seen) = (0.0f64, 0.0f64, 0usize);
    for n in 0..600 {
        let s = tracker.step(&mut state, plant.step(vb, dips_at(n)), vb);
        vb += s.dvb;
        if n >= 400 {
            // After 2 s (40 loop time constants): the steady ramp.
            lag += f64::from(dips_at(n).v_neg + offset - vb);
            // It refers to two samples back: the plant's PLL delays by one
            // sample, the inversion by one more.
            let on_point = s.on_point.expect("the loop is on its operating point");
            miss += f64::from(on_point - (dips_at(n - 2).v_neg + offset));
            n_seen += 1;
        }
    }
    let (lag, miss) = (lag / n_seen as f64, miss / n_seen as f64);
    eprintln!(
        "bias lags {:.3} mV, on-point misses by {:.4} mV",
        lag * 1e3,
        miss * 1e3
    );
    let expected_lag = f64::from(rate / lambda);
    assert!(
        (lag - expected_lag).abs() < 0.25 * expected_lag,
        "the bias lags {:.2} mV, expected v/λ = {:.2} mV",
        lag * 1e3,
        expected_lag * 1e3
    );
    assert!(
        miss.abs() < 0.05 * expected_lag,
        "on-point misses the moving operating point by {:.3} mV (the bias by {:.2} mV)",
        miss * 1e3,
        lag * 1e3
    );
}
