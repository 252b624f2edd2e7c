//! The single-process trainer (`comix train --local`): E vectorised envs, acting, replay,
//! updates at a fixed replay ratio, periodic greedy evaluation, metrics and checkpoints.
//!
//! Read [`train`] top to bottom: it is the whole loop, one paragraph per phase.

use std::path::PathBuf;
use std::sync::atomic::{AtomicBool, Ordering};

use comix::config::{Algo, Config};
use comix::explore::{ActionSelection, epsilon};
use comix::runner::Runner;

use crate::Error;
use crate::core::{Core, TrainSummary};
use crate::record::EpisodeRecord;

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

/// At most this many vectorised steps are acted in one go (a bound on how long Ctrl-C and the
/// progress line wait; at the default ratio and E = 8 an update is due every 6–7 steps).
const MAX_STEPS_AHEAD: u64 = 64;

/// Train until the budget `cfg.train.env_steps` is spent or `stop` is raised (Ctrl-C); leaves
/// a checkpoint either way.
pub fn train(cfg: &Config, opts: &LocalOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    match cfg.agent.algo {
        Algo::Ic3net => return crate::ic3net_local::train(cfg, opts, stop),
        Algo::Atoc => return crate::atoc_local::train(cfg, opts, stop),
        Algo::Comix => {}
    }
    let mut core = Core::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
    let env_seed = cfg
        .seed
        .wrapping_add(core.st.resumes.wrapping_mul(0x9e37_79b9));
    let mut runner = Runner::for_training(cfg, &core.policy, env_seed);
    let e_count = runner.n_envs() as u64;

    while !core.budget_spent() && !stop.load(Ordering::Relaxed) {
        // 1. Act in all E envs (ε-greedy / Boltzmann over Q; Gumbel or argmax Coordinator)
        //    for the steps until the next update comes due, while 3. the updates owed by the
        //    steps so far run beside them, at the replay ratio. The steps act on the policy
        //    from before those updates: one update behind, for the ≈ 6 steps between two
        //    updates at the default ratio and E = 8 (the cluster's actors lag more, at
        //    `weights_every = 2`). Updates come due at the same env steps as when acting one
        //    step at a time, and the order is fixed, so a run is reproducible.
        let left = cfg.train.env_steps.saturating_sub(core.st.env_steps);
        let k = core.steps_until_update(e_count, left.div_ceil(e_count).min(MAX_STEPS_AHEAD));
        let env0 = core.st.env_steps;
        let acting = core.policy.clone();
        let (reports, updated) = std::thread::scope(|s| {
            let steps = s.spawn(|| {
                comix::fast::serial(|| {
                    let mut reports = Vec::with_capacity(k as usize);
                    for i in 0..k {
                        if i > 0 && stop.load(Ordering::Relaxed) {
                            break;
                        }
                        let how = ActionSelection::training(
                            &cfg.agent,
                            env0 + i * e_count,
                            cfg.train.env_steps,
                        );
                        reports.push(runner.step(&acting, how, cfg.agent.coord_sampling));
                    }
                    reports
                })
            });
            let updated = core.run_due_updates();
            let reports = steps
                .join()
                .unwrap_or_else(|panic| std::panic::resume_unwind(panic));
            (reports, updated)
        });
        if updated? {
            core.sync_policy()?;
        }

        for report in reports {
            // 2. Store the finished chunks; count the steps (they earn updates after warm-up).
            for (slot, chunk) in report.chunks {
                core.push_chunk(slot as u64, chunk);
            }
            core.add_env_steps(e_count);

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
                    intents_late: 0,
                };
                core.record_episode(&rec, &[("charts/epsilon", eps)])?;
            }
            core.maybe_progress("");
        }
    }
    // The updates the last step earned, so the replay ratio holds exactly at the end.
    if core.run_due_updates()? {
        core.sync_policy()?;
    }
    let interrupted = !core.budget_spent();
    core.finish(interrupted)
}
