//! The GRU gate arithmetic as one fused operation with a hand-written backward pass.
//!
//! Composed from burn ops, a GRU step's gates are about twenty elementwise tensor ops (each a
//! pass over memory, an allocation and, under autodiff, a graph node with its own backward);
//! on these small shapes that op overhead, not the arithmetic, was most of an update. Here the
//! gates are one burn backend extension ([`GruGates`]): one loop forward, one loop backward.
//! The hidden projection `gh = h W_hh + b_hh` stays a burn matmul outside, so its gradient is
//! burn's own.
//!
//! Maths (PyTorch `reset_after` semantics), per row and hidden unit:
//! r = σ(gi_r + gh_r), z = σ(gi_z + gh_z), ñ = tanh(gi_n + r ⊙ gh_n), h' = ñ + z ⊙ (h − ñ).

// burn-ndarray is deprecated; the extension's dispatch still routes to it in that build.
#![cfg_attr(feature = "ndarray", allow(deprecated))]

use burn::backend::autodiff::Autodiff;
use burn::backend::autodiff::checkpoint::base::Checkpointer;
use burn::backend::autodiff::checkpoint::strategy::CheckpointStrategy;
use burn::backend::autodiff::grads::Gradients;
use burn::backend::autodiff::ops::{Backward, Ops, OpsKind};
use burn::backend::tensor::FloatTensor;
use burn::backend::{Backend, Dispatch, TensorMetadata, backend_extension};
use burn::tensor::{Shape, Tensor, TensorData};

/// e^x for x in [−87, 88], branch-free so that the gate loops vectorise (Cephes' `expf`:
/// x = n ln 2 + r, |r| ≤ ln2 / 2, a degree-6 polynomial for e^r, 2^n from the exponent bits;
/// within 2 ulp of libm's `expf` here).
#[inline(always)]
fn exp(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    // Round to nearest without a libm call: add and subtract 1.5 · 2^23.
    const ROUND: f32 = 12_582_912.0;
    let x = x.clamp(-87.0, 88.0);
    // t's low mantissa bits hold n = round(x log2 e) in two's complement (|n| < 2^22).
    let t = x * LOG2E + ROUND;
    let n = t - ROUND;
    let r = x - n * LN2_HI - n * LN2_LO;
    let p = 1.987_569_1e-4;
    let p = p * r + 1.398_199_9e-3;
    let p = p * r + 8.333_452e-3;
    let p = p * r + 4.166_579_6e-2;
    let p = p * r + 1.666_666_5e-1;
    let p = p * r + 0.5;
    let e_r = p * r * r + r + 1.0;
    // 2^n: n + 127 in the exponent field (integer ops only, so this vectorises too).
    let two_n = f32::from_bits(t.to_bits().wrapping_sub(ROUND.to_bits() - 127) << 23);
    e_r * two_n
}

/// σ(x) = 1 / (1 + e^−x), x clamped to ±80 (see [`crate::model::fast_sigmoid`]).
#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp(-x.clamp(-80.0, 80.0)))
}

/// tanh(x) = 2σ(2x) − 1, x clamped to ±40 (see [`crate::model::fast_tanh`]).
#[inline(always)]
fn tanh(x: f32) -> f32 {
    2.0 / (1.0 + exp(-2.0 * x.clamp(-40.0, 40.0))) - 1.0
}

/// Values the backward pass needs, per row: r, z, ñ, h − ñ, gh_n (5H).
const SAVED: usize = 5;

