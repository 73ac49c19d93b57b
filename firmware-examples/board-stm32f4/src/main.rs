//! sqdm on a real STM32F407 board (STM32F407G-DISC1 with the converter
//! boards wired to its headers): **build-only** on the dev/CI machines — it
//! needs the hardware and a probe (probe-rs), neither of which exists there.
//!
//! * Clocks: HSE 8 MHz → SYSCLK = HCLK = 168 MHz, APB1 42 MHz, APB2 84 MHz
//!   (stm32f4xx-hal).
//! * Bias DAC: AD5791 (sqdm-hal `Ad5791Bias`, ±10 V references) on SPI1,
//!   mode 1, 21 MHz: PA5 SCK, PA6 MISO (SDO), PA7 MOSI (SDIN), PA4 `SYNC`;
//!   `LDAC` tied low, `CLR`/`RESET` high.
//! * ADC: ADS8688 (sqdm-hal `Ads8688Inputs`, internal 4.096 V reference,
//!   ±10.24 V on every channel) on SPI2, mode 1, 10.5 MHz: PB13 SCK, PB14
//!   MISO, PB15 MOSI, PB12 `CS`. CH0 = PLL Δf output, CH1/CH2 = scan
//!   monitor x/y.
//! * Each `SpiDevice` is an embedded-hal-bus `ExclusiveDevice` (the HAL's
//!   `SpiBus` + a GPIO chip select): one device per bus, no sharing.
//! * **Link**: sqdm-hal's wire protocol on USART2 (PA2 TX, PA3 RX, AF7,
//!   115 200 Bd 8N1), the ST-LINK/V2-A's virtual COM port on the
//!   STM32F407G-DISC1 once its two VCP lines are wired to PA2/PA3 (see the
//!   firmware README), so `sqdm ctl --port /dev/ttyACM0 …` and `sqdm
//!   console --port /dev/ttyACM0` talk to it as to the emulated board.
//!   The board is sqdm-hal's `Core` + `Handler` (`board(..)`), served by
//!   sqdm-hal's `protocol::serve`, the link loop the PIL boards run too.
//!
//! Contexts (priorities: USART2 above TIM2 above thread mode):
//!
//! ```text
//! USART2 (RXNE)   every byte → RxRing (1 KiB; full: drop + count; never waits)
//! TIM2 (every Ts) take the core (critical section, a pointer), Core::tick on the
//!                 converter front end with interrupts enabled, DWT cycles of the
//!                 tick → Core::record_tick_cycles, put the core back
//! thread          serve: ≤ 64 bytes from the ring → Handler (decode, validate with
//!                 sqdm-core outside any lock, answer) → events; the core locked only
//!                 in the handler's short sections (copy a status, swap a validated
//!                 controller, pop telemetry); frames sent blocking (thread mode
//!                 only); sleeps in `wfi` when idle
//! ```
//!
//! The tick runs outside a critical section so that a received byte is
//! taken within a few µs even during the longest tick (at 115 200 Bd the
//! USART holds one byte for 87 µs; a tick at a pass turn is estimated at
//! 60–90 µs). The thread cannot observe the core taken: TIM2 preempts it
//! and puts the core back before thread mode resumes.
//!
//! **The loop stays unarmed (Idle, DAC at 0 V) until a fitted spectrum
//! model has been pushed.** The controller is sqdm's tracker
//! (`BoardParams::tracker`), built by sqdm-hal's `board` with
//! `Handler::require_model`: the tracker removes the background, and the
//! paper's Tab. I, the only model the firmware has, is not this
//! instrument's background. The board refuses `Arm`/`Start` until the host
//! sends a `SetParams` with the spectrum it fitted from its own sweep
//! (`sqdm ctl sweep`, `sqdm tune`, `sqdm ctl set …`); until then each tick
//! reads the inputs (pass detection keeps running) and writes nothing.
//!
//! **Measured here**: nothing on silicon (no board). The worst-case tick
//! in core cycles is measured by the firmware itself (DWT `CYCCNT` around
//! the tick in TIM2) and reported in `status` as `tick_cycles_max`; QEMU
//! models neither this chip nor the DWT, so that number exists only on a
//! board.
#![no_std]
#![no_main]
// The only `unsafe` is unmasking interrupts and setting their priorities
// (`enable_interrupts`, with its reasons); everything else is safe code.
#![deny(unsafe_code)]

use core::cell::{Cell, RefCell};
use core::sync::atomic::{AtomicU32, Ordering};

