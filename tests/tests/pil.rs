//! Processor in the loop through QEMU: the controller on the emulated
//! Cortex-M (the f32 firmware `qemu-mps2-an386-pil` on the M4F, the
//! fixed-point `qemu-mps2-an385-pil` in ARMv6-M code), the microscope on
//! the host, every sample over QEMU's UART — against the simulator's run of
//! the same scan: the same per-sample biases and per-pass maps to the bit.
//!
//! The QEMU tests need the firmware ELFs and `qemu-system-arm`; they run
//! when `SQDM_PIL_ELF` / `SQDM_PIL_FX_ELF` name the ELFs
//! (`firmware-examples/run-qemu.sh pil`, part of `scripts/test-all`, builds
//! them and sets them) and are skipped otherwise.

use std::path::PathBuf;

use sqdm_host::link::pil::{format_report, run_pil, PilError, PilOptions};
use sqdm_host::sim::run::Numeric;

#[test]
fn missing_firmware_and_missing_qemu_are_clear_errors() {
    let o = PilOptions {
        elf: PathBuf::from("/nonexistent/qemu-mps2-an386-pil"),
        pings: 0,
        progress: false,
        ..PilOptions::default()
    };
    let e = run_pil(&o).unwrap_err();
    assert!(matches!(e, PilError::ElfMissing(..)), "{e}");
    assert!(e.to_string().contains("cargo build --release"), "{e}");
    assert!(e.to_string().contains("qemu-mps2-an386-pil"), "{e}");
    // The fixed-point image is another crate: the message names it.
    let fx = PilOptions {
        numeric: Numeric::Fixed,
        ..o.clone()
    };
    let e = run_pil(&fx).unwrap_err().to_string();
    assert!(e.contains("firmware-examples/qemu-mps2-an385-pil"), "{e}");

    let o = PilOptions {
        // Any existing file passes the ELF check; QEMU is what is missing.
        elf: PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml"),
        qemu: PathBuf::from("/nonexistent/qemu-system-arm"),
        ..o
    };
    let e = run_pil(&o).unwrap_err();
    assert!(matches!(e, PilError::QemuMissing(_)), "{e}");
    assert!(
        e.to_string().contains("apt-get install qemu-system-arm"),
        "{e}"
    );

    let o = PilOptions { pixels: 65, ..o };
    let e = run_pil(&o).unwrap_err();
    assert!(e.to_string().contains("--pixels 65"), "{e}");
}

fn through_qemu(var: &str, numeric: Numeric, expected: &str) {
    let Some(elf) = std::env::var_os(var) else {
        eprintln!(
            "skipped: {var} is not set (firmware-examples/run-qemu.sh pil builds the ELF and runs this test)"
        );
        return;
    };
    let (pixels, dwell) = (20u16, 5u32);
    let o = PilOptions {
        elf: PathBuf::from(elf),
        pixels,
        dwell,
        seed: 7,
        pings: 500,
        numeric,
        progress: false,
        ..PilOptions::default()
    };
    let r = run_pil(&o).unwrap_or_else(|e| panic!("PIL run failed: {e}"));
    println!("{}", format_report(&r));
    assert_eq!(r.law, "tracker");
    assert_eq!(r.numeric, expected);
    // Every sample of the raster crossed the UART: lines × passes × pixels × dwell.
    assert_eq!(
        r.samples,
        u64::from(pixels) * 2 * u64::from(pixels) * u64::from(dwell)
    );
    // The board armed at its own operating point, the simulator's.
    assert_eq!(r.board_start_v.to_bits(), r.simulator_start_v.to_bits());
    // The same code on x86-64 and on the Cortex-M, IEEE single precision
    // without fused multiply-adds (f32) or integer arithmetic (fixed
    // point): the bias sequences and the board's recorded maps equal the
    // simulator's to the bit.
    assert_eq!(
        r.differing_samples, 0,
        "max |ΔVb| = {:e} V over {} samples",
        r.max_abs_dvb, r.samples
    );
    assert_eq!(r.max_abs_dvb, 0.0);
    assert_eq!(r.passes, (2 * usize::from(pixels), 2 * usize::from(pixels)));
    assert_eq!(
        r.differing_pixels, 0,
        "maps differ by {:e} V",
        r.map_max_abs_diff
    );
    // A real image of the sample, and the same one. This scan is fast (20 px
    // of 30 Å at 5 samples per pixel: 20 s for the frame, 1 200 Å/s), so the
    // image is poor: `sqdm simulate --dip neg --controller tracker
    // --pixels 20 --scan-time 20s --seed 7` gives 25.42 dB (the loop is off
    // the dip 23.5 % of the samples); 200 s give 32.2 dB, 2 000 s 43.2 dB.
    assert!(
        r.psnr_simulator_db.is_finite() && r.psnr_simulator_db > 20.0,
        "{}",
        r.psnr_simulator_db
    );
    assert_eq!(r.psnr_pil_db.to_bits(), r.psnr_simulator_db.to_bits());
    assert!(r.samples_per_s > 0.0 && r.pings_per_s > 0.0);
}

