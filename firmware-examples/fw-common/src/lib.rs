//! Target-independent pieces shared by the sqdm QEMU firmware examples.
//!
//! Everything here is plain `no_std` Rust without register access except
//! [`mps2`], whose functions are only meaningful on the MPS2 QEMU machines.
//! The math is host-testable: `cargo test -p fw-common` from the firmware
//! workspace root (it builds for the host because the root has no
//! `.cargo/config.toml`).
//!
//! This is a bring-up placeholder: the real per-sample computation will be
//! sqdm-core's 2DOF controller + plant model. Until then `sample_tick()` in the
//! firmware runs a first-order low-pass `y += a (x - y)` on a unit step, whose
//! samples must match the analytic continuous-time step response
//! `1 - exp(-t/tau)` exactly (up to rounding) when `a = 1 - exp(-Ts/tau)`.
#![no_std]
#![deny(missing_docs)]

pub mod lowpass;
pub mod mps2;
pub mod selfcheck;

/// Sample period of the control loop in microseconds (Ts = 5 ms, 200 Hz).
pub const TS_US: u32 = 5_000;

/// Number of SysTick samples one run lasts (200 x 5 ms = 1 s virtual time).
pub const N_TICKS: u32 = 200;

/// Time constant of the placeholder low-pass in microseconds (100 ms).
pub const TAU_US: u32 = 100_000;

/// Sample index at which the response is checked mid-transient
/// (t = 20 x 5 ms = 100 ms = one time constant, analytic value 1 - 1/e).
pub const CHECKPOINT_TICK: u32 = 20;

/// Design parameters of the placeholder filter.
///
/// The firmware's `broken-params` feature selects [`FilterParams::BROKEN`]:
/// a coefficient designed for the wrong sample period, the kind of mistake
/// the self-check must catch.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct FilterParams {
    /// Sample period the coefficient is designed for, in microseconds.
    pub design_ts_us: u32,
    /// Time constant, in microseconds.
    pub tau_us: u32,
}

impl FilterParams {
    /// Coefficient matches the SysTick period: the self-check passes.
    pub const NOMINAL: Self = Self {
        design_ts_us: TS_US,
        tau_us: TAU_US,
    };
    /// Coefficient designed for Ts = 1 ms while SysTick runs at 5 ms:
    /// the response is 5x too slow and the self-check must fail.
    pub const BROKEN: Self = Self {
        design_ts_us: 1_000,
        tau_us: TAU_US,
    };

    /// Discrete coefficient `a = 1 - exp(-Ts/tau)` (exact step-invariant
    /// discretisation of `tau y' = x - y`).
    pub fn alpha(&self) -> f32 {
        let r = self.design_ts_us as f32 / self.tau_us as f32;
        1.0 - libm::expf(-r)
    }
}

/// Analytic unit-step response of `tau y' = x - y` after `ticks` samples of
/// the real sample period [`TS_US`]: `1 - exp(-ticks Ts / tau)`.
pub fn analytic_step(ticks: u32) -> f32 {
    let t_over_tau = (ticks as f64 * TS_US as f64) / TAU_US as f64;
    (1.0 - libm::exp(-t_over_tau)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nominal_alpha() {
        let a = FilterParams::NOMINAL.alpha();
        assert!((a - 0.048_770_58).abs() < 1e-6, "{a}");
    }

    #[test]
    fn analytic_values() {
        assert!((analytic_step(CHECKPOINT_TICK) - 0.632_120_56).abs() < 1e-6);
        assert!((analytic_step(N_TICKS) - 0.999_954_6).abs() < 1e-6);
    }
}
