//! sqdm-hal: analog front end, converter drivers, sample loop and wire protocol.
#![no_std]
#![forbid(unsafe_code)]

pub mod drivers;
pub mod emulation;
pub mod frontend;
pub mod protocol;
pub mod sample_loop;
