//! Message types, one per topic, and the [`Message`] trait that ties each to its frame header.
//!
//! Shapes are written `[a, b]` in row-major order. `E` is the number of env rows of an actor,
//! `n` the number of agents, `T` the number of steps in a chunk.

use std::fmt;

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

use crate::ProtoError;

const KIB: usize = 1024;
const MIB: usize = 1024 * KIB;

/// Largest action count any environment may have: actions travel as `u8` and every action index
/// is checked against it.
pub const MAX_ACTIONS: u16 = 32;

mod sealed {
    pub trait Sealed {}
}

/// A type that travels on one comix topic.
///
/// Sealed: the wire contract lives in this crate only, so that kinds cannot collide and no
/// internal struct ends up on the bus.
pub trait Message: Serialize + DeserializeOwned + sealed::Sealed {
    /// Kind byte in the frame header; unique per type.
    const KIND: u8;
    /// Type name used in errors and metrics.
    const NAME: &'static str;
    /// Largest frame (header included) that [`encode`](crate::encode) writes and
    /// [`decode`](crate::decode) reads.
    const MAX_BYTES: usize;

    /// Checks the invariants serde cannot express (lengths agree with the declared shapes, values
    /// in range, floats finite). [`decode`](crate::decode) calls it last, so a decoded message is
    /// always valid; [`encode`](crate::encode) does not, so a sender's bug shows at the receiver
    /// as [`ProtoError::Invalid`].
    fn validate(&self) -> Result<(), ProtoError> {
        Ok(())
    }
}

/// Agent-to-agent intention messages m_i = ⟨s_i, â_i⟩ of one agent for one step, for all env rows
/// of its actor.
///
/// Topic: [`keys::a2a`](crate::keys::a2a), agent → the peer agents of the same actor.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Intent {
    /// Actor process hosting the agent.
    pub actor: u32,
    /// Agent index i within the team, `0..n`.
    pub agent: u16,
    /// Epoch of the actor process (drawn at each start), so intents from before a restart are
    /// not taken for current ones.
    pub epoch: u64,
    /// Step counter of the actor's vectorised envs; a peer uses an intent only at this step.
    pub step: u64,
    /// Weights version the message vectors were computed with.
    pub policy_version: u64,
    /// Number of env rows `E` (≥ 1).
    pub n_envs: u16,
    /// Length of one message vector m_i (≥ 1).
    pub msg_dim: u16,
    /// `[E]`: `false` where the agent is done in that env row and sends nothing there (its rows
    /// and action there carry no meaning).
    pub present: Vec<bool>,
    /// `[E, msg_dim]`: message vectors m_i, one per env row; finite.
    pub rows: Vec<f32>,
    /// `[E]`: greedy selfish actions â_i, each `< MAX_ACTIONS`.
    pub greedy_actions: Vec<u8>,
}

impl Intent {
    /// Message vector of env row `env`, `[msg_dim]`; `None` past the last row.
    pub fn row(&self, env: usize) -> Option<&[f32]> {
        let dim = usize::from(self.msg_dim);
        let start = env.checked_mul(dim)?;
        self.rows.get(start..start.checked_add(dim)?)
    }
}

impl sealed::Sealed for Intent {}
impl Message for Intent {
    const KIND: u8 = 1;
    const NAME: &'static str = "Intent";
    const MAX_BYTES: usize = 4 * MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.at_least("n_envs", self.n_envs.into(), 1)?;
        c.at_least("msg_dim", self.msg_dim.into(), 1)?;
        let e = usize::from(self.n_envs);
        c.len("present", self.present.len(), &[e], "[n_envs]")?;
        c.len(
            "rows",
            self.rows.len(),
            &[e, self.msg_dim.into()],
            "[n_envs, msg_dim]",
        )?;
        c.len(
            "greedy_actions",
            self.greedy_actions.len(),
            &[e],
            "[n_envs]",
        )?;
        c.finite("rows", &self.rows)?;
        c.below("greedy_actions", &self.greedy_actions, MAX_ACTIONS)
    }
}

