//! The replay [`Batch`] laid out on the device the way the learner consumes it, and the
//! n-step TD targets over it.

use burn::tensor::{Device, Int, Tensor, TensorData};

use crate::Error;
use crate::model::NetDims;
use crate::replay::Batch;

/// The batch on the (plain) device, in the learner's layout: agent-major `[n, rows, …]` with
/// rows time-major, `row = t·B + b`; `R = C·B` rows for steps 0..C−1 and `(C+1)·B` where the
/// step after the last is included.
pub(crate) struct Inputs {
    pub b: usize,
    pub c: usize,
    /// `[(C+1)·B, n, d]`
    pub obs: Tensor<3>,
    /// `[(C+1)·B, S]`: mixer states s_t (concatenated observations)
    pub states: Tensor<2>,
    /// `[n, R, 1]`
    pub actions: Tensor<3, Int>,
    /// `[R]` Σ_i r_{t,i}
    pub team_reward: Tensor<1>,
    /// `[n, R]` r_{t,i}, agent-major (the per-agent TD loss, `train.td.individual`)
    pub agent_reward: Tensor<2>,
    /// `[R]` valid and past burn-in: the steps that carry loss
    pub step_mask: Tensor<1>,
    /// Σ step_mask (> 0)
    pub mask_sum: f32,
    /// Host copies of `[R]` team reward, 1 − terminal (terminated, and truncated without
    /// truncation bootstrapping) and `valid` (time-major), for the n-step targets.
    pub host_reward: Vec<f32>,
    pub host_not_terminal: Vec<f32>,
    pub host_valid: Vec<f32>,
    /// Host copies of the stored actions `[n, R]` and of `alive` `[n, (C+1)·B]` (agent-major),
    /// for the n-step cut at non-greedy steps.
    pub host_actions: Vec<i64>,
    pub host_alive: Vec<f32>,
    /// `[n, (C+1)·B, 1]` alive (with the truncation rule of [`Batch`])
    pub alive: Tensor<3>,
    /// `[n, (C+1)·B, n]` the peers in i's Coordinator sequence: i ≠ j, both alive and, at a
    /// real step t < C, j's intent heard by i when acting (`Batch::heard`); at step C (only
    /// the target's unroll and the double-Q step see it) every alive peer
    pub present: Tensor<3>,
    /// `[R, n, P]` stored message tables
    pub table: Tensor<3>,
    /// `[n, R, P]` each receiver's own stored plan
    pub own: Tensor<3>,
    /// `[n, R, n]` the masks the online unroll reads: the stored ones, or with
    /// `train.coord.mask_flip` their counterfactual flips (`Learner::update`)
    pub listen: Tensor<3>,
    /// `[n, R, n]` the masks as stored (never flipped: `train.td.target_masks = "stored"`)
    pub stored_listen: Tensor<3>,
    /// `[n, B, h]` GRU state at chunk start
    pub h0: Tensor<3>,
    /// `[n, B, 2hc]` Coordinator state at chunk start (`None` without comm)
    pub hc0: Option<Tensor<3>>,
}

