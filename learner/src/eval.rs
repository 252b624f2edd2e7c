//! Greedy evaluation (docs/design.md "Evaluation and the random floor"): a fixed number of episodes on env seeds apart from training's,
//! argmax actions (ε = `eval.epsilon`, 0 by default) and argmax Coordinator decisions
//! (`eval.listen = all | none` overrides them, as a diagnostic).

use std::io::Write;

use comix::config::{Config, EvalListen};
use comix::env::{MultiAgentEnv, make_env};
use comix::explore::{ActionSelection, select_actions};
use comix::model::{Policy, RecurrentState};
use comix::runner::fill_present;
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::{Deserialize, Serialize};

use crate::Error;

/// What an evaluation measured.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EvalSummary {
    /// Episodes evaluated.
    pub episodes: usize,
    /// Mean team return (sum of the agents' returns) per episode (`eval/team_return`).
    pub mean_team_return: f64,
    /// Population standard deviation of the team return (`eval/team_return_std`).
    pub std_team_return: f64,
    /// Switch: share of episodes with every agent home.
    pub success_rate: Option<f64>,
    /// Predator-Prey: mean prey captured per episode.
    pub mean_captures: Option<f64>,
    /// Mean episode length in env steps (`eval/episode_length`).
    pub mean_length: f64,
    /// Listened pairs / alive pairs over all steps.
    pub coord_rate: f64,
}

/// Run `episodes` evaluation episodes of `policy` on `cfg.env` with env seed `seed`, writing
/// the trace schema of `comix env rollout` to `trace` if given.
pub fn evaluate(
    cfg: &Config,
    policy: &Policy,
    episodes: usize,
    seed: u64,
    mut trace: Option<&mut dyn Write>,
) -> Result<EvalSummary, Error> {
    let mut env = make_env(&cfg.env, seed);
    let info = env.info();
    let n = info.n_agents;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed ^ 0xe7a1);
    let how = if cfg.eval.epsilon > 0.0 {
        ActionSelection::EpsilonGreedy(cfg.eval.epsilon)
    } else {
        ActionSelection::Greedy
    };
    let bias = listen_bias(cfg.eval.listen, n);
    let mut state = RecurrentState::zeros(1, n, policy.hidden_len());
    let mut present = vec![false; n * n];
    let mut actions = vec![0usize; n];
    let mut alive = vec![true; n];
    let mut obs = vec![0.0f32; n * info.obs_dim];
    let (mut returns, mut lengths) = (Vec::new(), Vec::new());
    let (mut successes, mut captures) = (0usize, 0u64);
    let (mut listened, mut alive_pairs) = (0u64, 0u64);
    let trace_err = |e| Error::io("writing trace", std::path::Path::new("<trace>"), e);
    for ep in 0..episodes {
        env.reset(if ep == 0 { Some(seed) } else { None });
        state.reset_row(0);
        if let Some(w) = trace.as_mut() {
            writeln!(w, "{}", env.trace_reset(ep as u64)).map_err(trace_err)?;
        }
        loop {
            obs.copy_from_slice(env.obs());
            for (a, d) in alive.iter_mut().zip(env.done()) {
                *a = !d;
            }
            fill_present(&alive, n, &mut present);
            let own = policy.self_step(&obs, &mut state);
            let acted =
                policy.coordinate(&own, own.messages(), &present, &mut state, bias.as_deref());
            select_actions(
                acted.q(),
                info.n_actions,
                n,
                &alive,
                how,
                &mut rng,
                &mut actions,
            );
            let a = alive.iter().filter(|&&x| x).count() as u64;
            alive_pairs += a * a.saturating_sub(1);
            listened += acted.listen().iter().filter(|&&l| l).count() as u64;
            let over = env.step(&actions).episode_over();
            if let Some(w) = trace.as_mut() {
                writeln!(w, "{}", env.trace_step(ep as u64, &actions)).map_err(trace_err)?;
            }
            if over {
                break;
            }
        }
        let s = env.episode_summary();
        returns.push(f64::from(s.team_return));
        lengths.push(s.length as f64);
        successes += usize::from(s.success == Some(true));
        captures += u64::from(s.captures.unwrap_or(0));
    }
    let (mean, std) = mean_std(&returns);
    let k = episodes.max(1) as f64;
    Ok(EvalSummary {
        episodes,
        mean_team_return: mean,
        std_team_return: std,
        success_rate: (env.name() == "switch").then(|| successes as f64 / k),
        mean_captures: (env.name() == "predator_prey").then(|| captures as f64 / k),
        mean_length: lengths.iter().sum::<f64>() / k,
        coord_rate: if alive_pairs == 0 {
            0.0
        } else {
            listened as f64 / alive_pairs as f64
        },
    })
}

/// The fixed perturbation of the Coordinator's two logits `[1, n, n, 2]` that overrides its
/// argmax (`coordinate` adds it, as it adds Gumbel noise while training): +10³⁰ on "listen"
/// listens to every present peer, +10³⁰ on "ignore" to none; `None` keeps the argmax.
fn listen_bias(listen: EvalListen, n: usize) -> Option<Vec<f32>> {
    let pair: [f32; 2] = match listen {
        EvalListen::Coordinator => return None,
        EvalListen::All => [0.0, 1e30],
        EvalListen::Nobody => [1e30, 0.0],
    };
    Some(pair.repeat(n * n))
}

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (0.0, 0.0);
    }
    let m = xs.iter().sum::<f64>() / xs.len() as f64;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / xs.len() as f64;
    (m, v.sqrt())
}

#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::*;

    fn policy_and_config(listen: &str) -> (Config, Policy) {
        let text = format!(
            "name = \"listen\"\nseed = 5\n[env]\nkind = \"switch\"\nn_agents = 3\nhorizon = 12\n\
             [agent]\nhidden = 8\ncoord_hidden = 8\nmixer_hidden = 4\n\
             [eval]\nepisodes = 4\nlisten = \"{listen}\"\n"
        );
        let cfg = Config::from_toml_str(&text, Path::new("listen.toml"), &[]).unwrap();
        let policy = Policy::new(&cfg.agent, &cfg.env.info(), 17);
        (cfg, policy)
    }

    #[test]
    fn listen_overrides_the_coordinators_decisions() {
        let rate = |listen: &str| {
            let (cfg, policy) = policy_and_config(listen);
            evaluate(&cfg, &policy, cfg.eval.episodes, 9, None).unwrap()
        };
        let (all, none, coord) = (rate("all"), rate("none"), rate("coordinator"));
        assert_eq!(all.coord_rate, 1.0, "{all:?}");
        assert_eq!(none.coord_rate, 0.0, "{none:?}");
        // The default is the plain argmax: the same as passing no bias at all.
        let (cfg, policy) = policy_and_config("coordinator");
        assert_eq!(cfg.eval.listen, EvalListen::Coordinator);
        assert_eq!(listen_bias(cfg.eval.listen, 3), None);
        assert_eq!(
            evaluate(&cfg, &policy, 4, 9, None).unwrap(),
            coord,
            "deterministic per seed"
        );
    }

    #[test]
    fn an_unknown_listen_value_is_a_config_error_naming_the_key() {
        let text = "[eval]\nlisten = \"sometimes\"\n";
        let err = Config::from_toml_str(text, Path::new("bad.toml"), &[])
            .unwrap_err()
            .to_string();
        assert!(err.contains("listen") && err.contains("bad.toml"), "{err}");
    }
}