/// `T` consecutive steps of one env slot of an actor, for all `n` agents, with what the learner
/// needs to replay them as a sequence.
///
/// The global state is the concatenation of the agents' observations, so it is not sent.
///
/// Topic: [`keys::transitions`](crate::keys::transitions), actor → learner.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct TransitionChunk {
    /// Actor process that produced the chunk.
    pub actor: u32,
    /// Epoch of the actor process; the learner never splices sequences across epochs.
    pub epoch: u64,
    /// Chunk counter of this actor and epoch, for gap and duplicate detection.
    pub seq: u64,
    /// Weights version the actions were chosen with (the learner measures lag with it).
    pub policy_version: u64,
    /// Env row of the actor the steps come from.
    pub env_slot: u32,
    /// Episode counter of that env slot.
    pub episode: u64,
    /// Step of the episode at which the chunk starts.
    pub t0: u32,
    /// Number of agents `n` (≥ 1).
    pub n_agents: u16,
    /// Observation length per agent.
    pub obs_dim: u16,
    /// Number of actions, `1..=MAX_ACTIONS`.
    pub n_actions: u16,
    /// Number of steps `T` (≥ 1).
    pub len: u16,
    /// Floats per agent of the stored recurrent state.
    pub hidden_len: u32,
    /// Length `P` of one intent message.
    pub msg_dim: u16,
    /// `[T + 1, n, obs_dim]`: observations; row `T` is the observation after the last step.
    pub obs: Vec<f32>,
    /// `[T, n]`: actions taken, each `< n_actions`.
    #[serde(with = "crate::wire::bytes")]
    pub actions: Vec<u8>,
    /// `[T, n]`: rewards.
    pub rewards: Vec<f32>,
    /// `[T + 1, n]`: 1 where the agent was alive before the step, else 0 (row `T`: after the
    /// last step).
    #[serde(with = "crate::wire::bytes")]
    pub alive: Vec<u8>,
    /// `[T, n, msg_dim]`: the intent messages the agents sent at each step (zeros where an
    /// agent sent nothing).
    pub messages: Vec<f32>,
    /// `[T, n, n]`: coordinator mask c_ij used when acting (agent i listened to j), 0/1.
    #[serde(with = "crate::wire::bytes")]
    pub listen: Vec<u8>,
    /// `[T, n, n]`: 1 where j's intent for that step reached i in time, else 0.
    #[serde(with = "crate::wire::bytes")]
    pub heard: Vec<u8>,
    /// `[T]`: 1 where the episode ended at the step by reaching a terminal state, else 0.
    #[serde(with = "crate::wire::bytes")]
    pub terminated: Vec<u8>,
    /// `[T]`: 1 where the episode was cut at the step (time limit), else 0.
    #[serde(with = "crate::wire::bytes")]
    pub truncated: Vec<u8>,
    /// `[n, hidden_len]`: recurrent state of each agent at the start of the chunk.
    pub hidden: Vec<f32>,
}

impl sealed::Sealed for TransitionChunk {}
impl Message for TransitionChunk {
    const KIND: u8 = 2;
    const NAME: &'static str = "TransitionChunk";
    const MAX_BYTES: usize = 16 * MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.at_least("len", self.len.into(), 1)?;
        c.at_least("n_agents", self.n_agents.into(), 1)?;
        c.at_least("n_actions", self.n_actions.into(), 1)?;
        if self.n_actions > MAX_ACTIONS {
            return Err(c.invalid(format!(
                "n_actions is {}, over MAX_ACTIONS = {MAX_ACTIONS}",
                self.n_actions
            )));
        }
        let t = usize::from(self.len);
        let n = usize::from(self.n_agents);
        let obs_dim = usize::from(self.obs_dim);
        let hidden_len = usize::try_from(self.hidden_len)
            .map_err(|_| c.invalid(format!("hidden_len {} overflows usize", self.hidden_len)))?;

