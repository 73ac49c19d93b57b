//! The board link on the host: transports (serial ports, pseudo-terminals,
//! TCP, in-process pipes), the protocol client with timeouts and retries,
//! the emulated board, scan recording, and the processor-in-the-loop run
//! against the QEMU firmware ([`pil`]).
//!
//! The wire protocol itself is [`sqdm_hal::protocol`], shared with the
//! firmware.

pub mod advise;
pub mod client;
pub mod emulator;
pub mod error;
pub mod lock;
pub mod names;
pub mod pil;
pub mod record;
pub mod transport;

pub use client::{Client, ClientStats, Line, LinkSettings};
pub use emulator::{EmulatedBoard, EmulatorConfig, Pace, TimingSnapshot};
pub use error::LinkError;
pub use lock::{lock, relock, LockError, LockOptions, LockReport, RelockReport};
pub use record::{record, RecordOptions, Recording};
pub use transport::{open_port, pipe, PipeTransport, SerialTransport, TcpTransport, Transport};