#[test]
fn an_f32_scan_through_qemu_is_the_simulators() {
    through_qemu("SQDM_PIL_ELF", Numeric::F32, "f32");
}

#[test]
fn a_fixed_point_scan_through_qemu_is_the_simulators() {
    through_qemu("SQDM_PIL_FX_ELF", Numeric::Fixed, "fx");
}

/// Both dips interleaved in one frame: the board's pass counting, dip
/// switches, ramps and parked states against the simulator's `run_scans`,
/// with the multi-line predictor as each dip's feedforward (its line turn
/// on the Cortex-M, in `f32` and in `Fx`), after a lead-in line the maps
/// leave out. The `Fx` board spreads its turns over the samples, 4 bins
/// per sample (`turn_bins_per_sample`, as the ARMv6-M self-check image
/// does with 16), the `f32` board turns at once.
fn interleaved_through_qemu(var: &str, numeric: Numeric) {
    let Some(elf) = std::env::var_os(var) else {
        eprintln!("skipped: {var} is not set (firmware-examples/run-qemu.sh pil sets it)");
        return;
    };
    let (pixels, dwell) = (12u16, 5u32);
    let o = PilOptions {
        elf: PathBuf::from(elf),
        pixels,
        dwell,
        seed: 3,
        pings: 10,
        numeric,
        progress: false,
        interleaved: true,
        feedforward_source: Some(sqdm_core::FeedforwardSource::Predicted),
        lead_in_lines: 1,
        turn_bins_per_sample: if numeric == Numeric::Fixed { 4 } else { 0 },
        ..PilOptions::default()
    };
    let r = run_pil(&o).unwrap_or_else(|e| panic!("PIL run failed: {e}"));
    println!("{}", format_report(&r));
    assert!(r.interleaved && r.params.interleave.is_some());
    let source = r.params.controller.feedforward.source;
    assert_eq!(source, sqdm_core::FeedforwardSource::Predicted);
    assert_eq!(
        r.params.controller.feedforward.turn_bins_per_sample,
        o.turn_bins_per_sample
    );
    // Four passes per line, the lead-in's too, every one fetched from the
    // board's recorder.
    let lines = usize::from(pixels) + 1;
    assert_eq!(r.passes, (4 * lines, 4 * lines));
    // More samples than the passes alone: the rests at the line starts.
    let passes_only = 4 * lines as u64 * u64::from(pixels) * u64::from(dwell);
    assert!(r.samples > passes_only, "{} samples", r.samples);
    assert_eq!(r.differing_samples, 0, "max |ΔVb| = {:e} V", r.max_abs_dvb);
    assert_eq!(
        r.differing_pixels, 0,
        "maps differ by {:e} V",
        r.map_max_abs_diff
    );
    assert!(r.psnr_simulator_db.is_finite() && r.psnr_simulator_db > 15.0);
    assert_eq!(r.psnr_pil_db.to_bits(), r.psnr_simulator_db.to_bits());
}

#[test]
fn an_interleaved_f32_scan_through_qemu_is_the_simulators() {
    interleaved_through_qemu("SQDM_PIL_ELF", Numeric::F32);
}

#[test]
fn an_interleaved_fixed_point_scan_through_qemu_is_the_simulators() {
    interleaved_through_qemu("SQDM_PIL_FX_ELF", Numeric::Fixed);
}
