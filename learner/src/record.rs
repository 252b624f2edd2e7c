//! What a run records (the other half of [`crate::core::Core`], which trains): `metrics.jsonl`
//! (episodes, the periodic `train` window, evaluations, `system` records), the progress line,
//! the evaluation schedule and the best policy in `best/`. Metric names: docs/design.md
//! "Diagnostics".

use std::io::IsTerminal;
use std::path::{Path, PathBuf};
use std::time::Instant;

use comix::config::{AgentConfig, Config, Exploration};
use comix::explore::epsilon;
use comix::learn::{Learner, UpdateStats};
use comix::play::PlaySummary;
use comix::replay::Replay;
use indicatif::ProgressBar;
use serde::{Deserialize, Serialize};
use tracing::info;

use crate::Error;
use crate::checkpoint::TrainerState;
use crate::core::ratio;
use crate::metrics::{MetricsWriter, Stamp};
use crate::progress::{Progress, progress_line, term_width};

/// One finished episode, from a local runner or an actor's `EpisodeStats`.
#[derive(Clone, Debug, PartialEq)]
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
    /// Intents of this actor that arrived after their step had been acted on, so far (distributed
    /// mode; `a2a/intents_late`).
    pub intents_late: u64,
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
    mixer_gain: f64,
    mixer_active: f64,
    grad_q: f64,
    grad_mixer: f64,
    individual: f64,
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
        self.mixer_gain += f64::from(s.mixer_gain);
        self.mixer_active += f64::from(s.mixer_active);
        self.grad_q += f64::from(s.grad_norm_q);
        self.grad_mixer += f64::from(s.grad_norm_mixer);
        self.individual += f64::from(s.individual_loss);
    }
}

/// Metrics, the progress line, the evaluation schedule and the best policy of one run.
pub struct Recorder {
    name: String,
    budget: u64,
    eval_every: u64,
    run_dir: PathBuf,
    metrics: MetricsWriter,
    started: Instant,
    wall0: f64,
    window: Window,
    /// Updates skipped since this process started: non-finite loss or gradient.
    nonfinite_skipped: u64,
    /// When the window began: (time, env steps, updates).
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
    /// The progress bar, on a terminal with progress on.
    bar: Option<ProgressBar>,
    /// The acting settings (ε on the progress line).
    agent: AgentConfig,
    /// Print the progress line to stderr.
    pub progress: bool,
    /// Env steps when this process started (the progress line's rate is over this session).
    steps_at_start: u64,
}

impl Recorder {
    /// Recording for `cfg`'s run in `run_dir`, from the counters `st` (fresh or resumed).
    pub fn new(
        cfg: &Config,
        run_dir: &Path,
        st: &TrainerState,
        resume: bool,
        progress: bool,
    ) -> Result<Self, Error> {
        let mut metrics = MetricsWriter::open(&run_dir.join("metrics.jsonl"))?;
        metrics.config_text(&cfg.to_toml())?;
        Ok(Self {
            name: cfg.name.clone(),
            budget: cfg.train.env_steps,
            eval_every: cfg.eval.every_episodes,
            run_dir: run_dir.to_path_buf(),
            metrics,
            started: Instant::now(),
            wall0: st.wall_s,
            window: Window::default(),
            nonfinite_skipped: 0,
            clock: (Instant::now(), st.env_steps, st.updates),
            last_print: Instant::now(),
            next_eval: next_multiple(st.episodes, cfg.eval.every_episodes),
            last_return: None,
            last_eval: None,
            last_gap: None,
            best_eval: if resume { read_best(run_dir) } else { None },
            bar: (progress && std::io::stderr().is_terminal())
                .then(|| crate::progress::bar(cfg.train.env_steps)),
            agent: cfg.agent.clone(),
            progress,
            steps_at_start: st.env_steps,
        })
    }

    /// Seconds of training so far, across resumes.
    pub fn wall(&self) -> f64 {
        self.wall0 + self.started.elapsed().as_secs_f64()
    }

    fn stamp(&self, st: &TrainerState) -> Stamp {
        Stamp {
            env_steps: st.env_steps,
            updates: st.updates,
            episodes: st.episodes,
            wall_s: self.wall(),
        }
    }

    /// Count one update into the window (a skipped one is warned about).
    pub fn update(&mut self, stats: &UpdateStats, st: &TrainerState) {
        self.window.add(stats);
        if !stats.applied {
            self.nonfinite_skipped += 1;
            tracing::warn!(
                update = st.updates,
                td_loss = stats.td_loss,
                coord_loss = stats.coord_loss,
                grad_norm = stats.grad_norm,
                coord_grad_norm = stats.coord_grad_norm,
                "non-finite loss or gradient: update skipped, weights unchanged"
            );
        }
    }

