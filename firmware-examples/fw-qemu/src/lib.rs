//! The sqdm QEMU firmware application, shared by the MPS2 images
//! (`qemu-mps2-an386`: f32 on the FPU; `qemu-mps2-an385`: ARMv6-M code).
//!
//! A binary provides only what must live in it — the `#[entry]`, the
//! `#[exception] SysTick` and a `static` [`LoopCell`] for its number type —
//! and calls [`run`] and [`on_systick`]. Which parameter set runs is
//! [`VARIANT`], chosen here once for every image by this crate's features
//! (`broken-params`, `broken-sign`; the binaries forward them):
//!
//! * [`run`] builds the emulated measurement ([`fw_common::emulation::ScanLoop`]:
//!   sqdm-hal's `SampleLoop` with sqdm-core's 2DOF controller, on sqdm-hal's
//!   `PlantFrontEnd`), rejects a bad parameter set as a *failed run*
//!   (exit 1, no panic), starts SysTick at Ts = 5 ms, logs each finished
//!   line, and at the end evaluates the self-check and leaves QEMU through
//!   semihosting (exit 0 pass / 1 fail).
//! * [`on_systick`] runs one sample ([`sample_tick`]) per SysTick, with the
//!   SysTick pending bit as the sample loop's overrun deadline, and times
//!   its phases with the SysTick counter (see [`SystProbe`]).
//!
//! Logging is defmt over semihosting; the log timestamp is the control-loop
//! time (samples × Ts).
//!
//! [`pil`] is the other application: the processor-in-the-loop board, whose
//! microscope is on the host at the other end of UART0.
#![no_std]
#![deny(missing_docs)]

pub mod pil;

/// The ARMv6-M image's pass-turn budget ([`fw_common::config::ARMV6M_TURN_BINS_PER_SAMPLE`]).
pub use fw_common::config::ARMV6M_TURN_BINS_PER_SAMPLE;

use core::cell::RefCell;
use core::sync::atomic::{AtomicBool, AtomicU32, Ordering};

use cortex_m::peripheral::{syst::SystClkSource, SCB, SYST};
use cortex_m_semihosting::debug;
use critical_section::Mutex;
use defmt::Format;

use fw_common::config::{self, Variant, TS_US};
use fw_common::emulation::{Phase, Probe, ScanLoop};
use fw_common::geometry::{LINES, PIXELS, TOTAL_SAMPLES, V0_NEG};
use fw_common::map;
use fw_common::mps2;
use fw_common::selfcheck::{evaluate, map_error, RunRecord, BOUNDS};
use sqdm_core::{Feedback, Real};
use sqdm_hal::drivers::ad5791::Ad5791Config;
use sqdm_hal::sample_loop::{Deadline, Events, TickReport};

/// The parameter set of this build: [`Variant::Nominal`], or with feature
/// `broken-params` [`Variant::PllModelTooSlow`] (accepted, unstable: the
/// image check must fail), or with `broken-sign` [`Variant::OuterSlope`]
/// (rejected by `TwoDof::new`: a failed run, not a panic).
#[cfg(not(any(feature = "broken-params", feature = "broken-sign")))]
pub const VARIANT: Variant = Variant::Nominal;
/// The parameter set of this build (see the nominal build's docs).
#[cfg(feature = "broken-params")]
pub const VARIANT: Variant = Variant::PllModelTooSlow;
/// The parameter set of this build (see the nominal build's docs).
#[cfg(all(feature = "broken-sign", not(feature = "broken-params")))]
pub const VARIANT: Variant = Variant::OuterSlope;

/// SysTick reload for Ts at the 25 MHz core clock (124 999).
pub const RELOAD: u32 = mps2::systick_reload(TS_US);

/// Nominal guest instructions per SysTick count under `-icount shift=4`:
/// one instruction advances virtual time by 2⁴ ns, one count is 40 ns.
pub const INSTRUCTIONS_PER_COUNT: f32 = 2.5;

