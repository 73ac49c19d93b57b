//! The `sqdm emulate`, `sqdm ctl` and `sqdm potential` subcommands:
//! arguments (clap) and runners. `ctl` prints one JSON document on stdout
//! and exits 0 on success, 2 when the board refused (its typed error is
//! in the JSON), 3 when the link failed, 1 for anything else.

use std::io::Write;
use std::path::PathBuf;
use std::process::ExitCode;
use std::time::{Duration, Instant};

use clap::{Args, Subcommand, ValueEnum};
use serde_json::json;
use sqdm_core::{Dip, PotentialReference};
use sqdm_hal::protocol::{ControllerKind, SweepRequest};

use crate::cli::parse_duration;
use crate::io::{read_gsf, read_npy, write_gsf, write_npy, GsfMeta, Map2};
use crate::link::{
    open_port, record, with_field, Client, EmulatedBoard, EmulatorConfig, LinkError, Pace,
    RecordOptions,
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
    #[arg(long, value_enum, default_value_t = BuiltIn::Island)]
    pub sample: BuiltIn,
    /// Pixels per line (and lines).
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
    /// Time per pass (one direction of one line).
    #[arg(long, default_value = "1s", value_parser = parse_duration)]
    pub pass_time: f64,
    /// Noise seed of the scan.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Stop after this long (default: run until killed).
    #[arg(long, value_parser = parse_duration)]
    pub duration: Option<f64>,
}

impl EmulateArgs {
    /// The emulator configuration these options describe.
    pub fn config(&self) -> Result<EmulatorConfig, String> {
        if !(2..=256).contains(&self.pixels) {
            return Err(format!("--pixels {}: must lie in 2..=256", self.pixels));
        }
        let mut cfg =
            EmulatorConfig::small(self.sample, self.pixels, self.pass_time as f32, self.pace)
                .map_err(|e| e.to_string())?;
        cfg.seed = self.seed;
        Ok(cfg)
    }
}

/// Runs `sqdm emulate`: prints the device path (or TCP address) on its
/// first line, then serves until killed or `--duration` ends.
pub fn run_emulate(a: EmulateArgs) -> ExitCode {
    let result = (|| -> Result<(), String> {
        let cfg = a.config()?;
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
        eprintln!(
            "sqdm emulated board on {where_} ({} px, pace {:?}); Ctrl-C to stop",
            a.pixels, a.pace
        );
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
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}

/// On or off.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    /// On.
    On,
    /// Off.
    Off,
}

/// Dip names on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum DipArg {
    /// Negative dip.
    Neg,
    /// Positive dip.
    Pos,
}

/// Law names on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum LawArg {
    /// Extremum seeking.
    Esc,
    /// Slope tracking.
    Stc,
}

