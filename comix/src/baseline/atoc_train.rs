//! ATOC's off-policy training, discrete (docs/design.md "Baselines"; the adaptation of
//! docs/notebook/2026-12-24-atoc-reconstruction.md §5; thesis §4.3: ATOC and CoMix "trained
//! with epsilon decay action selection").
//!
//! * [`AtocActing`] plays E envs one step at a time ([`super::atoc_act::Acting`]): thought,
//!   groups every T steps, channel, ε-greedy moves on Q. Each step goes into its slot's chunk
//!   with the groups in force ([`super::atoc_replay`]); each initiator's ΔQ goes into its
//!   episode's queue, which becomes soft labels when the episode ends.
//! * [`AtocLearner::update`]: B chunks replayed from their stored thought states with their
//!   stored groups, per-agent double-Q targets from a target copy, MSE, one Adam step on the
//!   thought, channel and Q head (clipped); one BCE step of the attention unit on labelled
//!   thoughts with its own Adam; a soft target update.

use burn::optim::GradientsParams;
use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::atoc::{AtocDims, AtocNet};
use super::atoc_act::{
    Acting, GroupRule, Regrouped, agent_cells, announcement_len, delta_q, heard_groups, listening,
    shared_group,
};
use super::atoc_channel::{attention_labels, group_slots};
use super::atoc_groups::Group;
use super::atoc_replay::{AtocChunk, AtocChunkBuilder, AtocStep};
use super::ic3net_train::make_envs;
use crate::Error;
use crate::env::{AnyEnv, EnvConfig, EpisodeSummary, MultiAgentEnv};
use crate::explore::{ActionSelection, select_actions};
use crate::learn::optim::{
    HostOptimizer, adam, blend, clip_scale, global_norm, host_grads, host_values, param_sizes,
    with_values,
};
use crate::model::{decode_sections, default_device, encode_sections, section};

/// Magic and version of [`AtocLearner::state_bytes`].
const STATE_MAGIC: &[u8; 4] = b"ATCS";
const STATE_VERSION: u32 = 1;

/// ATOC's training values (`[atoc]`). The paper gives none of them but the thought layer's
/// 128 units (notebook §4); each is a choice, kept the same across envs where it can be
/// (notebook §5: CoMix's values where they have a counterpart, for comparability).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AtocSettings {
    /// H, the thought's width, even (choice: the paper's thought layer is 128 wide; the CoMix
    /// presets' h, 128 on Switch and 256 on Predator-Prey).
    pub thought: usize,
    /// m, the collaborators an initiator takes at most (choice: 3; not in the paper).
    pub max_collaborators: usize,
    /// T, steps between the attention unit's decisions (choice: 15, in two
    /// re-implementations; the paper's value is unverified).
    pub group_every: usize,
    /// An agent initiates when p > this (choice: 0.5, as DI-engine).
    pub threshold: f32,
    /// Adam's rate for the thought, channel and Q head (choice: CoMix's 7e-4).
    pub lr: f32,
    /// The attention unit's own Adam rate (choice: CoMix's Coordinator's 8e-5).
    pub attention_lr: f32,
    /// Global L2 norm the Q side's gradient is clipped to (CoMix's 10).
    pub grad_clip: f32,
    /// γ (0.99).
    pub gamma: f32,
    /// Soft target update θ' ← τθ + (1 − τ)θ' per update (CoMix's 0.005).
    pub tau: f32,
    /// B, chunks per update (CoMix's thesis value 32 on Switch).
    pub batch_size: usize,
    /// C, steps per chunk (CoMix's thesis value 2 on Switch).
    pub chunk_len: usize,
    /// Replay capacity in env steps (CoMix's 20 000).
    pub capacity: usize,
    /// Env steps played before the first update (CoMix's 1 000 on Switch).
    pub warmup_steps: u64,
    /// Updates per env step after the warm-up (CoMix's 0.02).
    pub ratio: f32,
    /// Labelled thoughts per attention step (choice).
    pub attention_batch: usize,
    /// Labelled thoughts kept, the newest (choice: a few episodes' queues, so the thoughts are
    /// from a network close to the current one).
    pub attention_capacity: usize,
    /// Bootstrap from the last state of an episode cut by the time limit (off where the
    /// observation holds t/T, as Switch's: the limit is then a true terminal).
    pub bootstrap_truncation: bool,
    /// While training, the probability that an alive agent initiates at a decision whatever
    /// its p (a deviation from the paper, notebook §5 item 5; 0 = off): without it, once every
    /// p is below the threshold no ΔQ reaches the attention unit again and Q never sees a
    /// group. Evaluation never forces.
    pub force_initiate: f32,
}

impl Default for AtocSettings {
    fn default() -> Self {
        Self {
            thought: 128,
            max_collaborators: 3,
            group_every: 15,
            threshold: 0.5,
            lr: 7e-4,
            attention_lr: 8e-5,
            grad_clip: 10.0,
            gamma: 0.99,
            tau: 0.005,
            batch_size: 32,
            chunk_len: 2,
            capacity: 20_000,
            warmup_steps: 1_000,
            ratio: 0.02,
            attention_batch: 128,
            attention_capacity: 2_048,
            bootstrap_truncation: true,
            force_initiate: 0.0,
        }
    }
}

/// What acting saw of the attention unit since the last [`AtocActing::take_stats`].
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AtocActStats {
    /// Alive agents at decision steps.
    pub deciders: u64,
    /// Of those, initiators (one group each).
    pub initiators: u64,
    /// Members of those groups, initiators included.
    pub members: u64,
    /// Σ ΔQ, option (a) (the label).
    pub delta_q: f64,
    /// Σ ΔQ, option (b) (diagnostic).
    pub delta_q_b: f64,
}

impl AtocActStats {
    /// Initiators per alive agent at a decision.
    pub fn initiator_rate(&self) -> f64 {
        self.initiators as f64 / self.deciders.max(1) as f64
    }

    /// Mean members of a group.
    pub fn group_size(&self) -> f64 {
        self.members as f64 / self.initiators.max(1) as f64
    }

    /// Mean ΔQ (a) over the initiators.
    pub fn mean_delta_q(&self) -> f64 {
        self.delta_q / self.initiators.max(1) as f64
    }

    /// Mean ΔQ (b) over the initiators.
    pub fn mean_delta_q_b(&self) -> f64 {
        self.delta_q_b / self.initiators.max(1) as f64
    }
}

/// An episode acting finished, with who heard whom over it.
#[derive(Clone, Debug, PartialEq)]
pub struct AtocEpisode {
    /// The env row it ran in.
    pub env_slot: usize,
    /// Its totals.
    pub summary: EpisodeSummary,
    /// Ordered pairs of alive agents in a common group, summed over its steps.
    pub listened_pairs: u64,
    /// Ordered pairs of distinct alive agents, summed over its steps.
    pub alive_pairs: u64,
    /// Its queue as labelled thoughts `(h [H], ΔQ̂)`.
    pub labelled: Vec<(Vec<f32>, f32)>,
}

/// One acting step of all E envs.
#[derive(Clone, Debug, Default)]
pub struct AtocActReport {
    /// Chunks closed at this step, with their env rows.
    pub chunks: Vec<(usize, AtocChunk)>,
    /// Episodes that ended.
    pub episodes: Vec<AtocEpisode>,
}