    /// Log a finished episode (`st.episodes` already counts it); whether an evaluation is due.
    pub fn episode(
        &mut self,
        ep: &EpisodeRecord,
        extra: &[(&str, f64)],
        st: &TrainerState,
    ) -> Result<bool, Error> {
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
            vals.push(("a2a/intents_late", ep.intents_late as f64));
        }
        let names: Vec<String> = (0..ep.agent_returns.len())
            .map(|i| format!("charts/agent_return_{i}"))
            .collect();
        for (name, r) in names.iter().zip(&ep.agent_returns) {
            vals.push((name.as_str(), f64::from(*r)));
        }
        vals.extend_from_slice(extra);
        let at = self.stamp(st);
        self.metrics.write("episode", at, &vals)?;
        let due = self.eval_every > 0 && st.episodes >= self.next_eval;
        if due {
            self.next_eval = next_multiple(st.episodes, self.eval_every);
        }
        Ok(due)
    }

    /// Log an evaluation as an `eval` record; whether it is the run's best so far (the
    /// caller then keeps its policy with [`Self::save_best`]).
    /// `online`: the acting (online) policy's evaluation beside it, where the evaluated policy is
    /// an average (`train.optim.ema_for = "evaluation"`), logged as `eval/online_*`.
    pub fn evaluation(
        &mut self,
        ev: &PlaySummary,
        online: Option<&PlaySummary>,
        st: &TrainerState,
    ) -> Result<bool, Error> {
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
        if let Some(on) = online {
            vals.push(("eval/online_team_return", on.mean_team_return));
            if let Some(s) = on.success_rate {
                vals.push(("eval/online_success_rate", s));
            }
            if let Some(c) = on.mean_captures {
                vals.push(("eval/online_captures", c));
            }
        }
        info!(env_steps = st.env_steps, updates = st.updates, team_return = ev.mean_team_return, success = ?ev.success_rate, captures = ?ev.mean_captures, "evaluation");
        let at = self.stamp(st);
        self.metrics.write("eval", at, &vals)?;
        self.metrics.flush()?;
        let best = self.best_eval.is_none_or(|b| ev.mean_team_return > b);
        if best {
            self.best_eval = Some(ev.mean_team_return);
        }
        Ok(best)
    }

    /// Keep the evaluated policy as the run's best: `best/policy.bin` and `best/config.toml`
    /// (what `comix eval --checkpoint runs/<name>/best` loads) and `best/best.json` saying
    /// when and how well.
    pub fn save_best(
        &self,
        cfg: &Config,
        policy: &[u8],
        ev: &PlaySummary,
        st: &TrainerState,
    ) -> Result<(), Error> {
        self.save_policy_in(&self.run_dir.join(BEST_DIR), cfg, policy, ev, st)
    }

    /// Keep the policy of the evaluation `ev` in `evals/<env steps>/` (`eval.keep_policies`),
    /// laid out as `best/`.
    pub fn save_evaluated(
        &self,
        cfg: &Config,
        policy: &[u8],
        ev: &PlaySummary,
        st: &TrainerState,
    ) -> Result<(), Error> {
        let dir = self.run_dir.join(EVALS_DIR).join(st.env_steps.to_string());
        self.save_policy_in(&dir, cfg, policy, ev, st)
    }

    /// `dir/config.toml`, `dir/policy.bin` and `dir/best.json` (where and what was evaluated).
    fn save_policy_in(
        &self,
        dir: &std::path::Path,
        cfg: &Config,
        policy: &[u8],
        ev: &PlaySummary,
        st: &TrainerState,
    ) -> Result<(), Error> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io("creating", dir, e))?;
        crate::checkpoint::write_atomic(&dir.join("config.toml"), cfg.to_toml().as_bytes())?;
        crate::checkpoint::write_atomic(&dir.join(crate::checkpoint::POLICY_FILE), policy)?;
        let record = BestRecord {
            env_steps: st.env_steps,
            updates: st.updates,
            eval: ev.clone(),
        };
        let text = serde_json::to_string_pretty(&record).unwrap_or_default();
        crate::checkpoint::write_atomic(&dir.join(BEST_FILE), text.as_bytes())
    }

    /// Write a `train` metrics record of `values` (a trainer without the CoMix window: the
    /// IC3Net baseline).
    pub fn train_values(&mut self, values: &[(&str, f64)], st: &TrainerState) -> Result<(), Error> {
        let at = self.stamp(st);
        self.metrics.write("train", at, values)
    }

    /// Write a `system` metrics record (distributed mode: lag, drops, rates).
    pub fn system(&mut self, values: &[(&str, f64)], st: &TrainerState) -> Result<(), Error> {
        let at = self.stamp(st);
        self.metrics.write("system", at, values)?;
        self.metrics.flush()
    }

    /// Write the `train` record of the window since the last one, with what the replay holds
    /// and the learner's weight and step norms; start a new window.
    pub fn train_window(
        &mut self,
        st: &TrainerState,
        replay: &Replay,
        learner: &Learner,
    ) -> Result<(), Error> {
        let w = &self.window;
        let k = w.applied.max(1) as f64;
        let dt = self.clock.0.elapsed().as_secs_f64().max(1e-9);
        let window_steps = (st.env_steps - self.clock.1).max(1) as f64;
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
                (st.env_steps - self.clock.1) as f64 / dt,
            ),
            (
                "perf/updates_per_s",
                (st.updates - self.clock.2) as f64 / dt,
            ),
            ("perf/replay_ratio", w.updates as f64 / window_steps),
            ("replay/steps", replay.steps() as f64),
            ("losses/nonfinite_skipped", self.nonfinite_skipped as f64),
            ("train/lr_scale", learner.lr_scale()),
            (
                "train/coord_lr_scale",
                learner.lr_scale() * learner.coord_lr_scale(),
            ),
            ("q/action_gap", w.gap / k),
            ("q/action_gap_p5", w.gap_p5 / k),
            ("coord/entropy", w.entropy / k),
            ("mixer/agent_gain", w.mixer_gain / k),
            ("mixer/active", w.mixer_active / k),
            ("losses/grad_norm_q", w.grad_q / k),
            ("losses/grad_norm_mixer", w.grad_mixer / k),
            ("losses/individual", w.individual / k),
        ];
        // What the replay holds (docs/design.md, "Diagnostics").
        let comp = replay.composition();
        vals.extend([
            ("replay/share_truncated", comp.truncated),
            ("replay/share_terminated", comp.terminated),
            ("replay/share_open", comp.open),
            ("replay/distinct_starts", comp.distinct_starts as f64),
            ("replay/episodes", comp.episodes as f64),
        ]);
        // Per-module weight norms now and step norms of the last measured update.
        let names: Vec<(String, f64)> = learner
            .weight_norms()
            .into_iter()
            .map(|(m, v)| (format!("norms/weights_{m}"), f64::from(v)))
            .chain(
                learner
                    .step_norms()
                    .iter()
                    .map(|(m, v)| (format!("norms/step_{m}"), f64::from(*v))),
            )
            .collect();
        vals.extend(names.iter().map(|(m, v)| (m.as_str(), *v)));
        self.last_gap = Some(w.gap / k);
        let at = self.stamp(st);
        self.metrics.write("train", at, &vals)?;
        self.window = Window::default();
        self.clock = (Instant::now(), st.env_steps, st.updates);
        self.metrics.flush()
    }

    /// Flush `metrics.jsonl`.
    pub fn flush(&mut self) -> Result<(), Error> {
        self.metrics.flush()
    }

    /// Redraw the progress bar, or off a terminal print the progress line every 10 s (`extra`
    /// is appended, e.g. cluster figures).
    pub fn maybe_progress(&mut self, st: &TrainerState, extra: &str) {
        let every = if self.bar.is_some() { 0.25 } else { 10.0 };
        if self.progress && self.last_print.elapsed().as_secs_f64() >= every {
            self.last_print = Instant::now();
            self.print_progress(st, extra);
        }
    }

    /// Show the progress now: steps, the bar and ETA (h:mm:ss), evaluation and best so far,
    /// last return, ε, this session's rate, updates, episodes, action gap, then `extra`; laid out
    /// for the terminal's width ([`crate::progress::progress_line`]).
    pub fn print_progress(&self, st: &TrainerState, extra: &str) {
        let p = self.progress_fields(st, extra);
        match &self.bar {
            Some(bar) => {
                bar.set_position(st.env_steps.min(self.budget));
                bar.set_message(progress_line(&p, term_width()));
            }
            None => eprintln!("{}", progress_line(&p, 160)),
        }
    }

    /// Leave the bar's last line on the screen (the end of a run).
    pub fn finish_progress(&self, st: &TrainerState) {
        if let Some(bar) = &self.bar {
            bar.abandon_with_message(progress_line(&self.progress_fields(st, ""), term_width()));
        }
    }

    fn progress_fields(&self, st: &TrainerState, extra: &str) -> Progress {
        let elapsed = self.started.elapsed().as_secs_f64().max(1e-9);
        let done_here = st.env_steps.saturating_sub(self.steps_at_start) as f64;
        let rate = done_here / elapsed;
        Progress {
            name: self.name.clone(),
            steps: st.env_steps,
            budget: self.budget,
            updates: st.updates,
            episodes: st.episodes,
            rate,
            eta_s: (rate > 0.0).then(|| self.budget.saturating_sub(st.env_steps) as f64 / rate),
            last_return: self.last_return,
            last_eval: self.last_eval,
            best_eval: self.best_eval,
            epsilon: (self.agent.exploration == Exploration::EpsilonGreedy)
                .then(|| f64::from(epsilon(&self.agent, st.env_steps, self.budget))),
            gap: self.last_gap,
            extra: extra.to_string(),
        }
    }
}

/// Sub-directory of a run holding the best-evaluated policy.
pub const BEST_DIR: &str = "best";
/// Every evaluation's policy, by env steps (`eval.keep_policies`).
pub const EVALS_DIR: &str = "evals";
const BEST_FILE: &str = "best.json";

/// `best/best.json`: the evaluation that made a policy the run's best.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct BestRecord {
    /// Env steps taken when the evaluation ran.
    pub env_steps: u64,
    /// Gradient updates made when the evaluation ran.
    pub updates: u64,
    /// The evaluation itself.
    pub eval: PlaySummary,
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
