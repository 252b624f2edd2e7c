//! The IC3Net baseline's acting side in an actor (docs/design.md "IC3Net through the
//! cluster"): on-policy, so the actor plays one whole episode in each of its env rows with one
//! weights version, sends the batch ([`proto::EpisodeBatch`]) and waits for the next version.
//! At every step each agent's message — its LSTM state h_j, sent only where its gate of the
//! step before is on (a silent agent sends nothing) — travels over the bus as that agent's
//! [`proto::Intent`] (the rows; no greedy action, so 0), and each receiver's communication
//! input is built from what arrived in time ([`comix::baseline::ic3net_train::Delivered`]).

use std::time::{Duration, Instant};

use comix::baseline::ic3net::{Ic3Dims, Ic3Net};
use comix::baseline::ic3net_train::{Delivered, Ic3Acting, Rollout, make_envs, sampler};
use comix::config::Config;
use comix::env::{AnyEnv, MultiAgentEnv};
use comix::model::default_device;
use comix::runner::FinishedEpisode;
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::Error;
use crate::agent::{Agent, Inbox, StepId};

/// What one step of the IC3Net side produced.
#[derive(Default)]
pub struct Ic3Report {
    /// Episodes that ended at this step.
    pub finished: Vec<FinishedEpisode>,
    /// The batch, when its last episode ended at this step.
    pub batch: Option<Rollout>,
    /// Alive ordered pairs, per env row, whose message did not arrive (a talking sender only).
    pub missing: Vec<u64>,
    /// Env steps taken (the env rows whose episode still ran).
    pub env_steps: u64,
}

/// IC3Net acting in one actor: the network of the version acting, the env rows and the batch
/// being played.
pub struct Ic3Side {
    net: Ic3Net,
    dims: Ic3Dims,
    envs: Vec<AnyEnv>,
    acting: Ic3Acting,
    rng: Xoshiro256PlusPlus,
    /// `[E, n, H]` the rows that arrived; `[E, n, n]` who heard whom.
    table: Vec<f32>,
    mask: Vec<bool>,
    /// The version the running batch is acted with, once its first step is taken.
    batch_version: Option<u64>,
    /// The version of the batch sent last and when: the actor waits for a newer one.
    sent: Option<(u64, Instant)>,
}

impl Ic3Side {
    /// `n_envs` env rows of the run's env seeded from `seed`, the network from `record`.
    pub fn new(cfg: &Config, record: &[u8], n_envs: usize, seed: u64) -> Result<Self, Error> {
        let ic = &cfg.ic3net;
        let dims = Ic3Dims::of(&cfg.env.info(), ic.hidden, ic.comm_passes);
        let net = Ic3Net::from_bytes(dims, record, &default_device())?;
        let (n, h) = (dims.n_agents, dims.hidden);
        Ok(Self {
            net,
            dims,
            envs: make_envs(&cfg.env, n_envs, seed),
            acting: Ic3Acting::new(dims, ic, n_envs),
            rng: sampler(seed),
            table: vec![0.0; n_envs * n * h],
            mask: vec![false; n_envs * n * n],
            batch_version: None,
            sent: None,
        })
    }

    /// E.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// The length of one message (H).
    pub fn msg_dim(&self) -> usize {
        self.dims.hidden
    }

    /// Load weights of a newer version. A batch begun with older weights is dropped (its
    /// gradient would not be the new weights'): its envs start new episodes.
    pub fn load(&mut self, record: &[u8]) -> Result<(), comix::Error> {
        self.net = Ic3Net::from_bytes(self.dims, record, &default_device())?;
        if self.batch_version.take().is_some() {
            self.restart_batch();
        }
        Ok(())
    }

    /// Drop the running batch (a rejoin, or newer weights mid-batch).
    pub fn restart_batch(&mut self) {
        for env in &mut self.envs {
            env.reset(None);
        }
        self.acting.finish();
        self.batch_version = None;
    }

    /// Whether the batch of `version` was sent and the actor waits for newer weights: until
    /// `wait` has passed, then it plays another batch of the same version (the learner takes
    /// episodes of its current version until it has `train.n_envs`).
    pub fn waiting(&self, version: u64, wait: Duration) -> bool {
        self.sent
            .is_some_and(|(v, at)| v >= version && at.elapsed() < wait)
    }

    /// One step of every env row: the agents' messages out over the bus, the peers' in under
    /// the deadline, then the network and the envs.
    pub fn step(
        &mut self,
        at: StepId,
        version: u64,
        agents: &mut [Agent],
        inbox: &mut Inbox,
        deadline: Duration,
    ) -> Result<Ic3Report, Error> {
        let (e_count, n, h) = (self.envs.len(), self.dims.n_agents, self.dims.hidden);
        self.batch_version.get_or_insert(version);
        let out = self.acting.outgoing(&self.envs);
        let no_action = vec![0usize; e_count * n];
        for agent in agents.iter_mut() {
            agent.publish_intent(at, version, n, &out.h, &no_action, &out.talking)?;
        }
        let expect: Vec<bool> = (0..n)
            .map(|j| (0..e_count).any(|e| out.talking[e * n + j]))
            .collect();
        let got = inbox.collect(at, &expect, e_count, h, deadline, &mut self.table);
        let alive = self.acting.alive(&self.envs);
        let mut missing = vec![0u64; e_count];
        for e in 0..e_count {
            for i in 0..n {
                for j in 0..n {
                    let pair = i != j && alive[e * n + i] && out.talking[e * n + j];
                    self.mask[(e * n + i) * n + j] = pair && got.arrived[j];
                    missing[e] += u64::from(pair && !got.arrived[j]);
                }
            }
        }
        let before = self.acting.env_steps();
        let finished = comix::fast::serial(|| {
            self.acting.step(
                &self.net,
                &mut self.envs,
                Some(Delivered {
                    mask: &self.mask,
                    rows: &self.table,
                }),
                false,
                &mut self.rng,
            )
        });
        let env_steps = (self.acting.env_steps() - before) as u64;
        let batch = self.acting.over().then(|| {
            self.sent = self.batch_version.take().map(|v| (v, Instant::now()));
            self.acting.finish()
        });
        Ok(Ic3Report {
            finished,
            batch,
            missing,
            env_steps,
        })
    }

    /// The sizes of the network.
    pub fn dims(&self) -> Ic3Dims {
        self.dims
    }

    /// The version the batch sent last was acted with.
    pub fn sent_version(&self) -> Option<u64> {
        self.sent.map(|(v, _)| v)
    }
}