impl AtocActReport {
    /// The ended episodes' labelled thoughts.
    pub fn labelled(&self) -> impl Iterator<Item = &(Vec<f32>, f32)> {
        self.episodes.iter().flat_map(|e| &e.labelled)
    }
}

/// What the agents of E rows announce at a step's exchange (docs/design.md "ATOC through the
/// cluster"): two parts per agent and row, each [`announcement_len`] long.
#[derive(Clone, Debug, PartialEq)]
pub struct AtocOutgoing {
    /// `[E, n, 2·(H + 3)]`: part A, the announcement at the state after the step; part B,
    /// where the row's episode ended, the one at the new episode's first state (zeros
    /// elsewhere, and part A zeros at the exchange that opens acting).
    pub rows: Vec<f32>,
    /// `[E·n]`: the agent announces for the row (alive after the step, or a new episode).
    pub sends: Vec<bool>,
}

impl AtocOutgoing {
    /// Everything arrives (one process).
    pub fn all_arrive(&self) -> AtocHeard {
        AtocHeard {
            rows: self.rows.clone(),
            arrived: self.sends.clone(),
        }
    }
}

/// What arrived of an exchange.
#[derive(Clone, Debug, PartialEq)]
pub struct AtocHeard {
    /// `[E, n, 2·(H + 3)]`: the senders' rows, as [`AtocOutgoing::rows`] (read only where
    /// arrived).
    pub rows: Vec<f32>,
    /// `[E·n]`: sender j's row e arrived.
    pub arrived: Vec<bool>,
}

/// E envs acted in step by step for training.
pub struct AtocActing {
    envs: Vec<AnyEnv>,
    dims: AtocDims,
    rule: GroupRule,
    device: Device,
    /// The thought state before the current step's thought `[E, n, H]`.
    before: Vec<f32>,
    /// h_t on the current observations `[E, n, H]`.
    h: Vec<f32>,
    /// The thoughts the channel reads at the current step `[E, n, H]`: each agent's as it
    /// arrived (its own where nothing did; it is then in no group).
    h_in: Vec<f32>,
    /// The groups in force at the current step, and the rows that decided there.
    now: Regrouped,
    /// Per row, the attention window's groups (the decision's, less the agents done since);
    /// `now` is them less the agents not heard at this step.
    window: Vec<Vec<Group>>,
    /// Steps taken in each slot's episode.
    t: Vec<usize>,
    builders: Vec<AtocChunkBuilder>,
    /// Each slot's queue D of the running episode: an initiator's h and its ΔQ.
    queues: Vec<Vec<(Vec<f32>, f32)>>,
    /// Each slot's listened and alive pairs in the running episode.
    pairs: Vec<(u64, u64)>,
    rng: Xoshiro256PlusPlus,
    /// [`AtocSettings::force_initiate`].
    force: f32,
    stats: AtocActStats,
    /// The first thoughts and groups have been exchanged.
    opened: bool,
}

/// A new episode's first state in some rows: thoughts, announcements, alive flags.
struct Fresh {
    rows: Vec<usize>,
    /// `[R, n, H]`.
    h: Vec<f32>,
    /// `[R, n, H + 3]`.
    part: Vec<f32>,
    /// `[R·n]`.
    alive: Vec<bool>,
}

impl AtocActing {
    /// `n_envs` envs of `env` (slot e seeded as [`crate::env::VecEnv`] seeds it), their first
    /// thoughts and groups from `net` (exchanged in the process).
    pub fn new(
        env: &EnvConfig,
        settings: &AtocSettings,
        n_envs: usize,
        seed: u64,
        net: &AtocNet,
    ) -> Self {
        let mut acting = Self::unopened(env, settings, n_envs, seed);
        let opened = acting.open(net, |out| {
            Ok::<_, std::convert::Infallible>(out.all_arrive())
        });
        let Ok(()) = opened;
        acting
    }