impl Inputs {
    /// Lay `batch` out for the update: time-major observations, agent-major flags and
    /// tables, the chunk-start states; the steps before `burn_in` carry no loss.
    pub(crate) fn new(
        batch: &Batch,
        dims: &NetDims,
        burn_in: usize,
        bootstrap_truncation: bool,
        device: &Device,
    ) -> Result<Self, Error> {
        batch.check(dims)?;
        let (b, c, n, d) = (batch.b, batch.c, dims.n_agents, dims.obs_dim);
        let (p, h, hc) = (dims.msg_dim(), dims.hidden, dims.coord_hidden);
        let (rows, rows1) = (c * b, (c + 1) * b);
        let obs = time_major_obs(batch, n, d);
        let alive = alive_with_truncation(batch, n);
        let (alive_am, present) = alive_and_present(batch, &alive, n);
        let steps = StepColumns::new(batch, n, p, burn_in, bootstrap_truncation);
        let mask_sum: f32 = steps.step_mask.iter().sum();
        if mask_sum <= 0.0 {
            return Err(Error::Shape {
                what: "batch.valid".into(),
                message: format!("no valid step after burn-in ({burn_in})"),
            });
        }
        let (h0, hc0) = chunk_start_states(batch, dims);

        let f3 = |v: Vec<f32>, s: [usize; 3]| Tensor::<3>::from_data(TensorData::new(v, s), device);
        let f1 = |v: Vec<f32>| {
            let len = v.len();
            Tensor::<1>::from_data(TensorData::new(v, [len]), device)
        };
        let StepColumns {
            actions,
            team_reward,
            agent_reward,
            not_terminal,
            step_mask,
            valid,
            table,
            own,
            listen,
        } = steps;
        let listen = f3(listen, [n, rows, n]);
        Ok(Self {
            b,
            c,
            states: Tensor::from_data(TensorData::new(obs.clone(), [rows1, n * d]), device),
            obs: f3(obs, [rows1, n, d]),
            host_actions: actions.clone(),
            host_alive: alive_am.clone(),
            actions: Tensor::from_data(TensorData::new(actions, [n, rows, 1]), device),
            host_reward: team_reward.clone(),
            host_not_terminal: not_terminal.clone(),
            host_valid: valid,
            team_reward: f1(team_reward),
            agent_reward: Tensor::from_data(TensorData::new(agent_reward, [n, rows]), device),
            step_mask: f1(step_mask),
            mask_sum,
            alive: f3(alive_am, [n, rows1, 1]),
            present: f3(present, [n, rows1, n]),
            table: f3(table, [rows, n, p]),
            own: f3(own, [n, rows, p]),
            stored_listen: listen.clone(),
            listen,
            h0: f3(h0, [n, b, h]),
            hc0: dims.comm.then(|| f3(hc0, [n, b, 2 * hc])),
        })
    }
}

/// Time-major observations `[(C+1)·B, n, d]` (also the mixer states `[(C+1)·B, n·d]`).
fn time_major_obs(batch: &Batch, n: usize, d: usize) -> Vec<f32> {
    let (b, c) = (batch.b, batch.c);
    let mut obs = Vec::with_capacity(batch.obs.len());
    for t in 0..=c {
        for bi in 0..b {
            let at = (bi * (c + 1) + t) * n * d;
            obs.extend_from_slice(&batch.obs[at..at + n * d]);
        }
    }
    obs
}

/// Alive `[B, C+1, n]` with the truncation rule of [`Batch`]: after a valid, non-terminal
/// step that left nobody alive (a time-limit end), the agents alive before stay alive.
fn alive_with_truncation(batch: &Batch, n: usize) -> Vec<f32> {
    let (b, c) = (batch.b, batch.c);
    let mut alive = batch.alive.clone();
    for bi in 0..b {
        for t in 0..c {
            let s = bi * c + t;
            let next = (bi * (c + 1) + t + 1) * n;
            let none_left = alive[next..next + n].iter().all(|&v| v == 0.0);
            if batch.valid[s] > 0.0 && batch.terminated[s] == 0.0 && none_left {
                let now = (bi * (c + 1) + t) * n;
                let before: Vec<f32> = alive[now..now + n].to_vec();
                alive[next..next + n].copy_from_slice(&before);
            }
        }
    }
    alive
}

