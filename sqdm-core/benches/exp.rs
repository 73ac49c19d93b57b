#![allow(missing_docs)] // criterion_group! generates undocumented items
//! Why the plant's exponential is `sqdm_core::exp::exp_neg` and not
//! micromath's `F32Ext::exp` (a dependency the project named): accuracy on
//! the plant's range, printed, then the cost of one call under criterion.
//!
//! `cargo bench -p sqdm-core --bench exp`

use criterion::{black_box, criterion_group, criterion_main, Criterion};
use micromath::F32Ext;
use sqdm_core::exp::exp_neg;

/// The plant evaluates e^−g with g = ((Vb − V±)/w)² ∈ [0, 20] in practice
/// (beyond, the dip is below f32 resolution of the parabola).
const G_MAX: f32 = 20.0;
const SAMPLES: usize = 200_001;

// `F32Ext::exp(x)`, not `x.exp()`: on a std target the inherent f32::exp
// would win over the trait method and measure std instead.

/// Largest relative error against the f64 exponential over [0, G_MAX].
fn max_rel_error(f: impl Fn(f32) -> f32) -> f64 {
    (0..SAMPLES)
        .map(|i| {
            let g = G_MAX * i as f32 / (SAMPLES - 1) as f32;
            let exact = (-(g as f64)).exp();
            ((f(g) as f64 - exact) / exact).abs()
        })
        .fold(0.0, f64::max)
}

fn accuracy() {
    println!("largest relative error of e^-g, g in [0, {G_MAX}], {SAMPLES} points:");
    println!("  sqdm_core::exp::exp_neg  {:.2e}", max_rel_error(exp_neg));
    println!(
        "  libm::expf               {:.2e}",
        max_rel_error(|g| libm::expf(-g))
    );
    println!(
        "  micromath F32Ext::exp    {:.2e}",
        max_rel_error(|g| F32Ext::exp(-g))
    );
}

fn bench(c: &mut Criterion) {
    accuracy();
    let args: Vec<f32> = (0..256).map(|i| G_MAX * i as f32 / 255.0).collect();
    let mut group = c.benchmark_group("exp_neg_256_calls");
    group.bench_function("sqdm_core", |b| {
        b.iter(|| args.iter().map(|&g| exp_neg(black_box(g))).sum::<f32>())
    });
    group.bench_function("libm", |b| {
        b.iter(|| args.iter().map(|&g| libm::expf(-black_box(g))).sum::<f32>())
    });
    group.bench_function("micromath", |b| {
        b.iter(|| {
            args.iter()
                .map(|&g| F32Ext::exp(-black_box(g)))
                .sum::<f32>()
        })
    });
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
