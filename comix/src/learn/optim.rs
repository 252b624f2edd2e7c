//! The optimisers, fused on the host: Adam (thesis §3.2.2, with L2 weight decay) or the
//! release's RMSprop, a **global** L2-norm gradient clip (`torch.nn.utils.clip_grad_norm_`;
//! burn's own clipping is per tensor) and the soft target update θ' ← τθ + (1 − τ)θ'.
//!
//! burn's optimisers run each parameter's step as about a dozen tensor ops (each a pass over
//! memory and an allocation), then the clip and the target blend add their own passes; after
//! the update's two branches join, that serial tail was ≈ 10 % of an update. Here a module's
//! parameters and gradients are host vectors in the module's traversal order
//! ([`host_values`], [`host_grads`]), one loop per parameter does clip scale, decay, moments
//! and step together ([`HostOptimizer::step`]), and [`with_values`] puts the results back as
//! fresh tensors (never in place: acting threads may still hold the old weights).
//!
//! The arithmetic follows burn 0.22's `Adam` / `RmsProp` operation by operation (decay
//! `g + λθ`; `m̂ / (√v̂ + ε)` with burn's folding of the bias corrections), so a step equals
//! burn's to float rounding (tested).

use burn::module::{Module, ModuleMapper, ModuleVisitor, Param};
use burn::optim::GradientsParams;
use burn::tensor::{Tensor, TensorData};

use crate::config::{Optimizer, TrainConfig, WeightDecayMode};
use crate::fast::{AdamConsts, RmsConsts, adam_step, blend_into, rms_step, sum_squares};

/// RMSprop's ε = 1e-8 as PyTorch (Adam's is `train.optim.adam_eps`, by default the same).
const EPSILON: f32 = 1e-8;
/// Adam's β₁ (PyTorch and burn default; β₂ is `train.optim.adam_beta2`, by default their 0.999).
const BETA1: f32 = 0.9;
/// Adam's β₂ where no config sets it (ATOC's optimisers).
const BETA2: f32 = 0.999;
/// RMSprop's smoothing constant α (release).
const RMS_ALPHA: f32 = 0.97;

/// Which update rule.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Rule {
    Adam,
    RmsProp,
}

/// One parameter tensor's optimiser state (empty until its first gradient).
#[derive(Clone, Debug, Default, PartialEq)]
struct Slot {
    /// Steps taken (Adam's bias correction).
    time: u64,
    /// First moment (Adam; empty for RMSprop).
    m: Vec<f32>,
    /// Second moment / running mean square.
    v: Vec<f32>,
}

/// Adam or RMSprop over one module's parameters, state kept per parameter in traversal order.
#[derive(Clone, Debug, PartialEq)]
pub(crate) struct HostOptimizer {
    rule: Rule,
    weight_decay: f32,
    /// Weight decay applied to the weights directly (AdamW, Loshchilov & Hutter 2019):
    /// θ ← θ − lr·λ·θ, outside the moments; `false` = L2 added to the gradient.
    decoupled: bool,
    /// Adam's ε.
    eps: f32,
    /// Adam's β₂: the second moment's memory is ≈ 1 / (1 − β₂) steps.
    b2: f32,
    /// RMSprop's ε ([`EPSILON`] but for IC3Net's 1e-6).
    rms_eps: f32,
    slots: Vec<Slot>,
}

/// The optimiser of the Q networks and of the mixer (one instance each; thesis §3.2.2: Adam
/// with L2 weight decay; `rms_prop`: the release's RMSprop, α 0.97, no momentum).
pub(crate) fn q_optimizer(train: &TrainConfig) -> HostOptimizer {
    HostOptimizer {
        rule: match train.optim.kind {
            Optimizer::Adam => Rule::Adam,
            Optimizer::RmsProp => Rule::RmsProp,
        },
        weight_decay: train.optim.weight_decay,
        decoupled: train.optim.weight_decay_mode == WeightDecayMode::Decoupled,
        eps: train.optim.adam_eps,
        b2: train.optim.adam_beta2,
        rms_eps: EPSILON,
        slots: Vec::new(),
    }
}