        c.len(
            "obs",
            self.obs.len(),
            &[t + 1, n, obs_dim],
            "[len + 1, n_agents, obs_dim]",
        )?;
        c.len("actions", self.actions.len(), &[t, n], "[len, n_agents]")?;
        c.len("rewards", self.rewards.len(), &[t, n], "[len, n_agents]")?;
        c.len(
            "alive",
            self.alive.len(),
            &[t + 1, n],
            "[len + 1, n_agents]",
        )?;
        c.len(
            "messages",
            self.messages.len(),
            &[t, n, usize::from(self.msg_dim)],
            "[len, n_agents, msg_dim]",
        )?;
        c.len(
            "listen",
            self.listen.len(),
            &[t, n, n],
            "[len, n_agents, n_agents]",
        )?;
        c.len(
            "heard",
            self.heard.len(),
            &[t, n, n],
            "[len, n_agents, n_agents]",
        )?;
        c.len("terminated", self.terminated.len(), &[t], "[len]")?;
        c.len("truncated", self.truncated.len(), &[t], "[len]")?;
        c.len(
            "hidden",
            self.hidden.len(),
            &[n, hidden_len],
            "[n_agents, hidden_len]",
        )?;

        c.below("actions", &self.actions, self.n_actions)?;
        c.flags("alive", &self.alive)?;
        c.flags("listen", &self.listen)?;
        c.flags("heard", &self.heard)?;
        c.flags("terminated", &self.terminated)?;
        c.flags("truncated", &self.truncated)?;
        c.finite("obs", &self.obs)?;
        c.finite("rewards", &self.rewards)?;
        c.finite("messages", &self.messages)?;
        c.finite("hidden", &self.hidden)
    }
}

/// One actor's batch of whole episodes for an on-policy update (the IC3Net baseline,
/// docs/design.md "Baselines"): every env row of the actor played one episode with weights
/// `policy_version`, time-major `[T, E, n, …]`, T the longest episode, zeros (and `alive` 0)
/// after an episode's end. The per-episode figures travel as [`EpisodeStats`].
///
/// Topic: [`keys::transitions`](crate::keys::transitions) (an actor's training data), actor →
/// learner; a learner of the baseline takes this kind there instead of [`TransitionChunk`].
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct EpisodeBatch {
    /// Actor process that played it.
    pub actor: u32,
    /// Epoch of the actor process.
    pub epoch: u64,
    /// Batch counter of this actor and epoch.
    pub seq: u64,
    /// Weights version every step was acted with.
    pub policy_version: u64,
    /// Env rows `E` (≥ 1).
    pub n_envs: u16,
    /// Agents `n` (≥ 1).
    pub n_agents: u16,
    /// Observation length per agent.
    pub obs_dim: u16,
    /// Moves, `1..=MAX_ACTIONS`.
    pub n_actions: u16,
    /// Length H of the recurrent state and message.
    pub hidden: u32,
    /// Steps `T` (≥ 1).
    pub steps: u32,
    /// Steps per BPTT window; a window starts at every multiple (≥ 1).
    pub window: u32,
    /// Env steps played (Σ of the episodes' lengths).
    pub env_steps: u64,
    /// Share of alive agent-steps with the gate on, in [0, 1].
    pub talk_rate: f32,
    /// `[T, E, n, obs_dim]`.
    pub obs: Vec<f32>,
    /// `[T, E, n]` 0/1.
    #[serde(with = "crate::wire::bytes")]
    pub alive: Vec<u8>,
    /// `[T, E, n]` moves sampled, each `< n_actions`.
    #[serde(with = "crate::wire::bytes")]
    pub moves: Vec<u8>,
    /// `[T, E, n]` gates sampled, 0/1.
    #[serde(with = "crate::wire::bytes")]
    pub gates: Vec<u8>,
    /// `[T, E, n]` per-agent returns.
    pub returns: Vec<f32>,
    /// `[T, E, n, n]` 1 where receiver i got sender j's message at the step.
    #[serde(with = "crate::wire::bytes")]
    pub heard: Vec<u8>,
    /// `[W, E, n, hidden]` the LSTM's h at each window's first step, W = ⌈T / window⌉.
    pub window_h: Vec<f32>,
    /// `[W, E, n, hidden]` the LSTM's cell there.
    pub window_c: Vec<f32>,
    /// `[W, E, n]` the gates in force there, 0/1.
    #[serde(with = "crate::wire::bytes")]
    pub window_gates: Vec<u8>,
}

