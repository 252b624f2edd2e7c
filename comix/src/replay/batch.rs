//! The replay batch: B chunks of C steps, what [`super::Replay::sample`] produces and
//! `learn::Learner::update` consumes, with its shape checks.

use crate::Error;
use crate::model::NetDims;

/// B chunks of C steps each, all agents, laid out row-major. A chunk never spans two episodes;
/// steps after its episode's end are padding with `valid = 0`.
///
/// Bootstrapping on truncation: the step whose `obs[t+1]` is the final observation of a
/// time-limit end is not `terminated`, so it bootstraps from `obs[t+1]`. If the chunk marks
/// every agent dead after such a step (the env reports everyone done at the horizon), the
/// learner bootstraps with the agents that were alive before it (the horizon ends the episode,
/// it does not kill the agents).
#[derive(Clone, Debug, PartialEq)]
pub struct Batch {
    /// B: chunks in the batch.
    pub b: usize,
    /// C: steps per chunk (shorter chunks are padded, `valid = 0`).
    pub c: usize,
    /// `[B, C+1, n, d]`: index t+1 = the observation after step t (for the episode's last step
    /// the final observation, used only to bootstrap a truncation).
    pub obs: Vec<f32>,
    /// `[B, C, n]` executed actions.
    pub actions: Vec<i64>,
    /// `[B, C, n]` per-agent rewards (summed into the team reward).
    pub rewards: Vec<f32>,
    /// `[B, C+1, n]` 1 = agent alive before step t (index C = after the last step).
    pub alive: Vec<f32>,
    /// `[B, C]` 1 = true terminal at step t (no bootstrap); truncation is not terminal.
    pub terminated: Vec<f32>,
    /// `[B, C]` 1 = time-limit end at step t (bootstraps unless `bootstrap_truncation = false`).
    pub truncated: Vec<f32>,
    /// `[B, C]` 1 = real step, 0 = padding after the episode's end.
    pub valid: Vec<f32>,
    /// `[B, C, n, P]` messages as sent when acting (zeros for absent).
    pub messages: Vec<f32>,
    /// `[B, C, n, n]` the mask c_ij used when acting (0 for peers that did not arrive).
    pub listen: Vec<f32>,
    /// `[B, C, n, n]` 1 where receiver i had sender j's intent in time when acting (both
    /// alive, i ≠ j, and the intent arrived before the step's deadline). The replayed
    /// Coordinator sequence of receiver i at step t holds exactly these peers: an intent lost
    /// on the bus is not replayed as heard.
    pub heard: Vec<f32>,
    /// `[B, n, hidden_len]` recurrent state at each chunk's start (zeros without stored state).
    pub hidden0: Vec<f32>,
}

impl Batch {
    /// Every array's length against `[B, C, …]` and the network sizes; actions in range.
    pub fn check(&self, dims: &NetDims) -> Result<(), Error> {
        let (b, c, n) = (self.b, self.c, dims.n_agents);
        let want = [
            ("obs", self.obs.len(), b * (c + 1) * n * dims.obs_dim),
            ("actions", self.actions.len(), b * c * n),
            ("rewards", self.rewards.len(), b * c * n),
            ("alive", self.alive.len(), b * (c + 1) * n),
            ("terminated", self.terminated.len(), b * c),
            ("truncated", self.truncated.len(), b * c),
            ("valid", self.valid.len(), b * c),
            ("messages", self.messages.len(), b * c * n * dims.msg_dim()),
            ("listen", self.listen.len(), b * c * n * n),
            ("heard", self.heard.len(), b * c * n * n),
            ("hidden0", self.hidden0.len(), b * n * dims.hidden_len()),
        ];
        if b == 0 || c == 0 {
            return Err(Error::Shape {
                what: "batch".into(),
                message: format!("B = {b}, C = {c}: both must be ≥ 1"),
            });
        }
        for (what, got, expected) in want {
            if got != expected {
                return Err(Error::Shape {
                    what: format!("batch.{what}"),
                    message: format!(
                        "{got} values, expected {expected} (B = {b}, C = {c}, n = {n})"
                    ),
                });
            }
        }
        if let Some(a) = self
            .actions
            .iter()
            .find(|&&a| a < 0 || a >= dims.n_actions as i64)
        {
            return Err(Error::Shape {
                what: "batch.actions".into(),
                message: format!("action {a} outside 0..{}", dims.n_actions),
            });
        }
        Ok(())
    }
}