/// The Coordinator's own Adam (thesis lr 8e-5; no weight decay, no clipping, as the release;
/// ε = `train.optim.adam_eps`, β₂ = `train.optim.adam_beta2`).
pub(crate) fn coord_optimizer(train: &TrainConfig) -> HostOptimizer {
    HostOptimizer {
        rule: Rule::Adam,
        weight_decay: 0.0,
        decoupled: false,
        eps: train.optim.adam_eps,
        b2: train.optim.adam_beta2,
        rms_eps: EPSILON,
        slots: Vec::new(),
    }
}

/// Plain RMSprop (α 0.97, no momentum, no decay) with ε = `eps`: IC3Net's optimiser as its
/// authors' code sets it (docs/design.md "Baselines").
pub(crate) fn rms_prop(eps: f32) -> HostOptimizer {
    HostOptimizer {
        rule: Rule::RmsProp,
        weight_decay: 0.0,
        decoupled: false,
        eps: 0.0,
        b2: BETA2,
        rms_eps: eps,
        slots: Vec::new(),
    }
}

/// Plain Adam (β 0.9, 0.999; ε 1e-8; no decay): ATOC's two optimisers, the Q side's and the
/// attention unit's (docs/design.md "Baselines").
pub(crate) fn adam() -> HostOptimizer {
    HostOptimizer {
        rule: Rule::Adam,
        weight_decay: 0.0,
        decoupled: false,
        eps: EPSILON,
        b2: BETA2,
        rms_eps: EPSILON,
        slots: Vec::new(),
    }
}

impl HostOptimizer {
    /// One step: `params[k] ← step(params[k], scale · grads[k])` for every parameter with a
    /// gradient (the others and their state stay as they are).
    pub(crate) fn step(
        &mut self,
        lr: f32,
        params: &mut [Vec<f32>],
        grads: &[Option<Vec<f32>>],
        scale: f32,
    ) {
        if self.slots.len() < params.len() {
            self.slots.resize_with(params.len(), Slot::default);
        }
        let (wd, dwd) = match self.decoupled {
            false => (self.weight_decay, 0.0),
            true => (0.0, self.weight_decay),
        };
        for ((p, g), slot) in params.iter_mut().zip(grads).zip(&mut self.slots) {
            let Some(g) = g else { continue };
            if slot.v.len() != p.len() {
                slot.v = vec![0.0; p.len()];
                if self.rule == Rule::Adam {
                    slot.m = vec![0.0; p.len()];
                }
            }
            slot.time += 1;
            match self.rule {
                Rule::Adam => {
                    let (b1, b2) = (BETA1, self.b2);
                    let t = slot.time.min(i32::MAX as u64) as i32;
                    let bc2_sqrt = (1.0 - b2.powi(t)).sqrt();
                    let k = AdamConsts {
                        lr,
                        scale,
                        wd,
                        dwd,
                        b1,
                        b2,
                        factor: bc2_sqrt / (1.0 - b1.powi(t)),
                        eps: self.eps * bc2_sqrt,
                    };
                    adam_step(p, g, &mut slot.m, &mut slot.v, k);
                }
                Rule::RmsProp => {
                    let k = RmsConsts {
                        lr,
                        scale,
                        wd,
                        dwd,
                        alpha: RMS_ALPHA,
                        eps: self.rms_eps,
                    };
                    rms_step(p, g, &mut slot.v, k);
                }
            }
        }
    }

