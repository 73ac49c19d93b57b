//! The messages: requests, responses, events and the types they carry.
//!
//! Every message is a serde type encoded with postcard (varint integers,
//! little-endian IEEE `f32`, enum variants as a varint index, in the
//! order declared here; **new variants are only ever appended**, so an
//! older peer answers a newer request with
//! [`WireError::UnknownRequest`] instead of misreading it). All sizes are
//! bounded: strings and lists are `heapless` with a fixed capacity, and
//! every message fits [`MAX_PAYLOAD`](super::MAX_PAYLOAD) (tested).

use heapless::{String, Vec};
use serde::{Deserialize, Serialize};
use sqdm_core::{
    ControllerParams, Dip, Direction, Faults, FeedbackParams, FeedforwardParams, LimitParams,
    OperatingPoint, ParamError, Problem, SpectrumModel,
};

use crate::sample_loop::{ConfigError, Counters, Mode};

/// Magic number of [`Identity::magic`]: `"SQDM"` in ASCII, big-endian.
pub const MAGIC: u32 = 0x5351_444D;
/// Samples per [`Event::Telemetry`] frame.
pub const TELEMETRY_BATCH: usize = 12;
/// Values per [`LineChunk`].
pub const LINE_CHUNK: usize = 64;
/// Points per [`SweepChunk`].
pub const SWEEP_CHUNK: usize = 32;
/// Capacity of a dotted parameter name on the wire.
pub const FIELD_LEN: usize = 32;

/// Every parameter of the board's controller: sqdm-core's own types on the
/// wire, not a copy. The wire carries the law that runs (and only it); a
/// host that edits a parameter of another law switches the law first.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[serde(deny_unknown_fields)]
pub struct BoardParams {
    /// Sample period, dip, the feedback law with its parameters,
    /// feedforward (also the board's line recorder layout: one image pixel
    /// per bin) and limits. Ts changes only while the loop is not running
    /// (the board's timer sets it).
    pub controller: ControllerParams,
    /// The spectrum model the law is built on: the (fitted) spectrum and
    /// the dip positions at the first pixel. The tracker removes its
    /// background; the STC resolves its reference point on it; every law's
    /// start bias comes from it.
    pub model: SpectrumModel,
    /// An interleaved scan of both dips: the second dip's controller,
    /// scanned after `controller`'s on every line (the scanner repeats
    /// each line; see `SampleLoop::interleaved`). `None`: one dip. Added
    /// in protocol version 6.
    #[serde(default)]
    pub interleave: Option<Interleave>,
}

/// The second dip of an interleaved scan ([`BoardParams::interleave`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[serde(deny_unknown_fields)]
pub struct Interleave {
    /// The other dip's controller: the same Ts and feedforward bins
    /// (`x_start`, `x_end`, `bins`) as the first.
    pub controller: ControllerParams,
    /// The spectrum model it is built on: its own (a lock fits the
    /// background locally around each dip, and one dip's local background
    /// is no background at the other).
    pub model: SpectrumModel,
    /// How long the bias is held after the ramp to a dip, for the PLL to
    /// settle, s (`0 … 60`; ten PLL time constants leave e⁻¹⁰ of the
    /// switch's transient).
    pub settle_s: f32,
}

impl Interleave {
    /// The settling in samples of `ts`, checked (`interleave.settle_s`).
    pub fn settle_samples(&self, ts: f32) -> Result<u32, ParamError> {
        ParamError::check("interleave.settle_s", self.settle_s, 0.0, 60.0)?;
        // ≤ 60 s / 10 µs: fits a u32.
        Ok((self.settle_s / ts + 0.5) as u32)
    }
}

impl BoardParams {
    /// The default sample period, s: the paper's 5 ms.
    pub const TS: f32 = 5e-3;

    /// `feedback` on `dip`, Ts = 5 ms, one feedforward bin per pixel of a
    /// `pixels`-wide line of `length` Å (window 5) from the law's own
    /// source (`FeedbackParams::default_feedforward_source`), default
    /// limits, the paper's Tab. I as the model.
    pub fn new(dip: Dip, feedback: FeedbackParams, length: f32, pixels: u16) -> Self {
        Self {
            controller: ControllerParams {
                ts: Self::TS,
                dip,
                feedback,
                feedforward: FeedforwardParams {
                    source: feedback.default_feedforward_source(),
                    ..FeedforwardParams::per_pixel(length, pixels, 5)
                },
                limits: LimitParams::default(),
            },
            model: SpectrumModel::paper(),
            interleave: None,
        }
    }

