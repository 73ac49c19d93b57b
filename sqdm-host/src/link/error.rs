//! The link's errors.

use sqdm_hal::protocol::WireError;

/// Why talking to a board failed.
#[derive(Debug, thiserror::Error)]
pub enum LinkError {
    /// The serial device does not exist.
    #[error("serial port {0} does not exist (is the board plugged in? `sqdm emulate --pty` prints a path)")]
    PortMissing(String),
    /// The serial device is open elsewhere.
    #[error("serial port {0} is busy: another program (a console, a terminal) has it open")]
    PortBusy(String),
    /// Opening the port or socket failed otherwise.
    #[error("cannot open {port}: {detail}")]
    Open {
        /// The port or address.
        port: String,
        /// What the OS said.
        detail: String,
    },
    /// Reading or writing failed (the device went away, the socket closed).
    #[error("link I/O error on {port}: {source}")]
    Io {
        /// The port or address.
        port: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// No response in time, after every retry the request allowed.
    #[error("no answer to {request} from {port} within {timeout_ms} ms ({attempts} attempt(s))")]
    Timeout {
        /// The port or address.
        port: String,
        /// Which request.
        request: String,
        /// Per-attempt timeout, ms.
        timeout_ms: u64,
        /// Attempts made.
        attempts: u32,
    },
    /// Something answers, but not an sqdm board.
    #[error("{port} is not an sqdm board: {detail}")]
    WrongDevice {
        /// The port or address.
        port: String,
        /// What was seen instead.
        detail: String,
    },
    /// The board speaks another protocol version.
    #[error("protocol version mismatch: the board speaks version {board}, this host {host} (update the firmware or the host tools)")]
    VersionMismatch {
        /// The board's version.
        board: u8,
        /// This host's version.
        host: u8,
    },
    /// The board refused the request with a typed error; nothing changed.
    #[error("board refused: {0}")]
    Board(WireError),
    /// The board answered with a response of the wrong kind.
    #[error("unexpected answer to {request}: {got}")]
    Unexpected {
        /// Which request.
        request: String,
        /// What came back.
        got: String,
    },
    /// A host-side argument is invalid (e.g. an unknown parameter name).
    #[error("{0}")]
    Invalid(String),
}

impl LinkError {
    /// Whether the link itself failed (as opposed to the board refusing):
    /// worth reconnecting.
    pub fn is_link_failure(&self) -> bool {
        matches!(
            self,
            LinkError::Io { .. } | LinkError::Timeout { .. } | LinkError::PortMissing(_)
        )
    }
}

impl From<sqdm_core::ParamError> for LinkError {
    /// A parameter rejected on the host side, by sqdm-core's own check.
    fn from(e: sqdm_core::ParamError) -> Self {
        LinkError::Invalid(e.to_string())
    }
}

impl From<crate::sim::SimError> for LinkError {
    /// A scan set-up (map, raster, model) that cannot be built.
    fn from(e: crate::sim::SimError) -> Self {
        LinkError::Invalid(e.to_string())
    }
}