impl sealed::Sealed for EpisodeBatch {}
impl Message for EpisodeBatch {
    const KIND: u8 = 7;
    const NAME: &'static str = "EpisodeBatch";
    const MAX_BYTES: usize = 64 * MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.at_least("n_envs", self.n_envs.into(), 1)?;
        c.at_least("n_agents", self.n_agents.into(), 1)?;
        c.at_least("n_actions", self.n_actions.into(), 1)?;
        c.at_least("steps", self.steps as usize, 1)?;
        c.at_least("window", self.window as usize, 1)?;
        if self.n_actions > MAX_ACTIONS {
            return Err(c.invalid(format!(
                "n_actions is {}, over MAX_ACTIONS = {MAX_ACTIONS}",
                self.n_actions
            )));
        }
        if !(0.0..=1.0).contains(&self.talk_rate) {
            return Err(c.invalid(format!("talk_rate is {}, not in [0, 1]", self.talk_rate)));
        }
        let (t, e, n) = (
            self.steps as usize,
            usize::from(self.n_envs),
            usize::from(self.n_agents),
        );
        let (d, h) = (usize::from(self.obs_dim), self.hidden as usize);
        let w = t.div_ceil(self.window as usize);
        c.len("obs", self.obs.len(), &[t, e, n, d], "[T, E, n, obs_dim]")?;
        for (field, got) in [
            ("alive", self.alive.len()),
            ("moves", self.moves.len()),
            ("gates", self.gates.len()),
            ("returns", self.returns.len()),
        ] {
            c.len(field, got, &[t, e, n], "[T, E, n]")?;
        }
        c.len("heard", self.heard.len(), &[t, e, n, n], "[T, E, n, n]")?;
        c.len(
            "window_h",
            self.window_h.len(),
            &[w, e, n, h],
            "[W, E, n, hidden]",
        )?;
        c.len(
            "window_c",
            self.window_c.len(),
            &[w, e, n, h],
            "[W, E, n, hidden]",
        )?;
        c.len(
            "window_gates",
            self.window_gates.len(),
            &[w, e, n],
            "[W, E, n]",
        )?;
        c.below("moves", &self.moves, self.n_actions)?;
        c.flags("alive", &self.alive)?;
        c.flags("gates", &self.gates)?;
        c.flags("heard", &self.heard)?;
        c.flags("window_gates", &self.window_gates)?;
        c.finite("obs", &self.obs)?;
        c.finite("returns", &self.returns)?;
        c.finite("window_h", &self.window_h)?;
        c.finite("window_c", &self.window_c)
    }
}

