//! `sqdm emulate`, `sqdm ctl …`, `sqdm console` and `sqdm potential`.
//!
//! `ctl` prints one JSON document on stdout and exits 0 on success, 2 when
//! the board refused (its typed error is in the JSON), 3 when the link
//! failed, 1 for anything else (a usage error: an unknown parameter name, a
//! parameter of a law that is not running), 4 when the command line does
//! not parse, 5 when `lock` refused (nothing pushed).

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Args, Subcommand};
use serde_json::json;
use sqdm_core::{Dip, FeedbackParams, PotentialReference};
use sqdm_hal::protocol::SweepRequest;

use super::simulate::OnOff;
use super::{choice, parse_duration, SourceArg};
use crate::console::{potential_with, PotentialOptions};
use crate::io::write_npy;
use crate::link::record::record_supervised;
use crate::link::{
    lock, names, open_port, record, relock, Client, EmulatedBoard, EmulatorConfig, LinkError,
    LinkSettings, LockError, LockOptions, Pace, RecordOptions, RelockReport,
};
use crate::sim::sample::BuiltIn;

/// Options of `sqdm emulate`.
#[derive(Args, Debug, Clone)]
pub struct EmulateArgs {
    /// Serve on a new pseudo-terminal (its path is printed on the first line).
    #[arg(long, conflicts_with = "tcp")]
    pub pty: bool,
    /// Serve on a TCP address instead (e.g. 127.0.0.1:7878; port 0 picks one).
    #[arg(long)]
    pub tcp: Option<String>,
    /// Pace: `real`, `fast`, or `xN` (N times real time).
    #[arg(long, default_value = "real")]
    pub pace: Pace,
    /// Built-in sample.
    #[arg(long, default_value = "island", value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
    pub sample: BuiltIn,
    /// Pixels per line (and lines).
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
    /// Time per pass (one direction of one line).
    #[arg(long, default_value = "1s", value_parser = parse_duration)]
    pub pass_time: f64,
    /// Noise seed of the scan (a scan of V⁻ draws this seed's stream, of V⁺
    /// the next one's).
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Sample period of the board's loop and of the emulated plant (e.g.
    /// 5ms, 200us), 50 µs … 10 ms.
    #[arg(long, default_value = "5ms", value_parser = parse_duration)]
    pub ts: f64,
    /// Δf noise as a density, Hz/√Hz: σ per sample = asd·√(1/(2·Ts))
    /// [default: σ = 0.03 Hz per sample, the paper's].
    #[arg(long, value_name = "HZ_PER_SQRT_HZ", value_parser = crate::cli::parse_noise_asd)]
    pub noise_asd: Option<f64>,
    /// Write the spectrum minima the board scans (`vneg.npy`, `vpos.npy`:
    /// what `sqdm potential --truth` scores a recording against) into DIR.
    #[arg(long, value_name = "DIR")]
    pub truth: Option<PathBuf>,
    /// Stop after this long (default: run until killed).
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<f64>,
    /// Inject a fault into the emulated microscope:
    /// `dip-jump:LINE:WIDTHS` moves both dips by WIDTHS of their widths
    /// from image line LINE (0-based) on (a tip change), e.g.
    /// dip-jump:5:10.
    #[arg(long, value_name = "FAULT", value_parser = parse_fault)]
    pub fault: Option<Fault>,
    /// The sample drifts under the tip at VX,VY Å/min (|v| ≤ 1000 per
    /// axis), on the board's emulated clock since it started: a V⁺ frame
    /// recorded after a V⁻ one sees the sample drifted on by the time
    /// between their starts (`--truth` is the sample at the start).
    #[arg(long, value_name = "VX,VY", value_parser = crate::cli::parse_drift, allow_hyphen_values = true)]
    pub drift: Option<sqdm_hal::emulation::Drift>,
    /// The scanner's multi-pass mode: scan each line this many times
    /// before the slow axis steps, 1 or 2 (2 for a board set to scan both
    /// dips interleaved: `sqdm ctl lock --interleaved`).
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u8).range(1..=2))]
    pub line_repeats: u8,
    /// With --line-repeats 2: the tip rests this long at the line's start
    /// before every forward pass but the first (the board's dip switch:
    /// the ramp between the dips at the slew limit and the PLL's settling;
    /// `ctl lock --interleaved` prints what it needs), 0 … 1 h.
    #[arg(long, value_parser = parse_duration, allow_hyphen_values = true)]
    pub dwell: Option<f64>,
    /// The scanner scans each frame's first line this many more times
    /// before the frame, 0 … 1024 (each with all its --line-repeats), so
    /// the board's feedforward has learned it before it is imaged; `sqdm
    /// ctl record --lead-in-lines` with the same count leaves them out of
    /// the images.
    #[arg(long, value_name = "LINES", default_value_t = 0, allow_hyphen_values = true,
          value_parser = clap::value_parser!(u16).range(0..=1024))]
    pub lead_in_lines: u16,
    /// Time per pass of the lead-in (slower than --pass-time lets the
    /// loop follow the first line by feedback alone) [default:
    /// --pass-time]. Needs --lead-in-lines.
    #[arg(long, value_name = "DURATION", value_parser = parse_duration, allow_hyphen_values = true)]
    pub lead_in_pass_time: Option<f64>,
}

