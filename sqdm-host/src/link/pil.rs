//! Processor in the loop: the controller runs on an emulated Cortex-M
//! under QEMU (the f32 firmware `qemu-mps2-an386-pil` on the M4F, or the
//! fixed-point `qemu-mps2-an385-pil`), the host runs the microscope — the
//! simulator's own front end of the scan ([`ScanSetup::front_end`]) — and
//! every sample crosses QEMU's emulated UART0 as a [`PilSample`] (Δf, x,
//! y) in and a [`PilBias`] (the bias the loop wrote) out, over the board
//! protocol.
//!
//! ```text
//! host                                           QEMU (UART0 ↔ TCP)
//!   PlantFrontEnd: read Δf, x, y ── PilSample ──► Core::pil_tick: SampleLoop::tick
//!   write_bias(vb_mod)          ◄── PilBias  ───  (TwoDof<f32> or TwoDof<Fx>)
//! ```
//!
//! The board is configured over the link with the simulator's controller
//! and spectrum model, arms at its own operating point, and its line
//! recorder's passes are fetched as they complete. [`run_pil`] then runs
//! the same scan through the simulator ([`run_scans`]) and compares the two
//! bias sequences sample by sample and the per-pass maps pixel by pixel
//! (they are equal to the bit), judges both images against the truth by
//! the one image rule, and measures the round trips per second over the
//! UART.

use std::fs::File;
use std::net::TcpListener;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use sqdm_core::Dip;
use sqdm_hal::frontend::BiasOutput;
use sqdm_hal::protocol::{
    BoardParams, Capabilities, Identity, PilBias, PilSample, Request, Response,
};

use super::client::Client;
use super::error::LinkError;
use super::transport::{TcpTransport, Transport};
use crate::io::Map2;
use crate::params::ParamSet;
use crate::sim::image::{dip_image, ImageBasis, ImageSource};
use crate::sim::metrics::error_stats;
use crate::sim::run::{truth, Numeric, SimConfig};
use crate::sim::sample::BuiltIn;
use crate::sim::scan::{run_scans, PassMaps, RunOptions, ScanSetup};
use crate::sim::SimError;

/// Feedforward capacity of the PIL firmware, bins (`fw_qemu::pil::PIL_BINS`).
pub const BINS: usize = 64;
/// The PIL firmware's safe bias window and clamp, V
/// (`fw_common::config::BIAS_LIMITS_V`).
pub const WINDOW_V: (f32, f32) = (-5.0, 5.0);
/// Sample period by default, s (the paper's).
pub const TS: f32 = 5e-3;

/// The PIL firmware for `numeric`: the M4F image (`f32`) or the ARMv6-M
/// image on the an385 machine (`fixed`).
pub fn firmware(numeric: Numeric) -> (&'static str, &'static str, &'static str, &'static str) {
    match numeric {
        // (crate, target, QEMU machine, QEMU cpu)
        Numeric::F32 => (
            "qemu-mps2-an386-pil",
            "thumbv7em-none-eabihf",
            "mps2-an386",
            "cortex-m4",
        ),
        Numeric::Fixed => (
            "qemu-mps2-an385-pil",
            "thumbv6m-none-eabi",
            "mps2-an385",
            "cortex-m3",
        ),
    }
}

/// The firmware ELF `cargo build --release` leaves in the firmware
/// workspace of this source tree, for `numeric`.
pub fn default_elf(numeric: Numeric) -> PathBuf {
    let (name, target, ..) = firmware(numeric);
    Path::new(env!("CARGO_MANIFEST_DIR")).join(format!(
        "../firmware-examples/target/{target}/release/{name}"
    ))
}

