//! End-of-run self-check. QEMU's exit status is the result of [`evaluate`].

use crate::{analytic_step, mps2, CHECKPOINT_TICK, N_TICKS, TS_US};

/// What one run recorded (filled by the firmware's SysTick handler).
#[derive(Clone, Copy, Debug, Default, PartialEq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct RunRecord {
    /// Number of `sample_tick()` calls.
    pub ticks: u32,
    /// Filter output after [`CHECKPOINT_TICK`] samples (t = tau).
    pub y_checkpoint: f32,
    /// Filter output after [`N_TICKS`] samples.
    pub y_final: f32,
    /// FPGAIO CLK100HZ at the first tick.
    pub clk100_start: u32,
    /// FPGAIO CLK100HZ at the last tick.
    pub clk100_end: u32,
    /// Longest `sample_tick()` (incl. handler overhead) in SysTick counts
    /// (25 MHz virtual clock; with `-icount shift=4` one instruction = 16 ns
    /// = 0.4 counts, so this is an instruction budget, not silicon timing).
    pub max_tick_counts: u32,
}

/// Which checks failed (all `false` = pass).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Verdict {
    /// Not exactly [`N_TICKS`] ticks were run.
    pub tick_count: bool,
    /// Mid-transient sample off the analytic value by more than the tolerance.
    pub checkpoint: bool,
    /// Final sample off the analytic (converged) value.
    pub converged: bool,
    /// Virtual time between first and last tick (FPGAIO 100 Hz counter)
    /// differs from `(N_TICKS - 1) * Ts` by more than one 10 ms count.
    pub timing: bool,
    /// A tick took longer than one sample period (overrun).
    pub overrun: bool,
}

impl Verdict {
    /// `true` if every check passed.
    pub fn passed(&self) -> bool {
        !(self.tick_count || self.checkpoint || self.converged || self.timing || self.overrun)
    }
}

/// Judge a run. `tol` is the absolute tolerance on the filter output
/// (1e-4 suits f32, 1e-3 suits Q16.16).
pub fn evaluate(r: &RunRecord, tol: f32) -> Verdict {
    let expect_cs = ((N_TICKS - 1) as u64 * TS_US as u64 / 10_000) as i64;
    let got_cs = r.clk100_end.wrapping_sub(r.clk100_start) as i64;
    Verdict {
        tick_count: r.ticks != N_TICKS,
        checkpoint: !within(r.y_checkpoint, analytic_step(CHECKPOINT_TICK), tol),
        converged: !within(r.y_final, analytic_step(N_TICKS), tol),
        timing: (got_cs - expect_cs).abs() > 1,
        overrun: r.max_tick_counts > mps2::systick_reload(TS_US),
    }
}

/// `|y - expect| <= tol`; false for NaN (a NaN output must fail the check).
fn within(y: f32, expect: f32, tol: f32) -> bool {
    matches!(
        (y - expect).abs().partial_cmp(&tol),
        Some(core::cmp::Ordering::Less | core::cmp::Ordering::Equal)
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn good() -> RunRecord {
        RunRecord {
            ticks: N_TICKS,
            y_checkpoint: analytic_step(CHECKPOINT_TICK),
            y_final: analytic_step(N_TICKS),
            clk100_start: 0,
            clk100_end: 99,
            max_tick_counts: 100,
        }
    }

    #[test]
    fn pass() {
        assert!(evaluate(&good(), 1e-4).passed());
    }

    #[test]
    fn each_failure_is_seen() {
        let mut r = good();
        r.ticks -= 1;
        assert!(evaluate(&r, 1e-4).tick_count);
        let mut r = good();
        r.y_checkpoint += 1e-3;
        assert!(evaluate(&r, 1e-4).checkpoint);
        let mut r = good();
        r.y_final = f32::NAN;
        assert!(evaluate(&r, 1e-4).converged);
        let mut r = good();
        r.clk100_end = 200;
        assert!(evaluate(&r, 1e-4).timing);
        let mut r = good();
        r.max_tick_counts = 200_000;
        assert!(evaluate(&r, 1e-4).overrun);
    }
}
