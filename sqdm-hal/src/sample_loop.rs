//! The sample loop: the one function a timer interrupt calls every Ts.
//!
//! ```text
//! SampleLoop::tick(fe, deadline)
//!   read_delta_f()  → Δf, Hz          (every mode)
//!   read_position() → x, y, Å         (every mode)
//!   LineDetector(x) → begin_pass(dir) (every mode: the feedforward follows the scan)
//!   Running only:  TwoDof::step_f32(Δf, x) → write_bias(Vb_mod)
//!   entry into SafeHold: write_bias(held Vb) once
//!   deadline.missed() → overrun count / policy
//!   → TickReport (Copy, for telemetry)
//! ```
//!
//! # Settings and state are kept apart
//!
//! The configuration is a [`TwoDof`] (immutable, validated by
//! [`TwoDof::new`] *outside* the interrupt: Newton iterations, range checks
//! and parameter parsing never run in the tick). The running state is the
//! [`TwoDofState`] owned by the loop. [`SampleLoop::swap`] replaces the
//! configuration whole between two ticks and keeps the state, so the bias
//! is continuous (bumpless); see its docs for what it checks and when the
//! feedforward buffers are cleared. This is the quartiq-stabilizer
//! pattern: settings are built and validated by the main context and
//! swapped in, never interpreted inside the interrupt.
//!
//! # Modes
//!
//! * [`Mode::Idle`] (after [`SampleLoop::new`]): inputs are read (telemetry,
//!   line tracking), the controller is not stepped, **nothing is written**:
//!   the DAC keeps whatever the board initialised it to (initialise it to
//!   the `vb0` given to [`SampleLoop::new`], e.g. with
//!   [`Ad5791Bias::init`](crate::drivers::ad5791::Ad5791Bias::init), so the
//!   first controlled sample does not jump). [`SampleLoop::resume`] starts
//!   the loop.
//! * [`Mode::Running`]: the controller is stepped and `Vb_mod` written
//!   every tick.
//! * [`Mode::SafeHold`]: Vb held, controller frozen (not stepped). Entered
//!   on **any** converter error or controller fault, on the overrun policy,
//!   or by [`SampleLoop::hold`]. Left **only** by an explicit
//!   [`SampleLoop::resume`] (good samples alone never leave it).
//!
//! # What the DAC sees in SafeHold (the decision)
//!
//! On entry the held Vb — the controller's image bias, *without dither*,
//! inside `[vb_min, vb_max]` — is written **once**; afterwards **nothing
//! is written** while held. Reasons: the dither is switched off (the output
//! sits on the tracked bias, not somewhere on the dither swing), and a
//! possibly failing bus is not hammered every Ts. Exceptions and timing:
//!
//! * A failed bias write (bus error, [`ConverterFault::BiasWrite`]) is not
//!   retried: the DAC keeps the last value it accepted.
//! * An entry caused in the tick itself (converter error, fault, refused
//!   write) writes in that tick; an entry at the end of a tick (overrun) or
//!   from outside ([`SampleLoop::hold`]) writes in the next tick.
//!
//! So the DAC always holds the last value a `write_bias` accepted, and
//! every value the loop ever asks for lies inside the controller's clamp
//! `[vb_min, vb_max]`, which [`SampleLoop::new`] and [`SampleLoop::swap`]
//! check lies inside the front end's safe window ([`BiasRange`]).
//!
//! | event (while Running)                   | mode after                                   | counter            | DAC              |
//! |-----------------------------------------|----------------------------------------------|--------------------|------------------|
//! | Δf / position bus error                 | `SafeHold(Converter(DeltaFRead/PositionRead))` | `delta_f_errors` / `position_errors` | held Vb, this tick |
//! | ADC end code (clipped input)            | `SafeHold(Converter(…Saturated))`            | `…_saturations`    | held Vb, this tick |
//! | bias write bus error                    | `SafeHold(Converter(BiasWrite))`             | `bias_errors`      | last accepted value |
//! | bias write refused (NaN, outside window)| `SafeHold(Converter(BiasRefused))`           | `bias_refusals`    | held Vb, this tick |
//! | NaN/∞ or out-of-range Δf, NaN/∞ x       | `SafeHold(Fault(f))`, `f` latched in the controller | `faults`     | held Vb, this tick |
//! | overrun                                 | `Running` (policy: `SafeHold(Overrun)` at the K-th consecutive) | `overruns` | held Vb, next tick |
//! | [`SampleLoop::hold`]                    | `SafeHold(Commanded)`                        | –                  | held Vb, next tick |
//!
//! Every entry into SafeHold also counts in `holds`. Converter errors are
//! counted in every mode (inputs are read in every mode); faults are
//! counted only while Running (only a running controller judges inputs).
//!
//! # Overruns
//!
//! A `&mut self` tick cannot re-enter itself, so a late tick is detected by
//! the timer: [`Deadline::missed`] is asked at the end of every tick whether
//! the next period already began (on Cortex-M: the SysTick pending bit set
//! again during the handler, `SCB::is_pendst_pending()`, or `COUNTFLAG`).
//! Policy ([`OverrunPolicy`], default `HoldAfter(3)`): every overrun is
//! counted and flagged in the report; an isolated late sample only delays
//! one DAC update and the loop continues, but K consecutive ones mean the
//! processor cannot keep Ts, on which the ESC phase compensation and every
//! gain per sample rest, so the loop enters `SafeHold(Overrun)`.
//!
//! # Firmware: sharing the loop with the main context
//!
//! The loop and the front end live in a `critical_section::Mutex`; the
//! SysTick handler ticks it, the main context builds a new [`TwoDof`]
//! *outside* the critical section (that is the slow part) and swaps it in
//! inside one (a copy of the configuration, microseconds). Works on
//! thumbv6m, which has no atomic read-modify-write.
//!
//! ```
//! use core::cell::RefCell;
//! use critical_section::Mutex;
//! use sqdm_core::{ControllerParams, Spectrum, SpectrumParams, TwoDof};
//! use sqdm_hal::frontend::AnalogFrontEnd;
//! use sqdm_hal::sample_loop::{Deadline, SampleLoop};
//!
//! const N: usize = 64;
//! static LOOP: Mutex<RefCell<Option<SampleLoop<f32, N>>>> = Mutex::new(RefCell::new(None));
//!
//! // SysTick handler body (`fe` is the board's front end, `late` reads the
//! // SysTick pending bit).
//! fn on_systick<F: AnalogFrontEnd, D: Deadline>(fe: &mut F, late: &mut D) {
//!     critical_section::with(|cs| {
//!         if let Some(l) = LOOP.borrow_ref_mut(cs).as_mut() {
//!             let report = l.tick(fe, late);
//!             let _ = report; // telemetry ring buffer, log, ...
//!         }
//!     });
//! }
//!
//! // Main context: build and validate outside the critical section, swap
//! // inside it. Errors are reported, the running configuration stays.
//! fn retune(p: &ControllerParams) -> bool {
//!     let dips = SpectrumParams::paper_positions();
//!     let Ok(new) = TwoDof::<f32>::new(p, &Spectrum::paper(), dips, N) else {
//!         return false;
//!     };
//!     critical_section::with(|cs| match LOOP.borrow_ref_mut(cs).as_mut() {
//!         Some(l) => l.swap(new).is_ok(),
//!         None => false,
//!     })
//! }
//! ```
//!
//! A variant that keeps the critical section of the main context to a word
//! is a pending slot, `Mutex<Cell<Option<TwoDof<T>>>>`: main `set`s it,
//! the handler `take`s it at the start of its tick and calls
//! [`SampleLoop::swap`] there (reporting the result back the same way).

