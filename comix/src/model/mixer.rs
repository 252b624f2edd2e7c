//! The QMIX mixer (docs/design.md "The mixer"): hypernetworks from the state s give non-negative weights,
//! so `∂Q_tot/∂q_i ≥ 0` (thesis eq. 3.6).

use burn::module::Module;
use burn::tensor::activation::{elu, relu};
use burn::tensor::{Device, Tensor};

use super::init::{Init, WeightInit};
use super::layers::Dense;
use super::net::NetDims;
use crate::config::MixerAct;

/// `Q_tot(q, s) = act(qᵀ W1(s) + b1(s)) · w2(s) + V(s)` with `W1 = |A1(s)|`, `w2 = |A2(s)|`, act
/// ReLU or ELU (`agent.mixer_act`; both increasing, so eq. 3.6's monotonicity holds), plus
/// `κ · Σ_i q_i` with κ = `agent.mixer_skip` (default 0, the thesis): a floor κ under every
/// agent's gain ∂Q_tot/∂q_i (docs/design.md "The mixer").
#[derive(Module, Debug)]
pub struct Mixer {
    /// A1: Linear(S → 2·hm·n), ReLU, Linear(→ hm·n); agent-major (row i = agent i).
    pub(crate) a1_in: Dense,
    pub(crate) a1_out: Dense,
    /// B1: Linear(S → hm).
    pub(crate) b1: Dense,
    /// A2: Linear(S → 2hm), ReLU, Linear(→ hm).
    pub(crate) a2_in: Dense,
    pub(crate) a2_out: Dense,
    /// V: Linear(S → hm), ReLU, Linear(hm → 1).
    pub(crate) v_in: Dense,
    pub(crate) v_out: Dense,
    pub(crate) n_agents: usize,
    pub(crate) mixer_hidden: usize,
    /// ELU instead of ReLU in the hidden layer (a constant of the module: not in its record).
    pub(crate) elu: bool,
    /// κ of the skip term `κ · Σ_i q_i` (a constant of the module: not in its record).
    pub(crate) skip: f32,
}

impl Mixer {
    /// PyTorch-default init (U(±1/√fan_in) for weights and biases), from `seed`.
    pub fn new(dims: &NetDims, act: MixerAct, skip: f32, seed: u64, device: &Device) -> Self {
        let (n, hm, s) = (dims.n_agents, dims.mixer_hidden, dims.state_dim);
        let mut init = Init::new(seed);
        let mut dense = |a, b| Dense::new(&mut init, WeightInit::TorchDefault, a, b, device);
        Self {
            a1_in: dense(s, 2 * hm * n),
            a1_out: dense(2 * hm * n, hm * n),
            b1: dense(s, hm),
            a2_in: dense(s, 2 * hm),
            a2_out: dense(2 * hm, hm),
            v_in: dense(s, hm),
            v_out: dense(hm, 1),
            n_agents: n,
            mixer_hidden: hm,
            elu: act == MixerAct::Elu,
            skip,
        }
    }

    /// `W1 = |A1(s)|`: `[rows, S] → [rows, n, hm]`.
    pub fn w1(&self, state: Tensor<2>) -> Tensor<3> {
        let rows = state.dims()[0];
        self.a1_out
            .forward(relu(self.a1_in.forward(state)))
            .abs()
            .reshape([rows, self.n_agents, self.mixer_hidden])
    }

    /// The hidden layer's pre-activation `qᵀ W1(s) + b1(s)`: `[rows, 1, hm]`, with `W1`.
    fn hidden(&self, q: Tensor<2>, state: Tensor<2>) -> (Tensor<3>, Tensor<3>) {
        let [rows, n] = q.dims();
        let w1 = self.w1(state.clone()); // [rows, n, hm]
        let b1 = self.b1.forward(state).reshape([rows, 1, self.mixer_hidden]);
        (q.reshape([rows, 1, n]).matmul(w1.clone()) + b1, w1)
    }

    /// `w2 = |A2(s)|`: `[rows, S] → [rows, hm, 1]`.
    fn w2(&self, state: Tensor<2>) -> Tensor<3> {
        let rows = state.dims()[0];
        self.a2_out
            .forward(relu(self.a2_in.forward(state)))
            .abs()
            .reshape([rows, self.mixer_hidden, 1])
    }

    /// `Q_tot`: `q [rows, n]` (chosen per-agent values), `state [rows, S]` → `[rows]`.
    pub fn forward(&self, q: Tensor<2>, state: Tensor<2>) -> Tensor<1> {
        let rows = q.dims()[0];
        let skip =
            (self.skip > 0.0).then(|| q.clone().sum_dim(1).reshape([rows]).mul_scalar(self.skip));
        let (pre, _) = self.hidden(q, state.clone());
        let z = if self.elu { elu(pre, 1.0) } else { relu(pre) }; // [rows, 1, hm]
        let w2 = self.w2(state.clone());
        let v = self.v_out.forward(relu(self.v_in.forward(state))); // [rows, 1]
        let q_tot = z.matmul(w2).reshape([rows]) + v.reshape([rows]);
        match skip {
            Some(s) => q_tot + s,
            None => q_tot,
        }
    }

