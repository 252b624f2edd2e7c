//! ATOC's learner side (docs/design.md "Baselines", "ATOC through the cluster"), one for the
//! one-process loop ([`crate::atoc_local`]) and the learner process ([`crate::node`]): the
//! learner, the replay of chunks with their groups, the attention unit's labelled thoughts,
//! updates at `atoc.ratio` per env step after `atoc.warmup_steps`, the metrics, evaluations,
//! checkpoints and `summary.json` a CoMix run writes. A checkpoint (`checkpoint.bin`:
//! counters, the sampling RNG, online and target weights, both Adams) is written after every
//! evaluation, every `train.checkpoint_every` updates and at the end; as for CoMix
//! (learner/src/checkpoint.rs), the replay and the labelled thoughts are not saved: they
//! refill, and updates start again after `atoc.warmup_steps` more env steps.

use comix::baseline::atoc::AtocDims;
use comix::baseline::atoc_act::GroupRule;
use comix::baseline::atoc_replay::{AtocChunk, AtocReplay, AttentionPairs};
use comix::baseline::atoc_train::{AtocActStats, AtocLearner, AtocUpdateStats};
use comix::config::Config;
use comix::play::{Outputs, PlaySummary};
use proto::GroupedChunk;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use tracing::{info, warn};

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState, write_atomic};
use crate::core::{TrainSummary, eval_seed, prepare_run_dir};
use crate::eval::evaluate_atoc_to;
use crate::node::Trainer;
use crate::record::{EpisodeRecord, Recorder};

/// What trains ATOC: the learner, what it samples from, counters and records.
pub struct AtocCore {
    cfg: Config,
    run_dir: std::path::PathBuf,
    dims: AtocDims,
    /// Counters, the sampling RNG, the update credit.
    pub st: TrainerState,
    rec: Recorder,
    learner: AtocLearner,
    replay: AtocReplay,
    pairs: AttentionPairs,
    window: Window,
    /// Acting's attention figures since the last `train` record (one process only).
    acting: AtocActStats,
    /// Env steps stored since this process started (the warm-up counts these: the replay
    /// starts empty on a resume too).
    stored: u64,
    /// Checkpoints that could not be written (each logged; training went on).
    checkpoint_failures: u64,
}

