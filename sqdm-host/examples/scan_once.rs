//! One dip map through the simulator and nothing else, for profilers:
//! `valgrind --tool=callgrind target/release/examples/scan_once [esc|stc|tracker] [PIXELS] [REPEAT]`
//! gives the instructions per sample without the image writers around
//! `sqdm simulate`. Prints the samples simulated and the map's PSNR.
use sqdm_core::{Dip, PotentialReference};
use sqdm_host::sim::run::{run_dip, SimConfig};
use sqdm_host::sim::sample::BuiltIn;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let mut args = std::env::args().skip(1);
    let which = args.next().unwrap_or_else(|| "esc".into());
    let pixels: usize = args.next().map_or(Ok(200), |s| s.parse())?;
    let sample = BuiltIn::Island.build(pixels, 600.0, &PotentialReference::paper())?;
    let mut cfg = SimConfig::paper(sample);
    // Keep 18 samples per pixel (2 h at 200 px) whatever the size.
    cfg.scan_time_s = 7200.0 * (pixels as f64 / 200.0).powi(2);
    let kind = sqdm_host::laws::parse_list(&which)?
        .first()
        .copied()
        .ok_or("no law")?;
    let repeat: usize = args.next().map_or(Ok(1), |s| s.parse())?;
    let mut times = Vec::new();
    let mut last = None;
    for _ in 0..repeat.max(1) {
        let t0 = std::time::Instant::now();
        last = Some(run_dip(&cfg, Dip::Negative, kind, &|_| {})?);
        times.push(t0.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    let r = last.ok_or("no run")?;
    println!(
        "{which}: {} samples, PSNR {:.2} dB, median {:.1} ms of {}",
        r.scan.samples,
        r.record.psnr_db,
        times[times.len() / 2],
        times.len()
    );
    Ok(())
}