/// Agent-major alive `[n, (C+1)·B]` and the Coordinator's peers `[n, (C+1)·B, n]`: i ≠ j,
/// both alive and, at a real step, j's intent heard by i when acting (docs/design.md, "Who
/// heard whom"); padding and step C have no record, so every alive peer counts there.
fn alive_and_present(batch: &Batch, alive: &[f32], n: usize) -> (Vec<f32>, Vec<f32>) {
    let (b, c) = (batch.b, batch.c);
    let rows1 = (c + 1) * b;
    let mut alive_am = vec![0.0f32; n * rows1];
    let mut present = vec![0.0f32; n * rows1 * n];
    for t in 0..=c {
        for bi in 0..b {
            let r = t * b + bi;
            let a = &alive[(bi * (c + 1) + t) * n..(bi * (c + 1) + t + 1) * n];
            let s = bi * c + t;
            let heard =
                (t < c && batch.valid[s] > 0.0).then(|| &batch.heard[s * n * n..(s + 1) * n * n]);
            for i in 0..n {
                alive_am[i * rows1 + r] = a[i];
                for j in 0..n {
                    let arrived = heard.is_none_or(|h| h[i * n + j] > 0.0);
                    if i != j && a[i] > 0.0 && a[j] > 0.0 && arrived {
                        present[(i * rows1 + r) * n + j] = 1.0;
                    }
                }
            }
        }
    }
    (alive_am, present)
}

/// The per-step columns of steps t < C, `R = C·B` rows time-major.
struct StepColumns {
    /// `[n, R]`
    actions: Vec<i64>,
    /// `[R]` Σ_i r_{t,i}
    team_reward: Vec<f32>,
    /// `[n, R]` r_{t,i}
    agent_reward: Vec<f32>,
    /// `[R]` 1 − (terminated, or truncated without truncation bootstrapping)
    not_terminal: Vec<f32>,
    /// `[R]` valid and t ≥ burn-in
    step_mask: Vec<f32>,
    /// `[R]`
    valid: Vec<f32>,
    /// `[R, n, P]` stored message tables
    table: Vec<f32>,
    /// `[n, R, P]` each receiver's own stored message
    own: Vec<f32>,
    /// `[n, R, n]` stored masks
    listen: Vec<f32>,
}

impl StepColumns {
    fn new(batch: &Batch, n: usize, p: usize, burn_in: usize, bootstrap_truncation: bool) -> Self {
        let (b, c) = (batch.b, batch.c);
        let rows = c * b;
        let mut cols = Self {
            actions: vec![0i64; n * rows],
            team_reward: vec![0.0f32; rows],
            agent_reward: vec![0.0f32; n * rows],
            not_terminal: vec![0.0f32; rows],
            step_mask: vec![0.0f32; rows],
            valid: vec![0.0f32; rows],
            table: Vec::with_capacity(rows * n * p),
            own: vec![0.0f32; n * rows * p],
            listen: vec![0.0f32; n * rows * n],
        };
        for t in 0..c {
            for bi in 0..b {
                let (r, s) = (t * b + bi, bi * c + t);
                cols.team_reward[r] = batch.rewards[s * n..(s + 1) * n].iter().sum();
                let ends = if bootstrap_truncation {
                    batch.terminated[s]
                } else {
                    batch.terminated[s].max(batch.truncated[s])
                };
                cols.not_terminal[r] = 1.0 - ends;
                cols.valid[r] = batch.valid[s];
                cols.step_mask[r] = if t >= burn_in { batch.valid[s] } else { 0.0 };
                let msgs = &batch.messages[s * n * p..(s + 1) * n * p];
                cols.table.extend_from_slice(msgs);
                for i in 0..n {
                    cols.actions[i * rows + r] = batch.actions[s * n + i];
                    cols.agent_reward[i * rows + r] = batch.rewards[s * n + i];
                    cols.own[(i * rows + r) * p..(i * rows + r + 1) * p]
                        .copy_from_slice(&msgs[i * p..(i + 1) * p]);
                    cols.listen[(i * rows + r) * n..(i * rows + r + 1) * n]
                        .copy_from_slice(&batch.listen[(s * n + i) * n..(s * n + i + 1) * n]);
                }
            }
        }
        cols
    }
}