use cortex_m::peripheral::{DWT, NVIC};
use cortex_m_rt::entry;
use critical_section::Mutex;
use defmt_rtt as _;
use embedded_hal_bus::spi::{ExclusiveDevice, NoDelay};
use embedded_hal_nb::serial::{Read, Write};
use panic_probe as _;
use stm32f4xx_hal::gpio::{Output, PushPull, PA4, PB12};
use stm32f4xx_hal::pac::{self, interrupt, Interrupt, SPI1, SPI2, TIM2, USART2};
use stm32f4xx_hal::prelude::*;
use stm32f4xx_hal::rcc::Config;
use stm32f4xx_hal::serial::{self, Rx, RxListen};
use stm32f4xx_hal::spi::{Mode, Phase, Polarity, Spi};
use stm32f4xx_hal::timer::{CounterUs, Event, Flag};

use fw_common::config::{self, FF_BINS, TS_US};
use fw_common::geometry::LINE_ANGSTROM;
use sqdm_hal::drivers::ad5791::{Ad5791, Ad5791Bias, Ad5791Config};
use sqdm_hal::drivers::ads8688::{
    Ads8688, Ads8688Config, Ads8688Inputs, Channel, InputChannels, InputRange,
};
use sqdm_hal::frontend::{
    AxisCalibration, BiasRange, DeltaFCalibration, FrontEnd, LineDetector, PositionCalibration,
};
use sqdm_hal::protocol::{board, serve, BoardParams, Capabilities, Core, Identity, Lock, RxRing};
use sqdm_hal::sample_loop::{LoopConfig, TickReport};

/// Core clock, Hz.
const HCLK_HZ: u32 = 168_000_000;
/// Sample rate at power-up, Hz (Ts = 5 ms; a `SetParams` may change Ts
/// while the loop is stopped, and the timer follows).
const SAMPLE_HZ: u32 = 1_000_000 / TS_US;
/// Link baud rate (the ST-LINK/V2-A's VCP and `sqdm ctl`'s default).
const BAUD: u32 = 115_200;
/// Completed lines the board's recorder keeps.
const BOARD_LINES: usize = 4;
/// Received bytes buffered between the USART2 interrupt and the link: two
/// largest frames (a `SetParams` and the next request while the link
/// thread is still sending a telemetry frame, 38 ms at 115 200 Bd).
const RX_RING: usize = 1024;
/// The bias the DAC is set to at power-up, V: no model, no operating point.
const VB_POWER_UP: f32 = 0.0;
/// NVIC priorities (upper four bits on the STM32F4; lower is more urgent):
/// the receive interrupt preempts the sample tick, so no byte waits for
/// a tick.
const PRIO_USART2: u8 = 0x40;
const PRIO_TIM2: u8 = 0x80;

/// SPI mode 1 (CPOL = 0, CPHA = 1), what both converters use.
const MODE_1: Mode = Mode {
    polarity: Polarity::IdleLow,
    phase: Phase::CaptureOnSecondTransition,
};

type DacSpi = ExclusiveDevice<Spi<SPI1>, PA4<Output<PushPull>>, NoDelay>;
type AdcSpi = ExclusiveDevice<Spi<SPI2>, PB12<Output<PushPull>>, NoDelay>;
/// The board's analog front end: ADS8688 inputs, AD5791 bias.
type Board = FrontEnd<Ads8688Inputs<AdcSpi>, Ad5791Bias<DacSpi>>;

/// The board's loop side (sqdm-hal): sample loop, lines, telemetry, sweep.
type BoardCore = Core<f32, FF_BINS, BOARD_LINES>;

/// What the TIM2 handler works on; the link reaches the core through
/// [`CoreLock`].
struct Shared {
    core: BoardCore,
    fe: Board,
    timer: CounterUs<TIM2>,
    /// The sample period the timer runs, µs.
    ts_us: u32,
    last: Option<TickReport>,
}

/// The shared state, lent out as a pointer: TIM2 takes it for its tick
/// (inside a critical section only for the take and the return), the
/// link borrows it inside one short critical section per access.
static SHARED: Mutex<Cell<Option<&'static mut Shared>>> = Mutex::new(Cell::new(None));

/// USART2's receiver and the bytes it received, owned by its interrupt
/// and drained by the link.
struct Receiver {
    rx: Rx<USART2>,
    ring: RxRing<RX_RING>,
}

static RECEIVER: Mutex<RefCell<Option<Receiver>>> = Mutex::new(RefCell::new(None));
/// Longest tick in core cycles (DWT), and the latest, for the log.
static MAX_CYCLES: AtomicU32 = AtomicU32::new(0);
static LAST_CYCLES: AtomicU32 = AtomicU32::new(0);
/// Ticks run (single writer: TIM2).
static TICKS: AtomicU32 = AtomicU32::new(0);