/// What a PIL run does.
/// What `sqdm pil` runs.
#[derive(Clone, Debug)]
pub struct PilOptions {
    /// The firmware ELF.
    pub elf: PathBuf,
    /// The QEMU executable.
    pub qemu: PathBuf,
    /// Connect to a running QEMU (HOST:PORT) instead of launching one.
    pub connect: Option<String>,
    /// Built-in sample.
    pub sample: BuiltIn,
    /// Pixels per line (= lines).
    pub pixels: u16,
    /// Side of the scan, Å.
    pub length: f32,
    /// Samples per pixel and pass.
    pub dwell: u32,
    /// Noise seed.
    pub seed: u64,
    /// Pings timed before the scan.
    pub pings: u32,
    /// The feedback law (sqdm-core's name).
    pub law: &'static str,
    /// The dip scanned.
    pub dip: Dip,
    /// The number type of the firmware's loop (and of the host reference).
    pub numeric: Numeric,
    /// Draw a progress bar.
    pub progress: bool,
    /// Sample period of the scan (the board's loop and the plant), s:
    /// 50 µs … 10 ms.
    pub ts: f64,
    /// Δf noise as a density, Hz/√Hz (σ per sample = asd·√(1/(2·Ts)));
    /// `None`: the paper's σ = 0.03 Hz per sample.
    pub noise_asd: Option<f64>,
    /// Both dips in one interleaved frame (V⁻ then V⁺ on every line; `dip`
    /// is then ignored), or the one dip `dip`.
    pub interleaved: bool,
    /// Which earlier passes the feedforward predicts from; `None`: the
    /// law's own (`FeedbackParams::default_feedforward_source`).
    pub feedforward_source: Option<sqdm_core::FeedforwardSource>,
    /// Lead-in lines before the frame, at the frame's speed (0 … 1024).
    pub lead_in_lines: u16,
    /// Bins of a finished pass the feedforward's turn processes per sample
    /// (`FeedforwardParams::turn_bins_per_sample`; 0: all at once), on the
    /// board and in the simulation alike.
    pub turn_bins_per_sample: u16,
}

