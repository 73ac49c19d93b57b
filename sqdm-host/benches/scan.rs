//! One 200×200 dip map at T_scan = 2 h, Ts = 5 ms (1.44 M samples) on one
//! core, on the island sample with feedforward: the paper's ESC and STC
//! and the `sqdm` tracker, each through sqdm-hal's sample loop on the
//! emulated microscope (`sqdm simulate --controller esc|stc|tracker`).
//!
//! `cargo bench -p sqdm-host --bench scan`
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion};
use sqdm_core::{Dip, PotentialReference};
use sqdm_host::sim::run::{run_dip, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

fn bench(c: &mut Criterion) {
    let sample = BuiltIn::Island
        .build(200, 600.0, &PotentialReference::paper())
        .unwrap();
    let cfg = SimConfig::paper(sample);
    let mut group = c.benchmark_group("dip_map_200px_2h");
    group.sample_size(20);
    for (name, kind) in [
        ("paper_esc_ff", "esc"),
        ("paper_stc_ff", "stc"),
        ("sqdm_tracker_ff", "tracker"),
    ] {
        let cfg = &cfg;
        group.bench_function(name, |b| {
            b.iter(|| {
                run_dip(cfg, Dip::Negative, kind, &|_| {})
                    .unwrap()
                    .record
                    .mse_v2
            })
        });
    }
    group.finish();
}

criterion_group!(benches, bench);
criterion_main!(benches);
