//! The IC3Net baseline in one process (`comix train --local` with `agent.algo = "ic3net"`;
//! docs/design.md "Baselines"): every update plays one whole episode in each of `train.n_envs`
//! envs and takes one RMSprop step ([`comix::baseline::ic3net_train`]). Episodes, losses and
//! evaluations go to the same `metrics.jsonl`, `best/`, `policy.bin` and `summary.json` as a
//! CoMix run, so `comix plot`, `comix eval` and `comix summarize` read it alike. A checkpoint
//! (`checkpoint.bin`: counters, the sampling RNG, weights and RMSprop's state) is written after
//! every evaluation, every `train.checkpoint_every` updates and at the end; `--resume`
//! continues from it. An update plays whole episodes, so none is in flight at a checkpoint; a
//! resumed run's envs are seeded anew from the resume count, as a CoMix run's are.

use std::sync::atomic::{AtomicBool, Ordering};

use comix::baseline::ic3net::Ic3Dims;
use comix::baseline::ic3net_train::{Ic3Learner, make_envs, sampler};
use comix::config::Config;
use comix::play::{Outputs, PlaySummary};
use tracing::{info, warn};

use crate::Error;
use crate::checkpoint::{Checkpoint, TrainerState, write_atomic};
use crate::core::{TrainSummary, eval_seed, prepare_run_dir};
use crate::eval::evaluate_ic3net_to;
use crate::local::LocalOptions;
use crate::record::{EpisodeRecord, Recorder};

/// Train IC3Net until `cfg.train.env_steps` are played or `stop` is raised; `opts.resume`
/// continues the run in `opts.run_dir` from its checkpoint.
pub fn train(cfg: &Config, opts: &LocalOptions, stop: &AtomicBool) -> Result<TrainSummary, Error> {
    prepare_run_dir(cfg, &opts.run_dir, opts.resume)?;
    let dims = Ic3Dims::of(&cfg.env.info(), cfg.ic3net.hidden, cfg.ic3net.comm_passes);
    let mut learner = Ic3Learner::new(dims, cfg.ic3net, cfg.seed);
    // The trainer's RNG samples moves and gates, so the checkpoint carries it.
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
    if opts.resume {
        let ck = Checkpoint::load(&opts.run_dir)?;
        learner.load_state(&ck.learner)?;
        st = ck.trainer;
        st.resumes += 1;
        info!(
            env_steps = st.env_steps,
            updates = st.updates,
            "resumed from checkpoint"
        );
    }
    let mut rec = Recorder::new(cfg, &opts.run_dir, &st, opts.resume, opts.progress)?;
    let env_seed = cfg.seed.wrapping_add(st.resumes.wrapping_mul(0x9e37_79b9));
    let mut envs = make_envs(&cfg.env, cfg.train.n_envs, env_seed);
    let mut failures = 0u64;

    while st.env_steps < cfg.train.env_steps && !stop.load(Ordering::Relaxed) {
        // 1. One whole episode per env with the current weights, moves and gates sampled.
        let rollout = learner.play(&mut envs, false, &mut st.rng);
        // 2. One step on the batch's REINFORCE loss.
        let stats = learner.update(&rollout);
        st.env_steps += rollout.env_steps as u64;
        st.updates += 1;
        st.wall_s = rec.wall();
        let talk = f64::from(rollout.talk_rate);
        if st.updates.is_multiple_of(cfg.train.log_every.max(1)) {
            rec.train_values(
                &[
                    ("losses/ic3net", f64::from(stats.loss)),
                    ("ic3net/talk_rate", talk),
                ],
                &st,
            )?;
        }
        // 3. The episodes → metrics, and the evaluation on its schedule.
        let mut evaluated = false;
        for ep in rollout.episodes {
            st.episodes += 1;
            let record = EpisodeRecord {
                team_return: ep.team_return,
                length: ep.length,
                agent_returns: ep.agent_returns,
                success: ep.success,
                captures: ep.captures,
                listened_pairs: 0,
                alive_pairs: 0,
                actor: None,
                intents_missing: 0,
                intents_late: 0,
            };
            if rec.episode(&record, &[("ic3net/talk_rate", talk)], &st)? {
                evaluate_now(cfg, &learner, dims, &mut rec, &st)?;
                evaluated = true;
            }
        }
        // 4. A checkpoint after an evaluation and on the checkpoint schedule.
        if (evaluated || st.updates.is_multiple_of(cfg.train.checkpoint_every))
            && let Err(e) = checkpoint(&opts.run_dir, &learner, &st, rec.wall())
        {
            // The previous checkpoint is intact (written atomically): keep training, say so.
            failures += 1;
            warn!(error = %e, failures, "could not write the checkpoint; the previous one is kept and training goes on");
        }
        rec.maybe_progress(&st, "");
    }
    let interrupted = st.env_steps < cfg.train.env_steps;
    if rec.progress {
        rec.print_progress(&st, "");
        rec.finish_progress(&st);
    }
    checkpoint(&opts.run_dir, &learner, &st, rec.wall())?;
    let final_eval = if interrupted {
        None
    } else {
        Some(evaluate_now(cfg, &learner, dims, &mut rec, &st)?)
    };
    rec.flush()?;
    let summary = TrainSummary {
        env_steps: st.env_steps,
        updates: st.updates,
        episodes: st.episodes,
        wall_s: rec.wall(),
        interrupted,
        final_eval,
    };
    let text = serde_json::to_string_pretty(&summary).unwrap_or_default();
    write_atomic(&opts.run_dir.join("summary.json"), text.as_bytes())?;
    Ok(summary)
}

/// `checkpoint.bin` (counters, RNG, the learner's state) and `policy.bin`, each atomically.
pub(crate) fn checkpoint(
    run_dir: &std::path::Path,
    learner: &Ic3Learner,
    st: &TrainerState,
    wall_s: f64,
) -> Result<(), Error> {
    let dims = learner.policy_dims();
    let mut trainer = st.clone();
    trainer.wall_s = wall_s;
    Checkpoint {
        trainer,
        learner: learner.state_bytes()?,
        policy: learner.policy().to_bytes(dims)?,
    }
    .save(run_dir)
}

/// Evaluate the current weights (`eval.episodes` on the evaluation env seed), log it, and
/// keep a new best in `best/`.
pub(crate) fn evaluate_now(
    cfg: &Config,
    learner: &Ic3Learner,
    dims: Ic3Dims,
    rec: &mut Recorder,
    st: &TrainerState,
) -> Result<PlaySummary, Error> {
    let out = Outputs {
        trace: None,
        render: None,
        frames: None,
    };
    let ev = evaluate_ic3net_to(
        cfg,
        learner.policy(),
        cfg.eval.episodes,
        eval_seed(cfg),
        out,
    )?;
    if rec.evaluation(&ev, None, st)? {
        let bytes = learner.policy().to_bytes(dims)?;
        rec.save_best(cfg, &bytes, &ev, st)?;
    }
    Ok(ev)
}