/// How to reach the board.
#[derive(Args, Debug, Clone)]
pub struct PortArgs {
    /// Serial device (e.g. /dev/ttyACM0, a pty from `sqdm emulate --pty`)
    /// or tcp://HOST:PORT.
    #[arg(long)]
    pub port: String,
    /// Baud rate of a serial device.
    #[arg(long, default_value_t = 115_200)]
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
        c.identify()?;
        Ok(c)
    }
}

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
    /// Every parameter, nested by group.
    Get,
    /// Set parameters (GROUP.NAME VALUE, several pairs applied at once),
    /// validated by the board as one set.
    Set {
        /// Dotted name, e.g. esc.gain, limits.vb_max, stc.reference.dip_widths,
        /// controller; then its value: a number, true/false, a word (esc,
        /// neg, previous_pass) or JSON. Repeat NAME VALUE to change
        /// several at once (e.g. dip pos stc.gain -0.003).
        #[arg(num_args = 2.., value_names = ["NAME", "VALUE"], allow_hyphen_values = true, required = true)]
        pairs: Vec<String>,
    },
    /// Select dip and feedback law.
    Select {
        /// Dip.
        #[arg(long, value_enum)]
        dip: DipArg,
        /// Law.
        #[arg(long, value_enum)]
        controller: LawArg,
    },
    /// New run at bias VB (loop stopped), lines cleared; the emulated scan restarts.
    Arm {
        /// Starting bias, V (default: the current Vb).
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
        #[arg(value_enum)]
        state: Switch,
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
    /// Record completed lines (and telemetry) into .npy/.gsf/.csv files.
    Record {
        /// Output directory.
        #[arg(long, default_value = "sqdm-record")]
        out: PathBuf,
        /// Image lines to record.
        #[arg(long)]
        lines: u32,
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
}

fn print_json(v: &serde_json::Value) {
    let text = serde_json::to_string_pretty(v).unwrap_or_else(|_| "{}".into());
    println!("{text}");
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

/// Runs `sqdm ctl`.
pub fn run_ctl(a: CtlArgs) -> ExitCode {
    let result = a.port.connect().and_then(|mut c| ctl(&mut c, &a.command));
    match result {
        Ok(v) => {
            print_json(&v);
            ExitCode::SUCCESS
        }
        Err(e) => {
            let (v, code) = error_json(&e);
            print_json(&v);
            eprintln!("error: {e}");
            ExitCode::from(code)
        }
    }
}

/// JSON of `v` with every `f32` as its shortest decimal (0.001, not
/// 0.0010000000474974513).
pub fn to_json<T: serde::Serialize>(v: &T) -> serde_json::Value {
    serde_json::to_string(v)
        .ok()
        .and_then(|s| serde_json::from_str(&s).ok())
        .unwrap_or(serde_json::Value::Null)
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
        CtlCommand::Get => to_json(&c.get_params()?),
        CtlCommand::Set { pairs } => {
            if pairs.len() % 2 != 0 {
                return Err(LinkError::Invalid(format!(
                    "set takes NAME VALUE pairs; {:?} has no value",
                    pairs.last().map(String::as_str).unwrap_or("")
                )));
            }
            let mut p = c.get_params()?;
            for pair in pairs.chunks(2) {
                p = with_field(&p, &pair[0], &pair[1])?;
            }
            let applied = c.set_params(p)?;
            json!({"ok": true, "applied": applied, "params": to_json(&c.get_params()?)})
        }
        CtlCommand::Select { dip, controller } => {
            let mut p = c.get_params()?;
            p.dip = match dip {
                DipArg::Neg => Dip::Negative,
                DipArg::Pos => Dip::Positive,
            };
            p.controller = match controller {
                LawArg::Esc => ControllerKind::Esc,
                LawArg::Stc => ControllerKind::Stc,
            };
            let applied = c.set_params(p)?;
            json!({"ok": true, "applied": applied})
        }
        CtlCommand::Arm { vb } => {
            let vb = match vb {
                Some(v) => *v,
                None => c.status()?.vb,
            };
            json!({"ok": true, "mode": c.arm(vb)?, "vb": to_json(&vb)})
        }
        CtlCommand::Start => json!({"ok": true, "mode": c.start()?}),
        CtlCommand::Stop => json!({"ok": true, "mode": c.stop()?}),
        CtlCommand::Ff { state } => {
            c.set_feedforward(*state == Switch::On)?;
            json!({"ok": true, "feedforward": *state == Switch::On})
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
            let ts = f64::from(c.get_params()?.ts);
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
            telemetry,
            start,
            limit,
        } => {
            let opts = RecordOptions {
                out: out.clone(),
                lines: *lines,
                decimation: *telemetry,
                limit: Duration::from_secs_f64(*limit),
                start: *start,
            };
            let port = c.port().to_string();
            let (timeout, retries) = (Duration::from_millis(300), 3);
            let mut connect = || -> Result<Client, LinkError> {
                let t = open_port(&port, 115_200)?;
                let mut c = Client::new(t);
                c.set_timeout(timeout);
                c.set_retries(retries);
                c.identify()?;
                Ok(c)
            };
            let rec = record(c, &mut connect, &opts)?;
            json!({
                "ok": true,
                "dip": rec.dip,
                "passes": rec.passes,
                "pixels": rec.forward.width(),
                "lines": rec.forward.height(),
                "telemetry_samples": rec.telemetry.len(),
                "telemetry_dropped": rec.telemetry_dropped,
                "reconnects": rec.reconnects,
                "files": rec.files,
                "forward_range_v": rec.forward.finite_range(),
            })
        }
        CtlCommand::ResetCounters => {
            c.reset_counters()?;
            json!({"ok": true})
        }
    })
}

