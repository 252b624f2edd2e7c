//! [`VecEnv`]: E environment instances stepped together, auto-resetting, with every per-step
//! quantity in one contiguous buffer laid out for batched inference (`[E, n, …]`, env-major).

use super::{AnyEnv, EnvConfig, EnvInfo, EpisodeSummary, MultiAgentEnv, make_env};

/// The seed of env slot `e` under base seed `base`: the splitmix64 output for state
/// `base + (e+1)·0x9E3779B97F4A7C15`, i.e. the (e+1)-th number of a splitmix64 stream seeded
/// with `base`. Distinct slots get unrelated seeds; the same `(base, e)` always the same one.
pub fn slot_seed(base: u64, e: usize) -> u64 {
    let mut z = base.wrapping_add(
        (e as u64)
            .wrapping_add(1)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15),
    );
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// E instances of one environment config, auto-reset, with buffers allocated once.
///
/// After [`step`](Self::step): `final_obs`, `rewards`, `done`, `terminated`, `truncated` describe
/// the step just taken; for every env whose episode ended, `ended[e]` holds its summary and the
/// env has already been reset, so `obs` is the new episode's first observation and `alive` all
/// ones. `obs` is always what the agents act on next; `final_obs` is what bootstraps a truncated
/// episode.
pub struct VecEnv {
    envs: Vec<AnyEnv>,
    info: EnvInfo,
    seed: u64,
    /// Observations to act on next. `[E, n, obs_dim]`
    obs: Vec<f32>,
    /// Observations right after the last step, before any auto-reset. `[E, n, obs_dim]`
    final_obs: Vec<f32>,
    /// Rewards of the last step. `[E, n]`
    rewards: Vec<f32>,
    /// Per-agent done flags of the last step. `[E, n]`
    done: Vec<bool>,
    /// 1 − done before the step about to be taken (1 after a reset). `[E, n]`
    alive: Vec<f32>,
    /// Natural end in the last step. `[E]`
    terminated: Vec<bool>,
    /// Horizon end in the last step. `[E]`
    truncated: Vec<bool>,
    /// Summary of the episode that ended in the last step. `[E]`
    ended: Vec<Option<EpisodeSummary>>,
    /// Index of the current episode of each slot, from 0. `[E]`
    episodes: Vec<u64>,
}

impl VecEnv {
    /// Builds `n_envs` instances, slot e seeded with [`slot_seed`]`(seed, e)`, all reset.
    ///
    /// # Panics
    /// If `n_envs == 0` or the config is invalid.
    pub fn new(cfg: &EnvConfig, n_envs: usize, seed: u64) -> Self {
        assert!(n_envs >= 1, "VecEnv needs at least one env");
        let info = cfg.info();
        let (n, d) = (info.n_agents, info.obs_dim);
        let envs = (0..n_envs)
            .map(|e| make_env(cfg, slot_seed(seed, e)))
            .collect();
        let mut v = Self {
            envs,
            info,
            seed,
            obs: vec![0.0; n_envs * n * d],
            final_obs: vec![0.0; n_envs * n * d],
            rewards: vec![0.0; n_envs * n],
            done: vec![false; n_envs * n],
            alive: vec![1.0; n_envs * n],
            terminated: vec![false; n_envs],
            truncated: vec![false; n_envs],
            ended: vec![None; n_envs],
            episodes: vec![0; n_envs],
        };
        v.reset_all();
        v
    }

    /// Restarts every slot from its seed: slot e is `reset(Some(slot_seed(seed, e)))`, episode
    /// counters go back to 0 and the step buffers are cleared — the state `new` leaves.
    pub fn reset_all(&mut self) {
        let od = self.info.n_agents * self.info.obs_dim;
        for (e, env) in self.envs.iter_mut().enumerate() {
            env.reset(Some(slot_seed(self.seed, e)));
            self.obs[e * od..(e + 1) * od].copy_from_slice(env.obs());
        }
        self.final_obs.copy_from_slice(&self.obs);
        self.rewards.fill(0.0);
        self.done.fill(false);
        self.alive.fill(1.0);
        self.terminated.fill(false);
        self.truncated.fill(false);
        self.ended.fill(None);
        self.episodes.fill(0);
    }

