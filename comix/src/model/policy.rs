//! The acting API: a [`CoMixNet`] on the plain device, stepped in two phases so that the
//! agents' boundary stays narrow (a later issue can put every agent in its own process and
//! move the messages over the bus between the phases).
//!
//! 1. [`Policy::self_step`]: per env row and agent — features, GRU, Q_self, greedy action,
//!    outgoing message m_i.
//! 2. [`Policy::coordinate`]: given the messages that actually arrived — Coordinator (hard
//!    Gumbel-softmax or argmax), mask, intents, combination → Q_i.
//!
//! Everything crossing this API is plain `Vec<f32>` / `Vec<bool>` / `Vec<usize>` in row-major
//! `[E, n, …]` order; tensors stay inside.

use burn::module::Module;
use burn::store::ModuleRecord;
use burn::tensor::{Bytes, Device, Tensor, TensorData};

use super::codec;
use super::net::{CoMixNet, NetDims};
use crate::Error;
use crate::config::AgentConfig;
use crate::env::EnvInfo;

const POLICY_MAGIC: &[u8; 4] = b"CMXP";
const POLICY_VERSION: u32 = 2;

/// Recurrent state of E env rows × n agents: per agent `hidden_len` floats, the GRU hidden h
/// first, then the Coordinator's forward and backward states (when `comm`).
#[derive(Clone, Debug, PartialEq)]
pub struct RecurrentState {
    /// `[E, n, hidden_len]`
    pub hidden: Vec<f32>,
    rows: usize,
    n_agents: usize,
    hidden_len: usize,
}

impl RecurrentState {
    /// All-zero state (every episode starts here).
    pub fn zeros(rows: usize, n_agents: usize, hidden_len: usize) -> Self {
        Self {
            hidden: vec![0.0; rows * n_agents * hidden_len],
            rows,
            n_agents,
            hidden_len,
        }
    }

    /// E: env rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// n: agents per env row.
    pub fn n_agents(&self) -> usize {
        self.n_agents
    }

    /// Floats of state per agent.
    pub fn hidden_len(&self) -> usize {
        self.hidden_len
    }

    /// Zero row `e` (its episode starts over).
    pub fn reset_row(&mut self, e: usize) {
        let len = self.n_agents * self.hidden_len;
        self.hidden[e * len..(e + 1) * len].fill(0.0);
    }

    /// Row `e`, `[n, hidden_len]`: what a transition chunk stores as its start state.
    pub fn row(&self, e: usize) -> &[f32] {
        let len = self.n_agents * self.hidden_len;
        &self.hidden[e * len..(e + 1) * len]
    }

    /// The whole state, `[E, n, hidden_len]`.
    pub fn as_slice(&self) -> &[f32] {
        &self.hidden
    }

    /// Floats `offset..offset+width` of every agent's state, agent-major `[n, E, width]`.
    fn gather(&self, offset: usize, width: usize) -> Vec<f32> {
        let (rows, n, len) = (self.rows, self.n_agents, self.hidden_len);
        let mut out = Vec::with_capacity(n * rows * width);
        for i in 0..n {
            for e in 0..rows {
                let at = (e * n + i) * len + offset;
                out.extend_from_slice(&self.hidden[at..at + width]);
            }
        }
        out
    }

    /// Inverse of [`Self::gather`]: write agent-major `[n, E, stride]` values (their first
    /// `width` of every `stride`, starting at `src_offset`) into `offset..offset+width`.
    fn scatter(
        &mut self,
        offset: usize,
        width: usize,
        src: &[f32],
        stride: usize,
        src_offset: usize,
    ) {
        let (rows, n, len) = (self.rows, self.n_agents, self.hidden_len);
        for i in 0..n {
            for e in 0..rows {
                let from = (i * rows + e) * stride + src_offset;
                let at = (e * n + i) * len + offset;
                self.hidden[at..at + width].copy_from_slice(&src[from..from + width]);
            }
        }
    }
}

/// Phase 1's result: what the agents computed on their own.
pub struct SelfStep {
    rows: usize,
    /// `[E, n, A]`
    q_self: Vec<f32>,
    /// `[E, n]`
    greedy: Vec<usize>,
    /// `[E, n, P]`
    messages: Vec<f32>,
    /// Kept for phase 2: `h'` `[n, E, h]` and `Q_self` `[n, E, A]`.
    h: Tensor<3>,
    q_self_t: Tensor<3>,
}

