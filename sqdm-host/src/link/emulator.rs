//! The emulated board: the firmware's logic — sqdm-core's controller in
//! sqdm-hal's [`SampleLoop`](sqdm_hal::sample_loop::SampleLoop), the
//! protocol [`Core`] and [`Handler`] — running on the host against the
//! plant model and a raster scan, in real time, faster, or as fast as
//! possible, and served over a pseudo-terminal, a TCP port or an
//! in-process pipe.
//!
//! ```text
//! tick thread (every Ts/speedup)         link thread (per served transport)
//!   lock core ─ Core::tick(front end) ─┐    read bytes (1 ms timeout)
//!   unlock                             │    Handler::receive → lock core (µs) → answer
//!   latency stats (lock wait, tick)    │    Handler::poll    → lock core (µs) → events
//!                                      └── the only shared state: Mutex<Core>
//! ```
//!
//! The scan: after `Arm` the tip is parked at the first pixel (the sweep
//! measures the spectrum there); the first `Start` after an arm starts
//! the raster frame from its first sample, with the noise stream of the
//! dip tracked (`scan_seed`), the DAC and the PLL settled at the armed
//! bias, exactly as the simulator starts a scan. When the frame's last
//! sample has been read, the last pass is closed into the line store.
//! While the loop does not run after the frame started (stopped, held on
//! a fault, a relock's sweep) the scan pauses with the tip where it is,
//! and goes on from there when the loop runs again.

use std::net::{SocketAddr, TcpListener};
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Mutex, MutexGuard};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use sqdm_core::{Dip, PotentialReference};
use sqdm_hal::emulation::{
    ConstantMap, EmulatedBusError, Injection, PlantFrontEnd, ScanGenerator, ScanParams,
};
use sqdm_hal::frontend::{
    BiasError, BiasOutput, BiasRange, DeltaFInput, LineDetector, Position, PositionInput, ReadError,
};
use sqdm_hal::protocol::{
    board, BoardParams, Capabilities, Core, Handler, Identity, Lock, WireError,
};
use sqdm_hal::sample_loop::{LoopConfig, NoDeadline, OverrunPolicy};

use serialport::SerialPort;

use super::error::LinkError;
use super::transport::{pipe, PipeTransport, SerialTransport, TcpTransport, Transport};
use crate::io::Map2;
use crate::params::ParamSet;
use crate::sim::map::DipGrid;
use crate::sim::run::SimConfig;
use crate::sim::sample::BuiltIn;
use crate::sim::scan::{minima, Microscope};

/// Feedforward and line capacity of the emulated board, bins.
pub const BINS: usize = 256;
/// Completed lines the emulated board keeps.
pub const LINES: usize = 128;
/// The emulated board's core.
pub type EmuCore = Core<f32, BINS, LINES>;
/// The emulated board's handler.
pub type EmuHandler = Handler<f32, BINS, LINES>;

/// How fast the emulated time runs.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pace {
    /// One tick every Ts.
    RealTime,
    /// One tick every Ts / factor.
    Speedup(f64),
    /// Ticks back to back (the link threads still get the lock between
    /// ticks).
    Fast,
}

impl std::str::FromStr for Pace {
    type Err = String;
    /// `real`, `fast`, or `xN` (e.g. `x10`).
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "real" => Ok(Pace::RealTime),
            "fast" => Ok(Pace::Fast),
            _ => s
                .strip_prefix('x')
                .and_then(|f| f.parse::<f64>().ok())
                .filter(|f| f.is_finite() && *f > 0.0)
                .map(Pace::Speedup)
                .ok_or_else(|| format!("{s:?}: use real, fast or xN (e.g. x10)")),
        }
    }
}

/// Everything the emulated board is made of.
#[derive(Clone, Debug)]
pub struct EmulatorConfig {
    /// Initial controller parameters (the law and its spectrum model).
    pub params: BoardParams,
    /// The emulated microscope: raster, sample, plant, noise seed (a scan
    /// of dip `d` draws `scan_seed(seed, d)`), window.
    pub microscope: Microscope,
    /// Bias at power-up, V.
    pub vb0: f32,
    /// Line detector hysteresis, Å.
    pub hysteresis: f32,
    /// Pace of emulated time.
    pub pace: Pace,
}

