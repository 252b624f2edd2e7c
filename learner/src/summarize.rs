//! The seeds table (`comix summarize`): each run's **final** policy and its `best/` policy
//! re-evaluated on the same env seed, apart from training's, the env steps and wall time at
//! which its periodic evaluations first met a target, and the lowest evaluation after that;
//! runs of one config (names that differ only by a seed suffix) grouped with the mean and a
//! 95 % confidence interval over seeds. `docs/results.md`'s tables come from it.
//!
//! Switch is judged on the team return and the all-home share ([`Target`]); Predator-Prey on
//! the captures per episode, against the uniform-random policy on the same episodes (SPEC §5:
//! at least 4× random and at least random + 2, [`capture_target`]).

use std::path::{Path, PathBuf};

use comix::config::Config;
use comix::play::{PlaySummary, RolloutOptions, rollout_random};
use serde::Serialize;
use serde_json::Value;

use crate::Error;
use crate::eval::{RunPolicy, evaluate_run_to};
use crate::metrics::read_records;
use crate::record::BEST_DIR;

/// When an evaluation counts as at the target (docs/design.md "Evaluation and the random floor" for Switch: return ≥ 36 and every
/// agent home in ≥ 95 % of the episodes).
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct Target {
    /// Lowest mean team return that counts.
    pub team_return: f64,
    /// Share of episodes with every agent home (Switch; ignored where the env has none).
    pub success: f64,
}

impl Default for Target {
    fn default() -> Self {
        Self {
            team_return: 36.0,
            success: 0.95,
        }
    }
}

impl Target {
    fn met(&self, team_return: f64, success: Option<f64>) -> bool {
        team_return >= self.team_return && success.is_none_or(|s| s >= self.success)
    }
}

/// How to evaluate.
#[derive(Clone, Copy, Debug)]
pub struct SummarizeOptions {
    /// Evaluation episodes per policy (the random floor uses at least 100).
    pub episodes: usize,
    /// Env seed of every re-evaluation (the same for all runs: a paired comparison).
    pub seed: u64,
    /// What counts as at the target.
    pub target: Target,
}

/// One run.
#[derive(Clone, Debug, Serialize)]
pub struct RunReport {
    /// The run directory.
    pub dir: PathBuf,
    /// The run's name without its seed suffix.
    pub group: String,
    /// The run's `seed` (from its `config.toml`).
    pub seed: u64,
    /// Env steps reached: the largest `env_steps` in its `metrics.jsonl`.
    pub env_steps: u64,
    /// Training seconds reached: the largest `wall_s` in its `metrics.jsonl`.
    pub wall_s: f64,
    /// The budget was spent (a run stopped early is marked).
    pub finished: bool,
    /// The final policy (`policy.bin`), re-evaluated.
    pub final_eval: PlaySummary,
    /// The final policy's re-evaluation met the target.
    pub final_met: bool,
    /// The best-evaluated policy (`best/`), re-evaluated; `None` if the run has none.
    pub best_eval: Option<PlaySummary>,
    /// Env steps and wall seconds of the first periodic evaluation at the target.
    pub first_met: Option<(u64, f64)>,
    /// The lowest periodic evaluation after the first at the target: its team return, or
    /// its captures where the run is judged on captures.
    pub min_after_met: Option<f64>,
    /// Predator-Prey: the uniform-random policy's captures per episode on the same episodes,
    /// and the captures the final policy needs ([`capture_target`]); `None` elsewhere.
    pub captures: Option<CaptureFloor>,
    /// Periodic evaluations made.
    pub evaluations: usize,
}

/// What a Predator-Prey run is judged against.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct CaptureFloor {
    /// The uniform-random policy's mean captures per episode.
    pub random: f64,
    /// The captures per episode at the target.
    pub target: f64,
}

/// SPEC §5: Predator-Prey works when the captures per episode are at least 4× the
/// uniform-random policy's **and** at least 2 more.
pub fn capture_target(random: f64) -> f64 {
    (4.0 * random).max(random + 2.0)
}

/// Runs of one config.
#[derive(Clone, Debug, Serialize)]
pub struct GroupReport {
    /// The name the runs share (see [`group_name`]).
    pub group: String,
    /// The group's runs, in the order they were given.
    pub runs: Vec<RunReport>,
    /// Uniform-random team return (and all-home share) on the same episodes' env.
    pub random: (f64, Option<f64>),
    /// Predator-Prey: the uniform-random policy's captures per episode on the same episodes.
    pub random_captures: Option<f64>,
    /// Mean and 95 % CI half-width over seeds.
    pub final_return: (f64, f64),
    /// Mean and 95 % CI half-width over seeds of the final all-home share; `None` unless every
    /// run has one (Switch).
    pub final_success: Option<(f64, f64)>,
    /// Mean and 95 % CI half-width over seeds of the `best/` policies' returns; `None` unless
    /// every run has a `best/`.
    pub best_return: Option<(f64, f64)>,
    /// Mean and 95 % CI half-width over seeds of the final captures per episode, and the
    /// same of the `best/` policies (Predator-Prey).
    pub final_captures: Option<(f64, f64)>,
    /// See `final_captures`.
    pub best_captures: Option<(f64, f64)>,
    /// Runs whose final policy met the target.
    pub final_met: usize,
    /// Runs whose periodic evaluations met the target at least once.
    pub ever_met: usize,
}

