//! The acting loop of one process, pure (pymarl's "runner"): steps a [`VecEnv`] with the CoMix
//! [`Policy`], cuts the stream into replay [`Chunk`]s and reports finished episodes.
//!
//! One [`Runner::step`] is one environment step of all E instances:
//! 1. every agent runs phase 1 (features, GRU, Q_self, greedy action, outgoing message);
//! 2. every agent hears the messages of its alive peers (single process: all arrive);
//! 3. phase 2 (Coordinator → mask → intents → Q) and exploration pick the actions;
//! 4. the envs step; each instance's [`ChunkBuilder`] takes the transition.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::config::{Config, CoordSampling};
use crate::env::{EnvConfig, EpisodeSummary, VecEnv};
use crate::explore::{ActionSelection, STAY, select_actions};
use crate::model::{Policy, RecurrentState, SelfStep};
use crate::replay::{Chunk, ChunkBuilder, StepRecord};

/// An episode that ended, with the coordination it used.
#[derive(Clone, Debug, PartialEq)]
pub struct FinishedEpisode {
    /// Env instance (row of the [`VecEnv`]) the episode ran in.
    pub env_slot: usize,
    /// Its length, returns and outcome.
    pub summary: EpisodeSummary,
    /// Σ over steps of listened pairs (i listens to j, both alive, i ≠ j).
    pub listened_pairs: u64,
    /// Σ over steps of alive ordered pairs (i ≠ j).
    pub alive_pairs: u64,
}

/// What one call of [`Runner::step`] produced.
#[derive(Debug, Default)]
pub struct StepReport {
    /// Completed chunks with the env slot they came from.
    pub chunks: Vec<(usize, Chunk)>,
    /// Episodes that ended in this step.
    pub finished: Vec<FinishedEpisode>,
}

/// E environment instances, their agents' recurrent state, chunk builders and RNG.
pub struct Runner {
    /// The E environment instances.
    pub venv: VecEnv,
    state: RecurrentState,
    builders: Vec<ChunkBuilder>,
    rng: Xoshiro256PlusPlus,
    collect: bool,
    n: usize,
    n_actions: usize,
    listened: Vec<u64>,
    alive_pairs: Vec<u64>,
    /// Buffers reused every step.
    present: Vec<bool>,
    actions: Vec<usize>,
    gumbel: Vec<f32>,
    alive_before: Vec<bool>,
    obs_before: Vec<f32>,
    hidden_before: Vec<f32>,
}