impl SelfStep {
    /// Env rows E.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// `[E, n, A]` Q_self_i.
    pub fn q_self(&self) -> &[f32] {
        &self.q_self
    }

    /// `[E, n]` â_i = argmax Q_self_i (first index on ties).
    pub fn greedy(&self) -> &[usize] {
        &self.greedy
    }

    /// `[E, n, P]` outgoing messages m_i = [onehot_n(i), x_i, onehot_A(â_i)].
    pub fn messages(&self) -> &[f32] {
        &self.messages
    }
}

/// Phase 2's result: the final values and whom every agent listened to.
#[derive(Clone, Debug, PartialEq)]
pub struct Acted {
    /// `[E, n, A]` Q_i.
    q: Vec<f32>,
    /// `[E, n (receiver), n (sender)]` c_ij.
    listen: Vec<bool>,
    /// `[E, n]` argmax Q_i (first index on ties).
    greedy: Vec<usize>,
}

impl Acted {
    /// `[E, n, A]` the final values Q_i.
    pub fn q(&self) -> &[f32] {
        &self.q
    }

    /// `[E, n (receiver), n (sender)]` c_ij: receiver i listened to sender j.
    pub fn listen(&self) -> &[bool] {
        &self.listen
    }

    /// `[E, n]` argmax Q_i (first index on ties).
    pub fn greedy(&self) -> &[usize] {
        &self.greedy
    }
}

/// The CoMix agents of one process, inference only.
#[derive(Clone, Debug)]
pub struct Policy {
    net: CoMixNet,
    dims: NetDims,
    device: Device,
}

impl Policy {
    /// A freshly initialised policy (`seed` as the learner's: equal seeds, equal weights).
    pub fn new(agent: &AgentConfig, info: &EnvInfo, seed: u64) -> Self {
        let dims = NetDims::new(agent, info);
        let device = super::default_device();
        Self {
            net: CoMixNet::new(dims, seed, &device),
            dims,
            device,
        }
    }

    /// A policy with the weights the learner published ([`crate::learn::Learner::policy_bytes`]).
    pub fn from_bytes(agent: &AgentConfig, info: &EnvInfo, bytes: &[u8]) -> Result<Self, Error> {
        let dims = NetDims::new(agent, info);
        let device = super::default_device();
        let mut policy = Self {
            net: CoMixNet::blank(dims, &device),
            dims,
            device,
        };
        policy.load_bytes(bytes)?;
        Ok(policy)
    }

    /// Hot-swap the weights; on error the current weights are kept.
    pub fn load_bytes(&mut self, bytes: &[u8]) -> Result<(), Error> {
        self.net = decode_net(self.net.clone(), bytes)?;
        Ok(())
    }

    /// Hot-swap to `net` in the same process (e.g. [`crate::learn::Learner::online_net`]): no
    /// serialisation. Refused, keeping the current weights, if its sizes differ.
    pub fn set_net(&mut self, net: CoMixNet) -> Result<(), Error> {
        if net.dims() != self.dims {
            return Err(Error::Shape {
                what: "policy network".into(),
                message: format!("sizes {:?}, this policy {:?}", net.dims(), self.dims),
            });
        }
        self.net = net;
        Ok(())
    }

    /// The weights with their sizes, in the format [`Self::from_bytes`] and
    /// [`Self::load_bytes`] read.
    pub fn to_bytes(&self) -> Result<Vec<u8>, Error> {
        encode_net(&self.net)
    }

    /// The network sizes.
    pub fn dims(&self) -> NetDims {
        self.dims
    }

    /// The network it acts with.
    pub fn net(&self) -> &CoMixNet {
        &self.net
    }

    /// P: floats per message.
    pub fn msg_dim(&self) -> usize {
        self.dims.msg_dim()
    }

    /// Floats of recurrent state per agent.
    pub fn hidden_len(&self) -> usize {
        self.dims.hidden_len()
    }

