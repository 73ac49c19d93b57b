//! `sqdm pil`.

use std::path::PathBuf;
use std::process::ExitCode;

use clap::Args;
use sqdm_core::Dip;

use super::{choice, SourceArg};
use crate::link::pil::{default_elf, format_report, run_pil, PilOptions};
use crate::sim::run::{Numeric, ScanOrder};
use crate::sim::sample::BuiltIn;

fn parse_law(s: &str) -> Result<&'static str, String> {
    sqdm_core::FeedbackParams::NAMES
        .iter()
        .find(|n| **n == s)
        .copied()
        .ok_or_else(|| {
            format!(
                "{s:?} is no feedback law (use {})",
                sqdm_core::FeedbackParams::NAMES.join(", ")
            )
        })
}

fn parse_dip(s: &str) -> Result<Dip, String> {
    match s {
        "neg" => Ok(Dip::Negative),
        "pos" => Ok(Dip::Positive),
        _ => Err(format!("{s:?}: use neg or pos")),
    }
}

/// Options of `sqdm pil`.
#[derive(Args, Debug)]
pub struct PilArgs {
    /// The PIL firmware ELF (default: the one `cargo build --release` in
    /// firmware-examples/qemu-mps2-an386-pil, or qemu-mps2-an385-pil with
    /// `--numeric fixed`, leaves in this tree).
    #[arg(long)]
    pub elf: Option<PathBuf>,
    /// The number type of the firmware's loop: f32 (Cortex-M4F, an386) or
    /// fixed (ARMv6-M code on the an385 machine); the simulator's run it is
    /// compared with uses the same.
    #[arg(long, default_value = "f32", value_parser = choice::<Numeric>(&Numeric::NAMES))]
    pub numeric: Numeric,
    /// The QEMU executable.
    #[arg(long, default_value = "qemu-system-arm")]
    pub qemu: PathBuf,
    /// Connect to a QEMU already running the firmware with
    /// `-serial tcp::PORT,server=on` (HOST:PORT) instead of launching one.
    #[arg(long)]
    pub connect: Option<String>,
    /// Built-in sample.
    #[arg(long, default_value = "island", value_parser = choice::<BuiltIn>(&BuiltIn::NAMES))]
    pub sample: BuiltIn,
    /// Pixels per line (= lines).
    #[arg(long, default_value_t = 20)]
    pub pixels: u16,
    /// Side of the scan, Å.
    #[arg(long, default_value_t = 600.0)]
    pub length: f32,
    /// Samples per pixel and pass.
    #[arg(long, default_value_t = 10)]
    pub dwell: u32,
    /// Sample period of the board's loop and of the plant (e.g. 5ms,
    /// 200us), 50 µs … 10 ms.
    #[arg(long, default_value = "5ms", value_parser = super::parse_duration)]
    pub ts: f64,
    /// Δf noise as a density, Hz/√Hz: σ per sample = asd·√(1/(2·Ts))
    /// [default: σ = 0.03 Hz per sample, the paper's].
    #[arg(long, value_name = "HZ_PER_SQRT_HZ", value_parser = super::parse_noise_asd)]
    pub noise_asd: Option<f64>,
    /// Noise seed.
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    /// Pings to time before the scan.
    #[arg(long, default_value_t = 2000)]
    pub pings: u32,
    /// Feedback law: esc, stc or tracker.
    #[arg(long, default_value = "tracker", value_parser = parse_law)]
    pub controller: &'static str,
    /// Dip: neg or pos [default: neg] (not with --scan-order interleaved,
    /// which scans both).
    #[arg(long, value_parser = parse_dip)]
    pub dip: Option<Dip>,
    /// sequential (the one dip of --dip) or interleaved (both dips in one
    /// frame, V⁻ then V⁺ on every line; the PSNRs are then of Φ*).
    #[arg(long, default_value = "sequential", value_parser = choice::<ScanOrder>(&ScanOrder::NAMES))]
    pub scan_order: ScanOrder,
    /// Which earlier passes the feedforward predicts from (as `sqdm
    /// simulate --feedforward-source`) [default: the law's own, predicted
    /// for the tracker, previous_pass for esc and stc].
    #[arg(long, value_parser = choice::<SourceArg>(&SourceArg::NAMES))]
    pub feedforward_source: Option<SourceArg>,
    /// Lines the scanner scans on the first line before the frame, at the
    /// frame's speed, 0 … 1024 (as `sqdm simulate --lead-in-lines`; the
    /// comparison covers them, the maps leave them out).
    #[arg(long, value_name = "LINES", default_value_t = 0, allow_hyphen_values = true,
          value_parser = clap::value_parser!(u16).range(0..=1024))]
    pub lead_in_lines: u16,
    /// Bins of a finished pass the feedforward's turn processes per
    /// sample, 0 … 65535 (0: the whole turn in one sample; the ARMv6-M
    /// self-check image runs 16): board and simulation alike.
    #[arg(long, value_name = "BINS", default_value_t = 0, allow_hyphen_values = true,
          value_parser = clap::value_parser!(u16))]
    pub turn_bins_per_sample: u16,
    /// Exit 1 if max |ΔVb| between the board and the simulator exceeds
    /// this, V.
    #[arg(long)]
    pub max_dvb: Option<f64>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// `sqdm pil`: exit 0 on success, 1 on an error or a difference above
/// `--max-dvb`.
pub fn run_pil_cmd(a: PilArgs) -> ExitCode {
    let interleaved = a.scan_order == ScanOrder::Interleaved;
    if interleaved && a.dip.is_some() {
        super::note("error: --dip: --scan-order interleaved scans both dips (drop --dip)");
        return ExitCode::FAILURE;
    }
    if let Some(SourceArg(given)) = a.feedforward_source {
        if let Some(w) = crate::laws::predictor_warning(given, [a.controller]) {
            super::note(&format!("warning: --feedforward-source predicted: {w}"));
        }
    }
    let o = PilOptions {
        elf: a.elf.unwrap_or_else(|| default_elf(a.numeric)),
        qemu: a.qemu,
        connect: a.connect,
        sample: a.sample,
        pixels: a.pixels,
        length: a.length,
        dwell: a.dwell,
        seed: a.seed,
        pings: a.pings,
        law: a.controller,
        dip: a.dip.unwrap_or(Dip::Negative),
        interleaved,
        feedforward_source: a.feedforward_source.map(|s| s.0),
        lead_in_lines: a.lead_in_lines,
        turn_bins_per_sample: a.turn_bins_per_sample,
        numeric: a.numeric,
        progress: true,
        ts: a.ts,
        noise_asd: a.noise_asd,
    };
    let report = match run_pil(&o) {
        Ok(r) => r,
        Err(e) => {
            super::error(&e);
            return ExitCode::FAILURE;
        }
    };
    if a.json {
        match serde_json::to_string_pretty(&report) {
            Ok(s) => super::outln(&s),
            Err(e) => {
                super::error(&e);
                return ExitCode::FAILURE;
            }
        }
    } else {
        super::outln(&format_report(&report));
    }
    match a.max_dvb {
        Some(limit) if report.max_abs_dvb.is_nan() || report.max_abs_dvb > limit => {
            super::note(&format!(
                "error: max |ΔVb| = {:.3e} V exceeds --max-dvb {limit:.3e} V",
                report.max_abs_dvb
            ));
            ExitCode::FAILURE
        }
        _ => ExitCode::SUCCESS,
    }
}
