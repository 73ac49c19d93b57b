//! A board's link over a byte stream (a UART): the one loop every
//! firmware board runs and the host tests drive.
//!
//! ```text
//! receive interrupt (or a polled UART)     main context, every wake-up
//!   byte → RxRing::push (drop + count       serve(handler, core, rx, send):
//!          when full, never waits)            rx: ≤ RX_CHUNK bytes out of the ring
//!                                             Handler::receive: frames → requests → answers
//!                                             Handler::poll: events (telemetry, sweep, lines)
//! ```
//!
//! The framing (COBS, CRC, version, the resynchronising decoder) is the
//! [`Handler`]'s own ([`FrameDecoder`](super::FrameDecoder)); this module
//! only moves bytes between a transport and it, in bounded steps, so the
//! same code serves QEMU's UART on the processor-in-the-loop boards, the
//! STM32F4's USART2 and the byte-by-byte tests on the host.
//!
//! Where bytes arrive in an interrupt, [`RxRing`] is the bounded buffer
//! between the interrupt and [`serve`]: `push` is O(1) and never waits
//! (a full ring drops the byte and counts it; the frame it belonged to
//! then fails its CRC or COBS check and is counted by the handler, and
//! the decoder resynchronises at the next delimiter).

use heapless::Deque;
use sqdm_core::Real;

use super::board::{Core, Handler, Lock};

/// Received bytes handed to the [`Handler`] per [`serve`] step at most:
/// one step then answers at most a few short requests before it polls
/// the events, so telemetry keeps flowing while a host sends.
pub const RX_CHUNK: usize = 64;

/// Bytes between a receive interrupt and the link: a bounded FIFO that
/// drops (and counts) what does not fit instead of waiting.
#[derive(Clone, Debug)]
pub struct RxRing<const C: usize> {
    bytes: Deque<u8, C>,
    dropped: u32,
}

impl<const C: usize> Default for RxRing<C> {
    fn default() -> Self {
        Self::new()
    }
}

impl<const C: usize> RxRing<C> {
    /// An empty ring (`const`, so it can sit in a `static`).
    pub const fn new() -> Self {
        Self {
            bytes: Deque::new(),
            dropped: 0,
        }
    }

    /// Appends a received byte; `false` (and counted) if the ring is full.
    pub fn push(&mut self, byte: u8) -> bool {
        if self.bytes.push_back(byte).is_ok() {
            true
        } else {
            self.count_drop();
            false
        }
    }

    /// Counts a byte lost before it reached the ring (e.g. a UART
    /// overrun), so the loss shows where the ring's own drops do.
    pub fn count_drop(&mut self) {
        self.dropped = self.dropped.saturating_add(1);
    }

    /// Moves the oldest bytes into `out`, as many as fit; returns how many.
    pub fn pop_into(&mut self, out: &mut [u8]) -> usize {
        let mut n = 0;
        for slot in out.iter_mut() {
            match self.bytes.pop_front() {
                Some(b) => {
                    *slot = b;
                    n += 1;
                }
                None => break,
            }
        }
        n
    }

    /// Bytes waiting.
    pub fn len(&self) -> usize {
        self.bytes.len()
    }

    /// Whether no byte is waiting.
    pub fn is_empty(&self) -> bool {
        self.bytes.is_empty()
    }

    /// Bytes dropped since start (ring full or counted by the caller).
    pub fn dropped(&self) -> u32 {
        self.dropped
    }
}

/// What one [`serve`] step did.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Served {
    /// Bytes taken from the transport.
    pub received: usize,
    /// Frames handed to `send` (answers and events).
    pub sent: usize,
}

impl Served {
    /// Nothing came in and nothing went out: the caller may sleep until
    /// the next interrupt.
    pub fn idle(&self) -> bool {
        self.received == 0 && self.sent == 0
    }
}

/// Re-lends a caller's lock for one call (the handler takes its lock by
/// value; the step needs it twice).
struct Relock<'a, K>(&'a mut K);

impl<T: Real, const N: usize, const L: usize, K: Lock<Core<T, N, L>>> Lock<Core<T, N, L>>
    for Relock<'_, K>
{
    fn with<R>(&mut self, f: impl FnOnce(&mut Core<T, N, L>) -> R) -> R {
        self.0.with(f)
    }
}

/// One step of a board's link: up to [`RX_CHUNK`] bytes from `rx` (which
/// fills the buffer it is given and returns how many bytes it wrote) into
/// the handler — every complete request is decoded, handled and answered
/// through `send` — then the pending events (at most
/// [`EVENTS_PER_POLL`](super::EVENTS_PER_POLL) frames). `send` returns
/// `false` when it had to drop a frame (counted by the handler).
///
/// Runs in the main context: the core is locked only inside the
/// handler's short sections (copy a status, swap a validated controller,
/// pop telemetry), never while bytes are read or frames sent.
pub fn serve<T, const N: usize, const L: usize, K>(
    handler: &mut Handler<T, N, L>,
    core: &mut K,
    mut rx: impl FnMut(&mut [u8]) -> usize,
    send: &mut impl FnMut(&[u8]) -> bool,
) -> Served
where
    T: Real,
    K: Lock<Core<T, N, L>>,
{
    let mut buf = [0u8; RX_CHUNK];
    let received = rx(&mut buf).min(RX_CHUNK);
    let mut sent = 0;
    let mut counted = |frame: &[u8]| {
        sent += 1;
        send(frame)
    };
    if received > 0 {
        handler.receive(
            buf.get(..received).unwrap_or(&[]),
            Relock(core),
            &mut counted,
        );
    }
    handler.poll(Relock(core), &mut counted);
    Served { received, sent }
}
