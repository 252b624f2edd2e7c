//! Environment configuration: the `[env]` table of a run config.
//!
//! Every `Default` is the thesis preset; [`SwitchConfig::reference`] and
//! [`PredatorPreyConfig::reference`] give the settings of the authors' Python release
//! (docs/design.md "Environments"). [`EnvConfig::validate`] reports every problem at once,
//! each message naming its key (`env.grid: …`).

use serde::{Deserialize, Serialize};

use super::{EnvInfo, N_ACTIONS};

/// Which environment a run uses, tagged by `kind` in TOML (`kind = "switch"` or
/// `kind = "predator_prey"`), the other keys of the table being that environment's config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum EnvConfig {
    /// The Switch corridor task (docs/design.md "Switch").
    Switch(SwitchConfig),
    /// The Predator-Prey pursuit task (docs/design.md "Predator-Prey").
    PredatorPrey(PredatorPreyConfig),
}

impl Default for EnvConfig {
    /// The thesis Switch preset.
    fn default() -> Self {
        EnvConfig::Switch(SwitchConfig::default())
    }
}

/// When the Switch start cells are drawn.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SwitchStarts {
    /// Drawn once from the env seed (at construction and again on every `reset(Some(seed))`),
    /// then kept for every episode of the run (thesis and release).
    #[default]
    PerRun,
    /// Drawn anew at every reset.
    PerEpisode,
    /// The release's `random_init = False` cells: (1,0), (5,0), (1,2), (5,2) for agents 0..3.
    Fixed,
}

/// Switch: 7×3 grid, two rooms joined by a one-cell corridor (docs/design.md "Switch").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SwitchConfig {
    /// Number of agents, 2..=4 (agents 0, 2 start left, 1, 3 start right).
    pub n_agents: usize,
    /// Horizon T in steps (thesis 250, release 500).
    pub horizon: usize,
    /// When the start cells are drawn.
    pub starts: SwitchStarts,
    /// Reward every not-done agent gets on a step without arrival (0 in thesis and release).
    pub step_cost: f32,
    /// Seed of the per-run start cells (`starts = "per_run"`): one draw shared by every env of
    /// the run — all training slots, every actor and the evaluation env — so that "drawn once
    /// per run" (docs/design.md "Switch") holds however many envs there are. Unset in a file: a loaded
    /// [`Config`](crate::config::Config) fills in the run's `seed`. `None` here: each env
    /// draws its starts from its own seed.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub start_seed: Option<u64>,
}

impl Default for SwitchConfig {
    /// The thesis preset (`configs/switch-thesis.toml`).
    fn default() -> Self {
        Self {
            n_agents: 4,
            horizon: 250,
            starts: SwitchStarts::PerRun,
            step_cost: 0.0,
            start_seed: None,
        }
    }
}

impl SwitchConfig {
    /// The release preset (`CoMix_switch`): as the thesis but with horizon 500.
    pub fn reference() -> Self {
        Self {
            horizon: 500,
            ..Self::default()
        }
    }
}

/// How the Predator-Prey predators start.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PredatorStart {
    /// All predators on one random start cell (release).
    #[default]
    Stacked,
    /// Each predator on its own random start cell, all cells distinct.
    Scattered,
}

/// Where the Predator-Prey start cells (prey **and** predators) are drawn from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum PreyStart {
    /// Uniform over the whole grid (thesis default): predators over the non-wall cells, prey over
    /// the non-wall cells without a predator.
    #[default]
    Uniform,
    /// As the release draws them: x and y uniform in `0..=X−2` (the last row and column are never
    /// drawn), rejected until not a wall (prey: and no predator there). Applies to the predator
    /// start cell too, since the release draws both the same way.
    Release,
}