impl Runner {
    /// `collect = false` skips chunk building (evaluation).
    pub fn new(
        env: &EnvConfig,
        n_envs: usize,
        seed: u64,
        policy: &Policy,
        train_chunk: Option<(usize, bool)>,
    ) -> Self {
        let mut venv = VecEnv::new(env, n_envs, seed);
        venv.reset_all();
        let info = venv.info();
        let n = info.n_agents;
        let hidden_len = policy.hidden_len();
        let (chunk_len, store) = train_chunk.unwrap_or((1, false));
        let builders = (0..n_envs)
            .map(|_| {
                ChunkBuilder::new(
                    chunk_len,
                    n,
                    info.obs_dim,
                    policy.msg_dim(),
                    hidden_len,
                    store,
                )
            })
            .collect();
        Self {
            venv,
            state: RecurrentState::zeros(n_envs, n, hidden_len),
            builders,
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x5eed_ac70),
            collect: train_chunk.is_some(),
            n,
            n_actions: info.n_actions,
            listened: vec![0; n_envs],
            alive_pairs: vec![0; n_envs],
            present: vec![false; n_envs * n * n],
            actions: vec![STAY; n_envs * n],
            gumbel: vec![0.0; n_envs * n * n * 2],
            alive_before: vec![true; n_envs * n],
            obs_before: vec![0.0; n_envs * n * info.obs_dim],
            hidden_before: Vec::new(),
        }
    }

    /// A runner for training: chunks of `cfg.train.replay.chunk_len`, stored state per config.
    pub fn for_training(cfg: &Config, policy: &Policy, seed: u64) -> Self {
        Self::new(
            &cfg.env,
            cfg.train.n_envs,
            seed,
            policy,
            Some((cfg.train.replay.chunk_len, cfg.train.replay.stored_state)),
        )
    }

    /// E: environment instances stepped together.
    pub fn n_envs(&self) -> usize {
        self.venv.n_envs()
    }

    /// Step every instance once, every alive peer's message arriving (one process).
    /// `sampling` picks how the Coordinator decides (Gumbel while training, argmax in evaluation).
    pub fn step(
        &mut self,
        policy: &Policy,
        how: ActionSelection,
        sampling: CoordSampling,
    ) -> StepReport {
        let own = self.begin_step(policy);
        let (n, e_count) = (self.n, self.venv.n_envs());
        // Every alive peer's message arrives in a single process. // [E, n(receiver), n(sender)]
        let mut present = std::mem::take(&mut self.present);
        for e in 0..e_count {
            fill_present(
                &self.alive_before[e * n..(e + 1) * n],
                n,
                &mut present[e * n * n..(e + 1) * n * n],
            );
        }
        let report = self.finish_step(policy, &own, own.messages(), &present, how, sampling);
        self.present = present;
        report
    }

    /// Phase 1 of a step for every agent: features, GRU, Q_self, greedy action, outgoing
    /// message (`[E, n, P]` in the result). The caller delivers the messages (in one process
    /// directly, in an actor over the bus) and then calls [`Runner::finish_step`].
    pub fn begin_step(&mut self, policy: &Policy) -> SelfStep {
        for (a, &v) in self.alive_before.iter_mut().zip(self.venv.alive()) {
            *a = v > 0.5;
        }
        self.obs_before.copy_from_slice(self.venv.obs());
        if self.collect {
            self.hidden_before.clear();
            self.hidden_before.extend_from_slice(self.state.as_slice());
        }
        policy.self_step(&self.obs_before, &mut self.state)
    }

    /// Alive flags `[E, n]` before the step in progress.
    pub fn alive_before(&self) -> &[bool] {
        &self.alive_before
    }

    /// Phase 2 and the env step: with the `messages [E, n, P]` that arrived and `present
    /// [E, n, n]` (receiver i heard sender j, both alive, i ≠ j), run the Coordinator, pick
    /// actions, step the envs and cut chunks.
    pub fn finish_step(
        &mut self,
        policy: &Policy,
        own: &SelfStep,
        messages: &[f32],
        present: &[bool],
        how: ActionSelection,
        sampling: CoordSampling,
    ) -> StepReport {
        let n = self.n;
        let e_count = self.venv.n_envs();
        let d = self.obs_before.len() / (e_count * n);

        // Phase 2: Coordinator (hard Gumbel-softmax or argmax), intents, Q.
        let noise = match sampling {
            CoordSampling::Gumbel => {
                for g in self.gumbel.iter_mut() {
                    let u: f32 = self.rng.random_range(f32::EPSILON..1.0);
                    *g = -(-u.ln()).ln();
                }
                Some(self.gumbel.as_slice())
            }
            CoordSampling::Argmax => None,
        };
        let acted = policy.coordinate(own, messages, present, &mut self.state, noise);

        select_actions(
            acted.q(),
            self.n_actions,
            n,
            &self.alive_before,
            how,
            &mut self.rng,
            &mut self.actions,
        );
        self.venv.step(&self.actions);

        let mut report = StepReport::default();
        let listen = acted.listen();
        let hidden_len = policy.hidden_len();
        let p = policy.msg_dim();
        for e in 0..e_count {
            let alive = &self.alive_before[e * n..(e + 1) * n];
            let alive_count = alive.iter().filter(|&&a| a).count() as u64;
            self.alive_pairs[e] += alive_count * alive_count.saturating_sub(1);
            self.listened[e] += listen[e * n * n..(e + 1) * n * n]
                .iter()
                .filter(|&&l| l)
                .count() as u64;
            if self.collect {
                let record = StepRecord {
                    obs: &self.obs_before[e * n * d..(e + 1) * n * d],
                    alive,
                    hidden: &self.hidden_before[e * n * hidden_len..(e + 1) * n * hidden_len],
                    messages: &messages[e * n * p..(e + 1) * n * p],
                    listen: &listen[e * n * n..(e + 1) * n * n],
                    heard: &present[e * n * n..(e + 1) * n * n],
                    actions: &self.actions[e * n..(e + 1) * n],
                    rewards: &self.venv.rewards()[e * n..(e + 1) * n],
                    next_obs: &self.venv.final_obs()[e * n * d..(e + 1) * n * d],
                    next_done: &self.venv.done()[e * n..(e + 1) * n],
                    terminated: self.venv.terminated()[e],
                    truncated: self.venv.truncated()[e],
                };
                if let Some(chunk) = self.builders[e].push(&record) {
                    report.chunks.push((e, chunk));
                }
            }
            if let Some(summary) = self.venv.ended()[e].clone() {
                report.finished.push(FinishedEpisode {
                    env_slot: e,
                    summary,
                    listened_pairs: self.listened[e],
                    alive_pairs: self.alive_pairs[e],
                });
                self.listened[e] = 0;
                self.alive_pairs[e] = 0;
                self.state.reset_row(e);
            }
        }
        report
    }

    /// Drop every open chunk (an actor restart: a new epoch never splices onto the old one).
    pub fn discard_open_chunks(&mut self) {
        for b in &mut self.builders {
            b.discard();
        }
    }
}

/// Who heard whom when the intents travel over the bus (the actor's step, ARCHITECTURE.md
/// "glossary": receiver i *heard* sender j when i ≠ j, both are alive and j's intent of the
/// step arrived before the deadline). `own [E, n, P]` are the step's own messages, `alive
/// [E, n]`, `arrived [n]` the senders whose intent came; `table [E, n, P]` gets every agent's
/// row of `own` (the agents of a row are hosted together) and `present [E, n, n]` the heard
/// matrix. Returns, per env row, the alive pairs whose intent did not arrive.
pub fn heard_over_bus(
    own: &[f32],
    alive: &[bool],
    arrived: &[bool],
    table: &mut [f32],
    present: &mut [bool],
) -> Vec<u64> {
    let n = arrived.len();
    let e_count = alive.len() / n;
    let p = own.len() / alive.len().max(1);
    let mut missing = vec![0u64; e_count];
    for e in 0..e_count {
        for i in 0..n {
            let row = (e * n + i) * p;
            table[row..row + p].copy_from_slice(&own[row..row + p]);
            for j in 0..n {
                let pair = i != j && alive[e * n + i] && alive[e * n + j];
                present[(e * n + i) * n + j] = pair && arrived[j];
                if pair && !arrived[j] {
                    missing[e] += 1;
                }
            }
        }
    }
    missing
}

/// Who hears whom when every alive peer's message arrives: `present[i·n + j]` = i ≠ j and both
/// alive. `alive` is `[n]`, `present` [n, n].
pub fn fill_present(alive: &[bool], n: usize, present: &mut [bool]) {
    for i in 0..n {
        for j in 0..n {
            present[i * n + j] = i != j && alive[i] && alive[j];
        }
    }
}