    /// The same envs before their first thoughts are exchanged: the first
    /// [`Self::step_with`] opens them through its exchange.
    pub fn unopened(env: &EnvConfig, settings: &AtocSettings, n_envs: usize, seed: u64) -> Self {
        let dims = AtocDims::of(&env.info(), settings.thought);
        let (n, d, h) = (dims.n_agents, dims.obs_dim, dims.thought);
        Self {
            envs: make_envs(env, n_envs, seed),
            dims,
            rule: GroupRule::new(settings, env),
            device: default_device(),
            before: vec![0.0; n_envs * n * h],
            h: vec![0.0; n_envs * n * h],
            h_in: vec![0.0; n_envs * n * h],
            now: Regrouped {
                groups: vec![Vec::new(); n_envs],
                decided: vec![false; n_envs],
            },
            window: vec![Vec::new(); n_envs],
            t: vec![0; n_envs],
            builders: (0..n_envs)
                .map(|_| AtocChunkBuilder::new(settings.chunk_len, n, d, h))
                .collect(),
            queues: vec![Vec::new(); n_envs],
            pairs: vec![(0, 0); n_envs],
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xA70C_AC75),
            force: settings.force_initiate,
            stats: AtocActStats::default(),
            opened: false,
        }
    }

    /// E.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// The network's sizes.
    pub fn dims(&self) -> AtocDims {
        self.dims
    }

    /// The length of one agent's message for one row: two announcements.
    pub fn msg_dim(&self) -> usize {
        2 * announcement_len(self.dims.thought)
    }

    /// The attention figures since the last call.
    pub fn take_stats(&mut self) -> AtocActStats {
        std::mem::take(&mut self.stats)
    }

    /// Close no open chunk (a rejoin: the next chunk of each row starts at its next step).
    pub fn discard_open_chunks(&mut self) {
        let (n, d, h) = (self.dims.n_agents, self.dims.obs_dim, self.dims.thought);
        let c = self.builders.first().map_or(1, AtocChunkBuilder::chunk_len);
        self.builders = (0..self.envs.len())
            .map(|_| AtocChunkBuilder::new(c, n, d, h))
            .collect();
    }

    /// One step of every env with `net`'s moves chosen by `how` (ε-greedy on Q), every
    /// announcement heard.
    pub fn step(&mut self, net: &AtocNet, how: ActionSelection) -> AtocActReport {
        let stepped = self.step_with(net, how, |out| {
            Ok::<_, std::convert::Infallible>(out.all_arrive())
        });
        let Ok(report) = stepped;
        report
    }

    /// One step of every env, the agents' announcements through `exchange` (the bus in an
    /// actor): Q over the groups in force on the thoughts that arrived, ε-greedy moves, the
    /// envs, the next thoughts (and a new episode's first where one ended) announced, the
    /// next groups from what arrived.
    pub fn step_with<X>(
        &mut self,
        net: &AtocNet,
        how: ActionSelection,
        mut exchange: impl FnMut(&AtocOutgoing) -> Result<AtocHeard, X>,
    ) -> Result<AtocActReport, X> {
        if !self.opened {
            self.open(net, &mut exchange)?;
        }
        let AtocDims {
            n_agents: n,
            obs_dim: d,
            n_actions: a,
            thought: hw,
        } = self.dims;
        let e_count = self.envs.len();
        let device = self.device.clone();
        let act = self.acting(net, &device);
        // 1. Q over the groups in force; at the rows that decided, ΔQ into the queue.
        let decided = self.now.decided.iter().any(|&x| x);
        let v = act.values(&self.h_in, &self.now.groups, decided);
        let (obs, alive) = self.observe();
        if let Some(alone) = &v.q_alone {
            self.queue_delta_q(&v.q, alone, &alive);
        }
        for (e, (listened, pairs)) in self.pairs.iter_mut().enumerate() {
            let heard = shared_group(&self.now.groups[e], n);
            let l = listening(&heard, &alive[e * n..(e + 1) * n]);
            (*listened, *pairs) = (*listened + l.listened, *pairs + l.alive_pairs);
        }
        // 2. ε-greedy moves, one step of every env.
        let mut moves = vec![0usize; e_count * n];
        select_actions(&v.q, a, n, &alive, how, &mut self.rng, &mut moves);
        let mut rewards = vec![0.0f32; e_count * n];
        let (mut terminated, mut truncated) = (vec![false; e_count], vec![false; e_count]);
        for (e, env) in self.envs.iter_mut().enumerate() {
            let out = env.step(&moves[e * n..(e + 1) * n]);
            rewards[e * n..(e + 1) * n].copy_from_slice(out.rewards);
            (terminated[e], truncated[e]) = (out.terminated, out.truncated);
        }
        let (next_obs, next_alive) = self.observe();
        // 3. The next thoughts and what each agent announces of them (part A).
        let h_next = act.think(&next_obs, &self.h);
        let t_next: Vec<usize> = self.t.iter().map(|&t| t + 1).collect();
        let cells: Vec<_> = self.envs.iter().map(agent_cells).collect();
        let forced = self.draw_forced(&t_next);
        let part_a = act.announce(&h_next, &t_next, &cells, forced.as_deref());
        // 4. Ended rows: their totals, then a new episode and its first announcement (part B).
        let ended: Vec<usize> = (0..e_count)
            .filter(|&e| terminated[e] || truncated[e])
            .collect();
        let summaries: Vec<EpisodeSummary> = ended
            .iter()
            .map(|&e| self.envs[e].episode_summary())
            .collect();
        for &e in &ended {
            self.envs[e].reset(None);
        }
        let fresh = self.first_thoughts(&act, &ended);
        // 5. The exchange.
        let heard = exchange(&self.outgoing(Some((&part_a, &next_alive)), &fresh))?;
        // 6. The groups at the next state from what arrived of part A.
        let len = announcement_len(hw);
        let mut h_in = h_next.clone();
        let (mut window, mut now) = (Vec::with_capacity(e_count), Vec::with_capacity(e_count));
        let decided_next: Vec<bool> = t_next.iter().map(|&t| t % self.rule.every == 0).collect();
        for e in 0..e_count {
            let rows = e * n..(e + 1) * n;
            let (w, g) = self.heard_row(&heard, e, 0, &next_alive[rows], decided_next[e]);
            self.take_thoughts(
                &heard,
                e,
                0,
                &next_alive[e * n..(e + 1) * n],
                &mut h_in[e * n * hw..(e + 1) * n * hw],
            );
            window.push(w);
            now.push(g);
        }
        debug_assert_eq!(part_a.len(), e_count * n * len);
        // 7. Each slot's step into its chunk.
        let mut report = AtocActReport::default();
        for e in 0..e_count {
            let (sd, sn, sh) = (e * n * d..(e + 1) * n * d, e * n..(e + 1) * n, e * n * hw);
            let step = AtocStep {
                obs: &obs[sd.clone()],
                alive: &alive[sn.clone()],
                before: &self.before[sh..sh + n * hw],
                groups: &self.now.groups[e],
                actions: &moves[sn.clone()],
                rewards: &rewards[sn.clone()],
                next_obs: &next_obs[sd],
                next_alive: &next_alive[sn],
                next_groups: &now[e],
                terminated: terminated[e],
                truncated: truncated[e],
            };
            report
                .chunks
                .extend(self.builders[e].push(&step).map(|c| (e, c)));
        }
        // 8. Advance; an ended episode turns its queue into labels and starts again.
        self.before = std::mem::replace(&mut self.h, h_next);
        self.h_in = h_in;
        self.now = Regrouped {
            groups: now,
            decided: decided_next,
        };
        self.window = window;
        self.t = t_next;
        for (&e, summary) in ended.iter().zip(summaries) {
            let (listened_pairs, alive_pairs) = std::mem::take(&mut self.pairs[e]);
            let queue = std::mem::take(&mut self.queues[e]);
            let dq: Vec<f32> = queue.iter().map(|(_, q)| *q).collect();
            let labels = attention_labels(&dq);
            report.episodes.push(AtocEpisode {
                env_slot: e,
                summary,
                listened_pairs,
                alive_pairs,
                labelled: queue.into_iter().map(|(h, _)| h).zip(labels).collect(),
            });
        }
        self.start_rows(&fresh, &heard);
        Ok(report)
    }

    /// The acting network's phases with this acting's sizes and group rule.
    fn acting<'n>(&self, net: &'n AtocNet, device: &'n Device) -> Acting<'n> {
        Acting {
            net,
            dims: self.dims,
            rule: self.rule,
            device,
        }
    }

    /// The exchange that opens acting: every row's first thoughts and groups.
    fn open<X>(
        &mut self,
        net: &AtocNet,
        mut exchange: impl FnMut(&AtocOutgoing) -> Result<AtocHeard, X>,
    ) -> Result<(), X> {
        let device = self.device.clone();
        let act = self.acting(net, &device);
        let all: Vec<usize> = (0..self.envs.len()).collect();
        let fresh = self.first_thoughts(&act, &all);
        let heard = exchange(&self.outgoing(None, &fresh))?;
        self.start_rows(&fresh, &heard);
        self.opened = true;
        Ok(())
    }

    /// Observations `[E, n, d]` and alive flags `[E·n]` of every env now.
    fn observe(&self) -> (Vec<f32>, Vec<bool>) {
        let mut obs = Vec::with_capacity(self.envs.len() * self.dims.n_agents * self.dims.obs_dim);
        let mut alive = Vec::with_capacity(self.envs.len() * self.dims.n_agents);
        for env in &self.envs {
            obs.extend_from_slice(env.obs());
            alive.extend(env.done().iter().map(|&d| !d));
        }
        (obs, alive)
    }

    /// The first thought (from zeros) and announcement (a decision, t = 0) of rows `rows`,
    /// whose envs were just reset.
    fn first_thoughts(&mut self, act: &Acting<'_>, rows: &[usize]) -> Fresh {
        let (n, d, hw) = (self.dims.n_agents, self.dims.obs_dim, self.dims.thought);
        let mut obs = Vec::with_capacity(rows.len() * n * d);
        let mut alive = Vec::with_capacity(rows.len() * n);
        for &e in rows {
            obs.extend_from_slice(self.envs[e].obs());
            alive.extend(self.envs[e].done().iter().map(|&x| !x));
        }
        if rows.is_empty() {
            return Fresh {
                rows: Vec::new(),
                h: Vec::new(),
                part: Vec::new(),
                alive,
            };
        }
        let h = act.think(&obs, &vec![0.0; rows.len() * n * hw]);
        let cells: Vec<_> = rows.iter().map(|&e| agent_cells(&self.envs[e])).collect();
        let t0 = vec![0; rows.len()];
        let forced = self.draw_forced(&t0);
        let part = act.announce(&h, &t0, &cells, forced.as_deref());
        Fresh {
            rows: rows.to_vec(),
            h,
            part,
            alive,
        }
    }

    /// The exchange's rows: part A (`(announcements [E, n, H + 3], alive after the step
    /// [E·n])`, none when opening) and part B of the rows in `fresh`.
    fn outgoing(&self, part_a: Option<(&[f32], &[bool])>, fresh: &Fresh) -> AtocOutgoing {
        let (e_count, n) = (self.envs.len(), self.dims.n_agents);
        let len = announcement_len(self.dims.thought);
        let mut rows = vec![0.0f32; e_count * n * 2 * len];
        let mut sends = vec![false; e_count * n];
        if let Some((part, alive)) = part_a {
            for k in 0..e_count * n {
                rows[k * 2 * len..k * 2 * len + len].copy_from_slice(&part[k * len..(k + 1) * len]);
                sends[k] = alive[k];
            }
        }
        for (r, &e) in fresh.rows.iter().enumerate() {
            for j in 0..n {
                let (k, f) = (e * n + j, r * n + j);
                rows[k * 2 * len + len..(k + 1) * 2 * len]
                    .copy_from_slice(&fresh.part[f * len..(f + 1) * len]);
                sends[k] |= fresh.alive[f];
            }
        }
        AtocOutgoing { rows, sends }
    }

    /// Part `part` (0: A, 1: B) of row `e` as heard, `[n, H + 3]`, gathered per agent.
    fn heard_part(&self, heard: &AtocHeard, e: usize, part: usize) -> Vec<f32> {
        let (n, len) = (self.dims.n_agents, announcement_len(self.dims.thought));
        (0..n)
            .flat_map(|j| {
                let o = (e * n + j) * 2 * len + part * len;
                heard.rows[o..o + len].iter().copied()
            })
            .collect()
    }

    /// Row `e`'s window and groups in force from part `part` as heard ([`heard_groups`]).
    fn heard_row(
        &self,
        heard: &AtocHeard,
        e: usize,
        part: usize,
        alive: &[bool],
        decides: bool,
    ) -> (Vec<Group>, Vec<Group>) {
        let n = self.dims.n_agents;
        let present: Vec<bool> = (0..n)
            .map(|j| alive[j] && heard.arrived[e * n + j])
            .collect();
        let kept: &[Group] = if part == 0 { &self.window[e] } else { &[] };
        heard_groups(
            &self.rule,
            &self.heard_part(heard, e, part),
            self.dims.thought,
            alive,
            &present,
            decides,
            kept,
        )
    }

    /// Into `h_in [n, H]` (holding row e's own thoughts): the thoughts of part `part` that
    /// arrived from alive agents.
    fn take_thoughts(
        &self,
        heard: &AtocHeard,
        e: usize,
        part: usize,
        alive: &[bool],
        h_in: &mut [f32],
    ) {
        let (n, hw) = (self.dims.n_agents, self.dims.thought);
        let len = announcement_len(hw);
        for j in (0..n).filter(|&j| alive[j] && heard.arrived[e * n + j]) {
            let o = (e * n + j) * 2 * len + part * len;
            h_in[j * hw..(j + 1) * hw].copy_from_slice(&heard.rows[o..o + hw]);
        }
    }

    /// The rows of `fresh` start their episodes: first thoughts, and groups from part B as heard.
    fn start_rows(&mut self, fresh: &Fresh, heard: &AtocHeard) {
        let (n, hw) = (self.dims.n_agents, self.dims.thought);
        for (r, &e) in fresh.rows.iter().enumerate() {
            let alive = &fresh.alive[r * n..(r + 1) * n];
            let (w, g) = self.heard_row(heard, e, 1, alive, true);
            let (src, dst) = (r * n * hw..(r + 1) * n * hw, e * n * hw..(e + 1) * n * hw);
            self.h[dst.clone()].copy_from_slice(&fresh.h[src.clone()]);
            self.h_in[dst.clone()].copy_from_slice(&fresh.h[src]);
            let mut h_in = std::mem::take(&mut self.h_in);
            self.take_thoughts(heard, e, 1, alive, &mut h_in[dst.clone()]);
            self.h_in = h_in;
            self.before[dst].iter_mut().for_each(|x| *x = 0.0);
            self.window[e] = w;
            self.now.groups[e] = g;
            self.now.decided[e] = true;
            self.t[e] = 0;
        }
    }

    /// Which agents of rows at steps `t` are forced to initiate (`[R·n]`; none when off).
    fn draw_forced(&mut self, t: &[usize]) -> Option<Vec<bool>> {
        let (n, every) = (self.dims.n_agents, self.rule.every);
        (self.force > 0.0).then(|| {
            let rng = &mut self.rng;
            t.iter()
                .flat_map(|&s| (0..n).map(move |_| s % every == 0))
                .map(|decides| decides && rng.random::<f32>() < self.force)
                .collect()
        })
    }

    /// Each initiator of a row that decided at this step: its thought and ΔQ into the
    /// episode's queue (notebook §4 "Queue"), and the step's figures.
    fn queue_delta_q(&mut self, q: &[f32], q_alone: &[f32], alive: &[bool]) {
        let (n, a, hw) = (self.dims.n_agents, self.dims.n_actions, self.dims.thought);
        for e in (0..self.envs.len()).filter(|&e| self.now.decided[e]) {
            let groups = &self.now.groups[e];
            let rows = e * n * a..(e + 1) * n * a;
            let (dq, dq_b) = delta_q(groups, &q[rows.clone()], &q_alone[rows], a);
            self.stats.deciders += alive[e * n..(e + 1) * n].iter().filter(|&&x| x).count() as u64;
            for ((g, &x), &xb) in groups.iter().zip(&dq).zip(&dq_b) {
                let i = g.initiator();
                let h = self.h[(e * n + i) * hw..(e * n + i + 1) * hw].to_vec();
                self.queues[e].push((h, x));
                self.stats.initiators += 1;
                self.stats.members += g.members.len() as u64;
                self.stats.delta_q += f64::from(x);
                self.stats.delta_q_b += f64::from(xb);
            }
        }
    }
}