impl EmulatorConfig {
    /// The board `sqdm simulate` would be on `cfg`: the same microscope
    /// (sample, raster, plant, seed, window) and the controller of `law`
    /// on `dip` with the simulation's parameters and model, starting at the
    /// law's operating point. A recording of it equals the simulation's
    /// dip maps.
    pub fn from_sim(cfg: &SimConfig, dip: Dip, law: &str, pace: Pace) -> Result<Self, LinkError> {
        Self::of_setup(cfg.setup(dip, law)?, pace)
    }

    /// [`Self::from_sim`] of an interleaved simulation: both dips in one
    /// frame (its microscope repeats each line), the board set up for
    /// both. A recording of it equals the simulation's two dip maps.
    pub fn from_sim_interleaved(cfg: &SimConfig, law: &str, pace: Pace) -> Result<Self, LinkError> {
        Self::of_setup(cfg.interleaved_setup(law)?, pace)
    }

    fn of_setup(setup: crate::sim::scan::ScanSetup, pace: Pace) -> Result<Self, LinkError> {
        let params = setup.board_params();
        let vb0 = setup.operating_point()?.bias;
        Ok(Self {
            params,
            microscope: setup.microscope,
            vb0,
            hysteresis: setup.hysteresis,
            pace,
        })
    }

    /// A `pixels × pixels` scan of a built-in sample of side 600 Å, one
    /// pass per `pass_time` s, Ts = 5 ms (other periods: [`Self::small_at`]), the `sqdm` tracker on the
    /// negative dip with the paper's feedforward and limits, on the
    /// paper's plant, starting at the tracker's operating point.
    pub fn small(
        sample: BuiltIn,
        pixels: u16,
        pass_time: f32,
        pace: Pace,
    ) -> Result<Self, LinkError> {
        Self::small_at(sample, pixels, pass_time, pace, 5e-3)
    }

    /// [`Self::small`] sampled every `ts` s (the board's loop and the
    /// plant alike).
    pub fn small_at(
        sample: BuiltIn,
        pixels: u16,
        pass_time: f32,
        pace: Pace,
        ts: f64,
    ) -> Result<Self, LinkError> {
        let length = 600.0f32;
        let built = sample.build(
            usize::from(pixels),
            f64::from(length),
            &PotentialReference::paper(),
        )?;
        let mut cfg = SimConfig::paper(built);
        cfg.scan_time_s = 2.0 * f64::from(pixels) * f64::from(pass_time);
        cfg.params = ParamSet::paper();
        cfg.ts = ts;
        // The board's own default tracker.
        let mut s = Self::from_sim(&cfg, Dip::Negative, "tracker", pace)?;
        s.params.controller.feedback =
            sqdm_core::FeedbackParams::default_for("tracker", Dip::Negative, ts as f32)
                .ok_or_else(|| LinkError::Invalid("no tracker".into()))?;
        s.vb0 = s.params.operating_point()?.bias;
        Ok(s)
    }

    /// Injects a jump of the dips (`sqdm emulate --fault
    /// dip-jump:LINE:WIDTHS`, a tip change): from image line `line`
    /// (0-based) on, each dip sits `widths` of its own width (the plant's
    /// w∓) further, for the rest of the frame. The truth
    /// ([`Self::truth`]) includes it: it is what the plant does.
    pub fn with_dip_jump(mut self, line: u16, widths: f32) -> Result<Self, LinkError> {
        let m = &mut self.microscope;
        if line >= m.map.height() {
            return Err(LinkError::Invalid(format!(
                "dip-jump line {line}: the scan has lines 0..{}",
                m.map.height()
            )));
        }
        if !(widths.is_finite() && widths.abs() <= 1000.0 && widths != 0.0) {
            return Err(LinkError::Invalid(format!(
                "dip-jump widths {widths}: must be a non-zero number of dip widths within ±1000"
            )));
        }
        let s = m.plant.spectrum;
        m.map = m.map.with_jump(
            line,
            sqdm_core::DipPositions {
                v_neg: widths * s.w_neg,
                v_pos: widths * s.w_pos,
            },
        );
        Ok(self)
    }

