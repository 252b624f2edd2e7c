//! Predator-Prey (docs/design.md "Predator-Prey"): n predators and a fixed number of randomly moving prey on an
//! X×X grid (optionally with a central wall block). A prey whose in-bounds, non-wall 4-neighbour
//! cells are all occupied by predators is captured (+5 to every predator on those cells); a
//! predator standing on a live prey is paid a small "tag" (+0.1).
//!
//! Layout for speed: every grid is stored padded by `v` cells on each side with y as the fast
//! axis (`(x+v)·(X+2v) + (y+v)`), so one row of a (2v+1)² view — fixed x-offset, consecutive
//! y-offsets, exactly the observation's index order `s·(dx+v) + (dy+v)` — is one contiguous slice.
//! Prey and agent presence are kept as f32 grids updated on every move, so writing a view is
//! 3·(2v+1) slice copies plus one fix-up of the agent's own cell.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde_json::{Value, json};

use super::common::{agent_symbol, cell_json, f32s_json, obs_json, round2};
use super::{
    EnvConfig, EnvInfo, EpisodeSummary, MultiAgentEnv, N_ACTIONS, PredatorPreyConfig,
    PredatorStart, STAY, Scene, StepOutcome,
};

/// The Predator-Prey environment (docs/design.md "Predator-Prey").
pub struct PredatorPrey {
    cfg: PredatorPreyConfig,
    n: usize,
    /// Grid side X.
    g: usize,
    /// View radius v and side s = 2v+1.
    v: usize,
    s: usize,
    /// Padded column height X + 2v: the stride of x in a padded index.
    ph: usize,
    obs_dim: usize,
    /// Padded-index displacement of each action (0 = x+1, 1 = y−1, 2 = x−1, 3 = y+1, 4 = stay).
    delta: [isize; N_ACTIONS],
    rng: Xoshiro256PlusPlus,
    /// 1 = outside the grid or a wall. `[padded]`
    obstacle: Vec<u8>,
    /// The obstacle view source: 1.0 = obstacle. `[padded]`
    obstacle_f: Vec<f32>,
    /// Observation position entries round2(x/(X−1)), round2(y/(X−1)) of each padded cell.
    pos_x: Vec<f32>,
    pos_y: Vec<f32>,
    /// Agents per cell and its presence 1.0/0.0. `[padded]`
    agent_cnt: Vec<u16>,
    agent_f: Vec<f32>,
    /// Live prey per cell and its presence. `[padded]`
    prey_cnt: Vec<u16>,
    prey_f: Vec<f32>,
    /// Padded cell of each agent `[n]` and each prey `[n_prey]`.
    agents: Vec<usize>,
    prey: Vec<usize>,
    prey_alive: Vec<bool>,
    n_alive: usize,
    obs: Vec<f32>,
    rewards: Vec<f32>,
    /// This step's rewards, accumulated in f64 like the release's doubles. `[n]`
    reward_acc: Vec<f64>,
    done: Vec<bool>,
    returns: Vec<f64>,
    captures: u32,
    t: usize,
    terminated: bool,
    truncated: bool,
    /// Scratch list of start cells, reused by every reset.
    candidates: Vec<usize>,
}

impl PredatorPrey {
    /// Builds a Predator-Prey env seeded with `seed`, already reset.
    ///
    /// # Panics
    /// If the config is invalid (see [`EnvConfig::validate`]).
    pub fn new(cfg: &PredatorPreyConfig, seed: u64) -> Self {
        let problems = EnvConfig::PredatorPrey(cfg.clone()).validate();
        assert!(
            problems.is_empty(),
            "invalid Predator-Prey config: {}",
            problems.join("; ")
        );
        let (g, v) = (cfg.grid, cfg.view);
        let ph = g + 2 * v;
        let np = ph * ph;
        let mut obstacle = vec![1u8; np];
        let mut pos_x = vec![0f32; np];
        let mut pos_y = vec![0f32; np];
        let scale = (g - 1) as f64;
        for x in 0..g {
            for y in 0..g {
                let c = (x + v) * ph + y + v;
                obstacle[c] = u8::from(cfg.is_wall(x, y));
                pos_x[c] = round2(x as f64 / scale) as f32;
                pos_y[c] = round2(y as f64 / scale) as f32;
            }
        }
        let obstacle_f = obstacle.iter().map(|&o| f32::from(o)).collect();
        let ph_i = ph as isize;
        let mut env = Self {
            cfg: cfg.clone(),
            n: cfg.n_agents,
            g,
            v,
            s: 2 * v + 1,
            ph,
            obs_dim: cfg.obs_dim(),
            delta: [ph_i, -1, -ph_i, 1, 0],
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            obstacle,
            obstacle_f,
            pos_x,
            pos_y,
            agent_cnt: vec![0; np],
            agent_f: vec![0.0; np],
            prey_cnt: vec![0; np],
            prey_f: vec![0.0; np],
            agents: vec![0; cfg.n_agents],
            prey: vec![0; cfg.n_prey],
            prey_alive: vec![false; cfg.n_prey],
            n_alive: 0,
            obs: vec![0.0; cfg.n_agents * cfg.obs_dim()],
            rewards: vec![0.0; cfg.n_agents],
            reward_acc: vec![0.0; cfg.n_agents],
            done: vec![false; cfg.n_agents],
            returns: vec![0.0; cfg.n_agents],
            captures: 0,
            t: 0,
            terminated: false,
            truncated: false,
            candidates: Vec::with_capacity(g * g),
        };
        env.reset(Some(seed));
        env
    }

