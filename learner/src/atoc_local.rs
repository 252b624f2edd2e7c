//! The ATOC baseline in one process (`comix train --local` with `agent.algo = "atoc"`;
//! docs/design.md "Baselines"): `train.n_envs` envs acted in step by step with ε-greedy moves
//! (`[agent]`'s schedule), their chunks in a replay, updates at `atoc.ratio` per env step
//! after the warm-up ([`comix::baseline::atoc_train`]). Episodes, losses and evaluations go to
//! the same `metrics.jsonl`, `best/`, `policy.bin` and `summary.json` as a CoMix run, so
//! `comix plot`, `comix eval` and `comix summarize` read it alike. A checkpoint
//! (`checkpoint.bin`: counters, the sampling RNG, online and target weights, both Adams) is
//! written after every evaluation, every `train.checkpoint_every` updates and at the end;
//! `--resume` continues from it. As for CoMix (learner/src/checkpoint.rs), the replay and the
//! labelled thoughts are not saved: they refill, updates start again after `atoc.warmup_steps`
//! more env steps, episodes in flight restart, and the envs are seeded anew from the resume count.

use std::sync::atomic::{AtomicBool, Ordering};

use comix::baseline::atoc::AtocDims;
use comix::baseline::atoc_act::GroupRule;
use comix::baseline::atoc_replay::{AtocReplay, AttentionPairs};
use comix::baseline::atoc_train::{AtocActReport, AtocActing, AtocLearner, AtocUpdateStats};
use comix::config::Config;
use comix::explore::{ActionSelection, epsilon};
use comix::play::{Outputs, PlaySummary};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use tracing::{info, warn};

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState, write_atomic};
use crate::core::{TrainSummary, eval_seed, prepare_run_dir};
use crate::eval::evaluate_atoc_to;
use crate::local::LocalOptions;
use crate::record::{EpisodeRecord, Recorder};

/// Train ATOC until `cfg.train.env_steps` are played or `stop` is raised.
pub fn train(cfg: &Config, opts: &LocalOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    prepare_run_dir(cfg, &opts.run_dir, opts.resume)?;
    let mut trainer = Trainer::new(cfg, opts)?;
    while trainer.st.env_steps < cfg.train.env_steps && !stop.load(Ordering::Relaxed) {
        trainer.step()?;
    }
    let interrupted = trainer.st.env_steps < cfg.train.env_steps;
    trainer.finish(interrupted)
}

/// The loop's state: what trains, what acts, what is stored and what records.
struct Trainer<'a> {
    cfg: &'a Config,
    opts: &'a LocalOptions,
    dims: AtocDims,
    st: TrainerState,
    rec: Recorder,
    learner: AtocLearner,
    acting: AtocActing,
    replay: AtocReplay,
    pairs: AttentionPairs,
    window: Window,
    /// Env steps stored since this process started (the warm-up counts these: the replay
    /// starts empty on a resume too).
    stored: u64,
    /// Checkpoints that could not be written (each logged; training went on).
    checkpoint_failures: u64,
}