    /// Steps every env with its slice of `actions` `[E, n]`, then resets the envs whose episode
    /// ended. Allocates only the summaries of ended episodes.
    ///
    /// # Panics
    /// If `actions.len() != E · n` or an action is out of range.
    pub fn step(&mut self, actions: &[usize]) {
        let n = self.info.n_agents;
        let od = n * self.info.obs_dim;
        assert_eq!(
            actions.len(),
            self.envs.len() * n,
            "VecEnv::step: actions must be [E, n]"
        );
        for (e, env) in self.envs.iter_mut().enumerate() {
            let agents = e * n..(e + 1) * n;
            let obs = e * od..(e + 1) * od;
            let out = env.step(&actions[agents.clone()]);
            self.rewards[agents.clone()].copy_from_slice(out.rewards);
            self.done[agents.clone()].copy_from_slice(out.done);
            self.terminated[e] = out.terminated;
            self.truncated[e] = out.truncated;
            let over = out.episode_over();
            self.final_obs[obs.clone()].copy_from_slice(env.obs());
            if over {
                self.ended[e] = Some(env.episode_summary());
                env.reset(None);
                self.episodes[e] += 1;
                self.obs[obs].copy_from_slice(env.obs());
                self.alive[agents].fill(1.0);
            } else {
                self.ended[e] = None;
                self.obs[obs].copy_from_slice(env.obs());
                for (a, &d) in self.alive[agents].iter_mut().zip(env.done()) {
                    *a = if d { 0.0 } else { 1.0 };
                }
            }
        }
    }

    /// Sizes of one env instance.
    pub fn info(&self) -> EnvInfo {
        self.info
    }

    /// E, the number of env instances.
    pub fn n_envs(&self) -> usize {
        self.envs.len()
    }

    /// The base seed.
    pub fn seed(&self) -> u64 {
        self.seed
    }

    /// Observations to act on next `[E, n, obs_dim]` (new episodes' first obs after auto-reset).
    pub fn obs(&self) -> &[f32] {
        &self.obs
    }

    /// Mixer states to act on next `[E, state_dim]`: the same buffer as [`obs`](Self::obs).
    pub fn state(&self) -> &[f32] {
        &self.obs
    }

    /// Observations right after the last step, before any auto-reset `[E, n, obs_dim]`.
    pub fn final_obs(&self) -> &[f32] {
        &self.final_obs
    }

    /// Rewards of the last step `[E, n]`.
    pub fn rewards(&self) -> &[f32] {
        &self.rewards
    }

    /// Per-agent done flags of the last step `[E, n]`.
    pub fn done(&self) -> &[bool] {
        &self.done
    }

    /// 1.0 for agents that act in the next step, 0.0 for done ones `[E, n]`.
    pub fn alive(&self) -> &[f32] {
        &self.alive
    }

    /// Whether each env's episode ended naturally in the last step `[E]`.
    pub fn terminated(&self) -> &[bool] {
        &self.terminated
    }

    /// Whether each env's episode hit the horizon in the last step `[E]`.
    pub fn truncated(&self) -> &[bool] {
        &self.truncated
    }

    /// Summaries of the episodes that ended in the last step (`Some` only for those) `[E]`.
    pub fn ended(&self) -> &[Option<EpisodeSummary>] {
        &self.ended
    }

    /// Moves the summary of slot `e`'s ended episode out, if it ended in the last step.
    pub fn take_ended(&mut self, e: usize) -> Option<EpisodeSummary> {
        self.ended[e].take()
    }

    /// Index of each slot's current episode, counting from 0 `[E]`.
    pub fn episodes(&self) -> &[u64] {
        &self.episodes
    }

