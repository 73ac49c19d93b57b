//! Code-size probes (feature `probe`, off by default): one
//! `#[inline(never)]`, non-generic function per per-sample step, so the
//! disassembly of the library for a target shows exactly what one step
//! costs there. `scripts/step-instructions.sh` builds these for
//! `thumbv6m-none-eabi` and `thumbv7em-none-eabihf` and counts the
//! instructions and the compiler-rt helper calls of each.

use crate::esc::{Esc, EscState, EscStep};
use crate::fx::Fx;
use crate::stc::{Stc, StcStep};
use crate::twodof::{Output, TwoDof, TwoDofState};

/// Feedforward capacity of the 2DOF probes.
pub const BINS: usize = 256;

/// One ESC step in `f32`.
#[inline(never)]
pub fn esc_step_f32(esc: &Esc<f32>, state: &mut EscState<f32>, delta_f: f32) -> EscStep<f32> {
    esc.step(state, delta_f)
}

/// One ESC step in fixed point.
#[inline(never)]
pub fn esc_step_fx(esc: &Esc<Fx>, state: &mut EscState<Fx>, delta_f: Fx) -> EscStep<Fx> {
    esc.step(state, delta_f)
}

/// One STC step in `f32`.
#[inline(never)]
pub fn stc_step_f32(stc: &Stc<f32>, delta_f: f32) -> StcStep<f32> {
    stc.step(delta_f)
}

/// One STC step in fixed point.
#[inline(never)]
pub fn stc_step_fx(stc: &Stc<Fx>, delta_f: Fx) -> StcStep<Fx> {
    stc.step(delta_f)
}

/// One full 2DOF step (feedback, feedforward, clamps, faults) in `f32`.
#[inline(never)]
pub fn twodof_step_f32(
    ctrl: &TwoDof<f32>,
    state: &mut TwoDofState<f32, BINS>,
    delta_f: f32,
    x: f32,
) -> Output<f32> {
    ctrl.step(state, delta_f, x)
}

/// One full 2DOF step in fixed point.
#[inline(never)]
pub fn twodof_step_fx(
    ctrl: &TwoDof<Fx>,
    state: &mut TwoDofState<Fx, BINS>,
    delta_f: Fx,
    x: Fx,
) -> Output<Fx> {
    ctrl.step(state, delta_f, x)
}

/// One fixed-point multiplication (the kernel every product goes through).
#[inline(never)]
pub fn fx_mul(a: Fx, b: Fx) -> Fx {
    a * b
}
