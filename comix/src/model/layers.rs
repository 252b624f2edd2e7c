//! The building blocks: a shared linear layer, per-agent **stacked** linear layers, a stacked
//! GRU cell and a stacked LayerNorm.
//!
//! "Stacked" means the parameters of all `s` agents (or agent × direction slots) live in one
//! tensor with a leading slot axis, `[s, in, out]`, and one batched matmul applies slot k's
//! weights to slot k's rows: inputs are laid out slot-major, `[s, rows, in]`. No `Vec` of
//! per-agent modules, no loop over agents.
//!
//! A stack may hold fewer weight slots `g` than its input has slots `s` (`agent.share`): then
//! `s / g` consecutive input slots share one set of weights (slot k uses weights `k / (s/g)`),
//! and the input is folded to `[g, (s/g)·rows, in]` for one larger product ([`fold`]).

use burn::module::{Module, Param};
use burn::tensor::{Device, Tensor, TensorData};

use super::init::{Init, WeightInit};

/// A linear layer shared by every agent: `y = x · W + b`.
#[derive(Module, Debug)]
pub struct Dense {
    /// `[in, out]`
    pub(crate) weight: Param<Tensor<2>>,
    /// `[1, out]` (kept 2-D so the forward needs no reshape)
    pub(crate) bias: Param<Tensor<2>>,
}

impl Dense {
    pub(crate) fn new(
        init: &mut Init,
        how: WeightInit,
        d_in: usize,
        d_out: usize,
        device: &Device,
    ) -> Self {
        let w = init.weight(how, d_in, d_out);
        let b = init.bias(how, d_in, d_out);
        Self {
            weight: Param::from_data(TensorData::new(w, [d_in, d_out]), device),
            bias: Param::from_data(TensorData::new(b, [1, d_out]), device),
        }
    }

    /// `[rows, in] → [rows, out]`
    pub fn forward(&self, x: Tensor<2>) -> Tensor<2> {
        x.matmul(self.weight.val()) + self.bias.val()
    }
}

/// `s` independent linear layers applied with one batched matmul: slot k maps its rows with
/// `W_k`, `b_k`.
#[derive(Module, Debug)]
pub struct StackedLinear {
    /// `[s, in, out]`
    pub(crate) weight: Param<Tensor<3>>,
    /// `[s, 1, out]`
    pub(crate) bias: Param<Tensor<3>>,
}

impl StackedLinear {
    pub(crate) fn new(
        init: &mut Init,
        how: WeightInit,
        slots: usize,
        d_in: usize,
        d_out: usize,
        device: &Device,
    ) -> Self {
        let mut w = Vec::with_capacity(slots * d_in * d_out);
        let mut b = Vec::with_capacity(slots * d_out);
        for _ in 0..slots {
            w.extend(init.weight(how, d_in, d_out));
            b.extend(init.bias(how, d_in, d_out));
        }
        Self {
            weight: Param::from_data(TensorData::new(w, [slots, d_in, d_out]), device),
            bias: Param::from_data(TensorData::new(b, [slots, 1, d_out]), device),
        }
    }

    /// `[s, rows, in] → [s, rows, out]` (s a multiple of the weight slots g).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        grouped_affine(x, self.weight.val(), self.bias.val())
    }

    /// g, the number of weight slots.
    pub fn slots(&self) -> usize {
        self.weight.val().dims()[0]
    }
}

/// `x [s, rows, in] · w [g, in, out]` → `[s, rows, out]`, input slot k through weights
/// `k / (s/g)`.
pub fn grouped_matmul(x: Tensor<3>, w: Tensor<3>) -> Tensor<3> {
    let [s, rows, _] = x.dims();
    let [g, _, out] = w.dims();
    fold(x, g).matmul(w).reshape([s, rows, out])
}

/// `x [s, rows, in] · w [g, in, out] + b [g, 1, out]` → `[s, rows, out]`, as
/// [`grouped_matmul`].
pub fn grouped_affine(x: Tensor<3>, w: Tensor<3>, b: Tensor<3>) -> Tensor<3> {
    let [s, rows, _] = x.dims();
    let [g, _, out] = w.dims();
    (fold(x, g).matmul(w) + b).reshape([s, rows, out])
}

/// `[s, rows, D]` → `[g, (s/g)·rows, D]` (s a multiple of g): a view of the same memory, so
/// that s/g consecutive slots meet one set of weights in one product.
pub fn fold(x: Tensor<3>, g: usize) -> Tensor<3> {
    let [s, rows, d] = x.dims();
    assert!(g > 0 && s % g == 0, "{s} input slots over {g} weight slots");
    if g == s {
        return x;
    }
    x.reshape([g, s / g * rows, d])
}

