//! What the single-process trainer and the learner process share: the learner, the replay,
//! the replay-ratio accounting, evaluation and checkpoints; what they record (metrics, the
//! progress line, the best policy) is [`crate::record`].
//! The two drivers differ only in where data comes from (a local [`comix::runner::Runner`] or
//! chunks arriving over the bus).

use std::path::{Path, PathBuf};

use comix::config::Config;
use comix::learn::{Learner, UpdateStats};
use comix::model::Policy;
use comix::replay::{Chunk, Replay};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Serialize;
use tracing::{info, warn};

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState};
use crate::eval::evaluate;
use crate::record::Recorder;
use crate::record::{BEST_DIR, EVALS_DIR, EpisodeRecord};
use comix::play::PlaySummary;

/// How a training run ended.
#[derive(Clone, Debug, Serialize, serde::Deserialize)]
pub struct TrainSummary {
    /// Env steps taken, across resumes.
    pub env_steps: u64,
    /// Gradient updates made, across resumes.
    pub updates: u64,
    /// Training episodes recorded, across resumes.
    pub episodes: u64,
    /// Seconds of training, across resumes.
    pub wall_s: f64,
    /// Stopped before the budget was spent (Ctrl-C, a stop message, the bus closed); there is
    /// no final evaluation then.
    pub interrupted: bool,
    /// Greedy evaluation of the final policy; `None` when interrupted.
    pub final_eval: Option<PlaySummary>,
}

/// Prepare `run_dir`: create it and write the resolved config (on resume, check it matches).
pub fn prepare_run_dir(cfg: &Config, run_dir: &Path, resume: bool) -> Result<(), Error> {
    std::fs::create_dir_all(run_dir)
        .map_err(|e| Error::io("creating run directory", run_dir, e))?;
    let path = run_dir.join("config.toml");
    if resume {
        let old = std::fs::read_to_string(&path).map_err(|e| Error::io("reading", &path, e))?;
        let old = Config::from_toml_str(&old, &path, &[])?;
        if old.env != cfg.env || old.agent != cfg.agent {
            return Err(Error::RunDir {
                path: run_dir.to_path_buf(),
                reason: "the env or agent settings differ from the run being resumed".into(),
            });
        }
    }
    crate::checkpoint::write_atomic(&path, cfg.to_toml().as_bytes())
}

/// The lock a learner holds on its run directory for as long as it runs (`run_dir/lock`, an
/// exclusive `flock`, so a learner that dies — even by SIGKILL — releases it): a second
/// learner on the same run would interleave `metrics.jsonl` and overwrite the checkpoint, and
/// `--overwrite` would delete a live run's outputs.
pub struct RunLock {
    _file: std::fs::File,
}

/// The file [`RunLock`] locks, holding the holder's process id.
pub const LOCK_FILE: &str = "lock";

impl RunLock {
    /// Take the lock on `run_dir` (created if missing), or say who holds it.
    pub fn acquire(run_dir: &Path) -> Result<Self, Error> {
        use std::io::{Read, Seek, Write};
        std::fs::create_dir_all(run_dir)
            .map_err(|e| Error::io("creating run directory", run_dir, e))?;
        let path = run_dir.join(LOCK_FILE);
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(|e| Error::io("opening", &path, e))?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                return Err(Error::RunDir {
                    path: run_dir.to_path_buf(),
                    reason: format!(
                        "another process is running this run (pid {}, holding {}); stop it first, or --set name=OTHER",
                        holder.trim(),
                        path.display()
                    ),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(Error::io("locking", &path, e)),
        }
        let pid = std::process::id().to_string();
        file.set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| file.write_all(pid.as_bytes()))
            .map_err(|e| Error::io("writing", &path, e))?;
        Ok(Self { _file: file })
    }
}

/// Forget a previous run's outputs in `run_dir` (`--overwrite`): its metrics, summary and
/// best policy; the checkpoint is replaced by the new run's first one.
pub fn clear_run_outputs(run_dir: &Path) {
    let _ = std::fs::remove_file(run_dir.join("metrics.jsonl"));
    let _ = std::fs::remove_file(run_dir.join("summary.json"));
    let _ = std::fs::remove_dir_all(run_dir.join(BEST_DIR));
    let _ = std::fs::remove_dir_all(run_dir.join(EVALS_DIR));
    crate::tfevents::remove_event_files(run_dir);
}

/// Env seed of evaluation episodes, apart from every training seed.
pub fn eval_seed(cfg: &Config) -> u64 {
    cfg.seed.wrapping_add(cfg.eval.seed_offset)
}