use core::fmt;

use sqdm_core::{ControllerParams, Faults, FeedforwardParams, Real, Status, TwoDof, TwoDofState};

use crate::frontend::{
    AnalogFrontEnd, BiasError, BiasRange, LineDetector, PassStart, Position, ReadError,
};

/// Which converter operation failed.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ConverterFault {
    /// The Δf converter or its bus failed.
    DeltaFRead,
    /// The Δf converter returned an end code (input possibly clipped).
    DeltaFSaturated,
    /// A position converter or its bus failed.
    PositionRead,
    /// A position converter returned an end code.
    PositionSaturated,
    /// The DAC or its bus failed during a bias write.
    BiasWrite,
    /// The front end refused a bias request (NaN, outside its safe window,
    /// or not producible by the DAC). Nothing was written.
    BiasRefused,
}

/// Why the loop is in [`Mode::SafeHold`].
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum HoldReason {
    /// A converter failed (see the module docs for what was written).
    Converter(ConverterFault),
    /// The controller latched these faults (not-finite or out-of-range Δf,
    /// not-finite x).
    Fault(Faults),
    /// The overrun policy's limit of consecutive overruns was reached.
    Overrun,
    /// [`SampleLoop::hold`] was called.
    Commanded,
}

/// The loop's operating mode.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Mode {
    /// Not started: inputs read, controller not stepped, nothing written.
    Idle,
    /// Controller stepped and `Vb_mod` written every tick.
    Running,
    /// Vb held (written once on entry), controller frozen, until
    /// [`SampleLoop::resume`].
    SafeHold(HoldReason),
    /// An interleaved scan moves the bias to the other dip: both
    /// controllers frozen, the bias ramped at the incoming controller's
    /// slew rate, then held while the PLL settles (see
    /// [`SampleLoop::interleaved`]). Running again by itself.
    Switching,
}

impl Mode {
    /// Whether the loop runs: a controller is stepped, or an interleaved
    /// scan is switching between its two ([`Mode::Switching`]).
    pub fn is_running(self) -> bool {
        matches!(self, Mode::Running | Mode::Switching)
    }

    /// Why the loop holds, if it does.
    pub fn hold_reason(self) -> Option<HoldReason> {
        match self {
            Mode::SafeHold(reason) => Some(reason),
            Mode::Idle | Mode::Running | Mode::Switching => None,
        }
    }
}

/// What to do about overruns (see the module docs).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum OverrunPolicy {
    /// Count and flag every overrun, never leave Running because of them.
    CountOnly,
    /// Count, and enter `SafeHold(Overrun)` at this many consecutive
    /// overrun ticks (`0` behaves as `1`).
    HoldAfter(u16),
}

impl Default for OverrunPolicy {
    /// `HoldAfter(3)`.
    fn default() -> Self {
        OverrunPolicy::HoldAfter(3)
    }
}

/// The timer's answer to "did this tick run past the start of the next
/// sample period?", asked once at the end of every tick.
pub trait Deadline {
    /// `true` if the next period already began (the tick overran).
    fn missed(&mut self) -> bool;
}

/// A deadline that is never missed (host simulation, tests).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct NoDeadline;

impl Deadline for NoDeadline {
    #[inline]
    fn missed(&mut self) -> bool {
        false
    }
}

/// Any `FnMut() -> bool` is a deadline, e.g.
/// `&mut || cortex_m::peripheral::SCB::is_pendst_pending()`.
impl<F: FnMut() -> bool> Deadline for F {
    #[inline]
    fn missed(&mut self) -> bool {
        self()
    }
}

/// Loop settings other than the controller, given at construction (build
/// it with the front end's [`BiasOutput::bias_range`](crate::frontend::BiasOutput::bias_range)).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LoopConfig {
    /// The front end's safe bias window ([`BiasOutput::bias_range`](crate::frontend::BiasOutput::bias_range));
    /// every controller clamp must lie inside it.
    pub window: BiasRange,
    /// Pass detection from the measured x (its hysteresis a few times the
    /// x noise).
    pub detector: LineDetector,
    /// Overrun policy.
    pub overruns: OverrunPolicy,
}

impl LoopConfig {
    /// A configuration with the default overrun policy (`HoldAfter(3)`).
    pub fn new(window: BiasRange, detector: LineDetector) -> Self {
        Self {
            window,
            detector,
            overruns: OverrunPolicy::default(),
        }
    }
}

/// Why a configuration was refused by [`SampleLoop::new`] or
/// [`SampleLoop::swap`] (the running configuration, if any, stays).
#[derive(Clone, Copy, Debug, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum ConfigError {
    /// The feedforward needs more bins than the state's capacity `N`.
    CapacityTooSmall {
        /// Bins configured.
        bins: u16,
        /// The loop's capacity `N`.
        capacity: usize,
    },
    /// The controller clamp `[vb_min, vb_max]` is not inside the safe window.
    ClampOutsideWindow {
        /// Configured lower clamp, V.
        vb_min: f32,
        /// Configured upper clamp, V.
        vb_max: f32,
        /// The front end's window.
        window: BiasRange,
    },
    /// The bias (initial, or the running one at a swap) is not finite or
    /// lies outside the clamp, so the loop would start with a jump.
    BiasOutsideClamp {
        /// The bias, V.
        vb: f32,
        /// Lower clamp, V.
        vb_min: f32,
        /// Upper clamp, V.
        vb_max: f32,
    },
    /// A swap would change the sample period, which the timer sets.
    SamplePeriodChanged {
        /// Ts of the running configuration, s.
        active: f32,
        /// Ts of the refused one, s.
        new: f32,
    },
    /// The two controllers of an interleaved scan are for the same dip.
    InterleavedSameDip,
    /// The two controllers of an interleaved scan bin their lines
    /// differently (`x_start`, `x_end`, `bins`): one line recorder serves
    /// both.
    InterleavedLayoutDiffers,
}