/// One chunk of the ATOC baseline's transitions (docs/design.md "ATOC through the cluster"):
/// at most C consecutive steps of one env row, all agents, with the groups in force at every
/// state, and — on the chunk that ends an episode — the episode's labelled thoughts for the
/// attention unit. The per-episode figures travel as [`EpisodeStats`].
///
/// Topic: [`keys::transitions`](crate::keys::transitions) (an actor's training data), actor →
/// learner; a learner of the baseline takes this kind there instead of [`TransitionChunk`].
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct GroupedChunk {
    /// Actor process that played it.
    pub actor: u32,
    /// Epoch of the actor process.
    pub epoch: u64,
    /// Chunk counter of this actor and epoch.
    pub seq: u64,
    /// Weights version the chunk's first step was acted with.
    pub policy_version: u64,
    /// Env row of the actor.
    pub env_slot: u32,
    /// Agents `n` (≥ 1, ≤ 255: groups are stored as bytes).
    pub n_agents: u16,
    /// Observation length per agent.
    pub obs_dim: u16,
    /// Moves, `1..=MAX_ACTIONS`.
    pub n_actions: u16,
    /// Length H of a thought.
    pub thought: u32,
    /// Steps (≥ 1).
    pub len: u32,
    /// `[len+1, n, obs_dim]`: the observation before each step, then the one after the last.
    pub obs: Vec<f32>,
    /// `[len+1, n]` 0/1: alive there.
    #[serde(with = "crate::wire::bytes")]
    pub alive: Vec<u8>,
    /// `[len+1, n·n]`: the groups in force there, as ranks (`comix::baseline::atoc_groups`).
    #[serde(with = "crate::wire::bytes")]
    pub ranks: Vec<u8>,
    /// `[len+1, n]`: the initiators' order there.
    #[serde(with = "crate::wire::bytes")]
    pub order: Vec<u8>,
    /// `[len, n]` moves taken, each `< n_actions`.
    #[serde(with = "crate::wire::bytes")]
    pub actions: Vec<u8>,
    /// `[len, n]` each agent's reward.
    pub rewards: Vec<f32>,
    /// `[len]` 0/1: a true terminal at the step.
    #[serde(with = "crate::wire::bytes")]
    pub terminated: Vec<u8>,
    /// `[len]` 0/1: the time limit at the step.
    #[serde(with = "crate::wire::bytes")]
    pub truncated: Vec<u8>,
    /// `[n, thought]`: the thought state before the first step.
    pub start: Vec<f32>,
    /// `[k, thought]`: labelled thoughts of the episode this chunk ends (k ≥ 0).
    pub label_thoughts: Vec<f32>,
    /// `[k]`: their labels, in [0, 1].
    pub labels: Vec<f32>,
}

impl sealed::Sealed for GroupedChunk {}
impl Message for GroupedChunk {
    const KIND: u8 = 8;
    const NAME: &'static str = "GroupedChunk";
    const MAX_BYTES: usize = 16 * MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.at_least("n_agents", self.n_agents.into(), 1)?;
        c.at_least("n_actions", self.n_actions.into(), 1)?;
        c.at_least("len", self.len as usize, 1)?;
        if self.n_agents > 255 {
            return Err(c.invalid(format!("n_agents is {}, over 255", self.n_agents)));
        }
        if self.n_actions > MAX_ACTIONS {
            return Err(c.invalid(format!(
                "n_actions is {}, over MAX_ACTIONS = {MAX_ACTIONS}",
                self.n_actions
            )));
        }
        let (t, n) = (self.len as usize, usize::from(self.n_agents));
        let (d, h) = (usize::from(self.obs_dim), self.thought as usize);
        c.len("obs", self.obs.len(), &[t + 1, n, d], "[len+1, n, obs_dim]")?;
        c.len("alive", self.alive.len(), &[t + 1, n], "[len+1, n]")?;
        c.len("ranks", self.ranks.len(), &[t + 1, n, n], "[len+1, n·n]")?;
        c.len("order", self.order.len(), &[t + 1, n], "[len+1, n]")?;
        c.len("actions", self.actions.len(), &[t, n], "[len, n]")?;
        c.len("rewards", self.rewards.len(), &[t, n], "[len, n]")?;
        c.len("terminated", self.terminated.len(), &[t], "[len]")?;
        c.len("truncated", self.truncated.len(), &[t], "[len]")?;
        c.len("start", self.start.len(), &[n, h], "[n, thought]")?;
        let k = self.labels.len();
        c.len(
            "label_thoughts",
            self.label_thoughts.len(),
            &[k, h],
            "[k, thought]",
        )?;
        c.below("actions", &self.actions, self.n_actions)?;
        c.flags("alive", &self.alive)?;
        c.flags("terminated", &self.terminated)?;
        c.flags("truncated", &self.truncated)?;
        c.finite("obs", &self.obs)?;
        c.finite("rewards", &self.rewards)?;
        c.finite("start", &self.start)?;
        c.finite("label_thoughts", &self.label_thoughts)?;
        if let Some((i, y)) = self
            .labels
            .iter()
            .enumerate()
            .find(|(_, y)| !(0.0..=1.0).contains(*y))
        {
            return Err(c.invalid(format!("labels[{i}] is {y}, not in [0, 1]")));
        }
        Ok(())
    }
}

