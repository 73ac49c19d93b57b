//! sqdm processor-in-the-loop firmware on QEMU `mps2-an386` (Cortex-M4F):
//! sqdm-hal's `SampleLoop` with sqdm-core's `TwoDof<f32>` on the FPU, fed
//! sample by sample over UART0 by the host, which runs the microscope
//! (plant and scan) and applies the bias it gets back. See `fw_qemu::pil`;
//! the host side is `sqdm pil`.
#![no_std]
#![no_main]

use cortex_m_rt::entry;
use defmt_semihosting as _; // global defmt logger over semihosting
use panic_semihosting as _; // panic => message on host stdout + exit(1)

#[entry]
fn main() -> ! {
    fw_qemu::pil::run::<f32>("qemu-mps2-an386", "f32")
}
