//! sqdm processor-in-the-loop firmware on QEMU `mps2-an385`, compiled for
//! ARMv6-M (`thumbv6m-none-eabi`, a stand-in for an FPU-less Cortex-M0
//! board): sqdm-hal's `SampleLoop` with sqdm-core's `TwoDof<Fx>` — the
//! controller in fixed point (I24F40, integer arithmetic) — fed sample by
//! sample over UART0 by the host, which runs the microscope (plant and
//! scan) and applies the bias it gets back. The same board as
//! `qemu-mps2-an386-pil` (`fw_qemu::pil::run`), identity numeric `"fx"`;
//! the host side is `sqdm pil --numeric fixed`.
//!
//! UART0 of QEMU's mps2-an385 is the same CMSDK APB UART as on mps2-an386
//! (hw/arm/mps2.c builds both machines' APB subsystem with one code path:
//! UART0 at `0x4000_4000`, RX interrupt 0), and the board (64 bins, 8
//! lines, on the stack) fits the machine's 4 MiB SSRAM2&3 many times over;
//! see `fw_common::mps2` and the README.
#![no_std]
#![no_main]

use cortex_m_rt::entry;
use defmt_semihosting as _; // global defmt logger over semihosting
use panic_semihosting as _; // panic => message on host stdout + exit(1)

#[entry]
fn main() -> ! {
    fw_qemu::pil::run::<sqdm_core::Fx>("qemu-mps2-an385", "fx")
}