/// A fault the emulated microscope can be told to make.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Fault {
    /// The dips jump by `widths` of their widths from image line `line` on.
    DipJump {
        /// First image line with the jump (0-based).
        line: u16,
        /// Size of the jump, dip widths (signed).
        widths: f32,
    },
}

/// Parses `--fault`: `dip-jump:LINE:WIDTHS`.
pub fn parse_fault(text: &str) -> Result<Fault, String> {
    let usage = "use dip-jump:LINE:WIDTHS, e.g. dip-jump:5:10 (line 0-based, widths signed)";
    let mut parts = text.split(':');
    match parts.next() {
        Some("dip-jump") => {}
        Some(kind) => return Err(format!("{kind:?} is no fault I can inject; {usage}")),
        None => return Err(usage.into()),
    }
    let (Some(line), Some(widths), None) = (parts.next(), parts.next(), parts.next()) else {
        return Err(format!("{text:?}: {usage}"));
    };
    let line: u16 = line
        .trim()
        .parse()
        .map_err(|_| format!("dip-jump line {line:?}: must be a line number 0 … 65535"))?;
    let widths: f32 = widths
        .trim()
        .parse()
        .map_err(|_| format!("dip-jump widths {widths:?}: must be a number of dip widths"))?;
    if !(widths.is_finite() && widths != 0.0 && widths.abs() <= 1000.0) {
        return Err(format!(
            "dip-jump widths {widths}: must be a non-zero number of dip widths within ±1000"
        ));
    }
    Ok(Fault::DipJump { line, widths })
}

impl EmulateArgs {
    /// The emulator configuration these options describe.
    pub fn config(&self) -> Result<EmulatorConfig, String> {
        if !(2..=256).contains(&self.pixels) {
            return Err(format!("--pixels {}: must lie in 2..=256", self.pixels));
        }
        crate::cli::check_sample_period(self.ts, crate::cli::BOARD_TS_RANGE)?;
        let mut cfg = EmulatorConfig::small_at(
            self.sample,
            self.pixels,
            self.pass_time as f32,
            self.pace,
            self.ts,
        )
        .map_err(|e| e.to_string())?;
        cfg.microscope.seed = self.seed;
        if let Some(Fault::DipJump { line, widths }) = self.fault {
            if line >= self.pixels {
                return Err(format!(
                    "--fault dip-jump:{line}:{widths}: the scan has lines 0 … {} (--pixels {})",
                    self.pixels - 1,
                    self.pixels
                ));
            }
            cfg = cfg.with_dip_jump(line, widths).map_err(|e| e.to_string())?;
        }
        if let Some(drift) = self.drift {
            cfg.microscope.drift = drift;
        }
        let dwell = self.dwell.unwrap_or(0.0);
        if !(dwell.is_finite() && dwell <= 3600.0) {
            return Err(format!("--dwell {dwell} s: must lie in 0 s … 1 h"));
        }
        if self.dwell.is_some() && self.line_repeats == 1 {
            return Err(
                "--dwell: the rest is between a line's repeats: give --line-repeats 2".into(),
            );
        }
        cfg.microscope.scan.repeats = self.line_repeats;
        cfg.microscope.scan.dwell_time = dwell as f32;
        cfg.microscope.scan.lead_in_lines = self.lead_in_lines;
        if let Some(t) = self.lead_in_pass_time {
            if self.lead_in_lines == 0 {
                return Err(
                    "--lead-in-pass-time: there is no lead-in (--lead-in-lines 0): give \
                     --lead-in-lines 1 or more, or drop --lead-in-pass-time"
                        .into(),
                );
            }
            let least = f64::from(self.pixels) * self.ts;
            if !(t.is_finite() && (least..=3600.0).contains(&t)) {
                return Err(format!(
                    "--lead-in-pass-time {t} s: must lie in {least} s (one sample per pixel at \
                     --ts) … 1 h"
                ));
            }
            cfg.microscope.scan.lead_in_pass_time = t as f32;
        }
        cfg.microscope.generator().map_err(|e| e.to_string())?;
        if let Some(asd) = self.noise_asd {
            cfg.microscope.plant.noise_sigma =
                sqdm_core::plant::noise_sigma_for_asd(asd as f32, self.ts as f32);
        }
        Ok(cfg)
    }
}

/// Runs `sqdm emulate`: prints the device path (or TCP address) on its
/// first line, then serves until killed or `--duration` ends.
pub fn run_emulate(a: EmulateArgs) -> ExitCode {
    let result = (|| -> Result<(), String> {
        let cfg = a.config()?;
        if let Some(dir) = &a.truth {
            let (neg, pos) = cfg.truth().map_err(|e| e.to_string())?;
            std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
            write_npy(dir.join("vneg.npy"), &neg).map_err(|e| e.to_string())?;
            write_npy(dir.join("vpos.npy"), &pos).map_err(|e| e.to_string())?;
            if let Some(d) = a.drift.filter(|d| !d.is_still()) {
                let pitch = f64::from(cfg.microscope.scan.length) / f64::from(a.pixels);
                let speed = f64::from(d.vx.hypot(d.vy)) * 60.0;
                super::note(&format!(
                    "warning: --truth with --drift: {} holds the sample at the board's start; a \
                     recording sees it moved on by {speed:.3} Å/min (a pixel of {pitch:.2} Å every \
                     {:.1} min), so score a recording against it with that in mind (sqdm potential \
                     --register aligns V⁺ onto V⁻)",
                    dir.display(),
                    pitch / speed
                ));
            }
        }
        let mut board = EmulatedBoard::start(cfg).map_err(|e| e.to_string())?;
        let where_ = match &a.tcp {
            Some(addr) => format!(
                "tcp://{}",
                board.serve_tcp(addr).map_err(|e| e.to_string())?
            ),
            None => board.serve_pty().map_err(|e| e.to_string())?,
        };
        let mut out = std::io::stdout();
        let _ = writeln!(out, "{where_}");
        let _ = out.flush();
        super::note(&format!(
            "sqdm emulated board on {where_} ({} px, pace {:?}); Ctrl-C to stop",
            a.pixels, a.pace
        ));
        let started = Instant::now();
        loop {
            std::thread::sleep(Duration::from_millis(100));
            if let Some(d) = a.duration {
                if started.elapsed().as_secs_f64() >= d {
                    break;
                }
            }
        }
        board.shutdown();
        Ok(())
    })();
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            super::error(&e);
            ExitCode::FAILURE
        }
    }
}