    /// The state as bytes: rule, weight decay, then per slot its step count, length and
    /// moments (little-endian).
    pub(crate) fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::new();
        let word = |out: &mut Vec<u8>, w: u64| out.extend_from_slice(&w.to_le_bytes());
        word(&mut out, self.rule as u64);
        word(&mut out, u64::from(self.weight_decay.to_bits()));
        word(&mut out, self.slots.len() as u64);
        for s in &self.slots {
            word(&mut out, s.time);
            word(&mut out, s.v.len() as u64);
            word(&mut out, s.m.len() as u64);
            for x in s.m.iter().chain(&s.v) {
                out.extend_from_slice(&x.to_le_bytes());
            }
        }
        out
    }

    /// [`Self::to_bytes`] restored into an optimiser configured as `self`, for parameters of
    /// lengths `sizes` (traversal order). Errors name what does not fit.
    pub(crate) fn restored(&self, bytes: &[u8], sizes: &[usize]) -> Result<Self, String> {
        let mut r = Reader { bytes, at: 0 };
        let rule = r.word()?;
        if rule != self.rule as u64 {
            return Err(format!(
                "optimiser rule {rule} in the state, {:?} configured",
                self.rule
            ));
        }
        let wd = f32::from_bits(r.word()? as u32);
        if wd != self.weight_decay {
            return Err(format!(
                "weight decay {wd} in the state, {} configured",
                self.weight_decay
            ));
        }
        let count = r.word()? as usize;
        if count != 0 && count != sizes.len() {
            return Err(format!(
                "{count} parameter states, the module has {} parameters",
                sizes.len()
            ));
        }
        let mut slots = Vec::with_capacity(count);
        for (k, &size) in sizes.iter().enumerate().take(count) {
            let (time, v_len, m_len) = (r.word()?, r.word()? as usize, r.word()? as usize);
            let want_m = if self.rule == Rule::Adam { v_len } else { 0 };
            if (v_len != 0 && v_len != size) || m_len != want_m {
                return Err(format!(
                    "parameter {k}: state of length {v_len} / {m_len}, parameter of {size}"
                ));
            }
            let m = r.floats(m_len)?;
            let v = r.floats(v_len)?;
            slots.push(Slot { time, m, v });
        }
        if r.at != bytes.len() {
            return Err(format!("{} bytes after the last state", bytes.len() - r.at));
        }
        Ok(Self {
            slots,
            ..self.clone()
        })
    }
}

/// Little-endian words and floats off a byte slice, with the offset in errors.
struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, len: usize) -> Result<&[u8], String> {
        let at = self.at;
        let raw = at
            .checked_add(len)
            .and_then(|end| self.bytes.get(at..end))
            .ok_or_else(|| format!("truncated at byte {at}"))?;
        self.at += len;
        Ok(raw)
    }

    fn word(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(
            self.take(8)?.try_into().expect("8 bytes"),
        ))
    }

    fn floats(&mut self, len: usize) -> Result<Vec<f32>, String> {
        let raw = self.take(len.checked_mul(4).ok_or("length overflows")?)?;
        Ok(raw
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes")))
            .collect())
    }
}

/// Soft target update θ' ← τθ + (1 − τ)θ' over parameters in the same traversal order.
pub(crate) fn blend(target: &mut [Vec<f32>], online: &[Vec<f32>], tau: f32) {
    for (t, o) in target.iter_mut().zip(online) {
        blend_into(t, o, tau);
    }
}

/// Global L2 norm of a module's gradients (parameters without one count as zero).
pub(crate) fn global_norm(grads: &[Option<Vec<f32>>]) -> f32 {
    grads
        .iter()
        .flatten()
        .map(|g| sum_squares(g))
        .sum::<f64>()
        .sqrt() as f32
}

/// PyTorch's `clip_grad_norm_` factor for a global norm: `max_norm / (norm + 1e-6)` when that
/// is below 1, else 1.
pub(crate) fn clip_scale(norm: f32, max_norm: f32) -> f32 {
    let factor = max_norm / (norm + 1e-6);
    if factor < 1.0 { factor } else { 1.0 }
}

/// Every float parameter of `module` as a host vector, in traversal order.
pub(crate) fn host_values<M: Module>(module: &M) -> Vec<Vec<f32>> {
    struct Collect(Vec<Vec<f32>>);
    impl ModuleVisitor for Collect {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(host_vec(param.val()));
        }
    }
    let mut c = Collect(Vec::new());
    module.visit(&mut c);
    c.0
}

/// Number of values of every float parameter, in traversal order.
pub(crate) fn param_sizes<M: Module>(module: &M) -> Vec<usize> {
    struct Sizes(Vec<usize>);
    impl ModuleVisitor for Sizes {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.0.push(param.val().shape().num_elements());
        }
    }
    let mut s = Sizes(Vec::new());
    module.visit(&mut s);
    s.0
}

/// `module`'s gradients taken out of `grads`, as host vectors in traversal order (`None`: the
/// parameter got no gradient).
pub(crate) fn host_grads<M: Module>(
    module: &M,
    grads: &mut GradientsParams,
) -> Vec<Option<Vec<f32>>> {
    struct Take<'a> {
        grads: &'a mut GradientsParams,
        out: Vec<Option<Vec<f32>>>,
    }
    impl ModuleVisitor for Take<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            self.out
                .push(self.grads.remove::<D>(param.id).map(host_vec));
        }
    }
    let mut t = Take {
        grads,
        out: Vec::new(),
    };
    module.visit(&mut t);
    t.out
}

