//! Framing: header, CRC-16 and COBS, with a streaming decoder that
//! resynchronises at the next delimiter after any corruption.
//!
//! ```text
//! on the wire:  COBS( version | channel | seq_lo | seq_hi | payload … | crc_lo | crc_hi ) 0x00
//! ```
//!
//! * `version`: [`PROTOCOL_VERSION`].
//! * `channel`: [`Channel`] (1 request, 2 response, 3 event).
//! * `seq`: little-endian `u16`; a response echoes its request's `seq`,
//!   events count on their own.
//! * `payload`: the postcard encoding of a [`Request`](super::Request),
//!   [`Response`](super::Response) or [`Event`](super::Event), at most
//!   [`MAX_PAYLOAD`] bytes.
//! * `crc`: CRC-16/IBM-SDLC (X.25: poly 0x1021 reflected, init and xorout
//!   0xFFFF) over version … payload, little-endian.
//!
//! COBS removes every zero byte from the frame, so `0x00` only ever
//! delimits frames: after noise, a lost byte or a truncated frame the
//! decoder throws away what it has at the next `0x00` and the frame after
//! it is decoded normally. Empty frames (two delimiters in a row) are
//! ignored, so a sender may lead with a `0x00` to flush the receiver.

use crc::{Crc, CRC_16_IBM_SDLC};

/// The protocol version carried by every frame.
pub const PROTOCOL_VERSION: u8 = 9;
/// Header bytes before the payload: version, channel, seq (2).
pub const HEADER_LEN: usize = 4;
/// CRC bytes after the payload.
pub const CRC_LEN: usize = 2;
/// Largest payload (postcard message) of a frame, bytes.
pub const MAX_PAYLOAD: usize = 480;
/// Largest frame before COBS: header + payload + CRC.
pub const MAX_FRAME: usize = HEADER_LEN + MAX_PAYLOAD + CRC_LEN;
/// Largest COBS encoding of a frame, without the delimiter: one overhead
/// byte per started 254-byte block.
pub const MAX_COBS: usize = MAX_FRAME + MAX_FRAME / 254 + 1;
/// Largest frame on the wire, delimiter included.
pub const MAX_WIRE: usize = MAX_COBS + 1;

const CRC16: Crc<u16> = Crc::<u16>::new(&CRC_16_IBM_SDLC);

/// The CRC of the frame check sequence.
pub fn crc16(bytes: &[u8]) -> u16 {
    CRC16.checksum(bytes)
}

/// Which kind of message a frame carries.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum Channel {
    /// Host → board: a [`Request`](super::Request).
    Request = 1,
    /// Board → host: the [`Response`](super::Response) to the request with
    /// the same `seq`.
    Response = 2,
    /// Board → host, unsolicited: an [`Event`](super::Event) (telemetry,
    /// sweep points, completed lines).
    Event = 3,
}

impl Channel {
    /// The channel of a header byte.
    pub const fn from_byte(b: u8) -> Option<Self> {
        match b {
            1 => Some(Channel::Request),
            2 => Some(Channel::Response),
            3 => Some(Channel::Event),
            _ => None,
        }
    }
}

/// The decoded frame header.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub struct Header {
    /// Protocol version of the sender.
    pub version: u8,
    /// Message kind.
    pub channel: Channel,
    /// Sequence number.
    pub seq: u16,
}

/// Why a received frame was discarded.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum FrameError {
    /// The bytes between two delimiters are not valid COBS.
    Cobs,
    /// Shorter than header + CRC.
    TooShort,
    /// More than [`MAX_WIRE`] bytes without a delimiter; everything up to the
    /// next delimiter is discarded.
    Oversize,
    /// The CRC does not match.
    Crc,
    /// A CRC-valid frame of another protocol version (the sequence number
    /// is kept so the receiver can answer it).
    Version {
        /// The version byte received.
        got: u8,
        /// The frame's sequence number.
        seq: u16,
    },
    /// A CRC-valid frame with an unknown channel byte.
    Channel {
        /// The channel byte received.
        got: u8,
    },
}

