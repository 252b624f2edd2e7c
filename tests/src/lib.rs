//! Cross-process and end-to-end tests of comix, plus the test-only tools they share.
//!
//! The main tool is [`trace_check`]: an independent re-implementation of the Switch and
//! Predator-Prey rules (docs/design.md "Environments", "Switch", "Predator-Prey") that replays a JSON-lines
//! episode trace written by `comix::env` and reports the first line where the env disagrees with
//! the rules. Start with [`trace_check::check_trace`] and [`trace_check::Expect`]; the
//! integration test `tests/traces.rs` feeds it traces of random rollouts of every preset.
//! [`cluster::Harness`] runs real learner and actor processes on loopback for
//! `tests/cluster.rs`.

#![warn(missing_docs)]

pub mod cluster;
pub mod trace_check;
