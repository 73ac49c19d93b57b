//! sqdm firmware on QEMU `mps2-an385`, compiled for ARMv6-M
//! (`thumbv6m-none-eabi`, a stand-in for an FPU-less Cortex-M0 board): the
//! same full 2DOF loop as `qemu-mps2-an386`, against the same emulated
//! microscope.
//!
//! **Number type: sqdm-core's fixed-point [`Fx`]** (I24F40, saturating):
//! the controller runs in integer arithmetic. The emulated microscope (the
//! plant) stays `f32` in soft-float: it stands for the real instrument,
//! not for the controller. `--features soft-f32` runs the controller in
//! soft-float `f32` instead, for comparison.
//!
//! ARMv6-M has no atomic read-modify-write (no LDREX/STREX): the shared
//! state is a `critical_section::Mutex` (cortex-m's
//! `critical-section-single-core`), counters use plain load/store only.
//!
//! Every Ts = 5 ms SysTick runs one sample of sqdm-core's plant model (the
//! microscope: spectrum, PLL, noise) under a raster scan of a small
//! embedded potential map, and sqdm-core's `TwoDof<Fx>` (sqdm's tracker +
//! feedforward) controlling it. At the end the Vb image is checked against the image
//! precomputed on the host by `fw-common/build.rs`, and QEMU exits through
//! semihosting: 0 = pass, 1 = fail (also on a rejected parameter set, and on
//! panic via panic-semihosting's `exit`). See `fw_qemu` for the run.
#![no_std]
#![no_main]

use cortex_m_rt::{entry, exception};
use defmt_semihosting as _; // global defmt logger over semihosting
use panic_semihosting as _; // panic => message on host stdout + exit(1)

use fw_qemu::LoopCell;
#[cfg(not(feature = "soft-f32"))]
use sqdm_core::Fx;

/// The controller's number type: fixed point (or soft-float `f32` with
/// `--features soft-f32`).
#[cfg(not(feature = "soft-f32"))]
type Num = Fx;
#[cfg(feature = "soft-f32")]
type Num = f32;

/// The loop, in the controller's number type.
static LOOP: LoopCell<Num> = LoopCell::new();

#[exception]
fn SysTick() {
    fw_qemu::on_systick(&LOOP);
}

#[entry]
fn main() -> ! {
    fw_qemu::run(
        &LOOP,
        "qemu-mps2-an385",
        if cfg!(feature = "soft-f32") {
            "ARMv6-M code on Cortex-M3, controller in f32 soft-float"
        } else {
            "ARMv6-M code on Cortex-M3, controller in fixed point Fx = I24F40"
        },
        fw_qemu::ARMV6M_TURN_BINS_PER_SAMPLE,
    )
}
