//! The CoMix agent network (docs/design.md "The agent network"), every per-agent part stacked.
//!
//! Layout convention: agent-major, `[n, rows, features]`, where `rows` are env rows (acting)
//! or `(t, b)` pairs flattened as `t·B + b` (learning). A message table is `[rows, n, P]`
//! (row-major as it travels), a listen mask `[n (receiver), rows, n (sender)]`.

use burn::module::{Module, Param};
use burn::tensor::activation::relu;
use burn::tensor::{Device, Tensor, TensorData};

use super::init::{Init, WeightInit};
use super::layers::{
    Dense, StackedGruCell, StackedLayerNorm, StackedLinear, fast_sigmoid, grouped_affine,
    grouped_matmul,
};
use crate::config::{AgentConfig, Combine, Share};
use crate::env::EnvInfo;

/// Every size and switch that shapes the network; two networks with equal `NetDims` have the
/// same parameters and can exchange weights.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct NetDims {
    /// n
    pub n_agents: usize,
    /// d
    pub obs_dim: usize,
    /// A
    pub n_actions: usize,
    /// h: feature = GRU = intent size
    pub hidden: usize,
    /// hc: Coordinator GRU size per direction
    pub coord_hidden: usize,
    /// hm: mixer embedding size
    pub mixer_hidden: usize,
    /// S = n·d: mixer state length
    pub state_dim: usize,
    /// 2 (d→2h→h) or 3 (d→4h→2h→h)
    pub fe_layers: usize,
    /// LayerNorm in the Q networks and the Coordinator (`agent.layer_norm`).
    pub layer_norm: bool,
    /// How Q_self and the listened intents combine (`agent.combine`).
    pub combine: Combine,
    /// `false`: Q_i = Q_self_i and no Coordinator exists.
    pub comm: bool,
    /// Which per-agent parts share their weights across agents (`agent.share`).
    pub share: Share,
    /// Per-agent Q heads under `share = all` (`agent.own_heads`).
    pub own_heads: bool,
}

impl NetDims {
    /// The sizes of the network `agent` describes, on the environment `info` describes.
    pub fn new(agent: &AgentConfig, info: &EnvInfo) -> Self {
        Self {
            n_agents: info.n_agents,
            obs_dim: info.obs_dim,
            n_actions: info.n_actions,
            hidden: agent.hidden,
            coord_hidden: agent.coord_hidden,
            mixer_hidden: agent.mixer_hidden,
            state_dim: info.state_dim,
            fe_layers: agent.fe_layers,
            layer_norm: agent.layer_norm,
            combine: agent.combine,
            comm: agent.comm,
            share: agent.share,
            own_heads: agent.own_heads && agent.share == Share::All,
        }
    }

    /// Weight slots of the Q side's per-agent parts (GRU_i, LN_i, Q_self head, E_i, the
    /// combination): n, or 1 with `share = all`.
    pub fn q_slots(&self) -> usize {
        if self.share == Share::All {
            1
        } else {
            self.n_agents
        }
    }

    /// Weight slots of the Q heads (the Q_self head, the additive Q_coord head): the Q side's,
    /// or n with `own_heads`.
    pub fn head_slots(&self) -> usize {
        if self.own_heads {
            self.n_agents
        } else {
            self.q_slots()
        }
    }

    /// Receivers with their own Coordinator weights: n, or 1 with `share = coord | all`.
    pub fn coord_slots(&self) -> usize {
        if self.share == Share::None {
            self.n_agents
        } else {
            1
        }
    }

    /// The feature extractor's input: the observation d, and the agent's one-hot id (n) beside
    /// it with `share = all` (shared weights tell the agents apart by it, as in pymarl).
    pub fn fe_input(&self) -> usize {
        self.obs_dim
            + if self.share == Share::All {
                self.n_agents
            } else {
                0
            }
    }

    /// P = n + h + A: message `[onehot_n(i), x_i, onehot_A(â_i)]`.
    pub fn msg_dim(&self) -> usize {
        self.n_agents + self.hidden + self.n_actions
    }

    /// Floats of recurrent state per agent: GRU `h` (h), then the Coordinator's forward and
    /// backward final states (hc each) when `comm`.
    pub fn hidden_len(&self) -> usize {
        self.hidden + if self.comm { 2 * self.coord_hidden } else { 0 }
    }

    /// The sizes as integers, for weight headers (order fixed; append only: `share` is
    /// appended only when not `none`, then `own_heads` only when set, so the records of
    /// earlier builds still load).
    pub(crate) fn to_words(self) -> Vec<u64> {
        let mut words = vec![
            self.n_agents as u64,
            self.obs_dim as u64,
            self.n_actions as u64,
            self.hidden as u64,
            self.coord_hidden as u64,
            self.mixer_hidden as u64,
            self.state_dim as u64,
            self.fe_layers as u64,
            u64::from(self.layer_norm),
            match self.combine {
                Combine::Additive => 0,
                Combine::Gated => 1,
            },
            u64::from(self.comm),
        ];
        match self.share {
            Share::None => {}
            Share::Coord => words.push(1),
            Share::All => words.push(2),
        }
        if self.own_heads {
            words.push(1);
        }
        words
    }
}

/// Shared feature extractor FE: d → 2h → h (or d → 4h → 2h → h), ReLU after every layer
/// (features ≥ 0), Kaiming-normal weights, zero biases.
#[derive(Module, Debug)]
pub struct FeatureExtractor {
    pub(crate) layers: Vec<Dense>,
}

impl FeatureExtractor {
    fn new(init: &mut Init, dims: &NetDims, device: &Device) -> Self {
        let h = dims.hidden;
        let d = dims.fe_input();
        let sizes: Vec<usize> = if dims.fe_layers == 3 {
            vec![d, 4 * h, 2 * h, h]
        } else {
            vec![d, 2 * h, h]
        };
        let layers = sizes
            .windows(2)
            .map(|w| Dense::new(init, WeightInit::KaimingNormal, w[0], w[1], device))
            .collect();
        Self { layers }
    }

    /// `[rows, d] → [rows, h]`
    pub fn forward(&self, obs: Tensor<2>) -> Tensor<2> {
        self.layers
            .iter()
            .fold(obs, |x, layer| relu(layer.forward(x)))
    }
}