/// Strip a trailing seed marker (`-s3`, `_s3`, `-seed3`, `_seed3`) so runs of one config
/// share a group name.
pub fn group_name(run: &Path) -> String {
    let name = run
        .file_name()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    for sep in ["-seed", "_seed", "-s", "_s"] {
        if let Some(pos) = name.rfind(sep) {
            let tail = &name[pos + sep.len()..];
            if !tail.is_empty() && tail.chars().all(|c| c.is_ascii_digit()) {
                return name[..pos].to_string();
            }
        }
    }
    name
}

/// Re-evaluate one run's final and best policies and read its evaluation history.
pub fn summarize_run(dir: &Path, opts: &SummarizeOptions) -> Result<RunReport, Error> {
    let cfg_path = dir.join("config.toml");
    let text =
        std::fs::read_to_string(&cfg_path).map_err(|e| Error::io("reading", &cfg_path, e))?;
    let cfg = Config::from_toml_str(&text, &cfg_path, &[])?;
    let eval_dir = |d: &Path| -> Result<PlaySummary, Error> {
        let policy = RunPolicy::load(&cfg, d)?;
        let out = comix::play::Outputs {
            trace: None,
            render: None,
            frames: None,
        };
        evaluate_run_to(&cfg, &policy, opts.episodes, opts.seed, out)
    };
    let final_eval = eval_dir(dir)?;
    let captures = match final_eval.mean_captures {
        Some(_) => {
            let random = random_floor(&cfg, opts, &cfg_path)?
                .mean_captures
                .unwrap_or(0.0);
            Some(CaptureFloor {
                random,
                target: capture_target(random),
            })
        }
        None => None,
    };
    // Judged on captures where there are captures, else on the return (and the all-home share).
    let met = |ret: f64, success: Option<f64>, caught: Option<f64>| match (captures, caught) {
        (Some(c), Some(caught)) => caught >= c.target,
        _ => opts.target.met(ret, success),
    };
    let best_dir = dir.join(BEST_DIR);
    let best_eval = if best_dir.join(crate::checkpoint::POLICY_FILE).exists() {
        Some(eval_dir(&best_dir)?)
    } else {
        None
    };
    let (records, _) = read_records(&dir.join("metrics.jsonl"))?;
    let num = |r: &serde_json::Map<String, Value>, k: &str| r.get(k).and_then(Value::as_f64);
    let (mut first_met, mut min_after, mut evaluations) = (None, None::<f64>, 0);
    let (mut env_steps, mut wall_s) = (0u64, 0.0f64);
    for r in &records {
        env_steps = env_steps.max(num(r, "env_steps").unwrap_or(0.0) as u64);
        wall_s = wall_s.max(num(r, "wall_s").unwrap_or(0.0));
        if r.get("kind").and_then(Value::as_str) != Some("eval") {
            continue;
        }
        let Some(ret) = num(r, "eval/team_return") else {
            continue;
        };
        let caught = num(r, "eval/captures");
        evaluations += 1;
        if first_met.is_some() {
            let judged = if captures.is_some() {
                caught.unwrap_or(0.0)
            } else {
                ret
            };
            min_after = Some(min_after.map_or(judged, |m| m.min(judged)));
        } else if met(ret, num(r, "eval/success_rate"), caught) {
            first_met = Some((
                num(r, "env_steps").unwrap_or(0.0) as u64,
                num(r, "wall_s").unwrap_or(0.0),
            ));
        }
    }
    Ok(RunReport {
        dir: dir.to_path_buf(),
        group: group_name(dir),
        seed: cfg.seed,
        finished: env_steps >= cfg.train.env_steps,
        env_steps,
        wall_s,
        final_met: met(
            final_eval.mean_team_return,
            final_eval.success_rate,
            final_eval.mean_captures,
        ),
        final_eval,
        captures,
        best_eval,
        first_met,
        min_after_met: min_after,
        evaluations,
    })
}

/// The uniform-random policy on the episodes every re-evaluation plays (at least 100).
fn random_floor(
    cfg: &Config,
    opts: &SummarizeOptions,
    cfg_path: &Path,
) -> Result<PlaySummary, Error> {
    rollout_random(
        &cfg.env,
        &RolloutOptions {
            episodes: opts.episodes.max(100),
            seed: opts.seed,
        },
        None,
        None,
    )
    .map_err(|e| Error::io("random rollout", cfg_path, e))
}