/// How to reach the board.
#[derive(Args, Debug, Clone, PartialEq)]
pub struct PortArgs {
    /// Serial device (e.g. /dev/ttyACM0, a pty from `sqdm emulate --pty`)
    /// or tcp://HOST:PORT.
    #[arg(long)]
    pub port: String,
    /// Baud rate of a serial device.
    #[arg(long, default_value_t = DEFAULT_BAUD)]
    pub baud: u32,
    /// Timeout per request attempt, ms.
    #[arg(long, default_value_t = 300)]
    pub timeout_ms: u64,
    /// Retries of idempotent requests after a timeout.
    #[arg(long, default_value_t = 3)]
    pub retries: u32,
}

impl PortArgs {
    /// Opens the port and identifies the board.
    pub fn connect(&self) -> Result<Client, LinkError> {
        let t = open_port(&self.port, self.baud)?;
        let mut c = Client::new(t);
        c.set_timeout(Duration::from_millis(self.timeout_ms));
        c.set_retries(self.retries);
        c.set_opened_as(&self.port, self.baud);
        c.identify()?;
        Ok(c)
    }

    /// The arguments that open a link as `s` describes it (a baud rate
    /// not known: the default).
    pub fn of(s: &LinkSettings) -> Self {
        Self {
            port: s.port.clone(),
            baud: s.baud.unwrap_or(DEFAULT_BAUD),
            timeout_ms: u64::try_from(s.timeout.as_millis()).unwrap_or(u64::MAX),
            retries: s.retries,
        }
    }
}

/// The serial baud rate when none is given.
pub const DEFAULT_BAUD: u32 = 115_200;

/// Options of `sqdm ctl`.
#[derive(Args, Debug, Clone)]
pub struct CtlArgs {
    /// The board.
    #[command(flatten)]
    pub port: PortArgs,
    /// What to do.
    #[command(subcommand)]
    pub command: CtlCommand,
}

fn parse_dip(s: &str) -> Result<Dip, String> {
    match s {
        "neg" => Ok(Dip::Negative),
        "pos" => Ok(Dip::Positive),
        _ => Err(format!("{s:?}: use neg or pos")),
    }
}

fn parse_law(s: &str) -> Result<&'static str, String> {
    FeedbackParams::NAMES
        .iter()
        .find(|n| **n == s)
        .copied()
        .ok_or_else(|| {
            format!(
                "{s:?} is no feedback law (use {})",
                FeedbackParams::NAMES.join(", ")
            )
        })
}