impl fmt::Display for ConfigError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            ConfigError::CapacityTooSmall { bins, capacity } => write!(
                f,
                "feedforward.bins = {bins} exceeds the loop's buffer capacity {capacity}"
            ),
            ConfigError::ClampOutsideWindow {
                vb_min,
                vb_max,
                window,
            } => write!(
                f,
                "bias clamp [{vb_min}, {vb_max}] V is not inside the safe window [{}, {}] V",
                window.min_v(),
                window.max_v()
            ),
            ConfigError::BiasOutsideClamp { vb, vb_min, vb_max } => write!(
                f,
                "bias {vb} V lies outside the clamp [{vb_min}, {vb_max}] V (it would jump)"
            ),
            ConfigError::SamplePeriodChanged { active, new } => write!(
                f,
                "ts = {new} s differs from the running ts = {active} s (set by the timer)"
            ),
            ConfigError::InterleavedSameDip => {
                f.write_str("an interleaved scan needs one controller for each dip")
            }
            ConfigError::InterleavedLayoutDiffers => f.write_str(
                "the two dips of an interleaved scan need the same feedforward x_start, x_end and bins",
            ),
        }
    }
}

/// Per-tick loop events (bits, not latched), in [`TickReport::events`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Events(pub u16);

impl Events {
    /// The controller was stepped.
    pub const STEPPED: u16 = 1 << 0;
    /// A bias write was accepted by the front end.
    pub const WROTE: u16 = 1 << 1;
    /// A scan pass started (the controller's `begin_pass` was called).
    pub const PASS_START: u16 = 1 << 2;
    /// The tick overran its period.
    pub const OVERRUN: u16 = 1 << 3;
    /// The Δf read failed (bus error or end code).
    pub const DELTA_F_ERROR: u16 = 1 << 4;
    /// The position read failed (bus error or end code).
    pub const POSITION_ERROR: u16 = 1 << 5;
    /// A bias write failed or was refused.
    pub const BIAS_ERROR: u16 = 1 << 6;
    /// The loop entered SafeHold during this tick.
    pub const ENTERED_HOLD: u16 = 1 << 7;
    /// An interleaved scan left one dip for the other in this tick (the
    /// controllers were exchanged; [`Mode::Switching`] begins).
    pub const DIP_SWITCH: u16 = 1 << 8;

    /// Whether `bit` is set.
    pub fn has(self, bit: u16) -> bool {
        self.0 & bit != 0
    }
}

/// Event counters (saturating at `u32::MAX`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Counters {
    /// Ticks run, in any mode.
    pub ticks: u32,
    /// Controller steps (samples actually controlled).
    pub steps: u32,
    /// Ticks that overran their period.
    pub overruns: u32,
    /// Δf reads that failed on the converter or bus.
    pub delta_f_errors: u32,
    /// Δf reads that returned an end code.
    pub delta_f_saturations: u32,
    /// Position reads that failed on the converter or bus.
    pub position_errors: u32,
    /// Position reads that returned an end code.
    pub position_saturations: u32,
    /// Bias writes that failed on the DAC or bus.
    pub bias_errors: u32,
    /// Bias writes the front end refused.
    pub bias_refusals: u32,
    /// Controller faults (samples that latched a fault while Running).
    pub faults: u32,
    /// Steps where the output clamp acted (controller saturation).
    pub clamped: u32,
    /// Steps where the slew limit acted.
    pub slew_limited: u32,
    /// Scan passes detected.
    pub passes: u32,
    /// Entries into SafeHold.
    pub holds: u32,
    /// Configurations swapped in.
    pub swaps: u32,
    /// Dip switches of an interleaved scan.
    pub dip_switches: u32,
    /// Pass turns still spread over samples when the next pass began
    /// (`FeedforwardParams::turn_bins_per_sample` too small for the
    /// scanner's pass): that pass's first sample did the rest at once,
    /// the long sample the budget was meant to avoid. A board does not
    /// know its scanner's pass ahead (`sqdm simulate` and `sqdm pil`
    /// refuse such a budget before they start); this says it happened.
    /// Added in protocol version 9.
    pub late_turns: u32,
}

/// Marks the path that calls it as rarely taken (the branch layout and
/// register allocation then favour the other one).
#[cold]
#[inline(never)]
fn cold_path() {}

#[inline]
#[allow(clippy::implicit_saturating_add)] // deliberately the branch (see below)
fn bump(counter: &mut u32) {
    // `saturating_add(1)`, as a predicted branch: fewer instructions than
    // the branch-free form, and taken only after 2³² counts.
    if *counter != u32::MAX {
        *counter += 1;
    }
}

/// What one tick did: small and `Copy`, for telemetry.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TickReport {
    /// Tick index (0 for the first tick after [`SampleLoop::new`]).
    pub t: u64,
    /// The mode after this tick.
    pub mode: Mode,
    /// Image bias Vb after this tick (no dither; the held Vb in hold), V.
    pub vb: f32,
    /// The bias on the DAC after this tick: the last value a `write_bias`
    /// accepted (as quantised by the DAC), V; NaN before the first write.
    pub vb_mod: f32,
    /// Δf read this tick, Hz; NaN if the read failed.
    pub delta_f: f32,
    /// Fast-axis position read this tick, Å; NaN if the read failed.
    pub x: f32,
    /// Slow-axis position read this tick, Å; NaN if the read failed.
    pub y: f32,
    /// Controller error signal (ESC: gradient estimate, Hz/V; STC and
    /// tracker: control error, Hz); 0 when not stepped.
    pub error: f32,
    /// The law's estimate of the dip parameter (the tracker's model-based
    /// estimate; the image bias Vb for the others), V; NaN when not stepped.
    pub estimate: f32,
    /// Feedforward part of `vb`, V; 0 when not stepped.
    pub feedforward: f32,
    /// Controller status of this tick's step (empty if not stepped), with
    /// `HOLDING` set whenever the mode after the tick is SafeHold.
    pub status: Status,
    /// Latched controller faults after this tick.
    pub faults: Faults,
    /// Loop events of this tick.
    pub events: Events,
    /// Scan passes detected so far.
    pub passes: u32,
}

/// What [`SampleLoop::swap`] did to the running state.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SwapReport {
    /// The feedforward bin layout or source changed, so its buffers were
    /// emptied (recording restarts with the current pass).
    pub feedforward_cleared: bool,
    /// The law's state was restarted: the law changed (its state starts
    /// afresh from the current bias at the next step), or the state was
    /// rebuilt with the feedforward.
    pub feedback_restarted: bool,
}

