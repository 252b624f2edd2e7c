//! IC3Net (Singh, Jain & Sukhbaatar 2019), the thesis's on-policy baseline (§4.1, §4.3), as its
//! authors' code runs it (docs/design.md "Baselines", IC3Net): one network shared by every
//! agent — a linear encoder, an LSTM cell, one communication layer per pass, and move, gate and
//! value heads — and REINFORCE with a value baseline, per agent. Pure: tensors in, tensors
//! out.
//!
//! One step (`Ic3Net::step`), for agent i of n, with the gates g^{t−1} sampled at the step
//! before (all 0 at t = 0) and m_j = alive_j · g_j^{t−1}:
//!
//! * e_i = W_e o_i + b_e (no non-linearity);
//! * per pass k: c_i = C_k( m_i / (n − 1) · Σ_{j≠i} m_j h_j ), then
//!   (h_i, s_i) ← LSTM(e_i + c_i, (h_i, s_i)) — a silent agent neither sends nor hears;
//! * log π_i = log_softmax(W_a h_i + b_a), log q_i = log_softmax(W_g h_i + b_g) (index 1 =
//!   talk), V_i = w_v · h_i + b_v.

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::activation::log_softmax;
use burn::tensor::{Bytes, Device, Int, Tensor, TensorData};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

use crate::Error;
use crate::env::EnvInfo;
use crate::model::init::{Init, WeightInit};
use crate::model::layers::{Dense, fast_sigmoid, fast_tanh};
use crate::model::{bytes_to_words, decode_sections, encode_sections, section, words_to_bytes};
use crate::play::{Chooser, Listening};

/// The policy file's magic and version (`policy.bin` of an IC3Net run).
const MAGIC: &[u8; 4] = b"IC3P";
const VERSION: u32 = 1;

/// IC3Net's sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Ic3Dims {
    /// Agents n.
    pub n_agents: usize,
    /// Length d of one agent's observation.
    pub obs_dim: usize,
    /// Moves A.
    pub n_actions: usize,
    /// H: encoder, LSTM and message size (the authors' `hid_size`).
    pub hidden: usize,
    /// Communication passes K per env step (the authors' `comm_passes`, default 1).
    pub comm_passes: usize,
}

impl Ic3Dims {
    /// The sizes of IC3Net with hidden size `hidden` and `passes` on an env.
    pub fn of(info: &EnvInfo, hidden: usize, passes: usize) -> Self {
        Self {
            n_agents: info.n_agents,
            obs_dim: info.obs_dim,
            n_actions: info.n_actions,
            hidden,
            comm_passes: passes,
        }
    }

    fn to_words(self) -> Vec<u64> {
        [
            self.n_agents,
            self.obs_dim,
            self.n_actions,
            self.hidden,
            self.comm_passes,
        ]
        .map(|v| v as u64)
        .to_vec()
    }
}

/// The network, one copy shared by every agent (no agent id: the authors' code has none).
#[derive(Module, Debug)]
pub struct Ic3Net {
    /// W_e: `[d, H]`.
    encoder: Dense,
    /// LSTM input projection `[H, 4H]`, columns i | f | g | o.
    lstm_ih: Dense,
    /// LSTM hidden projection `[H, 4H]`.
    lstm_hh: Dense,
    /// C_k: `[H, H]`, one per pass.
    comm: Vec<Dense>,
    /// W_a: `[H, A]`.
    move_head: Dense,
    /// W_g: `[H, 2]`.
    gate_head: Dense,
    /// w_v: `[H, 1]`.
    value_head: Dense,
    hidden: usize,
}

/// What the network carries from one env step to the next, row-major.
#[derive(Clone, Debug)]
pub struct Ic3State {
    /// LSTM hidden h `[E, n, H]`.
    pub h: Tensor<3>,
    /// LSTM cell s `[E, n, H]`.
    pub s: Tensor<3>,
    /// The gates sampled at the step before, `[E, n]` (1 = talk).
    pub gate: Tensor<2>,
}