/// Why a frame could not be encoded.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "defmt", derive(defmt::Format))]
pub enum EncodeError {
    /// The message does not fit [`MAX_PAYLOAD`] (or the output buffer).
    TooLarge,
}

/// COBS-encodes `src` into `dst` (the `cobs` crate); returns the encoded
/// length (no delimiter), or `None` if `dst` is too small.
pub fn cobs_encode(src: &[u8], dst: &mut [u8]) -> Option<usize> {
    cobs::try_encode(src, dst).ok()
}

/// COBS-decodes `buf` in place (the bytes between two delimiters, the
/// `cobs` crate); returns the decoded length, or `None` if it is not valid
/// COBS.
pub fn cobs_decode_in_place(buf: &mut [u8]) -> Option<usize> {
    cobs::decode_in_place(buf).ok()
}

/// Builds a complete wire frame (COBS + delimiter) into `out` from a header
/// and a payload already serialised; returns its length.
pub fn encode_frame(
    header: Header,
    payload: &[u8],
    out: &mut [u8; MAX_WIRE],
) -> Result<usize, EncodeError> {
    if payload.len() > MAX_PAYLOAD {
        return Err(EncodeError::TooLarge);
    }
    let mut raw = [0u8; MAX_FRAME];
    let seq = header.seq.to_le_bytes();
    let head = [header.version, header.channel as u8, seq[0], seq[1]];
    let body_len = HEADER_LEN + payload.len();
    raw.get_mut(..HEADER_LEN)
        .ok_or(EncodeError::TooLarge)?
        .copy_from_slice(&head);
    raw.get_mut(HEADER_LEN..body_len)
        .ok_or(EncodeError::TooLarge)?
        .copy_from_slice(payload);
    let crc = crc16(raw.get(..body_len).ok_or(EncodeError::TooLarge)?).to_le_bytes();
    raw.get_mut(body_len..body_len + CRC_LEN)
        .ok_or(EncodeError::TooLarge)?
        .copy_from_slice(&crc);
    let frame = raw.get(..body_len + CRC_LEN).ok_or(EncodeError::TooLarge)?;
    let n = cobs_encode(frame, out.as_mut_slice()).ok_or(EncodeError::TooLarge)?;
    *out.get_mut(n).ok_or(EncodeError::TooLarge)? = 0;
    Ok(n + 1)
}

/// Serialises `message` with postcard and frames it (see [`encode_frame`]).
pub fn encode_message<M: serde::Serialize>(
    header: Header,
    message: &M,
    out: &mut [u8; MAX_WIRE],
) -> Result<usize, EncodeError> {
    let mut payload = [0u8; MAX_PAYLOAD];
    let used = postcard::to_slice(message, &mut payload).map_err(|_| EncodeError::TooLarge)?;
    let len = used.len();
    encode_frame(
        header,
        payload.get(..len).ok_or(EncodeError::TooLarge)?,
        out,
    )
}

/// Streaming frame decoder with a fixed buffer (no allocation).
///
/// Feed it every received byte with [`FrameDecoder::push`]; at each
/// delimiter it yields the frame's header (the payload is then in
/// [`FrameDecoder::payload`]) or why the frame was discarded.
#[derive(Clone, Debug)]
pub struct FrameDecoder {
    buf: [u8; MAX_COBS],
    len: usize,
    overflow: bool,
    payload: (usize, usize),
}

impl Default for FrameDecoder {
    fn default() -> Self {
        Self::new()
    }
}

impl FrameDecoder {
    /// An empty decoder.
    pub const fn new() -> Self {
        Self {
            buf: [0; MAX_COBS],
            len: 0,
            overflow: false,
            payload: (0, 0),
        }
    }

    /// Forgets a partly received frame.
    pub fn reset(&mut self) {
        self.len = 0;
        self.overflow = false;
    }