/// The learner side of a run: what trains (learner, acting policy copy, replay, counters)
/// and, in [`Self::rec`], what records.
pub struct Core {
    /// The run's resolved config (the one written to `config.toml`).
    pub cfg: Config,
    /// The run directory, `runs/<name>`.
    pub run_dir: PathBuf,
    /// The training side: online and target networks, mixer and optimisers.
    pub learner: Learner,
    /// Plain-device copy of the acting policy: local acting, and evaluation unless `eval_policy`.
    pub policy: Policy,
    /// The evaluated policy where it differs from the acting one (a Polyak average for
    /// evaluation only, `train.optim.ema_for = "evaluation"`); `None`: evaluation uses `policy`.
    pub eval_policy: Option<Policy>,
    /// The replay buffer of chunks (not checkpointed: it refills on resume).
    pub replay: Replay,
    /// Counters, replay-ratio credit and sampling RNG: what a checkpoint saves beside the learner.
    pub st: TrainerState,
    /// Metrics, progress line, evaluation schedule and best policy.
    pub rec: Recorder,
    /// Periodic checkpoints that could not be written (each logged; training went on).
    pub checkpoint_failures: u64,
}

impl Core {
    /// Fresh or resumed (from `run_dir/checkpoint.bin`).
    pub fn new(cfg: &Config, run_dir: &Path, resume: bool, progress: bool) -> Result<Self, Error> {
        prepare_run_dir(cfg, run_dir, resume)?;
        let info = cfg.env.info();
        let mut learner = Learner::new(cfg, &info);
        let mut st = TrainerState {
            env_steps: 0,
            updates: 0,
            episodes: 0,
            update_credit: 0.0,
            learning_since: None,
            rng: Xoshiro256PlusPlus::seed_from_u64(cfg.seed ^ 0x0e91_ace5),
            resumes: 0,
            wall_s: 0.0,
        };
        if resume {
            let ck = Checkpoint::load(run_dir)?;
            learner.load_state(&ck.learner)?;
            st = ck.trainer;
            st.resumes += 1;
            // The replay is not checkpointed: it refills, and updates restart after warm-up.
            st.learning_since = None;
            st.update_credit = 0.0;
            info!(
                env_steps = st.env_steps,
                updates = st.updates,
                "resumed from checkpoint"
            );
        }
        let policy = Policy::from_bytes(&cfg.agent, &info, &learner.acting_bytes()?)?;
        let eval_policy = match learner.acts_apart() {
            true => Some(Policy::from_bytes(
                &cfg.agent,
                &info,
                &learner.policy_bytes()?,
            )?),
            false => None,
        };
        let rec = Recorder::new(cfg, run_dir, &st, resume, progress)?;
        Ok(Self {
            cfg: cfg.clone(),
            run_dir: run_dir.to_path_buf(),
            learner,
            policy,
            eval_policy,
            replay: Replay::new(cfg.train.replay.capacity),
            st,
            rec,
            checkpoint_failures: 0,
        })
    }

    /// Seconds of training so far, across resumes.
    pub fn wall(&self) -> f64 {
        self.rec.wall()
    }

    /// `train.env_steps` env steps have been taken.
    pub fn budget_spent(&self) -> bool {
        self.st.env_steps >= self.cfg.train.env_steps
    }

    /// Account `steps` new env steps; once the replay holds the warm-up they earn updates at
    /// the replay ratio.
    pub fn add_env_steps(&mut self, steps: u64) {
        self.st.env_steps += steps;
        if self.replay.steps() >= self.cfg.train.replay.warmup_steps {
            self.st.learning_since.get_or_insert(self.st.env_steps);
            self.st.update_credit += steps as f64 * self.cfg.train.replay.ratio;
        }
    }

    /// Store a chunk of `stream` (an env slot, or an actor's env row and epoch: chunks of
    /// one stream arrive in episode order).
    pub fn push_chunk(&mut self, stream: u64, chunk: Chunk) {
        self.replay.push_from(stream, chunk);
    }

    /// How many acting steps of `per_step` env steps each, after the updates due now, until
    /// the next update comes due: the same credit arithmetic as [`Self::add_env_steps`], so
    /// acting that many steps in one go changes nothing about when updates run. At least 1,
    /// at most `cap`; 1 until learning starts.
    pub fn steps_until_update(&self, per_step: u64, cap: u64) -> u64 {
        if self.st.learning_since.is_none() {
            return 1;
        }
        let mut credit = self.st.update_credit;
        while credit >= 1.0 {
            credit -= 1.0; // what `run_due_updates` spends
        }
        let mut k = 0;
        while k < cap.max(1) {
            k += 1;
            credit += per_step as f64 * self.cfg.train.replay.ratio;
            if credit >= 1.0 {
                break;
            }
        }
        k
    }

    /// An update is owed by the replay ratio.
    pub fn update_due(&self) -> bool {
        self.st.update_credit >= 1.0 && self.replay.steps() >= self.cfg.train.replay.warmup_steps
    }