/// `s` GRU cells (PyTorch `GRUCell` semantics, gates r, z, n in that order, `reset_after`):
///
/// `r = σ(W_r x + b_r + U_r h + c_r)`, `z = σ(W_z x + b_z + U_z h + c_z)`,
/// `ñ = tanh(W_n x + b_n + r ⊙ (U_n h + c_n))`, `h' = (1 − z) ⊙ ñ + z ⊙ h`.
#[derive(Module, Debug)]
pub struct StackedGruCell {
    /// Input projection, `[s, in, 3H]` (columns r | z | n).
    pub(crate) ih: StackedLinear,
    /// Hidden projection, `[s, H, 3H]`.
    pub(crate) hh: StackedLinear,
    pub(crate) hidden: usize,
}

impl StackedGruCell {
    /// Orthogonal weights (over each whole `[3H, in]` / `[3H, H]` matrix), zero biases.
    pub(crate) fn new(
        init: &mut Init,
        slots: usize,
        d_in: usize,
        hidden: usize,
        device: &Device,
    ) -> Self {
        Self {
            ih: StackedLinear::new(
                init,
                WeightInit::Orthogonal,
                slots,
                d_in,
                3 * hidden,
                device,
            ),
            hh: StackedLinear::new(
                init,
                WeightInit::Orthogonal,
                slots,
                hidden,
                3 * hidden,
                device,
            ),
            hidden,
        }
    }

    /// One step: `x [s, rows, in]`, `h [s, rows, H]` → `h' [s, rows, H]`.
    pub fn forward(&self, x: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
        self.step(self.ih.forward(x), h)
    }

    /// One step from a precomputed input projection `gi = W x + b` (`[s, rows, 3H]`), so a
    /// sequence can project all its inputs with one matmul.
    pub fn step(&self, gi: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
        gru_update(gi, &self.hh, h, self.hidden)
    }
}

/// σ(x) = 1 / (1 + e^−x) through `exp`: burn-flex's own `sigmoid` runs a branchy scalar loop
/// that costs about twice as much, and the gates are a large share of acting and learning.
/// x is clamped to ±80 first: past −88.7 e^−x overflows to ∞, and the backward pass of
/// `recip(1 + e^−x)` multiplies 0 by ∞ — a NaN gradient that once poisoned a whole run
/// (docs/results.md). σ(±80) is 0 / 1 in f32, so the forward value does not change.
pub fn fast_sigmoid<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clamp(-80.0, 80.0).neg().exp().add_scalar(1.0).recip()
}

/// tanh(x) = 2σ(2x) − 1 through `exp` (libm's `tanhf` is ~3× an `expf` here); absolute error
/// ~1e-7. x is clamped to ±40 for the reason [`fast_sigmoid`] gives (tanh(±40) = ±1 in f32).
pub fn fast_tanh<const D: usize>(x: Tensor<D>) -> Tensor<D> {
    x.clamp(-40.0, 40.0)
        .mul_scalar(-2.0)
        .exp()
        .add_scalar(1.0)
        .recip()
        .mul_scalar(2.0)
        .sub_scalar(1.0)
}

/// The GRU update from an input projection `gi [s, rows, 3H]` and the hidden projection `hh`
/// (r, z, n gates, PyTorch `reset_after` semantics).
pub(crate) fn gru_update(gi: Tensor<3>, hh: &StackedLinear, h: Tensor<3>, hd: usize) -> Tensor<3> {
    debug_assert_eq!(h.dims()[2], hd);
    let gh = hh.forward(h.clone()); // [s, rows, 3H]
    crate::fast::gru_gates(gi, gh, h)
}

/// The same gates composed from burn ops (the reference the fused kernel is tested against).
#[cfg(test)]
pub(crate) fn gru_gates_composed(
    gi: Tensor<3>,
    gh: Tensor<3>,
    h: Tensor<3>,
    hd: usize,
) -> Tensor<3> {
    let rz = fast_sigmoid(gi.clone().narrow(2, 0, 2 * hd) + gh.clone().narrow(2, 0, 2 * hd));
    let r = rz.clone().narrow(2, 0, hd);
    let z = rz.narrow(2, hd, hd);
    let n = fast_tanh(gi.narrow(2, 2 * hd, hd) + r * gh.narrow(2, 2 * hd, hd));
    // h' = (1 − z) ⊙ ñ + z ⊙ h = ñ + z ⊙ (h − ñ)
    n.clone() + z * (h - n)
}

