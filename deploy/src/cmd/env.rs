use std::fs::File;
use std::io::{BufWriter, Write};

use anyhow::Context;
use comix::play::{PlaySummary, RolloutOptions, rollout_random};

use crate::cli::{EnvCommand, RolloutPolicy};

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
            print_summary(&config.name, &summary);
            if let Some(path) = trace {
                println!("trace: {}", path.display());
            }
            Ok(())
        }
        EnvCommand::Render {
            cfg,
            seed,
            episodes,
        } => {
            let config = crate::load_config(cfg.config.as_deref(), &cfg.set)?;
            let opts = RolloutOptions {
                episodes,
                seed: seed.unwrap_or(config.seed),
            };
            let stdout = std::io::stdout();
            let mut out = stdout.lock();
            let summary = rollout_random(&config.env, &opts, None, Some(&mut out))
                .context("rendering episodes")?;
            drop(out);
            print_summary(&config.name, &summary);
            Ok(())
        }
    }
}

fn print_summary(name: &str, s: &PlaySummary) {
    println!("{name}: {} episodes, random policy", s.episodes);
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
