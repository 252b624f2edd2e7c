//! Optimiser plumbing burn does not have in the shape we need: the two optimisers of the
//! thesis, a **global** L2-norm gradient clip (`torch.nn.utils.clip_grad_norm_`; burn's own
//! clipping is per tensor) and the soft target update θ' ← τθ + (1 − τ)θ'.

use std::collections::VecDeque;

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::decay::WeightDecayConfig;
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer, RmsPropConfig};
use burn::tensor::Tensor;

use crate::config::{Optimizer, TrainConfig};

/// The optimiser of the Q networks and the mixer (thesis §3.2.2: Adam with L2 weight decay;
/// `rms_prop`: the release's RMSprop, α 0.97, ε 1e-8, no momentum). ε = 1e-8 as PyTorch.
pub(crate) fn q_optimizer(train: &TrainConfig) -> ModuleOptimizer {
    let decay = (train.weight_decay > 0.0).then(|| WeightDecayConfig::new(train.weight_decay));
    match train.optimizer {
        Optimizer::Adam => AdamConfig::new()
            .with_epsilon(1e-8)
            .with_weight_decay(decay)
            .init(),
        Optimizer::RmsProp => RmsPropConfig::new()
            .with_alpha(0.97)
            .with_momentum(0.0)
            .with_epsilon(1e-8)
            .with_weight_decay(decay)
            .init(),
    }
}

/// The Coordinator's own Adam (thesis lr 8e-5; no weight decay, no clipping, as the release).
pub(crate) fn coord_optimizer() -> ModuleOptimizer {
    AdamConfig::new().with_epsilon(1e-8).init()
}

/// Σ‖g‖² over the gradients of `module`'s parameters, as one tensor op list.
struct SquaredNorms<'a> {
    grads: &'a GradientsParams,
    parts: Vec<Tensor<1>>,
}

impl ModuleVisitor for SquaredNorms<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.get::<D>(param.id) {
            self.parts.push(g.square().sum());
        }
    }
}

struct Scale<'a> {
    grads: &'a mut GradientsParams,
    factor: f32,
}

impl ModuleVisitor for Scale<'_> {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        if let Some(g) = self.grads.remove::<D>(param.id) {
            self.grads.register(param.id, g.mul_scalar(self.factor));
        }
    }
}

/// Clip the gradients of `module`'s parameters to global L2 norm `max_norm` (PyTorch's
/// `clip_grad_norm_`: scale by `max_norm / (norm + 1e-6)` when that is < 1). Returns the
/// gradients and the norm *before* clipping.
pub(crate) fn clip_global_norm<M: Module>(
    module: &M,
    mut grads: GradientsParams,
    max_norm: f32,
) -> (GradientsParams, f32) {
    let mut sq = SquaredNorms {
        grads: &grads,
        parts: Vec::new(),
    };
    module.visit(&mut sq);
    if sq.parts.is_empty() {
        return (grads, 0.0);
    }
    let norm = Tensor::cat(sq.parts, 0).sum().sqrt().into_scalar::<f32>();
    let factor = max_norm / (norm + 1e-6);
    if factor < 1.0 {
        module.visit(&mut Scale {
            grads: &mut grads,
            factor,
        });
    }
    (grads, norm)
}

/// Every float parameter of a module, flattened, in traversal order.
struct Collect {
    values: VecDeque<Tensor<1>>,
}

impl ModuleVisitor for Collect {
    fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
        let v = param.val();
        let len = v.shape().num_elements();
        self.values.push_back(v.reshape([len]));
    }
}

struct Blend {
    values: VecDeque<Tensor<1>>,
    tau: f32,
}

impl ModuleMapper for Blend {
    fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
        match self.values.pop_front() {
            Some(src) => {
                let tau = self.tau;
                param.map(|t| {
                    let dims = t.dims();
                    t.mul_scalar(1.0 - tau) + src.reshape(dims).mul_scalar(tau)
                })
            }
            None => param,
        }
    }
}

/// θ' ← τ θ + (1 − τ) θ' for two modules of the same structure (`online` on the target's
/// device, e.g. a `valid()` snapshot).
pub(crate) fn soft_update<M: Module>(target: M, online: &M, tau: f32) -> M {
    let mut collect = Collect {
        values: VecDeque::new(),
    };
    online.visit(&mut collect);
    target.map(&mut Blend {
        values: collect.values,
        tau,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Dense, default_device};
    use burn::tensor::TensorData;

    #[derive(Module, Debug)]
    struct Two {
        a: Dense,
        b: Dense,
    }

    fn dense(w: Vec<f32>, b: Vec<f32>, dev: &burn::tensor::Device) -> Dense {
        let (i, o) = (w.len() / b.len(), b.len());
        Dense {
            weight: Param::from_data(TensorData::new(w, [i, o]), dev),
            bias: Param::from_data(TensorData::new(b, [1, o]), dev),
        }
    }

    #[test]
    fn global_clip_scales_every_gradient_by_one_factor() {
        let dev = default_device().autodiff();
        let m = Two {
            a: dense(vec![1.0, 2.0], vec![0.0], &dev),
            b: dense(vec![3.0], vec![0.0], &dev),
        };
        // loss = 3·Σ a.w + 4·b.w → grads a.w = [3, 3], a.b = 0, b.w = 4, b.b = 0: norm √34.
        let loss = m.a.weight.val().sum().mul_scalar(3.0) + m.b.weight.val().sum().mul_scalar(4.0);
        let grads = GradientsParams::from_grads(loss.backward(), &m);
        let (g, norm) = clip_global_norm(&m, grads, 1.0);
        assert!((norm - 34f32.sqrt()).abs() < 1e-5);
        let ga: Vec<f32> = g
            .get::<2>(m.a.weight.id)
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        let gb: Vec<f32> = g
            .get::<2>(m.b.weight.id)
            .unwrap()
            .into_data()
            .try_into_vec()
            .unwrap();
        let f = 1.0 / (34f32.sqrt() + 1e-6);
        assert!((ga[0] - 3.0 * f).abs() < 1e-6 && (gb[0] - 4.0 * f).abs() < 1e-6);
        // Below the limit nothing changes.
        let loss = m.a.weight.val().sum();
        let (g, norm) =
            clip_global_norm(&m, GradientsParams::from_grads(loss.backward(), &m), 10.0);
        assert!((norm - 2f32.sqrt()).abs() < 1e-6);
        assert_eq!(
            g.get::<2>(m.a.weight.id)
                .unwrap()
                .into_data()
                .try_into_vec::<f32>()
                .unwrap(),
            vec![1.0, 1.0]
        );
    }

    #[test]
    fn soft_update_blends_every_parameter() {
        let dev = default_device();
        let online = Two {
            a: dense(vec![1.0, 2.0], vec![4.0], &dev),
            b: dense(vec![3.0], vec![8.0], &dev),
        };
        let target = Two {
            a: dense(vec![0.0, 0.0], vec![0.0], &dev),
            b: dense(vec![1.0], vec![0.0], &dev),
        };
        let t = soft_update(target, &online, 0.25);
        let v = |p: &Param<Tensor<2>>| p.val().into_data().try_into_vec::<f32>().unwrap();
        assert_eq!(v(&t.a.weight), vec![0.25, 0.5]);
        assert_eq!(v(&t.a.bias), vec![1.0]);
        assert_eq!(v(&t.b.weight), vec![1.5]);
        assert_eq!(v(&t.b.bias), vec![2.0]);
    }
}