/// The sample loop: active configuration, running state, pass detection,
/// counters and mode. See the module docs.
// In declaration order (`repr(C)`): what every sample touches first, the
// parked dip's kilobytes last. In the compiler's order the fields a sample
// reads lay about 10 KB into the loop, beyond the ARMv7-M FPU loads' 1 KB
// offset reach, and each load paid for its address: the an386's mean
// sample took 710 instructions, 616 in this order (firmware-examples/
// README.md).
#[derive(Clone, Debug)]
#[repr(C)]
pub struct SampleLoop<T, const N: usize> {
    mode: Mode,
    on_first: bool,
    hold_write_pending: bool,
    consecutive_overruns: u16,
    dac_v: f32,
    vb_min: T,
    vb_max: T,
    /// x below which the loop leaves the current dip: the line's start
    /// (plus the hysteresis) while the last pass of a dip runs, −∞
    /// otherwise (one compare per tick).
    switch_at: f32,
    /// Where the current line began: the forward pass's turning point, Å.
    line_start: f32,
    ticks: u64,
    counters: Counters,
    /// The bias ramp of a dip switch under way.
    ramp: Option<Ramp<T>>,
    config: LoopConfig,
    state: TwoDofState<T, N>,
    controller: TwoDof<T>,
    /// The other dip of an interleaved scan, frozen while this one runs.
    parked: Option<Parked<T, N>>,
}

/// The dip an interleaved scan is not on: its configuration and frozen
/// state, and the samples the PLL is given to settle after the ramp to it.
#[derive(Clone, Debug)]
struct Parked<T, const N: usize> {
    controller: TwoDof<T>,
    state: TwoDofState<T, N>,
    settle_samples: u32,
}

/// A dip switch under way: the bias on its way to `target` by at most
/// `step` per sample, then `settle_left` samples held there.
#[derive(Clone, Copy, Debug)]
struct Ramp<T> {
    vb: T,
    target: T,
    step: T,
    settle_left: u32,
}

/// A dip switch's ramp per sample: the controller's slew limit.
fn ramp_step<T: Real>(params: &ControllerParams) -> T {
    T::from_f32(params.limits.slew_rate * params.ts)
}

/// The parts of the feedforward configuration that give kept data its
/// meaning (a window change only affects future smoothing).
fn same_feedforward_layout(a: &FeedforwardParams, b: &FeedforwardParams) -> bool {
    a.same_bins(b) && a.source == b.source
}

impl<T: Real, const N: usize> SampleLoop<T, N> {
    /// A loop in [`Mode::Idle`] with `controller` and the running state at
    /// bias `vb0` (V; feedforward off and empty).
    ///
    /// Errors: the feedforward needs more than `N` bins; the clamp is not
    /// inside `config.window`; `vb0` is not inside the clamp.
    pub fn new(controller: TwoDof<T>, vb0: f32, config: LoopConfig) -> Result<Self, ConfigError> {
        Self::check(&controller, config.window)?;
        Self::check_bias(&controller, vb0)?;
        let limits = controller.params().limits;
        Ok(Self {
            controller,
            state: TwoDofState::new(T::from_f32(vb0)),
            config,
            mode: Mode::Idle,
            counters: Counters::default(),
            ticks: 0,
            consecutive_overruns: 0,
            hold_write_pending: false,
            dac_v: f32::NAN,
            vb_min: T::from_f32(limits.vb_min),
            vb_max: T::from_f32(limits.vb_max),
            parked: None,
            switch_at: f32::NEG_INFINITY,
            line_start: f32::NAN,
            ramp: None,
            on_first: true,
        })
    }

    /// A loop in [`Mode::Idle`] for an interleaved scan of both dips: each
    /// line scanned forward and backward on `first`'s dip, then on
    /// `second`'s, before the slow axis steps (a scanner repeating each
    /// line, [`ScanParams::repeats`](crate::scan::ScanParams::repeats) 2),
    /// starting on `first` at bias `vb0` with `second` parked at `vb0_second`.
    ///
    /// The loop counts the passes from the line detector's turns: passes
    /// `4j, 4j + 1` are on `first`, `4j + 2, 4j + 3` on `second`. When the
    /// last pass of a dip (its backward pass) is back within the
    /// detector's hysteresis of the line's start, the loop parks the
    /// running controller with its state, frozen, and brings in the
    /// other one ([`Events::DIP_SWITCH`], [`Mode::Switching`]): the bias
    /// ramps from the DAC's value to the incoming state's bias at that
    /// controller's slew rate, inside its clamp, is held there
    /// `settle_samples` samples for the PLL, and the incoming controller
    /// then resumes where it stopped a line earlier (bumpless: its
    /// integrator, filters and feedforward as they were). The scanner
    /// rests at the line's start meanwhile
    /// ([`ScanParams::dwell_time`](crate::scan::ScanParams::dwell_time) at
    /// least the ramp and the settling). A forward pass that starts on the
    /// wrong dip (no rest, a line that does not come back) switches at its
    /// turn. Each dip keeps its own feedforward; the line recorder tells
    /// the passes apart by [`SampleLoop::controller`]'s dip at each turn.
    ///
    /// Errors: those of [`Self::new`] for either controller, or both for
    /// the same dip, or binned differently, or different Ts.
    pub fn interleaved(
        first: TwoDof<T>,
        second: TwoDof<T>,
        vb0: f32,
        vb0_second: f32,
        settle_samples: u32,
        config: LoopConfig,
    ) -> Result<Self, ConfigError> {
        let (a, b) = (first.params(), second.params());
        if a.dip == b.dip {
            return Err(ConfigError::InterleavedSameDip);
        }
        if a.ts.to_bits() != b.ts.to_bits() {
            return Err(ConfigError::SamplePeriodChanged {
                active: a.ts,
                new: b.ts,
            });
        }
        if !a.feedforward.same_bins(&b.feedforward) {
            return Err(ConfigError::InterleavedLayoutDiffers);
        }
        Self::check(&second, config.window)?;
        Self::check_bias(&second, vb0_second)?;
        let mut l = Self::new(first, vb0, config)?;
        l.parked = Some(Parked {
            controller: second,
            state: TwoDofState::new(T::from_f32(vb0_second)),
            settle_samples,
        });
        Ok(l)
    }

    fn check(controller: &TwoDof<T>, window: BiasRange) -> Result<(), ConfigError> {
        let bins = controller.feedforward().params().bins;
        if usize::from(bins) > N {
            return Err(ConfigError::CapacityTooSmall { bins, capacity: N });
        }
        let limits = controller.params().limits;
        if !(window.contains(limits.vb_min) && window.contains(limits.vb_max)) {
            return Err(ConfigError::ClampOutsideWindow {
                vb_min: limits.vb_min,
                vb_max: limits.vb_max,
                window,
            });
        }
        Ok(())
    }