    /// Bytes of a partly received frame.
    pub fn pending(&self) -> usize {
        self.len
    }

    /// Feeds one byte; at a delimiter returns the frame's header or the
    /// reason it was discarded (`None` otherwise, and for empty frames).
    pub fn push(&mut self, byte: u8) -> Option<Result<Header, FrameError>> {
        if byte != 0 {
            if self.overflow {
                return None;
            }
            match self.buf.get_mut(self.len) {
                Some(slot) => {
                    *slot = byte;
                    self.len += 1;
                    None
                }
                None => {
                    // Report once, then skip to the next delimiter.
                    self.overflow = true;
                    self.len = 0;
                    Some(Err(FrameError::Oversize))
                }
            }
        } else {
            let len = self.len;
            self.len = 0;
            if self.overflow {
                self.overflow = false;
                return None;
            }
            if len == 0 {
                return None;
            }
            Some(self.finish(len))
        }
    }

    fn finish(&mut self, len: usize) -> Result<Header, FrameError> {
        let encoded = self.buf.get_mut(..len).ok_or(FrameError::Oversize)?;
        let n = cobs_decode_in_place(encoded).ok_or(FrameError::Cobs)?;
        if n < HEADER_LEN + CRC_LEN {
            return Err(FrameError::TooShort);
        }
        let frame = self.buf.get(..n).ok_or(FrameError::TooShort)?;
        let (body, crc) = frame.split_at(n - CRC_LEN);
        let (lo, hi) = match crc {
            [lo, hi] => (*lo, *hi),
            _ => return Err(FrameError::TooShort),
        };
        if crc16(body) != u16::from_le_bytes([lo, hi]) {
            return Err(FrameError::Crc);
        }
        let (version, channel, seq) = match body {
            [v, c, s0, s1, ..] => (*v, *c, u16::from_le_bytes([*s0, *s1])),
            _ => return Err(FrameError::TooShort),
        };
        if version != PROTOCOL_VERSION {
            return Err(FrameError::Version { got: version, seq });
        }
        let channel = Channel::from_byte(channel).ok_or(FrameError::Channel { got: channel })?;
        self.payload = (HEADER_LEN, n - CRC_LEN);
        Ok(Header {
            version,
            channel,
            seq,
        })
    }

    /// The payload of the frame the last `push` returned `Ok` for (empty
    /// before the first). Valid until the next `push`.
    pub fn payload(&self) -> &[u8] {
        self.buf.get(self.payload.0..self.payload.1).unwrap_or(&[])
    }
}

#[cfg(test)]
mod tests {
    extern crate std;
    use super::*;
    use std::vec::Vec;

    fn roundtrip(data: &[u8]) {
        let mut enc = [0u8; 2 * MAX_WIRE];
        let n = cobs_encode(data, &mut enc).unwrap();
        assert!(enc[..n].iter().all(|&b| b != 0));
        assert!(n <= data.len() + data.len() / 254 + 1);
        let mut dec = enc[..n].to_vec();
        let m = cobs_decode_in_place(&mut dec).unwrap();
        assert_eq!(&dec[..m], data);
    }

    #[test]
    fn cobs_known_vectors() {
        // From the COBS paper / Wikipedia examples.
        let mut out = [0u8; 16];
        assert_eq!(cobs_encode(&[0x00], &mut out), Some(2));
        assert_eq!(&out[..2], &[0x01, 0x01]);
        assert_eq!(cobs_encode(&[0x11, 0x22, 0x00, 0x33], &mut out), Some(5));
        assert_eq!(&out[..5], &[0x03, 0x11, 0x22, 0x02, 0x33]);
        // Every frame has at least its header and CRC: the empty input,
        // which COBS variants encode differently, never occurs.
        for len in [1usize, 253, 254, 255, 256, 507, 508, 509, MAX_FRAME] {
            let zeros: Vec<u8> = (0..len).map(|i| (i % 7) as u8).collect();
            let ones: Vec<u8> = (0..len).map(|i| (i % 250 + 1) as u8).collect();
            roundtrip(&zeros);
            roundtrip(&ones);
        }
    }

