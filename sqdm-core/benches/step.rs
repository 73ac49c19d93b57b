#![allow(missing_docs)] // criterion_group! generates undocumented items
//! Per-sample cost of the control path: one ESC step, one STC step, one
//! feedforward lookup and one full 2DOF step (f32, host).
//!
//! `cargo bench -p sqdm-core --bench step`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use sqdm_core::feedforward::Direction;
use sqdm_core::*;

const N: usize = 256;

fn bench(c: &mut Criterion) {
    let dips = SpectrumParams::paper_positions();
    let spectrum = Spectrum::paper();
    let ts = 5e-3;

    let esc = Esc::<f32>::new(&EscParams::paper(Dip::Negative), ts).unwrap();
    let mut esc_state = EscState::new();
    let mut df = -1.5f32;
    c.bench_function("esc_step", |b| {
        b.iter(|| {
            let s = esc.step(&mut esc_state, black_box(df));
            df = -1.5 + s.dither;
            s.dvb
        })
    });

    let stc = Stc::<f32>::new(
        &StcParams::paper(Dip::Negative),
        &spectrum,
        Dip::Negative,
        dips,
        ts,
    )
    .unwrap();
    c.bench_function("stc_step", |b| b.iter(|| stc.step(black_box(df)).dvb));

    let ffp = FeedforwardParams::per_pixel(600.0, 200, 5);
    let ff = Feedforward::<f32>::new(&ffp, N).unwrap();
    let mut ff_state = FeedforwardState::<f32, N>::new();
    ff.begin_pass(&mut ff_state, Direction::Forward);
    for i in 0..6000 {
        ff.record(&mut ff_state, i as f32 * 0.1, -1.3 + 1e-5 * i as f32);
    }
    ff.begin_pass(&mut ff_state, Direction::Backward);
    let mut x = 0.0f32;
    c.bench_function("feedforward_predict", |b| {
        b.iter(|| {
            x = if x > 600.0 { 0.0 } else { x + 0.37 };
            ff.predict(&ff_state, black_box(x))
        })
    });
    c.bench_function("feedforward_record", |b| {
        b.iter(|| {
            x = if x > 600.0 { 0.0 } else { x + 0.37 };
            ff.record(&mut ff_state, black_box(x), -1.3)
        })
    });

    for (name, feedback) in [
        (
            "twodof_step_esc",
            FeedbackParams::Esc(EscParams::paper(Dip::Negative)),
        ),
        (
            "twodof_step_stc",
            FeedbackParams::Stc(StcParams::paper(Dip::Negative)),
        ),
    ] {
        let p = ControllerParams {
            ts,
            dip: Dip::Negative,
            feedback,
            feedforward: ffp,
            limits: LimitParams::default(),
        };
        let ctrl = TwoDof::<f32>::new(&p, &spectrum, dips, N).unwrap();
        let mut st = TwoDofState::<f32, N>::new(-1.3);
        ctrl.begin_pass(&mut st, Direction::Forward);
        for i in 0..2000 {
            ctrl.step(&mut st, -1.5, i as f32 * 0.3);
        }
        ctrl.begin_pass(&mut st, Direction::Backward);
        ctrl.set_feedforward(&mut st, true);
        c.bench_function(name, |b| {
            b.iter(|| {
                x = if x > 600.0 { 0.0 } else { x + 0.37 };
                ctrl.step(&mut st, black_box(-1.5), black_box(x)).vb_mod
            })
        });
    }

    let mut plant = Plant::new(&PlantParams::paper(), ts, 1, -1.3, dips).unwrap();
    c.bench_function("plant_step", |b| {
        b.iter(|| plant.step(black_box(-1.3), dips))
    });
}

criterion_group!(benches, bench);
criterion_main!(benches);
