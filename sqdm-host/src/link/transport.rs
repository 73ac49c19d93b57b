//! Byte transports: serial ports (real or pseudo-terminals), TCP sockets
//! and in-process pipes, behind one small trait with read timeouts.

use std::io::{self, Read, Write};
use std::net::{TcpStream, ToSocketAddrs};
use std::path::Path;
use std::sync::mpsc::{self, Receiver, RecvTimeoutError, Sender};
use std::time::Duration;

use super::error::LinkError;

/// A byte pipe to a board.
pub trait Transport: Send {
    /// Reads what has arrived, waiting at most the timeout; `Ok(0)` means
    /// nothing arrived in time. A closed link is an error.
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize>;
    /// Writes all of `bytes` (within the timeout).
    fn write_all_bytes(&mut self, bytes: &[u8]) -> io::Result<()>;
    /// Sets the read (and write) timeout.
    fn set_timeout(&mut self, timeout: Duration) -> io::Result<()>;
    /// Discards whatever was received and not read yet.
    fn clear_input(&mut self) -> io::Result<()>;
    /// The port or address, for messages.
    fn name(&self) -> String;
}

fn timeout_is_empty(e: io::Error) -> io::Result<usize> {
    match e.kind() {
        io::ErrorKind::TimedOut | io::ErrorKind::WouldBlock | io::ErrorKind::Interrupted => Ok(0),
        _ => Err(e),
    }
}

/// A serial port (a device, or one end of a pseudo-terminal pair).
pub struct SerialTransport {
    port: Box<dyn serialport::SerialPort>,
    name: String,
}

impl SerialTransport {
    /// Wraps an open port.
    pub fn new(port: Box<dyn serialport::SerialPort>, name: impl Into<String>) -> Self {
        Self {
            port,
            name: name.into(),
        }
    }

    /// Opens `path` at `baud` (8N1, no flow control) exclusively, with
    /// clear errors for a missing or busy port.
    pub fn open(path: &str, baud: u32) -> Result<Self, LinkError> {
        if !Path::new(path).exists() {
            return Err(LinkError::PortMissing(path.to_string()));
        }
        let port = serialport::new(path, baud)
            .timeout(Duration::from_millis(50))
            .open()
            .map_err(|e| match e.kind() {
                serialport::ErrorKind::NoDevice => LinkError::PortBusy(path.to_string()),
                serialport::ErrorKind::Io(io::ErrorKind::NotFound) => {
                    LinkError::PortMissing(path.to_string())
                }
                _ => LinkError::Open {
                    port: path.to_string(),
                    detail: e.to_string(),
                },
            })?;
        Ok(Self::new(port, path))
    }
}

impl Transport for SerialTransport {
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.port.read(buf) {
            Ok(n) => Ok(n),
            Err(e) => timeout_is_empty(e),
        }
    }

    fn write_all_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.port.write_all(bytes)?;
        self.port.flush()
    }

    fn set_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        self.port
            .set_timeout(timeout)
            .map_err(|e| io::Error::other(e.to_string()))
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.port
            .clear(serialport::ClearBuffer::Input)
            .map_err(|e| io::Error::other(e.to_string()))
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}

/// A TCP connection.
pub struct TcpTransport {
    stream: TcpStream,
    name: String,
}

impl TcpTransport {
    /// Connects to `addr` (e.g. `127.0.0.1:7878`).
    pub fn connect(addr: &str) -> Result<Self, LinkError> {
        let open = |detail: String| LinkError::Open {
            port: addr.to_string(),
            detail,
        };
        let target = addr
            .to_socket_addrs()
            .map_err(|e| open(e.to_string()))?
            .next()
            .ok_or_else(|| open("no address".into()))?;
        let stream = TcpStream::connect_timeout(&target, Duration::from_secs(2))
            .map_err(|e| open(e.to_string()))?;
        Self::from_stream(stream, addr)
    }

