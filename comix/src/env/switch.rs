//! Switch (docs/design.md "Switch"): a 7×3 grid, rooms at x ∈ {0,1} and x ∈ {5,6}, joined by a
//! one-cell-wide corridor whose row is redrawn at every reset. Agents 0 and 2 start in the left
//! room and must reach (6,0) and (6,2); agents 1 and 3 start in the right room and must reach
//! (0,0) and (0,2). Only one agent fits through the corridor at a time, and an agent that reached
//! its goal stays there and blocks it.
//!
//! The grid is stored padded by one blocked cell on every side (`(x+1)·5 + (y+1)`), so a move is
//! one add and one byte test: walls, the edge and every agent are "blocked".

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{Value, json};

use super::common::{agent_symbol, cell_json, f32s_json, obs_json, round2};
use super::{
    EnvInfo, EpisodeSummary, MultiAgentEnv, N_ACTIONS, STAY, Scene, StepOutcome, SwitchConfig,
    SwitchStarts,
};

/// Observation length: `[x/6, y/2, |gx/6 − x/6|, |gy/2 − y/2|, t/T]` (rounded as the release).
pub(crate) const OBS_DIM: usize = 5;

const W: usize = 7;
const H: usize = 3;
/// Padded column height (y + 2): the stride of x in a padded index.
const PH: usize = H + 2;
/// Padded cell count.
const NP: usize = (W + 2) * PH;
const MAX_AGENTS: usize = 4;
/// Goal ("switch") of agent i.
const GOALS: [(usize, usize); MAX_AGENTS] = [(6, 0), (0, 0), (6, 2), (0, 2)];
const LEFT_ROOM: [(usize, usize); 6] = [(0, 0), (1, 0), (0, 1), (1, 1), (0, 2), (1, 2)];
const RIGHT_ROOM: [(usize, usize); 6] = [(5, 0), (6, 0), (5, 1), (6, 1), (5, 2), (6, 2)];
/// The release's `random_init = False` starts.
const FIXED_STARTS: [(usize, usize); MAX_AGENTS] = [(1, 0), (5, 0), (1, 2), (5, 2)];
/// Padded-index displacement of each action (0 = x+1, 1 = y−1, 2 = x−1, 3 = y+1, 4 = stay).
const DELTA: [isize; N_ACTIONS] = [PH as isize, -1, -(PH as isize), 1, 0];

const fn idx(x: usize, y: usize) -> usize {
    (x + 1) * PH + y + 1
}

const fn xy(i: usize) -> (usize, usize) {
    (i / PH - 1, i % PH - 1)
}

/// Corridor columns are walls except on the corridor row.
fn is_wall(x: usize, y: usize, corridor: usize) -> bool {
    (2..=4).contains(&x) && y != corridor
}

/// Salt of the per-run start draw (`start_seed`), apart from any env's own stream.
const START_SALT: u64 = 0x5747_4348_5354_5254;

/// Agents 0, 2 get an ordered pair of distinct left-room cells, agents 1, 3 one of the right.
fn draw_starts(rng: &mut Xoshiro256PlusPlus) -> [usize; MAX_AGENTS] {
    fn pair(rng: &mut Xoshiro256PlusPlus) -> (usize, usize) {
        let a = rng.random_range(0..6u32) as usize;
        let b = rng.random_range(0..5u32) as usize;
        (a, if b >= a { b + 1 } else { b })
    }
    let (a, b) = pair(rng);
    let (c, d) = pair(rng);
    [LEFT_ROOM[a], RIGHT_ROOM[c], LEFT_ROOM[b], RIGHT_ROOM[d]].map(|(x, y)| idx(x, y))
}

/// The Switch environment (docs/design.md "Switch").
pub struct Switch {
    n: usize,
    horizon: usize,
    starts_mode: SwitchStarts,
    /// Seed of the per-run start cells (`None`: the env's own seed at each seeded reset).
    start_seed: Option<u64>,
    step_cost: f64,
    rng: Xoshiro256PlusPlus,
    /// Padded start cell of each agent (kept across episodes unless `PerEpisode`).
    starts: [usize; MAX_AGENTS],
    /// Row of the corridor in this episode.
    corridor: usize,
    /// 1 = wall, outside the grid or occupied by an agent. `[NP]`
    blocked: [u8; NP],
    /// Padded cell of each agent.
    pos: [usize; MAX_AGENTS],
    goal: [usize; MAX_AGENTS],
    /// The four position entries of agent i's observation on each padded cell, precomputed
    /// with the release's rounding. `[agent][cell]`
    pos_obs: [[[f32; 4]; NP]; MAX_AGENTS],
    obs: Vec<f32>,
    rewards: Vec<f32>,
    done: Vec<bool>,
    returns: Vec<f64>,
    /// Agents on their goal.
    home: usize,
    t: usize,
    terminated: bool,
    truncated: bool,
}