multiversion! {
/// Forward over the rows of `gi [rows, 3H]`, `gh [rows, 3H]`, `h [rows, H]` into
/// `out [rows, H]` and, when `saved` is not empty, the saved values `[rows, 5H]`.
forward_into(gi: &[f32], gh: &[f32], h: &[f32], hd: usize, out: &mut [f32], saved: &mut [f32]) -> () {
    let save = !saved.is_empty();
    for row in 0..h.len() / hd {
        let gi = &gi[row * 3 * hd..][..3 * hd];
        let gh = &gh[row * 3 * hd..][..3 * hd];
        let (gi_r, gi_z, gi_n) = (&gi[..hd], &gi[hd..2 * hd], &gi[2 * hd..]);
        let (gh_r, gh_z, gh_n) = (&gh[..hd], &gh[hd..2 * hd], &gh[2 * hd..]);
        let h = &h[row * hd..][..hd];
        let out = &mut out[row * hd..][..hd];
        if save {
            let s = &mut saved[row * SAVED * hd..][..SAVED * hd];
            let (s_r, s) = s.split_at_mut(hd);
            let (s_z, s) = s.split_at_mut(hd);
            let (s_n, s) = s.split_at_mut(hd);
            let (s_hn, s_ghn) = s.split_at_mut(hd);
            for u in 0..hd {
                let r = sigmoid(gi_r[u] + gh_r[u]);
                let z = sigmoid(gi_z[u] + gh_z[u]);
                let n = tanh(gi_n[u] + r * gh_n[u]);
                let h_minus_n = h[u] - n;
                out[u] = n + z * h_minus_n;
                (s_r[u], s_z[u], s_n[u], s_hn[u], s_ghn[u]) = (r, z, n, h_minus_n, gh_n[u]);
            }
        } else {
            for u in 0..hd {
                let r = sigmoid(gi_r[u] + gh_r[u]);
                let z = sigmoid(gi_z[u] + gh_z[u]);
                let n = tanh(gi_n[u] + r * gh_n[u]);
                out[u] = n + z * (h[u] - n);
            }
        }
    }
}
}

/// Forward: `h' [rows, H]` and, when `save`, the saved values `[rows, 5H]`.
fn forward_rows(gi: &[f32], gh: &[f32], h: &[f32], hd: usize, save: bool) -> (Vec<f32>, Vec<f32>) {
    let rows = h.len() / hd;
    let mut out = vec![0.0f32; rows * hd];
    let mut saved = vec![0.0f32; if save { rows * SAVED * hd } else { 0 }];
    forward_into(gi, gh, h, hd, &mut out, &mut saved);
    (out, saved)
}

multiversion! {
/// Backward into `d_gi`, `d_gh` (`[rows, 3H]`) and `d_h` (`[rows, H]`).
backward_into(saved: &[f32], grad: &[f32], hd: usize, d_gi: &mut [f32], d_gh: &mut [f32], d_h: &mut [f32]) -> () {
    for row in 0..grad.len() / hd {
        let s = &saved[row * SAVED * hd..][..SAVED * hd];
        let (s_r, s_z, s_n) = (&s[..hd], &s[hd..2 * hd], &s[2 * hd..3 * hd]);
        let (s_hn, s_ghn) = (&s[3 * hd..4 * hd], &s[4 * hd..]);
        let g = &grad[row * hd..][..hd];
        let d_h = &mut d_h[row * hd..][..hd];
        let (d_gi_r, d_gi) = d_gi[row * 3 * hd..][..3 * hd].split_at_mut(hd);
        let (d_gi_z, d_gi_n) = d_gi.split_at_mut(hd);
        let (d_gh_r, d_gh) = d_gh[row * 3 * hd..][..3 * hd].split_at_mut(hd);
        let (d_gh_z, d_gh_n) = d_gh.split_at_mut(hd);
        for u in 0..hd {
            let (r, z, n) = (s_r[u], s_z[u], s_n[u]);
            let g = g[u];
            // h' = ñ + z (h − ñ)
            let d_z = g * s_hn[u];
            let d_n = g * (1.0 - z);
            d_h[u] = g * z;
            // ñ = tanh(a_n), a_n = gi_n + r gh_n; r = σ(a_r), z = σ(a_z)
            let d_an = d_n * (1.0 - n * n);
            let d_ar = d_an * s_ghn[u] * r * (1.0 - r);
            let d_az = d_z * z * (1.0 - z);
            d_gi_r[u] = d_ar;
            d_gi_z[u] = d_az;
            d_gi_n[u] = d_an;
            d_gh_r[u] = d_ar;
            d_gh_z[u] = d_az;
            d_gh_n[u] = d_an * r;
        }
    }
}
}