/// `module` with its float parameters replaced by `values` (traversal order) as fresh
/// tensors on the same device, ids and `require_grad` kept.
pub(crate) fn with_values<M: Module>(module: M, values: Vec<Vec<f32>>) -> M {
    struct Replace(std::vec::IntoIter<Vec<f32>>);
    impl ModuleMapper for Replace {
        fn map_float<const D: usize>(&mut self, param: Param<Tensor<D>>) -> Param<Tensor<D>> {
            let Some(v) = self.0.next() else {
                return param;
            };
            param.map(|t| {
                let fresh = Tensor::<D>::from_data(TensorData::new(v, t.shape()), &t.device());
                if t.is_require_grad() {
                    fresh.require_grad()
                } else {
                    fresh
                }
            })
        }
    }
    module.map(&mut Replace(values.into_iter()))
}

fn host_vec<const D: usize>(t: Tensor<D>) -> Vec<f32> {
    t.into_data()
        .try_into_vec::<f32>()
        .expect("float parameters are f32")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::OptimConfig;
    use crate::model::{Dense, default_device};
    use burn::optim::decay::WeightDecayConfig;
    use burn::optim::{AdamConfig, RmsPropConfig};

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

    fn two(dev: &burn::tensor::Device) -> Two {
        Two {
            a: dense(vec![1.0, -2.0, 0.5, 3.0], vec![0.1, -0.2], dev),
            b: dense(vec![3.0, -1.5], vec![0.7, 0.0], dev),
        }
    }

    /// A loss whose gradient differs per element and changes with the weights.
    fn loss(m: &Two) -> Tensor<1> {
        let aw = m.a.weight.val();
        (aw.clone() * aw).sum().mul_scalar(0.5)
            + m.a.bias.val().sum().mul_scalar(3.0)
            + m.b.weight.val().sin().sum()
            + (m.b.bias.val() * m.b.bias.val()).sum().mul_scalar(2.0)
    }

    fn burn_ours_after_steps(burn_opt: burn::optim::ModuleOptimizer, mut ours: HostOptimizer) {
        let dev = default_device().autodiff();
        let (mut a, mut b) = (two(&dev), two(&dev));
        let mut burn_opt = burn_opt;
        for step in 0..4 {
            let lr = 0.01 * (step + 1) as f64;
            let ga = GradientsParams::from_grads(loss(&a).backward(), &a);
            a = burn_opt.step(lr, a, ga);
            let mut gb = GradientsParams::from_grads(loss(&b).backward(), &b);
            let g = host_grads(&b, &mut gb);
            let mut p = host_values(&b);
            ours.step(lr as f32, &mut p, &g, 1.0);
            b = with_values(b, p);
        }
        for (x, y) in host_values(&a).iter().zip(&host_values(&b)) {
            for (u, v) in x.iter().zip(y) {
                assert!(
                    (u - v).abs() <= 1e-6 * u.abs().max(1.0),
                    "burn {u} ours {v}"
                );
            }
        }
        // The stepped module still trains: its parameters require gradients.
        assert!(b.a.weight.val().is_require_grad());
        assert!(
            host_values(&a) != host_values(&two(&dev)),
            "the steps moved nothing"
        );
    }

    #[test]
    fn adam_with_weight_decay_equals_burns() {
        let train = TrainConfig {
            optim: OptimConfig {
                kind: Optimizer::Adam,
                weight_decay: 1e-2,
                ..TrainConfig::default().optim
            },
            ..TrainConfig::default()
        };
        let burn_adam = AdamConfig::new()
            .with_epsilon(EPSILON)
            .with_weight_decay(Some(WeightDecayConfig::new(1e-2)))
            .init();
        burn_ours_after_steps(burn_adam, q_optimizer(&train));
        burn_ours_after_steps(
            AdamConfig::new().with_epsilon(EPSILON).init(),
            coord_optimizer(&TrainConfig::default()),
        );
    }

    #[test]
    fn adams_beta2_is_the_configured_one() {
        let train = TrainConfig {
            optim: OptimConfig {
                kind: Optimizer::Adam,
                weight_decay: 0.0,
                adam_beta2: 0.99,
                ..TrainConfig::default().optim
            },
            ..TrainConfig::default()
        };
        let burn_adam = || {
            AdamConfig::new()
                .with_epsilon(EPSILON)
                .with_beta_2(0.99)
                .init()
        };
        burn_ours_after_steps(burn_adam(), q_optimizer(&train));
        burn_ours_after_steps(burn_adam(), coord_optimizer(&train));
        // Gradients of 1, one of 100, then 1 again: 1 000 steps after the burst, β₂ = 0.99 has
        // forgotten it (steps ≈ lr again), β₂ = 0.999 still divides every step by ≈ 2.
        let last_step = |b2: f32| {
            let mut opt = q_optimizer(&TrainConfig {
                optim: OptimConfig {
                    weight_decay: 0.0,
                    adam_beta2: b2,
                    ..TrainConfig::default().optim
                },
                ..TrainConfig::default()
            });
            let mut p = vec![vec![0.0f32]];
            let mut step = |g: f32| {
                let before = p[0][0];
                opt.step(1.0, &mut p, &[Some(vec![g])], 1.0);
                before - p[0][0]
            };
            (0..2000).for_each(|_| {
                step(1.0);
            });
            step(100.0);
            (0..999).for_each(|_| {
                step(1.0);
            });
            step(1.0)
        };
        let (fast, slow) = (last_step(0.99), last_step(0.999));
        assert!(fast > 0.95 && slow < 0.6, "β₂ 0.99: {fast}, 0.999: {slow}");
    }

    #[test]
    fn rmsprop_equals_burns() {
        let train = TrainConfig {
            optim: OptimConfig {
                kind: Optimizer::RmsProp,
                weight_decay: 1e-2,
                ..TrainConfig::default().optim
            },
            ..TrainConfig::default()
        };
        let burn_rms = RmsPropConfig::new()
            .with_alpha(RMS_ALPHA)
            .with_momentum(0.0)
            .with_epsilon(EPSILON)
            .with_weight_decay(Some(WeightDecayConfig::new(1e-2)))
            .init();
        burn_ours_after_steps(burn_rms, q_optimizer(&train));
    }

    #[test]
    fn state_round_trips_and_misfits_are_named() {
        let dev = default_device().autodiff();
        let m = two(&dev);
        let mut opt = q_optimizer(&TrainConfig::default());
        let mut g = GradientsParams::from_grads(loss(&m).backward(), &m);
        let grads = host_grads(&m, &mut g);
        let mut p = host_values(&m);
        opt.step(0.1, &mut p, &grads, 0.5);
        let sizes = param_sizes(&m);
        let bytes = opt.to_bytes();
        let back = q_optimizer(&TrainConfig::default())
            .restored(&bytes, &sizes)
            .unwrap();
        assert_eq!(back, opt);
        // A fresh optimiser's state loads too.
        let fresh = coord_optimizer(&TrainConfig::default());
        assert_eq!(fresh.restored(&fresh.to_bytes(), &sizes).unwrap(), fresh);
        let err = opt.restored(&bytes, &sizes[..3]).unwrap_err();
        assert!(err.contains("parameters"), "{err}");
        assert!(opt.restored(&bytes[..bytes.len() - 1], &sizes).is_err());
        assert!(
            coord_optimizer(&TrainConfig::default())
                .restored(&bytes, &sizes)
                .is_err()
        ); // other weight decay
        let mut wrong = sizes.clone();
        wrong[0] += 1;
        assert!(opt.restored(&bytes, &wrong).unwrap_err().contains("length"));
    }

    #[test]
    fn decoupled_decay_shrinks_the_weights_outside_the_moments() {
        let train = TrainConfig {
            optim: OptimConfig {
                kind: Optimizer::Adam,
                weight_decay: 0.1,
                weight_decay_mode: WeightDecayMode::Decoupled,
                ..TrainConfig::default().optim
            },
            ..TrainConfig::default()
        };
        let mut opt = q_optimizer(&train);
        // A zero gradient: Adam's moments stay 0, so only the decay moves θ: θ(1 − lr·λ).
        let mut p = vec![vec![2.0f32, -4.0]];
        opt.step(0.5, &mut p, &[Some(vec![0.0, 0.0])], 1.0);
        assert_eq!(p[0], vec![2.0 * 0.95, -4.0 * 0.95]);
        // Coupled (L2) decay with the same zero gradient takes a full Adam step of lr instead.
        let mut l2 = q_optimizer(&TrainConfig {
            optim: OptimConfig {
                weight_decay_mode: WeightDecayMode::L2,
                ..train.optim
            },
            ..train
        });
        let mut p = vec![vec![2.0f32, -4.0]];
        l2.step(0.5, &mut p, &[Some(vec![0.0, 0.0])], 1.0);
        assert!(
            (p[0][0] - 1.5).abs() < 1e-5 && (p[0][1] + 3.5).abs() < 1e-5,
            "{p:?}"
        );
    }

    #[test]
    fn adams_epsilon_damps_noise_sized_gradients() {
        let step = |eps: f32| {
            let mut opt = q_optimizer(&TrainConfig {
                optim: OptimConfig {
                    weight_decay: 0.0,
                    adam_eps: eps,
                    ..TrainConfig::default().optim
                },
                ..TrainConfig::default()
            });
            let mut p = vec![vec![0.0f32]];
            opt.step(1.0, &mut p, &[Some(vec![1e-6])], 1.0);
            -p[0][0]
        };
        // ε = 1e-8: a gradient of 1e-6 still moves θ by ≈ lr; ε = 1e-4: by ≈ lr / 101.
        assert!((step(1e-8) - 1.0).abs() < 0.02, "{}", step(1e-8));
        assert!((step(1e-4) - 1.0 / 101.0).abs() < 1e-3, "{}", step(1e-4));
    }

    #[test]
    fn global_clip_scales_every_gradient_by_one_factor() {
        // grads a.w = [3, 3], a.b = 0, b.w = 4: norm √34.
        let grads = vec![Some(vec![3.0, 3.0]), Some(vec![0.0]), Some(vec![4.0]), None];
        let norm = global_norm(&grads);
        assert!((norm - 34f32.sqrt()).abs() < 1e-5);
        assert!((clip_scale(norm, 1.0) - 1.0 / (34f32.sqrt() + 1e-6)).abs() < 1e-7);
        assert_eq!(clip_scale(norm, 10.0), 1.0);
        // The scale enters the step: plain gradient descent through Adam's first step moves
        // every element by lr (|m̂/√v̂| = 1) whatever the scale, so check with RMSprop.
        let mut rms = q_optimizer(&TrainConfig {
            optim: OptimConfig {
                kind: Optimizer::RmsProp,
                weight_decay: 0.0,
                ..TrainConfig::default().optim
            },
            ..TrainConfig::default()
        });
        let mut p = vec![vec![0.0f32, 0.0]];
        rms.step(1.0, &mut p, &[Some(vec![2.0, -2.0])], 0.5);
        // g = 1, v = 0.03 · 1 → step 1 / √0.03.
        let want = 1.0 / (0.03f32.sqrt() + EPSILON);
        assert!((p[0][0] + want).abs() < 1e-5 && (p[0][1] - want).abs() < 1e-5);
    }

    #[test]
    fn soft_update_blends_every_parameter() {
        let mut target = vec![vec![0.0; 4], vec![0.0; 2], vec![1.0; 2], vec![0.0; 2]];
        let online = vec![
            vec![1.0, 2.0, 3.0, 4.0],
            vec![4.0; 2],
            vec![3.0; 2],
            vec![8.0; 2],
        ];
        blend(&mut target, &online, 0.25);
        assert_eq!(
            target,
            vec![
                vec![0.25, 0.5, 0.75, 1.0],
                vec![1.0; 2],
                vec![1.5; 2],
                vec![2.0; 2]
            ]
        );
        // Through the module: values land in the right parameters.
        let dev = default_device();
        let m = with_values(two(&dev), target.clone());
        assert_eq!(host_values(&m), target);
    }

    #[test]
    fn sum_squares_handles_every_length() {
        for len in [0usize, 1, 7, 8, 9, 33] {
            let x: Vec<f32> = (0..len).map(|i| i as f32 - 3.0).collect();
            let want: f64 = x.iter().map(|&v| f64::from(v * v)).sum();
            assert_eq!(sum_squares(&x), want);
        }
    }
}
