//! A uniform-random policy run: the random floor of docs/design.md "Evaluation and the random floor", and a trace/frame dump for
//! replaying and debugging an environment.

use std::io::Write;

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{EnvConfig, MultiAgentEnv, N_ACTIONS, make_env, slot_seed};

/// What to run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RolloutOptions {
    /// Episodes to play.
    pub episodes: usize,
    /// Seeds the env (and, derived from it, the action RNG).
    pub seed: u64,
}

/// Statistics over the episodes of a rollout.
#[derive(Clone, Debug, PartialEq)]
pub struct RolloutSummary {
    /// Episodes played.
    pub episodes: usize,
    /// Mean team return (sum over agents of their episode returns).
    pub mean_team_return: f64,
    /// Population standard deviation of the team return.
    pub std_team_return: f64,
    /// Switch: fraction of episodes with every agent home.
    pub success_rate: Option<f64>,
    /// Predator-Prey: mean prey captured per episode.
    pub mean_captures: Option<f64>,
    /// Mean episode length in steps.
    pub mean_length: f64,
}

/// Derives the action RNG's seed from the rollout seed, apart from the env's own stream.
fn action_seed(seed: u64) -> u64 {
    slot_seed(seed ^ 0xA5A5_5A5A_C3C3_3C3C, 0)
}

