//! Facts about QEMU's `mps2-an385` / `mps2-an386` machines (QEMU 7.2,
//! hw/arm/mps2.c), and a reader for the FPGAIO virtual-time counter.
//!
//! Memory map used by the linker script (identical on AN385 and AN386):
//! - `0x0000_0000..0x0040_0000` ZBT SSRAM1, 4 MiB: code ("FLASH" in memory.x;
//!   it is RAM in QEMU, QEMU loads the ELF there), mirrored at 0x0040_0000.
//! - `0x2000_0000..0x2040_0000` ZBT SSRAM2&3, 4 MiB: data/bss/stack ("RAM"),
//!   mirrored at 0x2040_0000.
//! - `0x2100_0000..0x2200_0000` PSRAM, 16 MiB (unused).
//! - `0x4002_8000` FPGAIO (LEDs, 1 Hz / 100 Hz counters).

/// SYSCLK of the MPS2 FPGA images; QEMU feeds it to the CPU clock, so
/// SysTick with `CLKSOURCE = processor clock` counts at this rate
/// (in QEMU *virtual* time).
pub const SYSCLK_HZ: u32 = 25_000_000;

/// SysTick reload value for a period of `ts_us` microseconds at [`SYSCLK_HZ`].
pub const fn systick_reload(ts_us: u32) -> u32 {
    (SYSCLK_HZ / 1_000_000) * ts_us - 1
}

/// Base address of the MPS2 FPGAIO block.
pub const FPGAIO_BASE: usize = 0x4002_8000;
/// Offset of CLK100HZ: counts at 100 Hz of QEMU virtual time since reset.
pub const FPGAIO_CLK100HZ: usize = 0x14;

/// Read the FPGAIO 100 Hz counter (independent of SysTick; used to prove
/// that N SysTick periods really took N x Ts of virtual time).
///
/// Only call this on an MPS2 machine.
pub fn clk100hz() -> u32 {
    // SAFETY: FPGAIO is a read-only-side-effect-free MMIO register on MPS2.
    unsafe { core::ptr::read_volatile((FPGAIO_BASE + FPGAIO_CLK100HZ) as *const u32) }
}

/// Base address of CMSDK APB TIMER1 (TIMER0 is at 0x4000_0000).
pub const APB_TIMER1_BASE: usize = 0x4000_1000;
const TIMER_CTRL: usize = 0x00;
const TIMER_VALUE: usize = 0x04;
const TIMER_RELOAD: usize = 0x08;

/// Period of the idle-warp helper timer, in microseconds. Must be at most
/// half the sample period so that one of its expiries always falls between
/// the WFI after a tick and the next SysTick expiry.
pub const IDLE_WARP_HELPER_US: u32 = 1_000;

/// Workaround for a QEMU 7.2 quirk under `-icount shift=N,sleep=off`.
///
/// Observed (README "QEMU quirk"): when the CPU sleeps in WFI and the very
/// next QEMU_CLOCK_VIRTUAL deadline is the SysTick expiry, QEMU warps virtual
/// time to it but the CPU is not woken; it sleeps on to the *following*
/// expiry, so every tick takes 2 x Ts (FPGAIO CLK100HZ and APB TIMER0 both
/// showed 10 ms per 5 ms tick). Busy-waiting, or any other running virtual
/// timer that expires inside every sample period, avoids it.
///
/// This starts CMSDK APB TIMER1 free-running with a [`IDLE_WARP_HELPER_US`]
/// period and its interrupt disabled: it never interrupts the CPU, it only
/// makes QEMU take intermediate warps. Harmless on real MPS2 hardware.
/// The firmware's timing self-check (CLK100HZ) catches the quirk if this
/// is left out (`no-idle-warp-fix` feature) or stops working.
///
/// Only call this on an MPS2 machine.
pub fn start_idle_warp_helper() {
    let reload = systick_reload(IDLE_WARP_HELPER_US); // same 25 MHz PCLK
    let base = APB_TIMER1_BASE;
    // SAFETY: CMSDK APB timer registers on MPS2; TIMER1 is unused otherwise.
    unsafe {
        core::ptr::write_volatile((base + TIMER_CTRL) as *mut u32, 0);
        core::ptr::write_volatile((base + TIMER_RELOAD) as *mut u32, reload);
        core::ptr::write_volatile((base + TIMER_VALUE) as *mut u32, reload);
        // bit0 = enable; bit3 (interrupt enable) left clear.
        core::ptr::write_volatile((base + TIMER_CTRL) as *mut u32, 1);
    }
}