/// Backward from the saved values and `∂L/∂h' [rows, H]`: `∂L/∂gi`, `∂L/∂gh` (`[rows, 3H]`
/// each) and the direct part of `∂L/∂h` (`[rows, H]`, z ⊙ ∂L/∂h').
fn backward_rows(saved: &[f32], grad: &[f32], hd: usize) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let rows = grad.len() / hd;
    let mut d_gi = vec![0.0f32; rows * 3 * hd];
    let mut d_gh = vec![0.0f32; rows * 3 * hd];
    let mut d_h = vec![0.0f32; rows * hd];
    backward_into(saved, grad, hd, &mut d_gi, &mut d_gh, &mut d_h);
    (d_gi, d_gh, d_h)
}

/// The fused gate kernels on a concrete (non-autodiff) backend. The default bodies move the
/// data through host memory; Flex reads its buffers in place.
pub trait GruKernels: Backend {
    /// `(h' [.., H], saved [rows, 5H])`; `saved` is empty unless `save`.
    fn gru_forward(
        gi: FloatTensor<Self>,
        gh: FloatTensor<Self>,
        h: FloatTensor<Self>,
        save: bool,
    ) -> (FloatTensor<Self>, FloatTensor<Self>) {
        let device = gi.device();
        let shape = h.shape();
        let hd = shape[shape.num_dims() - 1];
        let (out, saved) = forward_rows(
            &host(Self::float_into_data(gi)),
            &host(Self::float_into_data(gh)),
            &host(Self::float_into_data(h)),
            hd,
            save,
        );
        let saved_len = saved.len();
        (
            Self::float_from_data(TensorData::new(out, shape), &device),
            Self::float_from_data(TensorData::new(saved, [saved_len]), &device),
        )
    }

    /// `(∂gi, ∂gh, ∂h)` shaped like `gi` (`gi_shape`), `gi` and `h` (`grad`'s shape).
    fn gru_backward(
        saved: FloatTensor<Self>,
        grad: FloatTensor<Self>,
        gi_shape: Shape,
    ) -> (FloatTensor<Self>, FloatTensor<Self>, FloatTensor<Self>) {
        let device = grad.device();
        let shape = grad.shape();
        let hd = shape[shape.num_dims() - 1];
        let (d_gi, d_gh, d_h) = backward_rows(
            &host(Self::float_into_data(saved)),
            &host(Self::float_into_data(grad)),
            hd,
        );
        (
            Self::float_from_data(TensorData::new(d_gi, gi_shape.clone()), &device),
            Self::float_from_data(TensorData::new(d_gh, gi_shape), &device),
            Self::float_from_data(TensorData::new(d_h, shape), &device),
        )
    }
}

/// A backend's data on the host, as f32 (our tensors are f32; CPU backends read synchronously).
fn host<E: core::fmt::Debug>(
    data: impl core::future::Future<Output = Result<TensorData, E>>,
) -> Vec<f32> {
    burn::tensor::read_sync(data)
        .expect("a CPU backend reads its tensors")
        .convert::<f32>()
        .try_into_vec::<f32>()
        .expect("f32 data")
}

#[cfg(feature = "flex")]
mod flex {
    use super::*;
    use burn::backend::Flex;
    use burn::backend::flex::FlexTensor;

    /// The contiguous f32 values of a Flex tensor (copied only when it is not contiguous).
    fn values(t: FlexTensor) -> FlexTensor {
        if t.as_slice::<f32>().is_some() {
            t
        } else {
            t.to_contiguous()
        }
    }

    fn new(values: Vec<f32>, shape: Shape) -> FlexTensor {
        FlexTensor::from_data(TensorData::new(values, shape))
    }

    impl GruKernels for Flex {
        fn gru_forward(
            gi: FlexTensor,
            gh: FlexTensor,
            h: FlexTensor,
            save: bool,
        ) -> (FlexTensor, FlexTensor) {
            let shape = h.layout().shape().clone();
            let hd = shape[shape.num_dims() - 1];
            let (gi, gh, h) = (values(gi), values(gh), values(h));
            let (out, saved) = forward_rows(
                gi.as_slice::<f32>().expect("contiguous f32"),
                gh.as_slice::<f32>().expect("contiguous f32"),
                h.as_slice::<f32>().expect("contiguous f32"),
                hd,
                save,
            );
            let saved_len = saved.len();
            (new(out, shape), new(saved, Shape::new([saved_len])))
        }