    /// The default board set-up: the `sqdm` tracker on `dip` (see
    /// [`BoardParams::new`]).
    pub fn tracker(dip: Dip, length: f32, pixels: u16) -> Self {
        let feedback = FeedbackParams::Tracker(sqdm_core::TrackerParams::adaptive(dip, Self::TS));
        Self::new(dip, feedback, length, pixels)
    }

    /// Where the law settles at the model's first pixel (the bias `Arm`
    /// without a bias starts at).
    pub fn operating_point(&self) -> Result<OperatingPoint, ParamError> {
        self.controller
            .operating_point(&self.model.build()?, self.model.dips)
    }

    /// The same set-up scanning both dips interleaved: `self`'s dip first
    /// on every line, then the other's with `second` (its own feedback,
    /// `self`'s Ts, feedforward, limits and model), the PLL given
    /// `settle_s` s after each ramp.
    pub fn interleaved(self, second: FeedbackParams, settle_s: f32) -> Self {
        let dip = match self.controller.dip {
            Dip::Negative => Dip::Positive,
            Dip::Positive => Dip::Negative,
        };
        Self {
            interleave: Some(Interleave {
                controller: ControllerParams {
                    dip,
                    feedback: second,
                    ..self.controller
                },
                model: self.model,
                settle_s,
            }),
            ..self
        }
    }
}

/// A local spectrum sweep (procedure step 1): the board steps Vb from
/// `from` to `to` in `points` steps, waits `settle` samples at each, then
/// averages `average` Δf samples. Only while the loop is not running.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SweepRequest {
    /// First bias, V (inside the clamp).
    pub from: f32,
    /// Last bias, V (inside the clamp).
    pub to: f32,
    /// Number of points, 2 ..= the board's sweep capacity.
    pub points: u16,
    /// Samples to wait after each step before averaging (0 ..= 10 000).
    pub settle: u16,
    /// Samples averaged per point (1 ..= 10 000).
    pub average: u16,
}

/// One measured point of a sweep.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SweepPoint {
    /// Point index, 0-based.
    pub index: u16,
    /// The bias the DAC accepted, V.
    pub vb: f32,
    /// Mean Δf, Hz (NaN if every read failed).
    pub delta_f: f32,
}

/// Where a sweep is.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
#[serde(rename_all = "snake_case")]
pub enum SweepState {
    /// No sweep since boot or arm.
    None,
    /// Measuring.
    Running,
    /// All points measured; the DAC is back at the loop's bias.
    Done,
    /// Stopped early (request, or a bias write failed); the points so far
    /// are kept.
    Aborted,
}

/// Requests (host → board). See the module docs of
/// [`protocol`](super) for what each one answers.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
// `SetParams` carries both dips' controllers and models (268 bytes); a
// board without an allocator cannot box it, and decodes one request at a
// time in its main context.
#[allow(clippy::large_enum_variant)]
pub enum Request {
    /// Liveness: answered with [`Response::Pong`] carrying the nonce.
    Ping {
        /// Echoed back.
        nonce: u32,
    },
    /// [`Response::Identity`].
    Identify,
    /// [`Response::Params`]: the active parameters.
    GetParams,
    /// Validate and apply a whole parameter set ([`Response::Applied`]).
    SetParams(BoardParams),
    /// Not while running: restart at bias `vb` (procedure step 2), clear
    /// the recorded lines and the sweep ([`Response::Mode`]).
    Arm {
        /// Starting bias, V (inside the clamp); `None`: the law's operating
        /// point at the model's first pixel ([`BoardParams::operating_point`]).
        vb: Option<f32>,
    },
    /// Start or resume the loop (clears latched faults) ([`Response::Mode`]).
    Start,
    /// Relock (protocol version 4): not while running or sweeping, move
    /// the loop's bias to `vb`, clear the latched faults (a lost dip) and
    /// start the loop there, keeping the feedforward, the recorded lines
    /// and the scan ([`Response::Mode`]). Sent after pushing the spectrum
    /// model of a new sweep.
    Resume {
        /// Bias to resume at, V (inside the clamp); `None`: the law's
        /// operating point on the model.
        vb: Option<f32>,
    },
    /// Stop: hold Vb (SafeHold, commanded), abort a sweep ([`Response::Mode`]).
    Stop,
    /// Switch the feedforward on or off, bumpless ([`Response::Ack`]).
    SetFeedforward {
        /// On or off.
        enabled: bool,
    },
    /// Start a spectrum sweep ([`Response::Ack`]); points follow as
    /// [`Event::Sweep`] and can be fetched with `GetSweep`.
    Sweep(SweepRequest),
    /// Abort a running sweep ([`Response::Ack`]).
    AbortSweep,
    /// Fetch sweep points from `offset` ([`Response::Sweep`]).
    GetSweep {
        /// First point index.
        offset: u16,
    },
    /// Telemetry every `decimation`-th sample (0: off) ([`Response::Ack`]).
    Subscribe {
        /// Decimation factor.
        decimation: u16,
    },
    /// [`Response::Status`]: mode, counters, faults.
    Status,
    /// Fetch part of a completed line ([`Response::Line`]).
    GetLine {
        /// Pass index (0-based, as counted by the board's line detector).
        pass: u32,
        /// First pixel.
        offset: u16,
    },
    /// Zero the loop and link counters ([`Response::Ack`]).
    ResetCounters,
    /// Processor in the loop (boards with [`Capabilities::PIL`]): one
    /// sample measured by the host; the board runs one tick of its loop on
    /// it at once and answers [`Response::PilBias`]. Others answer
    /// [`WireError::UnknownRequest`].
    PilSample(PilSample),
    /// Close the pass being recorded into the line store (the frame ended:
    /// no turn follows the last pass) ([`Response::Ack`]).
    EndPass,
}