/// `s` LayerNorms over the last axis (eps 1e-5, γ = 1, β = 0 at init).
#[derive(Module, Debug)]
pub struct StackedLayerNorm {
    /// `[s, 1, D]`
    pub(crate) gamma: Param<Tensor<3>>,
    /// `[s, 1, D]`
    pub(crate) beta: Param<Tensor<3>>,
}

impl StackedLayerNorm {
    pub(crate) const EPS: f64 = 1e-5;

    pub(crate) fn new(slots: usize, dim: usize, device: &Device) -> Self {
        Self {
            gamma: Param::from_data(
                TensorData::new(vec![1.0f32; slots * dim], [slots, 1, dim]),
                device,
            ),
            beta: Param::from_data(
                TensorData::new(vec![0.0f32; slots * dim], [slots, 1, dim]),
                device,
            ),
        }
    }

    /// `[s, rows, D] → [s, rows, D]` (s a multiple of the slots g).
    pub fn forward(&self, x: Tensor<3>) -> Tensor<3> {
        let dims = x.dims();
        let x = fold(x, self.gamma.val().dims()[0]);
        let (var, mean) = x.clone().var_mean_bias(2); // [g, rows', 1] each
        ((x - mean) / (var + Self::EPS).sqrt() * self.gamma.val() + self.beta.val()).reshape(dims)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    //! Stacked layers against a naive per-slot loop on plain `Vec<f32>` maths.
    use super::*;
    use crate::model::default_device;

    /// Row-major data of a tensor.
    pub(crate) fn data<const D: usize>(t: Tensor<D>) -> Vec<f32> {
        t.into_data().try_into_vec::<f32>().expect("f32 tensor")
    }

    #[test]
    fn gate_activations_have_finite_gradients_far_out() {
        let dev = default_device().autodiff();
        let xs = [
            -1000.0f32, -100.0, -50.0, -1.0, 0.0, 1.0, 50.0, 100.0, 1000.0,
        ];
        for (name, f) in [
            ("sigmoid", fast_sigmoid::<1> as fn(Tensor<1>) -> Tensor<1>),
            ("tanh", fast_tanh::<1>),
        ] {
            let x = Tensor::<1>::from_data(TensorData::new(xs.to_vec(), [xs.len()]), &dev)
                .require_grad();
            let y = f(x.clone());
            let g = data(x.grad(&y.clone().sum().backward()).expect("grad"));
            let y = data(y);
            for (i, &v) in xs.iter().enumerate() {
                let (want, dwant) = if name == "sigmoid" {
                    let s = 1.0 / (1.0 + (-f64::from(v)).exp());
                    (s, s * (1.0 - s))
                } else {
                    let t = f64::from(v).tanh();
                    (t, 1.0 - t * t)
                };
                assert!(
                    (f64::from(y[i]) - want).abs() < 1e-6,
                    "{name}({v}) = {}",
                    y[i]
                );
                assert!(
                    g[i].is_finite() && (f64::from(g[i]) - dwant).abs() < 1e-6,
                    "{name}'({v}) = {}",
                    g[i]
                );
            }
        }
    }

    /// Slot k of a stacked `[s, a, b]` parameter as a row-major `[a, b]` matrix.
    pub(crate) fn slot(p: &Param<Tensor<3>>, k: usize) -> Vec<f32> {
        let [_, a, b] = p.val().dims();
        data(p.val().narrow(0, k, 1).reshape([a, b]))
    }

    /// `x [rows, in] · w [in, out] + b [out]`, naively.
    pub(crate) fn affine(x: &[f32], w: &[f32], b: &[f32], d_in: usize, d_out: usize) -> Vec<f32> {
        let rows = x.len() / d_in;
        let mut y = vec![0.0; rows * d_out];
        for r in 0..rows {
            for o in 0..d_out {
                let mut acc = b[o];
                for i in 0..d_in {
                    acc += x[r * d_in + i] * w[i * d_out + o];
                }
                y[r * d_out + o] = acc;
            }
        }
        y
    }

    pub(crate) fn lin(l: &StackedLinear, k: usize, x: &[f32]) -> Vec<f32> {
        let [_, d_in, d_out] = l.weight.val().dims();
        affine(x, &slot(&l.weight, k), &slot(&l.bias, k), d_in, d_out)
    }

    fn sig(v: f32) -> f32 {
        1.0 / (1.0 + (-v).exp())
    }

    /// PyTorch GRUCell on one slot, naively.
    pub(crate) fn gru(cell: &StackedGruCell, k: usize, x: &[f32], h: &[f32]) -> Vec<f32> {
        gru_from(&lin(&cell.ih, k, x), &cell.hh, k, h)
    }

    /// The GRU update of slot k from a given input projection `gi [rows, 3H]`, naively.
    pub(crate) fn gru_from(gi: &[f32], hh: &StackedLinear, k: usize, h: &[f32]) -> Vec<f32> {
        let hd = hh.weight.val().dims()[1];
        let gh = lin(hh, k, h);
        let rows = h.len() / hd;
        let mut out = vec![0.0; rows * hd];
        for r in 0..rows {
            for j in 0..hd {
                let g = |v: &[f32], gate: usize| v[r * 3 * hd + gate * hd + j];
                let rr = sig(g(gi, 0) + g(&gh, 0));
                let z = sig(g(gi, 1) + g(&gh, 1));
                let n = (g(gi, 2) + rr * g(&gh, 2)).tanh();
                out[r * hd + j] = (1.0 - z) * n + z * h[r * hd + j];
            }
        }
        out
    }

    /// LayerNorm (eps 1e-5) of every `dim`-row of `x`, naively.
    pub(crate) fn layer_norm_rows(x: &[f32], dim: usize, g: &[f32], b: &[f32]) -> Vec<f32> {
        let mut out = Vec::with_capacity(x.len());
        for row in x.chunks(dim) {
            let m = row.iter().sum::<f32>() / dim as f32;
            let var = row.iter().map(|v| (v - m).powi(2)).sum::<f32>() / dim as f32;
            out.extend(
                row.iter()
                    .enumerate()
                    .map(|(k, v)| (v - m) / (var + 1e-5).sqrt() * g[k] + b[k]),
            );
        }
        out
    }

    pub(crate) fn assert_close(a: &[f32], b: &[f32], tol: f32, what: &str) {
        assert_eq!(a.len(), b.len(), "{what}: lengths");
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!(
                (x - y).abs() <= tol * (1.0 + y.abs()),
                "{what}[{i}]: {x} vs {y}"
            );
        }
    }