    fn check_bias(controller: &TwoDof<T>, vb: f32) -> Result<(), ConfigError> {
        let limits = controller.params().limits;
        if vb >= limits.vb_min && vb <= limits.vb_max {
            Ok(())
        } else {
            Err(ConfigError::BiasOutsideClamp {
                vb,
                vb_min: limits.vb_min,
                vb_max: limits.vb_max,
            })
        }
    }

    /// One sample (see the module docs for the sequence, the modes and the
    /// state after each kind of error). Never panics, never blocks, never
    /// allocates; calls `read_delta_f`, `read_position` once each and
    /// `write_bias` at most once.
    #[inline]
    pub fn tick<F: AnalogFrontEnd, D: Deadline>(
        &mut self,
        fe: &mut F,
        deadline: &mut D,
    ) -> TickReport {
        let t = self.ticks;
        self.ticks = self.ticks.wrapping_add(1);
        bump(&mut self.counters.ticks);

        // The common tick: both readings good, running. (A running loop has
        // no pending hold write: `enter_hold` leaves Running and `resume`
        // clears it.) Everything else — converter errors, holds, faults,
        // refused writes, overruns — takes the out-of-line paths, which keep
        // the sample instructions of the common tick few. The inputs (read
        // in every mode, Δf first) are tested as they come, so that the
        // front end's own success path leads straight on.
        let df = match fe.read_delta_f() {
            Ok(df) => df,
            Err(e) => {
                let position = fe.read_position();
                return self.tick_other(fe, deadline, t, Err(e), position);
            }
        };
        let p = match fe.read_position() {
            Ok(p) if self.mode == Mode::Running => p,
            position => return self.tick_other(fe, deadline, t, Ok(df), position),
        };
        debug_assert!(!self.hold_write_pending);
        let mut events = Events::STEPPED;

        // Pass detection before the step: the sample at the turn is
        // recorded into the new pass.
        if let Some(start) = self.config.detector.update(p.x_angstrom) {
            if self.pass_started(start) {
                // A late switch, at the turn (see `follow_passes`).
                events |= Events::PASS_START | Events::DIP_SWITCH;
                events = (events & !Events::STEPPED) | self.ramp_tick(fe);
                return self.finish(fe, deadline, t, events, false, None, Ok(df), Ok(p));
            }
            events |= Events::PASS_START;
        }
        // An interleaved scan back at the line's start on a dip's last pass
        // (−∞ otherwise, which no x, not even −∞, is below).
        if p.x_angstrom < self.switch_at {
            self.switch_dip();
            events = (events & !Events::STEPPED) | Events::DIP_SWITCH | self.ramp_tick(fe);
            return self.finish(fe, deadline, t, events, false, None, Ok(df), Ok(p));
        }

        let out = self.controller.step_f32(&mut self.state, df, p.x_angstrom);
        bump(&mut self.counters.steps);
        if out.status.0 & (Status::CLAMPED | Status::SLEW_LIMITED | Status::HOLDING) != 0 {
            self.count_limits(out.status);
            if out.status.has(Status::HOLDING) {
                // The controller latched a fault; its output is the held
                // bias, written by `finish` as the entry write.
                bump(&mut self.counters.faults);
                self.enter_hold(HoldReason::Fault(self.state.faults()));
                return self.finish(fe, deadline, t, events, false, Some(out), Ok(df), Ok(p));
            }
        }
        let vb_mod = match fe.write_bias(out.vb_mod.to_f32()) {
            Ok(v) => v,
            Err(e) => {
                events |= Events::BIAS_ERROR;
                self.bias_write_failed(&e);
                return self.finish(fe, deadline, t, events, false, Some(out), Ok(df), Ok(p));
            }
        };
        self.dac_v = vb_mod;
        events |= Events::WROTE;

        // Overrun: did this tick run into the next period?
        let mut status = out.status;
        if deadline.missed() {
            events |= self.overrun();
            if events & Events::ENTERED_HOLD != 0 {
                status.0 |= Status::HOLDING;
            }
        } else {
            self.consecutive_overruns = 0;
        }
        TickReport {
            t,
            mode: self.mode,
            vb: out.vb.to_f32(),
            vb_mod,
            delta_f: df,
            x: p.x_angstrom,
            y: p.y_angstrom,
            error: out.error.to_f32(),
            estimate: out.estimate.to_f32(),
            feedforward: out.feedforward.to_f32(),
            status,
            faults: self.state.faults(),
            events: Events(events),
            passes: self.config.detector.pass_count(),
        }
    }

    /// The tick when a reading failed or the loop is not running (the
    /// common tick is the rest of [`Self::tick`]). Inlined, behind a
    /// cold marker: as a call it would return its report through memory,
    /// and the common tick's report would then be stored there too.
    #[inline(always)]
    fn tick_other<F: AnalogFrontEnd, D: Deadline>(
        &mut self,
        fe: &mut F,
        deadline: &mut D,
        t: u64,
        delta_f: Result<f32, ReadError<<F as crate::frontend::DeltaFInput>::Error>>,
        position: Result<Position, ReadError<<F as crate::frontend::PositionInput>::Error>>,
    ) -> TickReport {
        cold_path();
        let was_holding = matches!(self.mode, Mode::SafeHold(_));
        let mut events = 0u16;
        let delta_f = delta_f.map_err(|e| {
            events |= Events::DELTA_F_ERROR;
            match e {
                ReadError::Converter(_) => {
                    bump(&mut self.counters.delta_f_errors);
                    ConverterFault::DeltaFRead
                }
                ReadError::Saturated { .. } => {
                    bump(&mut self.counters.delta_f_saturations);
                    ConverterFault::DeltaFSaturated
                }
            }
        });
        let position = position.map_err(|e| {
            events |= Events::POSITION_ERROR;
            match e {
                ReadError::Converter(_) => {
                    bump(&mut self.counters.position_errors);
                    ConverterFault::PositionRead
                }
                ReadError::Saturated { .. } => {
                    bump(&mut self.counters.position_saturations);
                    ConverterFault::PositionSaturated
                }
            }
        });

        // Pass detection, in every mode, before the step: the sample at
        // the turn is recorded into the new pass.
        if let Ok(p) = position {
            if let Some(start) = self.config.detector.update(p.x_angstrom) {
                if self.pass_started(start) {
                    events |= Events::DIP_SWITCH;
                }
                events |= Events::PASS_START;
            }
        }

        // A dip switch under way: the ramp, unless a reading failed (the
        // controller steps from the next tick, so one write per tick).
        let mut output = None;
        if self.mode == Mode::Switching {
            match (delta_f, position) {
                (Err(kind), _) | (Ok(_), Err(kind)) => {
                    self.enter_hold(HoldReason::Converter(kind));
                }
                (Ok(_), Ok(_)) => events |= self.ramp_tick(fe),
            }
        } else if self.mode == Mode::Running {
            // Control, only while running.
            match (delta_f, position) {
                (Err(kind), _) | (Ok(_), Err(kind)) => {
                    self.enter_hold(HoldReason::Converter(kind));
                }
                (Ok(df), Ok(Position { x_angstrom, .. })) => {
                    let out = self.controller.step_f32(&mut self.state, df, x_angstrom);
                    events |= Events::STEPPED;
                    bump(&mut self.counters.steps);
                    self.count_limits(out.status);
                    if out.status.has(Status::HOLDING) {
                        // The controller latched a fault; its output is the
                        // held bias, written below as the entry write.
                        bump(&mut self.counters.faults);
                        self.enter_hold(HoldReason::Fault(self.state.faults()));
                    } else {
                        match fe.write_bias(out.vb_mod.to_f32()) {
                            Ok(v) => {
                                self.dac_v = v;
                                events |= Events::WROTE;
                            }
                            Err(e) => {
                                events |= Events::BIAS_ERROR;
                                self.bias_write_failed(&e);
                            }
                        }
                    }
                    output = Some(out);
                }
            }
        }
        self.finish(
            fe,
            deadline,
            t,
            events,
            was_holding,
            output,
            delta_f,
            position,
        )
    }