/// One-shot commands of `sqdm ctl` (each prints JSON).
#[derive(Subcommand, Debug, Clone)]
pub enum CtlCommand {
    /// Firmware, protocol version, capabilities.
    Identify,
    /// Round trips: requests per second and latency.
    Ping {
        /// Round trips.
        #[arg(long, default_value_t = 100)]
        count: u32,
    },
    /// Mode, counters, faults, link statistics.
    Status,
    /// Every parameter by name (`law` first; the running law's parameters
    /// only).
    Get,
    /// Set parameters (NAME VALUE, several pairs applied at once),
    /// validated by the board as one set.
    Set {
        /// Name, e.g. tracker.bandwidth, limits.vb_max, law, dip,
        /// stc.reference.dip_widths, spectrum.c1; then its value: a number,
        /// true/false, a word (tracker, neg, previous_pass) or JSON. `law
        /// NAME` switches the law with its defaults; `dip neg|pos` resets
        /// the law's parameters to their defaults for that dip; a parameter
        /// of a law that is not running is refused. Repeat NAME VALUE to
        /// change several at once (e.g. dip pos tracker.bandwidth 10).
        #[arg(num_args = 2.., value_names = ["NAME", "VALUE"], allow_hyphen_values = true, required = true)]
        pairs: Vec<String>,
    },
    /// Select dip and feedback law (with sqdm-core's defaults for them).
    Select {
        /// Dip: neg or pos.
        #[arg(long, value_parser = parse_dip)]
        dip: Dip,
        /// Law: esc, stc or tracker (default: the one running).
        #[arg(long, value_parser = parse_law)]
        law: Option<&'static str>,
    },
    /// New run (loop stopped), lines cleared; the emulated scan restarts.
    Arm {
        /// Starting bias, V (default: the law's operating point on the
        /// board's spectrum model).
        #[arg(long, allow_negative_numbers = true)]
        vb: Option<f32>,
    },
    /// Start or resume the loop.
    Start,
    /// Stop: hold Vb.
    Stop,
    /// Feedforward on or off.
    Ff {
        /// on or off.
        #[arg(value_parser = choice::<OnOff>(&["on", "off"]))]
        state: OnOff,
    },
    /// Local spectrum sweep Δf(Vb) (loop stopped).
    Sweep {
        /// First bias, V.
        #[arg(long, allow_negative_numbers = true)]
        from: f32,
        /// Last bias, V.
        #[arg(long, allow_negative_numbers = true)]
        to: f32,
        /// Points.
        #[arg(long, default_value_t = 41)]
        points: u16,
        /// Samples to settle after each step.
        #[arg(long, default_value_t = 100)]
        settle: u16,
        /// Samples averaged per point.
        #[arg(long, default_value_t = 20)]
        average: u16,
        /// Also write the points as CSV (vb,delta_f).
        #[arg(long)]
        csv: Option<PathBuf>,
    },
    /// Record completed lines (and telemetry) into .npy/.gsf/.csv files,
    /// with the dip image and what it was made from.
    Record {
        /// Output directory.
        #[arg(long, default_value = "sqdm-record")]
        out: PathBuf,
        /// Image lines to record.
        #[arg(long)]
        lines: u32,
        /// Lead-in lines the scanner scans before the frame (`sqdm
        /// emulate --lead-in-lines`, or the SPM controller's own), 0 …
        /// 1024: their passes, the first the board counts, are left out
        /// of the images.
        #[arg(long, value_name = "LINES", default_value_t = 0, allow_hyphen_values = true,
              value_parser = clap::value_parser!(u16).range(0..=1024))]
        lead_in_lines: u16,
        /// Telemetry decimation (0: none).
        #[arg(long, default_value_t = 10)]
        telemetry: u16,
        /// Send Start first.
        #[arg(long)]
        start: bool,
        /// Give up after this long.
        #[arg(long, default_value = "10min", value_parser = parse_duration)]
        limit: f64,
    },
    /// Zero the board's counters.
    ResetCounters,
    /// Set up and engage on one dip: measure the PLL with a bias step,
    /// sweep wide and around the dip, fit, push the tracker and the fitted
    /// model, arm at the operating point, start, feedforward on. Refuses
    /// (exit 5, nothing pushed) a sweep with no dip, two candidates, a fit
    /// that does not converge, a dip outside the safe range, a PLL that is
    /// not first-order-like.
    Lock {
        /// Dip: neg or pos.
        #[arg(long, value_parser = parse_dip)]
        dip: Dip,
        /// Where the dip is expected, V (default: the board's model, then
        /// the wide sweep).
        #[arg(long, allow_negative_numbers = true, value_parser = parse_volts)]
        around: Option<f32>,
        /// Half-width of the local sweep, V (default: 10 dip widths).
        #[arg(long, allow_negative_numbers = true, value_parser = parse_span)]
        span: Option<f32>,
        /// Tracker loop bandwidth λ, s⁻¹ (default: sqdm-core's 20).
        #[arg(long, allow_negative_numbers = true, value_parser = parse_bandwidth)]
        bandwidth: Option<f32>,
        /// Image lines after which the feedforward engages (0: off).
        #[arg(long, default_value_t = 1, allow_negative_numbers = true)]
        ff_after: u16,
        /// Which earlier passes the feedforward predicts from:
        /// previous_pass, same_direction, both_passes or predicted
        /// [default: the board's own if it already runs the tracker, else
        /// the tracker's own, predicted].
        #[arg(long, value_parser = choice::<SourceArg>(&SourceArg::NAMES))]
        feedforward_source: Option<SourceArg>,
        /// The scan's time per pass (e.g. 18s): the advisor then predicts
        /// the noise-limited error of an image pixel (1 ms … 1 h).
        #[arg(long, value_parser = parse_pass_time)]
        pass_time: Option<f64>,
        /// Skip the wide sweep: keep the board's model (the last lock's
        /// fit) for the background and the other dip if the local sweep
        /// shows it still valid, else refuse.
        #[arg(long)]
        reuse_model: bool,
        /// Arm but do not start the loop.
        #[arg(long)]
        no_start: bool,
        /// Lock both dips for an interleaved scan: --dip first on every
        /// line, then the other (the scanner must repeat each line and rest
        /// at its start: the report's `interleaved.rest_s`); with --hold,
        /// a dip lost is relocked on its own, the other kept.
        #[arg(long)]
        interleaved: bool,
        /// Then hold the lock: record LINES lines into DIR (as `record`),
        /// relocking whenever the board reports the dip lost.
        #[arg(long, requires = "record")]
        hold: bool,
        /// Output directory of `--hold`.
        #[arg(long, value_name = "DIR", requires = "hold")]
        record: Option<PathBuf>,
        /// Image lines to record with `--hold`.
        #[arg(long, default_value_t = 20, requires = "hold")]
        lines: u32,
        /// Lead-in lines of the scanner before the frame, left out of the
        /// images of `--hold` (as `record --lead-in-lines`), 0 … 1024.
        #[arg(long, value_name = "LINES", default_value_t = 0, requires = "hold",
              allow_hyphen_values = true, value_parser = clap::value_parser!(u16).range(0..=1024))]
        lead_in_lines: u16,
        /// Give up `--hold` after this long.
        #[arg(long, default_value = "1h", value_parser = parse_duration)]
        limit: f64,
    },
}