    /// One gradient update from a sampled batch (spending one update's credit, also when the
    /// replay cannot fill a batch yet: then `None`); logs and checkpoints on their schedules.
    /// The evaluation/acting policy is refreshed by the caller ([`Self::sync_policy`]).
    pub fn update_once(&mut self) -> Result<Option<UpdateStats>, Error> {
        let t = &self.cfg.train;
        self.st.update_credit -= 1.0;
        let Some(batch) =
            self.replay
                .sample(t.replay.batch_size, t.replay.chunk_len, &mut self.st.rng)
        else {
            return Ok(None);
        };
        let stats = self.learner.update(&batch)?;
        self.st.updates += 1;
        self.rec.update(&stats, &self.st);
        if self.st.updates.is_multiple_of(t.log_every) {
            self.rec
                .train_window(&self.st, &self.replay, &self.learner)?;
        }
        if self.st.updates.is_multiple_of(t.checkpoint_every)
            && let Err(e) = self.checkpoint()
        {
            // The previous checkpoint is intact (written atomically): keep training, say so.
            self.checkpoint_failures += 1;
            warn!(
                error = %e,
                failures = self.checkpoint_failures,
                "could not write the checkpoint; the previous one is kept and training goes on"
            );
        }
        Ok(Some(stats))
    }

    /// Every update the replay ratio owes now; whether any was made.
    pub fn run_due_updates(&mut self) -> Result<bool, Error> {
        let mut updated = false;
        while self.update_due() {
            updated |= self.update_once()?.is_some();
        }
        Ok(updated)
    }

    /// Copy the learner's acting weights into the acting policy, and the delivered ones into the
    /// evaluated policy where that is apart.
    pub fn sync_policy(&mut self) -> Result<(), Error> {
        self.policy.set_net(self.learner.acting_net())?;
        if let Some(eval) = self.eval_policy.as_mut() {
            eval.set_net(self.learner.online_net())?;
        }
        Ok(())
    }

    /// Log a finished episode; evaluate if one is due.
    pub fn record_episode(
        &mut self,
        ep: &EpisodeRecord,
        extra: &[(&str, f64)],
    ) -> Result<(), Error> {
        self.st.episodes += 1;
        if self.rec.episode(ep, extra, &self.st)? {
            self.sync_policy()?;
            self.evaluate_now()?;
        }
        Ok(())
    }

    /// Greedy evaluation of the current policy, logged as an `eval` record; a new best keeps
    /// its policy in `best/`.
    pub fn evaluate_now(&mut self) -> Result<PlaySummary, Error> {
        let ev = evaluate(
            &self.cfg,
            self.eval_policy.as_ref().unwrap_or(&self.policy),
            self.cfg.eval.episodes,
            eval_seed(&self.cfg),
            None,
        )?;
        // The online weights too, on the same episodes, where the evaluated policy is an average.
        let online = match &self.eval_policy {
            Some(_) => Some(evaluate(
                &self.cfg,
                &self.policy,
                self.cfg.eval.episodes,
                eval_seed(&self.cfg),
                None,
            )?),
            None => None,
        };
        let best = self.rec.evaluation(&ev, online.as_ref(), &self.st)?;
        if self.cfg.eval.keep_policies {
            let policy = self.learner.policy_bytes()?;
            self.rec.save_evaluated(&self.cfg, &policy, &ev, &self.st)?;
        }
        if best {
            let policy = self.learner.policy_bytes()?;
            self.rec.save_best(&self.cfg, &policy, &ev, &self.st)?;
            crate::checkpoint::write_policy_safetensors(
                &self.run_dir.join(BEST_DIR),
                &self.cfg,
                &self.learner.online_net(),
                "best",
                &self.st,
            )?;
        }
        Ok(ev)
    }

    /// Write a `system` metrics record (distributed mode: lag, drops, rates).
    pub fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error> {
        self.rec.system(values, &self.st)
    }

    /// Save a checkpoint now (atomic).
    pub fn checkpoint(&mut self) -> Result<(), Error> {
        let mut trainer = self.st.clone();
        trainer.wall_s = self.wall();
        Checkpoint {
            trainer,
            learner: self.learner.state_bytes()?,
            policy: self.learner.policy_bytes()?,
        }
        .save(&self.run_dir)?;
        crate::checkpoint::write_policy_safetensors(
            &self.run_dir,
            &self.cfg,
            &self.learner.online_net(),
            "latest",
            &self.st,
        )
    }

    /// Print the progress line if it is time (`extra` is appended, e.g. cluster figures).
    pub fn maybe_progress(&mut self, extra: &str) {
        self.rec.maybe_progress(&self.st, extra);
    }

    /// Final checkpoint, final evaluation (unless interrupted) and `summary.json`.
    pub fn finish(mut self, interrupted: bool) -> Result<TrainSummary, Error> {
        if self.rec.progress {
            self.rec.print_progress(&self.st, "");
            self.rec.finish_progress(&self.st);
        }
        self.sync_policy()?;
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
            wall_s: self.wall(),
            interrupted,
            final_eval,
        };
        let path = self.run_dir.join("summary.json");
        let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
        crate::checkpoint::write_atomic(&path, text.as_bytes())?;
        Ok(summary)
    }
}

pub(crate) fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}
