//! The IC3Net baseline in the learner process (docs/design.md "Baselines", "IC3Net through
//! the cluster"): on-policy, so every update takes whole episodes acted with the weights of
//! this very version. Actors play one episode in each of their env rows, their messages over
//! the bus, and send the batch ([`proto::EpisodeBatch`]); once the batches of the current
//! version hold `train.n_envs` episodes, [`Ic3Core`] joins them ([`Rollout::concat`]), takes
//! one RMSprop step and the node publishes the next version. A batch of an older version is
//! dropped as too old (policy lag 0): REINFORCE's gradient is only that of the weights that
//! acted. Metrics, evaluations, checkpoints and `summary.json` as [`crate::ic3net_local`].

use comix::baseline::ic3net::Ic3Dims;
use comix::baseline::ic3net_train::{Ic3Learner, Rollout, sampler};
use comix::config::Config;
use proto::EpisodeBatch;
use tracing::{info, warn};

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState, write_atomic};
use crate::core::{TrainSummary, prepare_run_dir};
use crate::ic3net_local::{checkpoint, evaluate_now};
use crate::node::Trainer;
use crate::record::{EpisodeRecord, Recorder};

/// IC3Net's learner side of a cluster run: the learner, the batches of the current version,
/// counters and records.
pub struct Ic3Core {
    cfg: Config,
    run_dir: std::path::PathBuf,
    learner: Ic3Learner,
    dims: Ic3Dims,
    st: TrainerState,
    rec: Recorder,
    /// Batches acted with the current weights, waiting for `train.n_envs` episodes.
    pending: Vec<Rollout>,
    /// An evaluation ran since the last checkpoint.
    evaluated: bool,
    checkpoint_failures: u64,
}

impl Ic3Core {
    /// Fresh or resumed (from `run_dir/checkpoint.bin`, as [`crate::ic3net_local`] writes it).
    pub fn new(
        cfg: &Config,
        run_dir: &std::path::Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, Error> {
        prepare_run_dir(cfg, run_dir, resume)?;
        let dims = Ic3Dims::of(&cfg.env.info(), cfg.ic3net.hidden, cfg.ic3net.comm_passes);
        let mut learner = Ic3Learner::new(dims, cfg.ic3net, cfg.seed);
        let mut st = TrainerState {
            env_steps: 0,
            updates: 0,
            episodes: 0,
            update_credit: 0.0,
            learning_since: Some(0),
            rng: sampler(cfg.seed),
            resumes: 0,
            wall_s: 0.0,
        };
        if resume {
            let ck = Checkpoint::load(run_dir)?;
            learner.load_state(&ck.learner)?;
            st = ck.trainer;
            st.resumes += 1;
            info!(
                env_steps = st.env_steps,
                updates = st.updates,
                "resumed from checkpoint"
            );
        }
        let rec = Recorder::new(cfg, run_dir, &st, resume, progress)?;
        Ok(Self {
            cfg: cfg.clone(),
            run_dir: run_dir.to_path_buf(),
            learner,
            dims,
            st,
            rec,
            pending: Vec::new(),
            evaluated: false,
            checkpoint_failures: 0,
        })
    }

    fn pending_episodes(&self) -> usize {
        self.pending.iter().map(|r| r.envs).sum()
    }

    fn checkpoint_now(&mut self) {
        if let Err(e) = checkpoint(&self.run_dir, &self.learner, &self.st, self.rec.wall()) {
            // The previous checkpoint is intact (written atomically): keep training, say so.
            self.checkpoint_failures += 1;
            warn!(error = %e, failures = self.checkpoint_failures,
                "could not write the checkpoint; the previous one is kept and training goes on");
        }
    }
}

impl Trainer for Ic3Core {
    type Data = EpisodeBatch;

    fn counters(&self) -> (u64, u64, u64) {
        (self.st.updates, self.st.env_steps, self.st.resumes)
    }

    fn wall(&self) -> f64 {
        self.rec.wall()
    }

    fn last_return(&self) -> Option<f64> {
        self.rec.last_return
    }

    fn budget_spent(&self) -> bool {
        self.st.env_steps >= self.cfg.train.env_steps
    }

    /// The current version's batches hold `train.n_envs` episodes (the authors' batch).
    fn update_due(&self) -> bool {
        self.pending_episodes() >= self.cfg.train.n_envs
    }

    fn update_once(&mut self) -> Result<bool, Error> {
        let parts = std::mem::take(&mut self.pending);
        let batch = Rollout::concat(&parts, self.dims, self.cfg.ic3net.detach_gap);
        let stats = self.learner.update(&batch);
        self.st.env_steps += batch.env_steps as u64;
        self.st.updates += 1;
        self.st.wall_s = self.rec.wall();
        if self
            .st
            .updates
            .is_multiple_of(self.cfg.train.log_every.max(1))
        {
            self.rec.train_values(
                &[
                    ("losses/ic3net", f64::from(stats.loss)),
                    ("ic3net/talk_rate", f64::from(batch.talk_rate)),
                    ("ic3net/batches", parts.len() as f64),
                ],
                &self.st,
            )?;
        }
        if std::mem::take(&mut self.evaluated)
            || self
                .st
                .updates
                .is_multiple_of(self.cfg.train.checkpoint_every)
        {
            self.checkpoint_now();
        }
        // On-policy: every update is a new version the actors must act with.
        Ok(true)
    }

    fn take(&mut self, m: &EpisodeBatch, lag: u64) -> Result<(), String> {
        debug_assert_eq!(lag, 0, "max_lag is 0");
        let r = bus::wire::batch_from_wire(m, self.dims, self.cfg.ic3net.detach_gap)?;
        self.pending.push(r);
        Ok(())
    }

    /// 0: only batches of the weights published last.
    fn max_lag(&self) -> u64 {
        0
    }

    fn record_episode(&mut self, ep: &EpisodeRecord, extra: &[(&str, f64)]) -> Result<(), Error> {
        self.st.episodes += 1;
        if self.rec.episode(ep, extra, &self.st)? {
            evaluate_now(&self.cfg, &self.learner, self.dims, &mut self.rec, &self.st)?;
            self.evaluated = true;
        }
        Ok(())
    }

    fn acting_bytes(&self) -> Result<Vec<u8>, Error> {
        Ok(self.learner.policy().to_bytes(self.dims)?)
    }

    fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error> {
        self.rec.system(values, &self.st)
    }

    fn maybe_progress(&mut self, extra: &str) {
        self.rec.maybe_progress(&self.st, extra);
    }

    fn finish(mut self, interrupted: bool) -> Result<TrainSummary, Error> {
        if self.rec.progress {
            self.rec.print_progress(&self.st, "");
            self.rec.finish_progress(&self.st);
        }
        checkpoint(&self.run_dir, &self.learner, &self.st, self.rec.wall())?;
        let final_eval = if interrupted {
            None
        } else {
            Some(evaluate_now(
                &self.cfg,
                &self.learner,
                self.dims,
                &mut self.rec,
                &self.st,
            )?)
        };
        self.rec.flush()?;
        let summary = TrainSummary {
            env_steps: self.st.env_steps,
            updates: self.st.updates,
            episodes: self.st.episodes,
            wall_s: self.rec.wall(),
            interrupted,
            final_eval,
        };
        let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
        write_atomic(&self.run_dir.join("summary.json"), text.as_bytes())?;
        Ok(summary)
    }
}
