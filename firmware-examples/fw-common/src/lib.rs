//! Target-independent pieces of the sqdm firmware examples.
//!
//! The QEMU firmware emulates the microscope in firmware and runs the real
//! control loop against it, with the same code as the host emulator:
//! sqdm-hal's `PlantFrontEnd` (sqdm-core's plant under sqdm-hal's raster
//! scan over a small embedded potential map, [`map`], geometry in
//! [`geometry`]) driven by sqdm-hal's `SampleLoop` with sqdm-core's
//! `TwoDof` (sqdm's tracker + feedforward, [`config`]), all in
//! [`emulation::ScanLoop`]. At the end [`selfcheck`] compares the image
//! with the one `build.rs` precomputed on the host.
//!
//! Everything here is plain `no_std` Rust without register access except
//! [`mps2`], whose functions are only meaningful on the MPS2 QEMU machines.
//! It is host-testable: `cargo test -p fw-common` from the firmware
//! workspace root (it builds for the host because the root has no
//! `.cargo/config.toml`); the tests include the full closed-loop raster.
#![no_std]
#![deny(missing_docs)]

pub mod config;
pub mod emulation;
pub mod geometry;
pub mod map;
pub mod mps2;
pub mod selfcheck;

pub use config::TS_US;

#[cfg(feature = "defmt")]
impl defmt::Format for config::Variant {
    fn format(&self, f: defmt::Formatter<'_>) {
        let name = match self {
            config::Variant::Nominal => "Nominal",
            config::Variant::PllModelTooSlow => "PllModelTooSlow",
            config::Variant::OuterSlope => "OuterSlope",
        };
        defmt::write!(f, "{=str}", name)
    }
}
