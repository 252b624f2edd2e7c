//! ATOC's network, discrete (Jiang & Lu 2018 as the thesis ran it, §4.1; docs/design.md
//! "Baselines"; sources: docs/notebook/2026-12-24-atoc-reconstruction.md §1–3, §5). One set of
//! weights shared by every agent:
//!
//! * thought: e_i = ReLU(W_e [o_i ; onehot(i)]), h_i = GRU(e_i, h_i^{t−1}) (recurrent, with the
//!   agent id the thesis added);
//! * attention unit: p_i = σ(W_2 ReLU(W_1 h_i)) on the thought cut from the graph (it learns
//!   only from its own labels, [`super::atoc_channel::attention_labels`]);
//! * channel: the BiLSTM over each group ([`super::atoc_channel::Channel`]), h̃ = h outside groups;
//! * Q head: Q_i = W_q2 ReLU(W_q1 [h_i ; h̃_i]) over the moves (the paper's action part turned
//!   into action values for Q-learning with ε-greedy acting).
//!
//! Pure: tensors in, tensors out. Layout `[R, n, ·]`: R rows (env slots, or replayed steps), n
//! agents.

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::activation::relu;
use burn::tensor::{Bytes, Device, Tensor, TensorData};

use super::atoc_channel::{Channel, GroupSlot};
use crate::Error;
use crate::env::EnvInfo;
use crate::model::init::{Init, WeightInit};
use crate::model::layers::{Dense, StackedGruCell, fast_sigmoid};
use crate::model::{bytes_to_words, decode_sections, encode_sections, section, words_to_bytes};

/// The policy file's magic and version (`policy.bin` of an ATOC run).
const MAGIC: &[u8; 4] = b"ATCP";
const VERSION: u32 = 1;

/// ATOC's sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct AtocDims {
    /// Agents n.
    pub n_agents: usize,
    /// Length d of one agent's observation.
    pub obs_dim: usize,
    /// Moves A.
    pub n_actions: usize,
    /// H: the thought's width (even: the channel's two directions are H/2 each).
    pub thought: usize,
}

impl AtocDims {
    /// The sizes of ATOC with thought width `thought` on an env.
    pub fn of(info: &EnvInfo, thought: usize) -> Self {
        Self {
            n_agents: info.n_agents,
            obs_dim: info.obs_dim,
            n_actions: info.n_actions,
            thought,
        }
    }

    fn to_words(self) -> Vec<u64> {
        [self.n_agents, self.obs_dim, self.n_actions, self.thought]
            .map(|v| v as u64)
            .to_vec()
    }
}

/// The network.
#[derive(Module, Debug)]
pub struct AtocNet {
    /// `[d + n, H]`.
    encoder: Dense,
    /// The thought's recurrence (one slot: shared).
    gru: StackedGruCell,
    /// `[H, H]`, `[H, 1]`.
    attention_1: Dense,
    attention_2: Dense,
    channel: Channel,
    /// `[2H, H]`, `[H, A]`.
    q_1: Dense,
    q_2: Dense,
    n_agents: usize,
}

impl AtocNet {
    /// Fresh weights from `seed`: Kaiming for the ReLU layers, orthogonal for the GRU, PyTorch's
    /// default for the channel (as its LSTM has).
    pub fn new(dims: AtocDims, seed: u64, device: &Device) -> Self {
        let mut init = Init::new(seed);
        let (h, kaiming) = (dims.thought, WeightInit::KaimingNormal);
        let encoder = Dense::new(&mut init, kaiming, dims.obs_dim + dims.n_agents, h, device);
        let gru = StackedGruCell::new(&mut init, 1, h, h, device);
        let attention_1 = Dense::new(&mut init, kaiming, h, h, device);
        let attention_2 = Dense::new(&mut init, WeightInit::XavierNormal, h, 1, device);
        let q_1 = Dense::new(&mut init, kaiming, 2 * h, h, device);
        let q_2 = Dense::new(
            &mut init,
            WeightInit::XavierNormal,
            h,
            dims.n_actions,
            device,
        );
        Self {
            encoder,
            gru,
            attention_1,
            attention_2,
            channel: Channel::new(h, seed ^ 0xA70C, device),
            q_1,
            q_2,
            n_agents: dims.n_agents,
        }
    }