    /// Env instance `e`.
    pub fn env(&self, e: usize) -> &AnyEnv {
        &self.envs[e]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{STAY, SwitchConfig, SwitchStarts};

    #[test]
    fn slot_seeds_are_distinct_and_stable() {
        let seeds: Vec<u64> = (0..64).map(|e| slot_seed(5, e)).collect();
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        assert_eq!(unique.len(), 64);
        assert_eq!(slot_seed(5, 3), seeds[3]);
        assert_ne!(slot_seed(6, 3), seeds[3]);
        // splitmix64 reference value: the first output of a stream seeded with 0.
        assert_eq!(slot_seed(0, 0), 0xE220_A839_7B1D_CDAF);
    }

    #[test]
    fn auto_reset_keeps_final_obs_and_starts_the_next_episode() {
        let cfg = EnvConfig::Switch(SwitchConfig {
            horizon: 2,
            starts: SwitchStarts::Fixed,
            ..Default::default()
        });
        let mut v = VecEnv::new(&cfg, 3, 1);
        let (n, d) = (4, 5);
        assert_eq!(v.obs().len(), 3 * n * d);
        assert!(v.alive().iter().all(|&a| a == 1.0));
        v.step(&[STAY; 12]);
        assert!(v.ended().iter().all(Option::is_none));
        assert_eq!(v.final_obs(), v.obs());
        assert_eq!(v.obs()[4], 0.5); // t/T after one of two steps
        v.step(&[STAY; 12]);
        assert_eq!(v.truncated(), &[true; 3]);
        assert_eq!(v.terminated(), &[false; 3]);
        assert!(v.done().iter().all(|&x| x));
        for e in 0..3 {
            let s = v.ended()[e].as_ref().expect("episode ended");
            assert_eq!((s.length, s.success), (2, Some(false)));
            // final_obs: t/T = 1 of the ended episode; obs: t/T = 0 of the new one.
            for i in 0..n {
                assert_eq!(v.final_obs()[(e * n + i) * d + 4], 1.0);
                assert_eq!(v.obs()[(e * n + i) * d + 4], 0.0);
            }
            assert_eq!(
                v.final_obs()[(e * n) * d..(e * n) * d + 4],
                v.obs()[(e * n) * d..(e * n) * d + 4]
            );
            assert_eq!(v.env(e).obs(), &v.obs()[e * n * d..(e + 1) * n * d]);
        }
        assert_eq!(v.episodes(), &[1; 3]);
        assert!(v.alive().iter().all(|&a| a == 1.0));
        assert!(v.take_ended(1).is_some());
        assert!(v.ended()[1].is_none());
    }

    #[test]
    fn alive_follows_per_agent_done() {
        let cfg = EnvConfig::Switch(SwitchConfig {
            starts: SwitchStarts::Fixed,
            ..Default::default()
        });
        let mut v = VecEnv::new(&cfg, 2, 0);
        if let AnyEnv::Switch(s) = &mut v.envs[1] {
            s.place(1, &[(5, 0), (1, 1), (1, 2), (5, 2)]);
        }
        v.step(&[STAY, STAY, STAY, STAY, 0, STAY, STAY, STAY]);
        assert_eq!(v.rewards()[4], 9.98);
        assert_eq!(v.done()[4..], [true, false, false, false]);
        assert_eq!(v.alive(), &[1.0, 1.0, 1.0, 1.0, 0.0, 1.0, 1.0, 1.0]);
        assert!(v.ended().iter().all(Option::is_none));
    }

    #[test]
    fn same_seed_same_rollout_and_reset_all_restarts() {
        let cfg = EnvConfig::PredatorPrey(crate::env::PredatorPreyConfig {
            horizon: 5,
            ..Default::default()
        });
        let run = |v: &mut VecEnv| {
            let mut out = Vec::new();
            for k in 0..12 {
                let acts: Vec<usize> = (0..8).map(|i| (i * 7 + k * 3) % 5).collect();
                v.step(&acts);
                out.extend_from_slice(v.obs());
                out.extend_from_slice(v.rewards());
            }
            out
        };
        let mut a = VecEnv::new(&cfg, 2, 42);
        let mut b = VecEnv::new(&cfg, 2, 42);
        let first = run(&mut a);
        assert_eq!(first, run(&mut b));
        a.reset_all();
        assert_eq!(a.episodes(), &[0, 0]);
        assert_eq!(run(&mut a), first);
        assert_ne!(a.env(0).obs(), a.env(1).obs());
    }
}