    /// The end of a tick that left the common path: the entry write of the
    /// held bias, the overrun check and the report (inlined, for the same
    /// reason as [`Self::tick_other`]).
    #[inline(always)]
    #[allow(clippy::too_many_arguments)]
    fn finish<F: AnalogFrontEnd, D: Deadline>(
        &mut self,
        fe: &mut F,
        deadline: &mut D,
        t: u64,
        mut events: u16,
        was_holding: bool,
        output: Option<sqdm_core::Output<T>>,
        delta_f: Result<f32, ConverterFault>,
        position: Result<Position, ConverterFault>,
    ) -> TickReport {
        cold_path();
        // The one write of the held bias on entry into SafeHold.
        if self.hold_write_pending {
            self.hold_write_pending = false;
            match fe.write_bias(self.held_vb().to_f32()) {
                Ok(v) => {
                    self.dac_v = v;
                    events |= Events::WROTE;
                }
                Err(e) => {
                    events |= Events::BIAS_ERROR;
                    self.count_bias_error(&e);
                }
            }
        }

        // Overrun: did this tick run into the next period?
        if deadline.missed() {
            events |= self.overrun();
        } else {
            self.consecutive_overruns = 0;
        }

        if !was_holding && matches!(self.mode, Mode::SafeHold(_)) {
            events |= Events::ENTERED_HOLD;
        }
        let (mut status, error, estimate, feedforward) = match output {
            Some(o) => (
                o.status,
                o.error.to_f32(),
                o.estimate.to_f32(),
                o.feedforward.to_f32(),
            ),
            None => (Status::default(), 0.0, f32::NAN, 0.0),
        };
        if matches!(self.mode, Mode::SafeHold(_)) {
            status.0 |= Status::HOLDING;
        }
        let (x, y) = match position {
            Ok(p) => (p.x_angstrom, p.y_angstrom),
            Err(_) => (f32::NAN, f32::NAN),
        };
        TickReport {
            t,
            mode: self.mode,
            vb: self.state.vb().to_f32(),
            vb_mod: self.dac_v,
            delta_f: delta_f.unwrap_or(f32::NAN),
            x,
            y,
            error,
            estimate,
            feedforward,
            status,
            faults: self.state.faults(),
            events: Events(events),
            passes: self.config.detector.pass_count(),
        }
    }

    /// A scan pass began (out of line: once per pass, and the feedforward
    /// smooths the finished pass here). Returns whether an interleaved
    /// scan switched dips at this turn.
    #[cold]
    #[inline(never)]
    fn pass_started(&mut self, start: PassStart) -> bool {
        let switched = self.parked.is_some() && self.follow_passes(start);
        if self.state.feedforward().turn_pending() {
            bump(&mut self.counters.late_turns);
        }
        self.controller.begin_pass(&mut self.state, start.direction);
        bump(&mut self.counters.passes);
        switched
    }

    /// An interleaved scan's pass count: passes `4j, 4j + 1` on the first
    /// controller, `4j + 2, 4j + 3` on the second. On a forward pass the
    /// line's start is noted; on a backward pass (a dip's last) the switch
    /// is armed for when x is back within the hysteresis of it. A pass
    /// that starts on the wrong dip switches now; returns whether it did.
    fn follow_passes(&mut self, start: PassStart) -> bool {
        let wants_first = crate::scan::split_pass(start.index, 2).0 == 0;
        let late = wants_first != self.on_first;
        if late {
            self.switch_dip();
        }
        if start.direction == sqdm_core::Direction::Forward {
            self.line_start = start.from_angstrom;
            self.switch_at = f32::NEG_INFINITY;
        } else {
            // NaN (no line start seen yet) arms nothing.
            let at = self.line_start + self.config.detector.hysteresis_angstrom();
            self.switch_at = if at.is_nan() { f32::NEG_INFINITY } else { at };
        }
        late
    }

    /// Leaves the running dip for the parked one: the controllers and
    /// their states exchanged, the ramp from the DAC's value (or the
    /// leaving state's bias before any write) to the incoming state's
    /// bias, inside the incoming clamp. A running loop is then
    /// [`Mode::Switching`]; a held or idle one ramps when resumed.
    #[cold]
    #[inline(never)]
    fn switch_dip(&mut self) {
        self.switch_at = f32::NEG_INFINITY;
        let Some(parked) = self.parked.as_mut() else {
            return;
        };
        core::mem::swap(&mut self.controller, &mut parked.controller);
        core::mem::swap(&mut self.state, &mut parked.state);
        self.on_first = !self.on_first;
        let params = self.controller.params();
        self.vb_min = T::from_f32(params.limits.vb_min);
        self.vb_max = T::from_f32(params.limits.vb_max);
        let from = if self.dac_v.is_finite() {
            T::from_f32(self.dac_v)
        } else {
            parked.state.vb()
        };
        self.ramp = Some(Ramp {
            vb: from.clamp_to(self.vb_min, self.vb_max),
            target: self.state.vb().clamp_to(self.vb_min, self.vb_max),
            step: ramp_step(params),
            settle_left: parked.settle_samples,
        });
        if self.mode == Mode::Running {
            self.mode = Mode::Switching;
        }
        bump(&mut self.counters.dip_switches);
    }