    /// The bias the configured law settles at on the first pixel.
    pub fn operating_point(&self) -> Result<f32, LinkError> {
        Ok(self.params.operating_point()?.bias)
    }

    /// The spectrum minima next to each dip at every pixel, on the plant's
    /// (true) spectrum: what the board's images are judged against
    /// (`vneg.npy`, `vpos.npy` of `sqdm emulate --truth`). Of the sample
    /// as it is when the board starts: a drifting sample moves away from it
    /// (the drift's clock is the board's emulated time since its start).
    pub fn truth(&self) -> Result<(Map2, Map2), LinkError> {
        let m = &self.microscope;
        let spectrum = sqdm_core::Spectrum::new(m.plant.spectrum)?;
        let (w, h) = (usize::from(m.map.width()), usize::from(m.map.height()));
        let x = f64::from(m.scan.length) * 1e-10;
        let y = x * h as f64 / w as f64;
        let map = |dip| -> Result<Map2, LinkError> {
            let v = minima(&spectrum, dip, m.map.dips())?;
            Map2::new(w, h, v, x, y).map_err(|e| LinkError::Invalid(e.to_string()))
        };
        Ok((map(Dip::Negative)?, map(Dip::Positive)?))
    }
}

/// The emulator's identity.
pub fn identity() -> Identity {
    let mut version = [0u16; 3];
    for (v, part) in version.iter_mut().zip(env!("CARGO_PKG_VERSION").split('.')) {
        *v = part.parse().unwrap_or(0);
    }
    Identity::of_board::<BINS, LINES>(
        "sqdm-emulator",
        version,
        "host emulation",
        Capabilities::SWEEP
            | Capabilities::TELEMETRY
            | Capabilities::LINES
            | Capabilities::EMULATED,
        "f32",
    )
}

// ---- front end ------------------------------------------------------------

/// The tip parked over the scan's first sample (before a scan starts:
/// after an arm, during a sweep): the plant's Δf with its own noise
/// stream, the position of the scan's first sample (so the line detector
/// starts where a scan starts).
struct Parked {
    fe: PlantFrontEnd<ConstantMap>,
    position: Position,
}

enum Front {
    Parked(Box<Parked>),
    Scanning(Box<PlantFrontEnd<DipGrid>>),
}

impl Front {
    fn applied(&self) -> f32 {
        match self {
            Front::Parked(p) => p.fe.applied_bias(),
            Front::Scanning(f) => f.applied_bias(),
        }
    }

    fn inject(&mut self, i: Injection) {
        match self {
            Front::Parked(p) => p.fe.inject(i),
            Front::Scanning(f) => f.inject(i),
        }
    }

    /// The frame's last sample has been read (the last pass is over).
    fn finished(&self) -> bool {
        match self {
            Front::Parked(_) => false,
            Front::Scanning(f) => f.scan().at_frame_end(),
        }
    }
}

impl DeltaFInput for Front {
    type Error = EmulatedBusError;
    fn read_delta_f(&mut self) -> Result<f32, ReadError<EmulatedBusError>> {
        match self {
            Front::Parked(p) => p.fe.read_delta_f(),
            Front::Scanning(f) => f.read_delta_f(),
        }
    }
}

impl PositionInput for Front {
    type Error = EmulatedBusError;
    fn read_position(&mut self) -> Result<Position, ReadError<EmulatedBusError>> {
        match self {
            Front::Parked(p) => {
                // Injections still apply; the position is the parked one.
                p.fe.read_position().map(|_| p.position)
            }
            Front::Scanning(f) => f.read_position(),
        }
    }
}

