//! # comix-bus — the one crate that speaks Zenoh
//!
//! Every comix process joins the bus through this crate (ARCHITECTURE.md, "Processes and
//! topics"): it opens a [`Session`] from [`proto::bus::SessionSettings`], declares typed
//! [`Sender`]s and [`Receiver`]s for the topics of [`proto::keys`], watches [`Presence`]
//! (liveliness tokens), serves and fetches the latest weights ([`LatestServer`],
//! [`Session::fetch_latest`]), and converts between the replay's [`comix::replay::Chunk`] and
//! the wire's [`proto::TransitionChunk`] ([`wire`]).
//!
//! Bad input is handled here once: a [`Receiver`] decodes every frame with [`proto::decode`]
//! (size limit, header, validation), and a frame that fails is counted on the receiver, logged
//! with its key and skipped, so a process never stops on what a peer sent.
//!
//! Who may join is decided here too: a [`Secrets`] directory gives each process its
//! [`proto::security::Security`] (mutual TLS, a user and password, the router's access-control
//! list), which the session settings carry into Zenoh.
//!
//! Start reading at [`Session`], then [`Receiver`] and [`Sender`] ([`topic`]), then [`wire`].

#![warn(missing_docs)]

mod error;
pub mod presence;
pub mod secrets;
pub mod session;
pub mod topic;
pub mod wire;

pub use error::BusError;
pub use presence::{Presence, PresenceEvent, Token};
pub use secrets::Secrets;
pub use session::{LatestServer, Session};
pub use topic::{Encoded, Frame, Qos, Queue, Receiver, Sender};