/// Predator-Prey: predators chase randomly moving prey on a square grid (docs/design.md "Predator-Prey").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct PredatorPreyConfig {
    /// Number of predators (agents), 1..=64.
    pub n_agents: usize,
    /// Side of the square grid (thesis 16 / 18 / 20 for 4 / 8 / 16 agents).
    pub grid: usize,
    /// Number of prey at the start of an episode, 1..=256.
    pub n_prey: usize,
    /// View radius v: each agent sees a (2v+1)×(2v+1) window (thesis 3, release 2).
    pub view: usize,
    /// Solid wall block on `3 ≤ x < X−3`, `3 ≤ y < X−3` (release: on; needs grid ≥ 8).
    pub central_wall: bool,
    /// Stacked (release) or scattered predator starts.
    pub predator_start: PredatorStart,
    /// Start-cell area of prey and predators.
    pub prey_start: PreyStart,
    /// Horizon T in steps (500).
    pub horizon: usize,
    /// Reward every agent gets every step, added to tag and capture rewards (0).
    pub step_cost: f32,
    /// Paid to every agent standing on a live prey, once per prey and step (0.1, the release;
    /// the pursuit task the release follows pays 0.01). REFERENCE-IMPLEMENTATION.md §16.
    pub tag_reward: f32,
    /// Paid to every agent on a cell of a captured prey's neighbourhood (5, the release).
    pub capture_reward: f32,
}

impl Default for PredatorPreyConfig {
    /// The thesis preset for 4 agents (`configs/predator_prey_4.toml`).
    fn default() -> Self {
        Self::thesis(4)
    }
}

impl PredatorPreyConfig {
    /// Thesis preset: grid 16 / 18 / 20 for up to 4 / up to 8 / more agents, 16 prey, 7×7 view,
    /// no wall, stacked predators, uniform start cells, horizon 500.
    pub fn thesis(n_agents: usize) -> Self {
        let grid = match n_agents {
            0..=4 => 16,
            5..=8 => 18,
            _ => 20,
        };
        Self {
            n_agents,
            grid,
            n_prey: 16,
            view: 3,
            central_wall: false,
            predator_start: PredatorStart::Stacked,
            prey_start: PreyStart::Uniform,
            horizon: 500,
            step_cost: 0.0,
            tag_reward: 0.1,
            capture_reward: 5.0,
        }
    }

    /// Release preset (`CoMix_predator_prey_{4,8,16}`): grid 12 / 14 / 16 for up to 4 / up to
    /// 8 / more agents, 16 prey, 5×5 view, central wall block, stacked predators, start cells drawn
    /// as the release does, horizon 500.
    pub fn reference(n_agents: usize) -> Self {
        let grid = match n_agents {
            0..=4 => 12,
            5..=8 => 14,
            _ => 16,
        };
        Self {
            grid,
            view: 2,
            central_wall: true,
            prey_start: PreyStart::Release,
            ..Self::thesis(n_agents)
        }
    }

    /// Observation length: own position (2) + prey, agent and obstacle views (3·(2v+1)²).
    pub fn obs_dim(&self) -> usize {
        let s = 2 * self.view + 1;
        2 + 3 * s * s
    }

    /// Whether cell (x, y) is a wall under this config.
    pub fn is_wall(&self, x: usize, y: usize) -> bool {
        let g = self.grid;
        self.central_wall && g >= 8 && (3..g - 3).contains(&x) && (3..g - 3).contains(&y)
    }

    /// Exclusive upper bound of the start-cell coordinates on each axis.
    pub(crate) fn start_bound(&self) -> usize {
        match self.prey_start {
            PreyStart::Uniform => self.grid,
            PreyStart::Release => self.grid.saturating_sub(1),
        }
    }

    /// Number of non-wall cells start cells may be drawn from.
    pub(crate) fn start_cells(&self) -> usize {
        let b = self.start_bound();
        (0..b)
            .flat_map(|x| (0..b).map(move |y| (x, y)))
            .filter(|&(x, y)| !self.is_wall(x, y))
            .count()
    }
}