impl Ic3State {
    /// An episode's start: zero state, every gate 0 (nobody talks at the first step).
    pub fn start(envs: usize, n: usize, hidden: usize, device: &Device) -> Self {
        Self {
            h: Tensor::zeros([envs, n, hidden], device),
            s: Tensor::zeros([envs, n, hidden], device),
            gate: Tensor::zeros([envs, n], device),
        }
    }

    /// The same values, cut from the graph (truncated back-propagation through time).
    pub fn detach(self) -> Self {
        Self {
            h: self.h.detach(),
            s: self.s.detach(),
            gate: self.gate.detach(),
        }
    }
}

/// One step's outputs, row-major.
#[derive(Clone, Debug)]
pub struct Ic3Step {
    /// log π over the moves, `[E, n, A]`.
    pub move_logp: Tensor<3>,
    /// log q over {silent, talk}, `[E, n, 2]`.
    pub gate_logp: Tensor<3>,
    /// V, `[E, n]`.
    pub value: Tensor<2>,
    /// h and s after the last pass; `gate` still the one this step used (the caller puts the
    /// gates it samples from `gate_logp` there).
    pub state: Ic3State,
}

impl Ic3Net {
    /// PyTorch's default initialisation (U(±1/√fan_in) weights and biases), as the authors'
    /// code leaves it, from `seed`.
    pub fn new(dims: Ic3Dims, seed: u64, device: &Device) -> Self {
        let mut init = Init::new(seed);
        let how = WeightInit::TorchDefault;
        let h = dims.hidden;
        let mut dense = |d_in, d_out| Dense::new(&mut init, how, d_in, d_out, device);
        Self {
            encoder: dense(dims.obs_dim, h),
            lstm_ih: dense(h, 4 * h),
            lstm_hh: dense(h, 4 * h),
            comm: (0..dims.comm_passes.max(1)).map(|_| dense(h, h)).collect(),
            move_head: dense(h, dims.n_actions),
            gate_head: dense(h, 2),
            value_head: dense(h, 1),
            hidden: h,
        }
    }

    /// The weights as a policy file: the sizes, then burn's record (a checked container, as
    /// CoMix's `Policy::to_bytes`).
    pub fn to_bytes(&self, dims: Ic3Dims) -> Result<Vec<u8>, Error> {
        let record = self
            .clone()
            .into_record()
            .into_bytes()
            .map_err(|e| Error::Weights {
                message: e.to_string(),
            })?;
        let words = words_to_bytes(&dims.to_words());
        Ok(encode_sections(
            MAGIC,
            VERSION,
            &[("dims", &words), ("net", &record)],
        ))
    }

