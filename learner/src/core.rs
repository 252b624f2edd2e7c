//! What the single-process trainer and the learner process share: the learner, the replay,
//! the replay-ratio accounting, metrics, evaluation, checkpoints and the progress line.
//! The two drivers differ only in where data comes from (a local [`comix::runner::Runner`] or
//! chunks arriving over the bus).

use std::io::{IsTerminal, Write};
use std::path::{Path, PathBuf};
use std::time::Instant;

use comix::config::Config;
use comix::learn::{Learner, UpdateStats};
use comix::model::Policy;
use comix::replay::{Chunk, Replay};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState};
use crate::eval::{EvalSummary, evaluate};
use crate::metrics::{MetricsWriter, Stamp};

/// How a training run ended.
#[derive(Clone, Debug, Serialize)]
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
    pub final_eval: Option<EvalSummary>,
}

/// One finished episode, from a local runner or an actor's `EpisodeStats`.
#[derive(Clone, Debug)]
pub struct EpisodeRecord {
    /// Sum of the agents' returns over the episode (`charts/team_return`).
    pub team_return: f32,
    /// Env steps the episode lasted (`charts/episode_length`).
    pub length: usize,
    /// `[n]`: each agent's return (`charts/agent_return_<i>`).
    pub agent_returns: Vec<f32>,
    /// Switch: whether every agent got home (`charts/success`); `None` where the env has no goal.
    pub success: Option<bool>,
    /// Predator-Prey: prey captured (`charts/captures`); `None` in other envs.
    pub captures: Option<u32>,
    /// Σ over steps of the ordered pairs (i ≠ j) of alive agents with c_ij = 1; over
    /// `alive_pairs` it gives `coord/episode_rate`.
    pub listened_pairs: u64,
    /// Σ over steps of the ordered pairs (i ≠ j) of alive agents.
    pub alive_pairs: u64,
    /// The actor that ran it (distributed mode).
    pub actor: Option<u32>,
    /// (step, receiver, sender) intents that missed the step deadline (distributed mode).
    pub intents_missing: u64,
}

/// Running means for the periodic `train` metrics record.
#[derive(Default)]
struct Window {
    td: f64,
    coord: f64,
    rate: f64,
    good: f64,
    q_self: f64,
    q_coord: f64,
    grad: f64,
    q_tot: f64,
    target: f64,
    n_step_len: f64,
    gap: f64,
    gap_p5: f64,
    entropy: f64,
    /// Updates made (the replay ratio counts them all) …
    updates: u64,
    /// … of which applied (the means are over these); the rest had a non-finite loss.
    applied: u64,
}

