//! The `sqdm` command line.

use clap::{Parser, Subcommand};
use sqdm_core::*;

/// Scanning quantum dot microscopy: simulate, tune and drive the control loop.
#[derive(Parser)]
#[command(name = "sqdm", version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Short demonstration of the core loop: ESC and STC acquire both dips
    /// of the paper's spectrum (Tab. I) from 0.5 dip widths away.
    Demo,
}

fn demo() -> Result<(), ParamError> {
    let spectrum = Spectrum::paper();
    let dips = SpectrumParams::paper_positions();
    let ts = 5e-3;
    println!("dip  controller  target V   start V    after 5 s  after 30 s  error mV");
    for dip in [Dip::Negative, Dip::Positive] {
        let vmin = spectrum.dip_minimum(dip, dips)?;
        let w = spectrum.params().width(dip) as f64;
        for esc in [true, false] {
            let (feedback, target) = if esc {
                (FeedbackParams::Esc(EscParams::paper(dip)), vmin)
            } else {
                let p = StcParams::paper(dip);
                let stc = Stc::<f32>::new(&p, &spectrum, dip, dips, ts)?;
                (FeedbackParams::Stc(p), stc.operating_point() as f64)
            };
            let params = ControllerParams {
                ts,
                dip,
                feedback,
                feedforward: FeedforwardParams::per_pixel(600.0, 200, 5),
                limits: LimitParams::default(),
            };
            let ctrl = TwoDof::<f32>::new(&params, &spectrum, dips, 256)?;
            let start = (target + dip.inner_sign() * 0.5 * w) as f32;
            let mut state = TwoDofState::<f32, 256>::new(start);
            let mut plant = Plant::new(&PlantParams::paper(), ts, 1, start, dips)?;
            let mut vb_mod = start;
            let mut at5 = 0.0;
            for n in 0..(30.0 / ts) as usize {
                let df = plant.step(vb_mod, dips);
                let out = ctrl.step(&mut state, df, 300.0);
                vb_mod = out.vb_mod;
                if n == (5.0 / ts) as usize {
                    at5 = out.vb;
                }
            }
            println!(
                "{:<4} {:<11} {:>9.5} {:>9.5} {:>10.5} {:>11.5} {:>9.3}",
                dip.name(),
                if esc { "esc" } else { "stc" },
                target,
                start,
                at5,
                state.vb(),
                (state.vb() as f64 - target) * 1e3
            );
        }
    }
    Ok(())
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Demo => demo(),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::ExitCode::FAILURE
        }
    }
}