    fn cell(&self, x: usize, y: usize) -> usize {
        (x + self.v) * self.ph + y + self.v
    }

    fn xy(&self, c: usize) -> (usize, usize) {
        (c / self.ph - self.v, c % self.ph - self.v)
    }

    fn add_agent(&mut self, c: usize) {
        self.agent_cnt[c] += 1;
        self.agent_f[c] = 1.0;
    }

    fn remove_agent(&mut self, c: usize) {
        self.agent_cnt[c] -= 1;
        self.agent_f[c] = f32::from(u8::from(self.agent_cnt[c] > 0));
    }

    fn add_prey(&mut self, c: usize) {
        self.prey_cnt[c] += 1;
        self.prey_f[c] = 1.0;
    }

    fn remove_prey(&mut self, c: usize) {
        self.prey_cnt[c] -= 1;
        self.prey_f[c] = f32::from(u8::from(self.prey_cnt[c] > 0));
    }

    /// Removes every agent and prey from the occupancy grids.
    fn clear_occupancy(&mut self) {
        for i in 0..self.n {
            let c = self.agents[i];
            (self.agent_cnt[c], self.agent_f[c]) = (0, 0.0);
        }
        for p in 0..self.prey.len() {
            let c = self.prey[p];
            (self.prey_cnt[c], self.prey_f[c]) = (0, 0.0);
        }
    }

    /// A uniform index into a list of `len` (≥ 1) items.
    fn pick(&mut self, len: usize) -> usize {
        // Validation guarantees ≤ 64² start cells, so `len` fits in u32.
        self.rng.random_range(0..len as u32) as usize
    }

    /// Observation of every agent: `[px, py, prey view s², agent view s², obstacle view s²]`.
    fn write_obs(&mut self) {
        // A compile-time view side turns each row copy into a few vector moves instead of a
        // memcpy call (3·s copies per agent per step dominate the step's cost).
        match self.s {
            3 => self.write_obs_side::<3>(),
            5 => self.write_obs_side::<5>(),
            7 => self.write_obs_side::<7>(),
            9 => self.write_obs_side::<9>(),
            _ => self.write_obs_side::<0>(),
        }
    }