    /// A network of `dims` on `device` with the weights of a policy file.
    pub fn from_bytes(dims: Ic3Dims, bytes: &[u8], device: &Device) -> Result<Self, Error> {
        let err = |message: String| Error::Weights { message };
        let sections = decode_sections(bytes, MAGIC, VERSION).map_err(err)?;
        let words = bytes_to_words(section(&sections, "dims").map_err(err)?).map_err(err)?;
        if words != dims.to_words() {
            return Err(err(format!(
                "IC3Net sizes differ: the file has {words:?}, the config {:?}",
                dims.to_words()
            )));
        }
        let payload = section(&sections, "net").map_err(err)?;
        let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(payload.to_vec()))
            .map_err(|e| err(e.to_string()))?;
        Self::new(dims, 0, device)
            .try_load_record(record)
            .map_err(|e| err(e.to_string()))
    }

    /// One env step: `obs [E, n, d]`, `alive [E, n]` (1/0) → log π, log q, V and the state;
    /// every talking peer is heard (one process).
    pub fn step(&self, obs: Tensor<3>, alive: Tensor<2>, state: Ic3State) -> Ic3Step {
        self.step_heard(obs, alive, state, None)
    }

    /// [`Ic3Net::step`] where only some messages arrived (the cluster: they travel over the
    /// bus, docs/design.md "Baselines"): `heard` as [`Heard`] says; `None` hears every talker.
    pub fn step_heard(
        &self,
        obs: Tensor<3>,
        alive: Tensor<2>,
        state: Ic3State,
        heard: Option<Heard>,
    ) -> Ic3Step {
        let [envs, n, d] = obs.dims();
        let rows = envs * n;
        let h_size = self.hidden;
        // e_i = W_e o_i + b_e   [E·n, H]
        let e = self.encoder.forward(obs.reshape([rows, d]));
        // m_j = alive_j · g_j^{t−1}   [E, n]
        let m = alive * state.gate.clone();
        let (mut h, mut s) = (state.h, state.s);
        for comm in &self.comm {
            let c = match &heard {
                None => messages(comm, h.clone(), m.clone()),
                Some(w) => {
                    let sent = w.rows.clone().unwrap_or_else(|| h.clone());
                    messages_heard(comm, sent, m.clone(), w.mask.clone())
                }
            };
            let x = e.clone() + c.reshape([rows, h_size]);
            let (h2, s2) = self.lstm(x, h.reshape([rows, h_size]), s.reshape([rows, h_size]));
            h = h2.reshape([envs, n, h_size]);
            s = s2.reshape([envs, n, h_size]);
        }
        let flat = h.clone().reshape([rows, h_size]);
        let move_logp = log_softmax(self.move_head.forward(flat.clone()), 1);
        let gate_logp = log_softmax(self.gate_head.forward(flat.clone()), 1);
        let value = self.value_head.forward(flat).reshape([envs, n]);
        let a = move_logp.dims()[1];
        Ic3Step {
            move_logp: move_logp.reshape([envs, n, a]),
            gate_logp: gate_logp.reshape([envs, n, 2]),
            value,
            state: Ic3State {
                h,
                s,
                gate: state.gate,
            },
        }
    }

    /// The LSTM cell: `x, h, s [rows, H]` → `(h', s')`, gates i | f | g | o.
    fn lstm(&self, x: Tensor<2>, h: Tensor<2>, s: Tensor<2>) -> (Tensor<2>, Tensor<2>) {
        let hs = self.hidden;
        let z = self.lstm_ih.forward(x) + self.lstm_hh.forward(h);
        let i = fast_sigmoid(z.clone().narrow(1, 0, hs));
        let f = fast_sigmoid(z.clone().narrow(1, hs, hs));
        let g = fast_tanh(z.clone().narrow(1, 2 * hs, hs));
        let o = fast_sigmoid(z.narrow(1, 3 * hs, hs));
        let s2 = f * s + i * g;
        let h2 = o * fast_tanh(s2.clone());
        (h2, s2)
    }
}

/// IC3Net playing one env for `comix eval` and the seeds table: moves and gates **sampled**
/// from its softmaxes, as the authors' code acts and reports (docs/design.md "Baselines"),
/// with its own seeded RNG so one seed gives one result.
pub struct Ic3Chooser {
    net: Ic3Net,
    dims: Ic3Dims,
    state: Ic3State,
    device: Device,
    rng: Xoshiro256PlusPlus,
    talk: Vec<bool>,
}

impl Ic3Chooser {
    /// The chooser of `net`, sampling with `seed`.
    pub fn new(net: Ic3Net, dims: Ic3Dims, seed: u64, device: &Device) -> Self {
        Self {
            state: Ic3State::start(1, dims.n_agents, dims.hidden, device),
            net,
            dims,
            device: device.clone(),
            rng: Xoshiro256PlusPlus::seed_from_u64(seed ^ 0x1C3E),
            talk: vec![false; dims.n_agents * dims.n_agents],
        }
    }
}

impl Chooser for Ic3Chooser {
    fn start_episode(&mut self) {
        self.state = Ic3State::start(1, self.dims.n_agents, self.dims.hidden, &self.device);
    }

