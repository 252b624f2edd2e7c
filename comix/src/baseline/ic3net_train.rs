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

use super::ic3net::{Heard, Ic3Dims, Ic3Net, Ic3State, Reinforce, returns, sample, to_vec};
use crate::Error;
use crate::env::{AnyEnv, EnvConfig, EpisodeSummary, MultiAgentEnv, make_env, slot_seed};
use crate::learn::optim::{
    HostOptimizer, host_grads, host_values, param_sizes, rms_prop, with_values,
};
use crate::model::default_device;
use crate::model::{decode_sections, encode_sections, section};
use crate::runner::FinishedEpisode;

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

/// One update's episodes, time-major `[T, E, n, …]`, T the longest episode. The fields are
/// public for the wire (`bus::wire`), which checks their lengths against [`Rollout::check`].
#[derive(Clone, Debug, Default)]
pub struct Rollout {
    /// E.
    pub envs: usize,
    /// T.
    pub steps_t: usize,
    /// Observations acted on `[T, E, n, d]` (zeros once an env's episode is over).
    pub obs: Vec<f32>,
    /// 1 while the agent is in the episode, `[T, E, n]`.
    pub alive: Vec<f32>,
    /// Moves sampled `[T, E, n]`.
    pub moves: Vec<i64>,
    /// Gates sampled `[T, E, n]` (1 = talk at the next step).
    pub gates: Vec<i64>,
    /// Per-agent returns `[T, E, n]`.
    pub ret: Vec<f32>,
    /// `[T, E, n(receiver), n(sender)]` 1/0: whose message arrived at each step (an actor's
    /// rollout, its messages over the bus); `None`: every talker was heard (one process).
    pub heard: Option<Vec<f32>>,
    /// The recurrent state at each window's first step: `(h, s)` `[E, n, H]`, gates `[E, n]`.
    pub window_starts: Vec<(Vec<f32>, Vec<f32>, Vec<f32>)>,
    /// Env steps played (the loss's divisor).
    pub env_steps: usize,
    /// The episodes, one per env (not on the wire: an actor sends them as episode stats).
    pub episodes: Vec<EpisodeSummary>,
    /// Share of agent-steps with the gate on (the authors' `comm_action`).
    pub talk_rate: f32,
}

impl Rollout {
    /// Whether every field has the length `dims` and `gap` (the BPTT window) give it:
    /// `Err(field)` names the first that does not.
    pub fn check(&self, dims: Ic3Dims, gap: usize) -> Result<(), String> {
        let (t, e, n) = (self.steps_t, self.envs, dims.n_agents);
        let rows = t * e * n;
        let w = t.div_ceil(gap.max(1));
        let bad = |f: &str, got: usize, want: usize| {
            (got != want).then(|| format!("{f} has {got} values, not {want}"))
        };
        let mut errs = vec![
            bad("obs", self.obs.len(), rows * dims.obs_dim),
            bad("alive", self.alive.len(), rows),
            bad("moves", self.moves.len(), rows),
            bad("gates", self.gates.len(), rows),
            bad("returns", self.ret.len(), rows),
            bad("windows", self.window_starts.len(), w),
        ];
        if let Some(h) = &self.heard {
            errs.push(bad("heard", h.len(), rows * n));
        }
        for (h, s, g) in &self.window_starts {
            errs.push(bad("window h", h.len(), e * n * dims.hidden));
            errs.push(bad("window s", s.len(), e * n * dims.hidden));
            errs.push(bad("window gates", g.len(), e * n));
        }
        if self
            .moves
            .iter()
            .any(|&m| m < 0 || m as usize >= dims.n_actions)
        {
            errs.push(Some(format!("a move ≥ {} actions", dims.n_actions)));
        }
        match errs.into_iter().flatten().next() {
            Some(e) => Err(e),
            None => Ok(()),
        }
    }

