//! sqdm firmware bring-up on QEMU `mps2-an385`, compiled for ARMv6-M
//! (`thumbv6m-none-eabi`): a stand-in for an FPU-less Cortex-M0 board, so the
//! per-sample path is Q16.16 fixed point (integer only).
//!
//! SysTick fires every Ts = 5 ms (25 MHz SYSCLK, CLKSOURCE = core clock) and
//! calls [`sample_tick`] once per tick. After N = 200 ticks the main loop
//! evaluates the self-check and leaves QEMU through semihosting: exit status
//! 0 = pass, 1 = fail (also on panic, via panic-semihosting's `exit`).
//!
//! ARMv6-M has no atomic read-modify-write (no LDREX/STREX): shared state is
//! a `critical_section::Mutex` (cortex-m's `critical-section-single-core`),
//! and the tick counter is an `AtomicU32` used with plain load/store only
//! (single writer: the SysTick handler).
#![no_std]
#![no_main]

use core::cell::RefCell;
use core::sync::atomic::{AtomicU32, Ordering};

use cortex_m::peripheral::{syst::SystClkSource, SYST};
use cortex_m_rt::{entry, exception};
use cortex_m_semihosting::debug;
use critical_section::Mutex;
use defmt_semihosting as _; // global defmt logger over semihosting
use panic_semihosting as _; // panic => message on host stdout + exit(1)
use sqdm_core as _; // linked, not used yet (see README "Plugging in sqdm-core")

use fw_common::lowpass::{q16_to_f32, LowPassQ16, ONE_Q16};
use fw_common::selfcheck::{evaluate, RunRecord};
use fw_common::{analytic_step, mps2, FilterParams, CHECKPOINT_TICK, N_TICKS, TS_US};

#[cfg(not(feature = "broken-params"))]
const PARAMS: FilterParams = FilterParams::NOMINAL;
#[cfg(feature = "broken-params")]
const PARAMS: FilterParams = FilterParams::BROKEN;

/// SysTick reload for Ts at the 25 MHz core clock (124_999).
const RELOAD: u32 = mps2::systick_reload(TS_US);
/// Absolute tolerance of the Q16.16 filter output (LSB = 1.5e-5; truncation
/// of the increment stalls the filter within ~0.5/a LSB of the target).
const TOL: f32 = 1e-3;

/// State owned by the sample loop (shared ISR <-> main via a critical section).
struct Loop {
    filter: LowPassQ16,
    /// Raw Q16.16 samples kept for the check; converted to f32 in main only,
    /// so the per-sample path stays integer-only.
    y_checkpoint_q16: i32,
    y_final_q16: i32,
    rec: RunRecord,
}

static LOOP: Mutex<RefCell<Option<Loop>>> = Mutex::new(RefCell::new(None));
/// Completed ticks. Single writer (SysTick), so plain load/store suffice
/// (ARMv6-M has atomic load/store, but no fetch_add).
static TICKS: AtomicU32 = AtomicU32::new(0);

// Log timestamps are virtual control-loop time: ticks x Ts.
defmt::timestamp!("{=u32:us}", TICKS.load(Ordering::Relaxed) * TS_US);

/// One control-loop sample (placeholder for the fixed-point loop):
/// unit-step input through the Q16.16 first-order low-pass.
fn sample_tick(l: &mut Loop, k: u32) {
    let x = ONE_Q16; // deterministic input: unit step at t = 0
    let y = l.filter.step(x);
    if k == CHECKPOINT_TICK {
        l.y_checkpoint_q16 = y;
    }
    if k == N_TICKS {
        l.y_final_q16 = y;
    }
    if k % 50 == 0 {
        defmt::info!("tick {=u32}: y = {=i32} (Q16.16)", k, y);
    }
    #[cfg(feature = "force-panic")]
    if k == N_TICKS / 2 {
        panic!("force-panic feature: deliberate panic at tick {}", k);
    }
}

