//! # Multi-agent grid environments
//!
//! The two benchmark tasks of the thesis, implemented exactly as docs/design.md
//! ("Environments", "Switch", "Predator-Prey") describes them, behind one trait:
//!
//! * [`MultiAgentEnv`] — the one environment interface: `reset(seed)`, `step(&actions)` returning
//!   per-agent rewards and done flags with **`terminated` and `truncated` kept apart**, per-agent
//!   observations, the mixer's global state (the concatenation of all observations), JSON-line
//!   traces and text frames.
//! * [`Switch`] — four agents swap rooms through a one-cell corridor (7×3 grid).
//! * [`PredatorPrey`] — predators surround randomly moving prey on a square grid.
//! * [`AnyEnv`] / [`make_env`] — static dispatch over both, built from an [`EnvConfig`].
//! * [`VecEnv`] — E auto-resetting instances with contiguous `[E, n, obs_dim]` buffers for
//!   batched inference.
//!
//! Rules common to every environment: actions are `0 = x+1, 1 = y−1, 2 = x−1, 3 = y+1,
//! 4 = stay` ([`ACTION_DELTAS`]); agents move one after another in index order, each seeing the
//! positions lower-index agents already took in this step; done agents' actions are ignored (as
//! if they stayed). Every env owns a [`rand_xoshiro::Xoshiro256PlusPlus`] seeded with
//! `seed_from_u64`, so one seed gives one episode, bit for bit. `step` allocates nothing.
//!
//! Start reading at [`MultiAgentEnv`], then `switch.rs` (short) and `predator_prey.rs`.

mod common;
mod config;
mod predator_prey;
mod scene;
mod switch;
mod vec;

use serde::{Deserialize, Serialize};

pub use common::round2;
pub use config::{
    EnvConfig, PredatorPreyConfig, PredatorStart, PreyStart, SwitchConfig, SwitchStarts,
};
pub use predator_prey::PredatorPrey;
pub use scene::Scene;
pub use switch::Switch;
pub use vec::{VecEnv, slot_seed};

/// Number of discrete actions in every environment.
pub const N_ACTIONS: usize = 5;

/// The "stay" action (also what a done agent is treated as doing).
pub const STAY: usize = 4;

/// Displacement `(dx, dy)` of each action: 0 = x+1, 1 = y−1, 2 = x−1, 3 = y+1, 4 = stay.
pub const ACTION_DELTAS: [(i32, i32); N_ACTIONS] = [(1, 0), (0, -1), (-1, 0), (0, 1), (0, 0)];

/// Sizes of an environment, as the networks and the replay need them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EnvInfo {
    /// Agents n.
    pub n_agents: usize,
    /// Discrete actions per agent (5).
    pub n_actions: usize,
    /// Length d of one agent's observation.
    pub obs_dim: usize,
    /// Length of the mixer's global state: n · d (all observations concatenated).
    pub state_dim: usize,
    /// Horizon T: the most steps an episode can take.
    pub episode_limit: usize,
}

/// What one `step` produced; the slices borrow the environment's own buffers.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepOutcome<'a> {
    /// Reward of each agent for this step `[n]`.
    pub rewards: &'a [f32],
    /// Done flag of each agent after this step `[n]`.
    pub done: &'a [bool],
    /// The episode ended naturally (Switch: every agent home; Predator-Prey: every prey
    /// captured): a true terminal, no bootstrap.
    pub terminated: bool,
    /// The horizon was reached without a natural end: bootstrap from the final observation.
    pub truncated: bool,
}

impl StepOutcome<'_> {
    /// `terminated || truncated`: the episode is over and the env must be reset.
    pub fn episode_over(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// Running totals of an episode (final once the episode is over).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeSummary {
    /// Steps taken.
    pub length: usize,
    /// Sum of each agent's rewards `[n]`.
    pub agent_returns: Vec<f32>,
    /// Sum over agents of their returns (thesis Fig. 4.3a).
    pub team_return: f32,
    /// Switch: every agent reached its goal. `None` for Predator-Prey.
    pub success: Option<bool>,
    /// Predator-Prey: prey captured so far (Fig. 4.3b). `None` for Switch.
    pub captures: Option<u32>,
}

impl EpisodeSummary {
    /// Builds a summary from f64 running returns (accumulated in f64 like the release's doubles).
    fn from_returns(
        length: usize,
        returns: &[f64],
        success: Option<bool>,
        captures: Option<u32>,
    ) -> Self {
        Self {
            length,
            agent_returns: returns.iter().map(|&r| r as f32).collect(),
            team_return: returns.iter().sum::<f64>() as f32,
            success,
            captures,
        }
    }
}

