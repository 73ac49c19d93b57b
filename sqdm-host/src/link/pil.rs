//! Processor in the loop: the controller runs on the emulated Cortex-M of
//! QEMU's `mps2-an386` (firmware `qemu-mps2-an386-pil`), the host runs the
//! microscope — sqdm-core's plant under sqdm-hal's raster [`ScanGenerator`]
//! over a built-in sample, behind the converter model — and every sample
//! crosses QEMU's emulated UART0 as a [`PilSample`] (Δf, x, y) in and a
//! [`PilBias`] (the bias the loop wrote) out, over the board protocol.
//!
//! ```text
//! host                                           QEMU mps2-an386 (UART0 ↔ TCP)
//!   PlantFrontEnd: read Δf, x, y ── PilSample ──► Core::pil_tick: SampleLoop::tick
//!   write_bias(vb_mod)          ◄── PilBias  ───  (TwoDof<f32> on the FPU)
//! ```
//!
//! The same scan with the same seed is then run on the host alone, the
//! emulator's code path: sqdm-hal's [`SampleLoop`] with the same
//! [`TwoDof`] on the same [`PlantFrontEnd`]. [`run_pil`] compares the two
//! bias sequences and maps sample by sample, judges both maps against the
//! sample's truth, and measures the round trips per second over the UART.

use std::fs::File;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitCode, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use sqdm_core::{Dip, Feedback, PlantParams, Spectrum, SpectrumParams, TwoDof};
use sqdm_hal::emulation::{Converters, DipMap, PlantFrontEnd, ScanGenerator, ScanParams};
use sqdm_hal::frontend::{
    AxisCalibration, BiasOutput, BiasRange, CodeScale, DeltaFCalibration, Direction, LineDetector,
    PositionCalibration,
};
use sqdm_hal::protocol::{
    BoardParams, Capabilities, ControllerKind, Identity, PilBias, PilSample, Request, Response,
};
use sqdm_hal::sample_loop::{LoopConfig, NoDeadline, SampleLoop};

use super::client::Client;
use super::emulator::DipGrid;
use super::error::LinkError;
use super::transport::{TcpTransport, Transport};
use crate::sim::sample::BuiltIn;
use crate::sim::SimError;

/// Feedforward capacity of the loop, bins: the PIL firmware's
/// (`fw_qemu::pil::PIL_BINS`), used by the host reference too.
pub const BINS: usize = 64;
/// The PIL firmware's safe bias window and clamp, V
/// (`fw_common::config::BIAS_LIMITS_V`).
pub const WINDOW_V: (f32, f32) = (-5.0, 5.0);
/// The PIL firmware's line detector hysteresis, Å.
pub const HYSTERESIS_ANGSTROM: f32 = 0.5;
/// Sample period, s (the paper's).
pub const TS: f32 = 5e-3;
/// Calibration of the emulated Δf channel, Hz/V (as the QEMU firmware's).
pub const DELTA_F_HZ_PER_VOLT: f32 = 2.0;
/// Calibration of the emulated scan monitors, Å/V (±1024 Å on the ADC).
pub const POSITION_ANGSTROM_PER_VOLT: f32 = 100.0;

/// The firmware ELF `cargo build --release` leaves in the firmware
/// workspace of this source tree.
pub fn default_elf() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../firmware-examples/target/thumbv7em-none-eabihf/release/qemu-mps2-an386-pil")
}

/// What a PIL run does.
#[derive(Clone, Debug)]
pub struct PilOptions {
    /// The PIL firmware ELF.
    pub elf: PathBuf,
    /// The QEMU executable.
    pub qemu: PathBuf,
    /// Connect to a QEMU already running with `-serial tcp::PORT,server=on`
    /// at this address instead of launching one.
    pub connect: Option<String>,
    /// The sample.
    pub sample: BuiltIn,
    /// Pixels per line = lines.
    pub pixels: u16,
    /// Side of the scan, Å.
    pub length: f32,
    /// Samples per pixel and pass.
    pub dwell: u32,
    /// Noise seed of the plant.
    pub seed: u64,
    /// Pings timed before the scan (0: none).
    pub pings: u32,
    /// The feedback law (Tab. III parameters for the negative dip).
    pub controller: ControllerKind,
    /// Show a progress bar (on a terminal).
    pub progress: bool,
}