impl EnvConfig {
    /// The environment's name as the trace schema writes it: `"switch"` or `"predator_prey"`.
    pub fn name(&self) -> &'static str {
        match self {
            EnvConfig::Switch(_) => "switch",
            EnvConfig::PredatorPrey(_) => "predator_prey",
        }
    }

    /// Sizes of the environment this config builds, without building it.
    pub fn info(&self) -> EnvInfo {
        let (n_agents, obs_dim, episode_limit) = match self {
            EnvConfig::Switch(c) => (c.n_agents, super::switch::OBS_DIM, c.horizon),
            EnvConfig::PredatorPrey(c) => (c.n_agents, c.obs_dim(), c.horizon),
        };
        EnvInfo {
            n_agents,
            n_actions: N_ACTIONS,
            obs_dim,
            state_dim: n_agents * obs_dim,
            episode_limit,
        }
    }

    /// Every problem of this config, each naming its key (`env.<key>: …`); empty = valid.
    pub fn validate(&self) -> Vec<String> {
        let mut p = Vec::new();
        let mut check = |ok: bool, msg: String| {
            if !ok {
                p.push(msg);
            }
        };
        match self {
            EnvConfig::Switch(c) => {
                check(
                    (2..=4).contains(&c.n_agents),
                    format!(
                        "env.n_agents: Switch supports 2..=4 agents, got {}",
                        c.n_agents
                    ),
                );
                check(
                    c.horizon >= 1,
                    format!("env.horizon: must be ≥ 1, got {}", c.horizon),
                );
                check(
                    c.step_cost.is_finite(),
                    format!("env.step_cost: must be finite, got {}", c.step_cost),
                );
            }
            EnvConfig::PredatorPrey(c) => {
                check(
                    (1..=64).contains(&c.n_agents),
                    format!(
                        "env.n_agents: Predator-Prey supports 1..=64 agents, got {}",
                        c.n_agents
                    ),
                );
                let grid_ok = (4..=64).contains(&c.grid);
                check(
                    grid_ok,
                    format!("env.grid: must be in 4..=64, got {}", c.grid),
                );
                check(
                    c.view >= 1 && 2 * c.view < 2 * c.grid,
                    format!(
                        "env.view: must be ≥ 1 with a window 2·view+1 ≤ 2·grid = {}, got view {}",
                        2 * c.grid,
                        c.view
                    ),
                );
                check(
                    (1..=256).contains(&c.n_prey),
                    format!("env.n_prey: must be in 1..=256, got {}", c.n_prey),
                );
                check(
                    c.horizon >= 1,
                    format!("env.horizon: must be ≥ 1, got {}", c.horizon),
                );
                check(
                    c.step_cost.is_finite(),
                    format!("env.step_cost: must be finite, got {}", c.step_cost),
                );
                for (key, v) in [
                    ("tag_reward", c.tag_reward),
                    ("capture_reward", c.capture_reward),
                ] {
                    check(v.is_finite(), format!("env.{key}: must be finite, got {v}"));
                }
                check(
                    !c.central_wall || c.grid >= 8,
                    format!(
                        "env.central_wall: the block 3 ≤ x,y < grid−3 needs grid ≥ 8, got grid {}",
                        c.grid
                    ),
                );
                if grid_ok {
                    let free = c.start_cells();
                    let need = match c.predator_start {
                        PredatorStart::Stacked => 2,
                        PredatorStart::Scattered => c.n_agents + 1,
                    };
                    check(
                        free >= need,
                        format!(
                            "env.predator_start: {:?} starts need {need} free start cells \
                             (predators plus one for prey), the grid has {free}",
                            c.predator_start
                        ),
                    );
                }
            }
        }
        p
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_thesis_presets() {
        let s = SwitchConfig::default();
        assert_eq!(
            (s.n_agents, s.horizon, s.starts),
            (4, 250, SwitchStarts::PerRun)
        );
        assert_eq!(SwitchConfig::reference().horizon, 500);
        let p = PredatorPreyConfig::default();
        assert_eq!(
            (p.n_agents, p.grid, p.n_prey, p.view, p.central_wall),
            (4, 16, 16, 3, false)
        );
        assert_eq!(p.obs_dim(), 149);
        assert_eq!(PredatorPreyConfig::thesis(8).grid, 18);
        assert_eq!(PredatorPreyConfig::thesis(16).grid, 20);
        let r = PredatorPreyConfig::reference(16);
        assert_eq!(
            (r.grid, r.view, r.central_wall, r.obs_dim()),
            (16, 2, true, 77)
        );
        assert!(EnvConfig::default().validate().is_empty());
        for n in [4, 8, 16] {
            assert!(
                EnvConfig::PredatorPrey(PredatorPreyConfig::thesis(n))
                    .validate()
                    .is_empty()
            );
            assert!(
                EnvConfig::PredatorPrey(PredatorPreyConfig::reference(n))
                    .validate()
                    .is_empty()
            );
        }
    }

    #[test]
    fn info_sizes() {
        let i = EnvConfig::default().info();
        assert_eq!(
            i,
            EnvInfo {
                n_agents: 4,
                n_actions: 5,
                obs_dim: 5,
                state_dim: 20,
                episode_limit: 250
            }
        );
        let i = EnvConfig::PredatorPrey(PredatorPreyConfig::reference(16)).info();
        assert_eq!((i.obs_dim, i.state_dim, i.episode_limit), (77, 1232, 500));
    }

    #[test]
    fn validate_names_every_problem() {
        let c = EnvConfig::Switch(SwitchConfig {
            n_agents: 17,
            horizon: 0,
            ..Default::default()
        });
        let p = c.validate();
        assert_eq!(p.len(), 2, "{p:?}");
        assert_eq!(p[0], "env.n_agents: Switch supports 2..=4 agents, got 17");
        assert!(p[1].starts_with("env.horizon:"));

        let c = EnvConfig::PredatorPrey(PredatorPreyConfig {
            n_agents: 0,
            grid: 3,
            n_prey: 0,
            view: 0,
            horizon: 0,
            central_wall: true,
            step_cost: f32::NAN,
            tag_reward: f32::INFINITY,
            capture_reward: f32::NAN,
            ..Default::default()
        });
        let p = c.validate();
        for key in [
            "n_agents",
            "grid",
            "view",
            "n_prey",
            "horizon",
            "step_cost",
            "tag_reward",
            "capture_reward",
            "central_wall",
        ] {
            assert!(
                p.iter().any(|m| m.starts_with(&format!("env.{key}:"))),
                "{key} missing in {p:?}"
            );
        }

        let c = EnvConfig::PredatorPrey(PredatorPreyConfig {
            n_agents: 15,
            grid: 4,
            predator_start: PredatorStart::Scattered,
            ..Default::default()
        });
        assert!(c.validate().is_empty());
        let c = EnvConfig::PredatorPrey(PredatorPreyConfig {
            n_agents: 15,
            grid: 4,
            predator_start: PredatorStart::Scattered,
            prey_start: PreyStart::Release,
            ..Default::default()
        });
        let p = c.validate();
        assert!(
            p.len() == 1 && p[0].starts_with("env.predator_start:"),
            "{p:?}"
        );
        let c = EnvConfig::PredatorPrey(PredatorPreyConfig {
            view: 4,
            grid: 4,
            ..Default::default()
        });
        assert!(c.validate()[0].starts_with("env.view:"));
        let c = EnvConfig::PredatorPrey(PredatorPreyConfig {
            view: 3,
            grid: 4,
            ..Default::default()
        });
        assert!(c.validate().is_empty());
    }

    #[test]
    fn serde_round_trip_and_unknown_keys() {
        let c: EnvConfig = toml::from_str(
            "kind = \"predator_prey\"\nn_agents = 8\ngrid = 18\nprey_start = \"release\"\n",
        )
        .expect("valid toml");
        let EnvConfig::PredatorPrey(p) = &c else {
            panic!("wrong kind")
        };
        assert_eq!(
            (p.n_agents, p.grid, p.prey_start, p.view),
            (8, 18, PreyStart::Release, 3)
        );
        let text = toml::to_string(&c).expect("serialises");
        let back: EnvConfig = toml::from_str(&text).expect("round trip");
        assert_eq!(back, c);
        let c: EnvConfig =
            toml::from_str("kind = \"switch\"\nstarts = \"fixed\"\n").expect("valid");
        assert_eq!(
            c,
            EnvConfig::Switch(SwitchConfig {
                starts: SwitchStarts::Fixed,
                ..Default::default()
            })
        );
        assert!(toml::from_str::<EnvConfig>("kind = \"switch\"\ngrid = 3\n").is_err());
        assert!(
            toml::from_str::<EnvConfig>("kind = \"switch\"\nstarts = \"sometimes\"\n").is_err()
        );
        assert!(toml::from_str::<EnvConfig>("kind = \"maze\"\n").is_err());
    }
}