fn parse_volts(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && v.abs() <= 100.0 => Ok(v),
        Ok(v) => Err(format!("{v}: a bias in volts within ±100 V")),
        Err(_) => Err(format!("{s:?}: a bias in volts, e.g. -1.3")),
    }
}

fn parse_pass_time(s: &str) -> Result<f64, String> {
    let t = parse_duration(s)?;
    if (1e-3..=3600.0).contains(&t) {
        Ok(t)
    } else {
        Err(format!("{s}: the time per pass must lie in 1 ms … 1 h"))
    }
}

fn parse_span(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 && v <= 20.0 => Ok(v),
        Ok(v) => Err(format!(
            "{v}: the half-width in volts must lie in (0, 20] V"
        )),
        Err(_) => Err(format!("{s:?}: a half-width in volts, e.g. 0.2")),
    }
}

fn parse_bandwidth(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(v) if v.is_finite() && (0.1..=1000.0).contains(&v) => Ok(v),
        Ok(v) => Err(format!("{v}: the bandwidth must lie in 0.1 … 1000 s⁻¹")),
        Err(_) => Err(format!("{s:?}: a rate in s⁻¹, e.g. 20")),
    }
}

fn print_json(v: &serde_json::Value) {
    let text = serde_json::to_string_pretty(v).unwrap_or_else(|_| "{}".into());
    super::outln(&text);
}

/// The JSON and exit code of a failure.
pub fn error_json(e: &LinkError) -> (serde_json::Value, u8) {
    match e {
        LinkError::Board(w) => (
            json!({"ok": false, "error": {"kind": "board", "message": w.to_string(), "detail": to_json(w)}}),
            2,
        ),
        LinkError::Invalid(m) => (
            json!({"ok": false, "error": {"kind": "invalid", "message": m}}),
            1,
        ),
        other => (
            json!({"ok": false, "error": {"kind": "link", "message": other.to_string()}}),
            3,
        ),
    }
}

/// When the board now predicts on a law that tells no on-point bias:
/// warns on stderr and in the answer's `warning` (the JSON stays the one
/// thing on stdout).
fn warn_of_blind_predictor(p: &sqdm_hal::protocol::BoardParams, answer: &mut serde_json::Value) {
    if let Some(w) = crate::laws::board_predictor_warning(p) {
        let w = format!("feedforward.source predicted: {w}");
        super::note(&format!("warning: {w}"));
        answer["warning"] = json!(w);
    }
}

/// Runs `sqdm ctl`.
pub fn run_ctl(a: CtlArgs) -> ExitCode {
    if let CtlCommand::Lock {
        ff_after: 0,
        feedforward_source: Some(_),
        ..
    } = &a.command
    {
        // A source for a feedforward that stays off would be ignored; a
        // command line error (exit 4), before the port is opened.
        super::error(&"--feedforward-source: the feedforward is off (--ff-after 0): drop one");
        return ExitCode::from(4);
    }
    if let CtlCommand::Lock { .. } = &a.command {
        let (v, code) = match a.port.connect() {
            Ok(mut c) => run_lock(&mut c, &a.command),
            Err(e) => {
                super::error(&e);
                error_json(&e)
            }
        };
        print_json(&v);
        return ExitCode::from(code);
    }
    let result = a.port.connect().and_then(|mut c| ctl(&mut c, &a.command));
    match result {
        Ok(v) => {
            print_json(&v);
            ExitCode::SUCCESS
        }
        Err(e) => {
            let (v, code) = error_json(&e);
            print_json(&v);
            super::error(&e);
            ExitCode::from(code)
        }
    }
}

/// JSON of `v` with every `f32` as its shortest decimal (0.001, not
/// 0.0010000000474974513).
pub fn to_json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    crate::json::value(v)
}

