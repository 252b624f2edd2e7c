use std::fs::File;
use std::io::{BufWriter, Write};

use anyhow::Context;
use comix::env::make_env;
use comix::play::{Outputs, PlaySummary, RolloutOptions, UniformRandom, play, rollout_random};

use crate::cli::{EnvCommand, RolloutPolicy};
use crate::cmd::watch::TerminalAnimation;

pub(crate) fn run(cmd: EnvCommand) -> anyhow::Result<()> {
    match cmd {
        EnvCommand::Rollout {
            cfg,
            seed,
            episodes,
            policy: RolloutPolicy::Random,
            trace,
        } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            let opts = RolloutOptions {
                episodes,
                seed: seed.unwrap_or(config.seed),
            };
            let mut writer = match &trace {
                Some(path) => {
                    Some(BufWriter::new(File::create(path).with_context(|| {
                        format!("creating trace {}", path.display())
                    })?))
                }
                None => None,
            };
            let summary = rollout_random(
                &config.env,
                &opts,
                writer.as_mut().map(|w| w as &mut dyn Write),
                None,
            )
            .context("running episodes")?;
            if let Some(mut w) = writer {
                w.flush().context("writing trace")?;
            }
            print_summary(&config.name, "random policy", &summary);
            if let Some(path) = trace {
                println!("trace: {}", path.display());
            }
            Ok(())
        }
        EnvCommand::Render {
            cfg,
            checkpoint,
            fps,
            seed,
            episodes,
        } => {
            let mut anim;
            let (name, summary) = match &checkpoint {
                Some(dir) => {
                    let (config, policy) = crate::cmd::train::load_run_policy(dir, &cfg.set)?;
                    println!("{}", crate::cmd::train::describe_policy(dir));
                    anim = TerminalAnimation::new(config.env.name(), fps);
                    let seed = seed.unwrap_or_else(|| learner::core::eval_seed(&config));
                    let out = Outputs {
                        frames: Some(&mut anim),
                        ..Outputs::default()
                    };
                    let s = learner::eval::evaluate_to(&config, &policy, episodes, seed, out)
                        .context("rendering episodes")?;
                    (config.name, s)
                }
                None => {
                    let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
                    anim = TerminalAnimation::new(config.env.name(), fps);
                    let seed = seed.unwrap_or(config.seed);
                    let mut env = make_env(&config.env, seed);
                    let mut chooser = UniformRandom::new(seed);
                    let out = Outputs {
                        frames: Some(&mut anim),
                        ..Outputs::default()
                    };
                    let s = play(&mut env, &mut chooser, episodes, seed, out)
                        .context("rendering episodes")?;
                    (config.name, s)
                }
            };
            let policy = if checkpoint.is_some() {
                "the run's policy"
            } else {
                "random policy"
            };
            print_summary(&name, policy, &summary);
            Ok(())
        }
    }
}

fn print_summary(name: &str, policy: &str, s: &PlaySummary) {
    println!("{name}: {} episodes, {policy}", s.episodes);
    println!(
        "  team return   {:.3} ± {:.3}",
        s.mean_team_return, s.std_team_return
    );
    if let Some(rate) = s.success_rate {
        println!("  all home      {:.1} %", 100.0 * rate);
    }
    if let Some(c) = s.mean_captures {
        println!("  captures      {c:.3}");
    }
    println!("  mean length   {:.1}", s.mean_length);
}