        fn gru_backward(
            saved: FlexTensor,
            grad: FlexTensor,
            gi_shape: Shape,
        ) -> (FlexTensor, FlexTensor, FlexTensor) {
            let shape = grad.layout().shape().clone();
            let hd = shape[shape.num_dims() - 1];
            let (saved, grad) = (values(saved), values(grad));
            let (d_gi, d_gh, d_h) = backward_rows(
                saved.as_slice::<f32>().expect("contiguous f32"),
                grad.as_slice::<f32>().expect("contiguous f32"),
                hd,
            );
            (
                new(d_gi, gi_shape.clone()),
                new(d_gh, gi_shape),
                new(d_h, shape),
            )
        }
    }

    impl GruGates for Flex {
        fn gru_gates(gi: FlexTensor, gh: FlexTensor, h: FlexTensor) -> FlexTensor {
            Self::gru_forward(gi, gh, h, false).0
        }
    }
}

#[cfg(feature = "ndarray")]
mod ndarray {
    use super::*;
    use burn::backend::NdArray;

    impl GruKernels for NdArray {}

    impl GruGates for NdArray {
        fn gru_gates(
            gi: FloatTensor<Self>,
            gh: FloatTensor<Self>,
            h: FloatTensor<Self>,
        ) -> FloatTensor<Self> {
            Self::gru_forward(gi, gh, h, false).0
        }
    }
}

/// The fused GRU gates as a backend operation (see the module docs).
#[backend_extension(Flex: cfg(feature = "flex"), NdArray: cfg(feature = "ndarray"), Autodiff)]
pub trait GruGates: Backend {
    /// `gi [.., 3H]`, `gh [.., 3H]`, `h [.., H]` → `h' [.., H]`.
    fn gru_gates(
        gi: FloatTensor<Self>,
        gh: FloatTensor<Self>,
        h: FloatTensor<Self>,
    ) -> FloatTensor<Self>;
}

impl<B: GruKernels, C: CheckpointStrategy> GruGates for Autodiff<B, C> {
    fn gru_gates(
        gi: FloatTensor<Self>,
        gh: FloatTensor<Self>,
        h: FloatTensor<Self>,
    ) -> FloatTensor<Self> {
        #[derive(Debug)]
        struct GruGatesBackward;

        impl<B: GruKernels> Backward<B, 3> for GruGatesBackward {
            /// The saved values and `gi`'s shape.
            type State = (FloatTensor<B>, Shape);

            fn backward(
                self,
                ops: Ops<Self::State, 3>,
                grads: &mut Gradients,
                _checkpointer: &mut Checkpointer,
            ) {
                let [node_gi, node_gh, node_h] = ops.parents;
                let grad = grads.consume::<B>(&ops.node);
                let (saved, gi_shape) = ops.state;
                let (d_gi, d_gh, d_h) = B::gru_backward(saved, grad, gi_shape);
                if let Some(node) = node_gi {
                    grads.register::<B>(node.id, d_gi);
                }
                if let Some(node) = node_gh {
                    grads.register::<B>(node.id, d_gh);
                }
                if let Some(node) = node_h {
                    grads.register::<B>(node.id, d_h);
                }
            }
        }

        match GruGatesBackward
            .prepare::<C>([gi.node(), gh.node(), h.node()])
            .compute_bound()
            .stateful()
        {
            OpsKind::Tracked(prep) => {
                let gi_shape = gi.primitive().shape();
                let (out, saved) = B::gru_forward(
                    gi.primitive().clone(),
                    gh.primitive().clone(),
                    h.primitive().clone(),
                    true,
                );
                prep.finish((saved, gi_shape), out)
            }
            OpsKind::UnTracked(prep) => prep.finish(
                B::gru_forward(
                    gi.into_primitive(),
                    gh.into_primitive(),
                    h.into_primitive(),
                    false,
                )
                .0,
            ),
        }
    }
}