/// Intent extractor E_i (receiver-specific): Linear(P → h), ReLU, Linear(h → h); Kaiming.
#[derive(Module, Debug)]
pub struct IntentNet {
    pub(crate) l1: StackedLinear,
    pub(crate) l2: StackedLinear,
}

impl IntentNet {
    /// `u_ij = E_i(m_j)` for every receiver i and sender j: `table [rows, n, P]` →
    /// `[n (receiver), rows, n (sender), h]`.
    pub fn forward(&self, table: Tensor<3>) -> Tensor<4> {
        let [rows, n, _] = table.dims();
        let u = self.per_receiver(table, |x| self.l2.forward(relu(self.l1.forward(x))));
        let h = u.dims()[2];
        u.reshape([n, rows, n, h])
    }

    /// `f` on every message for every receiver: `table [rows, n, P]` → `[n, rows·n, ·]`. With
    /// one shared E (`share = all`) it runs once per message and the result is repeated.
    fn per_receiver(&self, table: Tensor<3>, f: impl Fn(Tensor<3>) -> Tensor<3>) -> Tensor<3> {
        let [rows, n, p] = table.dims();
        let x = table.reshape([1, rows * n, p]);
        if self.l1.slots() == 1 {
            let u = f(x); // [1, rows·n, ·]
            let w = u.dims()[2];
            u.expand([n, rows * n, w])
        } else {
            f(x.expand([n, rows * n, p])) // [n, rows·n, ·]
        }
    }

    /// The first layer for every receiver i and sender j, `relu(l1_i(m_j))`: `table [rows, n, P]`
    /// → `[g, rows, n, h]` with g = n receivers, or g = 1 for one shared E (`share = all`):
    /// every receiver's copy is the same, so it is kept once, not n times (docs/design.md
    /// "Speed"); [`mean_intent`] reads either. The last layer is linear, so it runs after the
    /// mean over the listened senders ([`Self::listened`]): n times fewer rows.
    pub fn hidden(&self, table: Tensor<3>) -> Tensor<4> {
        let [rows, n, p] = table.dims();
        let x = table.reshape([1, rows * n, p]);
        let u = if self.l1.slots() == 1 {
            relu(self.l1.forward(x)) // [1, rows·n, h]
        } else {
            relu(self.l1.forward(x.expand([n, rows * n, p]))) // [n, rows·n, h]
        };
        let [g, _, h] = u.dims();
        u.reshape([g, rows, n, h])
    }

    /// The mean listened intent ū_i = mean_j E_i(m_j) = l2_i(mean_j hidden_ij) (l2 is linear), 0
    /// where nobody is listened to, from [`Self::hidden`] and `listen [n, rows, n]`:
    /// (`ū [n, rows, h]`, `any [n, rows, 1]`), as [`mean_intent`] of [`Self::forward`].
    pub fn listened(&self, hidden: Tensor<4>, listen: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
        let (mean, any) = mean_intent(hidden, listen);
        (self.l2.forward(mean) * any.clone(), any)
    }

    /// The same for `k` alternative masks per receiver and row, `listen [n, rows, k, n]` →
    /// (`ū [n, rows·k, h]`, `any [n, rows·k, 1]`), as [`mean_intent_alternatives`].
    pub fn listened_alternatives(
        &self,
        hidden: Tensor<4>,
        listen: Tensor<4>,
    ) -> (Tensor<3>, Tensor<3>) {
        let (mean, any) = mean_intent_alternatives(hidden, listen);
        (self.l2.forward(mean) * any.clone(), any)
    }
}

/// Thesis eq. 3.1 (`combine = additive`): `Q_coord_i = head2_i(GRU2_i(ū_i, h'_i))`.
#[derive(Module, Debug)]
pub struct AdditiveQ {
    pub(crate) gru: StackedGruCell,
    pub(crate) head: StackedLinear,
}

/// docs/design.md "The agent network" (`combine = gated`): `g_i = σ(F_i([h'_i, ū_i]))`, F = Linear(2h→h) ReLU
/// Linear(h→A), Kaiming.
#[derive(Module, Debug)]
pub struct GatedQ {
    pub(crate) f1: StackedLinear,
    pub(crate) f2: StackedLinear,
}

/// Everything of the agent that produces Q values: FE, GRU_i, LN_i, Q_self head, intents and
/// the coordinated-Q part. (The Coordinator is separate: it has its own optimiser and no
/// target copy.)
#[derive(Module, Debug)]
pub struct QNet {
    pub(crate) fe: FeatureExtractor,
    pub(crate) gru: StackedGruCell,
    pub(crate) ln: Option<StackedLayerNorm>,
    pub(crate) head: StackedLinear,
    pub(crate) intents: Option<IntentNet>,
    pub(crate) additive: Option<AdditiveQ>,
    pub(crate) gated: Option<GatedQ>,
}

/// The outcome of combining Q_self with the listened intents.
pub struct Combined {
    /// `[n, rows, A]` final Q_i
    pub q: Tensor<3>,
    /// `[n, rows, A]` Q_i − Q_self_i (zero where nobody is listened to)
    pub q_coord: Tensor<3>,
}

impl QNet {
    fn new(init: &mut Init, dims: &NetDims, device: &Device) -> Self {
        // n weight slots per part, or 1 shared (`share = all`).
        let (n, h, a, p) = (dims.q_slots(), dims.hidden, dims.n_actions, dims.msg_dim());
        let fe = FeatureExtractor::new(init, dims, device);
        let gru = StackedGruCell::new(init, n, h, h, device);
        let ln = dims.layer_norm.then(|| StackedLayerNorm::new(n, h, device));
        let hn = dims.head_slots();
        let head = StackedLinear::new(init, WeightInit::TorchDefault, hn, h, a, device);
        let (intents, additive, gated) = if dims.comm {
            let intents = IntentNet {
                l1: StackedLinear::new(init, WeightInit::KaimingNormal, n, p, h, device),
                l2: StackedLinear::new(init, WeightInit::KaimingNormal, n, h, h, device),
            };
            match dims.combine {
                Combine::Additive => {
                    let add = AdditiveQ {
                        gru: StackedGruCell::new(init, n, h, h, device),
                        head: StackedLinear::new(init, WeightInit::TorchDefault, hn, h, a, device),
                    };
                    (Some(intents), Some(add), None)
                }
                Combine::Gated => {
                    let gated = GatedQ {
                        f1: StackedLinear::new(
                            init,
                            WeightInit::KaimingNormal,
                            n,
                            2 * h,
                            h,
                            device,
                        ),
                        f2: StackedLinear::new(init, WeightInit::KaimingNormal, n, h, a, device),
                    };
                    (Some(intents), None, Some(gated))
                }
            }
        } else {
            (None, None, None)
        };
        Self {
            fe,
            gru,
            ln,
            head,
            intents,
            additive,
            gated,
        }
    }