    /// The rollouts of several actors as one batch of `Σ E` envs (the learner's update on
    /// `train.n_envs` episodes): T the longest, the shorter ones padded with absent agents,
    /// the heard masks kept (every talker heard where a part has none).
    pub fn concat(parts: &[Rollout], dims: Ic3Dims, gap: usize) -> Rollout {
        let (n, d, hs) = (dims.n_agents, dims.obs_dim, dims.hidden);
        let t_max = parts.iter().map(|p| p.steps_t).max().unwrap_or(0);
        let envs: usize = parts.iter().map(|p| p.envs).sum();
        let windows = t_max.div_ceil(gap.max(1));
        let any_heard = parts.iter().any(|p| p.heard.is_some());
        let mut out = Rollout {
            envs,
            steps_t: t_max,
            env_steps: parts.iter().map(|p| p.env_steps).sum(),
            episodes: parts.iter().flat_map(|p| p.episodes.clone()).collect(),
            heard: any_heard.then(Vec::new),
            ..Rollout::default()
        };
        for t in 0..t_max {
            for p in parts {
                let (k, here) = (p.envs * n, t < p.steps_t);
                let rows = t * k..(t + 1) * k;
                let take = |v: &[f32], w: usize| -> Vec<f32> {
                    if here {
                        v[rows.start * w..rows.end * w].to_vec()
                    } else {
                        vec![0.0; k * w]
                    }
                };
                let take_i = |v: &[i64]| -> Vec<i64> {
                    if here {
                        v[rows.clone()].to_vec()
                    } else {
                        vec![0; k]
                    }
                };
                out.obs.extend(take(&p.obs, d));
                out.alive.extend(take(&p.alive, 1));
                out.ret.extend(take(&p.ret, 1));
                out.moves.extend(take_i(&p.moves));
                out.gates.extend(take_i(&p.gates));
                if let Some(h) = out.heard.as_mut() {
                    match &p.heard {
                        Some(v) if here => h.extend_from_slice(&v[rows.start * n..rows.end * n]),
                        _ => h.extend(all_heard(p.envs, n)),
                    }
                }
            }
        }
        for w in 0..windows {
            let (mut h, mut s, mut g) = (Vec::new(), Vec::new(), Vec::new());
            for p in parts {
                match p.window_starts.get(w) {
                    Some((ph, ps, pg)) => {
                        h.extend_from_slice(ph);
                        s.extend_from_slice(ps);
                        g.extend_from_slice(pg);
                    }
                    None => {
                        h.extend(std::iter::repeat_n(0.0, p.envs * n * hs));
                        s.extend(std::iter::repeat_n(0.0, p.envs * n * hs));
                        g.extend(std::iter::repeat_n(0.0, p.envs * n));
                    }
                }
            }
            out.window_starts.push((h, s, g));
        }
        let agent_steps: f32 = parts.iter().map(|p| p.alive.iter().sum::<f32>()).sum();
        let talked: f32 = parts
            .iter()
            .map(|p| p.talk_rate * p.alive.iter().sum::<f32>())
            .sum();
        out.talk_rate = talked / agent_steps.max(1.0);
        out
    }
}

/// `[E, n, n]` with every ordered pair of distinct agents heard.
fn all_heard(envs: usize, n: usize) -> impl Iterator<Item = f32> {
    (0..envs * n * n).map(move |k| f32::from((k / n) % n != k % n))
}

/// What the agents of one env row send at a step over the bus: each agent's h `[E, n, H]`
/// and whether it talks there `[E·n]` (alive and its gate of the step before on).
pub struct Outgoing {
    /// `[E, n, H]` the LSTM's h before the step.
    pub h: Vec<f32>,
    /// `[E·n]` m_j = alive_j · g_j^{t−1}.
    pub talking: Vec<bool>,
}

/// The messages that reached each receiver at a step: `mask [E, n(receiver), n(sender)]`
/// and the rows that arrived, `rows [E, n, H]` (zeros where none did).
pub struct Delivered<'a> {
    /// Receiver i got sender j's message (i ≠ j).
    pub mask: &'a [bool],
    /// The senders' rows as they arrived.
    pub rows: &'a [f32],
}

/// E envs each playing one whole episode, step by step, for one on-policy update (IC3Net's
/// acting; docs/design.md "Baselines"). In one process [`Ic3Learner::play`] hears every
/// talker; an actor sends [`Ic3Acting::outgoing`] over the bus and steps with what arrived.
pub struct Ic3Acting {
    dims: Ic3Dims,
    gap: usize,
    gamma: f32,
    device: Device,
    state: Ic3State,
    /// The env's episode is still running.
    live: Vec<bool>,
    r: Rollout,
    rewards: Vec<f32>,
    ends: Vec<Vec<bool>>,
    /// `(listened, alive)` ordered pairs of each env's running episode.
    pairs: Vec<(u64, u64)>,
    talk: usize,
    agent_steps: usize,
    t: usize,
}

