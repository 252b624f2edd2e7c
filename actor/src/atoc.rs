//! The ATOC baseline's acting side in an actor (docs/design.md "ATOC through the cluster"):
//! off-policy as CoMix, so the actor streams chunks (with the groups they were acted with,
//! [`proto::GroupedChunk`]) at the pace CoMix's actors keep, and swaps in newer weights
//! between steps. At every step each agent announces over the bus, as its
//! [`proto::Intent`]'s rows, its next thought h_j, its attention unit's p_j where its row
//! decides next, and its cell — and, where its row's episode ended, the same of the new
//! episode's first state ([`AtocOutgoing`]). From what arrived before the step deadline the
//! agents form their groups and the channel reads the thoughts ([`AtocActing::step_with`]);
//! an agent not heard is in no group at that step.

use std::time::Duration;

use comix::baseline::atoc::{AtocDims, AtocNet};
use comix::baseline::atoc_replay::AtocChunk;
use comix::baseline::atoc_train::{AtocActing, AtocEpisode, AtocHeard, AtocOutgoing};
use comix::config::Config;
use comix::explore::ActionSelection;
use comix::model::default_device;

use crate::Error;
use crate::agent::{Agent, Inbox, StepId};

/// What one step of the ATOC side produced.
#[derive(Default)]
pub struct AtocReport {
    /// Chunks closed at this step, with their env rows.
    pub chunks: Vec<(usize, AtocChunk)>,
    /// Episodes that ended at this step, with their labelled thoughts.
    pub episodes: Vec<AtocEpisode>,
    /// Per env row: ordered pairs (receiver alive, sender announcing) whose announcement did
    /// not arrive, over this step's exchanges.
    pub missing: Vec<u64>,
}

/// ATOC acting in one actor: the network of the version acting and the env rows.
pub struct AtocSide {
    net: AtocNet,
    dims: AtocDims,
    acting: AtocActing,
    /// `[E, n, P]` what arrived at an exchange.
    table: Vec<f32>,
    /// Exchanges so far (the opening one included): the step number the announcements carry.
    exchanges: u64,
}

impl AtocSide {
    /// `n_envs` env rows of the run's env seeded from `seed`, the network from `record`.
    pub fn new(cfg: &Config, record: &[u8], n_envs: usize, seed: u64) -> Result<Self, Error> {
        let dims = AtocDims::of(&cfg.env.info(), cfg.atoc.thought);
        let net = AtocNet::from_bytes(dims, record, &default_device())?;
        let acting = AtocActing::unopened(&cfg.env, &cfg.atoc, n_envs, seed);
        let table = vec![0.0; n_envs * dims.n_agents * acting.msg_dim()];
        Ok(Self {
            net,
            dims,
            acting,
            table,
            exchanges: 0,
        })
    }

    /// E.
    pub fn n_envs(&self) -> usize {
        self.acting.n_envs()
    }

    /// The length of one agent's message for one row.
    pub fn msg_dim(&self) -> usize {
        self.acting.msg_dim()
    }

    /// The env's moves.
    pub fn n_actions(&self) -> usize {
        self.dims.n_actions
    }

    /// Load weights of a newer version (between steps; off-policy, nothing is dropped).
    pub fn load(&mut self, record: &[u8]) -> Result<(), comix::Error> {
        self.net = AtocNet::from_bytes(self.dims, record, &default_device())?;
        Ok(())
    }

    /// A rejoin: the open chunks are dropped (a new epoch never splices onto the old one).
    pub fn discard_open(&mut self) {
        self.acting.discard_open_chunks();
    }

