//! # comix-actor — the actor process
//!
//! Hosts E environment instances and their decentralised CoMix agents on the Zenoh bus
//! (ARCHITECTURE.md). Every step each [`agent::Agent`] publishes its [`proto::Intent`] on
//! `comix/<run>/a2a/<actor>/<agent>`; the [`agent::Inbox`] gathers the peers' intents of that
//! step from the bus under the step deadline (a late or missing one counts as "not listened
//! to"); then the agents coordinate and act, and the actor streams [`proto::TransitionChunk`]s
//! and [`proto::EpisodeStats`] to the learner, hot-swapping newer [`proto::Weights`] between
//! steps. If the learner vanishes the actor waits, rejoins with a new epoch id and the latest
//! weights, and never splices a sequence across the restart.
//!
//! Start reading at [`node::run`] (the process loop), then [`agent`] (the agent's boundary:
//! observation rows in, intent out, peers' intents in, action out) and [`pace`] (how an actor
//! keeps to its share of what the learner consumes). The baselines act through [`ic3net`]
//! and [`atoc`] in the same process loop.

#![warn(missing_docs)]

pub mod agent;
pub mod atoc;
mod error;
pub mod ic3net;
pub mod node;
pub mod pace;

pub use error::Error;

/// The role name this process declares on the bus (`comix/<run>/alive/actor/<id>`).
pub const ROLE: &str = "actor";
