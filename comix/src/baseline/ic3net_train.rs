//! IC3Net's on-policy training as its authors' `Trainer` does it (docs/design.md "Baselines"):
//! every update plays one whole episode in each of E envs with the current weights (moves and
//! gates sampled), computes per-agent Monte-Carlo returns, and takes one RMSprop step on the
//! REINFORCE loss summed over the batch and divided by its env steps. Back-propagation is
//! truncated every `detach_gap` steps; since the state is cut there, the loss is a sum of
//! independent windows, so [`Ic3Learner::update`] replays the stored episodes window by window
//! from the stored window-start states — the same gradient as keeping the whole graph, in
//! bounded memory.

use burn::tensor::{Device, Int, Tensor, TensorData};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;

use super::ic3net::{Ic3Dims, Ic3Net, Ic3State, Reinforce, returns, sample, to_vec};
use crate::Error;
use crate::env::{AnyEnv, EnvConfig, EpisodeSummary, MultiAgentEnv, make_env, slot_seed};
use crate::learn::optim::{
    HostOptimizer, host_grads, host_values, param_sizes, rms_prop, with_values,
};
use crate::model::default_device;
use crate::model::{decode_sections, encode_sections, section};

/// IC3Net's training values (`[ic3net]`; the authors' flags in brackets).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Ic3Settings {
    /// H (`hid_size`; README 128).
    pub hidden: usize,
    /// K (`comm_passes`, 1).
    pub comm_passes: usize,
    /// RMSprop rate (`lrate`, 1e-3).
    pub lr: f32,
    /// RMSprop ε (1e-6 in their `Trainer`).
    pub rms_eps: f32,
    /// γ of the Monte-Carlo returns (`gamma`, 1.0 for 20-step episodes; ours are 100–500).
    pub gamma: f32,
    /// λ_V (`value_coeff`, 0.01).
    pub value_coef: f32,
    /// λ_H (`entr`, 0).
    pub entropy_coef: f32,
    /// Truncated BPTT window (`detach_gap`, README 10).
    pub detach_gap: usize,
}

impl Default for Ic3Settings {
    fn default() -> Self {
        Self {
            hidden: 128,
            comm_passes: 1,
            lr: 1e-3,
            rms_eps: 1e-6,
            gamma: 0.99,
            value_coef: 0.01,
            entropy_coef: 0.0,
            detach_gap: 10,
        }
    }
}

/// One update's episodes, time-major `[T, E, n, …]`, T the longest episode.
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    envs: usize,
    steps_t: usize,
    /// Observations acted on `[T, E, n, d]` (zeros once an env's episode is over).
    obs: Vec<f32>,
    /// 1 while the agent is in the episode, `[T, E, n]`.
    alive: Vec<f32>,
    moves: Vec<i64>,
    gates: Vec<i64>,
    /// Per-agent returns `[T, E, n]`.
    ret: Vec<f32>,
    /// The recurrent state at each window's first step: `(h, s)` `[E, n, H]`, gates `[E, n]`.
    window_starts: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
    /// Env steps played (the loss's divisor).
    pub env_steps: usize,
    /// The episodes, one per env.
    pub episodes: Vec<EpisodeSummary>,
    /// Share of agent-steps with the gate on (the authors' `comm_action`).
    pub talk_rate: f32,
}

/// What an update did.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ic3UpdateStats {
    /// The loss over the batch.
    pub loss: f32,
    /// Mean team return of the batch's episodes.
    pub team_return: f32,
}

/// Magic and version of [`Ic3Learner::state_bytes`].
const STATE_MAGIC: &[u8; 4] = b"IC3S";
const STATE_VERSION: u32 = 1;

/// IC3Net, its optimiser and an inference copy of its weights for acting.
pub struct Ic3Learner {
    dims: Ic3Dims,
    settings: Ic3Settings,
    /// Trained, on the autodiff device.
    net: Ic3Net,
    /// The same weights for acting, without autodiff.
    acting: Ic3Net,
    opt: HostOptimizer,
    device: Device,
}

impl Ic3Learner {
    /// A fresh network from `seed`.
    pub fn new(dims: Ic3Dims, settings: Ic3Settings, seed: u64) -> Self {
        let device = default_device();
        let net = Ic3Net::new(dims, seed, &device.clone().autodiff());
        let acting = Ic3Net::new(dims, seed, &device);
        Self {
            dims,
            settings,
            net,
            acting,
            opt: rms_prop(settings.rms_eps),
            device,
        }
    }

    /// The acting copy (evaluation, export).
    pub fn policy(&self) -> &Ic3Net {
        &self.acting
    }

