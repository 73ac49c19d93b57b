//! Processor in the loop: the controller on the emulated Cortex-M, the
//! microscope on the host, each sample over UART0.
//!
//! ```text
//! host (sqdm pil)                         this firmware (main context, no timer)
//!   plant + scan → Δf, x, y   ──UART0──►  Handler::receive → PilSample
//!                                           Core::pil_tick: SampleLoop::tick on a
//!                                           PilFrontEnd over the sample
//!   apply Vb_mod to the plant ◄──UART0──  PilBias (vb_mod, vb, state, …)
//! ```
//!
//! The board is sqdm-hal's protocol [`Core`] and [`Handler`] — the same code
//! the host's emulated board runs — with capability `PIL`: every request
//! (identify, parameters, arm, start, feedforward, status, lines, sweep)
//! works as on any board, and each `PilSample` runs one tick of the loop at
//! once, in lockstep with the host instead of SysTick. Its power-up law is
//! sqdm's tracker ([`power_up_params`]); the microscope is the host's, so
//! the board refuses `Arm`/`Start` until the host pushed its parameters and
//! spectrum model (`Handler::require_model`). Generic over the loop's
//! number type: `f32` on the M4F image, sqdm-core's `Fx` on the ARMv6-M
//! image (`qemu-mps2-an385-pil`).
//!
//! UART0 is polled; its receive interrupt is enabled in the UART and the
//! NVIC only so that `wfi` wakes when a byte arrives, while PRIMASK stays
//! set for the whole run, so no handler ever runs (and there is no shared
//! state). The firmware never exits on its own: the host ends QEMU.

use cortex_m::interrupt::InterruptNumber;
use cortex_m::peripheral::NVIC;
use fw_common::config;
use fw_common::geometry::{LINE_ANGSTROM, PIXELS};
use fw_common::mps2::{self, Uart};
use sqdm_core::Real;
use sqdm_hal::drivers::ad5791::Ad5791Config;
use sqdm_hal::frontend::{BiasRange, LineDetector};
use sqdm_hal::protocol::{board, serve, BoardParams, Capabilities, Core, Handler, Identity};
use sqdm_hal::sample_loop::LoopConfig;

use crate::fail;

/// Feedforward and line capacity of the PIL board, bins.
pub const PIL_BINS: usize = 64;
/// Completed lines the PIL board keeps.
pub const PIL_LINES: usize = 8;

/// UART0's receive interrupt, as the NVIC numbers it.
#[derive(Clone, Copy)]
struct Uart0Rx;

// SAFETY: `UART0_RX_IRQ` is the NVIC number QEMU's MPS2 machines wire
// UART0's receive interrupt to; it is a valid interrupt of the machine.
unsafe impl InterruptNumber for Uart0Rx {
    fn number(self) -> u16 {
        mps2::UART0_RX_IRQ
    }
}

/// What the PIL board says it is ([`Capabilities::PIL`] set).
pub fn identity(board_name: &str, numeric: &str) -> Identity {
    Identity::of_board::<PIL_BINS, PIL_LINES>(
        "sqdm-pil",
        [0, 1, 0],
        board_name,
        Capabilities::SWEEP | Capabilities::TELEMETRY | Capabilities::LINES | Capabilities::PIL,
        numeric,
    )
}

/// The parameters at power-up (the host sets its own before it arms):
/// sqdm's tracker on the firmware's dip (`BoardParams::tracker`), feedforward
/// per pixel of the firmware's raster, the firmware's clamp, the paper's
/// Tab. I as the model.
pub fn power_up_params() -> BoardParams {
    let mut p = BoardParams::tracker(config::DIP, LINE_ANGSTROM, PIXELS as u16);
    p.controller.limits.vb_min = config::BIAS_LIMITS_V.0;
    p.controller.limits.vb_max = config::BIAS_LIMITS_V.1;
    p
}

/// Runs the PIL board on UART0 with controller number type `T`; never
/// returns. A set-up error is a failed run (exit 1). `board_name` and
/// `numeric` go into the identity.
pub fn run<T: Real>(board_name: &str, numeric: &str) -> ! {
    let Ok(dac) = Ad5791Config::board() else {
        fail("PIL: DAC references")
    };
    let (lo, hi) = config::BIAS_LIMITS_V;
    let Ok(window) = BiasRange::new(lo, hi, dac.scale()) else {
        fail("PIL: bias window")
    };
    let Ok(detector) = LineDetector::new(config::LINE_HYSTERESIS_ANGSTROM) else {
        fail("PIL: line detector")
    };
    let params = power_up_params();
    // The DAC rests at the power-up law's operating point on its model
    // (sqdm-core's one start-bias function); the host arms at its own.
    let vb0 = match params.operating_point() {
        Ok(op) => op.bias,
        Err(e) => {
            defmt::error!("PIL: power-up operating point: {}", e);
            fail("PIL: set-up failed")
        }
    };
    let built = board::<T, PIL_BINS, PIL_LINES>(
        params,
        LoopConfig::new(window, detector),
        vb0,
        identity(board_name, numeric),
    );
    let (mut core, mut handler): (
        Core<T, PIL_BINS, PIL_LINES>,
        Handler<T, PIL_BINS, PIL_LINES>,
    ) = match built {
        // The microscope is the host's: its spectrum is whatever the host
        // says, so the board arms only after a SetParams pushed the model.
        Ok((core, handler)) => (core, handler.require_model()),
        Err(e) => {
            defmt::error!(
                "PIL: power-up parameters rejected: {}",
                defmt::Debug2Format(&e)
            );
            fail("PIL: set-up failed")
        }
    };
    let uart = Uart::uart0();
    uart.init(mps2::UART_BAUDDIV_115200, true);
    // PRIMASK stays set from here on: the receive interrupt only wakes `wfi`.
    cortex_m::interrupt::disable();
    // SAFETY: unmasking cannot break a critical section: PRIMASK is set and
    // never cleared, so the interrupt is never taken.
    unsafe { NVIC::unmask(Uart0Rx) };
    defmt::info!(
        "{=str} ({=str}): processor-in-the-loop board on UART0, {=u32} bins, {=u32} lines; core {=u32} B, handler {=u32} B (on the stack); waits for the host's SetParams",
        board_name,
        numeric,
        PIL_BINS as u32,
        PIL_LINES as u32,
        ::core::mem::size_of::<Core<T, PIL_BINS, PIL_LINES>>() as u32,
        ::core::mem::size_of::<Handler<T, PIL_BINS, PIL_LINES>>() as u32
    );
    let mut send = |frame: &[u8]| {
        uart.write(frame);
        true
    };
    // The link loop every firmware board runs (sqdm-hal's `serve`): the
    // received bytes into the handler, the answers and events out.
    let mut core = &mut core;
    loop {
        // Clear first, then read until empty: a byte that arrives after
        // the last read raises the (now low) interrupt line again and
        // wakes the `wfi` below, so none is slept through.
        uart.clear_rx_interrupt();
        NVIC::unpend(Uart0Rx);
        let read = |buf: &mut [u8]| {
            let mut n = 0;
            for slot in buf.iter_mut() {
                match uart.try_read() {
                    Some(b) => {
                        *slot = b;
                        n += 1;
                    }
                    None => break,
                }
            }
            n
        };
        let served = serve(&mut handler, &mut core, read, &mut send);
        if served.received == 0 {
            cortex_m::asm::wfi();
        }
    }
}