    /// The gain every agent's TD gradient passes through, `∂Q_tot/∂q_i = Σ_h W1_ih ·
    /// act'(pre_h) · w2_h` (≥ 0, thesis eq. 3.6), `[rows, n]`, and the share of the hm hidden
    /// units with a positive pre-activation, `[rows]`. A gain of 0 on every row leaves the agent networks
    /// without a TD gradient while `V(s)` alone fits the targets (docs/design.md "Diagnostics").
    pub fn agent_gain(&self, q: Tensor<2>, state: Tensor<2>) -> (Tensor<2>, Tensor<1>) {
        let [rows, n] = q.dims();
        let hm = self.mixer_hidden;
        let (pre, w1) = self.hidden(q, state.clone());
        let on = pre.clone().greater_elem(0.0).float(); // [rows, 1, hm]
        // act'(x): 1[x > 0] for ReLU, exp(min(x, 0)) for ELU.
        let slope = if self.elu {
            pre.clamp_max(0.0).exp()
        } else {
            on.clone()
        };
        let through = slope.reshape([rows, hm, 1]) * self.w2(state); // [rows, hm, 1]
        let gain = w1.matmul(through).reshape([rows, n]).add_scalar(self.skip);
        (gain, on.mean_dim(2).reshape([rows]))
    }