    /// The sizes this learner trains.
    pub fn policy_dims(&self) -> Ic3Dims {
        self.dims
    }

    /// Everything a resume needs: the weights ([`Ic3Net::to_bytes`]) and RMSprop's state.
    pub fn state_bytes(&self) -> Result<Vec<u8>, Error> {
        let net = self.acting.to_bytes(self.dims)?;
        let opt = self.opt.to_bytes();
        Ok(encode_sections(
            STATE_MAGIC,
            STATE_VERSION,
            &[("net", &net), ("opt", &opt)],
        ))
    }

    /// Restore [`Self::state_bytes`]; nothing changes unless every part decodes and fits this
    /// learner's sizes and optimiser.
    pub fn load_state(&mut self, bytes: &[u8]) -> Result<(), Error> {
        let err = |message: String| Error::Checkpoint { message };
        let sections = decode_sections(bytes, STATE_MAGIC, STATE_VERSION).map_err(err)?;
        let net_bytes = section(&sections, "net").map_err(err)?;
        let acting = Ic3Net::from_bytes(self.dims, net_bytes, &self.device)?;
        let net = Ic3Net::from_bytes(self.dims, net_bytes, &self.device.clone().autodiff())?;
        let opt = self
            .opt
            .restored(
                section(&sections, "opt").map_err(err)?,
                &param_sizes(&acting),
            )
            .map_err(|e| err(format!("IC3Net optimiser: {e}")))?;
        (self.acting, self.net, self.opt) = (acting, net, opt);
        Ok(())
    }

    /// One whole episode in each env, from its current reset state; moves and gates sampled
    /// (`greedy`: argmax of both). Every env is reset for its next episode afterwards.
    pub fn play(&self, envs: &mut [AnyEnv], greedy: bool, rng: &mut Xoshiro256PlusPlus) -> Rollout {
        let Ic3Dims {
            n_agents: n,
            obs_dim: d,
            n_actions: a,
            hidden: h,
            ..
        } = self.dims;
        let e_count = envs.len();
        let mut r = Rollout {
            envs: e_count,
            ..Rollout::default()
        };
        let mut state = Ic3State::start(e_count, n, h, &self.device);
        let mut live = vec![true; e_count];
        let mut rewards: Vec<f32> = Vec::new();
        let mut ends: Vec<Vec<bool>> = vec![Vec::new(); e_count];
        let (mut talk, mut agent_steps) = (0usize, 0usize);
        let mut t = 0;
        while live.iter().any(|&l| l) {
            if t % self.settings.detach_gap.max(1) == 0 {
                r.window_starts.push((
                    host(state.h.clone()),
                    host(state.s.clone()),
                    host(state.gate.clone()),
                ));
            }
            // This step's inputs `[E, n, d]`, `[E, n]`.
            let mut obs = vec![0.0f32; e_count * n * d];
            let mut alive = vec![0.0f32; e_count * n];
            for (e, env) in envs.iter().enumerate() {
                if live[e] {
                    obs[e * n * d..(e + 1) * n * d].copy_from_slice(env.obs());
                    for (i, &done) in env.done().iter().enumerate() {
                        alive[e * n + i] = if done { 0.0 } else { 1.0 };
                    }
                }
            }
            let out = self.acting.step(
                Tensor::from_data(TensorData::new(obs.clone(), [e_count, n, d]), &self.device),
                Tensor::from_data(TensorData::new(alive.clone(), [e_count, n]), &self.device),
                state,
            );
            let move_logp = host(out.move_logp);
            let gate_logp = host(out.gate_logp);
            let mut moves = vec![0usize; e_count * n];
            let mut gates = vec![0.0f32; e_count * n];
            for row in 0..e_count * n {
                moves[row] = pick(&move_logp[row * a..(row + 1) * a], greedy, rng);
                gates[row] = pick(&gate_logp[row * 2..(row + 1) * 2], greedy, rng) as f32;
                if alive[row] > 0.0 {
                    talk += gates[row] as usize;
                    agent_steps += 1;
                }
            }
            let mut step_rewards = vec![0.0f32; e_count * n];
            for (e, env) in envs.iter_mut().enumerate() {
                if !live[e] {
                    continue;
                }
                let outcome = env.step(&moves[e * n..(e + 1) * n]);
                step_rewards[e * n..(e + 1) * n].copy_from_slice(outcome.rewards);
                let over = outcome.episode_over();
                r.env_steps += 1;
                ends[e].push(over);
                if over {
                    r.episodes.push(env.episode_summary());
                    env.reset(None);
                    live[e] = false;
                }
            }
            r.obs.extend_from_slice(&obs);
            r.alive.extend_from_slice(&alive);
            r.moves.extend(moves.iter().map(|&m| m as i64));
            r.gates.extend(gates.iter().map(|&g| g as i64));
            rewards.extend_from_slice(&step_rewards);
            state = Ic3State {
                gate: Tensor::from_data(TensorData::new(gates, [e_count, n]), &self.device),
                ..out.state
            };
            t += 1;
        }
        r.steps_t = t;
        r.ret = episode_returns(&rewards, &ends, t, e_count, n, self.settings.gamma);
        r.talk_rate = talk as f32 / agent_steps.max(1) as f32;
        r
    }