    /// Phase 1 for every env row and agent: `x_i = FE(o_i)`, `h'_i = GRU_i(x_i, h_i)`,
    /// `Q_self_i`, `â_i`, `m_i`. `obs` is `[E, n, d]`; the GRU part of `state` advances.
    ///
    /// # Panics
    /// If `obs` or `state` do not have this policy's shapes.
    pub fn self_step(&self, obs: &[f32], state: &mut RecurrentState) -> SelfStep {
        let d = self.dims;
        let (n, h, a, p) = (d.n_agents, d.hidden, d.n_actions, d.msg_dim());
        let rows = state.rows;
        assert_eq!(state.n_agents, n, "state: n_agents");
        assert_eq!(state.hidden_len, d.hidden_len(), "state: hidden_len");
        assert_eq!(
            obs.len(),
            rows * n * d.obs_dim,
            "obs: expected [E={rows}, n={n}, d={}]",
            d.obs_dim
        );

        let obs_t = Tensor::<3>::from_data(
            TensorData::new(obs.to_vec(), [rows, n, d.obs_dim]),
            &self.device,
        );
        let h_prev = Tensor::<3>::from_data(
            TensorData::new(state.gather(0, h), [n, rows, h]),
            &self.device,
        );
        let x = self.net.q.features(obs_t); // [n, E, h]
        let h_new = self.net.q.recur(x.clone(), h_prev); // [n, E, h]
        let q_self_t = self.net.q.q_self(h_new.clone()); // [n, E, A]

        // One download: [n, E, h | h | A].
        let width = 2 * h + a;
        let host = to_vec(Tensor::cat(vec![x, h_new.clone(), q_self_t.clone()], 2));
        state.scatter(0, h, &host, width, h);

        let mut q_self = vec![0.0; rows * n * a];
        let mut greedy = vec![0; rows * n];
        let mut messages = vec![0.0; rows * n * p];
        for i in 0..n {
            for e in 0..rows {
                let src = &host[(i * rows + e) * width..(i * rows + e + 1) * width];
                let q = &src[2 * h..];
                let best = argmax_first(q);
                q_self[(e * n + i) * a..(e * n + i + 1) * a].copy_from_slice(q);
                greedy[e * n + i] = best;
                // m_i = [onehot_n(i), x_i, onehot_A(â_i)]
                let m = &mut messages[(e * n + i) * p..(e * n + i + 1) * p];
                m[i] = 1.0;
                m[n..n + h].copy_from_slice(&src[..h]);
                m[n + h + best] = 1.0;
            }
        }
        SelfStep {
            rows,
            q_self,
            greedy,
            messages,
            h: h_new,
            q_self_t,
        }
    }

