//! The ATOC baseline in one process (`comix train --local` with `agent.algo = "atoc"`;
//! docs/design.md "Baselines"): `train.n_envs` envs acted in step by step with ε-greedy moves
//! (`[agent]`'s schedule), their chunks and labelled thoughts into [`AtocCore`], which updates
//! at `atoc.ratio` per env step after the warm-up ([`comix::baseline::atoc_train`]) and writes
//! the same `metrics.jsonl`, `best/`, `policy.bin`, `checkpoint.bin` and `summary.json` as a
//! CoMix run, so `comix plot`, `comix eval` and `comix summarize` read it alike. `--resume`
//! continues from the checkpoint; episodes in flight restart, and the envs are seeded anew
//! from the resume count.

use std::sync::atomic::{AtomicBool, Ordering};

use comix::baseline::atoc_train::{AtocActReport, AtocActing};
use comix::config::Config;
use comix::explore::{ActionSelection, epsilon};

use crate::Error;
use crate::atoc_core::AtocCore;
use crate::core::TrainSummary;
use crate::local::LocalOptions;
use crate::record::EpisodeRecord;

/// Train ATOC until `cfg.train.env_steps` are played or `stop` is raised.
pub fn train(cfg: &Config, opts: &LocalOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    let mut core = AtocCore::new(cfg, &opts.run_dir, opts.resume, opts.progress)?;
    let env_seed = cfg
        .seed
        .wrapping_add(core.st.resumes.wrapping_mul(0x9e37_79b9));
    let mut acting = AtocActing::new(
        &cfg.env,
        &cfg.atoc,
        cfg.train.n_envs,
        env_seed,
        core.learner().policy(),
    );
    while core.st.env_steps < cfg.train.env_steps && !stop.load(Ordering::Relaxed) {
        step(cfg, &mut core, &mut acting)?;
    }
    let interrupted = core.st.env_steps < cfg.train.env_steps;
    core.finish(interrupted)
}

/// One step of every env, the updates it earned, its episodes recorded.
fn step(cfg: &Config, core: &mut AtocCore, acting: &mut AtocActing) -> Result<(), Error> {
    // 1. Act: ε-greedy on Q from `[agent]`'s schedule, groups every T steps.
    let how = ActionSelection::training(&cfg.agent, core.st.env_steps, cfg.train.env_steps);
    let AtocActReport { chunks, episodes } = acting.step(core.learner().policy(), how);
    core.add_acting(acting.take_stats());
    // 2. Store the closed chunks and the ended episodes' labelled thoughts.
    for (e, chunk) in chunks {
        let labelled = episodes
            .iter()
            .find(|ep| ep.env_slot == e)
            .map_or(&[][..], |ep| &ep.labelled[..]);
        core.store(chunk, labelled);
    }
    // 3. Count the steps; after the warm-up they earn updates at the ratio.
    core.add_env_steps(acting.n_envs() as u64);
    while core.update_due() {
        core.update_once()?;
    }
    // 4. The episodes → metrics, and the evaluation (and a checkpoint) on its schedule.
    let eps = f64::from(epsilon(&cfg.agent, core.st.env_steps, cfg.train.env_steps));
    for ep in episodes {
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
        core.record_episode(&record, &[("charts/epsilon", eps)])?;
    }
    core.maybe_progress("");
    Ok(())
}