    /// Shared features for every agent of every row: `obs [rows, n, d]` → `x [n, rows, h]`.
    /// With `share = all` the FE reads `[obs_i, onehot_n(i)]` (`NetDims::fe_input`).
    pub fn features(&self, obs: Tensor<3>) -> Tensor<3> {
        let [rows, n, d] = obs.dims();
        let obs = if self.fe.layers[0].weight.val().dims()[0] == d + n {
            let ids = Tensor::<2>::eye(n, &obs.device())
                .reshape([1, n, n])
                .expand([rows, n, n]);
            Tensor::cat(vec![obs, ids], 2)
        } else {
            obs
        };
        let d = obs.dims()[2];
        let x = self.fe.forward(obs.reshape([rows * n, d])); // [rows·n, h]
        let h = x.dims()[1];
        x.reshape([rows, n, h]).swap_dims(0, 1)
    }

    /// `h'_i = GRU_i(x_i, h_i)`: `[n, rows, h]` each.
    pub fn recur(&self, x: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
        self.gru.forward(x, h)
    }

    /// `h'_t = GRU_i(x_t, h'_{t−1})` over the T steps of `x [n, T·b, h]` from `h0 [n, b, h]`:
    /// (`h_seq [n, T·b, h]`, the state after the last step `[n, b, h]`). The input projection
    /// of every step runs first, in one product (it does not depend on the state).
    pub fn unroll(&self, x: Tensor<3>, h0: Tensor<3>, b: usize) -> (Tensor<3>, Tensor<3>) {
        let steps = x.dims()[1] / b;
        let gi = self.gru.ih.forward(x); // [n, T·b, 3h]
        let mut h = h0;
        let mut hs = Vec::with_capacity(steps);
        for t in 0..steps {
            h = self.gru.step(gi.clone().narrow(1, t * b, b), h);
            hs.push(h.clone());
        }
        (Tensor::cat(hs, 1), h)
    }

    /// `Q_self_i = Hd_i(LN_i(h'_i))`: `[n, rows, h] → [n, rows, A]`. The carried hidden stays
    /// the un-normalised h'.
    pub fn q_self(&self, h: Tensor<3>) -> Tensor<3> {
        let z = match &self.ln {
            Some(ln) => ln.forward(h),
            None => h,
        };
        self.head.forward(z)
    }

    /// Intents of every sender for every receiver: `table [rows, n, P] → [n, rows, n, h]`.
    /// `None` with `comm = false`.
    pub fn intents(&self, table: Tensor<3>) -> Option<Tensor<4>> {
        self.intents.as_ref().map(|e| e.forward(table))
    }

    /// Combine Q_self with the mean listened intent ū (`[n, rows, h]`); `any [n, rows, 1]` is 1
    /// where at least one peer is listened to (else Q_i = Q_self_i exactly).
    pub fn combine(
        &self,
        q_self: Tensor<3>,
        h: Tensor<3>,
        mean_intent: Tensor<3>,
        any: Tensor<3>,
    ) -> Combined {
        if let Some(add) = &self.additive {
            // Thesis eq. 3.1: Q_i = Q_self_i + head2_i(GRU2_i(ū_i, h'_i)), 0 when nobody listened.
            let q_coord = add.head.forward(add.gru.forward(mean_intent, h)) * any; // [n, rows, A]
            Combined {
                q: q_self + q_coord.clone(),
                q_coord,
            }
        } else if let Some(g) = &self.gated {
            // docs/design.md "The agent network": Q_i = Q_self_i ⊙ (1 + σ(F_i([h'_i, ū_i]))), Q_self_i when nobody listened.
            let gate = fast_sigmoid(
                g.f2.forward(relu(g.f1.forward(Tensor::cat(vec![h, mean_intent], 2)))),
            );
            let q_coord = q_self.clone() * gate * any; // [n, rows, A]
            Combined {
                q: q_self + q_coord.clone(),
                q_coord,
            }
        } else {
            let q_coord = q_self.zeros_like();
            Combined { q: q_self, q_coord }
        }
    }
}

impl QNet {
    /// [`Self::combine`] for `k` alternatives per row: `q_self [n, rows, A]`, `h [n, rows, h]`,
    /// and ū, any of every alternative (`[n, rows·k, ·]`, alternative-minor) → Q_i
    /// `[n, rows·k, A]`. What does not depend on ū runs once per row: GRU2's hidden
    /// projection (additive), the h' half of F_i's first layer (gated).
    pub fn combine_alternatives(
        &self,
        q_self: Tensor<3>,
        h: Tensor<3>,
        mean_intent: Tensor<3>,
        any: Tensor<3>,
        k: usize,
    ) -> Tensor<3> {
        match self.intent_map() {
            Some((w, b)) => {
                let proj = grouped_affine(mean_intent, w, b);
                self.combine_projected(q_self, h, proj, any, k)
            }
            None => repeat_rows(q_self, k),
        }
    }