impl Switch {
    /// Builds a Switch env seeded with `seed`, already reset (per-run starts drawn from `seed`).
    ///
    /// # Panics
    /// If the config is invalid (see [`EnvConfig::validate`](super::EnvConfig::validate)).
    pub fn new(cfg: &SwitchConfig, seed: u64) -> Self {
        let problems = super::EnvConfig::Switch(cfg.clone()).validate();
        assert!(
            problems.is_empty(),
            "invalid Switch config: {}",
            problems.join("; ")
        );
        let n = cfg.n_agents;
        let mut pos_obs = [[[0f32; 4]; NP]; MAX_AGENTS];
        for (table, &(gx, gy)) in pos_obs.iter_mut().zip(GOALS.iter()) {
            // docs/design.md "Switch": distances are differences of already-rounded numbers, not re-rounded.
            let (rgx, rgy) = (round2(gx as f64 / 6.0), round2(gy as f64 / 2.0));
            for x in 0..W {
                for y in 0..H {
                    let (rx, ry) = (round2(x as f64 / 6.0), round2(y as f64 / 2.0));
                    table[idx(x, y)] = [
                        rx as f32,
                        ry as f32,
                        (rgx - rx).abs() as f32,
                        (rgy - ry).abs() as f32,
                    ];
                }
            }
        }
        let mut env = Self {
            n,
            horizon: cfg.horizon,
            starts_mode: cfg.starts,
            step_cost: f64::from(cfg.step_cost),
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            start_seed: cfg.start_seed,
            starts: FIXED_STARTS.map(|(x, y)| idx(x, y)),
            corridor: 0,
            blocked: [1; NP],
            pos: [0; MAX_AGENTS],
            goal: GOALS.map(|(x, y)| idx(x, y)),
            pos_obs,
            obs: vec![0.0; n * OBS_DIM],
            rewards: vec![0.0; n],
            done: vec![false; n],
            returns: vec![0.0; n],
            home: 0,
            t: 0,
            terminated: false,
            truncated: false,
        };
        env.reset(Some(seed));
        env
    }

    /// Opens the rooms and the corridor row, then marks the agents' cells.
    fn rebuild_blocked(&mut self) {
        self.blocked = [1; NP];
        for x in 0..W {
            for y in 0..H {
                if !is_wall(x, y, self.corridor) {
                    self.blocked[idx(x, y)] = 0;
                }
            }
        }
        for &p in &self.pos[..self.n] {
            self.blocked[p] = 1;
        }
    }

    /// Arrival reward at step `t` (1-based, after increment): `5 + round2(5·(T−t)/T)`.
    fn arrival_reward(&self) -> f64 {
        let (t, big_t) = (self.t, self.horizon);
        5.0 + round2((5 * (big_t - t)) as f64 / big_t as f64)
    }

    fn write_obs(&mut self) {
        let time = (self.t as f64 / self.horizon as f64) as f32;
        for (i, row) in self.obs.chunks_exact_mut(OBS_DIM).enumerate() {
            row[..4].copy_from_slice(&self.pos_obs[i][self.pos[i]]);
            row[4] = time;
        }
    }