    /// One RMSprop step on the REINFORCE loss of `r`, window by window.
    pub fn update(&mut self, r: &Rollout) -> Ic3UpdateStats {
        let gap = self.settings.detach_gap.max(1);
        let dev = self.device.clone().autodiff();
        let loss_fn = Reinforce {
            value_coef: self.settings.value_coef,
            entropy_coef: self.settings.entropy_coef,
        };
        let mut total: Option<Vec<Option<Vec<f32>>>> = None;
        let mut loss_sum = 0.0f32;
        for w in 0..r.window_starts.len() {
            let win = replay(&self.net, self.dims, r, w, gap, &dev);
            let loss = win.loss(&loss_fn, r, &dev);
            loss_sum += host(loss.clone())[0];
            let mut grads = burn::optim::GradientsParams::from_grads(loss.backward(), &self.net);
            let g = host_grads(&self.net, &mut grads);
            total = Some(match total {
                None => g,
                Some(acc) => acc.into_iter().zip(g).map(|(x, y)| add(x, y)).collect(),
            });
        }
        if let Some(grads) = total {
            let mut params = host_values(&self.net);
            self.opt.step(self.settings.lr, &mut params, &grads, 1.0);
            self.net = with_values(self.net.clone(), params.clone());
            self.acting = with_values(self.acting.clone(), params);
        }
        let team =
            r.episodes.iter().map(|e| e.team_return).sum::<f32>() / r.episodes.len().max(1) as f32;
        Ic3UpdateStats {
            loss: loss_sum,
            team_return: team,
        }
    }
}

impl Ic3Learner {
    /// Σ over the agent-steps of `r` of log π(move) + log q(gate) under the current weights
    /// (how likely the rollout is now; tests and diagnostics).
    pub fn log_likelihood(&self, r: &Rollout) -> f32 {
        let gap = self.settings.detach_gap.max(1);
        (0..r.window_starts.len())
            .map(|w| {
                let win = replay(&self.acting, self.dims, r, w, gap, &self.device);
                let taken = |lp: Tensor<2>, idx: &[i64]| -> Vec<f32> {
                    let rows = idx.len();
                    host(lp.gather(
                        1,
                        Tensor::<2, Int>::from_data(
                            TensorData::new(idx.to_vec(), [rows, 1]),
                            &self.device,
                        ),
                    ))
                };
                let m = taken(win.move_lp, &r.moves[win.span.clone()]);
                let g = taken(win.gate_lp, &r.gates[win.span.clone()]);
                r.alive[win.span]
                    .iter()
                    .zip(m.iter().zip(&g))
                    .map(|(al, (a, b))| al * (a + b))
                    .sum::<f32>()
            })
            .sum()
    }
}

/// One BPTT window of a rollout replayed: `[rows, A]`, `[rows, 2]`, `[rows]` over its
/// agent-steps `span` (rows of `[T, E, n]`).
struct Window {
    move_lp: Tensor<2>,
    gate_lp: Tensor<2>,
    values: Tensor<1>,
    span: std::ops::Range<usize>,
}

impl Window {
    /// The window's part of the REINFORCE loss (divided by the whole rollout's env steps, so
    /// the windows' losses add up to the batch's).
    fn loss(self, loss_fn: &Reinforce, r: &Rollout, dev: &Device) -> Tensor<1> {
        let rows = self.span.len();
        let ints =
            |v: &[i64]| Tensor::<1, Int>::from_data(TensorData::new(v.to_vec(), [rows]), dev);
        let floats = |v: &[f32]| Tensor::<1>::from_data(TensorData::new(v.to_vec(), [rows]), dev);
        loss_fn.loss(
            self.move_lp,
            self.gate_lp,
            self.values,
            ints(&r.moves[self.span.clone()]),
            ints(&r.gates[self.span.clone()]),
            floats(&r.ret[self.span.clone()]),
            floats(&r.alive[self.span.clone()]),
            r.env_steps,
        )
    }
}