impl Default for PilOptions {
    /// 20×20 px of the island over 600 Å, 10 samples per pixel and pass
    /// (8 000 samples, 40 s of scan), STC, seed 1, 2 000 pings, QEMU from
    /// `PATH`, the ELF of this source tree.
    fn default() -> Self {
        Self {
            elf: default_elf(),
            qemu: PathBuf::from("qemu-system-arm"),
            connect: None,
            sample: BuiltIn::Island,
            pixels: 20,
            length: 600.0,
            dwell: 10,
            seed: 1,
            pings: 2_000,
            controller: ControllerKind::Stc,
            progress: true,
        }
    }
}

/// Why a PIL run failed.
#[derive(Debug, thiserror::Error)]
pub enum PilError {
    /// QEMU is not installed (or not at the given path).
    #[error("{0} not found: install QEMU (Debian: apt-get install qemu-system-arm), pass --qemu PATH, or --connect to a running one")]
    QemuMissing(String),
    /// The firmware has not been built.
    #[error("PIL firmware {0} not found: build it with `cd firmware-examples/qemu-mps2-an386-pil && cargo build --release` (or pass --elf PATH)")]
    ElfMissing(PathBuf),
    /// QEMU could not be started.
    #[error("cannot start {qemu}: {detail}")]
    Spawn {
        /// The executable.
        qemu: String,
        /// What the OS said.
        detail: String,
    },
    /// QEMU ended before or during the run.
    #[error("QEMU exited ({status}) {when}; its stderr: {stderr}; firmware log (defmt frames, `defmt-print -e ELF < LOG`): {log}")]
    QemuExited {
        /// Exit status.
        status: String,
        /// Before connecting or during the run.
        when: &'static str,
        /// The end of QEMU's stderr.
        stderr: String,
        /// The semihosting output.
        log: String,
    },
    /// The board at the other end cannot run the loop on host samples.
    #[error("{0} is not a processor-in-the-loop firmware (no PIL capability; firmware {1:?}): run the qemu-mps2-an386-pil ELF")]
    NotPil(String, String),
    /// The board never answered Identify: the firmware does not serve the
    /// protocol on UART0.
    #[error("{detail}: the firmware does not serve the protocol on {port}; is {elf} the processor-in-the-loop firmware (qemu-mps2-an386-pil)?")]
    Unanswered {
        /// Where the board was expected.
        port: String,
        /// The link's own error.
        detail: String,
        /// The ELF QEMU runs (or "unknown" with --connect).
        elf: String,
    },
    /// An option is out of range.
    #[error("{0}")]
    Invalid(String),
    /// The board answered out of step.
    #[error("PIL sample {sent}: the board answered sample {got}")]
    OutOfStep {
        /// The sample sent.
        sent: u32,
        /// The sample answered.
        got: u32,
    },
    /// The link failed or the board refused.
    #[error(transparent)]
    Link(#[from] LinkError),
    /// Building the scan failed.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// Local I/O (log files, sockets).
    #[error("{0}")]
    Io(String),
}

impl From<sqdm_core::ParamError> for PilError {
    fn from(e: sqdm_core::ParamError) -> Self {
        PilError::Invalid(e.to_string())
    }
}

/// A dip map built from one bias per sample: the mean per pixel and pass
/// direction.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct PassMaps {
    /// Pixels per line.
    pub width: usize,
    /// Lines.
    pub height: usize,
    /// Forward passes, row-major, V (NaN: no sample).
    pub forward: Vec<f64>,
    /// Backward passes, row-major, V.
    pub backward: Vec<f64>,
}

#[derive(Clone, Debug)]
struct MapBuilder {
    width: usize,
    sum: [Vec<f64>; 2],
    count: [Vec<u32>; 2],
}