/// One version of the policy weights, as opaque record bytes.
///
/// Topics: [`keys::weights`](crate::keys::weights) (learner → actors, every K updates) and the
/// queryable [`keys::weights_latest`](crate::keys::weights_latest) (a joining actor asks).
#[derive(Serialize, Deserialize, Clone, PartialEq)]
pub struct Weights {
    /// Weights version; increases with every publication of a run.
    pub version: u64,
    /// The publishing learner's epoch ([`keys::fresh_epoch`](crate::keys::fresh_epoch)): an
    /// actor applies broadcasts only from the learner it joined, so a record of an earlier
    /// learner cannot be replayed into the run.
    pub learner: u64,
    /// Learner updates done when the weights were taken.
    pub updates: u64,
    /// Env steps ingested when the weights were taken.
    pub env_steps: u64,
    /// Serialised burn record of the acting network; opaque to this crate.
    #[serde(with = "crate::wire::bytes")]
    pub record: Vec<u8>,
    /// [`checksum64`] of `record`.
    pub checksum: u64,
}

impl Weights {
    /// Wraps `record`, computing its checksum (learner epoch 0; see [`Weights::by`]).
    pub fn new(version: u64, updates: u64, env_steps: u64, record: Vec<u8>) -> Self {
        let checksum = checksum64(&record);
        Self {
            version,
            learner: 0,
            updates,
            env_steps,
            record,
            checksum,
        }
    }

    /// The same weights, published by the learner of epoch `learner`.
    pub fn by(self, learner: u64) -> Self {
        Self { learner, ..self }
    }
}

// Hand-written so that logging a Weights does not print megabytes of record.
impl fmt::Debug for Weights {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Weights")
            .field("version", &self.version)
            .field("learner", &self.learner)
            .field("updates", &self.updates)
            .field("env_steps", &self.env_steps)
            .field("record", &format_args!("<{} bytes>", self.record.len()))
            .field("checksum", &format_args!("{:#018x}", self.checksum))
            .finish()
    }
}

impl sealed::Sealed for Weights {}
impl Message for Weights {
    const KIND: u8 = 3;
    const NAME: &'static str = "Weights";
    const MAX_BYTES: usize = 256 * MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let actual = checksum64(&self.record);
        if actual != self.checksum {
            return Err(Check(Self::NAME).invalid(format!(
                "checksum is {:#018x}, record hashes to {actual:#018x}",
                self.checksum
            )));
        }
        Ok(())
    }
}

/// The checksum of [`Weights::record`]: 64-bit XXH3 (memory speed on megabyte records).
pub fn checksum64(bytes: &[u8]) -> u64 {
    xxhash_rust::xxh3::xxh3_64(bytes)
}

/// Summary of one finished episode of one env slot.
///
/// Topic: [`keys::episodes`](crate::keys::episodes), actor → learner.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct EpisodeStats {
    /// Actor process that ran the episode.
    pub actor: u32,
    /// Epoch of the actor process.
    pub epoch: u64,
    /// Weights version in use when the episode ended.
    pub policy_version: u64,
    /// Env row of the actor.
    pub env_slot: u32,
    /// Episode counter of that env slot.
    pub episode: u64,
    /// Steps in the episode.
    pub length: u32,
    /// Sum of the team reward over the episode; finite.
    pub team_return: f32,
    /// `[n]`: return of each agent (≥ 1 agent); finite.
    pub agent_returns: Vec<f32>,
    /// Whether the episode's goal was reached, for environments that have one.
    pub success: Option<bool>,
    /// Preys caught, for predator–prey environments.
    pub captures: Option<u32>,
    /// Σ over steps of the ordered pairs (i, j) of alive agents with c_ij = 1.
    pub listened_pairs: u64,
    /// Σ over steps of the ordered pairs (i, j) of alive agents.
    pub alive_pairs: u64,
    /// Intents that arrived after their step had been acted on.
    pub intents_late: u64,
    /// Intents that never arrived.
    pub intents_missing: u64,
}