/// What an update did.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct AtocUpdateStats {
    /// The TD loss (MSE over alive agent-steps).
    pub td_loss: f32,
    /// The Q side's gradient norm before clipping.
    pub grad_norm: f32,
    /// Mean Q of the moves taken.
    pub q_mean: f32,
    /// Mean TD target.
    pub target_mean: f32,
    /// The attention unit's BCE, when it had labelled thoughts.
    pub attention_bce: Option<f32>,
    /// False when the loss or a gradient was not finite (weights unchanged).
    pub applied: bool,
}

/// ATOC's networks and optimisers: one shared [`AtocNet`] trained on the autodiff device, an
/// acting copy and a target copy.
pub struct AtocLearner {
    dims: AtocDims,
    settings: AtocSettings,
    /// The longest group (the channel's sequence length).
    max_len: usize,
    net: AtocNet,
    acting: AtocNet,
    target: AtocNet,
    /// The online and target weights, host-side, in traversal order.
    params: Vec<Vec<f32>>,
    target_params: Vec<Vec<f32>>,
    /// Adam of the thought, channel and Q head (the TD loss reaches nothing else).
    opt: HostOptimizer,
    /// Adam of the attention unit (its BCE reaches nothing else: the thought is cut).
    attention_opt: HostOptimizer,
    device: Device,
}