    /// One step of every env row with moves chosen by `how`, the agents' announcements out
    /// over the bus and the peers' in under the deadline.
    pub fn step(
        &mut self,
        at: StepId,
        version: u64,
        how: ActionSelection,
        agents: &mut [Agent],
        inbox: &mut Inbox,
        deadline: Duration,
    ) -> Result<AtocReport, Error> {
        let (e_count, n, p) = (self.n_envs(), self.dims.n_agents, self.msg_dim());
        let mut missing = vec![0u64; e_count];
        let (table, exchanges) = (&mut self.table, &mut self.exchanges);
        let exchange = |out: &AtocOutgoing| -> Result<AtocHeard, Error> {
            let at = StepId {
                step: *exchanges,
                ..at
            };
            *exchanges += 1;
            let no_action = vec![0usize; e_count * n];
            for agent in agents.iter_mut() {
                agent.publish_intent(at, version, n, &out.rows, &no_action, &out.sends)?;
            }
            let expect: Vec<bool> = (0..n)
                .map(|j| (0..e_count).any(|e| out.sends[e * n + j]))
                .collect();
            let got = inbox.collect(at, &expect, e_count, p, deadline, table);
            let arrived: Vec<bool> = (0..e_count * n)
                .map(|k| out.sends[k] && got.arrived[k % n])
                .collect();
            for (e, m) in missing.iter_mut().enumerate() {
                let row = e * n..(e + 1) * n;
                let (sends, heard) = (&out.sends[row.clone()], &arrived[row]);
                // Every other announcing agent of the row missed each unheard one.
                let announcing = sends.iter().filter(|&&s| s).count() as u64;
                let unheard = (0..n).filter(|&j| sends[j] && !heard[j]).count() as u64;
                *m += unheard * announcing.saturating_sub(1);
            }
            Ok(AtocHeard {
                rows: table.clone(),
                arrived,
            })
        };
        let report = comix::fast::serial(|| self.acting.step_with(&self.net, how, exchange))?;
        Ok(AtocReport {
            chunks: report.chunks,
            episodes: report.episodes,
            missing,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use bus::Session;
    use comix::baseline::atoc_train::AtocSettings;
    use comix::env::{EnvConfig, SwitchConfig};
    use proto::RunId;

    /// With every announcement arriving, ATOC acting through the bus — the agents'
    /// announcements published and gathered by the actor's own agents and inbox on a real
    /// Zenoh session — plays exactly as ATOC acting in one process: the same chunks (groups
    /// included), episodes and labelled thoughts, and no pair reported missing.
    #[test]
    fn acting_over_the_bus_plays_as_acting_in_one_process() {
        let cfg = Config {
            env: EnvConfig::Switch(SwitchConfig {
                n_agents: 3,
                horizon: 12,
                ..SwitchConfig::default()
            }),
            atoc: AtocSettings {
                thought: 8,
                chunk_len: 4,
                group_every: 3,
                threshold: 0.3,
                force_initiate: 0.3,
                ..AtocSettings::default()
            },
            ..Config::default()
        };
        let dims = AtocDims::of(&cfg.env.info(), cfg.atoc.thought);
        let net = AtocNet::new(dims, 5, &default_device());
        let record = net.to_bytes(dims).unwrap();
        let (e_count, seed) = (2, 11);
        let mut local = AtocActing::new(&cfg.env, &cfg.atoc, e_count, seed, &net);
        let mut side = AtocSide::new(&cfg, &record, e_count, seed).unwrap();
        let session = Session::open_isolated().unwrap();
        let run = RunId::new("atoc-side-test").unwrap();
        let mut agents: Vec<Agent> = (0..3)
            .map(|i| Agent::new(&session, &run, 2, i as u16).unwrap())
            .collect();
        let mut inbox = Inbox::new(&session, &run, 2).unwrap();
        let how = ActionSelection::EpsilonGreedy(0.5);
        let (mut chunks, mut episodes) = (0, 0);
        for step in 0..30 {
            let at = StepId {
                actor: 2,
                epoch: 1,
                step,
            };
            let a = local.step(&net, how);
            let b = side
                .step(at, 1, how, &mut agents, &mut inbox, Duration::from_secs(10))
                .unwrap();
            assert_eq!(a.chunks, b.chunks, "step {step}");
            assert_eq!(a.episodes, b.episodes, "step {step}");
            assert_eq!(b.missing, vec![0; e_count]);
            (chunks, episodes) = (chunks + b.chunks.len(), episodes + b.episodes.len());
        }
        // Episodes of ≤ 12 steps in 2 rows over 30 steps: chunks and labelled episodes came.
        assert!(
            chunks >= 14 && episodes >= 4,
            "{chunks} chunks, {episodes} episodes"
        );
        assert_eq!(inbox.counters.missing, 0);
        assert_eq!(inbox.counters.late, 0);
    }
}
