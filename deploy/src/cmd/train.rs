//! `comix train --local` and `comix eval`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use comix::config::Config;
use comix::model::Policy;
use comix::play::{Frame, FrameSink, Outputs};
use learner::core::eval_seed;
use learner::local::{LocalOptions, train};

use crate::cli::{EvalArgs, TrainArgs};
use crate::cmd::common::{print_eval, print_run_report, stop_flag};
use crate::cmd::watch::{GifWriter, TerminalAnimation};

/// Raise a flag on Ctrl-C (the loops poll it between steps and leave a checkpoint).
/// `comix train --local` (or resume): one process trains, evaluates and writes the run.
pub(crate) fn run_train(args: TrainArgs) -> anyhow::Result<()> {
    let (config, run_dir, resume) = match &args.resume {
        Some(dir) => {
            let path = dir.join("config.toml");
            let cfg = crate::load_config(Some(&path), &args.cfg.set)?;
            (cfg, dir.clone(), true)
        }
        None => {
            let mut set = args.cfg.set.clone();
            if let Some(seed) = args.seed {
                set.push(format!("seed={seed}"));
            }
            let cfg = crate::load_config(args.cfg.config.as_deref(), &set)?;
            let dir = args.runs.join(&cfg.name);
            (cfg, dir, false)
        }
    };
    // Held until this run ends (a second trainer or learner on it fails here).
    let _lock = learner::core::RunLock::acquire(&run_dir)?;
    if !resume && run_dir.join(learner::checkpoint::CHECKPOINT_FILE).exists() && !args.overwrite {
        anyhow::bail!(
            "{} already holds a run; use --resume {} to continue it, --overwrite to start over, or --set name=OTHER",
            run_dir.display(),
            run_dir.display()
        );
    }
    if !resume && args.overwrite {
        learner::core::clear_run_outputs(&run_dir);
    }
    let stop = stop_flag()?;
    let opts = LocalOptions {
        run_dir: run_dir.clone(),
        resume,
        progress: !args.quiet,
    };
    let summary = train(&config, &opts, &stop)?;
    println!(
        "{}: {} env steps, {} updates, {} episodes in {:.1} s{}",
        config.name,
        summary.env_steps,
        summary.updates,
        summary.episodes,
        summary.wall_s,
        if summary.interrupted {
            " (interrupted; resume with --resume)"
        } else {
            ""
        }
    );
    if let Some(ev) = &summary.final_eval {
        print_run_report(&config, &run_dir, ev);
    }
    println!("results: {}", run_dir.display());
    if summary.interrupted {
        return Err(crate::Interrupted.into());
    }
    Ok(())
}

pub(crate) fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let dir: &Path = &args.checkpoint;
    let config = crate::load_config(Some(&dir.join("config.toml")), &args.set)?;
    let policy = learner::eval::RunPolicy::load(&config, dir)
        .with_context(|| format!("loading the policy of {}", dir.display()))?;
    println!("{}", describe_policy(dir));
    let watching = args.render || args.gif.is_some();
    let episodes = args.episodes.unwrap_or(if watching { 1 } else { 100 });
    anyhow::ensure!(
        episodes >= 1,
        "--episodes {episodes}: evaluate at least one episode"
    );
    let mut writer = match &args.trace {
        Some(p) => Some(BufWriter::new(
            File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let mut terminal = args
        .render
        .then(|| TerminalAnimation::new(config.env.name(), args.fps));
    let mut gif = match &args.gif {
        Some(p) => Some(GifWriter::create(p, args.fps)?),
        None => None,
    };
    let mut both = Tee(
        terminal.as_mut().map(|t| t as &mut dyn FrameSink),
        gif.as_mut().map(|g| g as &mut dyn FrameSink),
    );
    let seed = args.seed.unwrap_or_else(|| eval_seed(&config));
    let out = Outputs {
        trace: writer.as_mut().map(|w| w as &mut dyn Write),
        render: None,
        frames: watching.then_some(&mut both as &mut dyn FrameSink),
    };
    let ev = learner::eval::evaluate_run_to(&config, &policy, episodes, seed, out)?;
    if let Some(mut w) = writer {
        w.flush().context("writing trace")?;
    }
    if let (Some(g), Some(path)) = (gif, &args.gif) {
        let frames = g.frames();
        g.finish()?;
        println!("gif: {} ({frames} frames)", path.display());
    }
    print_eval(&config, &ev);
    if args.json {
        println!("{}", serde_json::to_string(&ev)?);
    }
    Ok(())
}

/// A run directory's config (plus `set`) and the policy in it.
pub(crate) fn load_run_policy(dir: &Path, set: &[String]) -> anyhow::Result<(Config, Policy)> {
    let config = crate::load_config(Some(&dir.join("config.toml")), set)?;
    anyhow::ensure!(
        config.agent.algo == comix::config::Algo::Comix,
        "{} is a run of agent.algo = {}: `comix eval --checkpoint {}` plays it (with --render, --gif, --trace); this command takes CoMix runs",
        dir.display(),
        config.agent.algo.name(),
        dir.display()
    );
    let info = config.env.info();
    let bytes = learner::checkpoint::load_policy(dir)?;
    let policy = Policy::from_bytes(&config.agent, &info, &bytes)
        .with_context(|| format!("loading the policy of {}", dir.display()))?;
    Ok((config, policy))
}

/// Which policy a directory holds: a run's best (and when), its final one, or its latest
/// checkpoint's.
pub(crate) fn describe_policy(dir: &Path) -> String {
    if let Some(b) = read_best_record(dir) {
        return format!(
            "policy: the best of its run, {} (evaluated at {} env steps, update {}: {:.2})",
            dir.display(),
            b.env_steps,
            b.updates,
            b.eval.mean_team_return
        );
    }
    let summary = std::fs::read_to_string(dir.join("summary.json"))
        .ok()
        .and_then(|t| serde_json::from_str::<learner::core::TrainSummary>(&t).ok());
    match summary {
        Some(s) if !s.interrupted => format!(
            "policy: the final one of {} ({} env steps, {} updates)",
            dir.display(),
            s.env_steps,
            s.updates
        ),
        _ => format!(
            "policy: the latest checkpoint of {} (the run is unfinished or was interrupted)",
            dir.display()
        ),
    }
}

/// `dir/best.json`, when `dir` is a run's `best/`.
fn read_best_record(dir: &Path) -> Option<learner::record::BestRecord> {
    let text = std::fs::read_to_string(dir.join("best.json")).ok()?;
    serde_json::from_str(&text).ok()
}

/// Two optional frame sinks fed the same frames.
pub(crate) struct Tee<'a>(
    pub(crate) Option<&'a mut dyn FrameSink>,
    pub(crate) Option<&'a mut dyn FrameSink>,
);

impl FrameSink for Tee<'_> {
    fn frame(&mut self, f: &Frame<'_>) -> std::io::Result<()> {
        if let Some(a) = self.0.as_deref_mut() {
            a.frame(f)?;
        }
        if let Some(b) = self.1.as_deref_mut() {
            b.frame(f)?;
        }
        Ok(())
    }
}