impl Window {
    fn add(&mut self, s: &UpdateStats) {
        self.updates += 1;
        if !s.applied {
            return;
        }
        self.applied += 1;
        self.td += f64::from(s.td_loss);
        self.coord += f64::from(s.coord_loss);
        self.rate += f64::from(s.coord_rate);
        self.good += f64::from(s.good_ratio);
        self.q_self += f64::from(s.q_self_norm);
        self.q_coord += f64::from(s.q_coord_norm);
        self.grad += f64::from(s.grad_norm);
        self.q_tot += f64::from(s.q_tot_mean);
        self.target += f64::from(s.target_mean);
        self.n_step_len += f64::from(s.n_step_len);
        self.gap += f64::from(s.action_gap);
        self.gap_p5 += f64::from(s.action_gap_p5);
        self.entropy += f64::from(s.coord_entropy);
    }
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

/// Forget a previous run's outputs in `run_dir` (`--overwrite`): its metrics, summary and
/// best policy; the checkpoint is replaced by the new run's first one.
pub fn clear_run_outputs(run_dir: &Path) {
    let _ = std::fs::remove_file(run_dir.join("metrics.jsonl"));
    let _ = std::fs::remove_file(run_dir.join("summary.json"));
    let _ = std::fs::remove_dir_all(run_dir.join(BEST_DIR));
}

/// Env seed of evaluation episodes, apart from every training seed.
pub fn eval_seed(cfg: &Config) -> u64 {
    cfg.seed.wrapping_add(cfg.eval.seed_offset)
}

/// The learner side of a run.
pub struct Core {
    /// The run's resolved config (the one written to `config.toml`).
    pub cfg: Config,
    /// The run directory, `runs/<name>`.
    pub run_dir: PathBuf,
    /// The training side: online and target networks, mixer and optimisers.
    pub learner: Learner,
    /// Plain-device copy of the online policy for evaluation (and local acting).
    pub policy: Policy,
    /// The replay buffer of chunks (not checkpointed: it refills on resume).
    pub replay: Replay,
    /// Counters, replay-ratio credit and sampling RNG: what a checkpoint saves beside the learner.
    pub st: TrainerState,
    metrics: MetricsWriter,
    started: Instant,
    wall0: f64,
    window: Window,
    /// Updates skipped since this process started: non-finite loss or gradient.
    nonfinite_skipped: u64,
    clock: (Instant, u64, u64),
    last_print: Instant,
    next_eval: u64,
    /// Team return of the last recorded training episode (progress line, status).
    pub last_return: Option<f64>,
    /// Mean team return of the last evaluation (progress line).
    pub last_eval: Option<f64>,
    /// The greedy action gap of the last logged window (the progress line shows it).
    last_gap: Option<f64>,
    /// Best evaluation return so far (its policy is in `run_dir/best/`).
    pub best_eval: Option<f64>,
    tty: bool,
    /// Print the progress line to stderr.
    pub progress: bool,
    /// Env steps when this process started (the progress line's rate is over this session).
    steps_at_start: u64,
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
        let policy = Policy::from_bytes(&cfg.agent, &info, &learner.policy_bytes()?)?;
        let metrics = MetricsWriter::open(&run_dir.join("metrics.jsonl"))?;
        let st_steps = st.env_steps;
        let next_eval = next_multiple(st.episodes, cfg.eval.every_episodes);
        Ok(Self {
            cfg: cfg.clone(),
            run_dir: run_dir.to_path_buf(),
            learner,
            policy,
            replay: Replay::new(cfg.train.buffer_capacity),
            wall0: st.wall_s,
            clock: (Instant::now(), st.env_steps, st.updates),
            st,
            metrics,
            started: Instant::now(),
            window: Window::default(),
            nonfinite_skipped: 0,
            last_print: Instant::now(),
            next_eval,
            last_return: None,
            last_eval: None,
            last_gap: None,
            best_eval: if resume { read_best(run_dir) } else { None },
            tty: std::io::stderr().is_terminal(),
            progress,
            steps_at_start: st_steps,
        })
    }

    /// Seconds of training so far, across resumes.
    pub fn wall(&self) -> f64 {
        self.wall0 + self.started.elapsed().as_secs_f64()
    }

    fn stamp(&self) -> Stamp {
        Stamp {
            env_steps: self.st.env_steps,
            updates: self.st.updates,
            episodes: self.st.episodes,
            wall_s: self.wall(),
        }
    }

    /// `train.env_steps` env steps have been taken.
    pub fn budget_spent(&self) -> bool {
        self.st.env_steps >= self.cfg.train.env_steps
    }

    /// Account `steps` new env steps; once the replay holds the warm-up they earn updates at
    /// the replay ratio.
    pub fn add_env_steps(&mut self, steps: u64) {
        self.st.env_steps += steps;
        if self.replay.steps() >= self.cfg.train.warmup_steps {
            self.st.learning_since.get_or_insert(self.st.env_steps);
            self.st.update_credit += steps as f64 * self.cfg.train.replay_ratio;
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
            credit += per_step as f64 * self.cfg.train.replay_ratio;
            if credit >= 1.0 {
                break;
            }
        }
        k
    }

    /// An update is owed by the replay ratio.
    pub fn update_due(&self) -> bool {
        self.st.update_credit >= 1.0 && self.replay.steps() >= self.cfg.train.warmup_steps
    }