impl<'a> Trainer<'a> {
    fn new(cfg: &'a Config, opts: &'a LocalOptions) -> Result<Self, Error> {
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
        if opts.resume {
            let ck = Checkpoint::load(&opts.run_dir)?;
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
        let rec = Recorder::new(cfg, &opts.run_dir, &st, opts.resume, opts.progress)?;
        let env_seed = cfg.seed.wrapping_add(st.resumes.wrapping_mul(0x9e37_79b9));
        let acting = AtocActing::new(&cfg.env, &s, cfg.train.n_envs, env_seed, learner.policy());
        Ok(Self {
            cfg,
            opts,
            dims,
            st,
            rec,
            learner,
            acting,
            replay: AtocReplay::new(s.capacity),
            pairs: AttentionPairs::new(s.attention_capacity),
            window: Window::default(),
            stored: 0,
            checkpoint_failures: 0,
        })
    }

    /// One step of every env, the updates it earned, its episodes recorded.
    fn step(&mut self) -> Result<(), Error> {
        // 1. Act: ε-greedy on Q from `[agent]`'s schedule, groups every T steps.
        let how =
            ActionSelection::training(&self.cfg.agent, self.st.env_steps, self.cfg.train.env_steps);
        let report = self.acting.step(self.learner.policy(), how);
        // 2. Store the closed chunks and the ended episodes' labelled thoughts.
        let AtocActReport {
            chunks,
            episodes,
            labelled,
        } = report;
        chunks.into_iter().for_each(|c| self.replay.push(c));
        labelled
            .into_iter()
            .for_each(|(h, y)| self.pairs.push(h, y));
        // 3. Count the steps; after the warm-up they earn updates at the ratio.
        let e_count = self.acting.n_envs() as u64;
        self.st.env_steps += e_count;
        self.stored += e_count;
        let s = &self.cfg.atoc;
        if self.stored >= s.warmup_steps {
            self.st.learning_since.get_or_insert(self.st.env_steps);
            self.st.update_credit += e_count as f64 * f64::from(s.ratio);
        }
        while self.st.update_credit >= 1.0 {
            self.st.update_credit -= 1.0;
            self.update()?;
        }
        self.st.wall_s = self.rec.wall();
        // 4. The episodes → metrics, and the evaluation on its schedule.
        let eps = f64::from(epsilon(
            &self.cfg.agent,
            self.st.env_steps,
            self.cfg.train.env_steps,
        ));
        let mut evaluated = false;
        for ep in episodes {
            self.st.episodes += 1;
            let s = ep.summary;
            let record = EpisodeRecord {
                team_return: s.team_return,
                length: s.length,
                agent_returns: s.agent_returns,
                success: s.success,
                captures: s.captures,
                // Pairs in a common group (`coord/episode_rate`, as eval/coord_rate).
                listened_pairs: ep.listened_pairs,
                alive_pairs: ep.alive_pairs,
                actor: None,
                intents_missing: 0,
                intents_late: 0,
            };
            if self
                .rec
                .episode(&record, &[("charts/epsilon", eps)], &self.st)?
            {
                self.evaluate_now()?;
                evaluated = true;
            }
        }
        // 5. A checkpoint after an evaluation (and on the update schedule, in `update`).
        if evaluated {
            self.checkpoint_or_warn();
        }
        self.rec.maybe_progress(&self.st, "");
        Ok(())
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
        .save(&self.opts.run_dir)
    }

    /// [`Self::checkpoint`]; a failure is logged and counted, and training goes on (the
    /// previous checkpoint is intact: it is written atomically).
    fn checkpoint_or_warn(&mut self) {
        if let Err(e) = self.checkpoint() {
            self.checkpoint_failures += 1;
            warn!(error = %e, failures = self.checkpoint_failures, "could not write the checkpoint; the previous one is kept and training goes on");
        }
    }

    /// One update on a sampled batch and labelled thoughts; the `train` record on its
    /// schedule.
    fn update(&mut self) -> Result<(), Error> {
        let s = &self.cfg.atoc;
        let Some(chunks) = self.replay.sample(s.batch_size, &mut self.st.rng) else {
            return Ok(());
        };
        let labelled = self.pairs.sample(s.attention_batch, &mut self.st.rng);
        let attention = labelled.as_ref().map(|(h, y)| (h.as_slice(), y.as_slice()));
        let stats = self.learner.update(&chunks, attention);
        self.st.updates += 1;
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
        Ok(())
    }

    /// The `train` record of the updates and acting since the last one.
    fn log_train(&mut self) -> Result<(), Error> {
        let w = std::mem::take(&mut self.window);
        let act = self.acting.take_stats();
        let k = w.applied.max(1) as f64;
        let values = [
            ("losses/td", w.td / k),
            ("losses/attention_bce", w.bce / w.bce_count.max(1) as f64),
            ("losses/grad_norm", w.grad / k),
            ("q/chosen_mean", w.q / k),
            ("q/target_mean", w.target / k),
            ("losses/nonfinite_skipped", (w.updates - w.applied) as f64),
            ("atoc/initiator_rate", act.initiator_rate()),
            ("atoc/group_size", act.group_size()),
            ("atoc/delta_q", act.mean_delta_q()),
            ("atoc/delta_q_b", act.mean_delta_q_b()),
            ("atoc/labelled", self.pairs.len() as f64),
            ("replay/steps", self.replay.steps() as f64),
        ];
        self.rec.train_values(&values, &self.st)
    }

    /// Evaluate the acting weights (`eval.episodes` on the evaluation env seed), log it, and
    /// keep a new best in `best/`.
    fn evaluate_now(&mut self) -> Result<PlaySummary, Error> {
        let ev = evaluate_atoc_to(
            self.cfg,
            self.learner.policy(),
            self.cfg.eval.episodes,
            eval_seed(self.cfg),
            Outputs::default(),
        )?;
        if self.rec.evaluation(&ev, None, &self.st)? {
            let bytes = self.learner.policy().to_bytes(self.dims)?;
            self.rec.save_best(self.cfg, &bytes, &ev, &self.st)?;
        }
        Ok(ev)
    }

    /// The last checkpoint (and policy file), the final evaluation (unless interrupted) and `summary.json`.
    fn finish(mut self, interrupted: bool) -> Result<TrainSummary, Error> {
        if self.rec.progress {
            self.rec.print_progress(&self.st, "");
            self.rec.finish_progress(&self.st);
        }
        self.checkpoint()?;
        let run_dir = &self.opts.run_dir;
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
        write_atomic(&run_dir.join("summary.json"), text.as_bytes())?;
        Ok(summary)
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
