//! The uniform-random policy: the random floor of docs/design.md "Evaluation and the random
//! floor", and a trace/frame dump for replaying and debugging an environment.

use std::io::Write;

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use super::{Chooser, Listening, Outputs, PlaySummary, play};
use crate::env::{EnvConfig, N_ACTIONS, make_env, slot_seed};

/// What to run.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct RolloutOptions {
    /// Episodes to play.
    pub episodes: usize,
    /// Seeds the env (and, derived from it, the action RNG).
    pub seed: u64,
}

/// Actions uniform over the 5, drawn for every agent every step (done agents' draws are passed
/// and ignored), from a Xoshiro256++ of their own.
pub struct UniformRandom {
    rng: Xoshiro256PlusPlus,
}

impl UniformRandom {
    /// Draws seeded from the rollout seed, apart from the env's own stream.
    pub fn new(seed: u64) -> Self {
        Self {
            rng: Xoshiro256PlusPlus::seed_from_u64(slot_seed(seed ^ 0xA5A5_5A5A_C3C3_3C3C, 0)),
        }
    }
}

impl Chooser for UniformRandom {
    fn choose(&mut self, _obs: &[f32], _done: &[bool], actions: &mut [usize]) -> Listening {
        for a in actions.iter_mut() {
            *a = self.rng.random_range(0..N_ACTIONS as u32) as usize;
        }
        Listening::default()
    }
}

/// Plays `opts.episodes` episodes of `cfg` with [`UniformRandom`] actions: the env is
/// `make_env(cfg, opts.seed)` and [`play`] runs it; `trace` gets one JSON line per reset and
/// per step, `render` a header line and a text frame per reset and per step.
///
/// # Errors
/// Whatever writing to `trace` or `render` returns.
///
/// # Panics
/// If the config is invalid.
pub fn rollout_random(
    cfg: &EnvConfig,
    opts: &RolloutOptions,
    trace: Option<&mut dyn Write>,
    render: Option<&mut dyn Write>,
) -> std::io::Result<PlaySummary> {
    let mut env = make_env(cfg, opts.seed);
    let mut chooser = UniformRandom::new(opts.seed);
    play(
        &mut env,
        &mut chooser,
        opts.episodes,
        opts.seed,
        Outputs {
            // The two writers' lifetimes differ; shorten both to this call's.
            trace: trace.map(|w| w as &mut dyn Write),
            render: render.map(|w| w as &mut dyn Write),
            frames: None,
        },
    )
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{MultiAgentEnv, PredatorPreyConfig, SwitchConfig, SwitchStarts};

    fn traced(cfg: &EnvConfig, episodes: usize, seed: u64) -> (PlaySummary, String) {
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