/// Group reports by [`group_name`] (in first-seen order), with the random floor of each
/// group's env on `opts.episodes` episodes of `opts.seed`.
pub fn group_runs(
    reports: Vec<RunReport>,
    opts: &SummarizeOptions,
) -> Result<Vec<GroupReport>, Error> {
    let mut groups: Vec<(String, Vec<RunReport>)> = Vec::new();
    for r in reports {
        match groups.iter_mut().find(|(g, _)| *g == r.group) {
            Some((_, runs)) => runs.push(r),
            None => groups.push((r.group.clone(), vec![r])),
        }
    }
    groups
        .into_iter()
        .map(|(group, runs)| {
            let cfg_path = runs[0].dir.join("config.toml");
            let text = std::fs::read_to_string(&cfg_path)
                .map_err(|e| Error::io("reading", &cfg_path, e))?;
            let cfg = Config::from_toml_str(&text, &cfg_path, &[])?;
            let random = random_floor(&cfg, opts, &cfg_path)?;
            let finals: Vec<f64> = runs.iter().map(|r| r.final_eval.mean_team_return).collect();
            let success: Option<Vec<f64>> =
                runs.iter().map(|r| r.final_eval.success_rate).collect();
            let best: Option<Vec<f64>> = runs
                .iter()
                .map(|r| r.best_eval.as_ref().map(|e| e.mean_team_return))
                .collect();
            let final_captures: Option<Vec<f64>> =
                runs.iter().map(|r| r.final_eval.mean_captures).collect();
            let best_captures: Option<Vec<f64>> = runs
                .iter()
                .map(|r| r.best_eval.as_ref().and_then(|e| e.mean_captures))
                .collect();
            Ok(GroupReport {
                random: (random.mean_team_return, random.success_rate),
                random_captures: random.mean_captures,
                final_return: mean_ci95(&finals),
                final_success: success.map(|s| mean_ci95(&s)),
                best_return: best.map(|b| mean_ci95(&b)),
                final_captures: final_captures.map(|c| mean_ci95(&c)),
                best_captures: best_captures.map(|c| mean_ci95(&c)),
                final_met: runs.iter().filter(|r| r.final_met).count(),
                ever_met: runs.iter().filter(|r| r.first_met.is_some()).count(),
                group,
                runs,
            })
        })
        .collect()
}

/// Mean and the half-width of its 95 % confidence interval (Student's t over the values;
/// 0 for a single value).
pub fn mean_ci95(values: &[f64]) -> (f64, f64) {
    let n = values.len();
    if n == 0 {
        return (f64::NAN, 0.0);
    }
    let mean = values.iter().sum::<f64>() / n as f64;
    if n == 1 {
        return (mean, 0.0);
    }
    let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64;
    (mean, student_t975(n - 1) * (var / n as f64).sqrt())
}

/// The 97.5 % quantile of Student's t with `df` degrees of freedom.
fn student_t975(df: usize) -> f64 {
    const TABLE: [f64; 10] = [
        12.706, 4.303, 3.182, 2.776, 2.571, 2.447, 2.365, 2.306, 2.262, 2.228,
    ];
    match df {
        0 => f64::NAN,
        1..=10 => TABLE[df - 1],
        11..=20 => 2.086 + (20 - df) as f64 * (2.228 - 2.086) / 10.0,
        21..=30 => 2.042 + (30 - df) as f64 * (2.086 - 2.042) / 10.0,
        _ => 1.96,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seed_suffixes_group_runs() {
        assert_eq!(group_name(Path::new("runs/switch_seed12")), "switch");
        assert_eq!(group_name(Path::new("runs/smoke_wd0_s3")), "smoke_wd0");
        assert_eq!(group_name(Path::new("runs/pp-4-s1")), "pp-4");
        assert_eq!(group_name(Path::new("runs/plain")), "plain");
        assert_eq!(group_name(Path::new("runs/a_s")), "a_s");
    }

    #[test]
    fn confidence_interval_uses_students_t() {
        let (m, h) = mean_ci95(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(m, 3.0);
        // s = √2.5, t(4) = 2.776: 2.776 · √2.5 / √5.
        assert!((h - 2.776 * (2.5f64 / 5.0).sqrt()).abs() < 1e-12);
        assert_eq!(mean_ci95(&[7.0]), (7.0, 0.0));
    }

    #[test]
    fn target_needs_both_return_and_success_where_there_is_success() {
        let t = Target::default();
        assert!(t.met(36.0, Some(0.95)));
        assert!(!t.met(36.0, Some(0.94)));
        assert!(!t.met(35.9, Some(1.0)));
        assert!(t.met(40.0, None), "no success measure: the return alone");
    }

    #[test]
    fn the_capture_target_is_four_times_random_and_two_more() {
        // Near-zero floors (open maps): random + 2 binds.
        assert_eq!(capture_target(0.02), 2.02);
        // A high floor: 4× binds.
        assert_eq!(capture_target(1.0), 4.0);
        assert_eq!(capture_target(0.0), 2.0);
    }
}