impl MapBuilder {
    fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        Self {
            width,
            sum: [vec![0.0; n], vec![0.0; n]],
            count: [vec![0; n], vec![0; n]],
        }
    }

    fn add(&mut self, px: u16, py: u16, direction: Direction, vb: f32) {
        let d = usize::from(direction == Direction::Backward);
        let i = usize::from(py) * self.width + usize::from(px);
        if let (Some(s), Some(c)) = (self.sum[d].get_mut(i), self.count[d].get_mut(i)) {
            *s += f64::from(vb);
            *c += 1;
        }
    }

    fn finish(&self) -> PassMaps {
        let mean = |d: usize| -> Vec<f64> {
            self.sum[d]
                .iter()
                .zip(&self.count[d])
                .map(|(&s, &c)| if c > 0 { s / f64::from(c) } else { f64::NAN })
                .collect()
        };
        PassMaps {
            width: self.width,
            height: self.sum[0].len() / self.width.max(1),
            forward: mean(0),
            backward: mean(1),
        }
    }
}

/// The scan both loops run: microscope, controller and its settings.
struct Setup {
    params: BoardParams,
    controller: TwoDof<f32>,
    vb0: f32,
    /// V_ref − V_min of the law at the reference point (STC: e_STC), V.
    offset: f32,
    window: BiasRange,
    scan: ScanGenerator,
    map: DipGrid,
    converters: Converters,
    truth: Vec<f64>,
}

impl Setup {
    fn new(o: &PilOptions) -> Result<Self, PilError> {
        if !(2..=BINS as u16).contains(&o.pixels) {
            return Err(PilError::Invalid(format!(
                "--pixels {}: must lie in 2..={BINS} (the firmware's feedforward capacity)",
                o.pixels
            )));
        }
        if !(1..=10_000).contains(&o.dwell) {
            return Err(PilError::Invalid(format!(
                "--dwell {}: must lie in 1..=10000 samples per pixel",
                o.dwell
            )));
        }
        if !(o.length.is_finite() && (10.0..=2000.0).contains(&o.length)) {
            return Err(PilError::Invalid(format!(
                "--length {}: must lie in 10..=2000 Å (the position ADC spans ±1024 Å)",
                o.length
            )));
        }
        let map = DipGrid::built_in(o.sample, o.pixels, f64::from(o.length))?;
        let mut params = BoardParams::paper(Dip::Negative, o.controller, o.length, o.pixels);
        params.ts = TS;
        params.limits.vb_min = WINDOW_V.0;
        params.limits.vb_max = WINDOW_V.1;
        // The board resolves the law against its own spectrum model and
        // reference dips (Tab. I); so does the host reference.
        let spectrum = Spectrum::paper();
        let reference = SpectrumParams::paper_positions();
        let controller =
            TwoDof::<f32>::new(&params.controller_params(), &spectrum, reference, BINS)?;
        let (vb0, offset) = match controller.feedback() {
            Feedback::Stc(stc) => (stc.operating_point(), stc.offset()),
            _ => (spectrum.dip_minimum(Dip::Negative, reference)? as f32, 0.0),
        };
        let dac = CodeScale::<20>::from_end_codes(-10.0, 10.0)
            .map_err(|e| PilError::Invalid(format!("DAC scale: {e:?}")))?;
        let window = BiasRange::new(WINDOW_V.0, WINDOW_V.1, &dac)
            .map_err(|e| PilError::Invalid(format!("bias window: {e:?}")))?;
        let scan = ScanGenerator::new(
            ScanParams::new(
                o.length,
                o.pixels,
                o.pixels,
                o.dwell as f32 * f32::from(o.pixels) * TS,
            ),
            TS,
        )?;
        let axis = AxisCalibration::new(POSITION_ANGSTROM_PER_VOLT, 0.0)
            .map_err(|e| PilError::Invalid(format!("position calibration: {e:?}")))?;
        let converters = Converters::ads8688_ad5791(
            DeltaFCalibration::new(DELTA_F_HZ_PER_VOLT, 0.0)
                .map_err(|e| PilError::Invalid(format!("Δf calibration: {e:?}")))?,
            PositionCalibration::new(axis, axis),
        )
        .map_err(|e| PilError::Invalid(format!("converters: {e:?}")))?;
        let plant = PlantParams::paper();
        let truth_spectrum = Spectrum::new(plant.spectrum)?;
        let mut truth = Vec::with_capacity(usize::from(o.pixels) * usize::from(o.pixels));
        for py in 0..o.pixels {
            for px in 0..o.pixels {
                truth.push(truth_spectrum.dip_minimum(Dip::Negative, map.dips_at(px, py))?);
            }
        }
        Ok(Self {
            params,
            controller,
            vb0,
            offset,
            window,
            scan,
            map,
            converters,
            truth,
        })
    }

