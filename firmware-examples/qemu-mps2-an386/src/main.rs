//! sqdm firmware on QEMU `mps2-an386` (Cortex-M4F): the full 2DOF loop in
//! `f32` on the FPU against the microscope emulated in firmware.
//!
//! Every Ts = 5 ms SysTick runs one sample of sqdm-core's plant model (the
//! microscope: spectrum, PLL, noise) under a raster scan of a small
//! embedded potential map, and sqdm-core's `TwoDof<f32>` (sqdm's tracker + feedforward)
//! controlling it. At the end the Vb image is checked against the image
//! precomputed on the host by `fw-common/build.rs`, and QEMU exits through
//! semihosting: 0 = pass, 1 = fail (also on a rejected parameter set, and on
//! panic via panic-semihosting's `exit`). See `fw_qemu` for the run.
#![no_std]
#![no_main]

use cortex_m_rt::{entry, exception};
use defmt_semihosting as _; // global defmt logger over semihosting
use panic_semihosting as _; // panic => message on host stdout + exit(1)

use fw_qemu::LoopCell;

/// The loop, in the controller's number type: `f32` (hardware FPU).
static LOOP: LoopCell<f32> = LoopCell::new();

#[exception]
fn SysTick() {
    fw_qemu::on_systick(&LOOP);
}

#[entry]
fn main() -> ! {
    fw_qemu::run(&LOOP, "qemu-mps2-an386", "Cortex-M4F, f32 on the FPU", 0)
}