/// Window `w` of `r` through `net` on `dev`, from the state stored at its first step, with
/// the gates the rollout sampled (each acting at the step after).
fn replay(net: &Ic3Net, dims: Ic3Dims, r: &Rollout, w: usize, gap: usize, dev: &Device) -> Window {
    let (n, d, a, h) = (dims.n_agents, dims.obs_dim, dims.n_actions, dims.hidden);
    let e_count = r.envs;
    let (h0, s0, g0) = &r.window_starts[w];
    let (t0, t1) = (w * gap, ((w + 1) * gap).min(r.steps_t));
    let mut state = Ic3State {
        h: Tensor::from_data(TensorData::new(h0.clone(), [e_count, n, h]), dev),
        s: Tensor::from_data(TensorData::new(s0.clone(), [e_count, n, h]), dev),
        gate: Tensor::from_data(TensorData::new(g0.clone(), [e_count, n]), dev),
    };
    let row = |t: usize| t * e_count * n..(t + 1) * e_count * n;
    let (mut move_lp, mut gate_lp, mut values) = (Vec::new(), Vec::new(), Vec::new());
    for t in t0..t1 {
        let obs = r.obs[t * e_count * n * d..(t + 1) * e_count * n * d].to_vec();
        let out = net.step(
            Tensor::from_data(TensorData::new(obs, [e_count, n, d]), dev),
            Tensor::from_data(TensorData::new(r.alive[row(t)].to_vec(), [e_count, n]), dev),
            state,
        );
        move_lp.push(out.move_logp.reshape([e_count * n, a]));
        gate_lp.push(out.gate_logp.reshape([e_count * n, 2]));
        values.push(out.value.reshape([e_count * n]));
        let next_gate: Vec<f32> = r.gates[row(t)].iter().map(|&g| g as f32).collect();
        state = Ic3State {
            gate: Tensor::from_data(TensorData::new(next_gate, [e_count, n]), dev),
            ..out.state
        };
    }
    Window {
        move_lp: Tensor::cat(move_lp, 0),
        gate_lp: Tensor::cat(gate_lp, 0),
        values: Tensor::cat(values, 0),
        span: t0 * e_count * n..t1 * e_count * n,
    }
}

/// E envs of `cfg`, slot e seeded `slot_seed(seed, e)` as [`crate::env::VecEnv`] seeds them.
pub fn make_envs(cfg: &EnvConfig, count: usize, seed: u64) -> Vec<AnyEnv> {
    (0..count)
        .map(|e| make_env(cfg, slot_seed(seed, e)))
        .collect()
}

/// A seeded RNG for sampling moves and gates.
pub fn sampler(seed: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x1C3_0E7)
}

/// Per-agent returns laid out `[T, E, n]`: each env's one episode through [`returns`], zeros
/// after its end.
fn episode_returns(
    rewards: &[f32],
    ends: &[Vec<bool>],
    t_max: usize,
    e_count: usize,
    n: usize,
    gamma: f32,
) -> Vec<f32> {
    let mut out = vec![0.0; t_max * e_count * n];
    for (e, env_ends) in ends.iter().enumerate() {
        let len = env_ends.len();
        let mut own = Vec::with_capacity(len * n);
        for t in 0..len {
            own.extend_from_slice(&rewards[(t * e_count + e) * n..(t * e_count + e + 1) * n]);
        }
        let ret = returns(&own, env_ends, n, gamma);
        for t in 0..len {
            out[(t * e_count + e) * n..(t * e_count + e + 1) * n]
                .copy_from_slice(&ret[t * n..(t + 1) * n]);
        }
    }
    out
}

/// Sample an index from log-probabilities, or take the argmax.
fn pick(logp: &[f32], greedy: bool, rng: &mut Xoshiro256PlusPlus) -> usize {
    if greedy {
        crate::model::argmax_first(logp)
    } else {
        sample(logp, rng)
    }
}

fn add(x: Option<Vec<f32>>, y: Option<Vec<f32>>) -> Option<Vec<f32>> {
    match (x, y) {
        (Some(mut a), Some(b)) => {
            a.iter_mut().zip(b).for_each(|(p, q)| *p += q);
            Some(a)
        }
        (a, None) => a,
        (None, b) => b,
    }
}

fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    to_vec(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::env::{EnvConfig, SwitchConfig};

    fn tiny_switch() -> EnvConfig {
        EnvConfig::Switch(SwitchConfig {
            n_agents: 2,
            horizon: 30,
            ..SwitchConfig::default()
        })
    }

    fn dims(cfg: &EnvConfig, hidden: usize) -> Ic3Dims {
        let info = cfg.info();
        Ic3Dims {
            n_agents: info.n_agents,
            obs_dim: info.obs_dim,
            n_actions: info.n_actions,
            hidden,
            comm_passes: 1,
        }
    }

    /// A rollout plays one whole episode per env; its windows cover every step.
    #[test]
    fn a_rollout_has_one_whole_episode_per_env_and_returns_per_agent() {
        let cfg = tiny_switch();
        let learner = Ic3Learner::new(dims(&cfg, 16), Ic3Settings::default(), 3);
        let mut envs = make_envs(&cfg, 3, 5);
        let mut rng = sampler(1);
        let r = learner.play(&mut envs, false, &mut rng);
        assert_eq!(r.episodes.len(), 3);
        let lengths: usize = r.episodes.iter().map(|e| e.length).sum();
        assert_eq!(r.env_steps, lengths);
        assert_eq!(
            r.steps_t,
            r.episodes.iter().map(|e| e.length).max().unwrap()
        );
        assert_eq!(r.window_starts.len(), r.steps_t.div_ceil(10));
        // With γ = 1 the first step's return is each agent's episode return.
        let undiscounted = Ic3Learner::new(
            dims(&cfg, 16),
            Ic3Settings {
                gamma: 1.0,
                ..Ic3Settings::default()
            },
            3,
        );
        let r1 = undiscounted.play(&mut make_envs(&cfg, 3, 5), false, &mut sampler(1));
        assert_eq!(r1.episodes.len(), 3);
        let firsts: f32 = r1.ret[..3 * 2].iter().sum();
        let totals: f32 = r1.episodes.iter().map(|e| e.team_return).sum();
        assert!((firsts - totals).abs() < 1e-3, "{firsts} vs {totals}");
        assert!((0.0..=1.0).contains(&r.talk_rate));
    }

    /// An update moves the weights, and with a positive return everywhere a repeated update on
    /// the same rollout raises the log-probability of the moves taken.
    #[test]
    fn updates_raise_the_probability_of_moves_with_positive_advantage() {
        let cfg = tiny_switch();
        let settings = Ic3Settings {
            lr: 1e-2,
            value_coef: 0.0,
            ..Ic3Settings::default()
        };
        let mut learner = Ic3Learner::new(dims(&cfg, 16), settings, 3);
        let mut envs = make_envs(&cfg, 2, 5);
        let mut rng = sampler(2);
        let mut r = learner.play(&mut envs, false, &mut rng);
        // Every advantage positive: returns far above any value the fresh net predicts.
        r.ret.iter_mut().for_each(|x| *x = 100.0);
        let before = learner.log_likelihood(&r);
        for _ in 0..3 {
            learner.update(&r);
        }
        let after = learner.log_likelihood(&r);
        assert!(after > before, "{before} → {after}");
    }

    /// A learner restored from another's state continues exactly as the original: the same
    /// weights and, after one more update on the same rollout, the same weights again (RMSprop's
    /// state came along). A state that does not fit is refused and changes nothing.
    #[test]
    fn a_restored_learner_continues_as_the_original() {
        let cfg = tiny_switch();
        let d = dims(&cfg, 16);
        let mut original = Ic3Learner::new(d, Ic3Settings::default(), 3);
        let r = original.play(&mut make_envs(&cfg, 2, 5), false, &mut sampler(2));
        original.update(&r);
        let state = original.state_bytes().unwrap();
        let mut restored = Ic3Learner::new(d, Ic3Settings::default(), 99);
        assert_ne!(
            restored.policy().to_bytes(d).unwrap(),
            original.policy().to_bytes(d).unwrap()
        );
        restored.load_state(&state).unwrap();
        let weights = |l: &Ic3Learner| host_values(&l.net);
        assert_eq!(weights(&restored), weights(&original));
        original.update(&r);
        restored.update(&r);
        assert_eq!(weights(&restored), weights(&original));
        assert_eq!(
            host_values(restored.policy()),
            host_values(original.policy())
        );
        // Other sizes, or a cut file: refused, the learner as it was.
        let mut other = Ic3Learner::new(dims(&cfg, 8), Ic3Settings::default(), 3);
        let before = host_values(&other.net);
        assert!(other.load_state(&state).is_err());
        assert!(other.load_state(&state[..state.len() / 2]).is_err());
        assert_eq!(host_values(&other.net), before);
    }
}