impl Request {
    /// Whether sending the request twice has the effect of sending it once
    /// (the host may retry it after a timeout).
    pub fn is_idempotent(&self) -> bool {
        !matches!(
            self,
            Request::Arm { .. }
                | Request::Resume { .. }
                | Request::Sweep(_)
                | Request::ResetCounters
        )
    }
}

/// One sample of the processor-in-the-loop link ([`Request::PilSample`]):
/// what the board's converters would have read at this sample instant.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PilSample {
    /// The host's sample index, echoed in [`PilBias::tick`]. A sample with
    /// the index of the previous one is a retry: the board answers it again
    /// without ticking (so the request is idempotent).
    pub tick: u32,
    /// Δf, Hz.
    pub delta_f: f32,
    /// Fast-axis position, Å.
    pub x: f32,
    /// Slow-axis position, Å.
    pub y: f32,
    /// Read failures of this sample ([`PilSample::DELTA_F_FAILED`], …;
    /// 0 = every read succeeded).
    pub flags: u8,
}

impl PilSample {
    /// The Δf read failed on the converter or its bus.
    pub const DELTA_F_FAILED: u8 = 1 << 0;
    /// The Δf converter returned an end code (`delta_f` is the clipped value).
    pub const DELTA_F_SATURATED: u8 = 1 << 1;
    /// The position read failed on the converter or its bus.
    pub const POSITION_FAILED: u8 = 1 << 2;
    /// A position converter returned an end code.
    pub const POSITION_SATURATED: u8 = 1 << 3;
}

/// The board's answer to a [`PilSample`]: what its loop wrote to the DAC.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct PilBias {
    /// [`PilSample::tick`] of the sample answered.
    pub tick: u32,
    /// Whether the tick wrote the bias (the host applies `vb_mod` from the
    /// next sample instant on; otherwise the DAC keeps its value).
    pub wrote: bool,
    /// The bias on the DAC after the tick, V (NaN before the first write).
    pub vb_mod: f32,
    /// Image bias Vb (no dither), V.
    pub vb: f32,
    /// [`StateCode`] after the tick.
    pub state: u8,
    /// Latched fault bits ([`Faults`]).
    pub faults: u8,
    /// Scan passes the board's line detector has seen.
    pub passes: u32,
}

/// What the board is and can do.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Identity {
    /// [`MAGIC`].
    pub magic: u32,
    /// [`PROTOCOL_VERSION`](super::PROTOCOL_VERSION) of the board.
    pub protocol: u8,
    /// Firmware name.
    pub firmware: String<16>,
    /// Firmware version (major, minor, patch).
    pub version: [u16; 3],
    /// Board description.
    pub board: String<24>,
    /// [`Capabilities`] bits.
    pub capabilities: u32,
    /// Feedforward / line capacity, bins.
    pub bins: u16,
    /// Completed lines kept.
    pub lines: u16,
    /// Telemetry ring capacity, samples.
    pub telemetry: u16,
    /// Sweep capacity, points.
    pub sweep_points: u16,
    /// Numeric type of the loop: `f32` or `fx` (I24F40).
    pub numeric: String<8>,
}