impl BiasOutput for Front {
    type Error = EmulatedBusError;
    fn write_bias(&mut self, volts: f32) -> Result<f32, BiasError<EmulatedBusError>> {
        match self {
            Front::Parked(p) => p.fe.write_bias(volts),
            Front::Scanning(f) => f.write_bias(volts),
        }
    }
    fn bias_range(&self) -> BiasRange {
        match self {
            Front::Parked(p) => p.fe.bias_range(),
            Front::Scanning(f) => f.bias_range(),
        }
    }
}

/// The parked tip at emulated time `clock` s (since the board started):
/// over the scan's first sample, the dips there as the drift has moved
/// them by then (held while parked).
fn parked(cfg: &EmulatorConfig, ts: f32, vb: f32, clock: f64) -> Result<Front, LinkError> {
    let m = &cfg.microscope;
    // A one-pixel "scan" that would take 2³⁰ samples: the tip stays put.
    let scan = ScanGenerator::new(
        ScanParams::new(m.scan.length, 1, 1, ts * (1u32 << 30) as f32),
        ts,
    )?;
    let first = ScanGenerator::new(m.scan, ts)?.point();
    let here = ConstantMap(if m.drift.is_still() {
        m.map.pixel(0, 0)
    } else {
        let first = ScanGenerator::new(m.scan, ts)?.point();
        m.drift
            .starting_at(clock)
            .dips_at(&m.map, &first, 0.0, &m.scan)
    });
    Ok(Front::Parked(Box::new(Parked {
        fe: PlantFrontEnd::new(
            &m.plant,
            m.seed ^ 0x9E37_79B9_7F4A_7C15,
            vb,
            scan,
            here,
            m.bias_window()?,
        )?,
        position: Position {
            x_angstrom: first.x,
            y_angstrom: first.y,
        },
    })))
}

/// The scanning front end of `dip`: the microscope at the scan's first
/// sample, with the dip's noise stream; the sample drifted for `clock` s,
/// the emulated time since the board started (so a V⁺ frame started after
/// a V⁻ one sees the sample drifted on by the time between their starts).
fn scanning(
    cfg: &EmulatorConfig,
    ts: f32,
    dip: Dip,
    vb: f32,
    clock: f64,
) -> Result<Front, LinkError> {
    let mut m = cfg.microscope.clone();
    m.ts = ts;
    Ok(Front::Scanning(Box::new(m.front_end_at(dip, vb, clock)?)))
}

// ---- statistics -------------------------------------------------------------

/// Timing of the tick thread (nanoseconds, since start or reset).
#[derive(Debug, Default)]
struct Timing {
    ticks: AtomicU64,
    tick_ns_max: AtomicU64,
    tick_ns_sum: AtomicU64,
    lock_wait_ns_max: AtomicU64,
    lock_wait_ns_sum: AtomicU64,
    late_ns_max: AtomicU64,
    late_ticks: AtomicU64,
}

/// A snapshot of the tick thread's timing.
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct TimingSnapshot {
    /// Ticks run.
    pub ticks: u64,
    /// Longest tick (lock held by the tick thread), µs.
    pub tick_us_max: f64,
    /// Mean tick, µs.
    pub tick_us_mean: f64,
    /// Longest wait for the core lock at a tick (the link side holding
    /// it): the latency link handling adds to the loop, µs.
    pub lock_wait_us_max: f64,
    /// Mean lock wait, µs.
    pub lock_wait_us_mean: f64,
    /// Largest lateness of a tick start against its schedule, µs
    /// (real-time paces only; includes OS scheduling).
    pub late_us_max: f64,
    /// Ticks that started more than one period late.
    pub late_ticks: u64,
}

impl Timing {
    fn snapshot(&self) -> TimingSnapshot {
        let ticks = self.ticks.load(Ordering::Relaxed);
        let n = ticks.max(1) as f64;
        let us = |a: &AtomicU64| a.load(Ordering::Relaxed) as f64 / 1e3;
        TimingSnapshot {
            ticks,
            tick_us_max: us(&self.tick_ns_max),
            tick_us_mean: us(&self.tick_ns_sum) / n,
            lock_wait_us_max: us(&self.lock_wait_ns_max),
            lock_wait_us_mean: us(&self.lock_wait_ns_sum) / n,
            late_us_max: us(&self.late_ns_max),
            late_ticks: self.late_ticks.load(Ordering::Relaxed),
        }
    }