    /// Q_i of `k` alternative masks per receiver and row, `listen [n, rows, k, n]`, from E's
    /// first layer `u [n, rows, n, h]` ([`IntentNet::hidden`]): [`IntentNet::listened_alternatives`]
    /// then [`Self::combine_alternatives`], the same numbers. With one shared Q side (`share =
    /// all`) every map between the listened mean and the combination is linear and the same
    /// for every receiver, so it runs once per *sender*, before the mean:
    /// `M(l2(mean_j u_j)) = mean_j (M·l2_w·u_j) + M·b2` (docs/design.md "Speed"). An
    /// alternative then costs a mean of n projected rows instead of two products.
    pub fn combine_listen_alternatives(
        &self,
        q_self: Tensor<3>,
        h: Tensor<3>,
        u: Tensor<4>,
        listen: Tensor<4>,
    ) -> Tensor<3> {
        let k = listen.dims()[2];
        let (Some(e), Some((w, b))) = (&self.intents, self.intent_map()) else {
            return repeat_rows(q_self, k);
        };
        if e.l2.slots() > 1 || w.dims()[0] > 1 {
            let (mean, any) = e.listened_alternatives(u, listen);
            return self.combine_alternatives(q_self, h, mean, any, k);
        }
        let [_, rows, senders, hd] = u.dims();
        let n = listen.dims()[0];
        let l2_w = e.l2.weight.val(); // [1, h, h]
        // Every sender's hidden once (a shared E keeps one copy): [1, rows·n, h].
        let u1 = u.narrow(0, 0, 1).reshape([1, rows * senders, hd]);
        let z = grouped_matmul(grouped_matmul(u1, l2_w), w.clone()); // [1, rows·n, m]
        let m = z.dims()[2];
        let z = z.reshape([rows, senders, m]);
        let from_bias = grouped_matmul(e.l2.bias.val(), w); // M·b2: [1, 1, m]
        // Σ over the listened senders of every receiver's alternatives: [n, rows·k, m].
        let sum = listen
            .clone()
            .swap_dims(0, 1) // [rows, n, k, n]
            .reshape([rows, n * k, senders])
            .matmul(z) // [rows, n·k, m]
            .reshape([rows, n, k, m])
            .swap_dims(0, 1)
            .reshape([n, rows * k, m]);
        let count = listen.sum_dim(3).reshape([n, rows * k, 1]);
        let any = count.clone().clamp_max(1.0);
        let proj = (sum / count.clamp_min(1.0) + from_bias) * any.clone() + b;
        self.combine_projected(q_self, h, proj, any, k)
    }

    /// The linear map M from ū into the combination, `(weight [g, h, m], bias [g, 1, m])`:
    /// GRU2's input projection (additive), the ū half of F_i's first layer with its bias
    /// (gated); `None` without communication.
    fn intent_map(&self) -> Option<(Tensor<3>, Tensor<3>)> {
        if let Some(add) = &self.additive {
            Some((add.gru.ih.weight.val(), add.gru.ih.bias.val()))
        } else if let Some(g) = &self.gated {
            let w = g.f1.weight.val(); // [g, 2h, h]
            let hd = w.dims()[1] / 2;
            Some((w.narrow(1, hd, hd), g.f1.bias.val()))
        } else {
            None
        }
    }

    /// The combination of `k` alternatives per row from `proj = M(ū)` ([`Self::intent_map`],
    /// `[n, rows·k, m]`) and `any [n, rows·k, 1]`.
    fn combine_projected(
        &self,
        q_self: Tensor<3>,
        h: Tensor<3>,
        proj: Tensor<3>,
        any: Tensor<3>,
        k: usize,
    ) -> Tensor<3> {
        if let Some(add) = &self.additive {
            let gh = repeat_rows(add.gru.hh.forward(h.clone()), k); // [n, rows·k, 3h]
            let h2 = crate::fast::gru_gates(proj, gh, repeat_rows(h, k));
            repeat_rows(q_self, k) + add.head.forward(h2) * any
        } else if let Some(g) = &self.gated {
            // F_i's first layer on [h', ū] is h'·W_h + ū·W_u + b; `proj` holds ū·W_u + b.
            let hd = h.dims()[2];
            let w_h = g.f1.weight.val().narrow(1, 0, hd);
            let pre = repeat_rows(grouped_matmul(h, w_h), k) + proj; // [n, rows·k, h]
            let gate = fast_sigmoid(g.f2.forward(relu(pre)));
            let q_self = repeat_rows(q_self, k);
            q_self.clone() + q_self * gate * any
        } else {
            repeat_rows(q_self, k)
        }
    }
}

/// Every row of `t [n, rows, w]` k times in a row: `[n, rows·k, w]` (alternative-minor).
fn repeat_rows(t: Tensor<3>, k: usize) -> Tensor<3> {
    let [n, rows, w] = t.dims();
    t.reshape([n, rows, 1, w])
        .expand([n, rows, k, w])
        .reshape([n, rows * k, w])
}

/// Mean of the listened intents: `u [n, rows, n, h]`, `listen [n, rows, n]` (0/1) →
/// (`ū [n, rows, h]`, `any [n, rows, 1]`).
pub fn mean_intent(u: Tensor<4>, listen: Tensor<3>) -> (Tensor<3>, Tensor<3>) {
    let [g, rows, senders, h] = u.dims();
    let n = listen.dims()[0];
    let count = listen.clone().sum_dim(2); // [n, rows, 1]
    let sum = if g == 1 && n > 1 {
        // One copy for every receiver ([`IntentNet::hidden`] of a shared E): per row, one
        // product of all receivers' masks with it. [rows, n, senders]·[rows, senders, h]
        listen
            .swap_dims(0, 1)
            .matmul(u.reshape([rows, senders, h])) // [rows, n, h]
            .swap_dims(0, 1)
    } else {
        listen
            .reshape([n * rows, 1, senders])
            .matmul(u.reshape([n * rows, senders, h])) // [n·rows, 1, h]
            .reshape([n, rows, h])
    };
    (sum / count.clone().clamp_min(1.0), count.clamp_max(1.0))
}

/// The same for `k` alternative masks per receiver and row: `listen [n, rows, k, n]` →
/// (`ū [n, rows·k, h]`, `any [n, rows·k, 1]`).
pub fn mean_intent_alternatives(u: Tensor<4>, listen: Tensor<4>) -> (Tensor<3>, Tensor<3>) {
    let [g, rows, senders, h] = u.dims();
    let [n, _, k, _] = listen.dims();
    let count = listen.clone().sum_dim(3).reshape([n, rows * k, 1]);
    let sum = if g == 1 && n > 1 {
        // One copy for every receiver, as in [`mean_intent`].
        listen
            .swap_dims(0, 1) // [rows, n, k, senders]
            .reshape([rows, n * k, senders])
            .matmul(u.reshape([rows, senders, h])) // [rows, n·k, h]
            .reshape([rows, n, k, h])
            .swap_dims(0, 1)
            .reshape([n, rows * k, h])
    } else {
        listen
            .reshape([n * rows, k, senders])
            .matmul(u.reshape([n * rows, senders, h])) // [n·rows, k, h]
            .reshape([n, rows * k, h])
    };
    (sum / count.clone().clamp_min(1.0), count.clamp_max(1.0))
}