impl AtocLearner {
    /// Fresh weights from `seed` for groups of at most `max_len` members.
    pub fn new(dims: AtocDims, settings: AtocSettings, max_len: usize, seed: u64) -> Self {
        let device = default_device();
        let net = AtocNet::new(dims, seed, &device.clone().autodiff());
        let params = host_values(&net);
        Self {
            dims,
            settings,
            max_len,
            acting: AtocNet::new(dims, seed, &device),
            target: AtocNet::new(dims, seed, &device),
            target_params: params.clone(),
            params,
            net,
            opt: adam(),
            attention_opt: adam(),
            device,
        }
    }

    /// The acting copy (acting, evaluation, the policy file).
    pub fn policy(&self) -> &AtocNet {
        &self.acting
    }

    /// The sizes this learner trains.
    pub fn policy_dims(&self) -> AtocDims {
        self.dims
    }

    /// Everything a resume needs: the online and target weights and both optimisers' states.
    pub fn state_bytes(&self) -> Result<Vec<u8>, Error> {
        let online = self.acting.to_bytes(self.dims)?;
        let target = self.target.to_bytes(self.dims)?;
        let (opt, attention) = (self.opt.to_bytes(), self.attention_opt.to_bytes());
        Ok(encode_sections(
            STATE_MAGIC,
            STATE_VERSION,
            &[
                ("online", &online),
                ("target", &target),
                ("opt", &opt),
                ("attention_opt", &attention),
            ],
        ))
    }

    /// Restore [`Self::state_bytes`]; nothing changes unless every part decodes and fits this
    /// learner's sizes and optimisers.
    pub fn load_state(&mut self, bytes: &[u8]) -> Result<(), Error> {
        let err = |message: String| Error::Checkpoint { message };
        let sections = decode_sections(bytes, STATE_MAGIC, STATE_VERSION).map_err(err)?;
        let part = |name: &str| section(&sections, name).map_err(err);
        let online = part("online")?;
        let acting = AtocNet::from_bytes(self.dims, online, &self.device)?;
        let net = AtocNet::from_bytes(self.dims, online, &self.device.clone().autodiff())?;
        let target = AtocNet::from_bytes(self.dims, part("target")?, &self.device)?;
        let sizes = param_sizes(&acting);
        let restored = |fresh: &HostOptimizer, name: &str| {
            fresh
                .restored(part(name)?, &sizes)
                .map_err(|e| err(format!("ATOC {name}: {e}")))
        };
        let opt = restored(&self.opt, "opt")?;
        let attention_opt = restored(&self.attention_opt, "attention_opt")?;
        self.params = host_values(&acting);
        self.target_params = host_values(&target);
        (self.net, self.acting, self.target) = (net, acting, target);
        (self.opt, self.attention_opt) = (opt, attention_opt);
        Ok(())
    }

    /// One update on `chunks` (B of them, each ≤ C steps) and, if given, labelled thoughts
    /// `(h [K, H], ΔQ̂ [K])` for the attention unit.
    pub fn update(
        &mut self,
        chunks: &[&AtocChunk],
        attention: Option<(&[f32], &[f32])>,
    ) -> AtocUpdateStats {
        let a = self.dims.n_actions;
        let batch = Padded::new(chunks, self.settings.chunk_len, self.dims);
        let (c, b, n) = (batch.c, batch.b, self.dims.n_agents);
        let dev = self.device.clone().autodiff();
        // 1. The online unroll with gradient, the target's without (both from the stored
        //    thought states, with the stored groups).
        let online = unroll(&self.net, &batch, self.max_len, &dev).q; // [(C+1)·B, n, A]
        let target_q = host(unroll(&self.target, &batch, self.max_len, &self.device).q);
        let online_host = host(online.clone().detach());
        // 2. Per-agent double-Q targets: the online argmax at s', the target's value of it.
        let next = b * n * a..(c + 1) * b * n * a;
        let y = td_targets(
            &batch.rewards,
            &batch.continues(self.settings.bootstrap_truncation),
            &batch.alive[b * n..],
            &online_host[next.clone()],
            &target_q[next],
            self.settings.gamma,
            a,
        );
        // 3. MSE over the alive agent-steps. Not L1: it regresses Q to the median TD target,
        //    0 when one transition in ~60 pays, and erased the rare rewards (docs/design.md
        //    "The update", the presets' `loss = "mse"`).
        let rows = c * b * n;
        let chosen = online
            .narrow(0, 0, c * b)
            .reshape([rows, a])
            .gather(1, ints(&batch.actions, [rows, 1], &dev))
            .reshape([rows]);
        let mask = batch.loss_mask();
        let count = mask.iter().sum::<f32>().max(1.0);
        let chosen_host = host(chosen.clone().detach());
        let err = chosen - floats(&y, [rows], &dev);
        let loss = (err.clone() * err * floats(&mask, [rows], &dev)).sum() / count;
        let td_loss = host(loss.clone())[0];
        let mut grads = GradientsParams::from_grads(loss.backward(), &self.net);
        let q_grads = host_grads(&self.net, &mut grads);
        let grad_norm = global_norm(&q_grads);
        // 4. The attention unit: BCE towards the soft labels, on the thoughts as data.
        let (attention_bce, attention_grads) = match attention {
            Some((h, labels)) if !labels.is_empty() => {
                let (bce, g) = self.attention_loss(h, labels, &dev);
                (Some(bce), Some(g))
            }
            _ => (None, None),
        };
        let applied = td_loss.is_finite()
            && grad_norm.is_finite()
            && attention_bce.is_none_or(f32::is_finite);
        if applied {
            // 5. Adam steps (the Q side clipped to the global norm), the soft target update.
            let scale = clip_scale(grad_norm, self.settings.grad_clip);
            self.opt
                .step(self.settings.lr, &mut self.params, &q_grads, scale);
            if let Some(g) = &attention_grads {
                self.attention_opt
                    .step(self.settings.attention_lr, &mut self.params, g, 1.0);
            }
            blend(&mut self.target_params, &self.params, self.settings.tau);
            self.sync();
        }
        let weighted = |v: &[f32]| v.iter().zip(&mask).map(|(x, m)| x * m).sum::<f32>() / count;
        AtocUpdateStats {
            td_loss,
            grad_norm,
            q_mean: weighted(&chosen_host),
            target_mean: weighted(&y),
            attention_bce,
            applied,
        }
    }