    /// Phase 2: the Coordinator over the messages that arrived, the mask, intents, Q_i.
    ///
    /// * `messages [E, n, P]`: the message table as received (a sender's row may be anything
    ///   where it is not present);
    /// * `present [E, n (receiver), n (sender)]`: sender alive and its message arrived in time
    ///   (the self pair is ignored);
    /// * `gumbel [E, n, n, 2]`: Gumbel(0, 1) noise for a hard Gumbel-softmax sample of the two
    ///   logits (`-ln(-ln U)`), or `None` for argmax (evaluation). A hard sample does not depend
    ///   on the temperature: `argmax((ℓ + g)/τ) = argmax(ℓ + g)`.
    ///
    /// The Coordinator part of `state` advances. With `comm = false`, Q_i = Q_self_i.
    ///
    /// # Panics
    /// If the slices do not have the shapes above.
    pub fn coordinate(
        &self,
        step: &SelfStep,
        messages: &[f32],
        present: &[bool],
        state: &mut RecurrentState,
        gumbel: Option<&[f32]>,
    ) -> Acted {
        let d = self.dims;
        let (n, h, hc, a, p) = (
            d.n_agents,
            d.hidden,
            d.coord_hidden,
            d.n_actions,
            d.msg_dim(),
        );
        let rows = step.rows;
        assert_eq!(state.rows, rows, "state: rows");
        assert_eq!(messages.len(), rows * n * p, "messages: expected [E, n, P]");
        assert_eq!(present.len(), rows * n * n, "present: expected [E, n, n]");
        if let Some(g) = gumbel {
            assert_eq!(g.len(), rows * n * n * 2, "gumbel: expected [E, n, n, 2]");
        }
        let no_listen = || Acted {
            q: step.q_self.clone(),
            listen: vec![false; rows * n * n],
            greedy: step.greedy.clone(),
        };
        let (Some(coord), Some(intent_net)) = (&self.net.coord, &self.net.q.intents) else {
            return no_listen();
        };

        // Coordinator_i over [m_i, m_j] for the present peers (eq. 3.2–3.3).
        let own = to_agent_major(&step.messages, rows, n, p); // [n, E, P]
        let mut present_f = vec![0.0f32; n * rows * n]; // [n, E, n]
        for e in 0..rows {
            for i in 0..n {
                for j in 0..n {
                    present_f[(i * rows + e) * n + j] =
                        f32::from(u8::from(i != j && present[(e * n + i) * n + j]));
                }
            }
        }
        let dev = &self.device;
        let own_t = Tensor::<3>::from_data(TensorData::new(own, [n, rows, p]), dev);
        let table = Tensor::<3>::from_data(TensorData::new(messages.to_vec(), [rows, n, p]), dev);
        let present_t =
            Tensor::<3>::from_data(TensorData::new(present_f.clone(), [n, rows, n]), dev);
        let hc0 = Tensor::<3>::from_data(
            TensorData::new(state.gather(h, 2 * hc), [n, rows, 2 * hc]),
            dev,
        );
        let (logits, hc1) = coord.forward(own_t, table.clone(), present_t, hc0);
        // One download: [n, E, 2n | 2hc].
        let width = 2 * n + 2 * hc;
        let host = to_vec(Tensor::cat(vec![logits.reshape([n, rows, 2 * n]), hc1], 2));
        state.scatter(h, 2 * hc, &host, width, 2 * n);

        // c_ij: hard Gumbel-softmax sample (training) or argmax (index 1 = listen, ties → 0).
        let mut listen = vec![false; rows * n * n];
        let mut listen_f = vec![0.0f32; n * rows * n]; // [n, E, n]
        for i in 0..n {
            for e in 0..rows {
                for j in 0..n {
                    if present_f[(i * rows + e) * n + j] == 0.0 {
                        continue;
                    }
                    let l =
                        &host[(i * rows + e) * width + 2 * j..(i * rows + e) * width + 2 * j + 2];
                    let (g0, g1) = match gumbel {
                        Some(g) => (
                            g[((e * n + i) * n + j) * 2],
                            g[((e * n + i) * n + j) * 2 + 1],
                        ),
                        None => (0.0, 0.0),
                    };
                    if l[1] + g1 > l[0] + g0 {
                        listen[(e * n + i) * n + j] = true;
                        listen_f[(i * rows + e) * n + j] = 1.0;
                    }
                }
            }
        }
        if !listen.iter().any(|&l| l) {
            return Acted {
                listen,
                ..no_listen()
            };
        }

        // Intents u_ij = E_i(m_j), mean over the listened peers (E_i's last layer after the
        // mean, `IntentNet::listened`), combination.
        let u = intent_net.hidden(table); // [g, E, n, h]
        let listen_t = Tensor::<3>::from_data(TensorData::new(listen_f, [n, rows, n]), dev);
        let (mean, any) = intent_net.listened(u, listen_t);
        let q_t = self
            .net
            .q
            .combine(step.q_self_t.clone(), step.h.clone(), mean, any)
            .q; // [n, E, A]
        let q = from_agent_major(&to_vec(q_t), rows, n, a);
        let greedy = q.chunks(a).map(argmax_first).collect();
        Acted { q, listen, greedy }
    }
}

/// The policy's weights as bytes: a checked container around burn's record bytes.
pub(crate) fn encode_net(net: &CoMixNet) -> Result<Vec<u8>, Error> {
    let record = net
        .valid()
        .into_record()
        .into_bytes()
        .map_err(|e| Error::Weights {
            message: e.to_string(),
        })?;
    let words = codec::words_to_bytes(&net.dims().to_words());
    Ok(codec::encode(
        POLICY_MAGIC,
        POLICY_VERSION,
        &[("dims", &words), ("net", &record)],
    ))
}