    fn samples(&self) -> u64 {
        self.scan.samples_per_frame()
    }

    /// A fresh microscope at the first sample, the DAC at `vb0`.
    fn microscope(&self, seed: u64) -> Result<PlantFrontEnd<DipGrid>, PilError> {
        PlantFrontEnd::new(
            &PlantParams::paper(),
            seed,
            self.vb0,
            self.scan,
            self.map.clone(),
            self.window,
        )?
        .with_converters(self.converters)
        .map_err(|e| PilError::Invalid(format!("converters: {e:?}")))
    }

    fn loop_config(&self) -> Result<LoopConfig, PilError> {
        let detector = LineDetector::new(HYSTERESIS_ANGSTROM)
            .map_err(|e| PilError::Invalid(format!("line detector: {e:?}")))?;
        Ok(LoopConfig::new(self.window, detector))
    }
}

/// One run's bias sequence and maps.
struct Run {
    vb: Vec<f32>,
    maps: PassMaps,
}

/// The host reference: sqdm-hal's `SampleLoop` on the emulated microscope,
/// exactly as the emulated board ticks it.
fn host_run(setup: &Setup, seed: u64) -> Result<Run, PilError> {
    let mut fe = setup.microscope(seed)?;
    let mut sl = SampleLoop::<f32, BINS>::new(setup.controller, setup.vb0, setup.loop_config()?)
        .map_err(|e| PilError::Invalid(e.to_string()))?;
    sl.set_feedforward(true);
    sl.resume();
    let n = setup.samples();
    let mut vb = Vec::with_capacity(n as usize);
    let mut maps = MapBuilder::new(
        usize::from(setup.map.width()),
        usize::from(setup.map.height()),
    );
    for _ in 0..n {
        let r = sl.tick(&mut fe, &mut NoDeadline);
        let p = fe.point();
        maps.add(p.px, p.py, p.direction, r.vb);
        vb.push(r.vb);
    }
    Ok(Run {
        vb,
        maps: maps.finish(),
    })
}

/// QEMU started by this run; killed (by its pid, as our child) on drop.
struct Qemu {
    child: Child,
    log: PathBuf,
    stderr: PathBuf,
}

impl Qemu {
    fn exited(&mut self, when: &'static str) -> Option<PilError> {
        let status = self.child.try_wait().ok().flatten()?;
        Some(self.error(status, when))
    }

    fn error(&self, status: ExitStatus, when: &'static str) -> PilError {
        let text = std::fs::read_to_string(&self.stderr).unwrap_or_default();
        let tail: String = text
            .trim()
            .lines()
            .rev()
            .take(5)
            .collect::<Vec<_>>()
            .join(" | ");
        PilError::QemuExited {
            status: status.to_string(),
            when,
            stderr: if tail.is_empty() {
                "(empty)".into()
            } else {
                tail
            },
            log: self.log.display().to_string(),
        }
    }
}

