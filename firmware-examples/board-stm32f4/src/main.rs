//! sqdm on a real STM32F407 board (e.g. STM32F4DISCOVERY with the converter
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
//! * TIM2 interrupts every Ts = 5 ms and runs sqdm-hal's board `Core::tick`
//!   (the `SampleLoop`, line recorder, telemetry, sweep) on the converter
//!   front end; the overrun deadline is the TIM2 interrupt pending again at
//!   the end of the tick. The DWT cycle counter times every tick (the
//!   silicon number behind the README's estimate).
//! * `main` logs a status line once per second over defmt-RTT and sleeps.
//!
//! **The loop stays unarmed (Idle) until a fitted spectrum model has been
//! pushed.** The controller is sqdm's tracker (`BoardParams::tracker`),
//! built by sqdm-hal's `board` with `Handler::require_model`: the tracker
//! removes the background, and the paper's Tab. I, the only model the
//! firmware has, is not this instrument's background. The board refuses
//! `Arm`/`Start` until the host sends a `SetParams` with the spectrum it
//! fitted from its own sweep. This firmware has no link yet (a later issue
//! serves the protocol over USART2), so it never resumes the loop: each
//! tick reads the inputs (pass detection keeps running), writes nothing,
//! and the DAC stays at 0 V (without a model there is no operating point
//! to move to). It says so in its log.
#![no_std]
#![no_main]

use core::cell::RefCell;
use core::sync::atomic::{AtomicU32, Ordering};

use cortex_m::peripheral::{DWT, NVIC};
use cortex_m_rt::entry;
use critical_section::Mutex;
use defmt_rtt as _;
use embedded_hal_bus::spi::{ExclusiveDevice, NoDelay};
use panic_probe as _;
use stm32f4xx_hal::gpio::{Output, PushPull, PA4, PB12};
use stm32f4xx_hal::pac::{self, interrupt, Interrupt, SPI1, SPI2, TIM2};
use stm32f4xx_hal::prelude::*;
use stm32f4xx_hal::rcc::Config;
use stm32f4xx_hal::spi::{Mode, Phase, Polarity, Spi};
use stm32f4xx_hal::timer::{CounterHz, Event, Flag};

use fw_common::config::{self, FF_BINS, TS_US};
use fw_common::geometry::LINE_ANGSTROM;
use sqdm_hal::drivers::ad5791::{Ad5791, Ad5791Bias, Ad5791Config};
use sqdm_hal::drivers::ads8688::{
    Ads8688, Ads8688Config, Ads8688Inputs, Channel, InputChannels, InputRange,
};
use sqdm_hal::frontend::{
    AxisCalibration, BiasRange, DeltaFCalibration, FrontEnd, LineDetector, PositionCalibration,
};
use sqdm_hal::protocol::{
    board, BoardParams, Capabilities, Core, Identity, MAGIC, PROTOCOL_VERSION, SWEEP_CAPACITY,
    TELEMETRY_RING,
};
use sqdm_hal::sample_loop::{LoopConfig, TickReport};

/// Core clock, Hz.
const HCLK_HZ: u32 = 168_000_000;
/// Sample rate, Hz (Ts = 5 ms).
const SAMPLE_HZ: u32 = 1_000_000 / TS_US;
/// Completed lines the board's recorder keeps.
const BOARD_LINES: usize = 4;
/// The bias the DAC is set to at power-up, V: no model, no operating point.
const VB_POWER_UP: f32 = 0.0;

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

/// Everything the TIM2 handler owns.
struct Shared {
    core: BoardCore,
    fe: Board,
    timer: CounterHz<TIM2>,
    last: Option<TickReport>,
}

static SHARED: Mutex<RefCell<Option<Shared>>> = Mutex::new(RefCell::new(None));
/// Longest tick in core cycles (DWT), and the latest.
static MAX_CYCLES: AtomicU32 = AtomicU32::new(0);
static LAST_CYCLES: AtomicU32 = AtomicU32::new(0);
/// Ticks run (single writer: TIM2).
static TICKS: AtomicU32 = AtomicU32::new(0);

defmt::timestamp!("{=u32:us}", TICKS.load(Ordering::Relaxed) * TS_US);