    /// −[y log p + (1 − y) log(1 − p)] averaged over `labels [K]`, p the attention on
    /// `h [K, H]`; and the gradients (the attention unit's only).
    fn attention_loss(
        &self,
        h: &[f32],
        labels: &[f32],
        dev: &Device,
    ) -> (f32, Vec<Option<Vec<f32>>>) {
        let k = labels.len();
        let p = self
            .net
            .attention(floats(h, [k, 1, self.dims.thought], dev))
            .reshape([k])
            .clamp(1e-6, 1.0 - 1e-6);
        let y = floats(labels, [k], dev);
        let not = |t: Tensor<1>| t.neg().add_scalar(1.0);
        let bce = (y.clone() * p.clone().log() + not(y) * not(p).log())
            .neg()
            .mean();
        let value = host(bce.clone())[0];
        let mut grads = GradientsParams::from_grads(bce.backward(), &self.net);
        (value, host_grads(&self.net, &mut grads))
    }

    /// The three copies from the host weights.
    fn sync(&mut self) {
        self.net = with_values(self.net.clone(), self.params.clone());
        self.acting = with_values(self.acting.clone(), self.params.clone());
        self.target = with_values(self.target.clone(), self.target_params.clone());
    }

    /// The thoughts h and integrated thoughts h̃ `[len+1, n, H]` of `chunk` replayed with the
    /// acting weights from its stored state and groups (tests and diagnostics).
    pub fn replay_thoughts(&self, chunk: &AtocChunk) -> (Vec<f32>, Vec<f32>) {
        let batch = Padded::new(&[chunk], chunk.len, self.dims);
        let u = unroll(&self.acting, &batch, self.max_len, &self.device);
        (host(u.h), host(u.h_tilde))
    }
}

/// y_i = r_i + γ · cont · alive'_i · Q'_i(s', argmax_a Q_i(s', a)) per agent-step: `rewards`,
/// `next_alive` `[C·B·n]`, `cont [C·B]` (0 after a terminal, and after a time limit without
/// bootstrap), `q_next`, `q_next_target` `[C·B·n, A]` (online and target values at s').
pub fn td_targets(
    rewards: &[f32],
    cont: &[f32],
    next_alive: &[f32],
    q_next: &[f32],
    q_next_target: &[f32],
    gamma: f32,
    a: usize,
) -> Vec<f32> {
    let n = rewards.len() / cont.len().max(1);
    (0..rewards.len())
        .map(|r| {
            let online = &q_next[r * a..(r + 1) * a];
            let best = crate::model::argmax_first(online);
            let bootstrap = cont[r / n] * next_alive[r];
            rewards[r] + gamma * bootstrap * q_next_target[r * a + best]
        })
        .collect()
}

/// B chunks padded to C steps, time-major (`[C+1, B, …]`: row k·B + b is chunk b's step k).
struct Padded {
    b: usize,
    c: usize,
    dims: AtocDims,
    /// `[C+1, B, n, d]`, zeros past a chunk's end.
    obs: Vec<f32>,
    /// `[C+1, B, n]` 1/0.
    alive: Vec<f32>,
    /// `[(C+1)·B]` the stored groups, none past a chunk's end.
    groups: Vec<Vec<Group>>,
    /// `[C, B, n]`.
    actions: Vec<i64>,
    /// `[C, B, n]`.
    rewards: Vec<f32>,
    /// `[C, B]` 1 where step k is in chunk b.
    valid: Vec<f32>,
    /// `[C, B]`.
    terminated: Vec<f32>,
    /// `[C, B]`.
    truncated: Vec<f32>,
    /// `[B, n, H]` the stored thought states.
    start: Vec<f32>,
}

impl Padded {
    fn new(chunks: &[&AtocChunk], c: usize, dims: AtocDims) -> Self {
        let (b, n, d) = (chunks.len(), dims.n_agents, dims.obs_dim);
        let c = chunks.iter().map(|ch| ch.len).max().unwrap_or(0).max(c);
        let mut p = Self {
            b,
            c,
            dims,
            obs: vec![0.0; (c + 1) * b * n * d],
            alive: vec![0.0; (c + 1) * b * n],
            groups: vec![Vec::new(); (c + 1) * b],
            actions: vec![0; c * b * n],
            rewards: vec![0.0; c * b * n],
            valid: vec![0.0; c * b],
            terminated: vec![0.0; c * b],
            truncated: vec![0.0; c * b],
            start: Vec::with_capacity(b * n * dims.thought),
        };
        for (j, ch) in chunks.iter().enumerate() {
            p.start.extend_from_slice(&ch.start);
            for k in 0..=ch.len {
                let row = k * b + j;
                p.obs[row * n * d..(row + 1) * n * d]
                    .copy_from_slice(&ch.obs[k * n * d..(k + 1) * n * d]);
                for i in 0..n {
                    p.alive[row * n + i] = f32::from(ch.alive[k * n + i]);
                }
                p.groups[row] = ch.groups(k);
                if k < ch.len {
                    for i in 0..n {
                        p.actions[row * n + i] = i64::from(ch.actions[k * n + i]);
                        p.rewards[row * n + i] = ch.rewards[k * n + i];
                    }
                    p.valid[row] = 1.0;
                    p.terminated[row] = f32::from(ch.terminated[k]);
                    p.truncated[row] = f32::from(ch.truncated[k]);
                }
            }
        }
        p
    }

    /// `[C, B]`: 1 where the target bootstraps from s'.
    fn continues(&self, bootstrap_truncation: bool) -> Vec<f32> {
        (0..self.c * self.b)
            .map(|r| {
                let stop =
                    self.terminated[r] > 0.0 || (self.truncated[r] > 0.0 && !bootstrap_truncation);
                if stop { 0.0 } else { 1.0 }
            })
            .collect()
    }

    /// `[C, B, n]`: 1 at the agent-steps the loss counts (in the chunk, agent alive).
    fn loss_mask(&self) -> Vec<f32> {
        let n = self.dims.n_agents;
        (0..self.c * self.b * n)
            .map(|r| self.valid[r / n] * self.alive[r])
            .collect()
    }
}

/// The network over a padded batch.
struct Unrolled {
    /// `[(C+1)·B, n, H]`.
    h: Tensor<3>,
    /// `[(C+1)·B, n, H]`.
    h_tilde: Tensor<3>,
    /// `[(C+1)·B, n, A]`.
    q: Tensor<3>,
}

/// The thought recurrence from the stored states over the C+1 observations, then the channel
/// and the Q head over all steps at once (h̃ does not feed back into the thought).
fn unroll(net: &AtocNet, p: &Padded, max_len: usize, dev: &Device) -> Unrolled {
    let AtocDims {
        n_agents: n,
        obs_dim: d,
        thought: hw,
        ..
    } = p.dims;
    let mut state = floats(&p.start, [p.b, n, hw], dev);
    let mut hs = Vec::with_capacity(p.c + 1);
    for k in 0..=p.c {
        let obs = floats(
            &p.obs[k * p.b * n * d..(k + 1) * p.b * n * d],
            [p.b, n, d],
            dev,
        );
        state = net.thought(obs, state);
        hs.push(state.clone());
    }
    let h = Tensor::cat(hs, 0);
    let slots = group_slots(&p.groups, n, max_len, dev);
    let h_tilde = net.integrate(h.clone(), &slots);
    let q = net.q(h.clone(), h_tilde.clone());
    Unrolled { h, h_tilde, q }
}

fn floats<const D: usize>(v: &[f32], shape: [usize; D], dev: &Device) -> Tensor<D> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), dev)
}