impl Ic3Acting {
    /// A batch of `envs` episodes about to start (the envs freshly reset).
    pub fn new(dims: Ic3Dims, settings: &Ic3Settings, envs: usize) -> Self {
        let device = default_device();
        Self {
            state: Ic3State::start(envs, dims.n_agents, dims.hidden, &device),
            dims,
            gap: settings.detach_gap.max(1),
            gamma: settings.gamma,
            device,
            live: vec![true; envs],
            r: Rollout {
                envs,
                ..Rollout::default()
            },
            rewards: Vec::new(),
            ends: vec![Vec::new(); envs],
            pairs: vec![(0, 0); envs],
            talk: 0,
            agent_steps: 0,
            t: 0,
        }
    }

    /// Env steps played in this batch so far.
    pub fn env_steps(&self) -> usize {
        self.r.env_steps
    }

    /// Whether every env's episode has ended (the batch is complete).
    pub fn over(&self) -> bool {
        !self.live.iter().any(|&l| l)
    }

    /// Alive flags `[E·n]` now (false in an env whose episode ended).
    pub fn alive(&self, envs: &[AnyEnv]) -> Vec<bool> {
        let n = self.dims.n_agents;
        let mut alive = vec![false; envs.len() * n];
        for (e, env) in envs.iter().enumerate().filter(|&(e, _)| self.live[e]) {
            for (i, &done) in env.done().iter().enumerate() {
                alive[e * n + i] = !done;
            }
        }
        alive
    }

    /// This step's messages: every agent's h and whether it talks.
    pub fn outgoing(&self, envs: &[AnyEnv]) -> Outgoing {
        let gates = host(self.state.gate.clone());
        let talking = self
            .alive(envs)
            .iter()
            .zip(&gates)
            .map(|(&a, &g)| a && g > 0.0)
            .collect();
        Outgoing {
            h: host(self.state.h.clone()),
            talking,
        }
    }