/// Samples run. Single writer (SysTick), so plain load/store suffice
/// (ARMv6-M has no atomic read-modify-write).
static TICKS: AtomicU32 = AtomicU32::new(0);
/// Lines of the raster completed (set by SysTick, logged by `run`).
static LINES_DONE: AtomicU32 = AtomicU32::new(0);
/// The raster is complete and SysTick stopped.
static DONE: AtomicBool = AtomicBool::new(false);

// Log timestamps are virtual control-loop time: samples × Ts.
defmt::timestamp!("{=u32:us}", TICKS.load(Ordering::Relaxed) * TS_US);

/// Number of [`Phase`]s.
const PHASES: usize = 3;

/// Per-phase timing of [`sample_tick`], in SysTick counts (25 MHz virtual
/// clock; × [`INSTRUCTIONS_PER_COUNT`] = guest instructions under icount).
#[derive(Clone, Copy, Debug, Default, Format)]
pub struct TickTiming {
    /// Longest time in each [`Phase`] (Loop, FrontEnd, Record) per sample.
    pub max: [u32; PHASES],
    /// Sum of each phase over all samples (for the mean).
    pub sum: [u32; PHASES],
    /// Longest whole [`sample_tick`].
    pub max_total: u32,
    /// Longest Loop phase in a sample where a pass started (`begin_pass`
    /// smooths the recorded line: the controller's worst path).
    pub max_loop_at_turn: u32,
    /// Longest Loop phase in the other samples (the per-sample path).
    pub max_loop_in_pass: u32,
    /// Samples timed.
    pub n: u32,
}

impl TickTiming {
    fn add(&mut self, d: &[u32; PHASES], turn: bool) {
        let mut total = 0;
        for ((m, s), &d) in self.max.iter_mut().zip(self.sum.iter_mut()).zip(d) {
            *m = (*m).max(d);
            *s = s.saturating_add(d);
            total += d;
        }
        self.max_total = self.max_total.max(total);
        let l = d[Phase::Loop as usize];
        if turn {
            self.max_loop_at_turn = self.max_loop_at_turn.max(l);
        } else {
            self.max_loop_in_pass = self.max_loop_in_pass.max(l);
        }
        self.n += 1;
    }

    fn mean(&self, phase: usize) -> f32 {
        match self.sum.get(phase) {
            Some(&s) if self.n > 0 => s as f32 / self.n as f32,
            _ => 0.0,
        }
    }
}

/// Everything the SysTick handler owns.
pub struct Shared<T: Real> {
    lp: ScanLoop<T>,
    rec: RunRecord,
    timing: TickTiming,
}

/// The loop state of number type `T`, shared between SysTick and [`run`]
/// through a critical section. Declare one `static` per binary.
pub struct LoopCell<T: Real>(Mutex<RefCell<Option<Shared<T>>>>);

impl<T: Real> LoopCell<T> {
    /// An empty cell ([`run`] fills it before SysTick starts).
    pub const fn new() -> Self {
        Self(Mutex::new(RefCell::new(None)))
    }
}

impl<T: Real> Default for LoopCell<T> {
    fn default() -> Self {
        Self::new()
    }
}

/// A [`Probe`] reading the SysTick current value (a down-counter) at every
/// phase boundary and adding the counts since the previous read to the
/// phase. Each read costs a few instructions, included in the phases.
pub struct SystProbe {
    last: u32,
    /// Counts spent in each [`Phase`] of the current sample.
    pub deltas: [u32; PHASES],
}

impl SystProbe {
    /// Starts timing now.
    #[inline(always)]
    pub fn start() -> Self {
        Self {
            last: SYST::get_current(),
            deltas: [0; PHASES],
        }
    }
}

impl Probe for SystProbe {
    #[inline(always)]
    fn mark(&mut self, phase: Phase) {
        let now = SYST::get_current();
        if let Some(d) = self.deltas.get_mut(phase as usize) {
            // Down-counter; no reload inside a sample (no overrun).
            *d += self.last.wrapping_sub(now);
        }
        self.last = now;
    }
}

