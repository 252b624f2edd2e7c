//! Framing and (de)serialisation of [`Message`]s.
//!
//! A frame is a 5-byte header followed by the bincode-2 body (standard config: little endian,
//! varint integers):
//!
//! | bytes | content |
//! |---|---|
//! | 0..2 | [`MAGIC`] |
//! | 2..4 | [`PROTOCOL_VERSION`], `u16` little endian |
//! | 4 | [`Message::KIND`] |
//! | 5.. | `bincode::serde` body of the message |
//!
//! [`decode`] rejects an oversized frame before looking at it, then checks the header, the body,
//! that nothing trails the body, and finally [`Message::validate`]. It never panics, and the
//! memory it allocates stays within about the frame's size plus serde's 1 MiB per-sequence
//! pre-allocation cap: length prefixes are never trusted for a `with_capacity`.

use bincode::config::{Configuration, Limit, LittleEndian, Varint};
use bincode::enc::write::{SizeWriter, Writer};
use bincode::error::{DecodeError, EncodeError};

use crate::{Message, PROTOCOL_VERSION, ProtoError};

/// First two bytes of every frame.
pub const MAGIC: [u8; 2] = [0xC0, 0x31];

/// Length of the frame header: magic, version, kind.
pub const HEADER_LEN: usize = 5;

/// Ceiling on the bytes bincode may claim while decoding one body. Frames are already capped by
/// [`Message::MAX_BYTES`] (256 MiB at most) before decoding; this is a backstop, generous
/// because bincode claims a primitive's in-memory size even for a 1-byte varint.
const DECODE_LIMIT: usize = 1 << 30;

/// Spelled out so that a change of bincode's defaults cannot silently change the wire format.
type WireConfig = Configuration<LittleEndian, Varint, Limit<DECODE_LIMIT>>;

fn config() -> WireConfig {
    bincode::config::standard().with_limit::<DECODE_LIMIT>()
}

/// Encodes `m` into a frame.
///
/// Does not call [`Message::validate`]: the receiver does. Fails with
/// [`ProtoError::TooLarge`] if the frame would exceed [`Message::MAX_BYTES`], since no receiver
/// would accept it.
pub fn encode<M: Message>(m: &M) -> Result<Vec<u8>, ProtoError> {
    let encode_err = |source: EncodeError| ProtoError::Encode {
        kind: M::NAME,
        source,
    };

    // Size first so the frame is allocated once: weights can be hundreds of MiB.
    let mut size = SizeWriter::default();
    bincode::serde::encode_into_writer(m, &mut size, config()).map_err(encode_err)?;
    let len = HEADER_LEN + size.bytes_written;
    if len > M::MAX_BYTES {
        return Err(ProtoError::TooLarge {
            kind: M::NAME,
            len,
            limit: M::MAX_BYTES,
        });
    }

    let mut frame = Vec::with_capacity(len);
    frame.extend_from_slice(&MAGIC);
    frame.extend_from_slice(&PROTOCOL_VERSION.to_le_bytes());
    frame.push(M::KIND);
    bincode::serde::encode_into_writer(m, VecWriter(&mut frame), config()).map_err(encode_err)?;
    debug_assert_eq!(frame.len(), len);
    Ok(frame)
}

/// Decodes and validates a frame written by [`encode`].
pub fn decode<M: Message>(bytes: &[u8]) -> Result<M, ProtoError> {
    let len = bytes.len();
    if len > M::MAX_BYTES {
        return Err(ProtoError::TooLarge {
            kind: M::NAME,
            len,
            limit: M::MAX_BYTES,
        });
    }

    let (version, kind, body) = split_header(bytes, M::NAME)?;
    if version != PROTOCOL_VERSION {
        return Err(ProtoError::WrongVersion {
            got: version,
            expected: PROTOCOL_VERSION,
        });
    }
    if kind != M::KIND {
        return Err(ProtoError::WrongKind {
            got: kind,
            expected: M::NAME,
        });
    }

    let (m, used) =
        bincode::serde::decode_from_slice::<M, _>(body, config()).map_err(|e| match e {
            DecodeError::UnexpectedEnd { additional } => ProtoError::Truncated {
                kind: M::NAME,
                len,
                needed: len.saturating_add(additional),
            },
            source => ProtoError::Decode {
                kind: M::NAME,
                source,
            },
        })?;
    let extra = body.len().saturating_sub(used);
    if extra > 0 {
        return Err(ProtoError::TrailingBytes {
            kind: M::NAME,
            extra,
        });
    }

    m.validate()?;
    Ok(m)
}

/// Reads the header of a frame without decoding the body: `(protocol version, kind byte)`.
///
/// Checks the magic only, so that a receiver can report a peer's version even when it is not
/// [`PROTOCOL_VERSION`].
pub fn peek_header(bytes: &[u8]) -> Result<(u16, u8), ProtoError> {
    split_header(bytes, "frame").map(|(version, kind, _)| (version, kind))
}

/// `(version, kind, body)` of a frame whose magic is right; errors name `name`.
fn split_header<'a>(
    bytes: &'a [u8],
    name: &'static str,
) -> Result<(u16, u8, &'a [u8]), ProtoError> {
    let Some((&[m0, m1, v0, v1, kind], body)) = bytes.split_first_chunk::<HEADER_LEN>() else {
        return Err(ProtoError::Truncated {
            kind: name,
            len: bytes.len(),
            needed: HEADER_LEN,
        });
    };
    if [m0, m1] != MAGIC {
        return Err(ProtoError::BadMagic {
            got: [m0, m1],
            expected: MAGIC,
        });
    }
    Ok((u16::from_le_bytes([v0, v1]), kind, body))
}

/// Appends to a `Vec` whose capacity was sized beforehand.
struct VecWriter<'a>(&'a mut Vec<u8>);

impl Writer for VecWriter<'_> {
    fn write(&mut self, bytes: &[u8]) -> Result<(), EncodeError> {
        self.0.extend_from_slice(bytes);
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Control;

    #[test]
    fn header_layout() {
        let frame = encode(&Control::Pause { learner: 3 }).unwrap();
        assert_eq!(&frame[..2], &MAGIC);
        assert_eq!(u16::from_le_bytes([frame[2], frame[3]]), PROTOCOL_VERSION);
        assert_eq!(frame[4], <Control as Message>::KIND);
        // Enum variant index 1 and the learner epoch, each a one-byte varint.
        assert_eq!(&frame[HEADER_LEN..], &[1, 3]);
    }

    #[test]
    fn peek_header_reads_foreign_versions() {
        let mut frame = encode(&Control::Resume { learner: 1 }).unwrap();
        frame[2..4].copy_from_slice(&7u16.to_le_bytes());
        assert_eq!(
            peek_header(&frame).unwrap(),
            (7, <Control as Message>::KIND)
        );
    }

    #[test]
    fn peek_header_rejects_short_and_foreign_frames() {
        assert!(matches!(
            peek_header(&[0xC0, 0x31, 1, 0]),
            Err(ProtoError::Truncated { .. })
        ));
        assert!(matches!(
            peek_header(b"hello"),
            Err(ProtoError::BadMagic { .. })
        ));
    }
}