defmt::timestamp!(
    "{=u32:us}",
    TICKS.load(Ordering::Relaxed).wrapping_mul(TS_US)
);

#[interrupt]
fn TIM2() {
    let start = DWT::cycle_count();
    let Some(s) = critical_section::with(|cs| SHARED.borrow(cs).take()) else {
        return;
    };
    // Interrupts stay enabled from here: USART2 may preempt the tick.
    s.timer.clear_flags(Flag::Update);
    // Overrun: the next update already pending at the end of the tick.
    let mut late = || NVIC::is_pending(Interrupt::TIM2);
    s.last = Some(s.core.tick(&mut s.fe, &mut late));
    let cycles = DWT::cycle_count().wrapping_sub(start);
    s.core.record_tick_cycles(cycles);
    critical_section::with(|cs| SHARED.borrow(cs).set(Some(s)));
    LAST_CYCLES.store(cycles, Ordering::Relaxed);
    MAX_CYCLES.fetch_max(cycles, Ordering::Relaxed);
    TICKS.fetch_add(1, Ordering::Relaxed);
}

#[interrupt]
fn USART2() {
    critical_section::with(|cs| {
        let mut guard = RECEIVER.borrow_ref_mut(cs);
        let Some(r) = guard.as_mut() else { return };
        // Bounded: at most a few bytes can be pending (DR + an error).
        for _ in 0..4 {
            match r.rx.read() {
                Ok(b) => {
                    r.ring.push(b);
                }
                // Overrun, noise, framing: the byte is lost (the HAL read
                // DR to clear the flag). Count it; the frame fails its CRC.
                Err(nb::Error::Other(_)) => r.ring.count_drop(),
                Err(nb::Error::WouldBlock) => break,
            }
        }
    });
}

/// `f` on the shared state, in a critical section (keep `f` short: the
/// tick and the receiver wait for it).
fn with_shared<R>(f: impl FnOnce(&mut Shared) -> R) -> Option<R> {
    critical_section::with(|cs| {
        let cell = SHARED.borrow(cs);
        let s = cell.take()?;
        let r = f(s);
        cell.set(Some(s));
        Some(r)
    })
}

/// The link's access to the core (sqdm-hal's [`Lock`]): one critical
/// section per access.
struct CoreLock;

impl Lock<BoardCore> for CoreLock {
    fn with<R>(&mut self, f: impl FnOnce(&mut BoardCore) -> R) -> R {
        let mut f = Some(f);
        loop {
            let r = with_shared(|s| f.take().map(|f| f(&mut s.core))).flatten();
            if let Some(r) = r {
                return r;
            }
            // Not reached: the link runs only after the state is in place,
            // and TIM2 returns it before thread mode resumes.
            cortex_m::asm::nop();
        }
    }
}

/// Unmasks TIM2 and USART2 with USART2 preempting TIM2.
#[allow(unsafe_code)]
fn enable_interrupts(nvic: &mut NVIC) {
    // SAFETY: no priority-based critical section (BASEPRI) is used
    // anywhere, every critical section masks all interrupts (PRIMASK), so
    // priorities cannot break one. Unmasking is sound because the state
    // both handlers use is in place (they also tolerate its absence), and
    // no critical section is active here.
    unsafe {
        nvic.set_priority(Interrupt::USART2, PRIO_USART2);
        nvic.set_priority(Interrupt::TIM2, PRIO_TIM2);
        NVIC::unmask(Interrupt::USART2);
        NVIC::unmask(Interrupt::TIM2);
    }
}

/// Logs why set-up stopped and parks the core (the DAC keeps whatever it
/// holds: its power-on clear code, or the initial bias if already written).
fn halt(why: &str) -> ! {
    defmt::error!("set-up failed: {=str}; halted", why);
    loop {
        cortex_m::asm::wfi();
    }
}