fn ints<const D: usize>(v: &[i64], shape: [usize; D], dev: &Device) -> Tensor<D, Int> {
    Tensor::from_data(TensorData::new(v.to_vec(), shape), dev)
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    crate::model::to_vec(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baseline::atoc_act::Proximity;
    use crate::env::SwitchConfig;
    use rand::SeedableRng;

    fn smoke() -> EnvConfig {
        EnvConfig::Switch(SwitchConfig {
            n_agents: 2,
            horizon: 20,
            ..SwitchConfig::default()
        })
    }

    fn settings() -> AtocSettings {
        AtocSettings {
            thought: 8,
            chunk_len: 4,
            batch_size: 4,
            group_every: 3,
            // Everyone initiates at first (p ≈ 0.5 > 0): groups at every decision.
            threshold: 0.0,
            ..AtocSettings::default()
        }
    }

    #[test]
    fn td_targets_bootstrap_per_agent_from_the_target_at_the_online_argmax() {
        // C·B = 2 steps of n = 2 agents, A = 3 moves.
        let rewards = [1.0, 0.0, 0.0, 5.0];
        let cont = [1.0, 0.0]; // step 1 is a terminal
        let next_alive = [1.0, 0.0, 1.0, 1.0]; // agent 1 was done after step 0
        let q_next = [0.0, 2.0, 1.0, 9.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 3.0];
        let q_next_target = [10.0, 4.0, 7.0, 8.0, 8.0, 8.0, 1.0, 1.0, 1.0, 2.0, 2.0, 2.0];
        let y = td_targets(
            &rewards,
            &cont,
            &next_alive,
            &q_next,
            &q_next_target,
            0.5,
            3,
        );
        // Agent 0 at step 0: argmax online = 1, target there 4: 1 + 0.5·4 = 3 (not the
        // target's own max 10). Agent 1: done at s', no bootstrap. Step 1: terminal.
        assert_eq!(y, vec![3.0, 0.0, 0.0, 5.0]);
    }

    /// Acting's thoughts and integrated thoughts are what the update replays from the chunk's
    /// stored state and groups, across a decision boundary and a chunk boundary.
    #[test]
    fn a_stored_chunk_replays_actings_thoughts_and_groups() {
        let env = smoke();
        let s = settings();
        let dims = AtocDims::of(&env.info(), s.thought);
        let rule = GroupRule::new(&s, &env);
        assert_eq!(rule.proximity, Proximity::Anywhere);
        let learner = AtocLearner::new(dims, s, rule.max_len(2), 5);
        let mut acting = AtocActing::new(&env, &s, 2, 7, learner.policy());
        let mut seen: Vec<Vec<(Vec<f32>, Vec<f32>)>> = vec![Vec::new(); 2];
        let mut chunks = Vec::new();
        for _ in 0..10 {
            // What acting computes at this step, before it steps.
            let act = Acting {
                net: learner.policy(),
                dims,
                rule,
                device: &acting.device,
            };
            let v = act.values(&acting.h, &acting.now.groups, false);
            for (e, s) in seen.iter_mut().enumerate() {
                let r = e * 2 * 8..(e + 1) * 2 * 8;
                s.push((acting.h[r.clone()].to_vec(), v.h_tilde[r].to_vec()));
            }
            let report = acting.step(learner.policy(), ActionSelection::EpsilonGreedy(1.0));
            assert!(report.episodes.is_empty(), "the horizon is 20");
            chunks.extend(report.chunks.into_iter().map(|(_, c)| c));
        }
        // Chunks close at steps 3 and 7, slot 0 before slot 1: slot 0's are 0 and 2.
        assert_eq!(chunks.len(), 4);
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(p, q)| (p - q).abs() < 1e-5);
        for (chunk, t0) in [(&chunks[0], 0), (&chunks[2], 4)] {
            assert_eq!(chunk.len, 4);
            let grouped = (0..chunk.len).any(|k| !chunk.groups(k).is_empty());
            assert!(grouped, "the channel ran (threshold 0: everyone initiates)");
            let (h, h_tilde) = learner.replay_thoughts(chunk);
            // Steps 0..4 and 4..8 hold the decisions at t = 0, 3 and 6 (T = 3).
            for k in 0..=chunk.len {
                let r = k * 16..(k + 1) * 16;
                assert!(
                    close(&h[r.clone()], &seen[0][t0 + k].0),
                    "h at step {}",
                    t0 + k
                );
                assert!(
                    close(&h_tilde[r], &seen[0][t0 + k].1),
                    "h̃ at step {}",
                    t0 + k
                );
            }
        }
    }

    /// Acting through an exchange (an actor's bus): with every announcement heard it plays
    /// as acting in one process, opened through the exchange too; an agent not heard is in no
    /// group at that step (and stored so), back in its window's group at the next; the
    /// channel reads the thoughts that arrived.
    #[test]
    fn an_agent_not_heard_is_in_no_group_and_the_channel_reads_what_arrived() {
        let env = smoke();
        let s = settings();
        let net = AtocNet::new(AtocDims::of(&env.info(), s.thought), 2, &default_device());
        let mut local = AtocActing::new(&env, &s, 2, 9, &net);
        let mut bus = AtocActing::unopened(&env, &s, 2, 9);
        let random = ActionSelection::EpsilonGreedy(1.0);
        let all = |out: &AtocOutgoing| Ok::<_, ()>(out.all_arrive());
        assert_eq!(bus.msg_dim(), 2 * (8 + 3));
        for _ in 0..4 {
            let a = local.step(&net, random);
            let b = bus.step_with(&net, random, all).unwrap();
            assert_eq!(a.chunks, b.chunks);
            assert_eq!((&local.now, &local.h), (&bus.now, &bus.h));
        }
        assert!(bus.observe().1.iter().all(|&x| x), "everyone still acts");
        let both = vec![
            Group {
                members: vec![0, 1],
            },
            Group {
                members: vec![1, 0],
            },
        ];
        assert_eq!(bus.now.groups, vec![both.clone(), both.clone()]);
        // Step 4 (t = 5 next, not a decision): row 0's agent 1 is not heard; row 1's agent 0
        // arrives altered.
        let (hw, len) = (8, announcement_len(8));
        let mut sent = None;
        bus.step_with(&net, random, |out| {
            let mut heard = out.all_arrive();
            heard.arrived[1] = false;
            heard.rows[2 * 2 * len] += 1.0; // row 1, agent 0, part A, h[0]
            sent = Some(out.clone());
            Ok::<_, ()>(heard)
        })
        .unwrap();
        let sent = sent.unwrap();
        assert_eq!(bus.now.groups[0], vec![Group { members: vec![0] }]);
        assert_eq!(bus.now.groups[1], both, "row 1 heard everyone");
        assert_eq!(
            bus.window[0], both,
            "the window keeps the decision's groups"
        );
        assert_eq!(&bus.h_in[hw..2 * hw], &bus.h[hw..2 * hw], "its own thought");
        assert_eq!(
            bus.h_in[2 * hw],
            sent.rows[2 * 2 * len] + 1.0,
            "what arrived"
        );
        assert_ne!(bus.h_in[2 * hw], bus.h[2 * hw]);
        // Steps 5–7, all heard: agent 1 is back at once; the chunk stored the step without it.
        let mut chunks = Vec::new();
        for _ in 0..3 {
            let r = bus.step_with(&net, random, all).unwrap();
            if bus.t[0] == 6 {
                assert_eq!(bus.now.groups[0], both);
            }
            chunks.extend(r.chunks.into_iter().filter(|(e, _)| *e == 0));
        }
        let (_, chunk) = &chunks[0];
        assert_eq!(chunk.len, 4);
        assert_eq!(chunk.groups(0), both);
        assert_eq!(chunk.groups(1), vec![Group { members: vec![0] }]);
        assert_eq!(chunk.groups(2), both);
    }

    /// An ended episode's initiators become labelled thoughts, min–max normalised over its
    /// queue, and its listening is counted over its steps.
    #[test]
    fn an_ended_episode_labels_its_queue_and_reports_its_listening() {
        let env = smoke();
        let s = settings();
        let net = AtocNet::new(AtocDims::of(&env.info(), s.thought), 2, &default_device());
        let mut acting = AtocActing::new(&env, &s, 2, 3, &net);
        let mut report = AtocActReport::default();
        // Horizon 20 and ε = 1: both episodes end by step 20.
        while report.episodes.len() < 2 {
            let r = acting.step(&net, ActionSelection::EpsilonGreedy(1.0));
            report.episodes.extend(r.episodes);
        }
        let stats = acting.take_stats();
        // Threshold 0: every alive agent initiates at t = 0, 3, …, 18.
        assert_eq!(stats.initiator_rate(), 1.0);
        assert!(stats.initiators >= 2 * 2 && report.labelled().count() as u64 == stats.initiators);
        assert!(
            report
                .labelled()
                .all(|(h, y)| h.len() == 8 && (0.0..=1.0).contains(y))
        );
        let (lo, hi) = report
            .labelled()
            .fold((1.0f32, 0.0f32), |(lo, hi), (_, y)| {
                (lo.min(*y), hi.max(*y))
            });
        assert_eq!((lo, hi), (0.0, 1.0), "each queue spans [0, 1]");
        for ep in &report.episodes {
            assert!(
                ep.listened_pairs > 0 && ep.listened_pairs <= ep.alive_pairs,
                "{ep:?}"
            );
        }
        assert_eq!(acting.take_stats(), AtocActStats::default(), "taken");
    }

    /// Repeated updates with one labelled thought move p towards its label.
    #[test]
    fn the_attention_loss_moves_p_toward_its_label() {
        let env = smoke();
        let s = AtocSettings {
            attention_lr: 1e-2,
            ..settings()
        };
        let dims = AtocDims::of(&env.info(), s.thought);
        let mut learner = AtocLearner::new(dims, s, 2, 3);
        let mut acting = AtocActing::new(&env, &s, 1, 1, learner.policy());
        let mut chunks = Vec::new();
        while chunks.is_empty() {
            chunks.extend(
                acting
                    .step(learner.policy(), ActionSelection::EpsilonGreedy(1.0))
                    .chunks
                    .into_iter()
                    .map(|(_, c)| c),
            );
        }
        let h: Vec<f32> = (0..8).map(|k| (k as f32 - 3.5) / 4.0).collect();
        let p = |l: &AtocLearner| {
            host(
                l.policy()
                    .attention(floats(&h, [1, 1, 8], &default_device())),
            )[0]
        };
        let before = p(&learner);
        let refs: Vec<&AtocChunk> = chunks.iter().collect();
        for _ in 0..20 {
            let stats = learner.update(&refs, Some((&h, &[1.0])));
            assert!(stats.applied && stats.attention_bce.is_some());
        }
        let after = p(&learner);
        assert!(after > before + 0.05, "{before} → {after}");
        for _ in 0..40 {
            learner.update(&refs, Some((&h, &[0.0])));
        }
        assert!(p(&learner) < after - 0.05);
    }

    /// The TD loss falls on a repeated batch, and the attention unit is left alone without
    /// labels.
    #[test]
    fn updates_fit_a_fixed_batch_and_leave_the_attention_unit_alone() {
        let env = smoke();
        let s = AtocSettings {
            lr: 3e-3,
            ..settings()
        };
        let dims = AtocDims::of(&env.info(), s.thought);
        let mut learner = AtocLearner::new(dims, s, 2, 3);
        let mut acting = AtocActing::new(&env, &s, 2, 4, learner.policy());
        let mut chunks = Vec::new();
        for _ in 0..40 {
            chunks.extend(
                acting
                    .step(learner.policy(), ActionSelection::EpsilonGreedy(1.0))
                    .chunks
                    .into_iter()
                    .map(|(_, c)| c),
            );
        }
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let refs: Vec<&AtocChunk> = (0..8)
            .map(|_| &chunks[rng.random_range(0..chunks.len())])
            .collect();
        let h = vec![0.3f32; 8];
        let p0 = host(
            learner
                .policy()
                .attention(floats(&h, [1, 1, 8], &default_device())),
        );
        let first = learner.update(&refs, None);
        let mut last = first;
        for _ in 0..60 {
            last = learner.update(&refs, None);
        }
        assert!(first.applied && last.applied);
        assert!(
            last.td_loss < first.td_loss,
            "{} → {}",
            first.td_loss,
            last.td_loss
        );
        let p1 = host(
            learner
                .policy()
                .attention(floats(&h, [1, 1, 8], &default_device())),
        );
        assert_eq!(p0, p1, "no labels: the attention unit did not move");
    }

    /// A learner restored from another's state continues exactly as the original (online and
    /// target weights, both Adams), and a state that does not fit changes nothing.
    #[test]
    fn a_restored_learner_continues_as_the_original() {
        let env = smoke();
        let s = settings();
        let dims = AtocDims::of(&env.info(), s.thought);
        let mut original = AtocLearner::new(dims, s, 2, 3);
        let mut acting = AtocActing::new(&env, &s, 2, 4, original.policy());
        let mut chunks = Vec::new();
        for _ in 0..20 {
            chunks.extend(
                acting
                    .step(original.policy(), ActionSelection::EpsilonGreedy(1.0))
                    .chunks
                    .into_iter()
                    .map(|(_, c)| c),
            );
        }
        let refs: Vec<&AtocChunk> = chunks.iter().take(4).collect();
        let labels = (vec![0.3f32; 8], vec![1.0f32]);
        let attention = Some((labels.0.as_slice(), labels.1.as_slice()));
        original.update(&refs, attention);
        let state = original.state_bytes().unwrap();
        let mut restored = AtocLearner::new(dims, s, 2, 77);
        restored.load_state(&state).unwrap();
        let all = |l: &AtocLearner| (l.params.clone(), l.target_params.clone());
        assert_eq!(all(&restored), all(&original));
        original.update(&refs, attention);
        restored.update(&refs, attention);
        assert_eq!(all(&restored), all(&original));
        assert_eq!(
            host_values(restored.policy()),
            host_values(original.policy())
        );
        // A cut state: refused, nothing changed.
        let before = all(&restored);
        assert!(restored.load_state(&state[..state.len() - 9]).is_err());
        assert_eq!(all(&restored), before);
    }
}