    fn outcome(&self) -> StepOutcome<'_> {
        StepOutcome {
            rewards: &self.rewards,
            done: &self.done,
            terminated: self.terminated,
            truncated: self.truncated,
        }
    }

    /// The start cell of each agent, `(x, y)`.
    pub fn starts(&self) -> Vec<(usize, usize)> {
        self.starts[..self.n].iter().map(|&p| xy(p)).collect()
    }

    /// The corridor row of the current episode.
    pub fn corridor_row(&self) -> usize {
        self.corridor
    }

    /// Current cell of each agent, `(x, y)`.
    pub fn positions(&self) -> Vec<(usize, usize)> {
        self.pos[..self.n].iter().map(|&p| xy(p)).collect()
    }

    fn walls(&self) -> Value {
        let mut cells = Vec::new();
        for x in 0..W {
            for y in 0..H {
                if is_wall(x, y, self.corridor) {
                    cells.push(cell_json(x, y));
                }
            }
        }
        Value::Array(cells)
    }

    fn agents_json(&self) -> Value {
        Value::Array(
            self.positions()
                .into_iter()
                .map(|(x, y)| cell_json(x, y))
                .collect(),
        )
    }

    /// Test hook: put the agents on `cells` with `corridor` open, at t = 0 with nobody done.
    #[cfg(test)]
    pub(crate) fn place(&mut self, corridor: usize, cells: &[(usize, usize)]) {
        assert_eq!(cells.len(), self.n);
        self.corridor = corridor;
        for (p, &(x, y)) in self.pos.iter_mut().zip(cells) {
            assert!(!is_wall(x, y, corridor));
            *p = idx(x, y);
        }
        self.rebuild_blocked();
        self.done.fill(false);
        self.returns.fill(0.0);
        (self.home, self.t, self.terminated, self.truncated) = (0, 0, false, false);
        self.write_obs();
    }
}