    /// [`write_obs`](Self::write_obs) for view side `S` (0 = read the side at run time).
    #[inline(always)]
    fn write_obs_side<const S: usize>(&mut self) {
        let s = if S == 0 { self.s } else { S };
        let (v, ph, d) = (self.v, self.ph, self.obs_dim);
        let ss = s * s;
        for (i, row) in self.obs.chunks_exact_mut(d).enumerate() {
            let c = self.agents[i];
            row[0] = self.pos_x[c];
            row[1] = self.pos_y[c];
            let (prey_view, rest) = row[2..].split_at_mut(ss);
            let (agent_view, obstacle_view) = rest.split_at_mut(ss);
            // Padded index of (x−v, y−v); the padding makes it ≥ 0 for every inner cell.
            let top = c - v * ph - v;
            for k in 0..s {
                // View row dx = k − v: cells (x+dx, y−v ..= y+v), contiguous in the padded grid.
                let src = top + k * ph;
                let dst = k * s;
                prey_view[dst..dst + s].copy_from_slice(&self.prey_f[src..src + s]);
                agent_view[dst..dst + s].copy_from_slice(&self.agent_f[src..src + s]);
                obstacle_view[dst..dst + s].copy_from_slice(&self.obstacle_f[src..src + s]);
            }
            // Own cell: 1 only if another agent shares it.
            agent_view[s * v + v] = f32::from(u8::from(self.agent_cnt[c] > 1));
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

    /// Current cell of each agent, `(x, y)`.
    pub fn agent_positions(&self) -> Vec<(usize, usize)> {
        self.agents.iter().map(|&c| self.xy(c)).collect()
    }

    /// Current cell of each prey, `None` once captured.
    pub fn prey_positions(&self) -> Vec<Option<(usize, usize)>> {
        self.prey
            .iter()
            .zip(&self.prey_alive)
            .map(|(&c, &alive)| alive.then(|| self.xy(c)))
            .collect()
    }

    /// Prey captured in the current episode.
    pub fn captures(&self) -> u32 {
        self.captures
    }

    fn walls(&self) -> Value {
        let mut cells = Vec::new();
        for x in 0..self.g {
            for y in 0..self.g {
                if self.cfg.is_wall(x, y) {
                    cells.push(cell_json(x, y));
                }
            }
        }
        Value::Array(cells)
    }

    fn agents_json(&self) -> Value {
        Value::Array(
            self.agent_positions()
                .into_iter()
                .map(|(x, y)| cell_json(x, y))
                .collect(),
        )
    }

    fn prey_json(&self) -> Value {
        Value::Array(
            self.prey_positions()
                .into_iter()
                .map(|p| p.map_or(Value::Null, |(x, y)| cell_json(x, y)))
                .collect(),
        )
    }

    /// Test hook: put agents and prey (`None` = already captured) on the given cells at t = 0.
    #[cfg(test)]
    pub(crate) fn place(&mut self, agents: &[(usize, usize)], prey: &[Option<(usize, usize)>]) {
        assert_eq!((agents.len(), prey.len()), (self.n, self.prey.len()));
        self.clear_occupancy();
        for (i, &(x, y)) in agents.iter().enumerate() {
            let c = self.cell(x, y);
            assert_eq!(self.obstacle[c], 0);
            self.agents[i] = c;
            self.add_agent(c);
        }
        self.n_alive = 0;
        for (p, cell) in prey.iter().enumerate() {
            self.prey_alive[p] = cell.is_some();
            if let &Some((x, y)) = cell {
                let c = self.cell(x, y);
                assert_eq!(self.obstacle[c], 0);
                self.prey[p] = c;
                self.add_prey(c);
                self.n_alive += 1;
            }
        }
        self.done.fill(false);
        self.returns.fill(0.0);
        (self.captures, self.t, self.terminated, self.truncated) = (0, 0, false, false);
        self.write_obs();
    }
}

impl MultiAgentEnv for PredatorPrey {
    fn name(&self) -> &'static str {
        "predator_prey"
    }

    fn info(&self) -> EnvInfo {
        EnvInfo {
            n_agents: self.n,
            n_actions: N_ACTIONS,
            obs_dim: self.obs_dim,
            state_dim: self.n * self.obs_dim,
            episode_limit: self.cfg.horizon,
        }
    }

    fn reset(&mut self, seed: Option<u64>) {
        if let Some(s) = seed {
            self.rng = Xoshiro256PlusPlus::seed_from_u64(s);
        }
        self.clear_occupancy();

        // Start cells: non-wall cells with x, y < bound (whole grid, or 0..=X−2 as the release).
        // Picking uniformly from the list is the release's rejection sampling, always terminating.
        let bound = self.cfg.start_bound();
        let mut candidates = std::mem::take(&mut self.candidates);
        candidates.clear();
        for x in 0..bound {
            for y in 0..bound {
                let c = self.cell(x, y);
                if self.obstacle[c] == 0 {
                    candidates.push(c);
                }
            }
        }
        // Draw order (part of the determinism contract): predator cell(s), then prey 0..n_prey.
        match self.cfg.predator_start {
            PredatorStart::Stacked => {
                let c = candidates[self.pick(candidates.len())];
                for i in 0..self.n {
                    self.agents[i] = c;
                    self.add_agent(c);
                }
            }
            PredatorStart::Scattered => {
                // Partial Fisher–Yates: n distinct cells (validation leaves at least n + 1).
                for i in 0..self.n {
                    let j = i + self.pick(candidates.len() - i);
                    candidates.swap(i, j);
                    let c = candidates[i];
                    self.agents[i] = c;
                    self.add_agent(c);
                }
            }
        }
        candidates.retain(|&c| self.agent_cnt[c] == 0);
        for p in 0..self.prey.len() {
            let c = candidates[self.pick(candidates.len())];
            self.prey[p] = c;
            self.prey_alive[p] = true;
            self.add_prey(c);
        }
        self.candidates = candidates;
        self.n_alive = self.prey.len();

        self.rewards.fill(0.0);
        self.done.fill(false);
        self.returns.fill(0.0);
        (self.captures, self.t, self.terminated, self.truncated) = (0, 0, false, false);
        self.write_obs();
    }

    fn step(&mut self, actions: &[usize]) -> StepOutcome<'_> {
        assert_eq!(
            actions.len(),
            self.n,
            "PredatorPrey::step: one action per agent"
        );
        if self.terminated || self.truncated {
            self.rewards.fill(0.0);
            return self.outcome();
        }
        self.t += 1;
        self.reward_acc.fill(f64::from(self.cfg.step_cost));

        // (1) Agents move in index order, blocked only by walls and the edge (they stack freely).
        for (i, &a) in actions.iter().enumerate() {
            assert!(
                a < N_ACTIONS,
                "PredatorPrey::step: action {a} of agent {i} is not in 0..5"
            );
            if a == STAY {
                continue;
            }
            let from = self.agents[i];
            // `from` is an inner cell and the padding is v ≥ 1 wide: `to` stays in the grid.
            let to = from.wrapping_add_signed(self.delta[a]);
            if self.obstacle[to] == 0 {
                self.remove_agent(from);
                self.add_agent(to);
                self.agents[i] = to;
            }
        }

        // (2) Each live prey in index order: capture, else tag, then the prey moves (so prey p+1
        // is checked after prey p moved).
        let ph = self.ph;
        for p in 0..self.prey.len() {
            if !self.prey_alive[p] {
                continue;
            }
            let c = self.prey[p];
            // N(p) = in-bounds non-wall 4-neighbours; captured iff every one holds an agent.
            let surrounded = self.delta[..4].iter().all(|&d| {
                let nb = c.wrapping_add_signed(d);
                self.obstacle[nb] != 0 || self.agent_cnt[nb] > 0
            });
            if surrounded {
                self.prey_alive[p] = false;
                self.n_alive -= 1;
                self.captures += 1;
                self.remove_prey(c);
                // Agents never stand on obstacles, so an agent 4-adjacent to c is on a cell of N(p).
                for (acc, &a) in self.reward_acc.iter_mut().zip(&self.agents) {
                    let gap = a.abs_diff(c);
                    if gap == 1 || gap == ph {
                        *acc += f64::from(self.cfg.capture_reward);
                    }
                }
                continue;
            }
            if self.agent_cnt[c] > 0 {
                for (acc, &a) in self.reward_acc.iter_mut().zip(&self.agents) {
                    if a == c {
                        *acc += f64::from(self.cfg.tag_reward);
                    }
                }
            }
            // Uniform over the 5 actions, blocked by walls and the edge only.
            let a = self.rng.random_range(0..N_ACTIONS as u32) as usize;
            let to = c.wrapping_add_signed(self.delta[a]);
            if a != STAY && self.obstacle[to] == 0 {
                self.remove_prey(c);
                self.add_prey(to);
                self.prey[p] = to;
            }
        }

        // (3) Episode end: all prey captured (terminated) or the horizon (truncated); every agent
        // is done together.
        self.terminated = self.n_alive == 0;
        self.truncated = !self.terminated && self.t >= self.cfg.horizon;
        if self.terminated || self.truncated {
            self.done.fill(true);
        }
        for ((r, ret), &acc) in self
            .rewards
            .iter_mut()
            .zip(self.returns.iter_mut())
            .zip(&self.reward_acc)
        {
            *r = acc as f32;
            *ret += acc;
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
        EpisodeSummary::from_returns(self.t, &self.returns, None, Some(self.captures))
    }

    fn trace_reset(&self, episode: u64) -> Value {
        json!({
            "kind": "reset",
            "episode": episode,
            "env": self.name(),
            "t": self.t,
            "horizon": self.cfg.horizon,
            "grid": [self.g, self.g],
            "walls": self.walls(),
            "agents": self.agents_json(),
            "prey": self.prey_json(),
            "obs": obs_json(&self.obs, self.obs_dim),
        })
    }

    fn trace_step(&self, episode: u64, actions: &[usize]) -> Value {
        json!({
            "kind": "step",
            "episode": episode,
            "t": self.t,
            "actions": actions,
            "agents": self.agents_json(),
            "prey": self.prey_json(),
            "rewards": f32s_json(&self.rewards),
            "done": self.done,
            "terminated": self.terminated,
            "truncated": self.truncated,
            "obs": obs_json(&self.obs, self.obs_dim),
        })
    }

    /// Rows y = 0..X−1 top to bottom, two characters per cell: `##` wall, ` .` free, the agent's
    /// symbol (or `@` for a stack of several agents) then `*` if live prey are there. A legend
    /// line follows with each agent's cell and the prey count.
    fn scene(&self) -> Scene {
        let g = self.g;
        let mut sc = Scene::empty(g, g);
        for y in 0..g {
            for x in 0..g {
                sc.walls[y * g + x] = self.obstacle[self.cell(x, y)] != 0;
            }
        }
        sc.agents = self.agent_positions();
        sc.prey = self.prey_positions().into_iter().flatten().collect();
        sc
    }

    fn render(&self) -> String {
        let g = self.g;
        let mut s = String::with_capacity((2 * g + 1) * g + 64 + 8 * self.n);
        for y in 0..g {
            for x in 0..g {
                let c = self.cell(x, y);
                if self.obstacle[c] != 0 {
                    s.push_str("##");
                    continue;
                }
                let (agents, prey) = (self.agent_cnt[c], self.prey_cnt[c] > 0);
                s.push(match agents {
                    0 => ' ',
                    1 => self
                        .agents
                        .iter()
                        .position(|&a| a == c)
                        .map_or('?', agent_symbol),
                    _ => '@',
                });
                s.push(if prey {
                    '*'
                } else if agents == 0 {
                    '.'
                } else {
                    ' '
                });
            }
            s.push('\n');
        }
        s.push_str("agents:");
        for (i, (x, y)) in self.agent_positions().into_iter().enumerate() {
            s.push_str(&format!(" {}({x},{y})", agent_symbol(i)));
        }
        s.push_str(&format!(
            "  prey left {}/{}  captures {}\n",
            self.n_alive,
            self.prey.len(),
            self.captures
        ));
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::PreyStart;

    const S: usize = STAY;

    fn env(n_agents: usize, n_prey: usize) -> PredatorPrey {
        PredatorPrey::new(
            &PredatorPreyConfig {
                n_agents,
                n_prey,
                ..PredatorPreyConfig::thesis(n_agents)
            },
            11,
        )
    }

    /// Views of agent i: (position, prey, agents, obstacles).
    fn views(e: &PredatorPrey, i: usize) -> (&[f32], &[f32], &[f32], &[f32]) {
        let ss = e.s * e.s;
        let row = &e.obs()[i * e.obs_dim..(i + 1) * e.obs_dim];
        (
            &row[..2],
            &row[2..2 + ss],
            &row[2 + ss..2 + 2 * ss],
            &row[2 + 2 * ss..],
        )
    }

    fn ones(view: &[f32]) -> Vec<usize> {
        view.iter()
            .enumerate()
            .filter(|&(_, &v)| v == 1.0)
            .map(|(k, _)| k)
            .collect()
    }

    #[test]
    fn corner_capture_by_two_pays_both_and_removes_the_prey() {
        let mut e = env(4, 2);
        e.place(
            &[(1, 0), (0, 1), (10, 10), (10, 10)],
            &[Some((0, 0)), Some((12, 12))],
        );
        let out = e.step(&[S; 4]);
        assert_eq!(out.rewards, &[5.0, 5.0, 0.0, 0.0]);
        assert!(!out.episode_over());
        assert_eq!(e.prey_positions()[0], None);
        assert_eq!(e.captures(), 1);
        assert_eq!(e.prey_cnt[e.cell(0, 0)], 0);
        // The captured prey is gone from the views.
        assert!(ones(views(&e, 0).1).is_empty());
        assert_eq!(e.episode_summary().captures, Some(1));
        let r = e.trace_step(0, &[S; 4]);
        assert_eq!(r["prey"][0], Value::Null);
    }

    #[test]
    fn tag_pays_agents_on_a_live_prey() {
        let mut e = env(4, 2);
        e.place(
            &[(1, 0), (12, 12), (12, 12), (5, 5)],
            &[Some((0, 3)), Some((12, 12))],
        );
        let out = e.step(&[S; 4]);
        assert_eq!(out.rewards, &[0.0, 0.1, 0.1, 0.0]);
        // Two prey on one cell: two tags.
        e.place(
            &[(1, 0), (12, 12), (3, 3), (5, 5)],
            &[Some((12, 12)), Some((12, 12))],
        );
        let out = e.step(&[S; 4]);
        assert_eq!(out.rewards, &[0.0, (0.1f64 + 0.1) as f32, 0.0, 0.0]);
    }

    #[test]
    fn the_configured_tag_and_capture_rewards_are_paid() {
        let mut e = PredatorPrey::new(
            &PredatorPreyConfig {
                n_prey: 2,
                tag_reward: 0.01,
                capture_reward: 2.0,
                ..PredatorPreyConfig::thesis(4)
            },
            11,
        );
        // Prey 0 in the corner, caught by agents 0 and 1; agent 2 tags prey 1.
        e.place(
            &[(1, 0), (0, 1), (12, 12), (5, 5)],
            &[Some((0, 0)), Some((12, 12))],
        );
        assert_eq!(e.step(&[S; 4]).rewards, &[2.0, 2.0, 0.01, 0.0]);
    }

    #[test]
    fn stacked_agents_on_one_neighbour_cell_all_get_the_capture() {
        let mut e = env(4, 2);
        e.place(
            &[(1, 0), (1, 0), (1, 0), (0, 1)],
            &[Some((0, 0)), Some((12, 12))],
        );
        assert_eq!(e.step(&[S; 4]).rewards, &[5.0; 4]);
        // Distinct cells count: two agents stacked on one of two neighbours capture nothing.
        e.place(
            &[(1, 0), (1, 0), (9, 9), (9, 9)],
            &[Some((0, 0)), Some((12, 12))],
        );
        assert_eq!(e.step(&[S; 4]).rewards, &[0.0; 4]);
        assert_eq!(e.captures(), 0);
    }

    #[test]
    fn edge_capture_needs_three_and_skips_the_prey_cell() {
        let mut e = env(4, 2);
        // Prey (0,5): N = (1,5), (0,4), (0,6). Agent 3 on the prey's own cell is not in N.
        e.place(
            &[(1, 5), (0, 4), (0, 6), (0, 5)],
            &[Some((0, 5)), Some((12, 12))],
        );
        let out = e.step(&[S; 4]);
        assert_eq!(out.rewards, &[5.0, 5.0, 5.0, 0.0]);
        // Open cell: three of four neighbours occupied is only a tag for the agent on it.
        e.place(
            &[(6, 5), (4, 5), (5, 4), (5, 5)],
            &[Some((5, 5)), Some((12, 12))],
        );
        assert_eq!(e.step(&[S; 4]).rewards, &[0.0, 0.0, 0.0, 0.1]);
    }

    #[test]
    fn last_capture_terminates_and_horizon_truncates() {
        let mut e = env(2, 1);
        e.place(&[(1, 0), (0, 1)], &[Some((0, 0))]);
        let out = e.step(&[S; 2]);
        assert!(out.terminated && !out.truncated);
        assert_eq!(out.done, &[true, true]);
        let out = e.step(&[0, 0]);
        assert_eq!(out.rewards, &[0.0, 0.0]);
        assert_eq!(e.t(), 1);

        let cfg = PredatorPreyConfig {
            horizon: 2,
            ..PredatorPreyConfig::thesis(4)
        };
        let mut e = PredatorPrey::new(&cfg, 3);
        // Stacked agents that stay occupy one cell: no capture can happen.
        let out = e.step(&[S; 4]);
        assert!(!out.episode_over() && out.done == [false; 4]);
        let out = e.step(&[S; 4]);
        assert!(out.truncated && !out.terminated);
        assert_eq!(out.done, &[true; 4]);
        assert_eq!(e.episode_summary().length, 2);
    }

    #[test]
    fn view_layout_is_x_major() {
        let mut e = env(4, 2);
        // s = 7, v = 3: index 7·(dx+3) + (dy+3).
        e.place(
            &[(5, 5), (3, 7), (15, 15), (15, 15)],
            &[Some((6, 4)), Some((0, 0))],
        );
        let (pos, prey, agents, obstacles) = views(&e, 0);
        assert_eq!(pos, &[0.33, 0.33]); // round2(5/15)
        assert_eq!(ones(prey), vec![30]); // dx = +1, dy = −1
        assert_eq!(ones(agents), vec![12]); // dx = −2, dy = +2
        assert!(ones(obstacles).is_empty());
        assert_eq!(views(&e, 2).0, &[1.0, 1.0]);
        // Agent 1 at (3,7) sees agent 0 at dx = +2, dy = −2 and the prey at dx = +3, dy = −3.
        let (_, prey, agents, obstacles) = views(&e, 1);
        assert_eq!(ones(agents), vec![7 * 5 + 1]);
        assert_eq!(ones(prey), vec![7 * 6]);
        // x − 3 = 0 is inside: no obstacle.
        assert!(ones(obstacles).is_empty());
        // Stacked agents 2, 3 in the corner (15,15): dx > 0 or dy > 0 is outside the grid.
        let (_, _, agents, obstacles) = views(&e, 2);
        let want: Vec<usize> = (0..49).filter(|k| k / 7 > 3 || k % 7 > 3).collect();
        assert_eq!(ones(obstacles), want);
        assert_eq!(ones(agents), vec![24]);
    }

    #[test]
    fn obstacle_cells_read_zero_in_prey_and_agent_views() {
        let cfg = PredatorPreyConfig {
            n_prey: 2,
            ..PredatorPreyConfig::reference(4)
        };
        let mut e = PredatorPrey::new(&cfg, 5);
        // Grid 12, wall block 3..9 × 3..9, v = 2 (s = 5).
        e.place(
            &[(2, 2), (2, 2), (0, 11), (11, 0)],
            &[Some((2, 1)), Some((4, 2))],
        );
        let (pos, prey, agents, obstacles) = views(&e, 0);
        assert_eq!(pos, &[0.18, 0.18]); // round2(2/11)
        // Walls: (3..=4, 3..=4) → dx, dy ∈ {1, 2}: indices 5·(3|4) + (3|4).
        assert_eq!(ones(obstacles), vec![18, 19, 23, 24]);
        assert_eq!(ones(prey), vec![5 * 2 + 1, 5 * 4 + 2]);
        assert_eq!(ones(agents), vec![12]); // own cell, shared with agent 1
        let (_, _, _, obstacles) = views(&e, 2); // (0, 11): left and bottom are outside
        let outside: Vec<usize> = (0..25).filter(|k| k / 5 < 2 || k % 5 > 2).collect();
        assert_eq!(ones(obstacles), outside);
    }

    #[test]
    fn own_cell_in_agent_view_only_when_shared() {
        let mut e = env(4, 1);
        e.place(&[(5, 5), (9, 9), (9, 9), (9, 9)], &[Some((0, 0))]);
        assert_eq!(views(&e, 0).2[24], 0.0);
        assert_eq!(views(&e, 1).2[24], 1.0);
        assert_eq!(views(&e, 3).2[24], 1.0);
        e.place(&[(5, 5), (5, 5), (9, 9), (12, 12)], &[Some((0, 0))]);
        assert_eq!(views(&e, 0).2[24], 1.0);
        assert_eq!(views(&e, 2).2[24], 0.0);
    }

    #[test]
    fn central_wall_cells_and_blocking() {
        let cfg = PredatorPreyConfig {
            n_prey: 1,
            ..PredatorPreyConfig::reference(4)
        };
        let walls: Vec<(usize, usize)> = (0..12)
            .flat_map(|x| (0..12).map(move |y| (x, y)))
            .filter(|&(x, y)| cfg.is_wall(x, y))
            .collect();
        assert_eq!(walls.len(), 36);
        assert!(cfg.is_wall(3, 3) && cfg.is_wall(8, 8) && cfg.is_wall(3, 8));
        assert!(
            !cfg.is_wall(2, 3) && !cfg.is_wall(9, 9) && !cfg.is_wall(3, 9) && !cfg.is_wall(8, 2)
        );
        assert!(!PredatorPreyConfig::thesis(4).is_wall(5, 5));
        let mut e = PredatorPrey::new(&cfg, 1);
        assert_eq!(e.trace_reset(0)["walls"].as_array().map(Vec::len), Some(36));
        e.place(&[(2, 5), (5, 2), (9, 5), (0, 0)], &[Some((11, 11))]);
        e.step(&[0, 3, 2, 2]); // into the block ×3, across the edge
        assert_eq!(e.agent_positions(), vec![(2, 5), (5, 2), (9, 5), (0, 0)]);
        e.step(&[1, 1, 3, 0]);
        assert_eq!(e.agent_positions(), vec![(2, 4), (5, 1), (9, 6), (1, 0)]);
        // Agents never block each other: they leave, enter and share cells freely.
        e.place(&[(1, 1), (0, 0), (2, 0), (1, 1)], &[Some((11, 11))]);
        e.step(&[3, 3, 2, 1]);
        assert_eq!(e.agent_positions(), vec![(1, 2), (0, 1), (1, 0), (1, 0)]);
        e.place(&[(1, 1), (1, 0), (2, 1), (1, 2)], &[Some((11, 11))]);
        e.step(&[S, 3, 2, 1]);
        assert_eq!(e.agent_positions(), vec![(1, 1); 4]);
        assert_eq!(views(&e, 0).2[12], 1.0);
    }

    #[test]
    fn starts_stacked_scattered_and_release_area() {
        let cfg = PredatorPreyConfig {
            prey_start: PreyStart::Release,
            ..PredatorPreyConfig::reference(4)
        };
        let mut e = PredatorPrey::new(&cfg, 2);
        let mut seen_last = false;
        for _ in 0..50 {
            e.reset(None);
            let a = e.agent_positions();
            assert!(a.iter().all(|&p| p == a[0]), "stacked");
            let prey: Vec<(usize, usize)> = e.prey_positions().into_iter().flatten().collect();
            assert_eq!(prey.len(), 16);
            for &(x, y) in prey.iter().chain(&a[..1]) {
                assert!(x <= 10 && y <= 10, "release area is 0..=X−2");
                assert!(!cfg.is_wall(x, y));
            }
            assert!(!prey.contains(&a[0]), "no prey on the predators");
        }
        let cfg = PredatorPreyConfig {
            predator_start: PredatorStart::Scattered,
            ..PredatorPreyConfig::thesis(16)
        };
        let mut e = PredatorPrey::new(&cfg, 2);
        for _ in 0..50 {
            e.reset(None);
            let mut a = e.agent_positions();
            for (x, y) in e.prey_positions().into_iter().flatten() {
                assert!(!a.contains(&(x, y)));
                seen_last |= x == 19 || y == 19;
            }
            a.sort_unstable();
            a.dedup();
            assert_eq!(a.len(), 16, "scattered starts are distinct");
        }
        assert!(seen_last, "uniform starts cover the last row and column");
    }

    #[test]
    fn prey_move_one_cell_and_get_reseeded() {
        let mut e = env(4, 16);
        let before = e.prey_positions();
        e.step(&[S; 4]);
        let after = e.prey_positions();
        let mut moved = 0;
        for (b, a) in before.iter().zip(&after) {
            let ((bx, by), (ax, ay)) = (b.expect("alive"), a.expect("alive"));
            let dist = bx.abs_diff(ax) + by.abs_diff(ay);
            assert!(dist <= 1);
            moved += dist;
        }
        assert!(moved > 0);
        let trace = |e: &mut PredatorPrey| {
            e.reset(Some(99));
            let mut lines = vec![e.trace_reset(0)];
            for k in 0..30 {
                let acts = [k % 5, (k + 1) % 5, (k * 3) % 5, 4];
                e.step(&acts);
                lines.push(e.trace_step(0, &acts));
            }
            lines
        };
        let first = trace(&mut e);
        e.reset(None);
        e.step(&[0; 4]);
        assert_eq!(
            trace(&mut e),
            first,
            "reset(Some(seed)) reproduces the episode"
        );
    }

    /// The observation of agent i read directly off docs/design.md "Predator-Prey" from the positions alone.
    fn oracle_obs(e: &PredatorPrey, i: usize) -> Vec<f32> {
        let (g, v) = (e.g as i64, e.v as i64);
        let agents = e.agent_positions();
        let prey: Vec<(usize, usize)> = e.prey_positions().into_iter().flatten().collect();
        let (x, y) = agents[i];
        let scale = (e.g - 1) as f64;
        let mut o = vec![
            round2(x as f64 / scale) as f32,
            round2(y as f64 / scale) as f32,
        ];
        let side = (2 * v + 1) as usize;
        let mut views = vec![0f32; 3 * side * side];
        for dx in -v..=v {
            for dy in -v..=v {
                let k = side * (dx + v) as usize + (dy + v) as usize;
                let (cx, cy) = (x as i64 + dx, y as i64 + dy);
                let inside = (0..g).contains(&cx) && (0..g).contains(&cy);
                if !inside || e.cfg.is_wall(cx as usize, cy as usize) {
                    views[2 * side * side + k] = 1.0;
                    continue;
                }
                let cell = (cx as usize, cy as usize);
                if prey.contains(&cell) {
                    views[k] = 1.0;
                }
                if agents.iter().enumerate().any(|(j, &a)| j != i && a == cell) {
                    views[side * side + k] = 1.0;
                }
            }
        }
        o.extend(views);
        o
    }

    /// Checks one step against docs/design.md "Predator-Prey" read directly: agent moves, then per prey in index order
    /// (at its pre-move cell) capture with +5 to agents on N(p), else +0.1 to agents on it.
    fn check_step(
        e: &PredatorPrey,
        acts: &[usize],
        agents_before: &[(usize, usize)],
        prey_before: &[Option<(usize, usize)>],
    ) {
        let g = e.g as i64;
        let free = |x: i64, y: i64| {
            (0..g).contains(&x) && (0..g).contains(&y) && !e.cfg.is_wall(x as usize, y as usize)
        };
        let agents = e.agent_positions();
        for ((&(bx, by), &a), &after) in agents_before.iter().zip(acts).zip(&agents) {
            let (dx, dy) = crate::env::ACTION_DELTAS[a];
            let (tx, ty) = (bx as i64 + i64::from(dx), by as i64 + i64::from(dy));
            let want = if free(tx, ty) {
                (tx as usize, ty as usize)
            } else {
                (bx, by)
            };
            assert_eq!(after, want, "agent move");
        }
        let mut rewards = vec![f64::from(e.cfg.step_cost); agents.len()];
        for (before, after) in prey_before.iter().zip(e.prey_positions()) {
            let Some((px, py)) = *before else {
                assert!(after.is_none(), "captured prey stay removed");
                continue;
            };
            let nbrs: Vec<(usize, usize)> = [(1, 0), (0, -1), (-1, 0), (0, 1)]
                .iter()
                .map(|&(dx, dy)| (px as i64 + dx, py as i64 + dy))
                .filter(|&(x, y)| free(x, y))
                .map(|(x, y)| (x as usize, y as usize))
                .collect();
            let captured = nbrs.iter().all(|c| agents.contains(c));
            assert_eq!(after.is_none(), captured, "capture of prey at ({px},{py})");
            for (r, a) in rewards.iter_mut().zip(&agents) {
                if captured && nbrs.contains(a) {
                    *r += f64::from(e.cfg.capture_reward);
                } else if !captured && *a == (px, py) {
                    *r += f64::from(e.cfg.tag_reward);
                }
            }
            if let Some((ax, ay)) = after {
                assert!(px.abs_diff(ax) + py.abs_diff(ay) <= 1, "prey move one cell");
            }
        }
        let want: Vec<f32> = rewards.iter().map(|&r| r as f32).collect();
        assert_eq!(e.rewards, want, "rewards");
    }

    #[test]
    fn steps_match_a_direct_reading_of_the_rules() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(4);
        let mut captures = 0;
        // (grid, view, central wall, predator start, step cost): the small grids capture often.
        for (grid, view, central_wall, start, step_cost) in [
            (10, 1, false, PredatorStart::Scattered, 0.0),
            (10, 2, true, PredatorStart::Stacked, 0.0),
            (10, 3, false, PredatorStart::Stacked, -0.01),
            (12, 4, true, PredatorStart::Scattered, 0.0),
            (10, 5, false, PredatorStart::Scattered, 0.0),
            (4, 1, false, PredatorStart::Scattered, 0.0),
            (5, 3, false, PredatorStart::Scattered, 0.0),
        ] {
            let cfg = PredatorPreyConfig {
                n_agents: 6,
                grid,
                view,
                central_wall,
                predator_start: start,
                horizon: 60,
                step_cost,
                ..Default::default()
            };
            let mut e = PredatorPrey::new(&cfg, view as u64);
            let d = cfg.obs_dim();
            for _ in 0..3 {
                loop {
                    for i in 0..6 {
                        let row = &e.obs()[i * d..(i + 1) * d];
                        assert_eq!(row, oracle_obs(&e, i).as_slice(), "grid {grid} view {view}");
                    }
                    let acts: Vec<usize> = (0..6).map(|_| rng.random_range(0..5)).collect();
                    let (agents_before, prey_before) = (e.agent_positions(), e.prey_positions());
                    let over = e.step(&acts).episode_over();
                    check_step(&e, &acts, &agents_before, &prey_before);
                    if over {
                        break;
                    }
                }
                captures += e.captures();
                e.reset(None);
            }
        }
        assert!(captures > 20, "the check saw captures: {captures}");
    }

    #[test]
    fn render_shows_walls_agents_and_prey() {
        let cfg = PredatorPreyConfig {
            n_prey: 2,
            ..PredatorPreyConfig::reference(4)
        };
        let mut e = PredatorPrey::new(&cfg, 5);
        e.place(
            &[(0, 0), (1, 0), (1, 0), (2, 0)],
            &[Some((2, 0)), Some((4, 0))],
        );
        let frame = e.render();
        let first = frame.lines().next().expect("a row");
        assert!(first.starts_with("0 @ 3* . * ."), "{first:?}");
        assert!(frame.lines().nth(3).expect("row 3").contains("##"));
        assert!(frame.ends_with("prey left 2/2  captures 0\n"));
    }
}