/// One `ctl` command on a connected client; the JSON to print.
pub fn ctl(c: &mut Client, command: &CtlCommand) -> Result<serde_json::Value, LinkError> {
    Ok(match command {
        CtlCommand::Identify => to_json(&c.identify()?),
        CtlCommand::Ping { count } => {
            let started = Instant::now();
            let mut worst = Duration::ZERO;
            for i in 0..*count {
                let t = Instant::now();
                c.ping(i)?;
                worst = worst.max(t.elapsed());
            }
            let s = started.elapsed().as_secs_f64();
            json!({
                "count": count,
                "requests_per_s": f64::from(*count) / s.max(1e-9),
                "mean_round_trip_us": s * 1e6 / f64::from((*count).max(1)),
                "max_round_trip_us": worst.as_secs_f64() * 1e6,
            })
        }
        CtlCommand::Status => {
            let s = c.status()?;
            json!({"port": c.port(), "status": to_json(&s), "client": c.stats()})
        }
        CtlCommand::Get => names::as_json(&c.get_params()?)?,
        CtlCommand::Set { pairs } => {
            if pairs.len() % 2 != 0 {
                return Err(LinkError::Invalid(format!(
                    "set takes NAME VALUE pairs; {:?} has no value",
                    pairs.last().map(String::as_str).unwrap_or("")
                )));
            }
            let mut p = c.get_params()?;
            for pair in pairs.chunks(2) {
                p = names::set(&p, &pair[0], &pair[1])?;
            }
            let applied = c.set_params(p)?;
            let mut v = json!({"ok": true, "applied": applied, "params": names::as_json(&c.get_params()?)?});
            warn_of_blind_predictor(&p, &mut v);
            v
        }
        CtlCommand::Select { dip, law } => {
            let mut p = c.get_params()?;
            let name = law.unwrap_or(p.controller.law());
            p.controller.dip = *dip;
            p.controller.feedback = FeedbackParams::default_for(name, *dip, p.controller.ts)
                .ok_or_else(|| LinkError::Invalid(format!("no law {name}")))?;
            let applied = c.set_params(p)?;
            let mut v = json!({"ok": true, "applied": applied, "params": names::as_json(&p)?});
            warn_of_blind_predictor(&p, &mut v);
            v
        }
        CtlCommand::Arm { vb } => {
            let mode = c.arm(*vb)?;
            json!({"ok": true, "mode": mode, "vb": to_json(&c.status()?.vb)})
        }
        CtlCommand::Start => json!({"ok": true, "mode": c.start()?}),
        CtlCommand::Stop => json!({"ok": true, "mode": c.stop()?}),
        CtlCommand::Ff { state } => {
            c.set_feedforward(*state == OnOff::On)?;
            json!({"ok": true, "feedforward": *state == OnOff::On})
        }
        CtlCommand::Sweep {
            from,
            to,
            points,
            settle,
            average,
            csv,
        } => {
            let req = SweepRequest {
                from: *from,
                to: *to,
                points: *points,
                settle: *settle,
                average: *average,
            };
            let ts = f64::from(c.get_params()?.controller.ts);
            let expected = f64::from(*points) * f64::from(*settle + *average) * ts;
            let limit = Duration::from_secs_f64(expected * 3.0 + 10.0);
            let (state, pts) = c.sweep(req, limit)?;
            if let Some(path) = csv {
                let mut text = String::from("vb,delta_f\n");
                for p in &pts {
                    text.push_str(&format!("{},{}\n", p.vb, p.delta_f));
                }
                std::fs::write(path, text)
                    .map_err(|e| LinkError::Invalid(format!("{}: {e}", path.display())))?;
            }
            json!({"ok": true, "state": state, "points": to_json(&pts)})
        }
        CtlCommand::Record {
            out,
            lines,
            lead_in_lines,
            telemetry,
            start,
            limit,
        } => {
            let opts = RecordOptions {
                out: out.clone(),
                lines: *lines,
                lead_in_lines: u32::from(*lead_in_lines),
                decimation: *telemetry,
                limit: Duration::from_secs_f64(*limit),
                start: *start,
            };
            let mut connect = reconnector(&c.settings());
            let rec = record(c, &mut connect, &opts)?;
            json!({
                "ok": true,
                "dip": rec.dip,
                "law": rec.params.controller.law(),
                "passes": rec.passes,
                "pixels": rec.forward.width(),
                "lines": rec.forward.height(),
                "telemetry_samples": rec.telemetry.len(),
                "telemetry_dropped": rec.telemetry_dropped,
                "reconnects": rec.reconnects,
                "late_turns": rec.late_turns,
                "files": rec.files,
                "image_range_v": rec.image.finite_range(),
                "affected_lines": rec.affected_lines,
                // An interleaved board's second dip, from the same frame.
                "second": rec.second.as_ref().map(|s| json!({
                    "dip": s.dip,
                    "law": s.basis.feedback.name(),
                    "passes": s.passes,
                    "image_range_v": s.image.finite_range(),
                    "affected_lines": s.affected_lines,
                })),
            })
        }
        CtlCommand::ResetCounters => {
            c.reset_counters()?;
            json!({"ok": true})
        }
        CtlCommand::Lock { .. } => {
            let (v, code) = run_lock(c, command);
            if code != 0 {
                let message = v["refused"]["reason"]
                    .as_str()
                    .or(v["error"]["message"].as_str())
                    .unwrap_or("lock failed")
                    .to_string();
                return Err(LinkError::Invalid(message));
            }
            v
        }
    })
}

/// How a recording reconnects after a link failure: with the settings the
/// link was opened with (`--baud`, `--timeout-ms`, `--retries`).
fn reconnector(settings: &LinkSettings) -> impl FnMut() -> Result<Client, LinkError> {
    let args = PortArgs::of(settings);
    move || args.connect()
}