impl Identity {
    /// The identity of a board serving a core of `N` feedforward bins and
    /// `L` kept lines ([`board()`](super::board())): this crate's magic,
    /// protocol version, telemetry ring and sweep capacity, and the given
    /// names (cut to their fields' capacity: 16, 24 and 8 bytes).
    pub fn of_board<const N: usize, const L: usize>(
        firmware: &str,
        version: [u16; 3],
        board: &str,
        capabilities: u32,
        numeric: &str,
    ) -> Self {
        fn text<const C: usize>(s: &str) -> String<C> {
            let mut h = String::new();
            for c in s.chars() {
                if h.push(c).is_err() {
                    break;
                }
            }
            h
        }
        let count = |n: usize| u16::try_from(n).unwrap_or(u16::MAX);
        Self {
            magic: super::MAGIC,
            protocol: super::PROTOCOL_VERSION,
            firmware: text(firmware),
            version,
            board: text(board),
            capabilities,
            bins: count(N),
            lines: count(L),
            telemetry: count(super::TELEMETRY_RING),
            sweep_points: count(super::SWEEP_CAPACITY),
            numeric: text(numeric),
        }
    }
}

/// Capability bits of [`Identity::capabilities`].
pub struct Capabilities;

impl Capabilities {
    /// Spectrum sweeps.
    pub const SWEEP: u32 = 1 << 0;
    /// Telemetry subscription.
    pub const TELEMETRY: u32 = 1 << 1;
    /// Line recording and fetch.
    pub const LINES: u32 = 1 << 2;
    /// The microscope is emulated (plant model and scan generator).
    pub const EMULATED: u32 = 1 << 3;
    /// Processor in the loop: samples arrive over the link.
    pub const PIL: u32 = 1 << 4;
}

/// What a parameter change did.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Applied {
    /// The feedforward buffers were emptied (layout or source changed).
    pub feedforward_cleared: bool,
    /// The ESC restarted (re-primed).
    pub feedback_restarted: bool,
    /// The sample period changed (the loop was rebuilt at its bias).
    pub ts_changed: bool,
}

/// Telemetry of one sample.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TelemetrySample {
    /// Tick index since boot (t = tick · Ts).
    pub tick: u32,
    /// Image bias Vb, V.
    pub vb: f32,
    /// Bias on the DAC, V.
    pub vb_mod: f32,
    /// Δf, Hz.
    pub delta_f: f32,
    /// x, Å.
    pub x: f32,
    /// y, Å.
    pub y: f32,
    /// Controller error (ESC: ĝ, Hz/V; STC: e_f, Hz).
    pub error: f32,
    /// [`StateCode`].
    pub state: u8,
    /// Latched fault bits ([`Faults`]).
    pub faults: u8,
}

/// The compact loop state of [`TelemetrySample::state`].
pub struct StateCode;

impl StateCode {
    /// Idle.
    pub const IDLE: u8 = 0;
    /// Running.
    pub const RUNNING: u8 = 1;
    /// SafeHold.
    pub const HOLD: u8 = 2;
    /// Sweeping (loop not running).
    pub const SWEEP: u8 = 3;
    /// Running, re-acquiring a lost dip (the bias is no measurement).
    /// Added in protocol version 4.
    pub const RECOVERING: u8 = 4;
    /// Running, the re-acquisition's whole range searched in vain
    /// (`BoardStatus::dip_lost`). Added in protocol version 4.
    pub const DIP_LOST: u8 = 5;
    /// An interleaved scan moving the bias to the other dip
    /// ([`Mode::Switching`]). Added in protocol version 6.
    pub const SWITCHING: u8 = 6;

    /// The code of a tick: [`Self::of`], and [`Self::RECOVERING`] or
    /// [`Self::DIP_LOST`] for a running loop whose law flagged the sample.
    pub fn of_tick(mode: Mode, sweeping: bool, status: sqdm_core::Status) -> u8 {
        let code = Self::of(mode, sweeping);
        if code != Self::RUNNING {
            code
        } else if status.has(sqdm_core::Status::DIP_LOST) {
            Self::DIP_LOST
        } else if status.has(sqdm_core::Status::RECOVERING) {
            Self::RECOVERING
        } else {
            code
        }
    }

    /// The code of a mode.
    pub fn of(mode: Mode, sweeping: bool) -> u8 {
        if sweeping {
            return Self::SWEEP;
        }
        match mode {
            Mode::Idle => Self::IDLE,
            Mode::Running => Self::RUNNING,
            Mode::SafeHold(_) => Self::HOLD,
            Mode::Switching => Self::SWITCHING,
        }
    }
}

