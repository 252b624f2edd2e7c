//! Greedy evaluation (docs/design.md "Evaluation and the random floor"): a fixed number of episodes on env seeds apart from training's,
//! argmax actions (ε = `eval.epsilon`, 0 by default) and argmax Coordinator decisions
//! (`eval.listen = all | none` overrides them, as a diagnostic).

use std::io::Write;

use std::path::Path;

use comix::baseline::atoc::{AtocDims, AtocNet};
use comix::baseline::atoc_act::{AtocChooser, GroupRule};
use comix::baseline::ic3net::{Ic3Chooser, Ic3Dims, Ic3Net};
use comix::config::{Algo, Config};
use comix::env::{MultiAgentEnv, make_env};
use comix::model::{Policy, default_device};
use comix::play::{GreedyPolicy, Outputs, PlaySummary, play};

use crate::Error;
use crate::checkpoint::load_policy;

/// The trained policy of a run directory, whichever method trained it (`agent.algo`).
pub enum RunPolicy {
    /// CoMix: greedy actions and listening.
    Comix(Box<Policy>),
    /// IC3Net: moves and gates sampled, as its authors act (docs/design.md "Baselines").
    Ic3net(Box<Ic3Net>),
    /// ATOC: greedy moves and the attention unit's thresholded decisions.
    Atoc(Box<AtocNet>),
}

impl RunPolicy {
    /// `dir/policy.bin` (a run's or its `best/`) as the policy of `cfg`'s method.
    pub fn load(cfg: &Config, dir: &Path) -> Result<Self, Error> {
        let bytes = load_policy(dir)?;
        let info = cfg.env.info();
        Ok(match cfg.agent.algo {
            Algo::Comix => Self::Comix(Box::new(Policy::from_bytes(&cfg.agent, &info, &bytes)?)),
            Algo::Ic3net => {
                let dims = Ic3Dims::of(&info, cfg.ic3net.hidden, cfg.ic3net.comm_passes);
                Self::Ic3net(Box::new(Ic3Net::from_bytes(
                    dims,
                    &bytes,
                    &default_device(),
                )?))
            }
            Algo::Atoc => {
                let dims = AtocDims::of(&info, cfg.atoc.thought);
                Self::Atoc(Box::new(AtocNet::from_bytes(
                    dims,
                    &bytes,
                    &default_device(),
                )?))
            }
        })
    }
}

/// [`evaluate_to`] for either method.
pub fn evaluate_run_to(
    cfg: &Config,
    policy: &RunPolicy,
    episodes: usize,
    seed: u64,
    out: Outputs<'_>,
) -> Result<PlaySummary, Error> {
    match policy {
        RunPolicy::Comix(p) => evaluate_to(cfg, p, episodes, seed, out),
        RunPolicy::Ic3net(net) => evaluate_ic3net_to(cfg, net, episodes, seed, out),
        RunPolicy::Atoc(net) => evaluate_atoc_to(cfg, net, episodes, seed, out),
    }
}

/// ATOC's evaluation: `episodes` episodes on env seed `seed`, greedy moves (ε-greedy with
/// `eval.epsilon > 0`) and the attention unit's decisions by its threshold, the groups formed
/// as in training (docs/design.md "Baselines").
pub fn evaluate_atoc_to(
    cfg: &Config,
    net: &AtocNet,
    episodes: usize,
    seed: u64,
    out: Outputs<'_>,
) -> Result<PlaySummary, Error> {
    let mut env = make_env(&cfg.env, seed);
    let dims = AtocDims::of(&env.info(), cfg.atoc.thought);
    let rule = GroupRule::new(&cfg.atoc, &cfg.env);
    let mut chooser = AtocChooser::new(
        net.clone(),
        dims,
        rule,
        cfg.eval.epsilon,
        seed,
        &default_device(),
    );
    play(&mut env, &mut chooser, episodes, seed, out).map_err(|e| {
        Error::io(
            "writing the episodes' output",
            std::path::Path::new("<eval>"),
            e,
        )
    })
}

/// IC3Net's evaluation: `episodes` episodes on env seed `seed`, moves and gates sampled with
/// an RNG seeded from `seed`.
pub fn evaluate_ic3net_to(
    cfg: &Config,
    net: &Ic3Net,
    episodes: usize,
    seed: u64,
    out: Outputs<'_>,
) -> Result<PlaySummary, Error> {
    let mut env = make_env(&cfg.env, seed);
    let info = env.info();
    let dims = Ic3Dims::of(&info, cfg.ic3net.hidden, cfg.ic3net.comm_passes);
    let mut chooser = Ic3Chooser::new(net.clone(), dims, seed, &default_device());
    play(&mut env, &mut chooser, episodes, seed, out).map_err(|e| {
        Error::io(
            "writing the episodes' output",
            std::path::Path::new("<eval>"),
            e,
        )
    })
}

/// Run `episodes` evaluation episodes of `policy` on `cfg.env` with env seed `seed`, writing
/// the trace schema of `comix env rollout` to `trace` if given (the driver: [`comix::play`]).
pub fn evaluate(
    cfg: &Config,
    policy: &comix::model::Policy,
    episodes: usize,
    seed: u64,
    trace: Option<&mut dyn Write>,
) -> Result<PlaySummary, Error> {
    let out = Outputs {
        trace,
        render: None,
        frames: None,
    };
    evaluate_to(cfg, policy, episodes, seed, out)
}

/// [`evaluate`] with every output of [`comix::play::play`] (trace, text frames, frame sink:
/// `comix eval --render`, `--gif`).
pub fn evaluate_to(
    cfg: &Config,
    policy: &comix::model::Policy,
    episodes: usize,
    seed: u64,
    out: Outputs<'_>,
) -> Result<PlaySummary, Error> {
    let mut env = make_env(&cfg.env, seed);
    let info = env.info();
    let mut chooser = GreedyPolicy::new(policy, &cfg.eval, info.n_agents, info.n_actions, seed);
    play(&mut env, &mut chooser, episodes, seed, out).map_err(|e| {
        Error::io(
            "writing the episodes' output",
            std::path::Path::new("<eval>"),
            e,
        )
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

#[cfg(test)]
mod tests {
    use std::path::Path;

    use comix::config::EvalListen;
    use comix::model::Policy;
    use comix::play::listen_bias;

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