    fn choose(&mut self, obs: &[f32], done: &[bool], actions: &mut [usize]) -> Listening {
        let (n, d, a) = (self.dims.n_agents, self.dims.obs_dim, self.dims.n_actions);
        let alive: Vec<f32> = done.iter().map(|&x| if x { 0.0 } else { 1.0 }).collect();
        let gates_before: Vec<f32> = to_vec(self.state.gate.clone());
        let out = self.net.step(
            Tensor::from_data(TensorData::new(obs.to_vec(), [1, n, d]), &self.device),
            Tensor::from_data(TensorData::new(alive.clone(), [1, n]), &self.device),
            self.state.clone(),
        );
        let move_logp = to_vec(out.move_logp);
        let gate_logp = to_vec(out.gate_logp);
        let mut gates = vec![0.0f32; n];
        for i in 0..n {
            actions[i] = sample(&move_logp[i * a..(i + 1) * a], &mut self.rng);
            gates[i] = sample(&gate_logp[i * 2..(i + 1) * 2], &mut self.rng) as f32;
        }
        // Who heard whom this step: both ends alive and talking (the gates of the step before).
        let on = |j: usize| alive[j] > 0.0 && gates_before[j] > 0.0;
        let (mut listened, mut pairs) = (0u64, 0u64);
        for i in 0..n {
            for j in 0..n {
                let heard = i != j && on(i) && on(j);
                self.talk[i * n + j] = heard;
                if i != j && alive[i] > 0.0 && alive[j] > 0.0 {
                    pairs += 1;
                    listened += u64::from(heard);
                }
            }
        }
        self.state = Ic3State {
            gate: Tensor::from_data(TensorData::new(gates, [1, n]), &self.device),
            ..out.state
        };
        Listening {
            listened,
            alive_pairs: pairs,
        }
    }

    fn listen_matrix(&self) -> Option<&[bool]> {
        Some(&self.talk)
    }
}

/// Sample an index from log-probabilities.
pub(crate) fn sample(logp: &[f32], rng: &mut Xoshiro256PlusPlus) -> usize {
    let mut u: f32 = rng.random::<f32>();
    for (i, &lp) in logp.iter().enumerate() {
        u -= lp.exp();
        if u <= 0.0 {
            return i;
        }
    }
    logp.len() - 1
}

/// A tensor's values, row-major.
pub(crate) fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data().try_into_vec::<f32>().unwrap_or_default()
}

/// Which messages reached whom at a step, for [`Ic3Net::step_heard`].
#[derive(Clone, Debug)]
pub struct Heard {
    /// `[E, n(receiver), n(sender)]` 1/0: receiver i got sender j's message (i ≠ j).
    pub mask: Tensor<3>,
    /// `[E, n, H]`: the rows that arrived (zeros where none did); `None` = each sender's own
    /// h (the learner's replay, which recomputes them).
    pub rows: Option<Tensor<3>>,
}

/// [`messages`] with only the messages in `heard [E, n, n]` delivered:
/// `c_i = C( m_i / (n − 1) · Σ_j heard_ij m_j h_j )`, `sent [E, n, H]` the senders' h.
/// With `heard_ij = [i ≠ j]` it is [`messages`] up to the order of the float sums.
fn messages_heard(comm: &Dense, sent: Tensor<3>, m: Tensor<2>, heard: Tensor<3>) -> Tensor<3> {
    let [envs, n, hs] = sent.dims();
    let receiver = m.clone().unsqueeze_dim::<3>(2); // m_i   [E, n, 1]
    let sender = m.unsqueeze_dim::<3>(1); // m_j   [E, 1, n]
    let w = heard * sender * receiver / (n.max(2) - 1) as f32; // [E, n, n]
    comm.forward(w.matmul(sent).reshape([envs * n, hs]))
        .reshape([envs, n, hs])
}

/// Every agent's communication input `c_i = C( m_i / (n − 1) · Σ_{j≠i} m_j h_j )`:
/// `h [E, n, H]`, `m [E, n]` → `[E, n, H]`. The divisor is n − 1 whoever talks and C's bias is
/// added even when nothing is heard, as in the authors' `CommNetMLP.forward` (`comm_mode avg`).
fn messages(comm: &Dense, h: Tensor<3>, m: Tensor<2>) -> Tensor<3> {
    let [envs, n, hs] = h.dims();
    let m3 = m.unsqueeze_dim::<3>(2); // [E, n, 1]
    let sent = h * m3.clone(); // m_j h_j
    let all = sent.clone().sum_dim(1); // Σ_j m_j h_j   [E, 1, H]
    let others = (all - sent) * m3 / (n.max(2) - 1) as f32; // receiver's mask, self excluded
    comm.forward(others.reshape([envs * n, hs]))
        .reshape([envs, n, hs])
}