impl MultiAgentEnv for Switch {
    fn name(&self) -> &'static str {
        "switch"
    }

    fn info(&self) -> EnvInfo {
        EnvInfo {
            n_agents: self.n,
            n_actions: N_ACTIONS,
            obs_dim: OBS_DIM,
            state_dim: self.n * OBS_DIM,
            episode_limit: self.horizon,
        }
    }

    fn reset(&mut self, seed: Option<u64>) {
        // Draw order (part of the determinism contract): starts (if due), then the corridor row.
        if let Some(s) = seed {
            self.rng = Xoshiro256PlusPlus::seed_from_u64(s);
            if self.starts_mode == SwitchStarts::PerRun {
                match self.start_seed {
                    // The run's shared draw, apart from this env's stream.
                    Some(run) => {
                        let mut rng = Xoshiro256PlusPlus::seed_from_u64(run ^ START_SALT);
                        self.starts = draw_starts(&mut rng);
                    }
                    None => self.starts = draw_starts(&mut self.rng),
                }
            }
        }
        if self.starts_mode == SwitchStarts::PerEpisode {
            self.starts = draw_starts(&mut self.rng);
        }
        self.corridor = self.rng.random_range(0..H as u32) as usize;
        self.pos = self.starts;
        self.rebuild_blocked();
        self.rewards.fill(0.0);
        self.done.fill(false);
        self.returns.fill(0.0);
        (self.home, self.t, self.terminated, self.truncated) = (0, 0, false, false);
        self.write_obs();
    }

    fn step(&mut self, actions: &[usize]) -> StepOutcome<'_> {
        assert_eq!(actions.len(), self.n, "Switch::step: one action per agent");
        if self.terminated || self.truncated {
            self.rewards.fill(0.0);
            return self.outcome();
        }
        self.t += 1;

        // Sequential moves in index order: each agent sees the cells lower-index agents already
        // left or entered in this step. Done agents stay on their goal (and keep blocking it).
        for (i, &a) in actions.iter().enumerate() {
            if self.done[i] {
                self.rewards[i] = 0.0;
                continue;
            }
            assert!(
                a < N_ACTIONS,
                "Switch::step: action {a} of agent {i} is not in 0..5"
            );
            let from = self.pos[i];
            if a != STAY {
                // `from` is an inner cell and the padding is one cell wide: `to` stays in 0..NP.
                let to = from.wrapping_add_signed(DELTA[a]);
                if self.blocked[to] == 0 {
                    self.blocked[from] = 0;
                    self.blocked[to] = 1;
                    self.pos[i] = to;
                }
            }
            // Arrival replaces the step cost with the urgency bonus 5 + round2(5·(T−t)/T).
            let r = if self.pos[i] == self.goal[i] {
                self.done[i] = true;
                self.home += 1;
                self.arrival_reward()
            } else {
                self.step_cost
            };
            self.rewards[i] = r as f32;
            self.returns[i] += r;
        }

        self.terminated = self.home == self.n;
        if self.t >= self.horizon {
            self.done.fill(true);
            self.truncated = !self.terminated;
        }
        self.write_obs();
        self.outcome()
    }

    fn obs(&self) -> &[f32] {
        &self.obs
    }

    fn done(&self) -> &[bool] {
        &self.done
    }

    fn t(&self) -> usize {
        self.t
    }

    fn episode_summary(&self) -> EpisodeSummary {
        EpisodeSummary::from_returns(self.t, &self.returns, Some(self.home == self.n), None)
    }

    fn trace_reset(&self, episode: u64) -> Value {
        json!({
            "kind": "reset",
            "episode": episode,
            "env": self.name(),
            "t": self.t,
            "horizon": self.horizon,
            "grid": [W, H],
            "walls": self.walls(),
            "agents": self.agents_json(),
            "goals": Value::Array(self.goal[..self.n].iter().map(|&g| { let (x, y) = xy(g); cell_json(x, y) }).collect()),
            "obs": obs_json(&self.obs, OBS_DIM),
        })
    }

    fn trace_step(&self, episode: u64, actions: &[usize]) -> Value {
        json!({
            "kind": "step",
            "episode": episode,
            "t": self.t,
            "actions": actions,
            "agents": self.agents_json(),
            "rewards": f32s_json(&self.rewards),
            "done": self.done,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "obs": obs_json(&self.obs, OBS_DIM),
        })
    }

    /// Rows y = 0..2 top to bottom: `#` wall, `.` free, `0`–`3` agents, `a`–`d` the goal of
    /// agent 0–3 while nobody stands on it.
    fn scene(&self) -> Scene {
        let mut sc = Scene::empty(W, H);
        for y in 0..H {
            for x in 0..W {
                sc.walls[y * W + x] = is_wall(x, y, self.corridor);
            }
        }
        sc.agents = self.positions();
        sc.goals = self.goal[..self.n].iter().map(|&g| xy(g)).collect();
        sc
    }

    fn render(&self) -> String {
        let mut s = String::with_capacity((W + 1) * H);
        for y in 0..H {
            for x in 0..W {
                let c = idx(x, y);
                let ch = if let Some(i) = self.pos[..self.n].iter().position(|&p| p == c) {
                    agent_symbol(i)
                } else if let Some(i) = self.goal[..self.n].iter().position(|&g| g == c) {
                    (b'a' + i as u8) as char
                } else if is_wall(x, y, self.corridor) {
                    '#'
                } else {
                    '.'
                };
                s.push(ch);
            }
            s.push('\n');
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn env(horizon: usize, starts: SwitchStarts) -> Switch {
        Switch::new(
            &SwitchConfig {
                horizon,
                starts,
                ..Default::default()
            },
            7,
        )
    }

    fn row(e: &Switch, i: usize) -> &[f32] {
        &e.obs()[i * OBS_DIM..(i + 1) * OBS_DIM]
    }

    #[test]
    fn fixed_start_observations() {
        let e = env(250, SwitchStarts::Fixed);
        assert_eq!(e.positions(), vec![(1, 0), (5, 0), (1, 2), (5, 2)]);
        // Agent 0 at (1,0), goal (6,0): [round2(1/6), round2(0/2), |1.0 − 0.17|, |0 − 0|, 0/250].
        let d = (1.0f64 - 0.17) as f32;
        assert_eq!(row(&e, 0), &[0.17, 0.0, d, 0.0, 0.0]);
        // Agent 1 at (5,0), goal (0,0): |0 − 0.83| = 0.83.
        assert_eq!(row(&e, 1), &[0.83, 0.0, 0.83, 0.0, 0.0]);
        // Agent 2 at (1,2), goal (6,2).
        assert_eq!(row(&e, 2), &[0.17, 1.0, d, 0.0, 0.0]);
        assert_eq!(row(&e, 3), &[0.83, 1.0, 0.83, 0.0, 0.0]);
        assert!((d - 0.83).abs() < 1e-7);
    }

    #[test]
    fn observation_of_a_placed_agent_and_time() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(1, &[(3, 1), (6, 1), (1, 1), (4, 1)]);
        // Agent 0 at (3,1), goal (6,0): [0.5, 0.5, |1 − 0.5|, |0 − 0.5|, 0].
        assert_eq!(row(&e, 0), &[0.5, 0.5, 0.5, 0.5, 0.0]);
        // Agent 3 at (4,1), goal (0,2): [round2(4/6) = 0.67, 0.5, |0 − 0.67|, |1 − 0.5|].
        assert_eq!(row(&e, 3), &[0.67, 0.5, 0.67, 0.5, 0.0]);
        // Agent 1 at (6,1), goal (0,0): [1.0, 0.5, 1.0, 0.5].
        assert_eq!(row(&e, 1), &[1.0, 0.5, 1.0, 0.5, 0.0]);
        e.step(&[STAY; 4]);
        assert_eq!(row(&e, 0)[4], (1.0f64 / 250.0) as f32);
        assert_eq!(e.state(), e.obs());
    }

    #[test]
    fn walls_and_edges_block() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(2, &[(1, 0), (6, 1), (0, 1), (5, 1)]);
        // Agent 0 into the corridor column wall (2,0); agent 1 across the right edge;
        // agent 2 across the left edge; agent 3 into the wall (4,1).
        e.step(&[0, 0, 2, 2]);
        assert_eq!(e.positions(), vec![(1, 0), (6, 1), (0, 1), (5, 1)]);
        e.step(&[1, 3, 1, 3]); // y−1 off the top edge for agent 0; others move inside rooms
        assert_eq!(e.positions(), vec![(1, 0), (6, 2), (0, 0), (5, 2)]);
    }

    #[test]
    fn sequential_order_frees_cells_for_higher_indices_only() {
        let mut e = env(250, SwitchStarts::Fixed);
        // Agent 0 leaves (1,1) first, agent 1 enters it in the same step: succeeds.
        e.place(1, &[(1, 1), (2, 1), (5, 0), (6, 2)]);
        e.step(&[2, 2, STAY, STAY]);
        assert_eq!(&e.positions()[..2], &[(0, 1), (1, 1)]);
        // Reverse: agent 0 tries to enter (1,1) before agent 1 left it: blocked; agent 1 moves.
        e.place(1, &[(2, 1), (1, 1), (5, 0), (6, 2)]);
        e.step(&[2, 2, STAY, STAY]);
        assert_eq!(&e.positions()[..2], &[(2, 1), (0, 1)]);
        // Two agents aiming at one free cell: the lower index wins.
        e.place(1, &[(0, 0), (0, 2), (5, 0), (6, 2)]);
        e.step(&[3, 1, STAY, STAY]);
        assert_eq!(&e.positions()[..2], &[(0, 1), (0, 2)]);
    }

    #[test]
    fn finished_agent_stays_and_blocks() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(0, &[(5, 0), (0, 1), (6, 1), (5, 2)]);
        // Agent 0 reaches (6,0); agent 2 (moving later) tries to enter it: blocked.
        let out = e.step(&[0, STAY, 1, STAY]);
        assert_eq!(out.done, &[true, false, false, false]);
        assert_eq!(out.rewards, &[9.98, 0.0, 0.0, 0.0]);
        assert_eq!(e.positions()[2], (6, 1));
        // A done agent's action is ignored (even an out-of-range one); it keeps blocking.
        let out = e.step(&[2, STAY, 1, STAY]);
        assert_eq!(out.rewards, &[0.0; 4]);
        assert_eq!(e.positions()[0], (6, 0));
        assert_eq!(e.positions()[2], (6, 1));
        e.step(&[99, STAY, 1, STAY]);
        assert_eq!(e.positions()[0], (6, 0));
    }

    #[test]
    fn urgency_reward_at_first_and_last_step() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(0, &[(5, 0), (0, 1), (1, 2), (5, 2)]);
        // t = 1: 5 + round2(5·249/250) = 5 + 4.98.
        let out = e.step(&[0, STAY, STAY, STAY]);
        assert_eq!(out.rewards[0], 9.98f32);
        assert!(!out.episode_over());

        e.place(0, &[(5, 0), (1, 0), (1, 2), (5, 2)]);
        for _ in 0..249 {
            assert!(!e.step(&[STAY; 4]).episode_over());
        }
        // t = T = 250: 5 + round2(0) = 5; the horizon ends the episode, not everyone is home.
        let out = e.step(&[0, 2, STAY, STAY]);
        assert_eq!(out.rewards, &[5.0, 5.0, 0.0, 0.0]);
        assert_eq!(out.done, &[true; 4]);
        assert!(out.truncated && !out.terminated);
        assert_eq!(e.t(), 250);
        let s = e.episode_summary();
        assert_eq!(
            (s.length, s.team_return, s.success, s.captures),
            (250, 10.0, Some(false), None)
        );
    }

    #[test]
    fn horizon_truncates_and_sets_all_done() {
        let mut e = env(3, SwitchStarts::Fixed);
        assert!(!e.step(&[STAY; 4]).episode_over());
        assert!(!e.step(&[STAY; 4]).episode_over());
        let out = e.step(&[STAY; 4]);
        assert!(out.truncated && !out.terminated);
        assert_eq!(out.done, &[true; 4]);
        assert_eq!(row(&e, 0)[4], 1.0);
        // Stepping an ended episode changes nothing.
        let out = e.step(&[0; 4]);
        assert!(out.truncated && out.rewards == [0.0; 4]);
        assert_eq!(e.t(), 3);
        assert_eq!(e.positions(), vec![(1, 0), (5, 0), (1, 2), (5, 2)]);
    }

    #[test]
    fn all_home_terminates() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(1, &[(5, 0), (1, 0), (5, 2), (1, 2)]);
        let out = e.step(&[0, 2, 0, 2]);
        assert!(out.terminated && !out.truncated);
        assert_eq!(out.done, &[true; 4]);
        assert_eq!(out.rewards, &[9.98; 4]);
        let s = e.episode_summary();
        assert_eq!(s.success, Some(true));
        assert_eq!(s.length, 1);
        assert_eq!(s.team_return, (4.0 * 9.98f64) as f32);
        assert_eq!(s.agent_returns, vec![9.98; 4]);
    }

    #[test]
    fn arrival_on_the_last_step_is_terminated_not_truncated() {
        let mut e = env(1, SwitchStarts::Fixed);
        e.place(1, &[(5, 0), (1, 0), (5, 2), (1, 2)]);
        let out = e.step(&[0, 2, 0, 2]);
        assert!(out.terminated && !out.truncated);
        assert_eq!(out.rewards, &[5.0; 4]);
    }

    #[test]
    fn step_cost_for_not_done_agents_only() {
        let cfg = SwitchConfig {
            starts: SwitchStarts::Fixed,
            step_cost: -0.5,
            ..Default::default()
        };
        let mut e = Switch::new(&cfg, 0);
        e.place(1, &[(5, 0), (1, 0), (1, 2), (5, 2)]);
        assert_eq!(
            e.step(&[0, STAY, STAY, STAY]).rewards,
            &[9.98, -0.5, -0.5, -0.5]
        );
        assert_eq!(e.step(&[STAY; 4]).rewards, &[0.0, -0.5, -0.5, -0.5]);
    }

    #[test]
    fn starts_per_run_per_episode_and_corridor_redraw() {
        let mut e = env(250, SwitchStarts::PerRun);
        let starts = e.starts();
        let mut rows = [false; 3];
        for _ in 0..40 {
            e.reset(None);
            assert_eq!(e.starts(), starts);
            assert_eq!(e.positions(), starts);
            rows[e.corridor_row()] = true;
        }
        assert_eq!(rows, [true; 3], "corridor row redrawn at every reset");
        for (i, &(x, _)) in starts.iter().enumerate() {
            assert!(
                if i % 2 == 0 { x <= 1 } else { x >= 5 },
                "agent {i} in its room: {starts:?}"
            );
        }
        assert_ne!(starts[0], starts[2]);
        assert_ne!(starts[1], starts[3]);
        // Reseeding with the construction seed redraws the same per-run starts.
        e.reset(Some(7));
        assert_eq!(e.starts(), starts);
        // A run's start seed gives every env of the run the same starts, whatever its own seed;
        // the corridor rows still follow each env's seed.
        let run = SwitchConfig {
            start_seed: Some(77),
            ..SwitchConfig::default()
        };
        let (a, b) = (Switch::new(&run, 1), Switch::new(&run, 2));
        assert_eq!(a.starts(), b.starts());
        let rows = |mut e: Switch| {
            (0..16)
                .map(|_| {
                    e.reset(None);
                    e.corridor_row()
                })
                .collect::<Vec<_>>()
        };
        assert_ne!(rows(a), rows(b));
        let other = Switch::new(&SwitchConfig::default(), 8).starts();
        let more = Switch::new(&SwitchConfig::default(), 9).starts();
        assert!(other != starts || more != starts);

        let mut e = env(250, SwitchStarts::PerEpisode);
        let first = e.starts();
        let changed = (0..20).any(|_| {
            e.reset(None);
            e.starts() != first
        });
        assert!(changed, "per-episode starts are redrawn");
    }

    #[test]
    fn random_steps_match_a_direct_reading_of_the_rules() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(9);
        for (n, horizon, starts) in [
            (4, 250, SwitchStarts::PerEpisode),
            (3, 150, SwitchStarts::PerRun),
            (2, 120, SwitchStarts::Fixed),
        ] {
            let cfg = SwitchConfig {
                n_agents: n,
                horizon,
                starts,
                step_cost: -0.25,
                start_seed: None,
            };
            let mut e = Switch::new(&cfg, n as u64);
            let mut arrivals = 0;
            for _ in 0..20 {
                e.reset(None);
                let corridor = e.corridor_row();
                loop {
                    let before = e.positions();
                    let done_before = e.done().to_vec();
                    let acts: Vec<usize> = (0..n).map(|_| rng.random_range(0..N_ACTIONS)).collect();
                    let out = e.step(&acts);
                    let (rewards, over) = (out.rewards.to_vec(), out.episode_over());
                    let t = e.t();
                    let mut pos = before.clone();
                    for i in 0..n {
                        if done_before[i] {
                            assert_eq!(rewards[i], 0.0);
                            continue;
                        }
                        let (dx, dy) = crate::env::ACTION_DELTAS[acts[i]];
                        let (tx, ty) = (
                            pos[i].0 as i64 + i64::from(dx),
                            pos[i].1 as i64 + i64::from(dy),
                        );
                        let inside = (0..7).contains(&tx) && (0..3).contains(&ty);
                        let target = (tx as usize, ty as usize);
                        let moving = acts[i] != STAY;
                        if moving
                            && inside
                            && !is_wall(target.0, target.1, corridor)
                            && !pos.contains(&target)
                        {
                            pos[i] = target;
                        }
                        let want = if pos[i] == GOALS[i] {
                            arrivals += 1;
                            (5.0 + round2(5.0 * (horizon - t) as f64 / horizon as f64)) as f32
                        } else {
                            -0.25
                        };
                        assert_eq!(rewards[i], want);
                    }
                    assert_eq!(e.positions(), pos);
                    let home = (0..n).all(|i| pos[i] == GOALS[i]);
                    assert_eq!((e.terminated, e.truncated), (home, !home && t >= horizon));
                    for (i, &(x, y)) in pos.iter().enumerate() {
                        let (gx, gy) = GOALS[i];
                        let (rx, ry) = (round2(x as f64 / 6.0), round2(y as f64 / 2.0));
                        let want = [
                            rx as f32,
                            ry as f32,
                            (round2(gx as f64 / 6.0) - rx).abs() as f32,
                            (round2(gy as f64 / 2.0) - ry).abs() as f32,
                            (t as f64 / horizon as f64) as f32,
                        ];
                        assert_eq!(row(&e, i), &want);
                        assert_eq!(e.done()[i], pos[i] == GOALS[i] || t >= horizon);
                    }
                    if over {
                        break;
                    }
                }
            }
            assert!(arrivals > 5, "the check saw arrivals");
        }
    }

    #[test]
    fn trace_and_render() {
        let mut e = env(250, SwitchStarts::Fixed);
        e.place(1, &[(1, 0), (5, 0), (1, 2), (5, 2)]);
        let r = e.trace_reset(3);
        assert_eq!(r["kind"], "reset");
        assert_eq!(r["env"], "switch");
        assert_eq!(r["episode"], 3);
        assert_eq!(r["grid"], json!([7, 3]));
        assert_eq!(r["walls"].as_array().map(Vec::len), Some(6));
        assert_eq!(r["goals"], json!([[6, 0], [0, 0], [6, 2], [0, 2]]));
        assert_eq!(r["obs"][0], json!([0.17, 0.0, 0.83, 0.0, 0.0]));
        e.step(&[0, 2, 1, 3]);
        let s = e.trace_step(3, &[0, 2, 1, 3]);
        assert_eq!(s["kind"], "step");
        assert_eq!(s["t"], 1);
        assert_eq!(s["actions"], json!([0, 2, 1, 3]));
        assert_eq!(s["agents"], json!([[1, 0], [5, 0], [1, 1], [5, 2]]));
        assert_eq!(s["done"], json!([false, false, false, false]));
        assert_eq!(s["terminated"], false);
        assert_eq!(e.render(), "b0###1a\n.2.....\nd.###3c\n");
    }
}
