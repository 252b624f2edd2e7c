//! The wire contract of comix: what travels on the Zenoh bus between actors, the learner and the
//! launcher, how it is framed, and under which keys.
//!
//! Nothing here does I/O: the crate has no tokio, zenoh or burn ([`bus`] describes the Zenoh
//! session settings as plain data). The processes build keys with
//! [`keys`], turn messages into bytes with [`encode`] and back with [`decode`], and put the bytes
//! on the bus themselves.
//!
//! # Topics
//!
//! One message type per topic, one builder in [`keys`] per key expression:
//!
//! | key (builder) | publisher → subscriber | message |
//! |---|---|---|
//! | `comix/<run>/a2a/<actor>/<agent>` ([`keys::a2a`]; [`keys::a2a_actor`] subscribes) | agent → peer agents of its actor, every step | [`Intent`] |
//! | `comix/<run>/transitions/<actor>` ([`keys::transitions`]; [`keys::transitions_all`]) | actor → learner | [`TransitionChunk`] |
//! | `comix/<run>/weights` ([`keys::weights`]) | learner → actors, every K updates | [`Weights`] |
//! | `comix/<run>/weights/latest` ([`keys::weights_latest`], queryable) | learner answers a joining actor | [`Weights`] |
//! | `comix/<run>/episodes/<actor>` ([`keys::episodes`]; [`keys::episodes_all`]) | actor → learner | [`EpisodeStats`] |
//! | `comix/<run>/alive/<role>/<id>` ([`keys::alive`]; [`keys::alive_all`]), liveliness | every process | — (presence) |
//! | `comix/<run>/status` ([`keys::status`]) | learner → launcher | [`Status`] |
//! | `comix/<run>/control` ([`keys::control`]) | learner → every process (the only one the ACL lets publish it) | [`Control`] |
//!
//! # Frames
//!
//! Every frame starts with [`MAGIC`], [`PROTOCOL_VERSION`] and the message's [`Message::KIND`],
//! then the bincode-2 body (layout in [`codec`]). [`decode`] enforces [`Message::MAX_BYTES`]
//! before reading anything, checks the header, rejects trailing bytes and runs
//! [`Message::validate`], returning a [`ProtoError`] rather than panicking, so a receiver can
//! count a bad frame and drop it.
//!
//! # Where to start
//!
//! [`Message`] and the message types in [`messages`] (shapes are documented on every field),
//! then [`encode`] / [`decode`], then [`keys`]; who may send what on a protected bus:
//! [`security`].
//!
//! ```
//! use proto::{Control, RunId, decode, encode, keys};
//!
//! let run = RunId::new("demo")?;
//! assert_eq!(keys::control(&run), "comix/demo/control");
//! let frame = encode(&Control::Pause { learner: 7 })?;
//! assert_eq!(decode::<Control>(&frame)?, Control::Pause { learner: 7 });
//! # Ok::<(), proto::ProtoError>(())
//! ```

#![warn(missing_docs)]

pub mod bus;
pub mod codec;
mod error;
pub mod keys;
pub mod messages;
pub mod security;
mod wire;

pub use codec::{HEADER_LEN, MAGIC, decode, encode, peek_header};
pub use error::ProtoError;
pub use keys::{Role, RunId};
pub use messages::{
    Control, EpisodeBatch, EpisodeStats, GroupedChunk, Intent, MAX_ACTIONS, Message, Status,
    TransitionChunk, Weights, checksum64,
};

/// Version of the wire format, in every frame header; [`decode`] rejects any other.
pub const PROTOCOL_VERSION: u16 = 3;