/// Per-agent Monte-Carlo returns of a batch of whole episodes laid end to end:
/// `R_t = r_t + γ · R_{t+1} · (1 − end_t)`, `rewards [T, n]` row-major, `ends [T]` true at each
/// episode's last step (the authors' `compute_grad`, no bootstrap).
pub fn returns(rewards: &[f32], ends: &[bool], n: usize, gamma: f32) -> Vec<f32> {
    let mut out = vec![0.0; rewards.len()];
    let mut next = vec![0.0f32; n];
    for t in (0..ends.len()).rev() {
        if ends[t] {
            next.iter_mut().for_each(|r| *r = 0.0);
        }
        for i in 0..n {
            next[i] = rewards[t * n + i] + gamma * next[i];
            out[t * n + i] = next[i];
        }
    }
    out
}

/// REINFORCE with a value baseline over `R` agent-steps (the authors' `compute_grad`):
/// `L = [ Σ alive·(−A·(log π(a) + log q(g)) + λ_V (V − R)²) − λ_H Σ alive·(H(π) + H(q)) ] / steps`
/// with `A = R − V` taken as a constant, so the gate learns from the same advantage as the move.
/// `move_logp [R, A]`, `gate_logp [R, 2]`, `value [R]`, `moves`, `gates` `[R]` (Int), `ret`,
/// `alive` `[R]`; `steps`: env steps in the batch (the divisor).
pub struct Reinforce {
    /// λ_V (the authors' `value_coeff`, 0.01).
    pub value_coef: f32,
    /// λ_H (the authors' `entr`, 0).
    pub entropy_coef: f32,
}

impl Reinforce {
    /// The loss, a scalar `[1]`.
    #[allow(clippy::too_many_arguments)]
    pub fn loss(
        &self,
        move_logp: Tensor<2>,
        gate_logp: Tensor<2>,
        value: Tensor<1>,
        moves: Tensor<1, Int>,
        gates: Tensor<1, Int>,
        ret: Tensor<1>,
        alive: Tensor<1>,
        steps: usize,
    ) -> Tensor<1> {
        let rows = value.dims()[0];
        let taken = |logp: Tensor<2>, idx: Tensor<1, Int>| {
            logp.gather(1, idx.reshape([rows, 1])).reshape([rows])
        };
        let entropy = |logp: Tensor<2>| -(logp.clone().exp() * logp).sum_dim(1).reshape([rows]);
        let advantage = (ret.clone() - value.clone()).detach();
        let logp = taken(move_logp.clone(), moves) + taken(gate_logp.clone(), gates);
        let policy = -(advantage * logp);
        let value_loss = (value - ret).powi_scalar(2) * self.value_coef;
        let ent = (entropy(move_logp) + entropy(gate_logp)) * self.entropy_coef;
        ((policy + value_loss - ent) * alive).sum() / steps.max(1) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::default_device;
    use burn::module::Param;
    use burn::tensor::TensorData;

    /// A `Dense` from row-major values.
    fn dense_of(w: Vec<f32>, b: Vec<f32>, d_in: usize, d_out: usize, device: &Device) -> Dense {
        Dense {
            weight: Param::from_data(TensorData::new(w, [d_in, d_out]), device),
            bias: Param::from_data(TensorData::new(b, [1, d_out]), device),
        }
    }

    fn data<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32 tensor")
    }

    fn t2(v: Vec<f32>, shape: [usize; 2], dev: &Device) -> Tensor<2> {
        Tensor::from_data(TensorData::new(v, shape), dev)
    }

    /// Returns restart at each episode's end and discount within one.
    #[test]
    fn returns_discount_within_an_episode_and_restart_at_its_end() {
        // Two agents, steps 0–1 one episode, 2–3 the next.
        let r = [1.0, 0.0, 0.0, 2.0, 5.0, 0.0, 1.0, 1.0];
        let ends = [false, true, false, true];
        let got = returns(&r, &ends, 2, 0.5);
        assert_eq!(got, vec![1.0, 1.0, 0.0, 2.0, 5.5, 0.5, 1.0, 1.0]);
    }

