#![allow(missing_docs)] // criterion_group! generates undocumented items
//! Per-sample cost of the control path on the host, `f32` and fixed point
//! (`Fx`): one ESC step, one STC step, one feedforward lookup and record,
//! one pass turn of the feedforward (the previous pass's smoothing, and the
//! multi-line predictor's update and smoothing), one full 2DOF step (also
//! with the predictor as the feedforward), and one fixed-point
//! multiplication.
//!
//! `cargo bench -p sqdm-core --bench step`

use criterion::{black_box, criterion_group, criterion_main, BatchSize, Criterion};
use sqdm_core::feedforward::Direction;
use sqdm_core::num::Real;
use sqdm_core::*;

const N: usize = 256;

/// The benchmarks of one numeric type; names get the suffix `suffix`.
fn bench_numeric<T: Real>(c: &mut Criterion, suffix: &str) {
    let dips = SpectrumParams::paper_positions();
    let spectrum = Spectrum::paper();
    let ts = 5e-3;
    let name = |base: &str| format!("{base}{suffix}");

    let esc = Esc::<T>::new(&EscParams::paper(Dip::Negative), ts).unwrap();
    let mut esc_state = EscState::new();
    let base = T::from_f32(-1.5);
    let mut df = base;
    c.bench_function(&name("esc_step"), |b| {
        b.iter(|| {
            let s = esc.step(&mut esc_state, black_box(df));
            df = base + s.dither;
            s.dvb
        })
    });

    let stc = Stc::<T>::new(
        &StcParams::paper(Dip::Negative),
        &spectrum,
        Dip::Negative,
        dips,
        ts,
    )
    .unwrap();
    c.bench_function(&name("stc_step"), |b| {
        b.iter(|| stc.step(black_box(df)).dvb)
    });

    let ffp = FeedforwardParams::per_pixel(600.0, 200, 5);
    let ff = Feedforward::<T>::new(&ffp, N).unwrap();
    let mut ff_state = FeedforwardState::<T, N>::new();
    ff.begin_pass(&mut ff_state, Direction::Forward);
    for i in 0..6000 {
        let (x, vb) = (i as f32 * 0.1, -1.3 + 1e-5 * i as f32);
        ff.record(&mut ff_state, T::from_f32(x), T::from_f32(vb));
    }
    ff.begin_pass(&mut ff_state, Direction::Backward);
    let (zero, end, dx) = (T::ZERO, T::from_f32(600.0), T::from_f32(0.37));
    let mut x = zero;
    c.bench_function(&name("feedforward_predict"), |b| {
        b.iter(|| {
            x = if x > end { zero } else { x + dx };
            ff.predict(&ff_state, black_box(x))
        })
    });
    let vb = T::from_f32(-1.3);
    c.bench_function(&name("feedforward_record"), |b| {
        b.iter(|| {
            x = if x > end { zero } else { x + dx };
            ff.record(&mut ff_state, black_box(x), vb)
        })
    });

    // The pass turn: a recorded 200-bin pass (30 samples per bin) ended by
    // `begin_pass`, after 40 passes (the predictor's noise levels settled).
    for (turn_name, source) in [
        (
            "feedforward_turn_previous_pass",
            FeedforwardSource::PreviousPass,
        ),
        ("feedforward_turn_predicted", FeedforwardSource::Predicted),
    ] {
        let f = Feedforward::<T>::new(&FeedforwardParams { source, ..ffp }, N).unwrap();
        let mut s = FeedforwardState::<T, N>::new();
        let mut g = noise::Gaussian::new(2);
        let mut dir = Direction::Forward;
        for pass in 0..41 {
            f.begin_pass(&mut s, dir);
            for i in 0..6000 {
                let x = if dir == Direction::Forward {
                    i
                } else {
                    5999 - i
                } as f32
                    * 0.1;
                let vb = -1.3 + 0.02 * (x / 60.0 + pass as f32 / 20.0).sin() + 1e-3 * g.sample();
                f.record(&mut s, T::from_f32(x), T::from_f32(vb));
            }
            dir = dir.reversed();
        }
        c.bench_function(&name(turn_name), |b| {
            b.iter_batched(
                || s.clone(),
                |mut s| {
                    f.begin_pass(&mut s, black_box(dir));
                    s
                },
                BatchSize::SmallInput,
            )
        });
        // The same turn spread over samples, 16 bins per sample (the
        // ARMv6-M self-check image's setting): the turn's own sample, and
        // the whole turn, `begin_pass` and every later sample's share
        // (200 bins: 13 shares, 26 with the predictor).
        let spread = Feedforward::<T>::new(
            &FeedforwardParams {
                source,
                turn_bins_per_sample: 16,
                ..ffp
            },
            N,
        )
        .unwrap();
        c.bench_function(&name(&format!("{turn_name}_spread16_begin")), |b| {
            b.iter_batched(
                || s.clone(),
                |mut s| {
                    spread.begin_pass(&mut s, black_box(dir));
                    s
                },
                BatchSize::SmallInput,
            )
        });
        c.bench_function(&name(&format!("{turn_name}_spread16_all")), |b| {
            b.iter_batched(
                || s.clone(),
                |mut s| {
                    spread.begin_pass(&mut s, black_box(dir));
                    while s.turn_pending() {
                        spread.continue_turn(&mut s);
                    }
                    s
                },
                BatchSize::SmallInput,
            )
        });
    }

    for (base_name, feedback, source) in [
        (
            "twodof_step_esc",
            FeedbackParams::Esc(EscParams::paper(Dip::Negative)),
            FeedforwardSource::PreviousPass,
        ),
        (
            "twodof_step_stc",
            FeedbackParams::Stc(StcParams::paper(Dip::Negative)),
            FeedforwardSource::PreviousPass,
        ),
        (
            "twodof_step_tracker",
            FeedbackParams::Tracker(TrackerParams::for_dip(Dip::Negative, 20.0)),
            FeedforwardSource::PreviousPass,
        ),
        (
            "twodof_step_tracker_adaptive",
            FeedbackParams::Tracker(TrackerParams::adaptive(Dip::Negative, ts)),
            FeedforwardSource::PreviousPass,
        ),
        (
            "twodof_step_tracker_adaptive_predicted",
            FeedbackParams::Tracker(TrackerParams::adaptive(Dip::Negative, ts)),
            FeedforwardSource::Predicted,
        ),
    ] {
        let p = ControllerParams {
            ts,
            dip: Dip::Negative,
            feedback,
            feedforward: FeedforwardParams { source, ..ffp },
            limits: LimitParams::default(),
        };
        let ctrl = TwoDof::<T>::new(&p, &spectrum, dips, N).unwrap();
        let mut st = TwoDofState::<T, N>::new(T::from_f32(-1.3));
        ctrl.begin_pass(&mut st, Direction::Forward);
        for i in 0..2000 {
            ctrl.step(&mut st, base, T::from_f32(i as f32 * 0.3));
        }
        ctrl.begin_pass(&mut st, Direction::Backward);
        ctrl.set_feedforward(&mut st, true);
        c.bench_function(&name(base_name), |b| {
            b.iter(|| {
                x = if x > end { zero } else { x + dx };
                ctrl.step(&mut st, black_box(base), black_box(x)).vb_mod
            })
        });
    }
}

fn bench(c: &mut Criterion) {
    bench_numeric::<f32>(c, "");
    bench_numeric::<Fx>(c, "_fx");

    let (a, b) = (Fx::from_f32(1.2345), Fx::from_f32(-0.987));
    c.bench_function("fx_mul", |bench| bench.iter(|| black_box(a) * black_box(b)));

    let dips = SpectrumParams::paper_positions();
    let mut plant = Plant::new(&PlantParams::paper(), 5e-3, 1, -1.3, dips).unwrap();
    c.bench_function("plant_step", |b| {
        b.iter(|| plant.step(black_box(-1.3), dips))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