impl AtocCore {
    /// Fresh, or resumed from `run_dir/checkpoint.bin`.
    pub fn new(
        cfg: &Config,
        run_dir: &std::path::Path,
        resume: bool,
        progress: bool,
    ) -> Result<Self, Error> {
        prepare_run_dir(cfg, run_dir, resume)?;
        let mut st = TrainerState {
            env_steps: 0,
            updates: 0,
            episodes: 0,
            update_credit: 0.0,
            learning_since: None,
            rng: Xoshiro256PlusPlus::seed_from_u64(cfg.seed ^ 0xA70C_5A3F),
            resumes: 0,
            wall_s: 0.0,
        };
        let s = cfg.atoc;
        let dims = AtocDims::of(&cfg.env.info(), s.thought);
        let rule = GroupRule::new(&s, &cfg.env);
        let mut learner = AtocLearner::new(dims, s, rule.max_len(dims.n_agents), cfg.seed);
        if resume {
            let ck = Checkpoint::load(run_dir)?;
            learner.load_state(&ck.learner)?;
            st = ck.trainer;
            st.resumes += 1;
            st.learning_since = None;
            st.update_credit = 0.0;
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
            dims,
            st,
            rec,
            learner,
            replay: AtocReplay::new(s.capacity),
            pairs: AttentionPairs::new(s.attention_capacity),
            window: Window::default(),
            acting: AtocActStats::default(),
            stored: 0,
            checkpoint_failures: 0,
        })
    }

    /// The learner (its acting weights).
    pub fn learner(&self) -> &AtocLearner {
        &self.learner
    }

    /// A chunk into the replay and the labelled thoughts of the episode it ends into theirs.
    pub fn store(&mut self, chunk: AtocChunk, labelled: &[(Vec<f32>, f32)]) {
        self.replay.push(chunk);
        labelled
            .iter()
            .for_each(|(h, y)| self.pairs.push(h.clone(), *y));
    }

    /// Count `steps` new env steps; after the warm-up they earn updates at the ratio.
    pub fn add_env_steps(&mut self, steps: u64) {
        self.st.env_steps += steps;
        self.stored += steps;
        let s = &self.cfg.atoc;
        if self.stored >= s.warmup_steps {
            self.st.learning_since.get_or_insert(self.st.env_steps);
            self.st.update_credit += steps as f64 * f64::from(s.ratio);
        }
    }

    /// Acting's attention figures of one step (one process), for the next `train` record.
    pub fn add_acting(&mut self, s: AtocActStats) {
        let a = &mut self.acting;
        a.deciders += s.deciders;
        a.initiators += s.initiators;
        a.members += s.members;
        a.delta_q += s.delta_q;
        a.delta_q_b += s.delta_q_b;
    }

    /// An update's credit is there.
    pub fn update_due(&self) -> bool {
        self.st.update_credit >= 1.0
    }

    /// Spend one update's credit on an update from a sampled batch and labelled thoughts (none
    /// while the replay cannot fill a batch: then `false`); the `train` record and the
    /// checkpoint on their schedules.
    pub fn update_once(&mut self) -> Result<bool, Error> {
        self.st.update_credit -= 1.0;
        let s = &self.cfg.atoc;
        let Some(chunks) = self.replay.sample(s.batch_size, &mut self.st.rng) else {
            return Ok(false);
        };
        let labelled = self.pairs.sample(s.attention_batch, &mut self.st.rng);
        let attention = labelled.as_ref().map(|(h, y)| (h.as_slice(), y.as_slice()));
        let stats = self.learner.update(&chunks, attention);
        self.st.updates += 1;
        self.st.wall_s = self.rec.wall();
        self.window.add(&stats);
        if self
            .st
            .updates
            .is_multiple_of(self.cfg.train.checkpoint_every)
        {
            self.checkpoint_or_warn();
        }
        if self
            .st
            .updates
            .is_multiple_of(self.cfg.train.log_every.max(1))
        {
            self.log_train()?;
        }
        Ok(true)
    }

    /// Log one finished episode; on the evaluation schedule evaluate and checkpoint. Returns
    /// whether it evaluated.
    pub fn record_episode(
        &mut self,
        ep: &EpisodeRecord,
        extra: &[(&str, f64)],
    ) -> Result<bool, Error> {
        self.st.episodes += 1;
        if !self.rec.episode(ep, extra, &self.st)? {
            return Ok(false);
        }
        self.evaluate_now()?;
        self.checkpoint_or_warn();
        Ok(true)
    }

    /// The progress line on its period.
    pub fn maybe_progress(&mut self, extra: &str) {
        self.rec.maybe_progress(&self.st, extra);
    }

    /// Save a checkpoint now (atomic): counters, RNG, the learner's state, the policy.
    fn checkpoint(&self) -> Result<(), Error> {
        let mut trainer = self.st.clone();
        trainer.wall_s = self.rec.wall();
        Checkpoint {
            trainer,
            learner: self.learner.state_bytes()?,
            policy: self.learner.policy().to_bytes(self.dims)?,
        }
        .save(&self.run_dir)
    }

    /// [`Self::checkpoint`]; a failure is logged and counted, and training goes on (the
    /// previous checkpoint is intact: it is written atomically).
    fn checkpoint_or_warn(&mut self) {
        if let Err(e) = self.checkpoint() {
            self.checkpoint_failures += 1;
            warn!(error = %e, failures = self.checkpoint_failures, "could not write the checkpoint; the previous one is kept and training goes on");
        }
    }

    /// The `train` record of the updates (and, in one process, the acting) since the last.
    fn log_train(&mut self) -> Result<(), Error> {
        let w = std::mem::take(&mut self.window);
        let act = std::mem::take(&mut self.acting);
        let k = w.applied.max(1) as f64;
        let mut values = vec![
            ("losses/td", w.td / k),
            ("losses/attention_bce", w.bce / w.bce_count.max(1) as f64),
            ("losses/grad_norm", w.grad / k),
            ("q/chosen_mean", w.q / k),
            ("q/target_mean", w.target / k),
            ("losses/nonfinite_skipped", (w.updates - w.applied) as f64),
            ("atoc/labelled", self.pairs.len() as f64),
            ("replay/steps", self.replay.steps() as f64),
        ];
        // In the cluster the actors act: their attention figures are not here.
        if act.deciders > 0 {
            values.extend([
                ("atoc/initiator_rate", act.initiator_rate()),
                ("atoc/group_size", act.group_size()),
                ("atoc/delta_q", act.mean_delta_q()),
                ("atoc/delta_q_b", act.mean_delta_q_b()),
            ]);
        }
        self.rec.train_values(&values, &self.st)
    }

    /// Evaluate the acting weights (`eval.episodes` on the evaluation env seed), log it, and
    /// keep a new best in `best/`.
    fn evaluate_now(&mut self) -> Result<PlaySummary, Error> {
        let ev = evaluate_atoc_to(
            &self.cfg,
            self.learner.policy(),
            self.cfg.eval.episodes,
            eval_seed(&self.cfg),
            Outputs::default(),
        )?;
        if self.rec.evaluation(&ev, None, &self.st)? {
            let bytes = self.learner.policy().to_bytes(self.dims)?;
            self.rec.save_best(&self.cfg, &bytes, &ev, &self.st)?;
        }
        Ok(ev)
    }

    /// The last checkpoint (and policy file), the final evaluation (unless interrupted) and
    /// `summary.json`.
    pub fn finish(mut self, interrupted: bool) -> Result<TrainSummary, Error> {
        if self.rec.progress {
            self.rec.print_progress(&self.st, "");
            self.rec.finish_progress(&self.st);
        }
        self.checkpoint()?;
        let final_eval = if interrupted {
            None
        } else {
            Some(self.evaluate_now()?)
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

/// In the learner process: chunks from the actors into the replay at `atoc.ratio`, new
/// weights every `cluster.weights_every` updates (off-policy, as CoMix's).
impl Trainer for AtocCore {
    type Data = GroupedChunk;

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

    fn update_due(&self) -> bool {
        AtocCore::update_due(self)
    }

    fn update_once(&mut self) -> Result<bool, Error> {
        let every = self.cfg.cluster.weights_every;
        Ok(AtocCore::update_once(self)? && self.st.updates.is_multiple_of(every))
    }

    fn take(&mut self, m: &GroupedChunk, _lag: u64) -> Result<(), String> {
        let (chunk, labelled) = bus::wire::grouped_from_wire(m, self.dims)?;
        let steps = chunk.len as u64;
        self.store(chunk, &labelled);
        self.add_env_steps(steps);
        Ok(())
    }

    fn max_lag(&self) -> u64 {
        self.cfg.cluster.max_policy_lag
    }

    fn record_episode(&mut self, ep: &EpisodeRecord, extra: &[(&str, f64)]) -> Result<(), Error> {
        AtocCore::record_episode(self, ep, extra).map(|_| ())
    }

    fn acting_bytes(&self) -> Result<Vec<u8>, Error> {
        Ok(self.learner.policy().to_bytes(self.dims)?)
    }

    fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error> {
        self.rec.system(values, &self.st)
    }

    fn maybe_progress(&mut self, extra: &str) {
        AtocCore::maybe_progress(self, extra);
    }

    fn finish(self, interrupted: bool) -> Result<TrainSummary, Error> {
        AtocCore::finish(self, interrupted)
    }
}

/// Sums over the updates since the last `train` record.
#[derive(Default)]
struct Window {
    updates: u64,
    applied: u64,
    td: f64,
    grad: f64,
    q: f64,
    target: f64,
    bce: f64,
    bce_count: u64,
}

impl Window {
    fn add(&mut self, s: &AtocUpdateStats) {
        self.updates += 1;
        if !s.applied {
            return;
        }
        self.applied += 1;
        self.td += f64::from(s.td_loss);
        self.grad += f64::from(s.grad_norm);
        self.q += f64::from(s.q_mean);
        self.target += f64::from(s.target_mean);
        if let Some(b) = s.attention_bce {
            self.bce += f64::from(b);
            self.bce_count += 1;
        }
    }
}