impl sealed::Sealed for EpisodeStats {}
impl Message for EpisodeStats {
    const KIND: u8 = 4;
    const NAME: &'static str = "EpisodeStats";
    const MAX_BYTES: usize = MIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.at_least("agent_returns.len()", self.agent_returns.len(), 1)?;
        c.finite("team_return", &[self.team_return])?;
        c.finite("agent_returns", &self.agent_returns)
    }
}

/// Progress of the learner, for the launcher's cluster progress line.
///
/// Topic: [`keys::status`](crate::keys::status), learner → launcher.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq)]
pub struct Status {
    /// Learner updates done.
    pub updates: u64,
    /// Env steps ingested.
    pub env_steps: u64,
    /// Latest published weights version.
    pub weights_version: u64,
    /// Actors currently alive.
    pub actors: u32,
    /// Smallest policy lag (in weights versions) of recently ingested chunks.
    pub lag_min: u64,
    /// Mean policy lag of recently ingested chunks; finite.
    pub lag_mean: f32,
    /// Largest policy lag of recently ingested chunks.
    pub lag_max: u64,
    /// Ingest rate, env steps per second; finite.
    pub env_steps_per_s: f32,
    /// Update rate, updates per second; finite.
    pub updates_per_s: f32,
    /// Mean team return of the latest episodes, once there are any; finite.
    pub last_return: Option<f32>,
    /// Chunks dropped so far: too old, of an unknown epoch, of the wrong shape, or unread
    /// past the learner's staging bound.
    pub chunks_dropped: u64,
    /// Frames that failed to decode so far, all topics.
    pub decode_errors: u64,
    /// True while the learner waits for enough data to start updating.
    pub waiting_for_data: bool,
}

impl sealed::Sealed for Status {}
impl Message for Status {
    const KIND: u8 = 5;
    const NAME: &'static str = "Status";
    const MAX_BYTES: usize = 64 * KIB;

    fn validate(&self) -> Result<(), ProtoError> {
        let c = Check(Self::NAME);
        c.finite("lag_mean", &[self.lag_mean])?;
        c.finite("env_steps_per_s", &[self.env_steps_per_s])?;
        c.finite("updates_per_s", &[self.updates_per_s])?;
        c.finite("last_return", self.last_return.as_slice())
    }
}

/// Run-wide commands, each naming the learner that gives it.
///
/// Topic: [`keys::control`](crate::keys::control), learner → every process. A process obeys only
/// the learner it joined ([`Control::learner`]), so a stop captured from an earlier learner of
/// the run cannot be replayed into it.
#[derive(Serialize, Deserialize, Debug, Clone, PartialEq, Eq)]
pub enum Control {
    /// Finish the current step, flush, and exit.
    Stop {
        /// The giving learner's epoch ([`keys::fresh_epoch`](crate::keys::fresh_epoch)).
        learner: u64,
        /// Why, for the logs.
        #[serde(with = "crate::wire::string")]
        reason: String,
    },
    /// Stop stepping until [`Control::Resume`].
    Pause {
        /// The giving learner's epoch.
        learner: u64,
    },
    /// Continue after [`Control::Pause`].
    Resume {
        /// The giving learner's epoch.
        learner: u64,
    },
}

impl Control {
    /// The epoch of the learner that gave the command.
    pub fn learner(&self) -> u64 {
        match self {
            Control::Stop { learner, .. }
            | Control::Pause { learner }
            | Control::Resume { learner } => *learner,
        }
    }
}

impl sealed::Sealed for Control {}
impl Message for Control {
    const KIND: u8 = 6;
    const NAME: &'static str = "Control";
    const MAX_BYTES: usize = 64 * KIB;
}