impl Default for PilOptions {
    fn default() -> Self {
        Self {
            elf: default_elf(Numeric::F32),
            qemu: PathBuf::from("qemu-system-arm"),
            connect: None,
            sample: BuiltIn::Island,
            pixels: 20,
            length: 600.0,
            dwell: 10,
            seed: 1,
            pings: 2_000,
            law: "tracker",
            dip: Dip::Negative,
            numeric: Numeric::F32,
            progress: true,
            ts: f64::from(TS),
            noise_asd: None,
            lead_in_lines: 0,
            turn_bins_per_sample: 0,
            interleaved: false,
            feedforward_source: None,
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
    #[error("PIL firmware {0} not found: build it with `cd firmware-examples/{1} && cargo build --release` (or pass --elf PATH)")]
    ElfMissing(PathBuf, &'static str),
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
/// The scan both sides run: the simulator's set-up of it.
struct Setup {
    cfg: SimConfig,
    scan: ScanSetup,
    params: BoardParams,
    vb0: f32,
    /// The spectrum minima of each dip scanned, the first dip's first.
    truths: Vec<Map2>,
}

impl Setup {
    fn new(o: &PilOptions) -> Result<Self, PilError> {
        if !(2..=BINS as u16).contains(&o.pixels) {
            return Err(PilError::Invalid(format!(
                "--pixels {}: must lie in 2..={BINS} (the firmware's feedforward capacity)",
                o.pixels
            )));
        }
        crate::cli::check_sample_period(o.ts, crate::cli::BOARD_TS_RANGE)
            .map_err(PilError::Invalid)?;
        if let Some(asd) = o.noise_asd {
            if !(asd.is_finite() && (0.0..=0.1).contains(&asd)) {
                return Err(PilError::Invalid(format!(
                    "--noise-asd {asd}: must lie in [0, 0.1] Hz/√Hz"
                )));
            }
        }
        if o.lead_in_lines > 1024 {
            return Err(PilError::Invalid(format!(
                "--lead-in-lines {}: must lie in 0..=1024",
                o.lead_in_lines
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
                "--length {}: must lie in 10..=2000 Å",
                o.length
            )));
        }
        let sample = o.sample.build(
            usize::from(o.pixels),
            f64::from(o.length),
            &sqdm_core::PotentialReference::paper(),
        )?;
        let mut cfg = SimConfig::paper(sample);
        let pass_time = f64::from(o.dwell) * f64::from(o.pixels) * o.ts;
        // The lead-in's lines at the frame's speed, in the scan time.
        let lines = f64::from(o.pixels) + f64::from(o.lead_in_lines);
        cfg.lead_in_lines = o.lead_in_lines;
        cfg.lead_in_pass_time_s = (o.lead_in_lines > 0).then_some(pass_time);
        cfg.scan_time_s = 2.0 * lines * pass_time;
        cfg.ts = o.ts;
        cfg.params = ParamSet::paper();
        cfg.params.feedforward_source = o.feedforward_source;
        cfg.params.feedforward_turn_bins = o.turn_bins_per_sample;
        cfg.params.limits.vb_min = WINDOW_V.0;
        cfg.params.limits.vb_max = WINDOW_V.1;
        if o.interleaved {
            // The scan time per map whose passes are `dwell` samples per
            // pixel after the rests: 2T = 4·lines·P + (2·lines − 1)·rest.
            cfg.scan_order = crate::sim::run::ScanOrder::Interleaved;
            cfg.scan_time_s = (4.0 * lines * pass_time + (2.0 * lines - 1.0) * cfg.dwell_s()) / 2.0;
        }
        if let Some(asd) = o.noise_asd {
            cfg.plant.noise_sigma = sqdm_core::plant::noise_sigma_for_asd(asd as f32, o.ts as f32);
        }
        cfg.seed = o.seed;
        cfg.numeric = o.numeric;
        cfg.laws = vec![o.law];
        cfg.check_turn_budget(&format!(
            "--turn-bins-per-sample {}",
            o.turn_bins_per_sample
        ))?;
        let scan = if o.interleaved {
            cfg.dips = vec![Dip::Negative, Dip::Positive];
            cfg.check_interleaved()?;
            cfg.interleaved_setup(o.law)?
        } else {
            cfg.dips = vec![o.dip];
            cfg.setup(o.dip, o.law)?
        };
        let params = scan.board_params();
        let vb0 = scan.operating_point()?.bias;
        let truths = scan
            .controllers()
            .iter()
            .map(|c| truth(&cfg, c.dip))
            .collect::<Result<Vec<_>, _>>()?;
        Ok(Self {
            cfg,
            scan,
            params,
            vb0,
            truths,
        })
    }

    /// The scan's dip maps: one per dip, the first dip's first.
    fn empty_maps(&self) -> Result<Vec<PassMaps>, PilError> {
        let m = &self.scan.microscope;
        let (w, h) = (usize::from(m.scan.pixels), usize::from(m.scan.lines));
        let x_m = f64::from(m.scan.length) * 1e-10;
        self.truths
            .iter()
            .map(|_| PassMaps::new(w, h, x_m, x_m).map_err(PilError::from))
            .collect()
    }

    /// Where pass `pass` of the frame goes: the dip's map and its own pass
    /// index there (an interleaved frame's passes `4j, 4j + 1` are the
    /// first dip's line j, `4j + 2, 4j + 3` the second's).
    /// `None` for a lead-in pass, which no map shows.
    fn slot_of(&self, pass: u32) -> Option<(usize, u32)> {
        let scan = &self.scan.microscope.scan;
        let frame = sqdm_hal::scan::frame_pass(pass, scan.lead_in_passes())?;
        let (slot, own) = sqdm_hal::scan::split_pass(frame, u32::from(scan.repeats));
        Some((slot as usize, own))
    }

    /// The simulator's run of the scan (every sample's Vb kept, in the
    /// first dip's scan): one scan per dip.
    fn simulate(&self) -> Result<Vec<crate::sim::scan::DipScan>, PilError> {
        let opts = RunOptions::default();
        let t: Vec<&[f64]> = self.truths.iter().map(|t| t.data()).collect();
        Ok(match self.cfg.numeric {
            Numeric::F32 => run_scans::<f32>(&self.scan, &t, &opts, true, &|_| {})?,
            Numeric::Fixed => run_scans::<sqdm_core::Fx>(&self.scan, &t, &opts, true, &|_| {})?,
        })
    }

    /// The image by the one rule, and its PSNR against the spectrum
    /// minima: of the dip, or of Φ* when both dips were scanned.
    fn psnr(&self, maps: &[PassMaps], ops: &[sqdm_core::OperatingPoint]) -> Result<f64, PilError> {
        let mut images = Vec::new();
        for ((c, maps), op) in self.scan.controllers().iter().zip(maps).zip(ops) {
            let basis = ImageBasis {
                dip: c.dip,
                feedback: c.feedback,
                operating_point: *op,
                model: self.params.model,
            };
            images.push(dip_image(maps, None, &basis, ImageSource::Bias)?.0);
        }
        let (image, truth) = match (images.as_slice(), self.truths.as_slice()) {
            ([one], [truth]) => (one.clone(), truth.clone()),
            ([neg, pos], [tn, tp]) => {
                let r = self.cfg.reference;
                let phi = |a: &Map2, b: &Map2| {
                    a.zip_with(b, |n, p| r.phi_star(n, p))
                        .map_err(|e| PilError::Invalid(e.to_string()))
                };
                (phi(neg, pos)?, phi(tn, tp)?)
            }
            _ => return Err(PilError::Invalid("no image".into())),
        };
        Ok(error_stats(&image, &truth).psnr_db)
    }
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

/// The QEMU command line of a PIL run: the firmware's machine, UART0 on a
/// TCP connection to `port`, semihosting (the firmware's defmt log) on
/// stdout.
pub fn qemu_args(elf: &Path, numeric: Numeric, port: u16) -> Vec<String> {
    let (_, _, machine, cpu) = firmware(numeric);
    [
        "-machine",
        machine,
        "-cpu",
        cpu,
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
        return Err(PilError::ElfMissing(o.elf.clone(), firmware(o.numeric).0));
    }
    let io = |e: std::io::Error| PilError::Io(e.to_string());
    let listener = TcpListener::bind("127.0.0.1:0").map_err(io)?;
    let port = listener.local_addr().map_err(io)?.port();
    let dir = std::env::temp_dir().join(format!("sqdm-pil-{}", std::process::id()));
    std::fs::create_dir_all(&dir).map_err(io)?;
    let log = dir.join("firmware.defmt");
    let stderr = dir.join("qemu.stderr");
    let child = Command::new(&o.qemu)
        .args(qemu_args(&o.elf, o.numeric, port))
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
    /// The feedback law that ran (sqdm-core's name).
    pub law: String,
    /// The law's parameters, as the board ran them.
    pub params: BoardParams,
    /// The dip scanned (the first of an interleaved scan: V⁻).
    pub dip: Dip,
    /// Both dips interleaved in one frame (the PSNRs are then of Φ*).
    pub interleaved: bool,
    /// The bias the board armed at (its own operating point), V.
    pub board_start_v: f32,
    /// The simulator's start bias, V.
    pub simulator_start_v: f32,
    /// Samples exchanged and compared.
    pub samples: u64,
    /// Pixels per line = lines.
    pub pixels: u16,
    /// Samples per pixel and pass.
    pub dwell: u32,
    /// Noise seed.
    pub seed: u64,
    /// Largest |Vb_PIL − Vb_simulator| over all samples, V.
    pub max_abs_dvb: f64,
    /// RMS of Vb_PIL − Vb_simulator over all samples, V.
    pub rms_dvb: f64,
    /// Samples whose Vb differs in any bit.
    pub differing_samples: u64,
    /// Passes the board's line recorder gave, and the simulator's.
    pub passes: (usize, usize),
    /// Largest difference of the per-pass dip maps (both directions), V;
    /// the board's maps come from its own line recorder.
    pub map_max_abs_diff: f64,
    /// Map pixels that differ in any bit.
    pub differing_pixels: usize,
    /// PSNR of the PIL dip image against the spectrum minima, dB.
    pub psnr_pil_db: f64,
    /// PSNR of the simulator's dip image, dB.
    pub psnr_simulator_db: f64,
    /// Wall time of the PIL scan, s.
    pub pil_seconds: f64,
    /// Wall time of the simulator's run, s.
    pub simulator_seconds: f64,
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
}

/// The largest difference of two maps (NaN in one only: infinitely far)
/// and the pixels that differ in any bit.
fn map_difference(a: &Map2, b: &Map2) -> (f64, usize) {
    let (mut max, mut n) = (0.0f64, 0usize);
    for (x, y) in a.data().iter().zip(b.data()) {
        if x.to_bits() != y.to_bits() {
            n += 1;
        }
        let d = if x.is_nan() && y.is_nan() {
            0.0
        } else {
            let d = (x - y).abs();
            if d.is_nan() {
                f64::INFINITY
            } else {
                d
            }
        };
        max = max.max(d);
    }
    (max, n)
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

    if id.numeric.as_str()
        != (match o.numeric {
            Numeric::F32 => "f32",
            Numeric::Fixed => "fx",
        })
    {
        return Err(PilError::Invalid(format!(
            "the firmware runs its loop in {}, not {:?}: pass the matching --numeric (or --elf)",
            id.numeric, o.numeric
        )));
    }

    // The board's loop, configured over the link as the simulator's is; it
    // arms at its own operating point on the pushed model.
    let configure = |c: &mut Client| -> Result<f32, LinkError> {
        c.set_params(setup.params)?;
        c.arm(None)?;
        c.set_feedforward(setup.scan.feedforward)?;
        c.start()?;
        Ok(c.status()?.vb)
    };
    let board_start = configure(&mut client).map_err(|e| fail(&mut qemu, e.into()))?;

    let n = setup.scan.microscope.samples()?;
    let bar = crate::progress::progress_bar(n, "PIL (QEMU)");
    if !o.progress {
        bar.set_draw_target(indicatif::ProgressDrawTarget::hidden());
    }
    let mut fe = setup.scan.front_end(setup.vb0)?;
    let mut maps = setup.empty_maps()?;
    let mut fetched = 0usize;
    let mut vb = Vec::with_capacity(n as usize);
    let fetch = |c: &mut Client, pass: u32, maps: &mut [PassMaps]| -> Result<(), LinkError> {
        let line = c.get_line(pass)?;
        if let Some((slot, own)) = setup.slot_of(line.pass) {
            if let Some(m) = maps.get_mut(slot) {
                m.put(own, line.direction, &line.values);
            }
        }
        Ok(())
    };
    let mut completed = 0u32;
    let t0 = Instant::now();
    for k in 0..n {
        let tick = u32::try_from(k).map_err(|_| PilError::Invalid("scan too long".into()))?;
        let sample = PilSample::read(&mut fe, tick);
        let bias = exchange(&mut client, sample).map_err(|e| fail(&mut qemu, e))?;
        if bias.wrote {
            fe.write_bias(bias.vb_mod).map_err(|e| {
                PilError::Invalid(format!(
                    "sample {tick}: the board wrote {} V, which the front end refuses: {e:?}",
                    bias.vb_mod
                ))
            })?;
        }
        // A pass ends when the next one starts: fetch it from the board's
        // line recorder while it is kept.
        while completed + 1 < bias.passes {
            fetch(&mut client, completed, &mut maps).map_err(|e| fail(&mut qemu, e.into()))?;
            completed += 1;
            fetched += 1;
        }
        vb.push(bias.vb);
        if k % 256 == 0 {
            bar.set_position(k);
        }
    }
    // The frame's last pass has no turn after it.
    client
        .end_pass()
        .and_then(|()| fetch(&mut client, completed, &mut maps))
        .map_err(|e| fail(&mut qemu, e.into()))?;
    fetched += 1;
    let pil_s = t0.elapsed().as_secs_f64();
    bar.finish_and_clear();
    let request_bytes = {
        let mut w = [0u8; sqdm_hal::protocol::MAX_WIRE];
        let header = sqdm_hal::protocol::Header {
            version: sqdm_hal::protocol::PROTOCOL_VERSION,
            channel: sqdm_hal::protocol::Channel::Request,
            seq: 1000,
        };
        let sample = PilSample::read(&mut setup.scan.front_end(setup.vb0)?, 1000);
        sqdm_hal::protocol::encode_message(header, &Request::PilSample(sample), &mut w)
            .map(|n| n + 1)
            .unwrap_or(0)
    };
    drop(client);
    drop(qemu.take());

    let t0 = Instant::now();
    let sims = setup.simulate()?;
    let sim_s = t0.elapsed().as_secs_f64();
    let sim = sims
        .first()
        .ok_or_else(|| PilError::Invalid("no simulated scan".into()))?;

    let (mut max, mut s2, mut differing) = (0.0f64, 0.0f64, 0u64);
    for (a, b) in vb.iter().zip(&sim.vb) {
        let d = f64::from(*a) - f64::from(*b);
        if a.to_bits() != b.to_bits() {
            differing += 1;
        }
        // NaN (a sample only one side lost) counts as infinitely far.
        let d = if d.is_nan() { f64::INFINITY } else { d.abs() };
        max = max.max(d);
        s2 += if d.is_finite() { d * d } else { 0.0 };
    }
    if vb.len() != sim.vb.len() {
        max = f64::INFINITY;
    }
    let (mut map_max, mut map_px) = (0.0f64, 0usize);
    for (board, simulated) in maps.iter().zip(&sims) {
        for (a, b) in [
            (&board.forward, &simulated.maps.forward),
            (&board.backward, &simulated.maps.backward),
        ] {
            let (d, px) = map_difference(a, b);
            map_max = map_max.max(d);
            map_px += px;
        }
    }
    let sim_passes = setup.scan.microscope.generator()?.passes() as usize;
    let ops: Vec<_> = sims.iter().map(|s| s.operating_point).collect();
    let sim_maps: Vec<PassMaps> = sims.iter().map(|s| s.maps.clone()).collect();
    Ok(PilReport {
        firmware: describe(&id),
        numeric: id.numeric.to_string(),
        law: o.law.to_string(),
        params: setup.params,
        dip: setup.scan.dip(),
        interleaved: o.interleaved,
        board_start_v: board_start,
        simulator_start_v: setup.vb0,
        samples: n,
        pixels: o.pixels,
        dwell: o.dwell,
        seed: o.seed,
        max_abs_dvb: max,
        rms_dvb: (s2 / n.max(1) as f64).sqrt(),
        differing_samples: differing,
        passes: (fetched, sim_passes),
        map_max_abs_diff: map_max,
        differing_pixels: map_px,
        psnr_pil_db: setup.psnr(&maps, &ops)?,
        psnr_simulator_db: setup.psnr(&sim_maps, &ops)?,
        pil_seconds: pil_s,
        simulator_seconds: sim_s,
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
    })
}

/// The report as `sqdm pil` prints it.
pub fn format_report(r: &PilReport) -> String {
    format!(
        "board {} ({}), law {} on {}, {}×{} px, {} samples/px/pass, {} samples, seed {}\n\
         PIL vs simulator: max |ΔVb| = {:.3e} V, RMS {:.3e} V, {} of {} samples differ in any bit; start bias board {} V, simulator {} V\n\
         per-pass maps ({} passes from the board's line recorder, {} simulated): differ by at most {:.3e} V, {} pixels in any bit\n\
         {} PSNR against the spectrum minima: PIL {:.2} dB, simulator {:.2} dB\n\
         throughput over QEMU's UART: {:.0} samples/s round trip ({} B request frames; {:.2} s for the scan, the simulator {:.3} s), {:.0} pings/s ({} pings)",
        r.firmware,
        r.numeric,
        r.law,
        if r.interleaved {
            "both dips, interleaved".to_string()
        } else {
            format!("the {} dip", r.dip.name())
        },
        r.pixels,
        r.pixels,
        r.dwell,
        r.samples,
        r.seed,
        r.max_abs_dvb,
        r.rms_dvb,
        r.differing_samples,
        r.samples,
        r.board_start_v,
        r.simulator_start_v,
        r.passes.0,
        r.passes.1,
        r.map_max_abs_diff,
        r.differing_pixels,
        if r.interleaved { "Φ* image" } else { "dip image" },
        r.psnr_pil_db,
        r.psnr_simulator_db,
        r.samples_per_s,
        r.request_bytes,
        r.pil_seconds,
        r.simulator_seconds,
        r.pings_per_s,
        r.pings
    )
}