/// One sample of the emulated measurement: sqdm-hal's `SampleLoop::tick`
/// on the emulated front end, then the image. Never inlined, so that it is
/// one symbol in the disassembly (`fw_qemu::sample_tick`).
#[inline(never)]
pub fn sample_tick<T: Real>(
    lp: &mut ScanLoop<T>,
    deadline: &mut impl Deadline,
    probe: &mut impl Probe,
) -> Option<TickReport> {
    lp.tick(deadline, probe)
}

/// The SysTick handler's body: call it from `#[exception] fn SysTick()`.
pub fn on_systick<T: Real>(cell: &LoopCell<T>) {
    let k = TICKS.load(Ordering::Relaxed) + 1;
    TICKS.store(k, Ordering::Relaxed);
    critical_section::with(|cs| {
        let mut guard = cell.0.borrow_ref_mut(cs);
        let Some(s) = guard.as_mut() else { return };
        if k == 1 {
            s.rec.clk100_start = mps2::clk100hz();
        }
        let mut probe = SystProbe::start();
        // Overrun: the next SysTick already pending at the end of the tick.
        let mut late = SCB::is_pendst_pending;
        if let Some(report) = sample_tick(&mut s.lp, &mut late, &mut probe) {
            s.timing
                .add(&probe.deltas, report.events.has(Events::PASS_START));
            s.rec.ticks = k;
            LINES_DONE.store(s.lp.lines_done(), Ordering::Relaxed);
        }
        if s.lp.finished() {
            s.rec.clk100_end = mps2::clk100hz();
            // SAFETY: only the SYST enable bit is touched; `run` no longer uses SYST.
            unsafe { cortex_m::Peripherals::steal().SYST.disable_counter() };
            DONE.store(true, Ordering::Relaxed);
        }
        #[cfg(feature = "force-panic")]
        if k == TOTAL_SAMPLES / 2 {
            panic!("force-panic feature: deliberate panic at tick {}", k);
        }
        // Counts since the reload that raised this exception.
        let used = RELOAD - SYST::get_current();
        s.rec.max_tick_counts = s.rec.max_tick_counts.max(used);
    });
}

/// SysTick counts taken by 250 `nop`s (ARMv6-M: a longer block puts the
/// literal pool out of `ldr` range) (calibrates counts → instructions;
/// SysTick must be counting, its interrupt off).
#[inline(never)]
fn nop_block_counts() -> u32 {
    // Right after enabling, CVR is 0 until the first reload.
    while SYST::get_current() == 0 {}
    let a = SYST::get_current();
    // SAFETY: 250 NOPs, no memory or register effects.
    unsafe {
        core::arch::asm!(
            ".rept 250",
            "nop",
            ".endr",
            options(nomem, nostack, preserves_flags)
        )
    };
    let b = SYST::get_current();
    a.wrapping_sub(b)
}

/// A `SpiDevice` that completes every transaction at once, reading back
/// mid-scale (0x80 bytes): lets the board's converter drivers run without
/// a bus, to count their instructions.
struct MockSpi;

impl embedded_hal::spi::ErrorType for MockSpi {
    type Error = core::convert::Infallible;
}

