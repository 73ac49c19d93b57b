#![allow(missing_docs)] // criterion_group! generates undocumented items
//! Cost of the multi-line predictor on the host, `f32` and fixed point
//! (`Fx`): one line turn (`update` with the finished line, then
//! `predict_line` for the next) at 200 and 256 bins, and one per-sample
//! lookup `predicted(state, i)`.
//!
//! `cargo bench -p sqdm-core --bench predictor`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use sqdm_core::noise::Gaussian;
use sqdm_core::num::Real;
use sqdm_core::predictor::{Predictor, PredictorParams, PredictorState};
use sqdm_core::Fx;

const N: usize = 256;

/// A line of `bins` values around −1.3 V with 1 mV noise, drifting.
fn line<T: Real>(g: &mut Gaussian, k: usize, bins: usize) -> [T; N] {
    core::array::from_fn(|i| {
        let v = -1.3 + 0.02 * ((i as f32 / 15.0) + k as f32 / 30.0).sin() + 1e-3 * g.sample();
        if i < bins {
            T::from_f32(v)
        } else {
            T::ZERO
        }
    })
}

fn bench_numeric<T: Real>(c: &mut Criterion, suffix: &str) {
    let pred = Predictor::<T>::new(&PredictorParams::default(), N).unwrap();
    let mut g = Gaussian::new(1);
    for bins in [200usize, 256] {
        // Eight different lines, cycled; the state warmed up first.
        let lines: [[T; N]; 8] = core::array::from_fn(|k| line(&mut g, k, bins));
        let valid = [true; N];
        let mut state = PredictorState::<T, N>::new();
        for l in lines.iter().cycle().take(100) {
            pred.update(&mut state, &l[..bins], &valid[..bins]);
        }
        let (mut out, mut ok) = ([T::ZERO; N], [false; N]);
        let mut k = 0usize;
        c.bench_function(&format!("predictor_line_{bins}{suffix}"), |b| {
            b.iter(|| {
                let l = &lines[k % 8];
                k = k.wrapping_add(1);
                pred.update(&mut state, black_box(&l[..bins]), &valid[..bins]);
                pred.predict_line(&state, &mut out[..bins], &mut ok[..bins]);
                black_box(&out);
            })
        });
        if bins == 200 {
            let mut i = 0usize;
            c.bench_function(&format!("predictor_predicted{suffix}"), |b| {
                b.iter(|| {
                    i = if i + 1 >= bins { 0 } else { i + 1 };
                    pred.predicted(&state, black_box(i))
                })
            });
        }
    }
}

fn bench(c: &mut Criterion) {
    bench_numeric::<f32>(c, "");
    bench_numeric::<Fx>(c, "_fx");
}

criterion_group!(benches, bench);
criterion_main!(benches);
