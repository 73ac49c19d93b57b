//! Processor in the loop through QEMU: the controller on the emulated
//! Cortex-M4F (firmware `qemu-mps2-an386-pil`), the microscope on the host,
//! every sample over QEMU's UART — against the same scan run on the host
//! alone.
//!
//! The QEMU test needs the firmware ELF and `qemu-system-arm`; it runs when
//! `SQDM_PIL_ELF` names the ELF (`firmware-examples/run-qemu.sh pil`, part
//! of `scripts/test-all`, builds it and sets it) and is skipped otherwise.

use std::path::PathBuf;

use sqdm_host::link::pil::{format_report, run_pil, PilError, PilOptions};

#[test]
fn missing_firmware_and_missing_qemu_are_clear_errors() {
    let o = PilOptions {
        elf: PathBuf::from("/nonexistent/qemu-mps2-an386-pil"),
        pings: 0,
        progress: false,
        ..PilOptions::default()
    };
    let e = run_pil(&o).unwrap_err();
    assert!(matches!(e, PilError::ElfMissing(_)), "{e}");
    assert!(e.to_string().contains("cargo build --release"), "{e}");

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

#[test]
fn a_scan_through_qemu_gives_the_host_map() {
    let Some(elf) = std::env::var_os("SQDM_PIL_ELF") else {
        eprintln!(
            "skipped: SQDM_PIL_ELF is not set (firmware-examples/run-qemu.sh pil builds the ELF and runs this test)"
        );
        return;
    };
    let (pixels, dwell) = (20u16, 5u32);
    let o = PilOptions {
        elf: PathBuf::from(elf),
        pixels,
        dwell,
        seed: 7,
        pings: 1000,
        progress: false,
        ..PilOptions::default()
    };
    let r = run_pil(&o).unwrap_or_else(|e| panic!("PIL run failed: {e}"));
    println!("{}", format_report(&r));
    // Every sample of the raster crossed the UART: lines × passes × pixels × dwell.
    assert_eq!(
        r.samples,
        u64::from(pixels) * 2 * u64::from(pixels) * u64::from(dwell)
    );
    assert_eq!(r.numeric, "f32");
    // The same f32 code on x86-64 (SSE) and on the M4F's FPU, both IEEE
    // single precision without fused multiply-adds: the bias sequences
    // should agree to the bit. The bound is 8 ULP of a 1.3 V bias
    // (ULP 1.2e-7 V), far below the 0.9 mV the loop's own noise moves Vb.
    assert!(
        r.max_abs_dvb <= 1e-6,
        "max |ΔVb| = {:e} V over {} samples ({} differ)",
        r.max_abs_dvb,
        r.samples,
        r.differing_samples
    );
    assert!(
        r.map_max_abs_diff <= 1e-6,
        "maps differ by {:e} V",
        r.map_max_abs_diff
    );
    // Both maps are real images of the sample, and the same one.
    assert!(
        r.psnr_host_db.is_finite() && r.psnr_host_db > 20.0,
        "{}",
        r.psnr_host_db
    );
    assert!((r.psnr_pil_db - r.psnr_host_db).abs() < 0.01);
    let nan = |m: &[f64]| m.iter().filter(|v| v.is_nan()).count();
    assert_eq!(nan(&r.pil_maps.forward), 0);
    assert_eq!(nan(&r.pil_maps.backward), 0);
    assert!(r.samples_per_s > 0.0 && r.pings_per_s > 0.0);
}