    /// `w̄_i(s)` = mean over hm of `|A1(s)|` for agent i: `[rows, S] → [rows, n]` (the
    /// Coordinator loss weights, computed from the *target* mixer).
    pub fn w_bar(&self, state: Tensor<2>) -> Tensor<2> {
        let rows = state.dims()[0];
        self.w1(state).mean_dim(2).reshape([rows, self.n_agents])
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Combine;
    use crate::model::default_device;
    use burn::module::Param;
    use burn::tensor::TensorData;

    fn dims(n: usize, hm: usize, s: usize) -> NetDims {
        NetDims {
            n_agents: n,
            obs_dim: s / n,
            n_actions: 5,
            hidden: 4,
            coord_hidden: 4,
            mixer_hidden: hm,
            state_dim: s,
            fe_layers: 2,
            layer_norm: false,
            combine: Combine::Additive,
            comm: true,
            share: crate::config::Share::None,
            own_heads: false,
        }
    }

    fn set(d: &mut Dense, w: Vec<f32>, b: Vec<f32>, dev: &Device) {
        let [i, o] = d.weight.val().dims();
        d.weight = Param::from_data(TensorData::new(w, [i, o]), dev);
        d.bias = Param::from_data(TensorData::new(b, [1, o]), dev);
    }

    #[test]
    fn hand_computed_forward_on_tiny_weights() {
        // n = 2, hm = 1, S = 1: every hypernetwork is a tiny chain we can do by hand.
        let dev = default_device();
        let mut m = Mixer::new(&dims(2, 1, 1), MixerAct::Relu, 0.0, 0, &dev);
        // A1: s → [2 s, −s, ...] (4 hidden), ReLU, → 2 outputs (one per agent).
        set(&mut m.a1_in, vec![1.0, -1.0, 2.0, 0.5], vec![0.0; 4], &dev);
        set(
            &mut m.a1_out,
            vec![1.0, 0.0, 0.0, -1.0, 1.0, 0.0, 0.0, 2.0],
            vec![0.0, 0.0],
            &dev,
        );
        set(&mut m.b1, vec![0.5], vec![-1.0], &dev);
        set(&mut m.a2_in, vec![1.0, 1.0], vec![0.0, 0.0], &dev);
        set(&mut m.a2_out, vec![-3.0, 0.0], vec![0.0], &dev);
        set(&mut m.v_in, vec![2.0], vec![0.0], &dev);
        set(&mut m.v_out, vec![1.5], vec![0.25], &dev);
        // s = 2: A1 hidden = relu([2, −2, 4, 1]) = [2, 0, 4, 1];
        //   out_0 = 2·1 + 0 + 4·1 + 1·0 = 6 → W1_0 = 6; out_1 = 0 − 0 + 0 + 1·2 = 2 → W1_1 = 2.
        // b1 = 0.5·2 − 1 = 0.  q = [1, −0.5]: z = relu(6 − 1 + 0) = 5.
        // w2 = |−3·relu(2)| = 6.  V = 1.5·relu(4) + 0.25 = 6.25.  Q_tot = 5·6 + 6.25 = 36.25.
        let q = Tensor::<2>::from_data(TensorData::new(vec![1.0f32, -0.5], [1, 2]), &dev);
        let s = Tensor::<2>::from_data(TensorData::new(vec![2.0f32], [1, 1]), &dev);
        let q_tot: f32 = m.forward(q, s.clone()).into_scalar();
        assert!((q_tot - 36.25).abs() < 1e-5, "{q_tot}");
        let w_bar = m.w_bar(s).into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(w_bar, vec![6.0, 2.0]);
    }

    #[test]
    fn agent_gain_is_the_gradient_of_q_tot_and_zero_when_every_unit_is_dead() {
        for (act, skip) in [
            (MixerAct::Relu, 0.0),
            (MixerAct::Elu, 0.0),
            (MixerAct::Relu, 0.25),
        ] {
            gain_matches_autodiff(act, skip);
        }
        // b1 far below every qᵀW1: every ReLU unit dead, no gradient reaches the agents; ELU's
        // slope exp(x) is small there but not 0.
        let dev = default_device().autodiff();
        let mut m = Mixer::new(&dims(3, 4, 6), MixerAct::Relu, 0.0, 7, &dev);
        let mut init = Init::new(11);
        let q = Tensor::<2>::from_data(TensorData::new(init.normal(8 * 3, 2.0), [8, 3]), &dev);
        let st = Tensor::<2>::from_data(TensorData::new(init.normal(8 * 6, 1.0), [8, 6]), &dev);
        let hm = 4;
        let [i, _] = m.b1.weight.val().dims();
        m.b1.weight = Param::from_data(TensorData::new(vec![0.0f32; i * hm], [i, hm]), &dev);
        m.b1.bias = Param::from_data(TensorData::new(vec![-50.0f32; hm], [1, hm]), &dev);
        let (gain, active) = m.agent_gain(q.clone(), st.clone());
        assert!(
            gain.into_data()
                .try_into_vec::<f32>()
                .unwrap()
                .iter()
                .all(|g| *g == 0.0)
        );
        assert!(
            active
                .into_data()
                .try_into_vec::<f32>()
                .unwrap()
                .iter()
                .all(|a| *a == 0.0)
        );
        m.elu = true;
        let (gain, _) = m.agent_gain(q.clone(), st.clone());
        let gain = gain.into_data().try_into_vec::<f32>().unwrap();
        assert!(gain.iter().all(|g| *g > 0.0), "{gain:?}");
        // The skip term is a floor: ReLU units all dead, every gain is exactly κ.
        m.elu = false;
        m.skip = 0.25;
        let (gain, _) = m.agent_gain(q, st);
        let gain = gain.into_data().try_into_vec::<f32>().unwrap();
        assert!(gain.iter().all(|g| *g == 0.25), "{gain:?}");
    }

    /// `agent_gain` equals autodiff's ∂Q_tot/∂q, and the active share is a share.
    fn gain_matches_autodiff(act: MixerAct, skip: f32) {
        let dev = default_device().autodiff();
        let (n, s, rows) = (3, 6, 8);
        let m = Mixer::new(&dims(n, 4, s), act, skip, 7, &dev);
        let mut init = Init::new(11);
        let q =
            Tensor::<2>::from_data(TensorData::new(init.normal(rows * n, 2.0), [rows, n]), &dev)
                .require_grad();
        let st =
            Tensor::<2>::from_data(TensorData::new(init.normal(rows * s, 1.0), [rows, s]), &dev);
        let grads = m.forward(q.clone(), st.clone()).sum().backward();
        let want = q
            .grad(&grads)
            .unwrap()
            .into_data()
            .try_into_vec::<f32>()
            .unwrap();
        let (gain, active) = m.agent_gain(q.clone(), st.clone());
        let gain = gain.into_data().try_into_vec::<f32>().unwrap();
        for (g, w) in gain.iter().zip(&want) {
            assert!((g - w).abs() < 1e-5, "{gain:?} vs {want:?}");
        }
        let active = active.into_data().try_into_vec::<f32>().unwrap();
        assert!(active.iter().all(|a| (0.0..=1.0).contains(a)));
    }

    #[test]
    fn monotonic_in_every_agent_value() {
        let dev = default_device().autodiff();
        let (n, s) = (4, 20);
        let m = Mixer::new(&dims(n, 8, s), MixerAct::Relu, 0.0, 3, &dev);
        let mut init = Init::new(5);
        for _ in 0..5 {
            let q =
                Tensor::<2>::from_data(TensorData::new(init.normal(16 * n, 3.0), [16, n]), &dev)
                    .require_grad();
            let st =
                Tensor::<2>::from_data(TensorData::new(init.normal(16 * s, 1.0), [16, s]), &dev);
            let grads = m.forward(q.clone(), st).sum().backward();
            let g = q
                .grad(&grads)
                .expect("q requires grad")
                .into_data()
                .try_into_vec::<f32>()
                .unwrap();
            assert!(
                g.iter().all(|&v| v >= 0.0),
                "∂Q_tot/∂q_i must be ≥ 0: {g:?}"
            );
            assert!(g.iter().any(|&v| v > 0.0));
        }
    }
}