/// Link counters of the board (saturating).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LinkCounters {
    /// Requests decoded and answered.
    pub requests: u32,
    /// Frames with a bad CRC.
    pub crc_errors: u32,
    /// Frames that were not valid COBS, or too short.
    pub framing_errors: u32,
    /// Frames longer than the maximum.
    pub oversize: u32,
    /// Frames of another protocol version.
    pub version_mismatch: u32,
    /// CRC-valid frames whose payload is no known request (or not on the
    /// request channel).
    pub unknown: u32,
    /// Frames handed to the transport.
    pub frames_sent: u32,
    /// Frames the transport could not send (dropped).
    pub tx_dropped: u32,
}

/// Telemetry status.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct TelemetryStatus {
    /// Decimation (0: off).
    pub decimation: u16,
    /// Samples waiting in the ring.
    pub queued: u16,
    /// Samples taken from the ring for sending.
    pub sent: u32,
    /// Samples dropped because the ring was full.
    pub dropped: u32,
}

/// Line recorder status.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct LineStatus {
    /// Passes completed since arm (the next completed pass has this index).
    pub completed: u32,
    /// Oldest pass still kept (equal to `completed` when none is kept).
    pub oldest: u32,
}

/// Sweep status.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct SweepStatus {
    /// Where the sweep is.
    pub state: SweepState,
    /// Points measured.
    pub done: u16,
    /// Points requested.
    pub total: u16,
}

/// Board status ([`Request::Status`]).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct BoardStatus {
    /// The loop mode.
    pub mode: Mode,
    /// Ticks since boot.
    pub ticks: u64,
    /// Image bias Vb, V.
    pub vb: f32,
    /// The bias the DAC holds, V (NaN before the first write).
    pub dac_v: f32,
    /// Latched controller faults.
    pub faults: Faults,
    /// Feedforward switched on.
    pub feedforward: bool,
    /// The board refuses to arm until a spectrum model is pushed
    /// ([`WireError::ModelRequired`]).
    pub model_required: bool,
    /// The law is re-acquiring a lost dip (the tracker's recovery; its
    /// bias is then no measurement).
    pub recovering: bool,
    /// The re-acquisition has searched its whole range without finding
    /// the dip (it searches on): a host relocks (`sqdm ctl lock --hold`).
    /// Added in protocol version 4.
    pub dip_lost: bool,
    /// Scan passes detected since arm.
    pub passes: u32,
    /// The dip the loop runs now (an interleaved scan's changes with the
    /// passes). Added in protocol version 6.
    pub dip: Dip,
    /// Loop counters.
    pub counters: Counters,
    /// Link counters.
    pub link: LinkCounters,
    /// Telemetry.
    pub telemetry: TelemetryStatus,
    /// Recorded lines.
    pub lines: LineStatus,
    /// Sweep.
    pub sweep: SweepStatus,
    /// The longest sample tick since boot or `ResetCounters`, in core
    /// clock cycles, as the board measures it (the STM32F4 board: the DWT
    /// cycle counter around its timer interrupt's tick). `None`: the board
    /// does not measure it (the emulated and the QEMU boards: QEMU models
    /// no cycle counter). Added in protocol version 3.
    pub tick_cycles_max: Option<u32>,
    /// The running dip's multi-line predictor: the noise levels it has
    /// estimated from the passes so far (feedforward source `predicted`;
    /// `None` with any other source). Added in protocol version 8.
    pub predictor: Option<sqdm_core::predictor::NoiseEstimate>,
}

/// Part of a completed line: pixel means of Vb (no dither) over one pass.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LineChunk {
    /// Pass index.
    pub pass: u32,
    /// Scan direction of the pass.
    pub direction: Direction,
    /// Mean y of the pass, Å.
    pub y: f32,
    /// Pixels of the whole line.
    pub pixels: u16,
    /// Samples of the pass the loop did not measure (re-acquiring a lost
    /// dip, held, stopped): a pass with any is affected. Added in protocol
    /// version 4.
    pub interrupted: u32,
    /// Index of the first value.
    pub offset: u16,
    /// Pixel means, V (NaN for a pixel without a controlled sample).
    pub values: Vec<f32, LINE_CHUNK>,
}

/// Sweep points from an offset.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SweepChunk {
    /// Sweep status.
    pub status: SweepStatus,
    /// Index of the first point.
    pub offset: u16,
    /// Points.
    pub points: Vec<SweepPoint, SWEEP_CHUNK>,
}

/// A dotted parameter name (e.g. `esc.gain`), as sqdm-core names it.
pub type FieldName = String<FIELD_LEN>;