/// Options of `sqdm potential`.
#[derive(Args, Debug, Clone)]
pub struct PotentialArgs {
    /// V⁻ map (.npy, .gsf or .csv), V.
    #[arg(long)]
    pub vneg: PathBuf,
    /// V⁺ map (same shape), V.
    #[arg(long)]
    pub vpos: PathBuf,
    /// Output stem: writes STEM.npy, STEM.gsf and STEM.png.
    #[arg(long, default_value = "phi")]
    pub out: PathBuf,
    /// Reference dip position V0⁻, V (Tab. I: −1.3).
    #[arg(long, default_value_t = -1.3, allow_negative_numbers = true)]
    pub v0_neg: f32,
    /// Reference dip separation ΔV0, V (Tab. I: 5.6).
    #[arg(long, default_value_t = 5.6, allow_negative_numbers = true)]
    pub dv0: f32,
    /// Side of the scan along x, Å (CSV and NPY carry no size).
    #[arg(long, default_value_t = 600.0)]
    pub size_angstrom: f64,
}

fn read_any(path: &std::path::Path, size_angstrom: f64) -> Result<Map2, String> {
    let ext = path
        .extension()
        .and_then(|e| e.to_str())
        .map(str::to_ascii_lowercase)
        .unwrap_or_default();
    let m = size_angstrom * 1e-10;
    match ext.as_str() {
        "gsf" => read_gsf(path).map(|f| f.map).map_err(|e| e.to_string()),
        "npy" => {
            let map = read_npy(path, m, m).map_err(|e| e.to_string())?;
            let y = m * map.height() as f64 / map.width().max(1) as f64;
            map.with_real_size(m, y).map_err(|e| e.to_string())
        }
        _ => crate::cli::read_map(path, size_angstrom).map_err(|e| e.to_string()),
    }
}

/// Φ* of two dip maps (eq. SQDM), written as `.npy`, `.gsf` and `.png`.
pub fn potential(a: &PotentialArgs) -> Result<(Map2, Vec<PathBuf>), String> {
    let reference = PotentialReference::new(a.v0_neg, a.dv0).map_err(|e| e.to_string())?;
    let vneg = read_any(&a.vneg, a.size_angstrom)?;
    let vpos = read_any(&a.vpos, a.size_angstrom)?;
    if vneg.shape() != vpos.shape() {
        return Err(format!(
            "{} is {}×{} but {} is {}×{}",
            a.vneg.display(),
            vneg.width(),
            vneg.height(),
            a.vpos.display(),
            vpos.width(),
            vpos.height()
        ));
    }
    let data = vneg
        .data()
        .iter()
        .zip(vpos.data())
        .map(|(&n, &p)| reference.phi_star(n, p))
        .collect();
    let phi = Map2::new(
        vneg.width(),
        vneg.height(),
        data,
        vneg.x_real_m(),
        vneg.y_real_m(),
    )
    .map_err(|e| e.to_string())?;
    let stem = a.out.clone();
    let with = |ext: &str| stem.with_extension(ext);
    if let Some(dir) = stem.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    write_npy(with("npy"), &phi).map_err(|e| e.to_string())?;
    write_gsf(with("gsf"), &phi, &GsfMeta::titled("Phi* (recorded)")).map_err(|e| e.to_string())?;
    let plot = crate::io::MapPlot::new("Φ*", "mV", crate::io::Colormap::Viridis).z_scale(1e3);
    crate::io::render_map_with(&phi, with("png"), &plot).map_err(|e| e.to_string())?;
    Ok((phi, vec![with("npy"), with("gsf"), with("png")]))
}

/// Runs `sqdm potential`.
pub fn run_potential(a: PotentialArgs) -> ExitCode {
    match potential(&a) {
        Ok((phi, files)) => {
            print_json(&json!({
                "ok": true,
                "pixels": phi.width(),
                "lines": phi.height(),
                "range_v": phi.finite_range(),
                "files": files,
            }));
            ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("error: {e}");
            ExitCode::FAILURE
        }
    }
}