    #[test]
    fn crc_check_value() {
        // CRC-16/IBM-SDLC check value for "123456789".
        assert_eq!(crc16(b"123456789"), 0x906E);
    }

    #[test]
    fn frame_roundtrip_and_resync_after_garbage() {
        let h = Header {
            version: PROTOCOL_VERSION,
            channel: Channel::Request,
            seq: 0xBEEF,
        };
        let mut wire = [0u8; MAX_WIRE];
        let n = encode_frame(h, &[0, 1, 2, 0, 0, 255], &mut wire).unwrap();
        let mut dec = FrameDecoder::new();
        let mut got = Vec::new();
        // Garbage, then the frame twice: the garbage spoils the first copy
        // (one bad frame at its delimiter), the second decodes. A sender
        // that leads with a delimiter loses nothing.
        for &b in [0x17u8, 0x42, 0x99]
            .iter()
            .chain(&wire[..n])
            .chain(&wire[..n])
        {
            if let Some(r) = dec.push(b) {
                got.push(r);
            }
        }
        assert_eq!(got.len(), 2);
        assert!(got[0].is_err());
        assert_eq!(got[1], Ok(h));
        assert_eq!(dec.payload(), &[0, 1, 2, 0, 0, 255]);
    }

    #[test]
    fn oversize_is_reported_once_then_resyncs() {
        let mut dec = FrameDecoder::new();
        let mut errors = 0;
        for _ in 0..3 * MAX_WIRE {
            if let Some(r) = dec.push(0x55) {
                assert_eq!(r, Err(FrameError::Oversize));
                errors += 1;
            }
        }
        assert_eq!(dec.push(0), None);
        assert_eq!(errors, 1);
        let h = Header {
            version: PROTOCOL_VERSION,
            channel: Channel::Event,
            seq: 1,
        };
        let mut wire = [0u8; MAX_WIRE];
        let n = encode_frame(h, &[9; MAX_PAYLOAD], &mut wire).unwrap();
        assert!(n <= MAX_WIRE);
        let results: Vec<_> = wire[..n].iter().filter_map(|&b| dec.push(b)).collect();
        assert_eq!(results, [Ok(h)]);
        assert_eq!(dec.payload().len(), MAX_PAYLOAD);
        assert_eq!(
            encode_frame(h, &[9; MAX_PAYLOAD + 1], &mut wire),
            Err(EncodeError::TooLarge)
        );
    }

    #[test]
    fn version_and_channel_are_checked_after_the_crc() {
        let mut raw = [PROTOCOL_VERSION + 1, 1, 7, 0, 0xAA];
        let mut frame = raw.to_vec();
        frame.extend_from_slice(&crc16(&raw).to_le_bytes());
        let mut enc = [0u8; 32];
        let n = cobs_encode(&frame, &mut enc).unwrap();
        let mut dec = FrameDecoder::new();
        let r: Vec<_> = enc[..n]
            .iter()
            .chain(&[0])
            .filter_map(|&b| dec.push(b))
            .collect();
        assert_eq!(
            r,
            [Err(FrameError::Version {
                got: PROTOCOL_VERSION + 1,
                seq: 7
            })]
        );
        raw[0] = PROTOCOL_VERSION;
        raw[1] = 9;
        let mut frame = raw.to_vec();
        frame.extend_from_slice(&crc16(&raw).to_le_bytes());
        let n = cobs_encode(&frame, &mut enc).unwrap();
        let r: Vec<_> = enc[..n]
            .iter()
            .chain(&[0])
            .filter_map(|&b| dec.push(b))
            .collect();
        assert_eq!(r, [Err(FrameError::Channel { got: 9 })]);
    }
}