    /// With C the identity and no bias, agent i hears the sum of the other talkers' h over
    /// n − 1; a silent agent hears nothing and its h reaches nobody.
    #[test]
    fn a_silent_agent_neither_sends_nor_hears() {
        let dev = default_device();
        let (n, hs) = (3, 2);
        let eye = vec![1.0, 0.0, 0.0, 1.0];
        let comm = dense_of(eye, vec![0.0; hs], hs, hs, &dev);
        let h = Tensor::<3>::from_data(
            TensorData::new(vec![1.0, 2.0, 10.0, 20.0, 100.0, 200.0], [1, n, hs]),
            &dev,
        );
        // Agent 1 silent.
        let m = t2(vec![1.0, 0.0, 1.0], [1, n], &dev);
        let c = data(messages(&comm, h, m));
        assert_eq!(c, vec![50.0, 100.0, 0.0, 0.0, 0.5, 1.0]);
    }

    /// Delivering every message through the heard mask gives [`messages`]; a message that
    /// did not arrive is missing from its receiver's sum only.
    #[test]
    fn the_heard_mask_delivers_what_arrived_and_nothing_else() {
        let dev = default_device();
        let (n, hs) = (3, 2);
        let comm = dense_of(vec![1.0, 0.5, -0.25, 2.0], vec![0.1, -0.2], hs, hs, &dev);
        let h = Tensor::<3>::from_data(
            TensorData::new(vec![1.0, 2.0, 10.0, 20.0, 100.0, 200.0], [1, n, hs]),
            &dev,
        );
        let m = t2(vec![1.0, 0.0, 1.0], [1, n], &dev);
        let all: Vec<f32> = (0..n * n).map(|k| f32::from(k / n != k % n)).collect();
        let mask = |v: Vec<f32>| Tensor::<3>::from_data(TensorData::new(v, [1, n, n]), &dev);
        let want = data(messages(&comm, h.clone(), m.clone()));
        let got = data(messages_heard(
            &comm,
            h.clone(),
            m.clone(),
            mask(all.clone()),
        ));
        for (a, b) in want.iter().zip(&got) {
            assert!((a - b).abs() < 1e-5, "{want:?} vs {got:?}");
        }
        // Agent 2's message lost on the way to agent 0: agent 0 hears nothing (agent 1 is
        // silent), so it gets C's bias only; agent 2 still hears agent 0.
        let mut lost = all;
        lost[2] = 0.0;
        let got = data(messages_heard(&comm, h, m, mask(lost)));
        assert!(
            (got[0] - 0.1).abs() < 1e-6 && (got[1] + 0.2).abs() < 1e-6,
            "{got:?}"
        );
        assert!((got[4] - want[4]).abs() < 1e-5 && (got[5] - want[5]).abs() < 1e-5);
    }

