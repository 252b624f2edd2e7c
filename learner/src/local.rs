//! The single-process trainer (`comix train --local`): E vectorised envs, acting, replay,
//! updates at a fixed replay ratio, periodic greedy evaluation, metrics and checkpoints.
//!
//! Read [`train`] top to bottom: it is the whole loop, one paragraph per phase.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use comix::config::Config;
use comix::explore::{ActionSelection, epsilon};
use comix::runner::Runner;

use crate::Error;
use crate::core::{Core, EpisodeRecord, TrainSummary};

/// Where and how to run.
#[derive(Clone, Debug)]
pub struct LocalOptions {
    /// The run's directory (`runs/<name>`).
    pub run_dir: PathBuf,
    /// Continue from the checkpoint in `run_dir`.
    pub resume: bool,
    /// Print a progress line to stderr.
    pub progress: bool,
}

/// Train until the budget `cfg.train.env_steps` is spent or `stop` is raised (Ctrl-C); leaves
/// a checkpoint either way.
pub fn train(cfg: &Config, opts: &LocalOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    let mut core = Core::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
    let env_seed = cfg
        .seed
        .wrapping_add(core.st.resumes.wrapping_mul(0x9e37_79b9));
    let mut runner = Runner::for_training(cfg, &core.policy, env_seed);
    let e_count = runner.n_envs() as u64;

    while !core.budget_spent() && !stop.load(Ordering::Relaxed) {
        // 1. Act in all E envs (ε-greedy / Boltzmann over Q; Gumbel or argmax Coordinator).
        let how = ActionSelection::training(&cfg.agent, core.st.env_steps, cfg.train.env_steps);
        let report = runner.step(&core.policy, how, cfg.agent.coord_sampling);

        // 2. Store the finished chunks; count the steps (they earn updates after warm-up).
        for (_, chunk) in report.chunks {
            core.push_chunk(chunk);
        }
        core.add_env_steps(e_count);

        // 3. Updates at the replay ratio; the acting policy follows every update.
        let mut updated = false;
        while core.update_due() {
            updated |= core.update_once()?.is_some();
        }
        if updated {
            core.sync_policy()?;
        }

        // 4. Finished episodes → metrics (and evaluation on its schedule).
        for ep in report.finished {
            let eps = f64::from(epsilon(&cfg.agent, core.st.env_steps, cfg.train.env_steps));
            let s = ep.summary;
            let rec = EpisodeRecord {
                team_return: s.team_return,
                length: s.length,
                agent_returns: s.agent_returns,
                success: s.success,
                captures: s.captures,
                listened_pairs: ep.listened_pairs,
                alive_pairs: ep.alive_pairs,
                actor: None,
                intents_missing: 0,
            };
            core.record_episode(&rec, &[("charts/epsilon", eps)])?;
        }
        core.maybe_progress("");
    }
    let interrupted = !core.budget_spent();
    core.finish(interrupted)
}
