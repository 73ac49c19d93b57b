//! Placeholder per-sample computation: first-order low-pass
//! `y[k+1] = y[k] + a (x[k] - y[k])`, in f32 (Cortex-M4F, hardware FPU) and
//! in Q16.16 fixed point (Cortex-M0/ARMv6-M: integer-only sample path).

use crate::FilterParams;

/// f32 low-pass (uses the FPU on thumbv7em-none-eabihf).
#[derive(Clone, Copy, Debug)]
pub struct LowPassF32 {
    a: f32,
    y: f32,
}

impl LowPassF32 {
    /// Filter at rest (`y = 0`) with coefficient from `p`.
    pub fn new(p: FilterParams) -> Self {
        Self { a: p.alpha(), y: 0.0 }
    }

    /// One sample: returns the new output.
    #[inline]
    pub fn step(&mut self, x: f32) -> f32 {
        self.y += self.a * (x - self.y);
        self.y
    }

    /// Current output.
    pub fn output(&self) -> f32 {
        self.y
    }
}

/// Number of fractional bits of the Q16.16 format.
pub const Q: u32 = 16;
/// 1.0 in Q16.16.
pub const ONE_Q16: i32 = 1 << Q;

/// Convert f32 to Q16.16 with rounding (init-time only).
pub fn f32_to_q16(v: f32) -> i32 {
    let s = v * ONE_Q16 as f32;
    (if s >= 0.0 { s + 0.5 } else { s - 0.5 }) as i32
}

/// Convert Q16.16 to f32 (for logging/checking only).
pub fn q16_to_f32(v: i32) -> f32 {
    v as f32 / ONE_Q16 as f32
}

/// Q16.16 fixed-point low-pass: the per-sample path is integer only
/// (one 32x32->64 multiply, a shift, adds), so it suits FPU-less cores.
/// The coefficient is computed once at init (soft-float is fine there).
#[derive(Clone, Copy, Debug)]
pub struct LowPassQ16 {
    a: i32,
    y: i32,
}

impl LowPassQ16 {
    /// Filter at rest (`y = 0`) with coefficient from `p`.
    pub fn new(p: FilterParams) -> Self {
        Self {
            a: f32_to_q16(p.alpha()),
            y: 0,
        }
    }

    /// One sample (input and output in Q16.16), rounding to nearest.
    #[inline]
    pub fn step(&mut self, x: i32) -> i32 {
        let e = x.wrapping_sub(self.y) as i64;
        let inc = (e * self.a as i64 + (1 << (Q - 1))) >> Q;
        self.y = self.y.wrapping_add(inc as i32);
        self.y
    }

    /// Current output in Q16.16.
    pub fn output(&self) -> i32 {
        self.y
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{analytic_step, CHECKPOINT_TICK, N_TICKS};

    #[test]
    fn f32_matches_analytic() {
        let mut f = LowPassF32::new(FilterParams::NOMINAL);
        for k in 1..=N_TICKS {
            let y = f.step(1.0);
            assert!((y - analytic_step(k)).abs() < 1e-5, "k={k} y={y}");
        }
    }

    #[test]
    fn q16_matches_analytic() {
        let mut f = LowPassQ16::new(FilterParams::NOMINAL);
        for k in 1..=N_TICKS {
            let y = q16_to_f32(f.step(ONE_Q16));
            assert!((y - analytic_step(k)).abs() < 5e-4, "k={k} y={y}");
        }
    }

    #[test]
    fn broken_is_off() {
        let mut f = LowPassF32::new(FilterParams::BROKEN);
        let mut y = 0.0;
        for _ in 0..CHECKPOINT_TICK {
            y = f.step(1.0);
        }
        assert!((y - analytic_step(CHECKPOINT_TICK)).abs() > 0.1);
    }
}