/// The one environment interface (docs/design.md "Environments").
///
/// Lifecycle: a freshly built env is already reset (in the state `reset(Some(seed))` with its
/// construction seed leaves); call `step` until [`StepOutcome::episode_over`], then `reset(None)`
/// for the next episode. Stepping an ended episode changes nothing and returns zero rewards.
pub trait MultiAgentEnv: Send {
    /// `"switch"` or `"predator_prey"`, as in the trace schema.
    fn name(&self) -> &'static str;
    /// Sizes of this environment.
    fn info(&self) -> EnvInfo;
    /// Start a new episode. `Some(seed)`: reseed the env's own RNG first (same seed ⇒ identical
    /// episode bit for bit, whatever happened before; per-run Switch starts are redrawn from that
    /// seed too). `None`: continue the RNG stream (the next episode).
    fn reset(&mut self, seed: Option<u64>);
    /// Apply one joint action `[n]` (values in `0..5`; done agents' entries are ignored).
    /// Allocates nothing.
    ///
    /// # Panics
    /// If `actions.len() != n_agents` or an action of a not-done agent is ≥ 5.
    fn step(&mut self, actions: &[usize]) -> StepOutcome<'_>;
    /// Current observations `[n_agents · obs_dim]`, agent-major.
    fn obs(&self) -> &[f32];
    /// The mixer's global state `[state_dim = n · obs_dim]`: the concatenation of all agents'
    /// observations, i.e. the same slice as [`obs`](Self::obs).
    fn state(&self) -> &[f32] {
        self.obs()
    }
    /// Current per-agent done flags `[n]`.
    fn done(&self) -> &[bool];
    /// Steps taken in the current episode (0 after reset).
    fn t(&self) -> usize;
    /// Running totals of the current episode.
    fn episode_summary(&self) -> EpisodeSummary;
    /// The trace line of the state after a reset (`"kind": "reset"`).
    fn trace_reset(&self, episode: u64) -> serde_json::Value;
    /// The trace line of the last step (`"kind": "step"`); call right after `step(actions)` with
    /// the same actions.
    fn trace_step(&self, episode: u64, actions: &[usize]) -> serde_json::Value;
    /// A text frame of the current grid, ending with a newline.
    fn render(&self) -> String;
    /// The current state in grid cells, for pictures (`comix eval --gif`).
    fn scene(&self) -> Scene;
}

/// Either environment, dispatched statically (no boxing, no vtable in the hot loop).
// One value per env slot; the size difference between the variants does not matter.
#[allow(clippy::large_enum_variant)]
pub enum AnyEnv {
    /// A Switch instance.
    Switch(Switch),
    /// A Predator-Prey instance.
    PredatorPrey(PredatorPrey),
}

/// Builds the environment `cfg` describes, seeded with `seed` and already reset.
///
/// # Panics
/// If `cfg.validate()` reports a problem (validate configs once, at load).
pub fn make_env(cfg: &EnvConfig, seed: u64) -> AnyEnv {
    match cfg {
        EnvConfig::Switch(c) => AnyEnv::Switch(Switch::new(c, seed)),
        EnvConfig::PredatorPrey(c) => AnyEnv::PredatorPrey(PredatorPrey::new(c, seed)),
    }
}

macro_rules! dispatch {
    ($self:ident, $env:ident => $body:expr) => {
        match $self {
            AnyEnv::Switch($env) => $body,
            AnyEnv::PredatorPrey($env) => $body,
        }
    };
}

impl MultiAgentEnv for AnyEnv {
    fn name(&self) -> &'static str {
        dispatch!(self, e => e.name())
    }
    fn info(&self) -> EnvInfo {
        dispatch!(self, e => e.info())
    }
    fn reset(&mut self, seed: Option<u64>) {
        dispatch!(self, e => e.reset(seed))
    }
    #[inline]
    fn step(&mut self, actions: &[usize]) -> StepOutcome<'_> {
        dispatch!(self, e => e.step(actions))
    }
    fn obs(&self) -> &[f32] {
        dispatch!(self, e => e.obs())
    }
    fn state(&self) -> &[f32] {
        dispatch!(self, e => e.state())
    }
    fn done(&self) -> &[bool] {
        dispatch!(self, e => e.done())
    }
    fn t(&self) -> usize {
        dispatch!(self, e => e.t())
    }
    fn episode_summary(&self) -> EpisodeSummary {
        dispatch!(self, e => e.episode_summary())
    }
    fn trace_reset(&self, episode: u64) -> serde_json::Value {
        dispatch!(self, e => e.trace_reset(episode))
    }
    fn trace_step(&self, episode: u64, actions: &[usize]) -> serde_json::Value {
        dispatch!(self, e => e.trace_step(episode, actions))
    }
    fn render(&self) -> String {
        dispatch!(self, e => e.render())
    }
    fn scene(&self) -> Scene {
        dispatch!(self, e => e.scene())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn make_env_builds_the_configured_kind() {
        let sw = make_env(&EnvConfig::default(), 1);
        assert_eq!(sw.name(), "switch");
        assert_eq!(sw.info(), EnvConfig::default().info());
        let cfg = EnvConfig::PredatorPrey(PredatorPreyConfig::thesis(16));
        let pp = make_env(&cfg, 1);
        assert_eq!(pp.name(), "predator_prey");
        assert_eq!(pp.info(), cfg.info());
        assert_eq!(pp.obs().len(), 16 * 149);
        assert_eq!(pp.state(), pp.obs());
        assert_eq!(pp.t(), 0);
        assert!(pp.done().iter().all(|&d| !d));
    }

    #[test]
    fn episode_over_is_either_flag() {
        let o = StepOutcome {
            rewards: &[],
            done: &[],
            terminated: false,
            truncated: false,
        };
        assert!(!o.episode_over());
        assert!(
            StepOutcome {
                truncated: true,
                ..o
            }
            .episode_over()
        );
        assert!(
            StepOutcome {
                terminated: true,
                ..o
            }
            .episode_over()
        );
    }
}
