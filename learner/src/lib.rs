//! # comix-learner — training: the single-process trainer now, the learner process next
//!
//! The I/O shell around `comix`'s pure learning code: it moves data between the acting
//! [`comix::runner::Runner`], the [`comix::replay::Replay`] and [`comix::learn::Learner`], holds
//! the replay ratio, and writes what a run leaves behind under `runs/<name>/` — the resolved
//! `config.toml`, `metrics.jsonl`, atomic checkpoints — plus greedy evaluation.
//!
//! Start reading at [`local::train`] (the whole training loop top to bottom) and
//! [`node::run`] (the same over the bus); [`core::Core`] is what they share (it trains; [`record::Recorder`] records), [`checkpoint`]
//! what resume restores, [`eval::evaluate`] the greedy evaluation. The baselines train in
//! [`ic3net_local`] and [`atoc_local`], each writing the same files as a CoMix run, and
//! through the learner process too ([`ic3net_node`], [`atoc_core`]).

#![warn(missing_docs)]

pub mod atoc_core;
pub mod atoc_local;
pub mod checkpoint;
pub mod core;
mod error;
pub mod eval;
pub mod ic3net_local;
pub mod ic3net_node;
pub mod local;
pub mod metrics;
pub mod node;
pub mod progress;
pub mod record;
pub mod summarize;
pub mod tfevents;

pub use error::Error;

/// The role name this process declares on the bus (`comix/<run>/alive/learner/<id>`).
pub const ROLE: &str = "learner";
