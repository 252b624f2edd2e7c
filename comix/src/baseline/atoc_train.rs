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
    Acting, GroupRule, Regrouped, agent_cells, delta_q, listening, shared_group,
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
    /// Its totals.
    pub summary: EpisodeSummary,
    /// Ordered pairs of alive agents in a common group, summed over its steps.
    pub listened_pairs: u64,
    /// Ordered pairs of distinct alive agents, summed over its steps.
    pub alive_pairs: u64,
}

/// One acting step of all E envs.
#[derive(Clone, Debug, Default)]
pub struct AtocActReport {
    /// Chunks closed at this step.
    pub chunks: Vec<AtocChunk>,
    /// Episodes that ended.
    pub episodes: Vec<AtocEpisode>,
    /// The ended episodes' queues as labelled thoughts `(h [H], ΔQ̂)`.
    pub labelled: Vec<(Vec<f32>, f32)>,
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
    /// The groups in force at the current step, and the rows that decided there.
    now: Regrouped,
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
}

impl AtocActing {
    /// `n_envs` envs of `env` (slot e seeded as [`crate::env::VecEnv`] seeds it), their first
    /// thoughts and groups from `net`.
    pub fn new(
        env: &EnvConfig,
        settings: &AtocSettings,
        n_envs: usize,
        seed: u64,
        net: &AtocNet,
    ) -> Self {
        let dims = AtocDims::of(&env.info(), settings.thought);
        let (n, d, h) = (dims.n_agents, dims.obs_dim, dims.thought);
        let mut acting = Self {
            envs: make_envs(env, n_envs, seed),
            dims,
            rule: GroupRule::new(settings, env),
            device: default_device(),
            before: vec![0.0; n_envs * n * h],
            h: vec![0.0; n_envs * n * h],
            now: Regrouped {
                groups: vec![Vec::new(); n_envs],
                decided: vec![false; n_envs],
            },
            t: vec![0; n_envs],
            builders: (0..n_envs)
                .map(|_| AtocChunkBuilder::new(settings.chunk_len, n, d, h))
                .collect(),
            queues: vec![Vec::new(); n_envs],
            pairs: vec![(0, 0); n_envs],
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xA70C_AC75),
            force: settings.force_initiate,
            stats: AtocActStats::default(),
        };
        acting.start_episodes(net, &(0..n_envs).collect::<Vec<_>>());
        acting
    }

    /// E.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// The attention figures since the last call.
    pub fn take_stats(&mut self) -> AtocActStats {
        std::mem::take(&mut self.stats)
    }

    /// One step of every env with `net`'s moves chosen by `how` (ε-greedy on Q).
    pub fn step(&mut self, net: &AtocNet, how: ActionSelection) -> AtocActReport {
        let AtocDims {
            n_agents: n,
            obs_dim: d,
            n_actions: a,
            thought: hw,
        } = self.dims;
        let e_count = self.envs.len();
        let device = self.device.clone();
        let act = Acting {
            net,
            dims: self.dims,
            rule: self.rule,
            device: &device,
        };
        // 1. Q over the groups in force; at the rows that decided, ΔQ into the queue.
        let decided = self.now.decided.iter().any(|&x| x);
        let v = act.values(&self.h, &self.now.groups, decided);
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
        // 3. The next thought and the groups acting will use there (stored for s').
        let h_next = act.think(&next_obs, &self.h);
        let t_next: Vec<usize> = self.t.iter().map(|&t| t + 1).collect();
        let cells: Vec<_> = self.envs.iter().map(agent_cells).collect();
        let forced = self.draw_forced(&t_next);
        let next = act.regroup(
            &h_next,
            &next_alive,
            &cells,
            &t_next,
            &self.now.groups,
            forced.as_deref(),
        );
        // 4. Each slot's step into its chunk.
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
                next_groups: &next.groups[e],
                terminated: terminated[e],
                truncated: truncated[e],
            };
            report.chunks.extend(self.builders[e].push(&step));
        }
        // 5. Advance; an ended episode turns its queue into labels and its env starts again.
        self.before = std::mem::replace(&mut self.h, h_next);
        self.now = next;
        self.t = t_next;
        let ended: Vec<usize> = (0..e_count)
            .filter(|&e| terminated[e] || truncated[e])
            .collect();
        for &e in &ended {
            let (listened_pairs, alive_pairs) = std::mem::take(&mut self.pairs[e]);
            report.episodes.push(AtocEpisode {
                summary: self.envs[e].episode_summary(),
                listened_pairs,
                alive_pairs,
            });
            let queue = std::mem::take(&mut self.queues[e]);
            let dq: Vec<f32> = queue.iter().map(|(_, q)| *q).collect();
            let labels = attention_labels(&dq);
            report
                .labelled
                .extend(queue.into_iter().map(|(h, _)| h).zip(labels));
            self.envs[e].reset(None);
        }
        if !ended.is_empty() {
            self.start_episodes(net, &ended);
        }
        report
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

    /// The first thought (from zeros) and groups (a decision, t = 0) of slots `rows`.
    fn start_episodes(&mut self, net: &AtocNet, rows: &[usize]) {
        let (n, d, hw) = (self.dims.n_agents, self.dims.obs_dim, self.dims.thought);
        let device = self.device.clone();
        let act = Acting {
            net,
            dims: self.dims,
            rule: self.rule,
            device: &device,
        };
        let mut obs = Vec::with_capacity(rows.len() * n * d);
        let mut alive = Vec::with_capacity(rows.len() * n);
        for &e in rows {
            obs.extend_from_slice(self.envs[e].obs());
            alive.extend(self.envs[e].done().iter().map(|&x| !x));
        }
        let h = act.think(&obs, &vec![0.0; rows.len() * n * hw]);
        let cells: Vec<_> = rows.iter().map(|&e| agent_cells(&self.envs[e])).collect();
        let (none, t0) = (vec![Vec::new(); rows.len()], vec![0; rows.len()]);
        let forced = self.draw_forced(&t0);
        let g = act.regroup(&h, &alive, &cells, &t0, &none, forced.as_deref());
        for (k, &e) in rows.iter().enumerate() {
            let (src, dst) = (k * n * hw..(k + 1) * n * hw, e * n * hw..(e + 1) * n * hw);
            self.h[dst.clone()].copy_from_slice(&h[src]);
            self.before[dst].iter_mut().for_each(|x| *x = 0.0);
            self.now.groups[e] = g.groups[k].clone();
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
            chunks.extend(report.chunks);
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
            report.labelled.extend(r.labelled);
        }
        let stats = acting.take_stats();
        // Threshold 0: every alive agent initiates at t = 0, 3, …, 18.
        assert_eq!(stats.initiator_rate(), 1.0);
        assert!(stats.initiators >= 2 * 2 && report.labelled.len() as u64 == stats.initiators);
        assert!(
            report
                .labelled
                .iter()
                .all(|(h, y)| h.len() == 8 && (0.0..=1.0).contains(y))
        );
        let (lo, hi) = report
            .labelled
            .iter()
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
                    .chunks,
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
                    .chunks,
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
                    .chunks,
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
