//! The one error type of this crate.

use bincode::error::{DecodeError, EncodeError};

/// Everything that can go wrong while encoding, decoding or validating a message, or while
/// building a key expression.
///
/// `kind` fields carry [`Message::NAME`](crate::Message::NAME) of the message involved, so a
/// receiver can count drops per topic without knowing the type.
#[derive(thiserror::Error, Debug)]
pub enum ProtoError {
    /// The frame is longer than the message type's byte limit; nothing was decoded.
    #[error("{kind} frame is {len} bytes, over its limit of {limit} bytes")]
    TooLarge {
        /// Message type.
        kind: &'static str,
        /// Length of the frame in bytes.
        len: usize,
        /// [`Message::MAX_BYTES`](crate::Message::MAX_BYTES) of the type.
        limit: usize,
    },

    /// The frame ends before its header or body does.
    #[error("{kind} frame is truncated: {len} bytes, at least {needed} needed")]
    Truncated {
        /// Message type (`"frame"` when the type is not known yet, as in
        /// [`peek_header`](crate::peek_header)).
        kind: &'static str,
        /// Length of the frame in bytes.
        len: usize,
        /// Minimum length that could have decoded.
        needed: usize,
    },

    /// The frame does not start with [`MAGIC`](crate::MAGIC): not a comix frame at all.
    #[error("not a comix frame: magic is {got:02x?}, expected {expected:02x?}")]
    BadMagic {
        /// The first two bytes of the frame.
        got: [u8; 2],
        /// [`MAGIC`](crate::MAGIC).
        expected: [u8; 2],
    },

    /// The frame was written by a peer speaking another protocol version.
    #[error("protocol version {got} on the wire, this build speaks {expected}")]
    WrongVersion {
        /// Version in the frame header.
        got: u16,
        /// [`PROTOCOL_VERSION`](crate::PROTOCOL_VERSION).
        expected: u16,
    },

    /// The frame holds another message type than the one asked for.
    #[error("frame holds message kind {got}, expected {expected}")]
    WrongKind {
        /// Kind byte in the frame header.
        got: u8,
        /// Name of the type asked for.
        expected: &'static str,
    },

    /// The body is not a valid bincode encoding of the type.
    #[error("cannot decode {kind} body")]
    Decode {
        /// Message type.
        kind: &'static str,
        /// What bincode (or serde inside it) objected to.
        #[source]
        source: DecodeError,
    },

    /// The body decoded but bytes were left over after it.
    #[error("{kind} frame has {extra} trailing bytes after the message")]
    TrailingBytes {
        /// Message type.
        kind: &'static str,
        /// Number of bytes after the message.
        extra: usize,
    },

    /// bincode refused to encode the message.
    #[error("cannot encode {kind}")]
    Encode {
        /// Message type.
        kind: &'static str,
        /// What bincode objected to.
        #[source]
        source: EncodeError,
    },

    /// The message decoded but breaks its own invariants (lengths that disagree with the declared
    /// shapes, out-of-range values, non-finite floats, a bad checksum).
    #[error("invalid {kind}: {reason}")]
    Invalid {
        /// Message type.
        kind: &'static str,
        /// Which invariant failed, with the numbers involved.
        reason: String,
    },

    /// A run id or key chunk is not usable in a key expression.
    #[error("invalid {what} {value:?}: expected 1 to 64 characters of [A-Za-z0-9_-]")]
    BadKey {
        /// What the value was meant to be (`"run id"`, `"alive id"`).
        what: &'static str,
        /// The offending value.
        value: String,
    },
}