impl embedded_hal::spi::SpiDevice for MockSpi {
    fn transaction(
        &mut self,
        operations: &mut [embedded_hal::spi::Operation<'_, u8>],
    ) -> Result<(), Self::Error> {
        use embedded_hal::spi::Operation;
        // Opaque to the optimiser, so the drivers' conversions are not
        // folded into constants.
        let v = core::hint::black_box(0x80u8);
        for op in operations {
            match op {
                Operation::Read(b) | Operation::TransferInPlace(b) => b.fill(v),
                Operation::Transfer(r, _) => r.fill(v),
                Operation::Write(_) | Operation::DelayNs(_) => {}
            }
        }
        Ok(())
    }
}

/// Iterations of [`driver_counts`].
const DRIVER_SAMPLES: u32 = 64;

/// SysTick counts of [`DRIVER_SAMPLES`] board front-end samples (the
/// sample loop's calls `read_delta_f`, `read_position`, `write_bias`) on
/// sqdm-hal's ADS8688 + AD5791 drivers over [`MockSpi`]: the drivers' code
/// (framing, code ↔ volt conversions, checks) without bus time. `None` if
/// the drivers could not be built.
#[inline(never)]
fn driver_counts() -> Option<u32> {
    use sqdm_hal::drivers::ad5791::{Ad5791, Ad5791Bias};
    use sqdm_hal::drivers::ads8688::{
        Ads8688, Ads8688Config, Ads8688Inputs, Channel, InputChannels, InputRange,
    };
    use sqdm_hal::frontend::{
        AxisCalibration, BiasOutput, BiasRange, DeltaFCalibration, DeltaFInput, FrontEnd,
        PositionCalibration, PositionInput,
    };
    let dac = Ad5791Config::board().ok()?;
    let (lo, hi) = config::BIAS_LIMITS_V;
    let window = BiasRange::new(lo, hi, dac.scale()).ok()?;
    let bias = Ad5791Bias::new(Ad5791::new(MockSpi, dac), window).ok()?;
    let adc = Ads8688Config::with_internal_reference([InputRange::PlusMinus2_5Vref; 8]).ok()?;
    let axis = AxisCalibration::new(config::POSITION_ANGSTROM_PER_VOLT, 0.0).ok()?;
    let inputs = Ads8688Inputs::new(
        Ads8688::new(MockSpi, adc),
        InputChannels {
            delta_f: Channel::Ch0,
            x: Channel::Ch1,
            y: Channel::Ch2,
        },
        DeltaFCalibration::new(config::DELTA_F_HZ_PER_VOLT, 0.0).ok()?,
        PositionCalibration::new(axis, axis),
    );
    let mut fe = FrontEnd::new(inputs, bias);
    // Prime the ADC pipeline (first read spends a selection frame).
    let _ = fe.read_delta_f();
    let _ = fe.read_position();
    let a = SYST::get_current();
    let mut v = -1.276f32;
    for _ in 0..DRIVER_SAMPLES {
        let df = core::hint::black_box(fe.read_delta_f());
        let p = core::hint::black_box(fe.read_position());
        let dv = df.map(|df| df * 1e-6).unwrap_or(f32::NAN)
            + p.map(|p| p.x_angstrom * 1e-6).unwrap_or(f32::NAN);
        v = core::hint::black_box(fe.write_bias(v + dv).unwrap_or(f32::NAN));
    }
    let b = SYST::get_current();
    // Every call must have succeeded, or the count is of an error path.
    v.is_finite().then_some(a.wrapping_sub(b))
}

fn to_instructions(counts: f32) -> f32 {
    counts * INSTRUCTIONS_PER_COUNT
}

/// µV, saturated to i16 (±32 mV) for compact logs.
fn microvolts(v: f32) -> i16 {
    let u = v * 1e6;
    if u.is_nan() {
        i16::MIN
    } else if u >= i16::MAX as f32 {
        i16::MAX
    } else if u <= i16::MIN as f32 {
        i16::MIN + 1
    } else {
        u as i16
    }
}

fn log_line<T: Real>(cell: &LoopCell<T>, j: u32) {
    let row = critical_section::with(|cs| {
        cell.0
            .borrow_ref(cs)
            .as_ref()
            .map(|s| s.lp.image_row(j as usize))
    });
    let (Some(row), Some(exp)) = (row, map::EXPECTED_VB.get(j as usize)) else {
        return;
    };
    let mut err = [0i16; PIXELS];
    let mut s2 = 0.0f32;
    for ((e, g), x) in err.iter_mut().zip(&row).zip(exp) {
        *e = microvolts(g - x);
        s2 += (g - x) * (g - x);
    }
    defmt::info!(
        "line {=u32:02}: Vb - expected (uV) = {=[?]}, rms {=f32} uV",
        j,
        err[..],
        libm::sqrtf(s2 / PIXELS as f32) * 1e6
    );
}

/// Runs the emulated measurement with [`VARIANT`] on the controller number
/// type `T` and leaves QEMU with the self-check's verdict. `board` and
/// `numeric` only label the log; `turn_bins_per_sample` is the image's
/// `FeedforwardParams::turn_bins_per_sample` (0: the whole pass turn in
/// one sample; a core too slow for that spreads it).
pub fn run<T: Real>(
    cell: &'static LoopCell<T>,
    board: &str,
    numeric: &str,
    turn_bins_per_sample: u16,
) -> ! {
    let variant = VARIANT;
    let Some(mut cp) = cortex_m::Peripherals::take() else {
        fail("core peripherals already taken")
    };
    defmt::info!(
        "{=str} ({=str}): Ts = {=u32} us, raster {=u32} x {=u32} px, {=u32} samples/px/pass, {=u32} samples = {=u32} s virtual; variant {}",
        board,
        numeric,
        TS_US,
        PIXELS as u32,
        LINES as u32,
        fw_common::geometry::DWELL,
        TOTAL_SAMPLES,
        TOTAL_SAMPLES / (1_000_000 / TS_US),
        variant
    );
    let mut params = config::controller_params(variant);
    params.feedforward.turn_bins_per_sample = turn_bins_per_sample;
    defmt::info!("controller: {}", params);
    let lp = match ScanLoop::<T>::with_params(&params) {
        Ok(lp) => lp,
        Err(e) => {
            defmt::error!("set-up rejected the parameters: {}", e);
            fail("SELF-CHECK FAIL: controller parameters rejected");
        }
    };
    let op = lp.controller().operating_point();
    defmt::info!(
        "{=str}: start bias (ControllerParams::operating_point) {=f32} V = V- + {=f32} mV",
        params.law(),
        op.bias,
        op.image.offset() * 1e3
    );
    if let Feedback::Tracker(t) = lp.controller().feedback() {
        let p = t.params();
        defmt::info!(
            "tracker: slope S = {=f32} Hz/V, bandwidth {=f32} 1/s, PLL model {=f32} 1/s, kp = bandwidth/(S*omega_PLL) = {=f32} V/Hz",
            t.slope(),
            p.bandwidth,
            p.pll_omega,
            p.bandwidth / (t.slope() * p.pll_omega)
        );
    }
    // The build-time expectation must describe this very loop: build.rs
    // computed the same operating point on the host.
    if variant == Variant::Nominal
        && (op.bias.to_bits() != map::OP_BIAS.to_bits()
            || op.image.offset().to_bits() != map::OP_OFFSET.to_bits())
    {
        defmt::error!(
            "build-time expectation is for a start bias of {=f32} V, offset {=f32} V",
            map::OP_BIAS,
            map::OP_OFFSET
        );
        fail("SELF-CHECK FAIL: firmware operating point differs from build.rs's");
    }
    defmt::info!(
        "expected image: {=u32}..{=u32} forward samples per pixel; bounds {}",
        map::SAMPLES_PER_PIXEL.0,
        map::SAMPLES_PER_PIXEL.1,
        BOUNDS
    );
    critical_section::with(|cs| {
        cell.0.borrow_ref_mut(cs).replace(Shared {
            lp,
            rec: RunRecord::default(),
            timing: TickTiming::default(),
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
    cp.SYST.enable_counter();
    let nop_counts = nop_block_counts();
    defmt::info!(
        "icount calibration: 250 nop = {=u32} SysTick counts (expect 100: {=f32} instructions/count)",
        nop_counts,
        INSTRUCTIONS_PER_COUNT
    );
    match driver_counts() {
        Some(c) => defmt::info!(
            "board front end (sqdm-hal ADS8688 + AD5791 drivers over a mock SPI, no bus time): {=f32} instructions per sample (mean of {=u32})",
            to_instructions(c as f32) / DRIVER_SAMPLES as f32,
            DRIVER_SAMPLES
        ),
        None => defmt::warn!("driver timing: drivers could not be built"),
    }
    cp.SYST.clear_current();
    cp.SYST.enable_interrupt();

    // Sleep until the raster is done, logging finished lines. Check-then-WFI
    // with PRIMASK set so the last tick cannot slip in between the check and
    // the WFI (WFI still wakes on a pending interrupt while PRIMASK masks
    // it; it runs after `enable`).
    let mut logged = 0u32;
    loop {
        cortex_m::interrupt::disable();
        let lines = LINES_DONE.load(Ordering::Relaxed);
        let done = DONE.load(Ordering::Relaxed);
        if logged < lines || done {
            // SAFETY: not inside a critical section.
            unsafe { cortex_m::interrupt::enable() };
            while logged < LINES_DONE.load(Ordering::Relaxed) {
                log_line(cell, logged);
                logged += 1;
            }
            if done {
                break;
            }
            continue;
        }
        cortex_m::asm::wfi();
        // SAFETY: as above; the pending SysTick is taken here.
        unsafe { cortex_m::interrupt::enable() };
    }

    let Some((mut rec, timing, counters, mode, faults, img)) = critical_section::with(|cs| {
        cell.0.borrow_ref(cs).as_ref().map(|s| {
            (
                s.rec,
                s.timing,
                *s.lp.counters(),
                s.lp.mode(),
                s.lp.sample_loop().state().faults(),
                s.lp.image(),
            )
        })
    }) else {
        fail("loop state missing")
    };
    rec.faults = faults.0;
    rec.holds = counters.holds;
    rec.overruns = counters.overruns;
    rec.vb = map_error(&img, &map::EXPECTED_VB);
    let mut phi = img;
    for v in phi.iter_mut().flatten() {
        *v = V0_NEG - (*v - map::OP_OFFSET);
    }
    rec.phi = map_error(&phi, &map::PHI_MEAN);

    defmt::info!(
        "Vb image - expected operating point: rms {=f32} mV, max {=f32} mV at px {}, mean {=f32} mV (bounds {=f32} / {=f32} mV)",
        rec.vb.rms * 1e3,
        rec.vb.max * 1e3,
        rec.vb.worst,
        rec.vb.mean * 1e3,
        BOUNDS.vb_rms * 1e3,
        BOUNDS.vb_max * 1e3
    );
    defmt::info!(
        "Phi* image = V0- - (Vb - offset) vs sample potential (reported, not checked: the Vb error, sign flipped): rms {=f32} mV, max {=f32} mV at px {}, mean {=f32} mV",
        rec.phi.rms * 1e3,
        rec.phi.max * 1e3,
        rec.phi.worst,
        rec.phi.mean * 1e3
    );
    defmt::info!(
        "sample loop: mode {}, faults {}, {}",
        mode,
        faults,
        counters
    );
    let per = |i: usize| {
        (
            to_instructions(timing.mean(i)),
            to_instructions(timing.max[i] as f32),
        )
    };
    let (lo, fe, record) = (per(0), per(1), per(2));
    defmt::info!(
        "sample_tick instructions (icount; mean/max): SampleLoop {=f32}/{=f32}, emulated front end {=f32}/{=f32}, image {=f32}/{=f32}; whole max {=f32}",
        lo.0,
        lo.1,
        fe.0,
        fe.1,
        record.0,
        record.1,
        to_instructions(timing.max_total as f32)
    );
    defmt::info!(
        "SampleLoop max: in a pass {=f32}, at a turn (begin_pass) {=f32} instructions; SysTick handler max {=u32} counts = {=f32} instructions (budget {=u32} counts)",
        to_instructions(timing.max_loop_in_pass as f32),
        to_instructions(timing.max_loop_at_turn as f32),
        rec.max_tick_counts,
        to_instructions(rec.max_tick_counts as f32),
        RELOAD
    );
    let verdict = evaluate(&rec, &BOUNDS);
    defmt::info!("record: {}", rec);
    defmt::info!(
        "expected: {=u32} ticks, CLK100HZ delta {=u32} +-1",
        TOTAL_SAMPLES,
        (TOTAL_SAMPLES - 1) * TS_US / 10_000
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

/// Logs `why` and leaves QEMU with exit status 1.
pub fn fail(why: &str) -> ! {
    defmt::error!("{=str}", why);
    debug::exit(debug::EXIT_FAILURE);
    loop {
        cortex_m::asm::wfi();
    }
}