/// Chunk-start states, agent-major: GRU `[n, B, h]` and, with comm, Coordinator
/// `[n, B, 2hc]` (empty without).
fn chunk_start_states(batch: &Batch, dims: &NetDims) -> (Vec<f32>, Vec<f32>) {
    let (n, h, hc, len) = (
        dims.n_agents,
        dims.hidden,
        dims.coord_hidden,
        dims.hidden_len(),
    );
    let mut h0 = Vec::with_capacity(n * batch.b * h);
    let mut hc0 = Vec::with_capacity(n * batch.b * 2 * hc);
    for i in 0..n {
        for bi in 0..batch.b {
            let at = (bi * n + i) * len;
            h0.extend_from_slice(&batch.hidden0[at..at + h]);
            if dims.comm {
                hc0.extend_from_slice(&batch.hidden0[at + h..at + h + 2 * hc]);
            }
        }
    }
    (h0, hc0)
}

/// n-step TD targets over time-major `[C·B]` rows (row = t·B + chunk):
/// `y_t = Σ_{k<m} γ^k r_{t+k} + γ^m · boot_{t+m−1}`, where `boot_s` is the one-step bootstrap
/// value `Q'_tot(s_{s+1})` of step s and m ≤ n stops at the chunk's end or its last valid step.
/// A step with `not_terminal = 0` ends the sum without a bootstrap. With n = 1 this is
/// `r_t + γ · not_terminal_t · boot_t`. With `greedy` (`[R]`, 1 = every alive agent's stored
/// action at that step is the online argmax) the sum also stops before a step t+k, k ≥ 1, that
/// is not greedy, bootstrapping from `boot_{t+k−1}` (Watkins's cut; step t's own action is free).
/// Also returns the mean m over valid rows (how far the targets look, after the cuts).
pub(crate) fn n_step_targets(
    reward: &[f32],
    not_terminal: &[f32],
    valid: &[f32],
    boot: &[f32],
    greedy: Option<&[f32]>,
    (c, b): (usize, usize),
    (gamma, n): (f32, usize),
) -> (Vec<f32>, f32) {
    let mut y = vec![0.0f32; c * b];
    let (mut m_sum, mut m_rows) = (0usize, 0usize);
    for j in 0..b {
        for t in 0..c {
            let (mut g, mut disc) = (0.0f32, 1.0f32);
            if valid[t * b + j] > 0.0 {
                m_rows += 1;
            }
            for k in 0..n.max(1) {
                let s = (t + k) * b + j;
                g += disc * reward[s];
                if valid[t * b + j] > 0.0 {
                    m_sum += 1;
                }
                if not_terminal[s] == 0.0 {
                    break;
                }
                disc *= gamma;
                let next_usable = k + 1 < n
                    && t + k + 1 < c
                    && valid[s + b] > 0.0
                    && greedy.is_none_or(|g| g[s + b] > 0.0);
                if !next_usable {
                    g += disc * boot[s];
                    break;
                }
            }
            y[t * b + j] = g;
        }
    }
    (y, m_sum as f32 / m_rows.max(1) as f32)
}

/// Which steps are greedy, for the n-step cut of [`n_step_targets`]: `greedy[r] = 1` (row
/// r = t·B + j, t ≥ 1) when every agent alive at step t took the online argmax there.
/// `a_star [n, R]` holds step t+1's argmax in row t·B + j (the double-Q layout), `actions
/// [n, R]` the stored actions, `alive [n, (C+1)·B]` the alive flags before each step. Rows of
/// step 0 are never a "next" step and read 1.
pub(crate) fn greedy_steps(
    a_star: &[i64],
    actions: &[i64],
    alive: &[f32],
    (n, c, b): (usize, usize, usize),
) -> Vec<f32> {
    let (rows, rows1) = (c * b, (c + 1) * b);
    (0..rows)
        .map(|r| {
            let greedy = r < b
                || (0..n).all(|i| {
                    alive[i * rows1 + r] == 0.0 || actions[i * rows + r] == a_star[i * rows + r - b]
                });
            f32::from(u8::from(greedy))
        })
        .collect()
}