/// Load weight bytes into `net` (same sizes required).
pub(crate) fn decode_net(net: CoMixNet, bytes: &[u8]) -> Result<CoMixNet, Error> {
    let err = |message: String| Error::Weights { message };
    let sections = codec::decode(bytes, POLICY_MAGIC, POLICY_VERSION).map_err(err)?;
    let words =
        codec::bytes_to_words(codec::section(&sections, "dims").map_err(err)?).map_err(err)?;
    let want = net.dims().to_words();
    if words != want {
        return Err(err(format!(
            "network sizes differ: bytes have {words:?}, this network {want:?}"
        )));
    }
    let payload = codec::section(&sections, "net").map_err(err)?;
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(payload.to_vec()))
        .map_err(|e| err(e.to_string()))?;
    net.try_load_record(record).map_err(|e| err(e.to_string()))
}

/// First index of the maximum (ties → lowest index).
pub(crate) fn argmax_first(v: &[f32]) -> usize {
    let mut best = 0;
    for (k, &x) in v.iter().enumerate() {
        if x > v[best] {
            best = k;
        }
    }
    best
}

/// `[E, n, k]` → `[n, E, k]`.
pub(crate) fn to_agent_major(src: &[f32], rows: usize, n: usize, k: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len());
    for i in 0..n {
        for e in 0..rows {
            out.extend_from_slice(&src[(e * n + i) * k..(e * n + i + 1) * k]);
        }
    }
    out
}

/// `[n, E, k]` → `[E, n, k]`.
pub(crate) fn from_agent_major(src: &[f32], rows: usize, n: usize, k: usize) -> Vec<f32> {
    let mut out = Vec::with_capacity(src.len());
    for e in 0..rows {
        for i in 0..n {
            out.extend_from_slice(&src[(i * rows + e) * k..(i * rows + e + 1) * k]);
        }
    }
    out
}