    fn reset(&self) {
        for a in [
            &self.ticks,
            &self.tick_ns_max,
            &self.tick_ns_sum,
            &self.lock_wait_ns_max,
            &self.lock_wait_ns_sum,
            &self.late_ns_max,
            &self.late_ticks,
        ] {
            a.store(0, Ordering::Relaxed);
        }
    }
}

// ---- the board ------------------------------------------------------------------

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|p| p.into_inner())
}

/// [`Lock`] over the emulator's mutex.
#[derive(Clone, Copy)]
pub struct CoreLock<'a>(pub &'a Mutex<EmuCore>);

impl Lock<EmuCore> for CoreLock<'_> {
    fn with<R>(&mut self, f: impl FnOnce(&mut EmuCore) -> R) -> R {
        f(&mut lock(self.0))
    }
}

struct Shared {
    core: Mutex<EmuCore>,
    handler: Mutex<EmuHandler>,
    stop: AtomicBool,
    timing: Timing,
    injections: Mutex<Vec<Injection>>,
    frame_done: AtomicBool,
    /// The emulated time (the drift's clock) at the last frame's start, µs.
    frame_start_us: AtomicU64,
    clients: AtomicU64,
}

/// A running emulated board. Dropping it stops its threads.
pub struct EmulatedBoard {
    shared: Arc<Shared>,
    config: EmulatorConfig,
    threads: Vec<JoinHandle<()>>,
}

impl EmulatedBoard {
    /// Builds the board from `config` and starts its tick thread.
    pub fn start(config: EmulatorConfig) -> Result<Self, LinkError> {
        let detector = LineDetector::new(config.hysteresis)
            .map_err(|e| LinkError::Invalid(format!("hysteresis: {e:?}")))?;
        let mut loop_config = LoopConfig::new(config.microscope.bias_window()?, detector);
        // The host's scheduler, not the loop, is late: never hold for it.
        loop_config.overruns = OverrunPolicy::CountOnly;
        let (core, handler) =
            board::<f32, BINS, LINES>(config.params, loop_config, config.vb0, identity())
                .map_err(|e: WireError| LinkError::Invalid(e.to_string()))?;
        let front = parked(&config, config.params.controller.ts, config.vb0, 0.0)?;
        let shared = Arc::new(Shared {
            core: Mutex::new(core),
            handler: Mutex::new(handler),
            stop: AtomicBool::new(false),
            timing: Timing::default(),
            injections: Mutex::new(Vec::new()),
            frame_done: AtomicBool::new(false),
            frame_start_us: AtomicU64::new(0),
            clients: AtomicU64::new(0),
        });
        let s = shared.clone();
        let cfg = config.clone();
        let tick = std::thread::Builder::new()
            .name("sqdm-emu-tick".into())
            .spawn(move || tick_thread(&s, &cfg, front))
            .map_err(|e| LinkError::Invalid(e.to_string()))?;
        Ok(Self {
            shared,
            config,
            threads: vec![tick],
        })
    }

    /// The configuration.
    pub fn config(&self) -> &EmulatorConfig {
        &self.config
    }

    /// Serves the protocol on `transport` in a new thread until the
    /// transport fails or the board stops.
    pub fn serve(&mut self, transport: Box<dyn Transport>) {
        let s = self.shared.clone();
        if let Ok(h) = std::thread::Builder::new()
            .name("sqdm-emu-link".into())
            .spawn(move || {
                let _ = serve_loop(&s, transport);
            })
        {
            self.threads.push(h);
        }
    }

    /// An in-process link: the returned end talks to the board.
    pub fn connect_in_process(&mut self) -> PipeTransport {
        let (board_end, host_end) = pipe("in-process");
        self.serve(Box::new(board_end));
        host_end
    }