/// The GRU gates, fused: `gi [s, rows, 3H]`, `gh [s, rows, 3H]`, `h [s, rows, H]` →
/// `h' [s, rows, H]`, on any device of this build (plain or autodiff).
pub fn gru_gates(gi: Tensor<3>, gh: Tensor<3>, h: Tensor<3>) -> Tensor<3> {
    Tensor::from_dispatch(<Dispatch as GruGates>::gru_gates(
        gi.into_dispatch(),
        gh.into_dispatch(),
        h.into_dispatch(),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::default_device;
    use crate::model::init::Init;
    use crate::model::layers::gru_gates_composed;
    use crate::model::layers::tests::{assert_close, data, random};

    #[test]
    fn exp_is_within_a_few_ulp_of_libm() {
        let mut worst = 0.0f64;
        for i in 0..=200_000 {
            let x = -87.0 + 175.0 * (i as f32) / 200_000.0;
            let (got, want) = (f64::from(exp(x)), f64::from(x).exp());
            worst = worst.max((got - want).abs() / want);
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        // Far outside the gates' clamps it saturates instead of overflowing to NaN.
        assert!(exp(-1000.0) >= 0.0 && exp(-1000.0) < 1e-37);
        assert!(exp(1000.0).is_finite());
    }

    /// Inputs with gates far into saturation as well as near 0.
    fn inputs(dev: &burn::tensor::Device, s: usize, rows: usize, hd: usize) -> [Tensor<3>; 3] {
        let mut init = Init::new(7);
        let spread = |t: Tensor<3>| {
            // Every eighth value ×60: pre-activations past the ±40 / ±80 clamps.
            let [a, b, c] = t.dims();
            let scale: Vec<f32> = (0..a * b * c)
                .map(|i| if i % 8 == 3 { 60.0 } else { 1.0 })
                .collect();
            t * Tensor::from_data(TensorData::new(scale, [a, b, c]), dev)
        };
        [
            spread(random(&mut init, [s, rows, 3 * hd], dev)),
            spread(random(&mut init, [s, rows, 3 * hd], dev)),
            random(&mut init, [s, rows, hd], dev),
        ]
    }

    #[test]
    fn fused_gates_equal_the_composed_ones() {
        let dev = default_device();
        let (s, rows, hd) = (3, 5, 24);
        let [gi, gh, h] = inputs(&dev, s, rows, hd);
        let fused = gru_gates(gi.clone(), gh.clone(), h.clone());
        assert_eq!(fused.dims(), [s, rows, hd]);
        let composed = gru_gates_composed(gi, gh, h, hd);
        assert_close(&data(fused), &data(composed), 2e-6, "h'");
    }

    #[test]
    fn fused_gradients_equal_the_composed_ones() {
        let dev = default_device().autodiff();
        let (s, rows, hd) = (2, 4, 16);
        let [gi, gh, h] = inputs(&dev, s, rows, hd);
        // A weighted sum, so every output's gradient differs.
        let w = random(&mut Init::new(9), [s, rows, hd], &dev);
        let grads = |f: &dyn Fn(Tensor<3>, Tensor<3>, Tensor<3>) -> Tensor<3>| {
            let (gi, gh, h) = (
                gi.clone().require_grad(),
                gh.clone().require_grad(),
                h.clone().require_grad(),
            );
            // h also feeds the loss directly, as the recurrence's next step does.
            let loss = (f(gi.clone(), gh.clone(), h.clone()) * w.clone()).sum()
                + h.clone().sum().mul_scalar(0.5);
            let g = loss.backward();
            [gi.grad(&g), gh.grad(&g), h.grad(&g)].map(|t| data(t.expect("a gradient")))
        };
        let fused = grads(&gru_gates);
        let composed = grads(&|gi, gh, h| gru_gates_composed(gi, gh, h, hd));
        for ((f, c), name) in fused.iter().zip(&composed).zip(["∂gi", "∂gh", "∂h"]) {
            assert!(f.iter().any(|v| *v != 0.0), "{name} is all zero");
            assert_close(f, c, 2e-5, name);
        }
    }

    #[test]
    fn fused_gates_take_non_contiguous_inputs() {
        let dev = default_device();
        let (s, rows, hd) = (2, 3, 8);
        let [gi, gh, h] = inputs(&dev, s, rows, hd);
        // The same values through views whose rows are strided (not contiguous).
        let strided = |t: Tensor<3>| {
            let w = t.dims()[2];
            Tensor::cat(vec![t.clone(), t], 2).narrow(2, w, w)
        };
        let plain = data(gru_gates(gi.clone(), gh.clone(), h.clone()));
        let viewed = data(gru_gates(strided(gi), strided(gh), strided(h)));
        assert_eq!(plain, viewed);
    }
}