#[interrupt]
fn TIM2() {
    let start = DWT::cycle_count();
    critical_section::with(|cs| {
        let mut guard = SHARED.borrow_ref_mut(cs);
        let Some(s) = guard.as_mut() else { return };
        s.timer.clear_flags(Flag::Update);
        // Overrun: the next update already pending at the end of the tick.
        let mut late = || NVIC::is_pending(Interrupt::TIM2);
        s.last = Some(s.core.tick(&mut s.fe, &mut late));
    });
    let cycles = DWT::cycle_count().wrapping_sub(start);
    LAST_CYCLES.store(cycles, Ordering::Relaxed);
    if cycles > MAX_CYCLES.load(Ordering::Relaxed) {
        MAX_CYCLES.store(cycles, Ordering::Relaxed);
    }
    TICKS.store(
        TICKS.load(Ordering::Relaxed).wrapping_add(1),
        Ordering::Relaxed,
    );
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
    let identity = Identity {
        magic: MAGIC,
        protocol: PROTOCOL_VERSION,
        firmware: heapless::String::try_from("sqdm-board").unwrap_or_default(),
        version: [0, 1, 0],
        board: heapless::String::try_from("stm32f407").unwrap_or_default(),
        capabilities: Capabilities::SWEEP | Capabilities::TELEMETRY | Capabilities::LINES,
        bins: FF_BINS as u16,
        lines: BOARD_LINES as u16,
        telemetry: TELEMETRY_RING as u16,
        sweep_points: SWEEP_CAPACITY as u16,
        numeric: heapless::String::try_from("f32").unwrap_or_default(),
    };
    // Idle at VB_POWER_UP; the handler refuses Arm/Start until a SetParams
    // pushes a model. Nothing here ever resumes the loop.
    let Ok((core, handler)) = board::<f32, FF_BINS, BOARD_LINES>(
        params,
        LoopConfig::new(window, detector),
        vb0,
        identity,
    ) else {
        halt("controller parameters")
    };
    let handler = handler.require_model();

    // TIM2 (APB1 timer clock 84 MHz) at the sample rate.
    let mut timer = dp.TIM2.counter_hz(&mut rcc);
    if timer.start(SAMPLE_HZ.Hz()).is_err() {
        halt("TIM2 period");
    }
    timer.listen(Event::Update);
    critical_section::with(|cs| {
        SHARED.borrow_ref_mut(cs).replace(Shared {
            core,
            fe,
            timer,
            last: None,
        });
    });
    defmt::info!(
        "board-stm32f4: {=u32} MHz, Ts = {=u32} us, DAC at {=f32} V; {}",
        HCLK_HZ / 1_000_000,
        TS_US,
        vb0,
        params.controller
    );
    defmt::warn!(
        "loop Idle, unarmed: waiting for a pushed spectrum model (model required: {=bool}). The {=str} removes the spectrum's background, and the paper's Tab. I is no background for a real instrument: the host must fit this instrument's sweep and push it (SetParams). No link yet (the protocol over USART2 comes later), so the loop stays Idle.",
        handler.model_required(),
        params.controller.law()
    );
    // SAFETY: the handler's state is in place; unmasking cannot break a
    // critical section (none is active here).
    unsafe { NVIC::unmask(Interrupt::TIM2) };

    let mut logged = 0u32;
    loop {
        cortex_m::asm::wfi();
        let ticks = TICKS.load(Ordering::Relaxed);
        if ticks.wrapping_sub(logged) >= SAMPLE_HZ {
            logged = ticks;
            let last = critical_section::with(|cs| {
                SHARED
                    .borrow_ref(cs)
                    .as_ref()
                    .map(|s| (s.last, *s.core.sample_loop().counters()))
            });
            if let Some((Some(r), counters)) = last {
                defmt::info!(
                    "Vb {=f32} V, df {=f32} Hz, x {=f32} A, mode {}; tick {=u32} cycles (max {=u32}); {}",
                    r.vb,
                    r.delta_f,
                    r.x,
                    r.mode,
                    LAST_CYCLES.load(Ordering::Relaxed),
                    MAX_CYCLES.load(Ordering::Relaxed),
                    counters
                );
            }
        }
    }
}
