//! `comix train --local` and `comix eval`.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::Path;

use anyhow::Context;
use comix::model::Policy;
use learner::core::eval_seed;
use learner::eval::evaluate;
use learner::local::{LocalOptions, train};

use crate::cli::{EvalArgs, TrainArgs};
use crate::cmd::common::{print_eval, stop_flag};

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
        print_eval(&config, ev);
    }
    println!("results: {}", run_dir.display());
    Ok(())
}

pub(crate) fn run_eval(args: EvalArgs) -> anyhow::Result<()> {
    let dir: &Path = &args.checkpoint;
    let config = crate::load_config(Some(&dir.join("config.toml")), &args.set)?;
    let info = config.env.info();
    let bytes = learner::checkpoint::load_policy(dir)?;
    let policy = Policy::from_bytes(&config.agent, &info, &bytes)
        .with_context(|| format!("loading the policy of {}", dir.display()))?;
    let mut writer = match &args.trace {
        Some(p) => Some(BufWriter::new(
            File::create(p).with_context(|| format!("creating {}", p.display()))?,
        )),
        None => None,
    };
    let seed = args.seed.unwrap_or_else(|| eval_seed(&config));
    let ev = evaluate(
        &config,
        &policy,
        args.episodes,
        seed,
        writer.as_mut().map(|w| w as &mut dyn Write),
    )?;
    if let Some(mut w) = writer {
        w.flush().context("writing trace")?;
    }
    print_eval(&config, &ev);
    if args.json {
        println!("{}", serde_json::to_string(&ev)?);
    }
    Ok(())
}