impl Drop for Qemu {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The QEMU command line of a PIL run: the an386 machine, UART0 on a TCP
/// connection to `port`, semihosting (the firmware's defmt log) on stdout.
pub fn qemu_args(elf: &Path, port: u16) -> Vec<String> {
    [
        "-machine",
        "mps2-an386",
        "-cpu",
        "cortex-m4",
        "-display",
        "none",
        "-monitor",
        "none",
        "-serial",
        &format!("tcp:127.0.0.1:{port},nodelay=on"),
        "-semihosting-config",
        "enable=on,target=native",
        "-kernel",
    ]
    .iter()
    .map(|s| s.to_string())
    .chain([elf.display().to_string()])
    .collect()
}

fn launch(o: &PilOptions) -> Result<(Qemu, TcpTransport), PilError> {
    if !o.elf.is_file() {
        return Err(PilError::ElfMissing(o.elf.clone()));
    }
    let io = |e: std::io::Error| PilError::Io(e.to_string());
    let listener = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let port = listener.local_addr().map_err(io)?.port();
    let dir = std::env::temp_dir().join(format!("sqdm-pil-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io)?;
    let log = dir.join("firmware.defmt");
    let stderr = dir.join("qemu.stderr");
    let child = Command::new(&o.qemu)
        .args(qemu_args(&o.elf, port))
        .stdin(Stdio::null())
        .stdout(File::create(&log).map_err(io)?)
        .stderr(File::create(&stderr).map_err(io)?)
        .spawn()
        .map_err(|e| match e.kind() {
            std::io::ErrorKind::NotFound => PilError::QemuMissing(o.qemu.display().to_string()),
            _ => PilError::Spawn {
                qemu: o.qemu.display().to_string(),
                detail: e.to_string(),
            },
        })?;
    let mut qemu = Qemu { child, log, stderr };
    listener.set_nonblocking(true).map_err(io)?;
    let deadline = Instant::now() + Duration::from_secs(20);
    let stream = loop {
        match listener.accept() {
            Ok((s, _)) => break s,
            Err(e) if e.kind() == std::io::ErrorKind::WouldBlock => {
                if let Some(e) = qemu.exited("before connecting to the UART") {
                    return Err(e);
                }
                if Instant::now() > deadline {
                    return Err(PilError::Io(format!(
                        "QEMU did not connect its UART to 127.0.0.1:{port} within 20 s"
                    )));
                }
                std::thread::sleep(Duration::from_millis(5));
            }
            Err(e) => return Err(io(e)),
        }
    };
    stream.set_nonblocking(false).map_err(io)?;
    let t = TcpTransport::from_stream(stream, &format!("QEMU UART0 (127.0.0.1:{port})"))?;
    Ok((qemu, t))
}

/// What a PIL run measured.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PilReport {
    /// The board's firmware and board names.
    pub firmware: String,
    /// Numeric type of the board's loop.
    pub numeric: String,
    /// Samples exchanged.
    pub samples: u64,
    /// Pixels per line = lines.
    pub pixels: u16,
    /// Samples per pixel and pass.
    pub dwell: u32,
    /// Noise seed.
    pub seed: u64,
    /// Largest |Vb_PIL − Vb_host| over all samples, V.
    pub max_abs_dvb: f64,
    /// RMS of Vb_PIL − Vb_host over all samples, V.
    pub rms_dvb: f64,
    /// Samples whose Vb differs in any bit.
    pub differing_samples: u64,
    /// Largest difference of the two dip maps (both passes), V.
    pub map_max_abs_diff: f64,
    /// PSNR of the PIL forward map (Vb − e_STC) against the dip minima, dB.
    pub psnr_pil_db: f64,
    /// PSNR of the host forward map against the dip minima, dB.
    pub psnr_host_db: f64,
    /// Wall time of the PIL scan, s.
    pub pil_seconds: f64,
    /// Wall time of the host scan, s.
    pub host_seconds: f64,
    /// PIL round trips per second (sample out, bias back) over the UART.
    pub samples_per_s: f64,
    /// Pings timed.
    pub pings: u32,
    /// Ping round trips per second over the UART.
    pub pings_per_s: f64,
    /// Bytes of one PilSample request frame on the wire (with its delimiter).
    pub request_bytes: usize,
    /// Where QEMU's semihosting output (the firmware's defmt log) went.
    pub firmware_log: Option<PathBuf>,
    /// The PIL maps.
    #[serde(skip)]
    pub pil_maps: PassMaps,
    /// The host maps.
    #[serde(skip)]
    pub host_maps: PassMaps,
}

fn psnr(maps: &PassMaps, offset: f32, truth: &[f64]) -> f64 {
    let (mut s2, mut n) = (0.0, 0usize);
    for (v, t) in maps.forward.iter().zip(truth) {
        if v.is_finite() {
            let e = v - f64::from(offset) - t;
            s2 += e * e;
            n += 1;
        }
    }
    if n == 0 {
        return f64::NAN;
    }
    10.0 * (1.0 / (s2 / n as f64)).log10()
}

fn describe(id: &Identity) -> String {
    format!(
        "{} {}.{}.{} on {}",
        id.firmware, id.version[0], id.version[1], id.version[2], id.board
    )
}

/// Sends one sample and returns the board's answer.
pub fn exchange(client: &mut Client, sample: PilSample) -> Result<PilBias, PilError> {
    let r = Request::PilSample(sample);
    match client.call(&r)? {
        Response::PilBias(b) if b.tick == sample.tick => Ok(b),
        Response::PilBias(b) => Err(PilError::OutOfStep {
            sent: sample.tick,
            got: b.tick,
        }),
        got => Err(PilError::Link(LinkError::Unexpected {
            request: "PilSample".into(),
            got: format!("{got:?}"),
        })),
    }
}

/// Runs the scan through the PIL firmware and on the host alone, and
/// compares them (see the module docs).
pub fn run_pil(o: &PilOptions) -> Result<PilReport, PilError> {
    let setup = Setup::new(o)?;
    let (mut qemu, transport) = match &o.connect {
        Some(addr) => (None, TcpTransport::connect(addr)?),
        None => {
            let (q, t) = launch(o)?;
            (Some(q), t)
        }
    };
    let fail = |qemu: &mut Option<Qemu>, e: PilError| -> PilError {
        match qemu.as_mut().and_then(|q| q.exited("during the run")) {
            Some(exited) => exited,
            None => e,
        }
    };
    // A firmware that does not serve the protocol on UART0 (e.g. the
    // self-checking an386 image) runs its own scan and may exit: say so.
    let elf = match &o.connect {
        None => o.elf.display().to_string(),
        Some(_) => "unknown: --connect".to_string(),
    };
    let port = transport.name();
    let unanswered = |qemu: &mut Option<Qemu>, e: PilError| -> PilError {
        let when = "before the board answered Identify: is the ELF the PIL firmware (qemu-mps2-an386-pil)?";
        match (qemu.as_mut().and_then(|q| q.exited(when)), e) {
            (Some(exited), _) => exited,
            (None, PilError::Link(e)) => PilError::Unanswered {
                port: port.clone(),
                detail: e.to_string(),
                elf: elf.clone(),
            },
            (None, other) => other,
        }
    };
    let mut client = match Client::connect(Box::new(transport)) {
        Ok(c) => c,
        Err(e) => return Err(unanswered(&mut qemu, e.into())),
    };
    client.set_timeout(Duration::from_secs(2));
    let id = client
        .identify()
        .map_err(|e| unanswered(&mut qemu, e.into()))?;
    if id.capabilities & Capabilities::PIL == 0 {
        return Err(PilError::NotPil(client.port().to_string(), describe(&id)));
    }
    if usize::from(id.bins) < usize::from(o.pixels) {
        return Err(PilError::Invalid(format!(
            "--pixels {}: the board has {} feedforward bins",
            o.pixels, id.bins
        )));
    }

    // Requests per second: pings.
    let t0 = Instant::now();
    for k in 0..o.pings {
        client.ping(k).map_err(|e| fail(&mut qemu, e.into()))?;
    }
    let ping_s = t0.elapsed().as_secs_f64();

    // The board's loop, configured over the link as the host reference is.
    let configure = |c: &mut Client| -> Result<(), LinkError> {
        c.set_params(setup.params)?;
        c.arm(setup.vb0)?;
        c.set_feedforward(true)?;
        c.start()?;
        Ok(())
    };
    configure(&mut client).map_err(|e| fail(&mut qemu, e.into()))?;

    let n = setup.samples();
    let bar = crate::cli::progress_bar(n, "PIL (QEMU)");
    if !o.progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut fe = setup.microscope(o.seed)?;
    let mut maps = MapBuilder::new(
        usize::from(setup.map.width()),
        usize::from(setup.map.height()),
    );
    let mut vb = Vec::with_capacity(n as usize);
    let t0 = Instant::now();
    for k in 0..n {
        let tick = u32::try_from(k).map_err(|_| PilError::Invalid("scan too long".into()))?;
        let sample = PilSample::read(&mut fe, tick);
        let p = fe.point();
        let bias = exchange(&mut client, sample).map_err(|e| fail(&mut qemu, e))?;
        if bias.wrote {
            fe.write_bias(bias.vb_mod).map_err(|e| {
                PilError::Invalid(format!(
                    "sample {tick}: the board wrote {} V, which the front end refuses: {e:?}",
                    bias.vb_mod
                ))
            })?;
        }
        maps.add(p.px, p.py, p.direction, bias.vb);
        vb.push(bias.vb);
        if k % 256 == 0 {
            bar.set_position(k);
        }
    }
    let pil_s = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let request_bytes = {
        let mut w = [0u8; sqdm_hal::protocol::MAX_WIRE];
        let header = sqdm_hal::protocol::Header {
            version: sqdm_hal::protocol::PROTOCOL_VERSION,
            channel: sqdm_hal::protocol::Channel::Request,
            seq: 1000,
        };
        let sample = PilSample::read(&mut setup.microscope(o.seed)?, 1000);
        sqdm_hal::protocol::encode_message(header, &Request::PilSample(sample), &mut w)
            .map(|n| n + 1)
            .unwrap_or(0)
    };
    drop(client);
    drop(qemu.take());

    let t0 = Instant::now();
    let host = host_run(&setup, o.seed)?;
    let host_s = t0.elapsed().as_secs_f64();

    let pil_maps = maps.finish();
    let (mut max, mut s2, mut differing) = (0.0f64, 0.0f64, 0u64);
    for (a, b) in vb.iter().zip(&host.vb) {
        let d = f64::from(*a) - f64::from(*b);
        if a.to_bits() != b.to_bits() {
            differing += 1;
        }
        // NaN (a sample only one side lost) counts as infinitely far.
        let d = if d.is_nan() { f64::INFINITY } else { d.abs() };
        max = max.max(d);
        s2 += if d.is_finite() { d * d } else { 0.0 };
    }
    let map_max = pil_maps
        .forward
        .iter()
        .chain(&pil_maps.backward)
        .zip(host.maps.forward.iter().chain(&host.maps.backward))
        .map(|(a, b)| {
            if a.is_nan() && b.is_nan() {
                0.0
            } else {
                let d = (a - b).abs();
                if d.is_nan() {
                    f64::INFINITY
                } else {
                    d
                }
            }
        })
        .fold(0.0, f64::max);
    Ok(PilReport {
        firmware: describe(&id),
        numeric: id.numeric.to_string(),
        samples: n,
        pixels: o.pixels,
        dwell: o.dwell,
        seed: o.seed,
        max_abs_dvb: max,
        rms_dvb: (s2 / n.max(1) as f64).sqrt(),
        differing_samples: differing,
        map_max_abs_diff: map_max,
        psnr_pil_db: psnr(&pil_maps, setup.offset, &setup.truth),
        psnr_host_db: psnr(&host.maps, setup.offset, &setup.truth),
        pil_seconds: pil_s,
        host_seconds: host_s,
        samples_per_s: n as f64 / pil_s.max(1e-9),
        pings: o.pings,
        pings_per_s: if o.pings > 0 {
            f64::from(o.pings) / ping_s.max(1e-9)
        } else {
            0.0
        },
        request_bytes,
        firmware_log: o.connect.is_none().then(|| {
            std::env::temp_dir()
                .join(format!("sqdm-pil-{}", std::process::id()))
                .join("firmware.defmt")
        }),
        pil_maps,
        host_maps: host.maps,
    })
}

/// Options of `sqdm pil`.
#[derive(clap::Args, Debug)]
pub struct PilArgs {
    /// The PIL firmware ELF (default: the one `cargo build --release` in
    /// firmware-examples/qemu-mps2-an386-pil leaves in this tree).
    #[arg(long)]
    pub elf: Option<PathBuf>,
    /// The QEMU executable.
    #[arg(long, default_value = "qemu-system-arm")]
    pub qemu: PathBuf,
    /// Connect to a QEMU already running the firmware with
    /// `-serial tcp::PORT,server=on` (HOST:PORT) instead of launching one.
    #[arg(long)]
    pub connect: Option<String>,
    /// Built-in sample.
    #[arg(long, value_enum, default_value_t = BuiltIn::Island)]
    pub sample: BuiltIn,
    /// Pixels per line (= lines).
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
    /// Side of the scan, Å.
    #[arg(long, default_value_t = 600.0)]
    pub length: f32,
    /// Samples per pixel and pass (Ts = 5 ms).
    #[arg(long, default_value_t = 10)]
    pub dwell: u32,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Pings to time before the scan.
    #[arg(long, default_value_t = 2000)]
    pub pings: u32,
    /// Feedback law (Tab. III, negative dip).
    #[arg(long, value_enum, default_value_t = PilLaw::Stc)]
    pub controller: PilLaw,
    /// Exit 1 if max |ΔVb| between PIL and host exceeds this, V.
    #[arg(long)]
    pub max_dvb: Option<f64>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// The feedback laws `sqdm pil` offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum PilLaw {
    /// Slope tracking.
    Stc,
    /// Extremum seeking.
    Esc,
}

/// The report as `sqdm pil` prints it.
pub fn format_report(r: &PilReport) -> String {
    format!(
        "board {} ({}), {}×{} px, {} samples/px/pass, {} samples, seed {}\n\
         PIL vs host: max |ΔVb| = {:.3e} V, RMS {:.3e} V, {} of {} samples differ in any bit; maps differ by at most {:.3e} V\n\
         map PSNR against the dip minima (forward passes, Vb − e_STC): PIL {:.2} dB, host {:.2} dB\n\
         throughput over QEMU's UART: {:.0} samples/s round trip ({} B request frames; {:.2} s for the scan, host alone {:.3} s), {:.0} pings/s ({} pings)",
        r.firmware,
        r.numeric,
        r.pixels,
        r.pixels,
        r.dwell,
        r.samples,
        r.seed,
        r.max_abs_dvb,
        r.rms_dvb,
        r.differing_samples,
        r.samples,
        r.map_max_abs_diff,
        r.psnr_pil_db,
        r.psnr_host_db,
        r.samples_per_s,
        r.request_bytes,
        r.pil_seconds,
        r.host_seconds,
        r.pings_per_s,
        r.pings
    )
}

/// `sqdm pil`: exit 0 on success, 1 on an error or a difference above
/// `--max-dvb`.
pub fn run_pil_cmd(a: PilArgs) -> ExitCode {
    let o = PilOptions {
        elf: a.elf.unwrap_or_else(default_elf),
        qemu: a.qemu,
        connect: a.connect,
        sample: a.sample,
        pixels: a.pixels,
        length: a.length,
        dwell: a.dwell,
        seed: a.seed,
        pings: a.pings,
        controller: match a.controller {
            PilLaw::Stc => ControllerKind::Stc,
            PilLaw::Esc => ControllerKind::Esc,
        },
        progress: true,
    };
    let report = match run_pil(&o) {
        Ok(r) => r,
        Err(e) => {
            eprintln!("error: {e}");
            return ExitCode::FAILURE;
        }
    };
    if a.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => println!("{s}"),
            Err(e) => {
                eprintln!("error: {e}");
                return ExitCode::FAILURE;
            }
        }
    } else {
        println!("{}", format_report(&report));
    }
    match a.max_dvb {
        Some(limit) if report.max_abs_dvb.is_nan() || report.max_abs_dvb > limit => {
            eprintln!(
                "error: max |ΔVb| = {:.3e} V exceeds --max-dvb {limit:.3e} V",
                report.max_abs_dvb
            );
            ExitCode::FAILURE
        }
        _ => ExitCode::SUCCESS,
    }
}
