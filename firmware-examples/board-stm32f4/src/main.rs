//! sqdm firmware skeleton for a real STM32F407 board (STM32F4DISCOVERY):
//! the same SysTick-driven sample loop as the QEMU examples, with defmt over
//! RTT (probe-rs) instead of semihosting. Register-level, no HAL: the clock
//! tree is left at reset (HSI 16 MHz); the green LED PD12 toggles every
//! 100 samples. Build-only on the dev/CI machines.
#![no_std]
#![no_main]

use core::cell::RefCell;

use cortex_m::peripheral::syst::SystClkSource;
use cortex_m_rt::{entry, exception};
use critical_section::Mutex;
use defmt_rtt as _;
use panic_probe as _;
use sqdm_core as _; // linked, not used yet

use fw_common::lowpass::LowPassF32;
use fw_common::{FilterParams, TS_US};

/// Core clock after reset: HSI, 16 MHz (no PLL set up).
const HCLK_HZ: u32 = 16_000_000;
const RELOAD: u32 = HCLK_HZ / 1_000_000 * TS_US - 1;

const RCC_AHB1ENR: *mut u32 = 0x4002_3830 as *mut u32;
const GPIOD_MODER: *mut u32 = 0x4002_0C00 as *mut u32;
const GPIOD_ODR: *mut u32 = 0x4002_0C14 as *mut u32;
const LED_PIN: u32 = 12;

static FILTER: Mutex<RefCell<Option<LowPassF32>>> = Mutex::new(RefCell::new(None));

fn sample_tick(f: &mut LowPassF32, k: u32) {
    let y = f.step(1.0);
    if k % 100 == 0 {
        // SAFETY: GPIOD ODR, only written here.
        unsafe { GPIOD_ODR.write_volatile(GPIOD_ODR.read_volatile() ^ (1 << LED_PIN)) };
        defmt::info!("tick {=u32}: y = {=f32}", k, y);
    }
}

#[exception]
fn SysTick() {
    static mut K: u32 = 0;
    *K = K.wrapping_add(1);
    let k = *K;
    critical_section::with(|cs| {
        if let Some(f) = FILTER.borrow_ref_mut(cs).as_mut() {
            sample_tick(f, k);
        }
    });
}

#[entry]
fn main() -> ! {
    let Some(mut cp) = cortex_m::Peripherals::take() else {
        defmt::panic!("core peripherals already taken")
    };
    // SAFETY: reset-state RCC/GPIOD, single-threaded init.
    unsafe {
        RCC_AHB1ENR.write_volatile(RCC_AHB1ENR.read_volatile() | (1 << 3)); // GPIODEN
        let m = GPIOD_MODER.read_volatile() & !(0b11 << (2 * LED_PIN));
        GPIOD_MODER.write_volatile(m | (0b01 << (2 * LED_PIN))); // output
    }
    critical_section::with(|cs| {
        FILTER.borrow_ref_mut(cs).replace(LowPassF32::new(FilterParams::NOMINAL));
    });
    defmt::info!("board-stm32f4: Ts = {=u32} us, reload = {=u32}", TS_US, RELOAD);
    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(RELOAD);
    cp.SYST.clear_current();
    cp.SYST.enable_interrupt();
    cp.SYST.enable_counter();
    loop {
        cortex_m::asm::wfi();
    }
}