    /// Wraps an accepted or connected stream.
    pub fn from_stream(stream: TcpStream, name: &str) -> Result<Self, LinkError> {
        stream.set_nodelay(true).map_err(|e| LinkError::Open {
            port: name.to_string(),
            detail: e.to_string(),
        })?;
        let mut t = Self {
            stream,
            name: name.to_string(),
        };
        t.set_timeout(Duration::from_millis(50))
            .map_err(|e| LinkError::Open {
                port: name.to_string(),
                detail: e.to_string(),
            })?;
        Ok(t)
    }
}

impl Transport for TcpTransport {
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        match self.stream.read(buf) {
            Ok(0) => Err(io::Error::new(
                io::ErrorKind::ConnectionAborted,
                "connection closed",
            )),
            Ok(n) => Ok(n),
            Err(e) => timeout_is_empty(e),
        }
    }

    fn write_all_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.stream.write_all(bytes)
    }

    fn set_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        let t = Some(timeout.max(Duration::from_micros(100)));
        self.stream.set_read_timeout(t)?;
        self.stream.set_write_timeout(t)
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.stream.set_nonblocking(true)?;
        let mut buf = [0u8; 4096];
        let result = loop {
            match self.stream.read(&mut buf) {
                Ok(0) => break Ok(()),
                Ok(_) => continue,
                Err(e) if e.kind() == io::ErrorKind::WouldBlock => break Ok(()),
                Err(e) => break Err(e),
            }
        };
        self.stream.set_nonblocking(false)?;
        result
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}

/// One end of an in-process byte pipe (tests, `console --emulated`).
pub struct PipeTransport {
    rx: Receiver<Vec<u8>>,
    tx: Sender<Vec<u8>>,
    pending: Vec<u8>,
    timeout: Duration,
    name: String,
}

/// Two connected pipe ends.
pub fn pipe(name: &str) -> (PipeTransport, PipeTransport) {
    let (a_tx, b_rx) = mpsc::channel();
    let (b_tx, a_rx) = mpsc::channel();
    let end = |rx, tx| PipeTransport {
        rx,
        tx,
        pending: Vec::new(),
        timeout: Duration::from_millis(50),
        name: name.to_string(),
    };
    (end(a_rx, a_tx), end(b_rx, b_tx))
}

impl Transport for PipeTransport {
    fn read_some(&mut self, buf: &mut [u8]) -> io::Result<usize> {
        if self.pending.is_empty() {
            match self.rx.recv_timeout(self.timeout) {
                Ok(bytes) => self.pending = bytes,
                Err(RecvTimeoutError::Timeout) => return Ok(0),
                Err(RecvTimeoutError::Disconnected) => {
                    return Err(io::Error::new(io::ErrorKind::BrokenPipe, "pipe closed"))
                }
            }
            while let Ok(more) = self.rx.try_recv() {
                self.pending.extend_from_slice(&more);
                if self.pending.len() >= buf.len() {
                    break;
                }
            }
        }
        let n = buf.len().min(self.pending.len());
        buf[..n].copy_from_slice(&self.pending[..n]);
        self.pending.drain(..n);
        Ok(n)
    }

    fn write_all_bytes(&mut self, bytes: &[u8]) -> io::Result<()> {
        self.tx
            .send(bytes.to_vec())
            .map_err(|_| io::Error::new(io::ErrorKind::BrokenPipe, "pipe closed"))
    }

    fn set_timeout(&mut self, timeout: Duration) -> io::Result<()> {
        self.timeout = timeout;
        Ok(())
    }

    fn clear_input(&mut self) -> io::Result<()> {
        self.pending.clear();
        while self.rx.try_recv().is_ok() {}
        Ok(())
    }

    fn name(&self) -> String {
        self.name.clone()
    }
}

/// Opens a port spec: `tcp://HOST:PORT` (or `HOST:PORT` with a colon and
/// no slash) for TCP, anything else a serial device path.
pub fn open_port(spec: &str, baud: u32) -> Result<Box<dyn Transport>, LinkError> {
    if let Some(addr) = spec.strip_prefix("tcp://") {
        return Ok(Box::new(TcpTransport::connect(addr)?));
    }
    if !spec.contains('/') && spec.contains(':') {
        return Ok(Box::new(TcpTransport::connect(spec)?));
    }
    Ok(Box::new(SerialTransport::open(spec, baud)?))
}