    /// One sample of a dip switch: the ramp's next bias written, or the
    /// settling counted down; at the end the loop is Running (the
    /// incoming controller steps from the next tick). Returns the events.
    fn ramp_tick<F: AnalogFrontEnd>(&mut self, fe: &mut F) -> u16 {
        let Some(mut r) = self.ramp else {
            self.mode = Mode::Running;
            return 0;
        };
        let gap = r.target - r.vb;
        if gap > r.step {
            r.vb = r.vb + r.step;
        } else if gap < T::ZERO - r.step {
            r.vb = r.vb - r.step;
        } else {
            r.vb = r.target;
            r.settle_left = r.settle_left.saturating_sub(1);
        }
        let done = r.vb == r.target && r.settle_left == 0;
        self.ramp = if done { None } else { Some(r) };
        let events = match fe.write_bias(r.vb.to_f32()) {
            Ok(v) => {
                self.dac_v = v;
                Events::WROTE
            }
            Err(e) => {
                self.bias_write_failed(&e);
                return Events::BIAS_ERROR;
            }
        };
        if done {
            self.mode = Mode::Running;
        }
        events
    }

    /// Counts the clamp and slew limit flags of a step.
    #[inline]
    fn count_limits(&mut self, status: Status) {
        if status.has(Status::CLAMPED) {
            bump(&mut self.counters.clamped);
        }
        if status.has(Status::SLEW_LIMITED) {
            bump(&mut self.counters.slew_limited);
        }
    }

    /// A failed write of the controller's output: counted, and SafeHold.
    #[cold]
    #[inline(never)]
    fn bias_write_failed<E>(&mut self, e: &BiasError<E>) {
        let kind = self.count_bias_error(e);
        self.enter_hold(HoldReason::Converter(kind));
    }

    /// An overrun: counted, and the policy applied. Returns the events
    /// (`OVERRUN`, and `ENTERED_HOLD` if the policy made a running loop
    /// hold). Out of line: a tick that overran has no time to spare anyway.
    #[cold]
    #[inline(never)]
    fn overrun(&mut self) -> u16 {
        let mut events = Events::OVERRUN;
        bump(&mut self.counters.overruns);
        self.consecutive_overruns = self.consecutive_overruns.saturating_add(1);
        if let OverrunPolicy::HoldAfter(limit) = self.config.overruns {
            if self.mode == Mode::Running && self.consecutive_overruns >= limit.max(1) {
                self.enter_hold(HoldReason::Overrun);
                events |= Events::ENTERED_HOLD;
            }
        }
        events
    }

    fn count_bias_error<E>(&mut self, e: &BiasError<E>) -> ConverterFault {
        match e {
            BiasError::Converter(_) => {
                bump(&mut self.counters.bias_errors);
                ConverterFault::BiasWrite
            }
            BiasError::NotANumber
            | BiasError::OutsideSafeRange { .. }
            | BiasError::Saturated(_) => {
                bump(&mut self.counters.bias_refusals);
                ConverterFault::BiasRefused
            }
        }
    }

    fn enter_hold(&mut self, reason: HoldReason) {
        self.mode = Mode::SafeHold(reason);
        bump(&mut self.counters.holds);
        // A DAC that just failed a write keeps its last accepted value.
        self.hold_write_pending = reason != HoldReason::Converter(ConverterFault::BiasWrite);
    }

    /// The bias held in SafeHold: the controller's image bias (no dither),
    /// clamped; during a dip switch, where the ramp is.
    fn held_vb(&self) -> T {
        match &self.ramp {
            Some(r) => r.vb,
            None => self.state.vb().clamp_to(self.vb_min, self.vb_max),
        }
    }

    /// Starts (from Idle) or resumes (from SafeHold) the loop: clears the
    /// controller's latched faults, re-primes the ESC and continues from
    /// the held bias at the next tick. From SafeHold the feedforward's
    /// predictors (both dips') start afresh from the next pass: the lines
    /// scanned during the hold were not measured, and what held the loop
    /// (a lost dip, a fault) may have moved the dip, a jump the predictor
    /// must not take for a trend. Returns the mode it left (`Running`
    /// if it was running: then nothing changes). If the cause persists the
    /// next tick holds again.
    pub fn resume(&mut self) -> Mode {
        let previous = self.mode;
        if !matches!(previous, Mode::Running | Mode::Switching) {
            let held = matches!(previous, Mode::SafeHold(_));
            self.controller.clear_faults(&mut self.state);
            if held {
                self.controller.restart_prediction(&mut self.state);
            }
            if let Some(p) = self.parked.as_mut() {
                p.controller.clear_faults(&mut p.state);
                if held {
                    p.controller.restart_prediction(&mut p.state);
                }
            }
            // A dip switch interrupted (or begun) while held goes on.
            self.mode = if self.ramp.is_some() {
                Mode::Switching
            } else {
                Mode::Running
            };
            self.hold_write_pending = false;
            self.consecutive_overruns = 0;
        }
        previous
    }

    /// Enters `SafeHold(Commanded)` if running (the held bias is written at
    /// the next tick); otherwise does nothing. Returns the mode after.
    pub fn hold(&mut self) -> Mode {
        if matches!(self.mode, Mode::Running | Mode::Switching) {
            self.enter_hold(HoldReason::Commanded);
        }
        self.mode
    }

