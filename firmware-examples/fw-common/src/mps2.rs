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

/// Base address of CMSDK APB UART0 on MPS2 (QEMU: the first `-serial`).
/// The same on mps2-an385 and mps2-an386: hw/arm/mps2.c builds both
/// machines' APB UARTs in one branch (`uartbase[] = {0x40004000, …}`), and
/// QEMU 7.2's `info mtree` shows `uart` at `0x40004000` on both.
pub const UART0_BASE: usize = 0x4000_4000;
/// NVIC interrupt number of UART0's receive interrupt (QEMU hw/arm/mps2.c,
/// the same branch for an385 and an386: UART n has RX IRQ
/// `{0, 2, 4, 18, 20}[n]`, TX one above).
pub const UART0_RX_IRQ: u16 = 0;
/// BAUDDIV for 115 200 Bd at [`SYSCLK_HZ`] (QEMU ignores settings below 16
/// and does not model the bit time: bytes move as fast as QEMU runs).
pub const UART_BAUDDIV_115200: u32 = SYSCLK_HZ / 115_200;

const UART_DATA: usize = 0x00;
const UART_STATE: usize = 0x04;
const UART_CTRL: usize = 0x08;
const UART_INTCLEAR: usize = 0x0c;
const UART_BAUDDIV: usize = 0x10;
const UART_STATE_TXFULL: u32 = 1 << 0;
const UART_STATE_RXFULL: u32 = 1 << 1;
const UART_CTRL_TX_EN: u32 = 1 << 0;
const UART_CTRL_RX_EN: u32 = 1 << 1;
const UART_CTRL_RX_INTEN: u32 = 1 << 3;
const UART_INT_RX: u32 = 1 << 1;

/// A CMSDK APB UART (8N1, one-byte buffers each way, no FIFO), polled.
/// Its receive interrupt can be enabled only to wake the core from `wfi`
/// (see the processor-in-the-loop firmware: PRIMASK stays set, so the
/// interrupt is never taken).
///
/// Only use it on an MPS2 machine.
#[derive(Clone, Copy, Debug)]
pub struct Uart {
    base: usize,
}

impl Uart {
    /// UART0.
    pub const fn uart0() -> Self {
        Self { base: UART0_BASE }
    }

    fn read_reg(&self, offset: usize) -> u32 {
        // SAFETY: a CMSDK APB UART register of this MPS2 machine.
        unsafe { core::ptr::read_volatile((self.base + offset) as *const u32) }
    }

    fn write_reg(&self, offset: usize, value: u32) {
        // SAFETY: a CMSDK APB UART register of this MPS2 machine.
        unsafe { core::ptr::write_volatile((self.base + offset) as *mut u32, value) }
    }

    /// Sets the baud divider and enables transmitter, receiver and (if
    /// `rx_interrupt`) the receive interrupt.
    pub fn init(&self, bauddiv: u32, rx_interrupt: bool) {
        self.write_reg(UART_CTRL, 0);
        self.write_reg(UART_BAUDDIV, bauddiv.max(16));
        let irq = if rx_interrupt { UART_CTRL_RX_INTEN } else { 0 };
        self.write_reg(UART_CTRL, UART_CTRL_TX_EN | UART_CTRL_RX_EN | irq);
        self.clear_rx_interrupt();
    }

    /// The received byte, if one is waiting.
    pub fn try_read(&self) -> Option<u8> {
        if self.read_reg(UART_STATE) & UART_STATE_RXFULL != 0 {
            Some((self.read_reg(UART_DATA) & 0xff) as u8)
        } else {
            None
        }
    }

    /// Clears the receive interrupt status (its line goes low; the next
    /// received byte raises it again).
    pub fn clear_rx_interrupt(&self) {
        self.write_reg(UART_INTCLEAR, UART_INT_RX);
    }

    /// Sends `bytes`, waiting for the transmit buffer before each.
    pub fn write(&self, bytes: &[u8]) {
        for &b in bytes {
            while self.read_reg(UART_STATE) & UART_STATE_TXFULL != 0 {}
            self.write_reg(UART_DATA, u32::from(b));
        }
    }
}