/// The board's typed errors.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum WireError {
    /// A parameter was rejected by sqdm-core's validation (the field name,
    /// the value, and why). The running loop is untouched.
    Param {
        /// Dotted field name.
        field: FieldName,
        /// Offending value.
        value: f32,
        /// What is wrong with it.
        problem: Problem,
    },
    /// The loop refused the configuration (see the fields).
    CapacityTooSmall {
        /// Bins asked for.
        bins: u16,
        /// The board's capacity.
        capacity: u16,
    },
    /// The clamp `[vb_min, vb_max]` is not inside the board's safe window.
    ClampOutsideWindow {
        /// Lower clamp, V.
        vb_min: f32,
        /// Upper clamp, V.
        vb_max: f32,
        /// Window bottom, V.
        window_min: f32,
        /// Window top, V.
        window_max: f32,
    },
    /// The bias lies outside the clamp (the loop would jump).
    BiasOutsideClamp {
        /// The bias, V.
        vb: f32,
        /// Lower clamp, V.
        vb_min: f32,
        /// Upper clamp, V.
        vb_max: f32,
    },
    /// Ts cannot change while the loop runs.
    SamplePeriodChanged {
        /// Running Ts, s.
        active: f32,
        /// Requested Ts, s.
        new: f32,
    },
    /// The request needs the loop stopped (Idle or SafeHold).
    NotWhileRunning,
    /// The request conflicts with a running sweep.
    SweepRunning,
    /// The pass is not (or no longer) kept.
    LineUnavailable {
        /// Requested pass.
        pass: u32,
        /// Oldest kept pass.
        oldest: u32,
        /// Passes completed (newest kept is `completed − 1`).
        completed: u32,
    },
    /// The payload is no request this board knows (newer host, or noise
    /// with a valid CRC).
    UnknownRequest,
    /// The request frame had another protocol version.
    VersionMismatch {
        /// The board's version.
        board: u8,
        /// The version received.
        host: u8,
    },
    /// The response did not fit a frame (a board bug; reported, not sent).
    ResponseTooLarge,
    /// This board arms only on a spectrum model the host pushed (a fitted
    /// one: the paper's Tab. I is no background for a real instrument).
    ModelRequired,
    /// An interleaved scan's two controllers are for the same dip. Added
    /// in protocol version 6.
    InterleavedSameDip,
    /// An interleaved scan's two controllers bin their lines differently.
    /// Added in protocol version 6.
    InterleavedLayoutDiffers,
}

impl From<ParamError> for WireError {
    fn from(e: ParamError) -> Self {
        WireError::Param {
            field: field_name(e.field),
            value: e.value,
            problem: e.problem,
        }
    }
}

impl From<ConfigError> for WireError {
    fn from(e: ConfigError) -> Self {
        match e {
            ConfigError::CapacityTooSmall { bins, capacity } => WireError::CapacityTooSmall {
                bins,
                capacity: u16::try_from(capacity).unwrap_or(u16::MAX),
            },
            ConfigError::ClampOutsideWindow {
                vb_min,
                vb_max,
                window,
            } => WireError::ClampOutsideWindow {
                vb_min,
                vb_max,
                window_min: window.min_v(),
                window_max: window.max_v(),
            },
            ConfigError::BiasOutsideClamp { vb, vb_min, vb_max } => {
                WireError::BiasOutsideClamp { vb, vb_min, vb_max }
            }
            ConfigError::SamplePeriodChanged { active, new } => {
                WireError::SamplePeriodChanged { active, new }
            }
            ConfigError::InterleavedSameDip => WireError::InterleavedSameDip,
            ConfigError::InterleavedLayoutDiffers => WireError::InterleavedLayoutDiffers,
        }
    }
}

/// A field name for the wire, cut at a character boundary if longer than
/// [`FIELD_LEN`] (sqdm-core's names are all shorter).
pub fn field_name(name: &str) -> FieldName {
    let mut s = FieldName::new();
    for c in name.chars() {
        if s.push(c).is_err() {
            break;
        }
    }
    s
}