#[exception]
fn SysTick() {
    let k = TICKS.load(Ordering::Relaxed) + 1;
    TICKS.store(k, Ordering::Relaxed);
    critical_section::with(|cs| {
        let mut guard = LOOP.borrow_ref_mut(cs);
        let Some(l) = guard.as_mut() else { return };
        if k == 1 {
            l.rec.clk100_start = mps2::clk100hz();
        }
        sample_tick(l, k);
        l.rec.ticks = k;
        if k >= N_TICKS {
            l.rec.clk100_end = mps2::clk100hz();
            // SAFETY: only the SYST enable bit is touched; main no longer uses SYST.
            unsafe { cortex_m::Peripherals::steal().SYST.disable_counter() };
        }
        // Counts since the reload that raised this exception.
        let used = RELOAD - SYST::get_current();
        if used > l.rec.max_tick_counts {
            l.rec.max_tick_counts = used;
        }
    });
}

#[entry]
fn main() -> ! {
    let Some(mut cp) = cortex_m::Peripherals::take() else {
        fail("core peripherals already taken")
    };
    let filter = LowPassQ16::new(PARAMS);
    defmt::info!(
        "qemu-mps2-an385 (ARMv6-M code on Cortex-M3, Q16.16): Ts = {=u32} us, N = {=u32}, reload = {=u32}, a = {=f32}{=str}",
        TS_US,
        N_TICKS,
        RELOAD,
        PARAMS.alpha(),
        if cfg!(feature = "broken-params") { " [broken-params: expect FAIL]" } else { "" }
    );
    critical_section::with(|cs| {
        LOOP.borrow_ref_mut(cs).replace(Loop {
            filter,
            y_checkpoint_q16: 0,
            y_final_q16: 0,
            rec: RunRecord::default(),
        });
    });

    if cfg!(feature = "force-hang") {
        defmt::warn!("force-hang feature: never starting SysTick, sleeping forever");
        loop {
            cortex_m::asm::wfi();
        }
    }

    // QEMU 7.2 icount quirk: without this, WFI sleeps through every other
    // SysTick (see fw_common::mps2::start_idle_warp_helper).
    #[cfg(not(feature = "no-idle-warp-fix"))]
    mps2::start_idle_warp_helper();

    cp.SYST.set_clock_source(SystClkSource::Core);
    cp.SYST.set_reload(RELOAD);
    cp.SYST.clear_current();
    cp.SYST.enable_interrupt();
    cp.SYST.enable_counter();

    // Sleep until N ticks ran. Check-then-WFI with PRIMASK set so the last
    // tick cannot slip in between the check and the WFI (WFI still wakes on
    // a pending interrupt while PRIMASK masks it; it runs after `enable`).
    loop {
        cortex_m::interrupt::disable();
        if TICKS.load(Ordering::Relaxed) >= N_TICKS {
            // SAFETY: not inside a critical section.
            unsafe { cortex_m::interrupt::enable() };
            break;
        }
        cortex_m::asm::wfi();
        // SAFETY: as above; the pending SysTick is taken here.
        unsafe { cortex_m::interrupt::enable() };
    }

    let rec = critical_section::with(|cs| {
        LOOP.borrow_ref(cs).as_ref().map(|l| RunRecord {
            y_checkpoint: q16_to_f32(l.y_checkpoint_q16),
            y_final: q16_to_f32(l.y_final_q16),
            ..l.rec
        })
    });
    let Some(rec) = rec else { fail("loop state missing") };
    let verdict = evaluate(&rec, TOL);
    defmt::info!("record: {}", rec);
    defmt::info!(
        "expected: y({=u32}) = {=f32}, y({=u32}) = {=f32} (tol {=f32}); CLK100HZ delta {=u32} +-1",
        CHECKPOINT_TICK,
        analytic_step(CHECKPOINT_TICK),
        N_TICKS,
        analytic_step(N_TICKS),
        TOL,
        (N_TICKS - 1) * TS_US / 10_000
    );
    defmt::info!("verdict (true = check failed): {}", verdict);
    if verdict.passed() {
        defmt::info!("SELF-CHECK PASS");
        debug::exit(debug::EXIT_SUCCESS);
    } else {
        fail("SELF-CHECK FAIL");
    }
    loop {
        cortex_m::asm::wfi();
    }
}

fn fail(why: &str) -> ! {
    defmt::error!("{=str}", why);
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::wfi();
    }
}