    /// One step of every env whose episode runs: the network on what arrived (`None`: every
    /// talker heard), moves and gates sampled (`greedy`: argmax). Returns the episodes that
    /// ended (their envs reset, not stepped again in this batch).
    pub fn step(
        &mut self,
        net: &Ic3Net,
        envs: &mut [AnyEnv],
        delivered: Option<Delivered<'_>>,
        greedy: bool,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Vec<FinishedEpisode> {
        let Ic3Dims {
            n_agents: n,
            obs_dim: d,
            n_actions: a,
            hidden: h,
            ..
        } = self.dims;
        let e_count = envs.len();
        let dev = self.device.clone();
        if self.t.is_multiple_of(self.gap) {
            self.r.window_starts.push((
                host(self.state.h.clone()),
                host(self.state.s.clone()),
                host(self.state.gate.clone()),
            ));
        }
        // This step's inputs `[E, n, d]`, `[E, n]`.
        let mut obs = vec![0.0f32; e_count * n * d];
        for (e, env) in envs.iter().enumerate().filter(|&(e, _)| self.live[e]) {
            obs[e * n * d..(e + 1) * n * d].copy_from_slice(env.obs());
        }
        let alive_b = self.alive(envs);
        let alive: Vec<f32> = alive_b.iter().map(|&x| f32::from(u8::from(x))).collect();
        let gates_before = host(self.state.gate.clone());
        let heard = delivered.as_ref().map(|w| {
            let mask: Vec<f32> = w.mask.iter().map(|&x| f32::from(u8::from(x))).collect();
            let rows = Tensor::from_data(TensorData::new(w.rows.to_vec(), [e_count, n, h]), &dev);
            (mask, rows)
        });
        self.count_pairs(&alive_b, &gates_before, heard.as_ref().map(|(m, _)| &m[..]));
        let state = std::mem::replace(&mut self.state, Ic3State::start(e_count, n, h, &dev));
        let out = net.step_heard(
            Tensor::from_data(TensorData::new(obs.clone(), [e_count, n, d]), &dev),
            Tensor::from_data(TensorData::new(alive.clone(), [e_count, n]), &dev),
            state,
            heard.as_ref().map(|(mask, rows)| Heard {
                mask: Tensor::from_data(TensorData::new(mask.clone(), [e_count, n, n]), &dev),
                rows: Some(rows.clone()),
            }),
        );
        self.keep_heard(heard.map(|(m, _)| m), e_count);
        let move_logp = host(out.move_logp);
        let gate_logp = host(out.gate_logp);
        let mut moves = vec![0usize; e_count * n];
        let mut gates = vec![0.0f32; e_count * n];
        for row in 0..e_count * n {
            moves[row] = pick(&move_logp[row * a..(row + 1) * a], greedy, rng);
            gates[row] = pick(&gate_logp[row * 2..(row + 1) * 2], greedy, rng) as f32;
            if alive[row] > 0.0 {
                self.talk += gates[row] as usize;
                self.agent_steps += 1;
            }
        }
        let mut step_rewards = vec![0.0f32; e_count * n];
        let mut ended = Vec::new();
        for (e, env) in envs.iter_mut().enumerate() {
            if !self.live[e] {
                continue;
            }
            let outcome = env.step(&moves[e * n..(e + 1) * n]);
            step_rewards[e * n..(e + 1) * n].copy_from_slice(outcome.rewards);
            let over = outcome.episode_over();
            self.r.env_steps += 1;
            self.ends[e].push(over);
            if over {
                let summary = env.episode_summary();
                self.r.episodes.push(summary.clone());
                let (listened_pairs, alive_pairs) = std::mem::take(&mut self.pairs[e]);
                ended.push(FinishedEpisode {
                    env_slot: e,
                    summary,
                    listened_pairs,
                    alive_pairs,
                });
                env.reset(None);
                self.live[e] = false;
            }
        }
        self.r.obs.extend_from_slice(&obs);
        self.r.alive.extend_from_slice(&alive);
        self.r.moves.extend(moves.iter().map(|&m| m as i64));
        self.r.gates.extend(gates.iter().map(|&g| g as i64));
        self.rewards.extend_from_slice(&step_rewards);
        self.state = Ic3State {
            gate: Tensor::from_data(TensorData::new(gates, [e_count, n]), &dev),
            ..out.state
        };
        self.t += 1;
        ended
    }

    /// The batch as a rollout (returns computed); `self` starts a new batch of as many envs.
    pub fn finish(&mut self) -> Rollout {
        let (e_count, n) = (self.r.envs, self.dims.n_agents);
        let settings = Ic3Settings {
            detach_gap: self.gap,
            gamma: self.gamma,
            ..Ic3Settings::default()
        };
        let fresh = Self::new(self.dims, &settings, e_count);
        let done = std::mem::replace(self, fresh);
        let mut r = done.r;
        r.steps_t = done.t;
        r.ret = episode_returns(&done.rewards, &done.ends, done.t, e_count, n, done.gamma);
        r.talk_rate = done.talk as f32 / done.agent_steps.max(1) as f32;
        r
    }

    /// Listened and alive ordered pairs of this step into each env's episode: i heard j when
    /// both are alive and talking (the gates of the step before) and j's message arrived.
    fn count_pairs(&mut self, alive: &[bool], gates: &[f32], mask: Option<&[f32]>) {
        let n = self.dims.n_agents;
        for (e, pairs) in self.pairs.iter_mut().enumerate() {
            let on = |j: usize| alive[e * n + j] && gates[e * n + j] > 0.0;
            for i in 0..n {
                for j in (0..n).filter(|&j| j != i && alive[e * n + i] && alive[e * n + j]) {
                    let arrived = mask.is_none_or(|m| m[(e * n + i) * n + j] > 0.0);
                    pairs.0 += u64::from(on(i) && on(j) && arrived);
                    pairs.1 += 1;
                }
            }
        }
    }

    /// The step's heard mask into the rollout (a batch heard over the bus keeps one per step).
    fn keep_heard(&mut self, mask: Option<Vec<f32>>, e_count: usize) {
        let n = self.dims.n_agents;
        match (mask, self.r.heard.as_mut()) {
            (Some(m), Some(h)) => h.extend(m),
            (Some(m), None) => {
                let mut h: Vec<f32> = (0..self.t).flat_map(|_| all_heard(e_count, n)).collect();
                h.extend(m);
                self.r.heard = Some(h);
            }
            (None, Some(h)) => h.extend(all_heard(e_count, n)),
            (None, None) => {}
        }
    }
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
    /// (`greedy`: argmax of both), every message heard. Every env is reset for its next
    /// episode afterwards.
    pub fn play(&self, envs: &mut [AnyEnv], greedy: bool, rng: &mut Xoshiro256PlusPlus) -> Rollout {
        let mut acting = Ic3Acting::new(self.dims, &self.settings, envs.len());
        while !acting.over() {
            acting.step(&self.acting, envs, None, greedy, rng);
        }
        acting.finish()
    }

    /// The settings this learner trains with.
    pub fn settings(&self) -> &Ic3Settings {
        &self.settings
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
        let heard = r.heard.as_ref().map(|m| Heard {
            mask: Tensor::from_data(
                TensorData::new(
                    m[row(t).start * n..row(t).end * n].to_vec(),
                    [e_count, n, n],
                ),
                dev,
            ),
            rows: None,
        });
        let out = net.step_heard(
            Tensor::from_data(TensorData::new(obs, [e_count, n, d]), dev),
            Tensor::from_data(TensorData::new(r.alive[row(t)].to_vec(), [e_count, n]), dev),
            state,
            heard,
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

    /// Stepping with the messages delivered as an actor delivers them over the bus (rows of
    /// the talkers, a heard mask) plays the same batch as one process; a batch heard so
    /// replays to the same likelihood under the learner.
    #[test]
    fn messages_delivered_over_the_bus_play_and_replay_as_in_one_process() {
        let cfg = tiny_switch();
        let d = dims(&cfg, 16);
        let learner = Ic3Learner::new(d, Ic3Settings::default(), 3);
        let local = learner.play(&mut make_envs(&cfg, 3, 5), false, &mut sampler(1));
        let mut envs = make_envs(&cfg, 3, 5);
        let mut rng = sampler(1);
        let mut acting = Ic3Acting::new(d, learner.settings(), 3);
        let (n, h) = (d.n_agents, d.hidden);
        while !acting.over() {
            let out = acting.outgoing(&envs);
            let alive = acting.alive(&envs);
            let mut rows = vec![0.0f32; 3 * n * h];
            let mut mask = vec![false; 3 * n * n];
            for e in 0..3 {
                for j in 0..n {
                    let r = (e * n + j) * h..(e * n + j + 1) * h;
                    if out.talking[e * n + j] {
                        rows[r.clone()].copy_from_slice(&out.h[r]);
                    }
                    for i in (0..n).filter(|&i| i != j) {
                        mask[(e * n + i) * n + j] = alive[e * n + i] && out.talking[e * n + j];
                    }
                }
            }
            let delivered = Delivered {
                mask: &mask,
                rows: &rows,
            };
            acting.step(
                learner.policy(),
                &mut envs,
                Some(delivered),
                false,
                &mut rng,
            );
        }
        let bus = acting.finish();
        assert_eq!(bus.moves, local.moves);
        assert_eq!(bus.gates, local.gates);
        assert_eq!(bus.obs, local.obs);
        assert_eq!(bus.env_steps, local.env_steps);
        assert!(bus.heard.is_some() && local.heard.is_none());
        bus.check(d, 10).unwrap();
        let (a, b) = (learner.log_likelihood(&local), learner.log_likelihood(&bus));
        assert!((a - b).abs() < 1e-3 * a.abs().max(1.0), "{a} vs {b}");
    }

    /// Batches of several actors joined into one: T the longest, envs and env steps summed,
    /// every agent-step's likelihood kept (padding is absent agents), shapes consistent.
    #[test]
    fn joined_batches_keep_every_agent_step_and_nothing_else() {
        let cfg = tiny_switch();
        let d = dims(&cfg, 16);
        let learner = Ic3Learner::new(d, Ic3Settings::default(), 3);
        let r1 = learner.play(&mut make_envs(&cfg, 2, 5), false, &mut sampler(1));
        let r2 = learner.play(&mut make_envs(&cfg, 1, 9), false, &mut sampler(2));
        let both = Rollout::concat(&[r1.clone(), r2.clone()], d, 10);
        both.check(d, 10).unwrap();
        assert_eq!(both.envs, 3);
        assert_eq!(both.steps_t, r1.steps_t.max(r2.steps_t));
        assert_eq!(both.env_steps, r1.env_steps + r2.env_steps);
        assert_eq!(both.episodes.len(), 3);
        let alive = |r: &Rollout| r.alive.iter().sum::<f32>();
        assert_eq!(alive(&both), alive(&r1) + alive(&r2));
        let (l1, l2, l) = (
            learner.log_likelihood(&r1),
            learner.log_likelihood(&r2),
            learner.log_likelihood(&both),
        );
        assert!(
            (l - (l1 + l2)).abs() < 1e-3 * l.abs().max(1.0),
            "{l} vs {l1} + {l2}"
        );
        // A wrong length is named.
        let mut bad = both.clone();
        bad.ret.pop();
        assert!(bad.check(d, 10).unwrap_err().contains("returns"));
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