/// `sqdm ctl lock` on a connected client: the JSON and the exit code (0
/// locked, 5 refused with nothing pushed, else as [`error_json`]).
pub fn run_lock(c: &mut Client, command: &CtlCommand) -> (serde_json::Value, u8) {
    let CtlCommand::Lock {
        dip,
        around,
        span,
        bandwidth,
        ff_after,
        feedforward_source,
        pass_time,
        reuse_model,
        no_start,
        interleaved,
        hold,
        record: out,
        lines,
        lead_in_lines,
        limit,
    } = command
    else {
        return (json!({"ok": false}), 1);
    };
    let opts = LockOptions {
        dip: *dip,
        around: *around,
        span: *span,
        bandwidth: *bandwidth,
        ff_after_lines: *ff_after,
        feedforward_source: feedforward_source.map(|SourceArg(s)| s),
        // With --hold the recorder starts the loop, so no pass runs before
        // it listens (at --pace fast the board outruns a late recorder).
        start: !*no_start && !*hold,
        // Held, the board waits for this process to relock it.
        hold_when_lost: *hold,
        pass_time: *pass_time,
        reuse_model: *reuse_model,
        interleaved: *interleaved,
    };
    let refused = |e: LockError| match e {
        LockError::Refused { stage, reason } => {
            super::error(&format!("lock refused at {stage}: {reason}"));
            (
                json!({"ok": false, "locked": false, "refused": {"stage": stage, "reason": reason}}),
                5,
            )
        }
        LockError::Link(e) => {
            super::error(&e);
            error_json(&e)
        }
    };
    let report = match lock(c, &opts) {
        Ok(r) => r,
        Err(e) => return refused(e),
    };
    let mut v = to_json(&report);
    if let Some(obj) = v.as_object_mut() {
        obj.insert("ok".into(), json!(true));
    }
    let (Some(out), true) = (out, *hold) else {
        return (v, 0);
    };
    // Hold the lock: record, and relock whenever the board reports the
    // dip lost (its search over, the loop held, the scan paused).
    let mut connect = reconnector(&c.settings());
    let ropts = RecordOptions {
        out: out.clone(),
        lines: *lines,
        lead_in_lines: u32::from(*lead_in_lines),
        decimation: 10,
        limit: Duration::from_secs_f64(*limit),
        start: !*no_start,
    };
    let mut params = report.params;
    // The last good bias of each dip (an interleaved board runs both; its
    // status says which runs), where a relock of that dip looks first.
    let slot = |d: Dip| usize::from(d == Dip::Positive);
    let mut last_good = [report.operating_point; 2];
    if let Some(i) = &report.interleaved {
        last_good[slot(i.dip)] = i.operating_point;
    }
    let mut relocks: Vec<RelockReport> = Vec::new();
    let mut failure: Option<LockError> = None;
    let rec = record_supervised(c, &mut connect, &ropts, &mut |c, st| {
        let good = &mut last_good[slot(st.dip)];
        // Not while switching: the bias is on the ramp between the dips.
        if st.mode == sqdm_hal::sample_loop::Mode::Running
            && !st.recovering
            && st.faults.is_clear()
            && st.vb.is_finite()
        {
            *good = st.vb;
        }
        let around = *good;
        if !(st.dip_lost || st.faults.has(sqdm_core::Faults::DIP_LOST)) {
            return Ok(());
        }
        if relocks.len() >= MAX_RELOCKS {
            return Err(LinkError::Invalid(format!(
                "the dip was lost again after {MAX_RELOCKS} relocks; giving up"
            )));
        }
        super::note(&format!(
            "{} dip lost in pass {}: relocking around {around:.4} V",
            st.dip.name(),
            st.passes.saturating_sub(1)
        ));
        match relock(c, &params, &report.pll, around) {
            Ok((r, p)) => {
                params = p;
                last_good[slot(st.dip)] = r.resumed_at;
                relocks.push(r);
                Ok(())
            }
            Err(LockError::Link(e)) => Err(e),
            Err(e) => {
                let text = e.to_string();
                failure = Some(e);
                Err(LinkError::Invalid(text))
            }
        }
    });
    let rec = match rec {
        Ok(r) => r,
        Err(e) => {
            let (mut j, code) = match failure {
                Some(f) => refused(f),
                None => {
                    super::error(&e);
                    error_json(&e)
                }
            };
            if let Some(obj) = j.as_object_mut() {
                obj.insert("lock".into(), v);
                obj.insert("relocks".into(), to_json(&relocks));
            }
            return (j, code);
        }
    };
    if let Some(obj) = v.as_object_mut() {
        obj.insert("started".into(), json!(!*no_start));
        obj.insert("relocks".into(), to_json(&relocks));
        obj.insert(
            "recording".into(),
            json!({
                "passes": rec.passes,
                "pixels": rec.forward.width(),
                "lines": rec.forward.height(),
                "affected_lines": rec.affected_lines,
                "files": rec.files,
                "reconnects": rec.reconnects,
                "late_turns": rec.late_turns,
            }),
        );
    }
    (v, 0)
}

/// Relocks `ctl lock --hold` makes before it gives up.
pub const MAX_RELOCKS: usize = 10;

/// Options of `sqdm console`.
#[derive(Args, Debug, Clone)]
pub struct ConsoleArgs {
    /// Serial device or tcp://HOST:PORT of the board.
    #[arg(long, required_unless_present = "emulated")]
    pub port: Option<String>,
    /// Run an emulated board in-process instead.
    #[arg(long, conflicts_with = "port")]
    pub emulated: bool,
    /// Pace of the in-process emulated board.
    #[arg(long, default_value = "real")]
    pub pace: Pace,
    /// Pixels per line of the in-process emulated board.
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
    /// Seconds of telemetry shown.
    #[arg(long, default_value_t = 10.0)]
    pub window: f64,
}

/// Runs `sqdm console` until `q`.
pub fn run_console(a: ConsoleArgs) -> ExitCode {
    let mut board = None;
    let client = match (&a.port, a.emulated) {
        (Some(port), _) => PortArgs {
            port: port.clone(),
            baud: DEFAULT_BAUD,
            timeout_ms: 300,
            retries: 3,
        }
        .connect(),
        (None, _) => (|| {
            let cfg = EmulatorConfig::small(BuiltIn::Island, a.pixels, 1.0, a.pace)?;
            let mut b = EmulatedBoard::start(cfg)?;
            let pipe = b.connect_in_process();
            board = Some(b);
            Client::connect(Box::new(pipe))
        })(),
    };
    let result = client.and_then(|c| crate::console::tui::run(c, a.window));
    drop(board);
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            super::error(&e);
            ExitCode::from(3)
        }
    }
}