    pub(crate) fn random(init: &mut Init, shape: [usize; 3], device: &Device) -> Tensor<3> {
        Tensor::from_data(
            TensorData::new(init.normal(shape.iter().product(), 1.0), shape),
            device,
        )
    }

    #[test]
    fn stacked_linear_and_gru_equal_a_per_slot_loop() {
        let dev = default_device();
        let mut init = Init::new(11);
        let (s, rows, d_in, hd) = (3, 4, 5, 6);
        let lin_l = StackedLinear::new(&mut init, WeightInit::TorchDefault, s, d_in, hd, &dev);
        let cell = StackedGruCell::new(&mut init, s, d_in, hd, &dev);
        // Non-zero biases so the bias paths are exercised too.
        let cell = StackedGruCell {
            ih: StackedLinear {
                bias: Param::from_tensor(random(&mut init, [s, 1, 3 * hd], &dev)),
                ..cell.ih
            },
            hh: StackedLinear {
                bias: Param::from_tensor(random(&mut init, [s, 1, 3 * hd], &dev)),
                ..cell.hh
            },
            hidden: hd,
        };
        let x = random(&mut init, [s, rows, d_in], &dev);
        let h = random(&mut init, [s, rows, hd], &dev);
        let y = data(lin_l.forward(x.clone()));
        let h1 = data(cell.forward(x.clone(), h.clone()));
        let (xd, hdta) = (data(x), data(h));
        for k in 0..s {
            let xk = &xd[k * rows * d_in..(k + 1) * rows * d_in];
            let hk = &hdta[k * rows * hd..(k + 1) * rows * hd];
            assert_close(
                &y[k * rows * hd..(k + 1) * rows * hd],
                &lin(&lin_l, k, xk),
                1e-5,
                "linear",
            );
            assert_close(
                &h1[k * rows * hd..(k + 1) * rows * hd],
                &gru(&cell, k, xk, hk),
                1e-5,
                "gru",
            );
        }
    }

    #[test]
    fn layer_norm_normalises_each_row() {
        let dev = default_device();
        let mut init = Init::new(2);
        let ln = StackedLayerNorm::new(2, 8, &dev);
        let y = data(ln.forward(random(&mut init, [2, 3, 8], &dev)));
        for row in y.chunks(8) {
            let mean = row.iter().sum::<f32>() / 8.0;
            let var = row.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / 8.0;
            assert!(
                mean.abs() < 1e-5 && (var - 1.0).abs() < 1e-3,
                "mean {mean} var {var}"
            );
        }
    }
}