    /// Serves on a new pseudo-terminal; returns the path a client opens
    /// (like a USB serial device).
    pub fn serve_pty(&mut self) -> Result<String, LinkError> {
        let (master, slave) =
            serialport::TTYPort::pair().map_err(|e| LinkError::Invalid(format!("pty: {e}")))?;
        let path = slave
            .name()
            .ok_or_else(|| LinkError::Invalid("pty without a name".into()))?;
        let s = self.shared.clone();
        let name = path.clone();
        let h = std::thread::Builder::new()
            .name("sqdm-emu-pty".into())
            .spawn(move || {
                // Keeping the slave open keeps the master readable while no
                // client has the device open (no EIO between clients).
                let _keep = slave;
                let t = SerialTransport::new(Box::new(master), name);
                let _ = serve_loop(&s, Box::new(t));
            })
            .map_err(|e| LinkError::Invalid(e.to_string()))?;
        self.threads.push(h);
        Ok(path)
    }

    /// Serves on a TCP port (one client at a time; the next one is
    /// accepted when it leaves); returns the bound address.
    pub fn serve_tcp(&mut self, addr: &str) -> Result<SocketAddr, LinkError> {
        let io = |e: std::io::Error| LinkError::Invalid(format!("{addr}: {e}"));
        let listener = TcpListener::bind(addr).map_err(io)?;
        let local = listener.local_addr().map_err(io)?;
        listener.set_nonblocking(true).map_err(io)?;
        let s = self.shared.clone();
        let h = std::thread::Builder::new()
            .name("sqdm-emu-tcp".into())
            .spawn(move || {
                while !s.stop.load(Ordering::Relaxed) {
                    match listener.accept() {
                        Ok((stream, peer)) => {
                            let _ = stream.set_nonblocking(false);
                            if let Ok(t) = TcpTransport::from_stream(stream, &peer.to_string()) {
                                let _ = serve_loop(&s, Box::new(t));
                            }
                        }
                        Err(_) => std::thread::sleep(Duration::from_millis(5)),
                    }
                }
            })
            .map_err(|e| LinkError::Invalid(e.to_string()))?;
        self.threads.push(h);
        Ok(local)
    }

    /// Runs `f` on the core (tests: inspect the loop directly).
    pub fn with_core<R>(&self, f: impl FnOnce(&mut EmuCore) -> R) -> R {
        f(&mut lock(&self.shared.core))
    }

    /// Arms a one-shot converter failure of the emulated front end.
    pub fn inject(&self, injection: Injection) {
        lock(&self.shared.injections).push(injection);
    }

    /// The board's emulated time since it started (the drift's clock) at
    /// the start of the last raster frame, s.
    pub fn frame_started_at(&self) -> f64 {
        self.shared.frame_start_us.load(Ordering::Relaxed) as f64 * 1e-6
    }

    /// Whether the raster frame since the last arm is complete.
    pub fn frame_done(&self) -> bool {
        self.shared.frame_done.load(Ordering::Relaxed)
    }

    /// Links served so far (connections accepted, pty or pipe threads).
    pub fn clients(&self) -> u64 {
        self.shared.clients.load(Ordering::Relaxed)
    }

    /// Tick timing since start or the last reset.
    pub fn timing(&self) -> TimingSnapshot {
        self.shared.timing.snapshot()
    }

    /// Zeroes the timing statistics.
    pub fn reset_timing(&self) {
        self.shared.timing.reset();
    }

    /// Stops the threads (also on drop).
    pub fn shutdown(&mut self) {
        self.shared.stop.store(true, Ordering::Relaxed);
        for t in self.threads.drain(..) {
            let _ = t.join();
        }
    }
}

impl Drop for EmulatedBoard {
    fn drop(&mut self) {
        self.shutdown();
    }
}

fn max_into(a: &AtomicU64, v: u64) {
    a.fetch_max(v, Ordering::Relaxed);
}