impl core::fmt::Display for WireError {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            WireError::Param {
                field,
                value,
                problem,
            } => {
                // sqdm-core's wording, with the received field name.
                let e = ParamError::new("", *value, *problem);
                let text = DisplayAfterField(e);
                write!(f, "{field} = {value}: {text}")
            }
            WireError::CapacityTooSmall { bins, capacity } => write!(
                f,
                "feedforward.bins = {bins} exceeds the board's capacity {capacity}"
            ),
            WireError::ClampOutsideWindow {
                vb_min,
                vb_max,
                window_min,
                window_max,
            } => write!(
                f,
                "bias clamp [{vb_min}, {vb_max}] V is not inside the safe window [{window_min}, {window_max}] V"
            ),
            WireError::BiasOutsideClamp { vb, vb_min, vb_max } => write!(
                f,
                "bias {vb} V lies outside the clamp [{vb_min}, {vb_max}] V"
            ),
            WireError::SamplePeriodChanged { active, new } => write!(
                f,
                "ts = {new} s differs from the running ts = {active} s: stop the loop first"
            ),
            WireError::NotWhileRunning => write!(f, "not while the loop is running: stop it first"),
            WireError::SweepRunning => write!(f, "a sweep is running"),
            WireError::LineUnavailable {
                pass,
                oldest,
                completed,
            } => write!(
                f,
                "pass {pass} is not kept (kept: {oldest}..{completed})"
            ),
            WireError::UnknownRequest => write!(f, "unknown request"),
            WireError::VersionMismatch { board, host } => write!(
                f,
                "protocol version mismatch: board speaks {board}, host sent {host}"
            ),
            WireError::ResponseTooLarge => write!(f, "response too large for a frame"),
            WireError::ModelRequired => write!(
                f,
                "this board needs a fitted spectrum model before it arms: push one (sqdm ctl set-model FILE, or sqdm ctl lock)"
            ),
            WireError::InterleavedSameDip => {
                write!(f, "{}", ConfigError::InterleavedSameDip)
            }
            WireError::InterleavedLayoutDiffers => {
                write!(f, "{}", ConfigError::InterleavedLayoutDiffers)
            }
        }
    }
}

/// sqdm-core's `ParamError` text without its `field = value: ` prefix.
struct DisplayAfterField(ParamError);

impl core::fmt::Display for DisplayAfterField {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        struct Skip<'a, 'b> {
            inner: &'a mut core::fmt::Formatter<'b>,
            skipping: bool,
        }
        impl core::fmt::Write for Skip<'_, '_> {
            fn write_str(&mut self, s: &str) -> core::fmt::Result {
                if self.skipping {
                    // The prefix is "{field} = {value}: " and ends at the
                    // first ": ".
                    match s.find(": ") {
                        Some(i) => {
                            self.skipping = false;
                            self.inner.write_str(s.get(i + 2..).unwrap_or(""))
                        }
                        None => Ok(()),
                    }
                } else {
                    self.inner.write_str(s)
                }
            }
        }
        let mut w = Skip {
            inner: f,
            skipping: true,
        };
        core::fmt::write(&mut w, format_args!("{}", self.0))
    }
}

/// Responses (board → host), each echoing its request's `seq`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Response {
    /// To `Ping`.
    Pong {
        /// The request's nonce.
        nonce: u32,
    },
    /// To `Identify`.
    Identity(Identity),
    /// To `GetParams`.
    Params(BoardParams),
    /// To `SetParams`.
    Applied(Applied),
    /// To `Arm`, `Start`, `Stop`: the mode after.
    Mode(Mode),
    /// To `SetFeedforward`, `Sweep`, `AbortSweep`, `Subscribe`, `ResetCounters`.
    Ack,
    /// To `GetSweep`.
    Sweep(SweepChunk),
    /// To `Status`.
    Status(BoardStatus),
    /// To `GetLine`.
    Line(LineChunk),
    /// Any request refused: the typed reason. Nothing changed on the board.
    Error(WireError),
    /// To `PilSample`.
    PilBias(PilBias),
}