/// Coordinator_i (per receiver): a bidirectional GRU over the pairs `[m_i, m_j]` of the present
/// peers j ≠ i in index order, hidden carried across steps, then LNc_i, Linear(2hc→hc), ReLU,
/// Linear(hc→2) per pair. Logit index 1 = listen.
///
/// Both directions of all receivers form 2n GRU slots (slot `dir·n + i`), so one position of
/// the sequence is one batched cell call. The input projection `[m_i, m_j] · W_ih` is split
/// into the receiver part `m_i · W_own` (per receiver, both directions, once per step) and the
/// sender part `m_j · W_peer[slot]`, one batched matmul per sequence position over the senders'
/// messages gathered for that position.
/// Receiver i's sequence holds the n − 1 peers j ≠ i (the self pair is never in it).
#[derive(Module, Debug)]
pub struct Coordinator {
    /// `m_i` part of W_ih and b_ih: `[n, P, 2·3hc]` (columns: forward r|z|n, backward r|z|n).
    pub(crate) own: StackedLinear,
    /// `m_j` part of W_ih for every slot: `[P, 2n·3hc]` (column block s = slot s).
    pub(crate) peer: Param<Tensor<2>>,
    /// Hidden projection W_hh, b_hh per slot: `[2n, hc, 3hc]`.
    pub(crate) hh: StackedLinear,
    pub(crate) ln: Option<StackedLayerNorm>,
    pub(crate) head1: StackedLinear,
    pub(crate) head2: StackedLinear,
    pub(crate) hidden: usize,
}

impl Coordinator {
    fn new(init: &mut Init, dims: &NetDims, device: &Device) -> Self {
        // n receivers with their own weights, or 1 shared (`share = coord | all`).
        let (n, hc, p) = (dims.coord_slots(), dims.coord_hidden, dims.msg_dim());
        let g = 3 * hc;
        // Each slot's W_ih is orthogonal over its whole [3hc, 2P] matrix (PyTorch layout),
        // then split into the own (first P inputs) and peer (last P inputs) parts.
        let mut own = vec![0.0f32; n * p * 2 * g];
        let mut peer = vec![0.0f32; p * 2 * n * g];
        for s in 0..2 * n {
            let (dir, i) = (s / n, s % n);
            let w = init.weight(WeightInit::Orthogonal, 2 * p, g); // [2P, 3hc]
            for row in 0..p {
                for col in 0..g {
                    own[(i * p + row) * 2 * g + dir * g + col] = w[row * g + col];
                    peer[row * 2 * n * g + s * g + col] = w[(p + row) * g + col];
                }
            }
        }
        let hh = StackedLinear::new(init, WeightInit::Orthogonal, 2 * n, hc, g, device);
        Self {
            own: StackedLinear {
                weight: Param::from_data(TensorData::new(own, [n, p, 2 * g]), device),
                bias: Param::from_data(
                    TensorData::new(vec![0.0f32; n * 2 * g], [n, 1, 2 * g]),
                    device,
                ),
            },
            peer: Param::from_data(TensorData::new(peer, [p, 2 * n * g]), device),
            hh,
            ln: dims
                .layer_norm
                .then(|| StackedLayerNorm::new(n, 2 * hc, device)),
            head1: StackedLinear::new(init, WeightInit::XavierNormal, n, 2 * hc, hc, device),
            head2: StackedLinear::new(init, WeightInit::XavierNormal, n, hc, 2, device),
            hidden: hc,
        }
    }

    /// One step of every receiver's BiGRU over its senders (thesis eq. 3.2–3.3).
    ///
    /// * `own [n, rows, P]`: the receiver's own plan m_i
    /// * `table [rows, n, P]`: the senders' messages m_j
    /// * `present [n, rows, n]`: 1 = m_j is in i's sequence (arrived, sender alive; j ≠ i)
    /// * `h0 [n, rows, 2hc]`: carried state, forward | backward
    ///
    /// Returns `logits [n, rows, n, 2]` (0 at the self pair; meaningless where not present:
    /// mask them) and the new state `[n, rows, 2hc]` (forward after the last present sender,
    /// backward after the first).
    ///
    /// Absent peers are *skipped*, not fed as zeros: at an absent position the state passes
    /// through unchanged and the output is zero, which is exactly running the GRU on the
    /// shortened sequence and scattering its outputs back.
    pub fn forward(
        &self,
        own: Tensor<3>,
        table: Tensor<3>,
        present: Tensor<3>,
        h0: Tensor<3>,
    ) -> (Tensor<4>, Tensor<3>) {
        let rows = h0.dims()[1];
        self.forward_seq(own, table, present, h0, rows)
    }

    /// [`Self::forward`] over T consecutive steps of `b` rows each (row `t·b + r`), the state
    /// carried from step to step: inputs `[n, T·b, …]` / `[T·b, n, P]`, `h0 [n, b, 2hc]`.
    /// The input projections of every step and position run before the recurrence
    /// (`model/coord_seq.rs`); only the hidden projections loop. On the autodiff device the
    /// gradient flows through every part; the learner's replay uses
    /// [`Self::replay_seq`] instead, which forms the weight gradients in one product each.
    pub fn forward_seq(
        &self,
        own: Tensor<3>,
        table: Tensor<3>,
        present: Tensor<3>,
        h0: Tensor<3>,
        b: usize,
    ) -> (Tensor<4>, Tensor<3>) {
        self.run_seq(own, table, present, h0, b)
    }
}

/// The whole decentralised agent side: what actors run and the learner trains.
#[derive(Module, Debug)]
pub struct CoMixNet {
    /// Everything that produces Q values (thesis §3.1.1): FE, GRU, Q_self head, intents and
    /// the coordinated part.
    pub q: QNet,
    /// `None` with `comm = false`.
    pub coord: Option<Coordinator>,
    #[module(skip)]
    pub(crate) dims: NetDims,
}

impl CoMixNet {
    /// A freshly initialised network; the same `seed` gives the same weights everywhere.
    pub fn new(dims: NetDims, seed: u64, device: &Device) -> Self {
        Self::with_init(dims, &mut Init::new(seed), device)
    }