    /// One gradient update from a sampled batch (spending one update's credit, also when the
    /// replay cannot fill a batch yet: then `None`); logs and checkpoints on their schedules.
    /// The evaluation/acting policy is refreshed by the caller ([`Self::sync_policy`]).
    pub fn update_once(&mut self) -> Result<Option<UpdateStats>, Error> {
        let t = &self.cfg.train;
        self.st.update_credit -= 1.0;
        let Some(batch) = self
            .replay
            .sample(t.batch_size, t.chunk_len, &mut self.st.rng)
        else {
            return Ok(None);
        };
        let stats = self.learner.update(&batch)?;
        self.st.updates += 1;
        self.window.add(&stats);
        if !stats.applied {
            self.nonfinite_skipped += 1;
            tracing::warn!(
                update = self.st.updates,
                td_loss = stats.td_loss,
                coord_loss = stats.coord_loss,
                grad_norm = stats.grad_norm,
                coord_grad_norm = stats.coord_grad_norm,
                "non-finite loss or gradient: update skipped, weights unchanged"
            );
        }
        if self.st.updates.is_multiple_of(self.cfg.train.log_every) {
            self.log_train()?;
        }
        if self
            .st
            .updates
            .is_multiple_of(self.cfg.train.checkpoint_every)
        {
            self.checkpoint()?;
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

    /// Copy the learner's online weights into the evaluation/acting policy.
    pub fn sync_policy(&mut self) -> Result<(), Error> {
        self.policy.set_net(self.learner.online_net())?;
        Ok(())
    }

    /// Log a finished episode; evaluate if one is due.
    pub fn record_episode(
        &mut self,
        ep: &EpisodeRecord,
        extra: &[(&str, f64)],
    ) -> Result<(), Error> {
        self.st.episodes += 1;
        self.last_return = Some(f64::from(ep.team_return));
        let mut vals = vec![
            ("charts/team_return", f64::from(ep.team_return)),
            ("charts/episode_length", ep.length as f64),
            (
                "coord/episode_rate",
                ratio(ep.listened_pairs, ep.alive_pairs),
            ),
        ];
        if let Some(ok) = ep.success {
            vals.push(("charts/success", f64::from(u8::from(ok))));
        }
        if let Some(c) = ep.captures {
            vals.push(("charts/captures", f64::from(c)));
        }
        if let Some(a) = ep.actor {
            vals.push(("actor", f64::from(a)));
            vals.push(("a2a/intents_missing", ep.intents_missing as f64));
        }
        let names: Vec<String> = (0..ep.agent_returns.len())
            .map(|i| format!("charts/agent_return_{i}"))
            .collect();
        for (name, r) in names.iter().zip(&ep.agent_returns) {
            vals.push((name.as_str(), f64::from(*r)));
        }
        vals.extend_from_slice(extra);
        let at = self.stamp();
        self.metrics.write("episode", at, &vals)?;
        if self.cfg.eval.every_episodes > 0 && self.st.episodes >= self.next_eval {
            self.next_eval = next_multiple(self.st.episodes, self.cfg.eval.every_episodes);
            self.sync_policy()?;
            self.evaluate_now()?;
        }
        Ok(())
    }

    /// Greedy evaluation of the current policy, logged as an `eval` record.
    pub fn evaluate_now(&mut self) -> Result<EvalSummary, Error> {
        let ev = evaluate(
            &self.cfg,
            &self.policy,
            self.cfg.eval.episodes,
            eval_seed(&self.cfg),
            None,
        )?;
        self.last_eval = Some(ev.mean_team_return);
        let mut vals = vec![
            ("eval/team_return", ev.mean_team_return),
            ("eval/team_return_std", ev.std_team_return),
            ("eval/episode_length", ev.mean_length),
            ("eval/coord_rate", ev.coord_rate),
        ];
        if let Some(s) = ev.success_rate {
            vals.push(("eval/success_rate", s));
        }
        if let Some(c) = ev.mean_captures {
            vals.push(("eval/captures", c));
        }
        info!(env_steps = self.st.env_steps, updates = self.st.updates, team_return = ev.mean_team_return, success = ?ev.success_rate, captures = ?ev.mean_captures, "evaluation");
        let at = self.stamp();
        self.metrics.write("eval", at, &vals)?;
        self.metrics.flush()?;
        if self.best_eval.is_none_or(|best| ev.mean_team_return > best) {
            self.best_eval = Some(ev.mean_team_return);
            self.save_best(&ev)?;
        }
        Ok(ev)
    }

    /// Keep the evaluated policy as the run's best: `best/policy.bin` and `best/config.toml`
    /// (what `comix eval --checkpoint runs/<name>/best` loads) and `best/best.json` saying
    /// when and how well.
    fn save_best(&self, ev: &EvalSummary) -> Result<(), Error> {
        let dir = self.run_dir.join(BEST_DIR);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io("creating", &dir, e))?;
        crate::checkpoint::write_atomic(&dir.join("config.toml"), self.cfg.to_toml().as_bytes())?;
        crate::checkpoint::write_atomic(
            &dir.join(crate::checkpoint::POLICY_FILE),
            &self.learner.policy_bytes()?,
        )?;
        let record = BestRecord {
            env_steps: self.st.env_steps,
            updates: self.st.updates,
            eval: ev.clone(),
        };
        let text = serde_json::to_string_pretty(&record).unwrap_or_default();
        crate::checkpoint::write_atomic(&dir.join(BEST_FILE), text.as_bytes())
    }

    /// Write a `system` metrics record (distributed mode: lag, drops, rates).
    pub fn log_system(&mut self, values: &[(&str, f64)]) -> Result<(), Error> {
        let at = self.stamp();
        self.metrics.write("system", at, values)?;
        self.metrics.flush()
    }

    fn log_train(&mut self) -> Result<(), Error> {
        let w = &self.window;
        let k = w.applied.max(1) as f64;
        let dt = self.clock.0.elapsed().as_secs_f64().max(1e-9);
        let window_steps = (self.st.env_steps - self.clock.1).max(1) as f64;
        let mut vals = vec![
            ("losses/td", w.td / k),
            ("losses/coord", w.coord / k),
            ("coord/rate", w.rate / k),
            ("coord/good_ratio", w.good / k),
            ("q/self_norm", w.q_self / k),
            ("q/coord_norm", w.q_coord / k),
            ("losses/grad_norm", w.grad / k),
            ("q/q_tot_mean", w.q_tot / k),
            ("q/target_mean", w.target / k),
            ("losses/n_step_len", w.n_step_len / k),
            (
                "perf/env_steps_per_s",
                (self.st.env_steps - self.clock.1) as f64 / dt,
            ),
            (
                "perf/updates_per_s",
                (self.st.updates - self.clock.2) as f64 / dt,
            ),
            ("perf/replay_ratio", w.updates as f64 / window_steps),
            ("replay/steps", self.replay.steps() as f64),
            ("losses/nonfinite_skipped", self.nonfinite_skipped as f64),
            ("train/lr_scale", self.learner.lr_scale()),
            (
                "train/coord_lr_scale",
                self.learner.lr_scale() * self.learner.coord_lr_scale(),
            ),
            ("q/action_gap", w.gap / k),
            ("q/action_gap_p5", w.gap_p5 / k),
            ("coord/entropy", w.entropy / k),
        ];
        // What the replay holds (docs/design.md, "Diagnostics").
        let comp = self.replay.composition();
        vals.extend([
            ("replay/share_truncated", comp.truncated),
            ("replay/share_terminated", comp.terminated),
            ("replay/share_open", comp.open),
            ("replay/distinct_starts", comp.distinct_starts as f64),
            ("replay/episodes", comp.episodes as f64),
        ]);
        // Per-module weight norms now and step norms of the last measured update.
        let names: Vec<(String, f64)> = self
            .learner
            .weight_norms()
            .into_iter()
            .map(|(m, v)| (format!("norms/weights_{m}"), f64::from(v)))
            .chain(
                self.learner
                    .step_norms()
                    .iter()
                    .map(|(m, v)| (format!("norms/step_{m}"), f64::from(*v))),
            )
            .collect();
        vals.extend(names.iter().map(|(m, v)| (m.as_str(), *v)));
        self.last_gap = Some(w.gap / k);
        let at = self.stamp();
        self.metrics.write("train", at, &vals)?;
        self.window = Window::default();
        self.clock = (Instant::now(), self.st.env_steps, self.st.updates);
        self.metrics.flush()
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
        .save(&self.run_dir)
    }

    /// Print the progress line if it is time (`extra` is appended, e.g. cluster figures).
    pub fn maybe_progress(&mut self, extra: &str) {
        let every = if self.tty { 0.5 } else { 10.0 };
        if self.progress && self.last_print.elapsed().as_secs_f64() >= every {
            self.last_print = Instant::now();
            self.print_progress(extra);
        }
    }

    /// Print the progress line now: steps, updates, episodes, last return and evaluation, action
    /// gap, this session's rate and ETA, then `extra`; redrawn in place on a terminal.
    pub fn print_progress(&self, extra: &str) {
        let budget = self.cfg.train.env_steps;
        let elapsed = self.started.elapsed().as_secs_f64().max(1e-9);
        let done_here = self.st.env_steps.saturating_sub(self.steps_at_start) as f64;
        let rate = done_here / elapsed;
        let eta = if rate > 0.0 {
            budget.saturating_sub(self.st.env_steps) as f64 / rate
        } else {
            0.0
        };
        let fmt = |x: Option<f64>| x.map_or("-".to_string(), |v| format!("{v:.2}"));
        let line = format!(
            "[{}] steps {}/{} ({:.0}%) | updates {} | episodes {} | return {} | eval {} | gap {} | {:.0} steps/s | ETA {:.0}s{}",
            self.cfg.name,
            self.st.env_steps,
            budget,
            100.0 * self.st.env_steps as f64 / budget as f64,
            self.st.updates,
            self.st.episodes,
            fmt(self.last_return),
            fmt(self.last_eval),
            fmt(self.last_gap),
            rate,
            eta,
            extra
        );
        let mut err = std::io::stderr();
        let _ = if self.tty {
            write!(err, "\r{line}\x1b[K")
        } else {
            writeln!(err, "{line}")
        };
    }

    /// Final checkpoint, final evaluation (unless interrupted) and `summary.json`.
    pub fn finish(mut self, interrupted: bool) -> Result<TrainSummary, Error> {
        if self.progress {
            self.print_progress("");
            eprintln!();
        }
        self.sync_policy()?;
        self.checkpoint()?;
        let final_eval = if interrupted {
            None
        } else {
            Some(self.evaluate_now()?)
        };
        self.metrics.flush()?;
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

/// Sub-directory of a run holding the best-evaluated policy.
pub const BEST_DIR: &str = "best";
const BEST_FILE: &str = "best.json";

/// `best/best.json`: the evaluation that made a policy the run's best.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BestRecord {
    /// Env steps taken when the evaluation ran.
    pub env_steps: u64,
    /// Gradient updates made when the evaluation ran.
    pub updates: u64,
    /// The evaluation itself.
    pub eval: EvalSummary,
}

/// The best evaluation return recorded in `run_dir/best/best.json`, if readable.
fn read_best(run_dir: &Path) -> Option<f64> {
    let text = std::fs::read_to_string(run_dir.join(BEST_DIR).join(BEST_FILE)).ok()?;
    let record: BestRecord = serde_json::from_str(&text).ok()?;
    Some(record.eval.mean_team_return)
}

fn next_multiple(current: u64, every: u64) -> u64 {
    current
        .checked_div(every)
        .map_or(u64::MAX, |k| (k + 1) * every)
}

pub(crate) fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}