/// Plays `opts.episodes` episodes of `cfg` with actions uniform over the 5 actions.
///
/// The env is `make_env(cfg, opts.seed)`; the first episode starts with `reset(Some(opts.seed))`,
/// later ones with `reset(None)`. Actions come from a separate Xoshiro256++ seeded from
/// `opts.seed`, drawn for every agent every step (done agents' draws are passed and ignored).
/// `trace` gets one JSON line per reset and per step; `render` gets a header line
/// (`episode e t=… actions=[…] rewards=[…]`) and a text frame per reset and per step.
///
/// # Errors
/// Whatever writing to `trace` or `render` returns.
///
/// # Panics
/// If the config is invalid.
pub fn rollout_random(
    cfg: &EnvConfig,
    opts: &RolloutOptions,
    mut trace: Option<&mut dyn Write>,
    mut render: Option<&mut dyn Write>,
) -> std::io::Result<RolloutSummary> {
    let mut env = make_env(cfg, opts.seed);
    let n = env.info().n_agents;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(action_seed(opts.seed));
    let mut actions = vec![0usize; n];
    let mut rewards = vec![0f32; n];
    let (mut team, mut lengths, mut successes, mut captures) = (Vec::new(), 0.0, 0usize, 0.0);
    let mut any_success = false;
    let mut any_captures = false;

    for ep in 0..opts.episodes {
        env.reset(if ep == 0 { Some(opts.seed) } else { None });
        let episode = ep as u64;
        if let Some(w) = trace.as_deref_mut() {
            writeln!(w, "{}", env.trace_reset(episode))?;
        }
        if let Some(w) = render.as_deref_mut() {
            writeln!(w, "episode {episode} t=0 reset")?;
            w.write_all(env.render().as_bytes())?;
        }
        loop {
            for a in &mut actions {
                *a = rng.random_range(0..N_ACTIONS as u32) as usize;
            }
            let out = env.step(&actions);
            let over = out.episode_over();
            rewards.copy_from_slice(out.rewards);
            if let Some(w) = render.as_deref_mut() {
                writeln!(
                    w,
                    "episode {episode} t={} actions={actions:?} rewards={:?}",
                    env.t(),
                    rewards
                )?;
                w.write_all(env.render().as_bytes())?;
            }
            if let Some(w) = trace.as_deref_mut() {
                writeln!(w, "{}", env.trace_step(episode, &actions))?;
            }
            if over {
                break;
            }
        }
        let s = env.episode_summary();
        team.push(f64::from(s.team_return));
        lengths += s.length as f64;
        if let Some(ok) = s.success {
            any_success = true;
            successes += usize::from(ok);
        }
        if let Some(c) = s.captures {
            any_captures = true;
            captures += f64::from(c);
        }
    }

    let k = opts.episodes.max(1) as f64;
    let mean = team.iter().sum::<f64>() / k;
    let var = team.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / k;
    Ok(RolloutSummary {
        episodes: opts.episodes,
        mean_team_return: mean,
        std_team_return: var.sqrt(),
        success_rate: any_success.then(|| successes as f64 / k),
        mean_captures: any_captures.then(|| captures / k),
        mean_length: lengths / k,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{PredatorPreyConfig, SwitchConfig, SwitchStarts};

    fn traced(cfg: &EnvConfig, episodes: usize, seed: u64) -> (RolloutSummary, String) {
        let mut buf = Vec::new();
        let s = rollout_random(
            cfg,
            &RolloutOptions { episodes, seed },
            Some(&mut buf),
            None,
        )
        .expect("in memory");
        (s, String::from_utf8(buf).expect("utf-8"))
    }

    fn configs() -> Vec<EnvConfig> {
        vec![
            EnvConfig::Switch(SwitchConfig {
                horizon: 60,
                ..Default::default()
            }),
            EnvConfig::Switch(SwitchConfig {
                horizon: 60,
                starts: SwitchStarts::PerEpisode,
                ..Default::default()
            }),
            EnvConfig::PredatorPrey(PredatorPreyConfig {
                horizon: 40,
                ..Default::default()
            }),
            EnvConfig::PredatorPrey(PredatorPreyConfig {
                horizon: 40,
                ..PredatorPreyConfig::reference(8)
            }),
        ]
    }

    #[test]
    fn same_seed_same_trace_different_seed_different_trace() {
        for cfg in configs() {
            let (sa, a) = traced(&cfg, 3, 17);
            let (sb, b) = traced(&cfg, 3, 17);
            assert_eq!(a, b, "{}", cfg.name());
            assert_eq!(sa, sb);
            let (_, c) = traced(&cfg, 3, 18);
            assert_ne!(a, c, "{}", cfg.name());
        }
    }

    #[test]
    fn trace_schema() {
        for cfg in configs() {
            let (s, text) = traced(&cfg, 2, 3);
            let lines: Vec<serde_json::Value> = text
                .lines()
                .map(|l| serde_json::from_str(l).expect("one JSON object per line"))
                .collect();
            let resets: Vec<&serde_json::Value> =
                lines.iter().filter(|l| l["kind"] == "reset").collect();
            assert_eq!(resets.len(), 2);
            assert_eq!(lines.len() as f64, 2.0 + 2.0 * s.mean_length);
            let n = cfg.info().n_agents;
            for r in &resets {
                assert_eq!(r["env"], cfg.name());
                assert_eq!(r["t"], 0);
                assert_eq!(r["agents"].as_array().map(Vec::len), Some(n));
                assert_eq!(
                    r["obs"][0].as_array().map(Vec::len),
                    Some(cfg.info().obs_dim)
                );
                assert!(r["walls"].is_array() && r["grid"].is_array() && r["horizon"].is_u64());
                assert!(if cfg.name() == "switch" {
                    r["goals"].is_array()
                } else {
                    r["prey"].is_array()
                });
            }
            let first_step = &lines[1];
            assert_eq!(first_step["kind"], "step");
            assert_eq!(first_step["t"], 1);
            for key in ["actions", "agents", "rewards", "done", "obs"] {
                assert_eq!(first_step[key].as_array().map(Vec::len), Some(n), "{key}");
            }
            assert!(first_step["terminated"].is_boolean() && first_step["truncated"].is_boolean());
            let last = lines.last().expect("lines");
            assert!(last["terminated"] == true || last["truncated"] == true);
        }
    }

    #[test]
    fn reset_with_seed_reproduces_an_episode_after_others() {
        for cfg in configs() {
            let mut env = make_env(&cfg, 5);
            let play = |env: &mut crate::env::AnyEnv| {
                let mut lines = vec![env.trace_reset(0).to_string()];
                for k in 0..25usize {
                    let acts: Vec<usize> =
                        (0..env.info().n_agents).map(|i| (i + 2 * k) % 5).collect();
                    let over = env.step(&acts).episode_over();
                    lines.push(env.trace_step(0, &acts).to_string());
                    if over {
                        break;
                    }
                }
                lines
            };
            env.reset(Some(1234));
            let first = play(&mut env);
            for _ in 0..3 {
                env.reset(None);
                play(&mut env);
            }
            env.reset(Some(1234));
            assert_eq!(play(&mut env), first, "{}", cfg.name());
            // A fresh env built with another seed and reset with 1234 agrees too.
            let mut other = make_env(&cfg, 999);
            other.reset(Some(1234));
            assert_eq!(play(&mut other), first, "{}", cfg.name());
        }
    }

    #[test]
    fn random_floors_are_plausible() {
        // Switch, thesis preset: random ≈ 11 team return (docs/design.md "Evaluation and the random floor"), rarely all home.
        let s = rollout_random(
            &EnvConfig::default(),
            &RolloutOptions {
                episodes: 200,
                seed: 1,
            },
            None,
            None,
        )
        .expect("no io");
        assert!((5.0..20.0).contains(&s.mean_team_return), "{s:?}");
        assert!(s.success_rate.expect("switch") < 0.2);
        assert!(s.mean_captures.is_none());
        // Predator-Prey reference 12×12 / 4 agents: 0.55 ± 0.80 captures (docs/design.md "Evaluation and the random floor").
        let cfg = EnvConfig::PredatorPrey(PredatorPreyConfig::reference(4));
        let s = rollout_random(
            &cfg,
            &RolloutOptions {
                episodes: 100,
                seed: 1,
            },
            None,
            None,
        )
        .expect("no io");
        let c = s.mean_captures.expect("pp");
        assert!((0.2..1.2).contains(&c), "{s:?}");
        assert_eq!(s.mean_length, 500.0);
    }

    #[test]
    fn render_writes_a_header_and_frame_per_step() {
        let cfg = EnvConfig::Switch(SwitchConfig {
            horizon: 4,
            ..Default::default()
        });
        let mut frames = Vec::new();
        rollout_random(
            &cfg,
            &RolloutOptions {
                episodes: 1,
                seed: 0,
            },
            None,
            Some(&mut frames),
        )
        .expect("no io");
        let text = String::from_utf8(frames).expect("utf-8");
        assert_eq!(
            text.lines()
                .filter(|l| l.starts_with("episode 0 t="))
                .count(),
            5
        );
        assert_eq!(text.lines().count(), 5 * 4);
        assert!(text.contains("episode 0 t=4 actions=["));
    }
}