    /// The gate learns through REINFORCE: with a positive advantage the loss's gradient raises
    /// the log-probability of the gate that was taken, with a negative one it lowers it; the
    /// move's head gets the same sign.
    #[test]
    fn the_gate_learns_from_the_advantage_through_reinforce() {
        let dev = default_device().autodiff();
        let dims = Ic3Dims {
            n_agents: 2,
            obs_dim: 3,
            n_actions: 4,
            hidden: 8,
            comm_passes: 1,
        };
        let net = Ic3Net::new(dims, 7, &dev);
        let obs = Tensor::<3>::from_data(
            TensorData::new(
                (0..6).map(|v| v as f32 * 0.1).collect::<Vec<_>>(),
                [1, 2, 3],
            ),
            &dev,
        );
        let alive = t2(vec![1.0, 1.0], [1, 2], &dev);
        let mut state = Ic3State::start(1, 2, 8, &dev);
        state.gate = t2(vec![1.0, 1.0], [1, 2], &dev);
        // burn keeps no graph after a backward: one forward per sign.
        for sign in [1.0f32, -1.0] {
            let out = net.step(obs.clone(), alive.clone(), state.clone());
            let v = data(out.value.clone().reshape([2]));
            // Returns one above / below V: advantage ±1 for both agents.
            let ret: Vec<f32> = v.iter().map(|x| x + sign).collect();
            let loss = Reinforce {
                value_coef: 0.0,
                entropy_coef: 0.0,
            }
            .loss(
                out.move_logp.clone().reshape([2, 4]),
                out.gate_logp.clone().reshape([2, 2]),
                out.value.clone().reshape([2]),
                Tensor::<1, Int>::from_data(TensorData::new(vec![2i64, 2], [2]), &dev),
                Tensor::<1, Int>::from_data(TensorData::new(vec![1i64, 1], [2]), &dev),
                Tensor::from_data(TensorData::new(ret, [2]), &dev),
                Tensor::from_data(TensorData::new(vec![1.0f32, 1.0], [2]), &dev),
                1,
            );
            let grads = loss.backward();
            let gate_b = data(
                net.gate_head
                    .bias
                    .val()
                    .grad(&grads)
                    .expect("gate bias grad"),
            );
            let move_b = data(
                net.move_head
                    .bias
                    .val()
                    .grad(&grads)
                    .expect("move bias grad"),
            );
            // Descent raises logit 1 (talk) for a positive advantage: ∂L/∂b₁ < 0 < ∂L/∂b₀.
            assert!(
                sign * gate_b[1] < 0.0 && sign * gate_b[0] > 0.0,
                "{sign}: {gate_b:?}"
            );
            assert!(sign * move_b[2] < 0.0, "{sign}: {move_b:?}");
            // The gradient of a softmax's logits sums to 0.
            assert!(gate_b.iter().sum::<f32>().abs() < 1e-5);
        }
    }

    /// The value term pulls V toward the return; a dead agent's rows add nothing.
    #[test]
    fn the_value_term_pulls_v_to_the_return_and_dead_rows_count_nothing() {
        let dev = default_device().autodiff();
        let value =
            Tensor::<1>::from_data(TensorData::new(vec![0.0f32, 0.0], [2]), &dev).require_grad();
        let logp = t2(vec![(0.5f32).ln(); 4], [2, 2], &dev);
        let idx = || Tensor::<1, Int>::from_data(TensorData::new(vec![0i64, 1], [2]), &dev);
        let loss = Reinforce {
            value_coef: 0.5,
            entropy_coef: 0.0,
        }
        .loss(
            logp.clone(),
            logp,
            value.clone(),
            idx(),
            idx(),
            Tensor::from_data(TensorData::new(vec![2.0f32, 3.0], [2]), &dev),
            Tensor::from_data(TensorData::new(vec![1.0f32, 0.0], [2]), &dev),
            2,
        );
        let g = data(value.grad(&loss.backward()).expect("value grad"));
        // ∂/∂V of 0.5·(V − 2)²/2 at V = 0 is −1; the dead row's gradient is 0.
        assert!((g[0] + 1.0).abs() < 1e-6 && g[1] == 0.0, "{g:?}");
    }

    /// Shapes of one step, and the state is cut from the graph by `detach`.
    #[test]
    fn a_step_gives_every_agent_its_distributions_and_value() {
        let dev = default_device();
        let dims = Ic3Dims {
            n_agents: 4,
            obs_dim: 5,
            n_actions: 5,
            hidden: 16,
            comm_passes: 2,
        };
        let net = Ic3Net::new(dims, 1, &dev);
        let obs = Tensor::<3>::zeros([3, 4, 5], &dev);
        let alive = Tensor::<2>::ones([3, 4], &dev);
        let out = net.step(obs, alive, Ic3State::start(3, 4, 16, &dev));
        assert_eq!(out.move_logp.dims(), [3, 4, 5]);
        assert_eq!(out.gate_logp.dims(), [3, 4, 2]);
        assert_eq!(out.value.dims(), [3, 4]);
        assert_eq!(out.state.h.dims(), [3, 4, 16]);
        let p: Vec<f32> = data(out.move_logp.exp().sum_dim(2).reshape([12]));
        assert!(p.iter().all(|s| (s - 1.0).abs() < 1e-5), "{p:?}");
        let _ = out.state.detach();
    }
}