    /// The weights as a policy file: the sizes, then burn's record (a checked container, as
    /// CoMix's `Policy::to_bytes`).
    pub fn to_bytes(&self, dims: AtocDims) -> Result<Vec<u8>, Error> {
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
    pub fn from_bytes(dims: AtocDims, bytes: &[u8], device: &Device) -> Result<Self, Error> {
        let err = |message: String| Error::Weights { message };
        let sections = decode_sections(bytes, MAGIC, VERSION).map_err(err)?;
        let words = bytes_to_words(section(&sections, "dims").map_err(err)?).map_err(err)?;
        if words != dims.to_words() {
            return Err(err(format!(
                "ATOC sizes differ: the file has {words:?}, the config {:?}",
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

    /// One step of the thought: `obs [R, n, d]`, `h [R, n, H]` → `h' [R, n, H]`.
    pub fn thought(&self, obs: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
        let [rows, n, d] = obs.dims();
        let width = h.dims()[2];
        let ids = agent_ids(rows, n, &obs.device()); // [R, n, n]
        let x = Tensor::cat(vec![obs, ids], 2).reshape([rows * n, d + n]);
        let e = relu(self.encoder.forward(x)).reshape([1, rows * n, width]);
        self.gru
            .forward(e, h.reshape([1, rows * n, width]))
            .reshape([rows, n, width])
    }

    /// p_i, the probability that agent i initiates, `[R, n]`; no gradient reaches the thought.
    pub fn attention(&self, h: Tensor<3>) -> Tensor<2> {
        let [rows, n, width] = h.dims();
        let x = h.detach().reshape([rows * n, width]);
        let z = self.attention_2.forward(relu(self.attention_1.forward(x)));
        fast_sigmoid(z).reshape([rows, n])
    }

    /// The integrated thoughts h̃ `[R, n, H]` of the groups in `slots`.
    pub fn integrate(&self, h: Tensor<3>, slots: &[GroupSlot]) -> Tensor<3> {
        self.channel.integrate(h, slots)
    }

    /// Q_i([h_i ; h̃_i]) `[R, n, A]`; with `h_tilde = h` the value without communication.
    pub fn q(&self, h: Tensor<3>, h_tilde: Tensor<3>) -> Tensor<3> {
        let [rows, n, width] = h.dims();
        let x = Tensor::cat(vec![h, h_tilde], 2).reshape([rows * n, 2 * width]);
        let q = self.q_2.forward(relu(self.q_1.forward(x)));
        let a = q.dims()[1];
        q.reshape([rows, n, a])
    }

    /// Agents n.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }
}

/// onehot(i) for every row: `[R, n, n]`.
fn agent_ids(rows: usize, n: usize, device: &Device) -> Tensor<3> {
    let mut v = vec![0.0f32; rows * n * n];
    for r in 0..rows {
        for i in 0..n {
            v[(r * n + i) * n + i] = 1.0;
        }
    }
    Tensor::from_data(TensorData::new(v, [rows, n, n]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::baseline::atoc_channel::group_slots;
    use crate::baseline::atoc_groups::Group;
    use crate::model::default_device;

    const DIMS: AtocDims = AtocDims {
        n_agents: 3,
        obs_dim: 5,
        n_actions: 4,
        thought: 8,
    };

    fn host<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec().unwrap()
    }

    #[test]
    fn shapes_the_agent_id_and_q_without_communication() {
        let dev = default_device();
        let net = AtocNet::new(DIMS, 4, &dev);
        // Every agent sees the same observation: only its id tells them apart.
        let obs = Tensor::<3>::ones([2, 3, 5], &dev);
        let h = net.thought(obs, Tensor::zeros([2, 3, 8], &dev));
        assert_eq!(h.dims(), [2, 3, 8]);
        let v = host(h.clone());
        assert_ne!(v[..8], v[8..16], "agents 0 and 1 differ by their id");
        assert_eq!(v[..24], v[24..], "rows with the same inputs agree");
        let p = host(net.attention(h.clone()));
        assert_eq!(p.len(), 6);
        assert!(p.iter().all(|&x| x > 0.0 && x < 1.0));
        // No group: h̃ = h, and Q equals Q([h ; h]).
        let h_tilde = net.integrate(h.clone(), &[]);
        assert_eq!(host(h_tilde.clone()), host(h.clone()));
        let q = net.q(h.clone(), h_tilde);
        assert_eq!(q.dims(), [2, 3, 4]);
        // A group of agents 0 and 2 in row 0 changes their Q there and nothing else.
        let group = Group {
            members: vec![0, 2],
        };
        let slots = group_slots(&[vec![group], vec![]], 3, 3, &dev);
        let q_comm = host(net.q(h.clone(), net.integrate(h, &slots)));
        let q_alone = host(q);
        let agent =
            |v: &[f32], r: usize, i: usize| v[(r * 3 + i) * 4..(r * 3 + i + 1) * 4].to_vec();
        assert_ne!(agent(&q_comm, 0, 0), agent(&q_alone, 0, 0));
        assert_ne!(agent(&q_comm, 0, 2), agent(&q_alone, 0, 2));
        assert_eq!(agent(&q_comm, 0, 1), agent(&q_alone, 0, 1));
        for i in 0..3 {
            assert_eq!(agent(&q_comm, 1, i), agent(&q_alone, 1, i));
        }
    }

    #[test]
    fn a_policy_file_round_trips_and_refuses_other_sizes() {
        let dev = default_device();
        let net = AtocNet::new(DIMS, 4, &dev);
        let bytes = net.to_bytes(DIMS).unwrap();
        let back = AtocNet::from_bytes(DIMS, &bytes, &dev).unwrap();
        let obs = Tensor::<3>::ones([1, 3, 5], &dev);
        let h0 = Tensor::zeros([1, 3, 8], &dev);
        assert_eq!(
            host(net.thought(obs.clone(), h0.clone())),
            host(back.thought(obs, h0))
        );
        let wider = AtocDims {
            thought: 10,
            ..DIMS
        };
        assert!(AtocNet::from_bytes(wider, &bytes, &dev).is_err());
        assert!(AtocNet::from_bytes(DIMS, &bytes[..bytes.len() - 3], &dev).is_err());
    }

    #[test]
    fn the_attention_unit_sends_no_gradient_into_the_thought() {
        let dev = default_device().autodiff();
        let net = AtocNet::new(DIMS, 9, &dev);
        let obs = Tensor::<3>::ones([1, 3, 5], &dev);
        let h = net.thought(obs, Tensor::zeros([1, 3, 8], &dev));
        // Through the attention unit alone: the encoder gets nothing, the unit itself does.
        let grads = net.attention(h.clone()).sum().backward();
        assert!(net.encoder.weight.val().grad(&grads).is_none());
        assert!(net.attention_1.weight.val().grad(&grads).is_some());
        // Through the Q head: the encoder learns.
        let grads = net.q(h.clone(), h).sum().backward();
        assert!(net.encoder.weight.val().grad(&grads).is_some());
    }
}
