//! The board link's wire protocol, shared by the firmware and the host.
//!
//! # Layers
//!
//! * [`frame`]: a frame is `version | channel | seq (u16 LE) | payload |
//!   CRC-16 (LE)`, COBS-encoded and terminated by `0x00`. The decoder is
//!   streaming, bounded ([`MAX_WIRE`] bytes) and resynchronises at the
//!   next delimiter after any corruption.
//! * [`messages`]: postcard-encoded [`Request`], [`Response`] and
//!   [`Event`] enums, bounded (`heapless`) and versioned by
//!   [`PROTOCOL_VERSION`].
//! * [`board`](mod@board): the board's side — [`Core`] for the sample interrupt
//!   (loop, telemetry ring with drop counting, line recorder, sweep) and
//!   [`Handler`] for the main context (decode, validate with sqdm-core,
//!   swap, answer, stream).
//! * [`pil`]: processor in the loop, the front end over a sample received
//!   from the host.
//! * [`link`]: the board's link loop over a byte stream ([`serve`]: bytes
//!   → handler → answers, then events) and the bounded receive ring
//!   ([`RxRing`]) between a UART interrupt and it; every firmware board
//!   runs it.
//!
//! # Byte layout
//!
//! ```text
//! offset  size  field
//! 0       1     version   = 3
//! 1       1     channel   1 request (host→board), 2 response, 3 event (board→host)
//! 2       2     seq       u16 little-endian; a response echoes its request's seq,
//!                         events are numbered on their own (gaps = frames lost)
//! 4       n     payload   postcard: Request / Response / Event, n ≤ 480
//! 4+n     2     crc       CRC-16/IBM-SDLC (X.25) of bytes 0 .. 4+n, little-endian
//! ```
//!
//! The `4+n+2` bytes are COBS-encoded (no zero byte remains; ≤ 489 bytes)
//! and followed by one `0x00`. Postcard encodes integers as LEB128
//! varints (`u16`/`u32`/`u64`; `u8` as one byte), `f32` as 4 bytes
//! little-endian, `bool` as one byte, an enum as its variant index
//! (varint) followed by its fields in order, a `heapless::Vec`/`String`
//! as a varint length and its elements. For example `Ping { nonce: 7 }`
//! is the payload `00 07`, its frame `03 01 2A 00 00 07 crc crc` (seq 42).
//!
//! # Requests and their answers
//!
//! | request | answer | notes |
//! |---|---|---|
//! | `Ping{nonce}` | `Pong{nonce}` | |
//! | `Identify` | `Identity` | magic `SQDM`, protocol and firmware version, capabilities, capacities |
//! | `GetParams` | `Params(BoardParams)` | sqdm-core's `ControllerParams` (Ts, dip, the law that runs with its parameters, feedforward, limits) and the `SpectrumModel` it is built on |
//! | `SetParams(BoardParams)` | `Applied` or `Error(Param/…)` | validated by sqdm-core; swapped bumplessly; Ts only while stopped; a new law starts its state afresh |
//! | `Arm{vb}` | `Mode` | stopped only: new run at `vb` (none: the law's operating point on the model), lines and sweep cleared; `Error(ModelRequired)` on a board that waits for a pushed model |
//! | `Start` / `Stop` | `Mode` | resume (clears faults) / commanded SafeHold (aborts a sweep) |
//! | `SetFeedforward{enabled}` | `Ack` | bumpless |
//! | `Sweep(SweepRequest)` | `Ack`, then `Event::Sweep` ×n, `Event::SweepEnd` | stopped only |
//! | `AbortSweep` | `Ack` | |
//! | `GetSweep{offset}` | `Sweep(SweepChunk)` | ≤ 32 points |
//! | `Subscribe{decimation}` | `Ack`, then `Event::Telemetry` | ≤ 12 samples per frame; 0 = off |
//! | `Status` | `Status(BoardStatus)` | mode, loop counters, link counters, drops, the longest tick in cycles (boards that measure it) |
//! | `GetLine{pass, offset}` | `Line(LineChunk)` | ≤ 64 pixels; the last `L` passes are kept |
//! | `ResetCounters` | `Ack` | |
//! | `EndPass` | `Ack` | closes the pass being recorded (a frame's last pass has no turn after it) |
//! | `PilSample(PilSample)` | `PilBias(PilBias)` | boards with capability `PIL` only: one loop tick on the host's sample ([`pil`]) |
//!
//! # Versions
//!
//! postcard is not self-describing: a peer of another version would
//! misread every message, so the version byte is checked before the
//! payload and a frame of another version is answered
//! `Error(VersionMismatch)` (and counted). Nothing is appended to a
//! message without a new version: postcard encodes a struct as its fields
//! in order with no length, so a peer of the old layout would fail on (or
//! ignore) the extra bytes of a new field and a new peer could not decode
//! an old one. Version 8 appends `predictor: Option<NoiseEstimate>` to
//! [`BoardStatus`] (the running dip's multi-line predictor's noise
//! estimates; `None` when the feedforward does not predict) and
//! `turn_bins_per_sample` to sqdm-core's `FeedforwardParams` (the pass
//! turn spread over samples); versions 4–7
//! are listed in `sqdm-host/docs/link.md`. Version 3 appends `tick_cycles_max: Option<u32>` to
//! [`BoardStatus`] (the longest sample tick in core cycles; `None` on a
//! board that does not measure it); every other message is as in
//! version 2. Version 2 carries sqdm-core's
//! `ControllerParams` and `SpectrumModel` in `BoardParams` (every law,
//! the tracker included, and the model the law compensates), drops
//! `Select` (a `SetParams` does it), makes `Arm`'s bias optional and adds
//! `Error(ModelRequired)` and the status fields `model_required` and
//! `recovering`. Version 1 had `ControllerKind {Esc, Stc}` and both laws'
//! parameters side by side.
//!
//! Any request can be answered with `Error(WireError)` instead; the board
//! then changed nothing. A CRC-valid frame whose payload is no known
//! request is answered `Error(UnknownRequest)`; a frame of another
//! version `Error(VersionMismatch)`; a corrupt frame is not answered but
//! counted ([`LinkCounters`]).

pub mod board;
pub mod frame;
pub mod link;
pub mod messages;
pub mod pil;

pub use board::{board, Core, Handler, Lock, EVENTS_PER_POLL, SWEEP_CAPACITY, TELEMETRY_RING};
pub use frame::{
    cobs_decode_in_place, cobs_encode, crc16, encode_frame, encode_message, Channel, EncodeError,
    FrameDecoder, FrameError, Header, CRC_LEN, HEADER_LEN, MAX_COBS, MAX_FRAME, MAX_PAYLOAD,
    MAX_WIRE, PROTOCOL_VERSION,
};
pub use link::{serve, RxRing, Served, RX_CHUNK};
pub use messages::*;
pub use pil::{HostReadError, PilFrontEnd};

#[cfg(test)]
mod tests;
