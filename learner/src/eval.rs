//! Greedy evaluation (SPEC §5): a fixed number of episodes on env seeds apart from training's,
//! argmax actions (ε = `eval.epsilon`, 0 by default) and argmax Coordinator decisions.

use std::io::Write;

use comix::config::Config;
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
    pub episodes: usize,
    pub mean_team_return: f64,
    pub std_team_return: f64,
    /// Switch: share of episodes with every agent home.
    pub success_rate: Option<f64>,
    /// Predator-Prey: mean prey captured per episode.
    pub mean_captures: Option<f64>,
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
            let acted = policy.coordinate(&own, own.messages(), &present, &mut state, None);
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

/// Mean and population standard deviation.
pub fn mean_std(xs: &[f64]) -> (f64, f64) {
    if xs.is_empty() {
        return (0.0, 0.0);
    }
    let m = xs.iter().sum::<f64>() / xs.len() as f64;
    let v = xs.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / xs.len() as f64;
    (m, v.sqrt())
}