/// A float tensor's values, row-major.
pub(crate) fn to_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    // Every tensor here is created as f32 and stays f32, so the conversion cannot fail; an
    // empty vector would only ever show up as a shape assertion downstream.
    t.into_data().try_into_vec::<f32>().unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Combine;

    fn info() -> EnvInfo {
        EnvInfo {
            n_agents: 3,
            n_actions: 5,
            obs_dim: 4,
            state_dim: 12,
            episode_limit: 10,
        }
    }

    pub(crate) fn agent(comm: bool, combine: Combine) -> AgentConfig {
        AgentConfig {
            hidden: 8,
            coord_hidden: 6,
            mixer_hidden: 4,
            comm,
            combine,
            ..AgentConfig::default()
        }
    }

    fn obs(rows: usize, seed: u64) -> Vec<f32> {
        super::super::init::Init::new(seed).normal(rows * 3 * 4, 1.0)
    }

    fn all_present(rows: usize, n: usize) -> Vec<bool> {
        (0..rows * n * n).map(|k| (k / n) % n != k % n).collect()
    }

    #[test]
    fn no_comm_q_is_q_self_exactly() {
        let p = Policy::new(&agent(false, Combine::Additive), &info(), 1);
        assert_eq!(p.hidden_len(), 8);
        let mut st = RecurrentState::zeros(2, 3, p.hidden_len());
        let s = p.self_step(&obs(2, 3), &mut st);
        let acted = p.coordinate(&s, s.messages(), &all_present(2, 3), &mut st, None);
        assert_eq!(acted.q(), s.q_self());
        assert!(acted.listen().iter().all(|&l| !l));
    }

    #[test]
    fn messages_are_id_features_greedy_and_state_advances() {
        let p = Policy::new(&agent(true, Combine::Additive), &info(), 2);
        let (n, h, a) = (3, 8, 5);
        let mut st = RecurrentState::zeros(2, n, p.hidden_len());
        let s = p.self_step(&obs(2, 4), &mut st);
        for e in 0..2 {
            for i in 0..n {
                let m = &s.messages()[(e * n + i) * p.msg_dim()..(e * n + i + 1) * p.msg_dim()];
                let id: Vec<f32> = (0..n).map(|k| f32::from(u8::from(k == i))).collect();
                assert_eq!(&m[..n], &id[..]);
                assert!(
                    m[n..n + h].iter().all(|&x| x >= 0.0),
                    "features are post-ReLU"
                );
                let g = s.greedy()[e * n + i];
                assert_eq!(
                    g,
                    argmax_first(&s.q_self()[(e * n + i) * a..(e * n + i + 1) * a])
                );
                assert_eq!(m[n + h + g], 1.0);
                assert_eq!(m[n + h..].iter().sum::<f32>(), 1.0);
            }
        }
        assert!(
            st.row(0)[..h].iter().any(|&v| v != 0.0),
            "GRU state written"
        );
        let before = st.clone();
        let _ = p.coordinate(&s, s.messages(), &all_present(2, n), &mut st, None);
        assert_ne!(
            st.row(0)[h..],
            before.row(0)[h..],
            "Coordinator state written"
        );
        st.reset_row(0);
        assert!(st.row(0).iter().all(|&v| v == 0.0));
        assert!(st.row(1).iter().any(|&v| v != 0.0));
    }

    #[test]
    fn gumbel_noise_toward_listen_listens_and_argmax_is_deterministic() {
        for combine in [Combine::Additive, Combine::Gated] {
            let p = Policy::new(&agent(true, combine), &info(), 3);
            let n = 3;
            let present = all_present(2, n);
            let run = |gumbel: Option<&[f32]>| {
                let mut st = RecurrentState::zeros(2, n, p.hidden_len());
                let s = p.self_step(&obs(2, 5), &mut st);
                let acted = p.coordinate(&s, s.messages(), &present, &mut st, gumbel);
                (s.q_self().to_vec(), acted)
            };
            let noise: Vec<f32> = (0..2 * n * n * 2)
                .map(|k| if k % 2 == 1 { 1e6 } else { -1e6 })
                .collect();
            let (q_self, acted) = run(Some(&noise));
            assert_eq!(
                acted.listen(),
                &present[..],
                "huge noise toward listen: every present peer"
            );
            assert_ne!(acted.q(), &q_self[..], "listening changes Q");
            let away: Vec<f32> = noise.iter().map(|v| -v).collect();
            let (q_self, acted) = run(Some(&away));
            assert!(acted.listen().iter().all(|&l| !l));
            assert_eq!(acted.q(), &q_self[..]);
            assert_eq!(run(None).1, run(None).1, "argmax is deterministic");
            // Absent peers are never listened to, whatever the noise.
            let mut st = RecurrentState::zeros(2, n, p.hidden_len());
            let s = p.self_step(&obs(2, 5), &mut st);
            let none = vec![false; 2 * n * n];
            let acted = p.coordinate(&s, s.messages(), &none, &mut st, Some(&noise));
            assert!(acted.listen().iter().all(|&l| !l));
        }
    }

    #[test]
    fn bytes_round_trip_and_reject_other_sizes_and_corruption() {
        let ag = agent(true, Combine::Additive);
        let p = Policy::new(&ag, &info(), 4);
        let bytes = p.to_bytes().unwrap();
        let q = Policy::from_bytes(&ag, &info(), &bytes).unwrap();
        let mut s1 = RecurrentState::zeros(1, 3, p.hidden_len());
        let mut s2 = s1.clone();
        let a1 = p.self_step(&obs(1, 6), &mut s1);
        let a2 = q.self_step(&obs(1, 6), &mut s2);
        assert_eq!(a1.q_self(), a2.q_self());
        let bigger = AgentConfig {
            hidden: 9,
            ..ag.clone()
        };
        assert!(matches!(
            Policy::from_bytes(&bigger, &info(), &bytes),
            Err(Error::Weights { .. })
        ));
        let mut bad = bytes.clone();
        let mid = bad.len() / 2;
        bad[mid] ^= 1;
        assert!(Policy::from_bytes(&ag, &info(), &bad).is_err());
        assert!(Policy::from_bytes(&ag, &info(), &bytes[..bytes.len() - 3]).is_err());
        let mut hot = Policy::new(&ag, &info(), 99);
        hot.load_bytes(&bytes).unwrap();
        assert_eq!(hot.to_bytes().unwrap(), bytes);
    }
}
