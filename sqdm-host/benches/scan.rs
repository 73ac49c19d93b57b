//! One 200×200 dip map at T_scan = 2 h, Ts = 5 ms (1.44 M samples) on one
//! core, on the island sample with feedforward: the paper's ESC and STC
//! (`--method paper`) and the `sqdm` tracker (the default method's STC).
//!
//! `cargo bench -p sqdm-host --bench scan`
#![allow(missing_docs)] // criterion_group! generates undocumented items

use criterion::{criterion_group, criterion_main, Criterion};
use sqdm_core::{Dip, PotentialReference};
use sqdm_host::sim::run::{run_dip, ControllerKind, Method, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

fn bench(c: &mut Criterion) {
    let sample = BuiltIn::Island
        .build(200, 600.0, &PotentialReference::paper())
        .unwrap();
    let paper = SimConfig::paper(sample);
    let sqdm = SimConfig {
        method: Method::Sqdm,
        ..paper.clone()
    };
    let mut group = c.benchmark_group("dip_map_200px_2h");
    group.sample_size(20);
    for (name, cfg, kind) in [
        ("paper_esc_ff", &paper, ControllerKind::Esc),
        ("paper_stc_ff", &paper, ControllerKind::Stc),
        ("sqdm_tracker_ff", &sqdm, ControllerKind::Stc),
    ] {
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
