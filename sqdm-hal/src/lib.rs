//! sqdm-hal: analog front end, converter drivers, sample loop and wire protocol.
#![no_std]
#![forbid(unsafe_code)]
// Board code must not panic: no unwrap/expect/panic/indexing outside tests.
#![cfg_attr(
    not(test),
    deny(
        clippy::unwrap_used,
        clippy::expect_used,
        clippy::panic,
        clippy::indexing_slicing
    )
)]

pub mod drivers;
pub mod emulation;
pub mod frontend;
pub mod protocol;
pub mod recorder;
pub mod sample_loop;
pub mod scan;