fn tick_thread(s: &Shared, cfg: &EmulatorConfig, mut front: Front) {
    let mut arms_seen = lock(&s.core).arms();
    let mut ts = cfg.params.controller.ts;
    let mut scanning_started = false;
    let mut next = Instant::now();
    let mut n: u64 = 0;
    // Emulated time since the start, s: the drift's clock (a sum of the
    // sample periods ticked, so a Ts change keeps it right).
    let mut clock = 0.0f64;
    while !s.stop.load(Ordering::Relaxed) {
        let want = Instant::now();
        let mut core = lock(&s.core);
        let got = Instant::now();
        // Front-end transitions (arm, start, Ts change).
        if core.arms() != arms_seen || core.ts() != ts {
            arms_seen = core.arms();
            ts = core.ts();
            if let Ok(f) = parked(cfg, ts, front.applied(), clock) {
                front = f;
            }
            scanning_started = false;
            s.frame_done.store(false, Ordering::Relaxed);
        }
        if !scanning_started && core.sample_loop().mode().is_running() {
            // The first start after an arm starts the frame, with the noise
            // stream of the dip the loop tracks, the DAC and the PLL settled
            // at the armed bias (also when no tick wrote it between the arm
            // and the start: the run must not depend on that race).
            let dip = core.sample_loop().controller().params().dip;
            let vb = core.sample_loop().vb();
            if let Ok(f) = scanning(cfg, ts, dip, vb, clock) {
                front = f;
                scanning_started = true;
                s.frame_start_us
                    .store((clock * 1e6) as u64, Ordering::Relaxed);
            }
        }
        if let Front::Scanning(f) = &mut front {
            // The scan waits while the loop does not run (stopped, held, a
            // relock's sweep), as a scan controller pauses with its loop.
            f.set_paused(!core.sample_loop().mode().is_running());
        }
        if let Ok(mut pending) = s.injections.try_lock() {
            for i in pending.drain(..) {
                front.inject(i);
            }
        }
        core.tick(&mut front, &mut NoDeadline);
        clock += f64::from(ts);
        if front.finished() && !s.frame_done.load(Ordering::Relaxed) {
            core.end_pass();
            s.frame_done.store(true, Ordering::Relaxed);
        }
        drop(core);
        let done = Instant::now();
        let t = &s.timing;
        t.ticks.fetch_add(1, Ordering::Relaxed);
        let tick_ns = (done - got).as_nanos() as u64;
        let wait_ns = (got - want).as_nanos() as u64;
        max_into(&t.tick_ns_max, tick_ns);
        t.tick_ns_sum.fetch_add(tick_ns, Ordering::Relaxed);
        max_into(&t.lock_wait_ns_max, wait_ns);
        t.lock_wait_ns_sum.fetch_add(wait_ns, Ordering::Relaxed);
        n += 1;
        let period = match cfg.pace {
            Pace::RealTime => Some(f64::from(ts)),
            Pace::Speedup(k) => Some(f64::from(ts) / k),
            Pace::Fast => None,
        };
        match period {
            Some(p) => {
                let period = Duration::from_secs_f64(p);
                let late = want.saturating_duration_since(next);
                max_into(&t.late_ns_max, late.as_nanos() as u64);
                if late > period {
                    t.late_ticks.fetch_add(1, Ordering::Relaxed);
                }
                next += period;
                let now = Instant::now();
                if now < next {
                    std::thread::sleep(next - now);
                } else if now > next + 20 * period {
                    // Far behind (a suspended process): do not race to catch up.
                    next = now;
                }
            }
            None => {
                if n % 64 == 0 {
                    std::thread::yield_now();
                }
            }
        }
    }
}

fn serve_loop(s: &Shared, mut transport: Box<dyn Transport>) -> std::io::Result<()> {
    s.clients.fetch_add(1, Ordering::Relaxed);
    transport.set_timeout(Duration::from_millis(1))?;
    let mut buf = [0u8; 4096];
    while !s.stop.load(Ordering::Relaxed) {
        let n = transport.read_some(&mut buf)?;
        let mut handler = lock(&s.handler);
        let mut send = |frame: &[u8]| transport.write_all_bytes(frame).is_ok();
        if n > 0 {
            handler.receive(buf.get(..n).unwrap_or(&[]), CoreLock(&s.core), &mut send);
        }
        handler.poll(CoreLock(&s.core), &mut send);
    }
    Ok(())
}
