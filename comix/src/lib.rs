//! # comix — the CoMix algorithm, pure
//!
//! Everything that is mathematics or simulation lives here, with no networking, no async, no
//! clocks and no files beyond what a caller hands in:
//!
//! * [`mod@env`] — the multi-agent environments (Switch, Predator-Prey), one trait, a vectorised
//!   wrapper, episode traces;
//! * [`config`] — the typed experiment configuration a `configs/*.toml` file resolves to;
//! * [`model`] — the CoMix agent network (stacked per-agent weights) and the QMIX mixer, with
//!   the acting [`model::Policy`];
//! * [`learn`] — the learner: TD loss, Coordinator loss, optimisers, targets;
//! * [`fast`] — the speed layer: vectorised loops, the fused GRU gates, serial kernels;
//! * [`replay`], [`explore`], [`runner`] — sequence replay, exploration, the acting loop;
//! * [`play`] — whole episodes of one env: greedy evaluation and the uniform-random floor;
//! * [`baseline`] — the thesis's baselines: IC3Net and ATOC, each its network, acting and
//!   training loop.
//!
//! The `actor` and `learner` crates are I/O shells around these functions.
//!
//! Start reading at [`env::MultiAgentEnv`] and [`config::Config`], then [`runner::Runner::step`]
//! (one acting step, phase by phase) and [`learn::Learner::update`] (one training step).

#![warn(missing_docs)]

pub mod baseline;
pub mod config;
pub mod env;
mod error;
pub mod explore;
pub mod fast;
pub mod learn;
pub mod model;
pub mod play;
pub mod replay;
pub mod runner;

pub use error::Error;