    /// Replaces the configuration whole, between two ticks, keeping the
    /// running state (bumpless: Vb continues from where it is; the new gains
    /// act from the next step).
    ///
    /// Refused, with the running configuration left in place, if `new`:
    /// changes Ts (the timer's period); needs more than `N` feedforward
    /// bins; has a clamp outside the safe window; or has a clamp that does
    /// not contain the current Vb (it would jump).
    ///
    /// Effects on the state:
    /// * feedforward bin layout (`x_start`, `x_end`, `bins`) or `source`
    ///   changed: the kept passes no longer mean the same, so the state is
    ///   rebuilt at the current Vb with the feedforward emptied (still
    ///   switched on or off as before; recording restarts in the current
    ///   pass direction) — this restarts the ESC too (its dither restarts at
    ///   phase zero: `Vb_mod` moves within the dither amplitude, Vb does
    ///   not). A `window`-only change keeps the data.
    /// * feedback law changed: the new law's state starts afresh from the
    ///   current bias (the ESC's filters from the current Δf, the tracker's
    ///   PLL models from the written bias).
    /// * otherwise everything is kept (integrator, the law's state).
    ///
    /// Works in every mode; a SafeHold stays until [`Self::resume`].
    ///
    /// In an interleaved scan `new` replaces the controller of its dip,
    /// running or parked (a parked one is checked against its own bias);
    /// its bins must stay those of the other dip
    /// ([`ConfigError::InterleavedLayoutDiffers`]). During a dip switch
    /// the running one is the incoming dip's, whose ramp holds the DAC:
    /// its new clamp must hold the ramp's bias too, and the rest of the
    /// ramp moves at its new slew limit.
    pub fn swap(&mut self, new: TwoDof<T>) -> Result<SwapReport, ConfigError> {
        if let Some(p) = &self.parked {
            if new.params().dip == p.controller.params().dip {
                return self.swap_parked(new);
            }
            // One line recorder serves both dips.
            if !new
                .params()
                .feedforward
                .same_bins(&p.controller.params().feedforward)
            {
                return Err(ConfigError::InterleavedLayoutDiffers);
            }
        }
        let active = self.controller.params();
        let proposed = new.params();
        if active.ts.to_bits() != proposed.ts.to_bits() {
            return Err(ConfigError::SamplePeriodChanged {
                active: active.ts,
                new: proposed.ts,
            });
        }
        Self::check(&new, self.config.window)?;
        Self::check_bias(&new, self.state.vb().to_f32())?;
        // During a dip switch the incoming controller's ramp holds the DAC
        // where it is now: its clamp must hold that too.
        if let Some(r) = &self.ramp {
            Self::check_bias(&new, r.vb.to_f32())?;
        }

        let layout_kept = same_feedforward_layout(&active.feedforward, &proposed.feedforward);
        let law_changed = !proposed.feedback.same_law(&active.feedback);
        let limits = proposed.limits;
        // A kept state's turn in progress ends under the settings that
        // began it.
        self.controller.complete_turn(&mut self.state);
        self.controller = new;
        self.vb_min = T::from_f32(limits.vb_min);
        self.vb_max = T::from_f32(limits.vb_max);
        // The rest of a dip switch's ramp at the new slew limit (a lower
        // one protects the tip from the next sample on).
        if let Some(r) = self.ramp.as_mut() {
            r.step = ramp_step(self.controller.params());
        }

        let mut report = SwapReport {
            feedforward_cleared: false,
            feedback_restarted: false,
        };
        if !layout_kept {
            let enabled = self.state.feedforward_enabled();
            self.state = TwoDofState::new(self.state.vb());
            self.controller.set_feedforward(&mut self.state, enabled);
            if let Some(d) = self.config.detector.direction() {
                self.controller.begin_pass(&mut self.state, d);
            }
            report.feedforward_cleared = true;
            report.feedback_restarted = true;
        } else if law_changed {
            // The old law's state means nothing to the new one.
            self.state.restart_feedback();
            report.feedback_restarted = true;
        }
        bump(&mut self.counters.swaps);
        Ok(report)
    }

    /// [`Self::swap`] of the parked dip of an interleaved scan: the same
    /// checks against its frozen bias, its state kept (its law's state
    /// restarted if the law changed, its feedforward emptied if its source
    /// changed); the bins must not change.
    fn swap_parked(&mut self, new: TwoDof<T>) -> Result<SwapReport, ConfigError> {
        let ts = self.controller.params().ts;
        let proposed = *new.params();
        if ts.to_bits() != proposed.ts.to_bits() {
            return Err(ConfigError::SamplePeriodChanged {
                active: ts,
                new: proposed.ts,
            });
        }
        Self::check(&new, self.config.window)?;
        let Some(p) = self.parked.as_mut() else {
            return Err(ConfigError::InterleavedSameDip);
        };
        Self::check_bias(&new, p.state.vb().to_f32())?;
        let old = *p.controller.params();
        let (a, b) = (&old.feedforward, &proposed.feedforward);
        if !a.same_bins(b) {
            return Err(ConfigError::InterleavedLayoutDiffers);
        }
        let mut report = SwapReport {
            feedforward_cleared: false,
            feedback_restarted: false,
        };
        p.controller.complete_turn(&mut p.state);
        p.controller = new;
        if a.source != b.source {
            let enabled = p.state.feedforward_enabled();
            p.state = TwoDofState::new(p.state.vb());
            p.controller.set_feedforward(&mut p.state, enabled);
            report.feedforward_cleared = true;
            report.feedback_restarted = true;
        } else if !proposed.feedback.same_law(&old.feedback) {
            p.state.restart_feedback();
            report.feedback_restarted = true;
        }
        bump(&mut self.counters.swaps);
        Ok(report)
    }

    /// Moves the bias to `vb` (clamped), keeping the feedforward part: the
    /// loop continues from there at the next step (procedure step 2 while
    /// running; the experiments' kicks).
    pub fn set_bias(&mut self, vb: f32) {
        self.controller.set_bias(&mut self.state, T::from_f32(vb));
        // A dip switch under way ramps to the bias the controller resumes at.
        if let Some(r) = self.ramp.as_mut() {
            r.target = self.state.vb().clamp_to(self.vb_min, self.vb_max);
        }
    }

    /// Switches the feedforward on or off (bumpless), from the next step;
    /// of both dips in an interleaved scan.
    pub fn set_feedforward(&mut self, enabled: bool) {
        self.controller.set_feedforward(&mut self.state, enabled);
        if let Some(p) = self.parked.as_mut() {
            p.controller.set_feedforward(&mut p.state, enabled);
        }
    }

    /// The parked dip's configuration and state in an interleaved scan.
    pub fn parked(&self) -> Option<(&TwoDof<T>, &TwoDofState<T, N>)> {
        self.parked.as_ref().map(|p| (&p.controller, &p.state))
    }

    /// The current mode.
    pub fn mode(&self) -> Mode {
        self.mode
    }

    /// The counters.
    pub fn counters(&self) -> &Counters {
        &self.counters
    }

    /// Zeroes the counters (the tick index [`TickReport::t`] keeps running).
    pub fn reset_counters(&mut self) {
        self.counters = Counters::default();
    }

    /// The active configuration.
    pub fn controller(&self) -> &TwoDof<T> {
        &self.controller
    }

    /// The running controller state (read-only).
    pub fn state(&self) -> &TwoDofState<T, N> {
        &self.state
    }

    /// The loop settings.
    pub fn config(&self) -> &LoopConfig {
        &self.config
    }

    /// The pass detector.
    pub fn detector(&self) -> &LineDetector {
        &self.config.detector
    }

    /// Image bias Vb (no dither), V.
    pub fn vb(&self) -> f32 {
        self.state.vb().to_f32()
    }

    /// The last bias a `write_bias` accepted, V (NaN before the first).
    pub fn dac_volts(&self) -> f32 {
        self.dac_v
    }

    /// Number of ticks run (the next tick's index).
    pub fn tick_count(&self) -> u64 {
        self.ticks
    }
}