/// Shape and range checks for one message type, producing [`ProtoError::Invalid`].
struct Check(&'static str);

impl Check {
    fn invalid(&self, reason: String) -> ProtoError {
        ProtoError::Invalid {
            kind: self.0,
            reason,
        }
    }

    fn at_least(&self, field: &str, got: usize, min: usize) -> Result<(), ProtoError> {
        if got < min {
            return Err(self.invalid(format!("{field} is {got}, must be at least {min}")));
        }
        Ok(())
    }

    /// `got` must equal the product of `dims`; `shape` names the dims for the message.
    fn len(&self, field: &str, got: usize, dims: &[usize], shape: &str) -> Result<(), ProtoError> {
        let expected = dims
            .iter()
            .try_fold(1usize, |acc, &d| acc.checked_mul(d))
            .ok_or_else(|| self.invalid(format!("shape {shape} of {field} overflows usize")))?;
        if got != expected {
            return Err(self.invalid(format!(
                "{field} has {got} entries, shape {shape} = {dims:?} needs {expected}"
            )));
        }
        Ok(())
    }

    fn finite(&self, field: &str, xs: &[f32]) -> Result<(), ProtoError> {
        match xs.iter().position(|x| !x.is_finite()) {
            Some(i) => Err(self.invalid(format!("{field}[{i}] is {}, not finite", xs[i]))),
            None => Ok(()),
        }
    }

    fn flags(&self, field: &str, xs: &[u8]) -> Result<(), ProtoError> {
        match xs.iter().position(|&x| x > 1) {
            Some(i) => Err(self.invalid(format!("{field}[{i}] is {}, must be 0 or 1", xs[i]))),
            None => Ok(()),
        }
    }

    fn below(&self, field: &str, xs: &[u8], bound: u16) -> Result<(), ProtoError> {
        match xs.iter().position(|&x| u16::from(x) >= bound) {
            Some(i) => {
                Err(self.invalid(format!("{field}[{i}] is {}, must be below {bound}", xs[i])))
            }
            None => Ok(()),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum64_is_xxh3_and_sees_one_bit() {
        // XXH3-64 of the empty input, from the xxHash reference.
        assert_eq!(checksum64(b""), 0x2d06_8005_38d3_94c2);
        let mut bytes = vec![7u8; 4096];
        let sum = checksum64(&bytes);
        bytes[2049] ^= 0x10;
        assert_ne!(checksum64(&bytes), sum);
    }

    #[test]
    fn kinds_are_distinct() {
        let mut kinds = [
            Intent::KIND,
            TransitionChunk::KIND,
            Weights::KIND,
            EpisodeStats::KIND,
            Status::KIND,
            Control::KIND,
            EpisodeBatch::KIND,
            GroupedChunk::KIND,
        ];
        kinds.sort_unstable();
        assert!(kinds.windows(2).all(|w| w[0] != w[1]), "{kinds:?}");
    }

    #[test]
    fn intent_row_slices_by_msg_dim() {
        let intent = Intent {
            actor: 0,
            agent: 0,
            epoch: 0,
            step: 0,
            policy_version: 0,
            n_envs: 2,
            msg_dim: 3,
            present: vec![true, true],
            rows: vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0],
            greedy_actions: vec![0, 1],
        };
        assert_eq!(intent.row(1), Some(&[3.0, 4.0, 5.0][..]));
        assert_eq!(intent.row(2), None);
        assert_eq!(intent.row(usize::MAX), None);
    }

    #[test]
    fn weights_debug_hides_the_record() {
        let w = Weights::new(1, 2, 3, vec![7; 1000]);
        let s = format!("{w:?}");
        assert!(s.contains("<1000 bytes>"), "{s}");
        assert!(s.len() < 200, "{s}");
    }

    #[test]
    fn invalid_reports_field_and_index() {
        let e = Check("X").finite("rows", &[1.0, f32::NAN]).unwrap_err();
        assert!(e.to_string().contains("rows[1]"), "{e}");
    }
}