#[entry]
fn main() -> ! {
    // The shared state's home: cortex-m-rt hands `#[entry]`'s statics out
    // as `&'static mut`, so the TIM2 handler and the link can pass a
    // pointer to it around instead of copying ~17 KB per tick.
    static mut STATE: Option<Shared> = None;

    let (Some(dp), Some(mut cp)) = (pac::Peripherals::take(), cortex_m::Peripherals::take()) else {
        halt("peripherals already taken")
    };
    let mut rcc = dp.RCC.freeze(
        Config::hse(8.MHz())
            .sysclk(HCLK_HZ.Hz())
            .pclk1(42.MHz())
            .pclk2(84.MHz()),
    );
    cp.DCB.enable_trace();
    cp.DWT.enable_cycle_counter();

    let gpioa = dp.GPIOA.split(&mut rcc);
    let gpiob = dp.GPIOB.split(&mut rcc);

    // AD5791 on SPI1 (APB2 84 MHz / 4 = 21 MHz; writes only at speed).
    let dac_bus = Spi::new(
        dp.SPI1,
        (
            Some(gpioa.pa5.into_alternate()),
            Some(gpioa.pa6.into_alternate()),
            Some(gpioa.pa7.into_alternate()),
        ),
        MODE_1,
        21.MHz(),
        &mut rcc,
    );
    // Chip selects are push-pull GPIOs: setting them cannot fail (Infallible).
    let Ok(dac_dev) = ExclusiveDevice::new_no_delay(dac_bus, gpioa.pa4.into_push_pull_output());
    // ADS8688 on SPI2 (APB1 42 MHz / 4 = 10.5 MHz ≤ 17 MHz).
    let adc_bus = Spi::new(
        dp.SPI2,
        (
            Some(gpiob.pb13.into_alternate()),
            Some(gpiob.pb14.into_alternate()),
            Some(gpiob.pb15.into_alternate()),
        ),
        MODE_1,
        10500.kHz(),
        &mut rcc,
    );
    let Ok(adc_dev) = ExclusiveDevice::new_no_delay(adc_bus, gpiob.pb12.into_push_pull_output());

    // The link: USART2 on PA2 (TX) / PA3 (RX), AF7, 8N1.
    let Ok(link) = dp.USART2.serial::<u8>(
        (gpioa.pa2.into_alternate(), gpioa.pa3.into_alternate()),
        serial::Config::default().baudrate(BAUD.bps()),
        &mut rcc,
    ) else {
        halt("USART2 baud rate")
    };
    let (mut tx, mut rx) = link.split();
    rx.listen();

    // The controller: sqdm's tracker, validated outside any interrupt. Its
    // model is Tab. I until the host pushes a fitted one (see the crate docs).
    let mut params = BoardParams::tracker(config::DIP, LINE_ANGSTROM, FF_BINS as u16);
    params.controller.limits.vb_min = config::BIAS_LIMITS_V.0;
    params.controller.limits.vb_max = config::BIAS_LIMITS_V.1;
    let vb0 = VB_POWER_UP;

    // Converters.
    let Ok(dac_config) = Ad5791Config::board() else {
        halt("AD5791 references")
    };
    let (lo, hi) = config::BIAS_LIMITS_V;
    let Ok(window) = BiasRange::new(lo, hi, dac_config.scale()) else {
        halt("bias window")
    };
    let Ok(mut bias) = Ad5791Bias::new(Ad5791::new(dac_dev, dac_config), window) else {
        halt("bias window vs DAC span")
    };
    if bias.init(vb0).is_err() {
        halt("AD5791 init");
    }
    let Ok(adc_config) = Ads8688Config::with_internal_reference([InputRange::PlusMinus2_5Vref; 8])
    else {
        halt("ADS8688 ranges")
    };
    let mut adc = Ads8688::new(adc_dev, adc_config);
    if adc.init().is_err() || adc.verify_ranges().is_err() {
        halt("ADS8688 init");
    }
    let (Ok(df_cal), Ok(axis)) = (
        DeltaFCalibration::new(config::DELTA_F_HZ_PER_VOLT, 0.0),
        AxisCalibration::new(config::POSITION_ANGSTROM_PER_VOLT, 0.0),
    ) else {
        halt("calibrations")
    };
    let channels = InputChannels {
        delta_f: Channel::Ch0,
        x: Channel::Ch1,
        y: Channel::Ch2,
    };
    let inputs = Ads8688Inputs::new(adc, channels, df_cal, PositionCalibration::new(axis, axis));
    let fe = FrontEnd::new(inputs, bias);

    let Ok(detector) = LineDetector::new(config::LINE_HYSTERESIS_ANGSTROM) else {
        halt("line detector")
    };
    let identity = Identity::of_board::<FF_BINS, BOARD_LINES>(
        "sqdm-board",
        [0, 2, 0],
        "stm32f407",
        Capabilities::SWEEP | Capabilities::TELEMETRY | Capabilities::LINES,
        "f32",
    );
    // Idle at VB_POWER_UP; the handler refuses Arm/Start until a SetParams
    // pushes a model.
    let Ok((core, handler)) = board::<f32, FF_BINS, BOARD_LINES>(
        params,
        LoopConfig::new(window, detector),
        vb0,
        identity,
    ) else {
        halt("controller parameters")
    };
    let mut handler = handler.require_model();

    // TIM2 (APB1 timer clock 84 MHz) at the sample rate.
    let mut timer = dp.TIM2.counter_us(&mut rcc);
    if timer.start(TS_US.micros()).is_err() {
        halt("TIM2 period");
    }
    timer.listen(Event::Update);
    let state: &'static mut Shared = STATE.insert(Shared {
        core,
        fe,
        timer,
        ts_us: TS_US,
        last: None,
    });
    critical_section::with(|cs| {
        SHARED.borrow(cs).set(Some(state));
        RECEIVER.borrow_ref_mut(cs).replace(Receiver {
            rx,
            ring: RxRing::new(),
        });
    });
    defmt::info!(
        "board-stm32f4: {=u32} MHz, Ts = {=u32} us, link USART2 {=u32} Bd, DAC at {=f32} V; {}",
        HCLK_HZ / 1_000_000,
        TS_US,
        BAUD,
        vb0,
        params.controller
    );
    defmt::warn!(
        "loop Idle, unarmed: waiting for a pushed spectrum model (model required: {=bool}). The {=str} removes the spectrum's background, and the paper's Tab. I is no background for a real instrument: fit this instrument's sweep on the host and push it (SetParams).",
        handler.model_required(),
        params.controller.law()
    );
    enable_interrupts(&mut cp.NVIC);

    // Frames go out byte by byte, blocking in thread mode only (the tick
    // and the receiver preempt it); the USART cannot fail to send.
    let mut send = |frame: &[u8]| frame.iter().all(|&b| nb::block!(tx.write(b)).is_ok());
    let pop = |buf: &mut [u8]| {
        critical_section::with(|cs| {
            RECEIVER
                .borrow_ref_mut(cs)
                .as_mut()
                .map_or(0, |r| r.ring.pop_into(buf))
        })
    };
    let mut lock = CoreLock;
    let mut logged = 0u32;
    loop {
        let served = serve(&mut handler, &mut lock, pop, &mut send);
        follow_sample_period();
        if served.idle() {
            // Sleep until the next interrupt (a byte or the next tick). The
            // ring is checked with interrupts masked: a byte that arrives
            // after the check still wakes `wfi` (it wakes on a pending
            // interrupt even under PRIMASK), and is handled right after.
            critical_section::with(|cs| {
                let empty = RECEIVER
                    .borrow_ref(cs)
                    .as_ref()
                    .is_none_or(|r| r.ring.is_empty());
                if empty {
                    cortex_m::asm::wfi();
                }
            });
        }
        let ticks = TICKS.load(Ordering::Relaxed);
        if ticks.wrapping_sub(logged) >= SAMPLE_HZ {
            logged = ticks;
            log_status(&handler.link_counters());
        }
    }
}