    /// A network of the right shapes with all-zero weights, to load weights into.
    pub fn blank(dims: NetDims, device: &Device) -> Self {
        Self::with_init(dims, &mut Init::blank(), device)
    }

    fn with_init(dims: NetDims, init: &mut Init, device: &Device) -> Self {
        let q = QNet::new(init, &dims, device);
        let coord = dims.comm.then(|| Coordinator::new(init, &dims, device));
        Self { q, coord, dims }
    }

    /// The sizes this network was built with.
    pub fn dims(&self) -> NetDims {
        self.dims
    }
}

/// Plans `m_i = [onehot_n(i), x_i, onehot_A(argmax Q_self_i)]`, zero for agents not alive:
/// `x [n, rows, h]`, `q_self [n, rows, A]`, `alive [n, rows, 1]` → `[n, rows, P]`.
/// (Device-side twin of the acting path's host-side message builder; ties → first index.)
pub fn plans(x: Tensor<3>, q_self: Tensor<3>, alive: Tensor<3>) -> Tensor<3> {
    let [n, rows, a] = q_self.dims();
    let device = x.device();
    let ids = Tensor::<2>::eye(n, &device)
        .reshape([n, 1, n])
        .expand([n, rows, n]);
    let greedy = q_self.argmax(2).reshape([n, rows]).one_hot::<3>(a).float(); // [n, rows, A]
    Tensor::cat(vec![ids, x, greedy], 2) * alive
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::default_device;
    use crate::model::layers::tests::{
        affine, assert_close, data, gru, gru_from, layer_norm_rows, lin, random, slot,
    };
    use burn::tensor::TensorData;

    pub(crate) fn dims(
        comm: bool,
        combine: Combine,
        layer_norm: bool,
        fe_layers: usize,
    ) -> NetDims {
        NetDims {
            n_agents: 3,
            obs_dim: 4,
            n_actions: 5,
            hidden: 6,
            coord_hidden: 5,
            mixer_hidden: 4,
            state_dim: 12,
            fe_layers,
            layer_norm,
            combine,
            comm,
            share: crate::config::Share::None,
            own_heads: false,
        }
    }

    fn relu_v(v: Vec<f32>) -> Vec<f32> {
        v.into_iter().map(|x| x.max(0.0)).collect()
    }

    fn dense(l: &Dense, x: &[f32]) -> Vec<f32> {
        let [d_in, d_out] = l.weight.val().dims();
        affine(x, &data(l.weight.val()), &data(l.bias.val()), d_in, d_out)
    }

    /// Randomise every bias (zero at init) so the tests see them.
    pub(crate) fn with_random_biases(net: CoMixNet, seed: u64) -> CoMixNet {
        struct Shake(Init);
        impl burn::module::ModuleMapper for Shake {
            fn map_float<const D: usize>(
                &mut self,
                p: burn::module::Param<Tensor<D>>,
            ) -> burn::module::Param<Tensor<D>> {
                p.map(|t| {
                    let dims = t.dims();
                    let len = dims.iter().product();
                    let noise = Tensor::<D>::from_data(
                        TensorData::new(self.0.normal(len, 0.3), dims),
                        &t.device(),
                    );
                    t + noise
                })
            }
        }
        net.map(&mut Shake(Init::new(seed)))
    }

    #[test]
    fn fe_gru_heads_and_intents_equal_a_per_agent_loop() {
        let dev = default_device();
        for (combine, ln, fe_layers) in [(Combine::Additive, false, 2), (Combine::Gated, true, 3)] {
            let d = dims(true, combine, ln, fe_layers);
            let net = with_random_biases(CoMixNet::new(d, 5, &dev), 9);
            let (n, rows, h, a, p) = (d.n_agents, 2, d.hidden, d.n_actions, d.msg_dim());
            let mut init = Init::new(1);
            let obs = random(&mut init, [rows, n, d.obs_dim], &dev);
            let h0 = random(&mut init, [n, rows, h], &dev);
            let table = random(&mut init, [rows, n, p], &dev);
            let listen_v: Vec<f32> = (0..n * rows * n)
                .map(|k| ((k * 7) % 3 == 0) as u8 as f32)
                .collect();
            let listen =
                Tensor::<3>::from_data(TensorData::new(listen_v.clone(), [n, rows, n]), &dev);

            let x = net.q.features(obs.clone());
            let h1 = net.q.recur(x.clone(), h0.clone());
            let qs = net.q.q_self(h1.clone());
            let u = net.q.intents(table.clone()).unwrap();
            let (mean, any) = mean_intent(u.clone(), listen);
            let comb = net.q.combine(qs.clone(), h1.clone(), mean, any);
            let (xv, h1v, qsv, uv, qv) = (data(x), data(h1), data(qs), data(u), data(comb.q));
            let (obs_v, h0v, table_v) = (data(obs), data(h0), data(table));

            for i in 0..n {
                // FE (shared) on agent i's observations of each row.
                let oi: Vec<f32> = (0..rows)
                    .flat_map(|r| {
                        obs_v[(r * n + i) * d.obs_dim..(r * n + i + 1) * d.obs_dim].to_vec()
                    })
                    .collect();
                let xi = net.q.fe.layers.iter().fold(oi, |v, l| relu_v(dense(l, &v)));
                assert_close(&xv[i * rows * h..(i + 1) * rows * h], &xi, 1e-5, "features");
                let hi = gru(&net.q.gru, i, &xi, &h0v[i * rows * h..(i + 1) * rows * h]);
                assert_close(&h1v[i * rows * h..(i + 1) * rows * h], &hi, 1e-5, "gru");
                let zi = match &net.q.ln {
                    None => hi.clone(),
                    Some(l) => layer_norm_rows(&hi, h, &slot(&l.gamma, i), &slot(&l.beta, i)),
                };
                let qi = lin(&net.q.head, i, &zi);
                assert_close(&qsv[i * rows * a..(i + 1) * rows * a], &qi, 1e-4, "q_self");
                // Intents E_i(m_j) for every row and sender, then the listened mean and combination.
                let e = net.q.intents.as_ref().unwrap();
                let ui = lin(&e.l2, i, &relu_v(lin(&e.l1, i, &table_v)));
                assert_close(
                    &uv[i * rows * n * h..(i + 1) * rows * n * h],
                    &ui,
                    1e-4,
                    "intents",
                );
                for r in 0..rows {
                    let c: Vec<f32> = (0..n).map(|j| listen_v[(i * rows + r) * n + j]).collect();
                    let cnt: f32 = c.iter().sum();
                    let mut mean = vec![0.0; h];
                    for j in 0..n {
                        for k in 0..h {
                            mean[k] += c[j] * ui[(r * n + j) * h + k] / cnt.max(1.0);
                        }
                    }
                    let q_self_r = &qi[r * a..(r + 1) * a];
                    let h_r = &hi[r * h..(r + 1) * h];
                    let want: Vec<f32> = if cnt == 0.0 {
                        q_self_r.to_vec()
                    } else if let Some(add) = &net.q.additive {
                        let g2 = gru(&add.gru, i, &mean, h_r);
                        let qc = lin(&add.head, i, &g2);
                        q_self_r.iter().zip(qc).map(|(s, c)| s + c).collect()
                    } else {
                        let g = net.q.gated.as_ref().unwrap();
                        let inp: Vec<f32> = h_r.iter().chain(mean.iter()).copied().collect();
                        let f = lin(&g.f2, i, &relu_v(lin(&g.f1, i, &inp)));
                        q_self_r
                            .iter()
                            .zip(f)
                            .map(|(s, f)| s * (1.0 + 1.0 / (1.0 + (-f).exp())))
                            .collect()
                    };
                    let got = &qv[(i * rows + r) * a..(i * rows + r + 1) * a];
                    assert_close(got, &want, 1e-4, "combined q");
                }
            }
        }
    }

    #[test]
    fn the_unroll_equals_one_recur_per_step() {
        let dev = default_device();
        let d = dims(true, Combine::Additive, true, 2);
        let net = with_random_biases(CoMixNet::new(d, 2, &dev), 3);
        let (n, b, steps, h) = (d.n_agents, 2, 4, d.hidden);
        let mut init = Init::new(6);
        let x = random(&mut init, [n, steps * b, h], &dev);
        let h0 = random(&mut init, [n, b, h], &dev);
        let (h_seq, h_last) = net.q.unroll(x.clone(), h0.clone(), b);
        let mut state = h0;
        let mut want = Vec::new();
        for t in 0..steps {
            state = net.q.recur(x.clone().narrow(1, t * b, b), state);
            want.push(state.clone());
        }
        assert_close(&data(h_seq), &data(Tensor::cat(want, 1)), 1e-6, "h_seq");
        assert_close(&data(h_last), &data(state), 1e-6, "h_last");
    }

    #[test]
    fn the_listened_mean_equals_the_mean_of_every_intent() {
        for share in [Share::None, Share::All] {
            let dev = default_device();
            let d = NetDims {
                n_agents: 4,
                share,
                ..dims(true, Combine::Additive, false, 2)
            };
            let net = with_random_biases(CoMixNet::new(d, 8, &dev), 2);
            let e = net.q.intents.as_ref().unwrap();
            let (n, rows) = (d.n_agents, 3);
            let mut init = Init::new(5);
            let table = random(&mut init, [rows, n, d.msg_dim()], &dev);
            let listen = mixed_listen(n, rows, &dev);
            // A shared E keeps one copy of its first layer for every receiver.
            let want_g = if share == Share::All { 1 } else { n };
            assert_eq!(e.hidden(table.clone()).dims()[0], want_g, "{share:?}");
            let (want, want_any) = mean_intent(e.forward(table.clone()), listen.clone());
            let (got, any) = e.listened(e.hidden(table.clone()), listen.clone());
            assert_close(&data(got), &data(want), 1e-5, "ū");
            assert_eq!(data(any), data(want_any));
            let alt = listen.reshape([n, rows, 1, n]).expand([n, rows, 2, n]);
            let (want, _) = mean_intent_alternatives(e.forward(table.clone()), alt.clone());
            let (got, _) = e.listened_alternatives(e.hidden(table), alt);
            assert_close(&data(got), &data(want), 1e-5, "ū of alternatives");
        }
    }

    /// Row 0: nobody listened to (ū must be 0, not l2's bias); the others mixed. `[n, rows, n]`
    fn mixed_listen(n: usize, rows: usize, dev: &Device) -> Tensor<3> {
        let listen_v: Vec<f32> = (0..n * rows * n)
            .map(|x| {
                let (i, r, j) = (x / (rows * n), (x / n) % rows, x % n);
                f32::from(u8::from(r > 0 && i != j && (i + j + r) % 2 == 0))
            })
            .collect();
        Tensor::<3>::from_data(TensorData::new(listen_v, [n, rows, n]), dev)
    }

    #[test]
    fn one_copy_of_the_intents_gives_the_means_and_gradients_of_n_copies() {
        // `mean_intent` of u [1, rows, n, h] against the same u repeated for every receiver.
        let dev = default_device().autodiff();
        let (n, rows, h) = (4, 3, 5);
        let mut init = Init::new(9);
        let listen = mixed_listen(n, rows, &dev);
        let alt = listen
            .clone()
            .reshape([n, rows, 1, n])
            .expand([n, rows, 2, n]);
        let u1 = random(&mut init, [1, rows * n, h], &dev).reshape([1, rows, n, h]);
        let weights = random(&mut init, [n, rows * 2, h], &dev);
        for (name, alternatives) in [("mean", false), ("alternatives", true)] {
            let run = |u: Tensor<4>| {
                let (mean, _) = if alternatives {
                    mean_intent_alternatives(u, alt.clone())
                } else {
                    mean_intent(u, listen.clone())
                };
                let w = weights.clone().narrow(1, 0, mean.dims()[1]);
                (mean.clone(), (mean * w).sum())
            };
            let one = u1.clone().require_grad();
            let (mean_one, loss_one) = run(one.clone());
            let g_one = data(one.grad(&loss_one.backward()).expect("grad of one copy"));
            let many = u1.clone().require_grad();
            let (mean_many, loss_many) = run(many.clone().expand([n, rows, n, h]));
            let g_many = data(many.grad(&loss_many.backward()).expect("grad of n copies"));
            assert_close(&data(mean_one), &data(mean_many), 1e-5, name);
            assert_close(&g_one, &g_many, 1e-5, name);
        }
    }

    /// Naive BiGRU of receiver i over an explicit (shortened) sender list, one row.
    fn naive_coordinator(
        c: &Coordinator,
        n: usize,
        i: usize,
        own: &[f32],
        msgs: &[Vec<f32>],
        senders: &[usize],
        h0: &[f32],
    ) -> (Vec<Vec<f32>>, Vec<f32>) {
        let hc = c.hidden;
        let p = own.len();
        // Slot s's whole W_ih [2P, 3hc] and b_ih, reassembled from the own / peer split.
        let w_ih = |s: usize| -> (Vec<f32>, Vec<f32>) {
            let (dir, g) = (s / n, 3 * hc);
            let own_w = slot(&c.own.weight, s % n); // [P, 2·3hc]
            let peer_w = data(c.peer.val()); // [P, 2n·3hc]
            let mut w = Vec::with_capacity(2 * p * g);
            for row in 0..p {
                w.extend_from_slice(&own_w[row * 2 * g + dir * g..row * 2 * g + (dir + 1) * g]);
            }
            for row in 0..p {
                w.extend_from_slice(
                    &peer_w[row * 2 * n * g + s * g..row * 2 * n * g + (s + 1) * g],
                );
            }
            let b = slot(&c.own.bias, s % n)[dir * g..(dir + 1) * g].to_vec();
            (w, b)
        };
        let step = |s: usize, x: &[f32], h: &[f32]| {
            let (w, b) = w_ih(s);
            gru_from(&affine(x, &w, &b, 2 * p, 3 * hc), &c.hh, s, h)
        };
        let inputs: Vec<Vec<f32>> = senders
            .iter()
            .map(|&j| own.iter().chain(msgs[j].iter()).copied().collect())
            .collect();
        let mut hf = h0[..hc].to_vec();
        let mut fwd = Vec::new();
        for x in &inputs {
            hf = step(i, x, &hf);
            fwd.push(hf.clone());
        }
        let mut hb = h0[hc..].to_vec();
        let mut bwd = vec![Vec::new(); inputs.len()];
        for (pos, x) in inputs.iter().enumerate().rev() {
            hb = step(n + i, x, &hb);
            bwd[pos] = hb.clone();
        }
        let logits = (0..inputs.len())
            .map(|pos| {
                let mut s: Vec<f32> = fwd[pos].iter().chain(bwd[pos].iter()).copied().collect();
                if let Some(ln) = &c.ln {
                    s = layer_norm_rows(&s, s.len(), &slot(&ln.gamma, i), &slot(&ln.beta, i));
                }
                lin(&c.head2, i, &relu_v(lin(&c.head1, i, &s)))
            })
            .collect();
        (logits, hf.into_iter().chain(hb).collect())
    }

    #[test]
    fn coordinator_with_absent_peers_equals_the_shortened_sequence() {
        let dev = default_device();
        for ln in [false, true] {
            let d = NetDims {
                n_agents: 4,
                ..dims(true, Combine::Additive, ln, 2)
            };
            let net = with_random_biases(CoMixNet::new(d, 21, &dev), 4);
            let coord = net.coord.as_ref().unwrap();
            let (n, rows, p, hc) = (d.n_agents, 3, d.msg_dim(), d.coord_hidden);
            let mut init = Init::new(8);
            let own = random(&mut init, [n, rows, p], &dev);
            let table = random(&mut init, [rows, n, p], &dev);
            let h0 = random(&mut init, [n, rows, 2 * hc], &dev);
            // Row 0: everyone present; row 1: peers 1 and 3 absent; row 2: nobody present.
            let present_of = |i: usize, r: usize, j: usize| -> bool {
                i != j
                    && match r {
                        0 => true,
                        1 => j != 1 && j != 3,
                        _ => false,
                    }
            };
            let pv: Vec<f32> = (0..n * rows * n)
                .map(|k| present_of(k / (rows * n), (k / n) % rows, k % n) as u8 as f32)
                .collect();
            let present = Tensor::<3>::from_data(TensorData::new(pv, [n, rows, n]), &dev);
            let (logits, h1) = coord.forward(own.clone(), table.clone(), present, h0.clone());
            let (lv, h1v, own_v, table_v, h0v) =
                (data(logits), data(h1), data(own), data(table), data(h0));
            for i in 0..n {
                for r in 0..rows {
                    let msgs: Vec<Vec<f32>> = (0..n)
                        .map(|j| table_v[(r * n + j) * p..(r * n + j + 1) * p].to_vec())
                        .collect();
                    let senders: Vec<usize> = (0..n).filter(|&j| present_of(i, r, j)).collect();
                    let o = &own_v[(i * rows + r) * p..(i * rows + r + 1) * p];
                    let hs = &h0v[(i * rows + r) * 2 * hc..(i * rows + r + 1) * 2 * hc];
                    let (want_logits, want_h) =
                        naive_coordinator(coord, n, i, o, &msgs, &senders, hs);
                    for (pos, &j) in senders.iter().enumerate() {
                        let got =
                            &lv[((i * rows + r) * n + j) * 2..((i * rows + r) * n + j + 1) * 2];
                        assert_close(got, &want_logits[pos], 1e-4, "logits");
                    }
                    let got_h = &h1v[(i * rows + r) * 2 * hc..(i * rows + r + 1) * 2 * hc];
                    assert_close(got_h, &want_h, 1e-5, "final state");
                }
            }
        }
    }

    #[test]
    fn plans_are_id_features_and_greedy_onehot() {
        let dev = default_device();
        let x = Tensor::<3>::from_data(
            TensorData::new(vec![0.5f32, 0.25, 1.0, 2.0], [2, 1, 2]),
            &dev,
        );
        // Agent 0: tie between actions 1 and 2 → 1 (first index); agent 1 → 0.
        let q = Tensor::<3>::from_data(
            TensorData::new(vec![0.0f32, 3.0, 3.0, 9.0, 1.0, 1.0], [2, 1, 3]),
            &dev,
        );
        let alive = Tensor::<3>::from_data(TensorData::new(vec![1.0f32, 0.0], [2, 1, 1]), &dev);
        let m = data(plans(x, q, alive));
        assert_eq!(
            m,
            vec![
                1.0, 0.0, 0.5, 0.25, 0.0, 1.0, 0.0, /* dead agent 1: */ 0.0, 0.0, 0.0, 0.0,
                0.0, 0.0, 0.0
            ]
        );
    }
}