/// Unsolicited messages (board → host).
// A telemetry batch is by far the largest variant; events are built on
// the stack, sent and dropped, and a no_std board cannot box.
#[allow(clippy::large_enum_variant)]
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Event {
    /// Decimated samples, oldest first; `dropped` is the board's running
    /// count of samples dropped so far (so the host sees losses).
    Telemetry {
        /// Samples dropped since boot.
        dropped: u32,
        /// The samples.
        samples: Vec<TelemetrySample, TELEMETRY_BATCH>,
    },
    /// A sweep point was measured.
    Sweep(SweepPoint),
    /// The sweep ended.
    SweepEnd(SweepStatus),
    /// A pass was completed and can be fetched with `GetLine`.
    LineDone {
        /// Its index.
        pass: u32,
    },
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use crate::sample_loop::HoldReason;
    use std::string::ToString;

    #[test]
    fn param_error_maps_with_field_and_message() {
        let e = ParamError::check("esc.dither_amplitude", -1.0, 1e-6, 1.0).unwrap_err();
        let w = WireError::from(e);
        assert_eq!(
            w.to_string(),
            "esc.dither_amplitude = -1: must lie in [0.000001, 1]"
        );
        let mut buf = [0u8; 64];
        let bytes = postcard::to_slice(&w, &mut buf).unwrap();
        let back: WireError = postcard::from_bytes(bytes).unwrap();
        assert_eq!(back, w);
        let long = field_name("a.very.long.field.name.that.does.not.fit.anywhere");
        assert_eq!(long.len(), FIELD_LEN);
    }

    #[test]
    fn the_largest_messages_fit_a_frame() {
        let sample = TelemetrySample {
            tick: u32::MAX,
            vb: f32::MAX,
            vb_mod: 1.0,
            delta_f: 1.0,
            x: 1.0,
            y: 1.0,
            error: 1.0,
            state: 255,
            faults: 255,
        };
        let mut samples = Vec::new();
        while samples.push(sample).is_ok() {}
        let e = Event::Telemetry {
            dropped: u32::MAX,
            samples,
        };
        let mut buf = [0u8; crate::protocol::MAX_PAYLOAD];
        assert!(postcard::to_slice(&e, &mut buf).is_ok());
        let mut values = Vec::new();
        while values.push(f32::NAN).is_ok() {}
        let line = Response::Line(LineChunk {
            pass: u32::MAX,
            direction: Direction::Backward,
            y: 1.0,
            pixels: u16::MAX,
            interrupted: u32::MAX,
            offset: u16::MAX,
            values,
        });
        assert!(postcard::to_slice(&line, &mut buf).is_ok());
        let mut points = Vec::new();
        while points
            .push(SweepPoint {
                index: u16::MAX,
                vb: 1.0,
                delta_f: 1.0,
            })
            .is_ok()
        {}
        let status = SweepStatus {
            state: SweepState::Aborted,
            done: u16::MAX,
            total: u16::MAX,
        };
        let sweep = Response::Sweep(SweepChunk {
            status,
            offset: u16::MAX,
            points,
        });
        assert!(postcard::to_slice(&sweep, &mut buf).is_ok());
        let counters = Counters {
            ticks: u32::MAX,
            steps: u32::MAX,
            overruns: u32::MAX,
            delta_f_errors: u32::MAX,
            delta_f_saturations: u32::MAX,
            position_errors: u32::MAX,
            position_saturations: u32::MAX,
            bias_errors: u32::MAX,
            bias_refusals: u32::MAX,
            faults: u32::MAX,
            clamped: u32::MAX,
            slew_limited: u32::MAX,
            passes: u32::MAX,
            holds: u32::MAX,
            swaps: u32::MAX,
            dip_switches: u32::MAX,
            late_turns: u32::MAX,
        };
        let link = LinkCounters {
            requests: u32::MAX,
            crc_errors: u32::MAX,
            framing_errors: u32::MAX,
            oversize: u32::MAX,
            version_mismatch: u32::MAX,
            unknown: u32::MAX,
            frames_sent: u32::MAX,
            tx_dropped: u32::MAX,
        };
        let st = Response::Status(BoardStatus {
            mode: Mode::SafeHold(HoldReason::Fault(Faults(255))),
            ticks: u64::MAX,
            vb: 1.0,
            dac_v: 1.0,
            faults: Faults(255),
            feedforward: true,
            model_required: true,
            recovering: true,
            dip_lost: true,
            passes: u32::MAX,
            dip: Dip::Positive,
            counters,
            link,
            telemetry: TelemetryStatus {
                decimation: u16::MAX,
                queued: u16::MAX,
                sent: u32::MAX,
                dropped: u32::MAX,
            },
            lines: LineStatus {
                completed: u32::MAX,
                oldest: u32::MAX,
            },
            sweep: status,
            tick_cycles_max: Some(u32::MAX),
            predictor: Some(sqdm_core::predictor::NoiseEstimate {
                rms_innovation: Some(f32::MAX),
                q: f32::MAX,
                r: f32::MAX,
                ratio: f32::MAX,
                consistency: Some(f32::MAX),
            }),
        });
        assert!(postcard::to_slice(&st, &mut buf).is_ok());
        // Every law's parameters, with the model, in a GetParams answer and a
        // SetParams request, interleaved with the largest law on the other dip.
        for name in FeedbackParams::NAMES {
            let feedback = FeedbackParams::default_for(name, Dip::Positive, 5e-3).unwrap();
            let widest = FeedbackParams::default_for("tracker", Dip::Negative, 5e-3).unwrap();
            let p = BoardParams::new(Dip::Positive, feedback, f32::MAX, u16::MAX)
                .interleaved(widest, f32::MAX);
            assert!(
                postcard::to_slice(&Response::Params(p), &mut buf).is_ok(),
                "{name}"
            );
            assert!(
                postcard::to_slice(&Request::SetParams(p), &mut buf).is_ok(),
                "{name}"
            );
        }
    }
}