/// After a `SetParams` that changed Ts (only accepted while the loop is
/// stopped), the timer follows: the loop's Ts and the timer's are one.
fn follow_sample_period() {
    let _ = with_shared(|s| {
        let ts_us = libm::roundf(s.core.ts() * 1e6) as u32;
        if ts_us != s.ts_us && ts_us > 0 && s.timer.start(ts_us.micros()).is_ok() {
            s.ts_us = ts_us;
        }
    });
}

/// Once per second over defmt-RTT: the last tick, its cycles, the
/// counters, the link.
fn log_status(link: &sqdm_hal::protocol::LinkCounters) {
    let last = with_shared(|s| (s.last, *s.core.sample_loop().counters(), s.ts_us));
    let (rx_queued, rx_dropped) = critical_section::with(|cs| {
        RECEIVER
            .borrow_ref(cs)
            .as_ref()
            .map_or((0, 0), |r| (r.ring.len(), r.ring.dropped()))
    });
    if let Some((Some(r), counters, ts_us)) = last {
        defmt::info!(
            "Vb {=f32} V, df {=f32} Hz, x {=f32} A, mode {}, Ts {=u32} us; tick {=u32} cycles (max {=u32}); {}; link {}, rx queued {=usize} dropped {=u32}",
            r.vb,
            r.delta_f,
            r.x,
            r.mode,
            ts_us,
            LAST_CYCLES.load(Ordering::Relaxed),
            MAX_CYCLES.load(Ordering::Relaxed),
            counters,
            link,
            rx_queued,
            rx_dropped
        );
    }
}