/// Options of `sqdm potential`.
#[derive(Args, Debug, Clone)]
pub struct PotentialArgs {
    /// V⁻ image (.npy, .gsf or .csv), V: a recording's `neg.npy`.
    #[arg(long)]
    pub vneg: PathBuf,
    /// V⁺ image (same shape), V: a recording's `pos.npy`.
    #[arg(long)]
    pub vpos: PathBuf,
    /// Output stem: writes STEM.npy, STEM.gsf and STEM.png.
    #[arg(long, default_value = "phi")]
    pub out: PathBuf,
    /// Score against the spectrum minima in DIR (`vneg.npy`, `vpos.npy`, as
    /// `sqdm emulate --truth DIR` writes them): MSE and PSNR in the JSON. A
    /// recording of the first N lines is scored against the first N lines.
    #[arg(long, value_name = "DIR")]
    pub truth: Option<PathBuf>,
    /// Reference dip position V0⁻, V (Tab. I: −1.3).
    #[arg(long, default_value_t = -1.3, allow_negative_numbers = true)]
    pub v0_neg: f32,
    /// Reference dip separation ΔV0, V (Tab. I: 5.6).
    #[arg(long, default_value_t = 5.6, allow_negative_numbers = true)]
    pub dv0: f32,
    /// Side of the scan along x, Å (CSV and NPY carry no size).
    #[arg(long, default_value_t = 600.0)]
    pub size_angstrom: f64,
    /// Register V⁺ onto V⁻ before combining them (sequential scans of a
    /// drifting sample): the shift by the peak of their cross-correlation
    /// (within ±¼ of the map, sub-pixel), V⁺ moved back bilinearly, pixels
    /// moved in from outside NaN and left out of the scores; the shift is
    /// in the JSON's `registration` (px and Å).
    #[arg(long)]
    pub register: bool,
}

impl PotentialArgs {
    /// The options of the computation.
    pub fn options(&self) -> Result<PotentialOptions, String> {
        Ok(PotentialOptions {
            vneg: self.vneg.clone(),
            vpos: self.vpos.clone(),
            out: self.out.clone(),
            reference: PotentialReference::new(self.v0_neg, self.dv0).map_err(|e| e.to_string())?,
            size_angstrom: self.size_angstrom,
            truth: self.truth.clone(),
        })
    }
}

/// Runs `sqdm potential`.
pub fn run_potential(a: PotentialArgs) -> ExitCode {
    match a.options().and_then(|o| potential_with(&o, a.register)) {
        Ok((_, outcome)) => {
            let mut v = to_json(&outcome);
            if let Some(obj) = v.as_object_mut() {
                obj.insert("ok".into(), json!(true));
            }
            print_json(&v);
            ExitCode::SUCCESS
        }
        Err(e) => {
            super::error(&e);
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::Parser;

    #[test]
    fn a_reconnection_opens_the_link_as_the_user_did() {
        // The last stop's recorder reconnected at 115 200 baud, 300 ms and
        // 3 retries whatever the command line said, and to the transport's
        // name, which for tcp://HOST:PORT is HOST:PORT: a serial path.
        let mut board = EmulatedBoard::start(
            EmulatorConfig::small(BuiltIn::Island, 8, 1.0, Pace::Fast).unwrap(),
        )
        .unwrap();
        let addr = board.serve_tcp("127.0.0.1:0").unwrap();
        let given = PortArgs {
            port: format!("tcp://{addr}"),
            baud: 921_600,
            timeout_ms: 1_250,
            retries: 7,
        };
        let c = given.connect().unwrap();
        let s = c.settings();
        assert_eq!(
            (s.baud, s.timeout, s.retries),
            (Some(921_600), Duration::from_millis(1_250), 7)
        );
        assert_eq!(PortArgs::of(&s), given);
        // And the reconnection itself reaches the board with them.
        drop(c);
        let again = reconnector(&s)().unwrap();
        assert_eq!(again.settings(), s);
        // A client made over a bare transport: the default baud.
        let bare = Client::new(Box::new(board.connect_in_process()));
        assert_eq!(PortArgs::of(&bare.settings()).baud, DEFAULT_BAUD);
        board.shutdown();
    }

    #[derive(Parser)]
    struct Emulate {
        #[command(flatten)]
        args: EmulateArgs,
    }

    fn config(argv: &[&str]) -> EmulatorConfig {
        let mut full = vec!["emulate"];
        full.extend_from_slice(argv);
        Emulate::try_parse_from(full)
            .unwrap()
            .args
            .config()
            .unwrap()
    }

    #[test]
    fn the_emulated_plant_takes_the_period_and_the_noise_density() {
        // 3 mHz/√Hz at 200 µs: σ = 3e-3·√(1/(2·200e-6)) = 0.15 Hz per
        // sample, and the board's loop and the plant both at 200 µs.
        let cfg = config(&["--ts", "200us", "--noise-asd", "3e-3"]);
        assert!((f64::from(cfg.microscope.plant.noise_sigma) - 0.15).abs() < 1e-6);
        assert!((cfg.microscope.ts - 200e-6).abs() < 1e-9);
        assert!((cfg.params.controller.ts - 200e-6).abs() < 1e-9);
        // Without it, the paper's σ per sample at any period.
        let plain = config(&["--ts", "200us"]);
        assert!((plain.microscope.plant.noise_sigma - 0.03).abs() < 1e-7);
    }
}
