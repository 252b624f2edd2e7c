//! [`Learner::update`]: one QMIX + Coordinator update on a replayed batch (docs/design.md "The update").

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::store::ModuleRecord;
use burn::tensor::activation::{log_sigmoid, relu, sigmoid};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use std::sync::mpsc::{Receiver, SyncSender};

use burn::tensor::{Bytes, Device, Int, Tensor, TensorData};

use super::batch::{Inputs, greedy_steps, n_step_targets};
use super::diagnostics::{action_gaps, weight_norms};
use super::optim::{
    HostOptimizer, blend, coord_optimizer, global_norm, host_grads, host_values, param_sizes,
    q_optimizer, with_values,
};
use super::profile::{Part, update_costs};
use crate::Error;
use crate::config::{
    Config, CoordLoss, CoordObjective, EmaFor, TargetMasks, TargetUpdate, TdLoss, TrainConfig,
};
use crate::env::EnvInfo;
use crate::fast::serial;
use crate::model::{
    self, CoMixNet, Coordinator, Mixer, NetDims, QNet, SeqTape, default_device, plans,
};
use crate::replay::Batch;

/// Salt that separates the mixer's init stream from the agent network's.
const MIXER_SEED_SALT: u64 = 0x6d69_7865_725f_7365;
/// Salt of the counterfactual masks' stream (`train.coord.mask_flip`).
const MASK_SEED_SALT: u64 = 0x6d61_736b_5f66_6c69;
const STATE_MAGIC: &[u8; 4] = b"CMXL";
/// 3: the optimiser states are this crate's host optimisers' (2 held burn's).
const STATE_VERSION: u32 = 3;

/// What one update measured.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// λ_q · mean over loss-carrying steps of ℓ(Q_tot − y).
    pub td_loss: f32,
    /// Coordinator loss L_C (0 without comm).
    pub coord_loss: f32,
    /// Mean Q_tot over loss-carrying steps.
    pub q_tot_mean: f32,
    /// Mean TD target y.
    pub target_mean: f32,
    /// Global L2 norm of the Q-network and mixer gradients together, before clipping.
    pub grad_norm: f32,
    /// Listened pairs / alive pairs (stored masks).
    pub coord_rate: f32,
    /// Pairs whose flip would not raise the weighted value / alive pairs (thesis Fig. 4.6).
    pub good_ratio: f32,
    /// Mean ‖Q_self_i‖₂ over alive agents of loss-carrying steps.
    pub q_self_norm: f32,
    /// Mean ‖Q_i − Q_self_i‖₂ (the coordinated part).
    pub q_coord_norm: f32,
    /// Global L2 norm of the Coordinator's gradient (not clipped).
    pub coord_grad_norm: f32,
    /// Mean number of rewards the TD targets sum (1 for one-step targets; below `n_step`
    /// near a chunk's end, an episode's end and, with `n_step_cut`, an explored step).
    pub n_step_len: f32,
    /// Greedy action gap: Q_i of the best minus the second-best action, mean over alive
    /// agents of loss-carrying steps (a gap near 0 is a policy about to flip).
    pub action_gap: f32,
    /// The 5th percentile of that gap.
    pub action_gap_p5: f32,
    /// Mean over alive agents of loss-carrying steps of the mixer's gain ∂Q_tot/∂q_i: every
    /// agent network's TD gradient is scaled by it (0: the agents learn nothing from L_TD).
    pub mixer_gain: f32,
    /// Share of the mixer's hidden units z = ReLU(qᵀW1 + b1) that are active, over those steps.
    pub mixer_active: f32,
    /// Global L2 norm of the agent network's TD gradient alone (before clipping).
    pub grad_norm_q: f32,
    /// … and of the mixer's.
    pub grad_norm_mixer: f32,
    /// Mean entropy (nats) of the Coordinator's listen/ignore decision over the pairs of L_C
    /// (ln 2 = undecided, 0 = saturated; 0 without comm).
    pub coord_entropy: f32,
    /// λ_ind · the auxiliary per-agent TD loss (`train.td.individual`; 0 when off).
    pub individual_loss: f32,
    /// False when a loss or a gradient was not finite: then no optimiser stepped and the
    /// targets did not move (the weights are exactly as before), and the update is only counted.
    pub applied: bool,
}

/// The learner: online CoMix network and mixer (autodiff), their targets (plain device),
/// two optimisers over disjoint parameter sets, and the update counter.
pub struct Learner {
    pub(super) dims: NetDims,
    pub(super) train: TrainConfig,
    /// Plain device of the targets and every no-gradient computation.
    pub(super) plain: Device,
    pub(super) online: CoMixNet,
    pub(super) mixer: Mixer,
    pub(super) target_q: QNet,
    pub(super) target_mixer: Mixer,
    /// Adam (or RMSprop) over the Q networks, and the same over the mixer.
    pub(super) opt_q: HostOptimizer,
    pub(super) opt_m: HostOptimizer,
    /// Adam over the Coordinator.
    pub(super) opt_c: HostOptimizer,
    pub(super) updates: u64,
    /// ‖Δθ‖ of each module in the last update that measured it (every `log_every`-th).
    pub(super) step_norms: Vec<(&'static str, f32)>,
    /// Polyak average of the online agent network (plain device; `train.optim.ema_tau > 0`): what
    /// acting, evaluation and the published weights use instead of the online weights.
    pub(super) ema: Option<CoMixNet>,
    /// The run's seed: with the update counter it draws the counterfactual masks, so a
    /// resumed run draws what an uninterrupted one would.
    pub(super) seed: u64,
    /// Where the no-gradient passes run ([`SidePlace::for_costs`]).
    pub(super) side_place: SidePlace,
}

impl Learner {
    /// Networks initialised from `cfg.seed` (the online agent network equals
    /// `Policy::new(&cfg.agent, info, cfg.seed)`).
    pub fn new(cfg: &Config, info: &EnvInfo) -> Self {
        let dims = NetDims::new(&cfg.agent, info);
        let plain = default_device();
        let device = plain.clone().autodiff();
        let online = CoMixNet::new(dims, cfg.seed, &device);
        let mixer = Mixer::new(
            &dims,
            cfg.agent.mixer_act,
            cfg.agent.mixer_skip,
            cfg.seed ^ MIXER_SEED_SALT,
            &device,
        );
        Self {
            ema: (cfg.train.optim.ema_tau > 0.0).then(|| online.valid()),
            dims,
            train: cfg.train.clone(),
            target_q: online.q.valid(),
            target_mixer: mixer.valid(),
            plain,
            online,
            mixer,
            opt_q: q_optimizer(&cfg.train),
            opt_m: q_optimizer(&cfg.train),
            opt_c: coord_optimizer(&cfg.train),
            updates: 0,
            step_norms: Vec::new(),
            seed: cfg.seed,
            side_place: SidePlace::for_costs(&update_costs(&dims, &cfg.train)),
        }
    }

    /// Whether an update's no-gradient passes run on a third thread (true) or on the Q
    /// branch's after its online pass (false); chosen from the counted costs (`SidePlace`).
    pub fn side_passes_apart(&self) -> bool {
        self.side_place == SidePlace::OwnThread
    }

    /// The network sizes this learner trains.
    pub fn dims(&self) -> NetDims {
        self.dims
    }

    /// Updates done so far.
    pub fn updates(&self) -> u64 {
        self.updates
    }

    /// L2 norm of each module's weights now: feature extractor `fe`, `gru` (with its
    /// LayerNorm), the `q_self` head, `intents`, the `combine` part (GRU2 and head, or the
    /// gate), the Coordinator `coord` and the `mixer` (diagnostics; a module decaying towards 0
    /// or growing without bound shows here).
    pub fn weight_norms(&self) -> Vec<(&'static str, f32)> {
        weight_norms(&self.online, &self.mixer)
    }

    /// ‖Δθ‖ of each module (the names of [`Self::weight_norms`]) in the last update whose
    /// count was a multiple of `train.log_every`; empty before the first.
    pub fn step_norms(&self) -> &[(&'static str, f32)] {
        &self.step_norms
    }

    /// Learning-rate multiplier at the current update: 1 until `train.optim.lr_decay_start` of the
    /// planned updates (`env_steps × replay.ratio`), then linearly to `lr_final_frac` at the
    /// last planned update, then flat.
    pub fn lr_scale(&self) -> f64 {
        let t = &self.train.optim;
        linear_fall(self.progress(), t.lr_decay_start, 1.0, t.lr_final_frac)
    }

    /// The Coordinator's multiplier on top of [`Self::lr_scale`]: 1 until
    /// `train.coord.lr_decay_start` of the planned updates, then linearly to `lr_final_frac`
    /// at `lr_decay_end`, then flat.
    pub fn coord_lr_scale(&self) -> f64 {
        let t = &self.train.coord;
        linear_fall(
            self.progress(),
            t.lr_decay_start,
            t.lr_decay_end,
            t.lr_final_frac,
        )
    }

    /// Updates done over the planned updates (`env_steps × replay.ratio`).
    fn progress(&self) -> f64 {
        let planned = (self.train.env_steps as f64 * self.train.replay.ratio).max(1.0);
        self.updates as f64 / planned
    }

    /// The delivered agent network on the plain device, sharing the learner's weight buffers (no
    /// copy): what evaluation, checkpoints and `best/` use. The online weights, or their Polyak
    /// average with `train.optim.ema_tau > 0`.
    pub fn online_net(&self) -> CoMixNet {
        match &self.ema {
            Some(ema) => ema.clone(),
            None => self.online.valid(),
        }
    }

    /// The delivered network's weights ([`Self::online_net`]), loadable by
    /// `Policy::from_bytes`: what checkpoints' `policy.bin` and `best/` carry.
    pub fn policy_bytes(&self) -> Result<Vec<u8>, Error> {
        model::encode_net(self.ema.as_ref().unwrap_or(&self.online))
    }

    /// The Polyak average also acts (`train.optim.ema_for = "acting"`).
    fn ema_acts(&self) -> bool {
        self.train.optim.ema_for == EmaFor::Acting
    }

    /// The network the envs act with (the in-process acting policy): [`Self::online_net`], except
    /// with `train.optim.ema_for = "evaluation"`, where acting keeps the online weights.
    pub fn acting_net(&self) -> CoMixNet {
        match &self.ema {
            Some(ema) if self.ema_acts() => ema.clone(),
            _ => self.online.valid(),
        }
    }

    /// The acting network's weights ([`Self::acting_net`]): what the weights broadcast carries.
    pub fn acting_bytes(&self) -> Result<Vec<u8>, Error> {
        match &self.ema {
            Some(ema) if self.ema_acts() => model::encode_net(ema),
            _ => model::encode_net(&self.online),
        }
    }

    /// Acting and evaluation use different weights (an average for evaluation only).
    pub fn acts_apart(&self) -> bool {
        self.ema.is_some() && !self.ema_acts()
    }

    /// One update on `batch` (docs/design.md, "The update"; thesis §3.2, eq. 3.7–3.8). Steps:
    /// 1. online unroll over the stored chunk from `hidden0`, with the stored messages and
    ///    masks (`online_unroll`, `online_q_tot`);
    /// 2. the Coordinator over the stored messages (with gradient; on the first `train.coord.batch`
    ///    chunks), for L_C (`coord_branch`, gains from `lc_gains`);
    /// 3. TD targets from the target network's own unroll (fresh messages, argmax Coordinator)
    ///    (`td_targets`);
    /// 4. losses and one backward per branch (`td_loss`, `q_backward`), then
    ///    clipped steps of both optimisers and the target update (`apply_steps`,
    ///    `update_targets`).
    ///
    /// Which thread runs which step is in `schedule.rs` (`gradients`).
    pub fn update(&mut self, batch: &Batch) -> Result<UpdateStats, Error> {
        let mut inp = Inputs::new(
            batch,
            &self.dims,
            self.train.replay.burn_in,
            self.train.td.bootstrap_truncation,
            &self.plain,
        )?;
        if self.train.coord.mask_flip > 0.0 && self.dims.comm {
            inp.listen = self.counterfactual_masks(&inp);
        }
        // L_C runs on the first k chunks of the batch.
        let k = match self.train.coord.batch {
            0 => inp.b,
            x => x.min(inp.b),
        };
        let grads = self.gradients(&inp, k)?;
        self.updates += 1;
        let stats = self.update_stats(&grads, &inp);
        // A non-finite loss or gradient (an overflow, or NaN in the batch) would poison the
        // weights and both Adam states for good: skip the step instead.
        if !grads.finite() {
            return Ok(UpdateStats {
                applied: false,
                ..stats
            });
        }
        self.apply_steps(grads);
        self.update_targets();
        Ok(stats)
    }

    /// Counterfactual masks (`train.coord.mask_flip` = p; docs/design.md "Counterfactual
    /// masks"): each present pair's stored decision flipped with probability p, drawn from the
    /// run's seed and the update counter. `[n, C·B, n]`; absent pairs keep their stored value.
    pub(super) fn counterfactual_masks(&self, inp: &Inputs) -> Tensor<3> {
        let [n, rows, _] = inp.listen.dims();
        let p = self.train.coord.mask_flip as f32;
        let stream = self.updates.wrapping_mul(0x9e37_79b9_7f4a_7c15);
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(self.seed ^ MASK_SEED_SALT ^ stream);
        let flips: Vec<f32> = (0..n * rows * n)
            .map(|_| f32::from(u8::from(rng.random::<f32>() < p)))
            .collect();
        let flip = Tensor::<3>::from_data(TensorData::new(flips, [n, rows, n]), &self.plain)
            * inp.present.clone().narrow(1, 0, rows);
        let listen = inp.listen.clone();
        // l XOR f = l + f − 2·l·f
        listen.clone() + flip.clone() - listen * flip.mul_scalar(2.0)
    }

    /// Step 1: the online unroll (gradient) from the stored chunk-start state, with the
    /// stored messages and masks: the intents of the peers listened to when acting.
    pub(super) fn online_unroll(&self, inp: &Inputs) -> OnlineUnroll {
        let (b, c) = (inp.b, inp.c);
        let q_net = &self.online.q;
        // x_t = FE(o_t) for every step at once. // [n, (C+1)·B, h]
        let x_all = q_net.features(inp.obs.clone());
        // h'_t = GRU_i(x_t, h_{t−1}) from the stored chunk-start state. // [n, R, h], [n, B, h]
        let (h_seq, h_t) = q_net.unroll(x_all.clone().narrow(1, 0, c * b), inp.h0.clone(), b);
        let q_self = q_net.q_self(h_seq.clone()); // [n, R, A]
        // E_i's first layer for every sender; its last runs after the mean. // [g, R, n, h]
        let intents = q_net.intents.as_ref().map(|e| e.hidden(inp.table.clone()));
        let (q, q_coord) = match (&intents, &q_net.intents) {
            (Some(u), Some(e)) => {
                let (mean, any) = e.listened(u.clone(), inp.listen.clone());
                let comb = q_net.combine(q_self.clone(), h_seq.clone(), mean, any);
                (comb.q, comb.q_coord)
            }
            _ => (q_self.clone(), q_self.zeros_like()),
        };
        OnlineUnroll {
            x_all,
            h_last: h_t,
            h_seq,
            q_self,
            intents,
            q,
            q_coord,
        }
    }

    /// Q_tot(s_t, a_t) of the online mixer over the chosen Q_i(a_i), 0 where agent i is not
    /// alive (thesis eq. 3.7). // `[R]`
    pub(super) fn online_q_tot(&self, inp: &Inputs, un: &OnlineUnroll) -> Tensor<1> {
        let (n, rows) = (self.dims.n_agents, inp.c * inp.b);
        let alive_now = inp.alive.clone().narrow(1, 0, rows).reshape([n, rows]);
        let chosen_q =
            un.q.clone()
                .gather(2, inp.actions.clone())
                .reshape([n, rows])
                * alive_now; // [n, R]
        self.mixer.forward(
            chosen_q.swap_dims(0, 1),
            inp.states.clone().narrow(0, 0, rows),
        )
    }

    /// Step 3: TD targets y_t = Σ_{k<m} γ^k r_{t+k} + γ^m (1 − terminated) Q'_tot(s_{t+m})
    /// (`[R]`), the mean number of rewards they sum, and the per-agent targets' parts.
    /// `hc_end` is the Coordinator's state after step C−1 (double Q), `target` the side
    /// passes' target network values (finished here with step C's masks when they are the
    /// stored ones, `train.td.target_masks`).
    pub(super) fn td_targets(
        &self,
        inp: &Inputs,
        un: &OnlineUnroll,
        online_plain: &CoMixNet,
        hc_end: Option<Tensor<3>>,
        target: TargetPass,
    ) -> Result<(Tensor<1>, f32, IndividualTargets), Error> {
        let (n, b, c) = (self.dims.n_agents, inp.b, inp.c);
        let rows = c * b;
        let alive_next = inp.alive.clone().narrow(1, b, rows); // [n, R, 1]
        let (online_next_action, heard_c) = match self.train.td.double_q {
            true => {
                let (a_star, heard_c) = self.online_next_action(inp, un, online_plain, hc_end);
                (Some(a_star), heard_c)
            }
            false => (None, None),
        };
        let target_q_all = target.finish(&self.target_q, inp, heard_c)?; // [n, kept, A]
        // With advantage learning the target unroll also kept step 0: split off steps 0..C−1.
        let (target_q_now, target_q_next) = if self.train.td.advantage_alpha > 0.0 {
            (
                Some(target_q_all.clone().narrow(1, 0, rows)),
                target_q_all.narrow(1, b, rows),
            )
        } else {
            (None, target_q_all)
        };
        // Watkins's cut: greedy[(t+1)·B + j] = 1 when every agent alive at step t+1 took
        // the online argmax there (a_star row t·B + j is step t+1's). // [R]
        let greedy = match (
            &online_next_action,
            self.train.td.n_step_cut && self.train.td.n_step > 1,
        ) {
            (Some(a_star), true) => Some(greedy_steps(
                &host_ints(a_star.clone())?,
                &inp.host_actions,
                &inp.host_alive,
                (n, c, b),
            )),
            _ => None,
        };
        let target_chosen = match online_next_action {
            Some(a_star) => target_q_next.gather(2, a_star),
            None => target_q_next.max_dim(2),
        }
        .reshape([n, rows])
            * alive_next.reshape([n, rows]); // [n, R]
        let states_next = inp.states.clone().narrow(0, b, rows); // [R, S]
        let target_q_tot = self
            .target_mixer
            .forward(target_chosen.clone().swap_dims(0, 1), states_next); // [R]
        // n-step sums on the host ([R] values).
        let boot: Vec<f32> = target_q_tot
            .into_data()
            .try_into_vec::<f32>()
            .map_err(|e| Error::Shape {
                what: "target Q_tot".into(),
                message: format!("{e:?}"),
            })?;
        let (mut y, n_step_len) = n_step_targets(
            &inp.host_reward,
            &inp.host_not_terminal,
            &inp.host_valid,
            &boot,
            greedy.as_deref(),
            (c, b),
            (self.train.td.gamma, self.train.td.n_step),
        );
        // The per-agent targets' reward part: r_i, less α·(Q'_i(τ_t, a*_i) − Q'_i(τ_t, a_t,i))
        // with advantage learning (the same operator on each agent's own values).
        let reward = inp.agent_reward.clone();
        let reward = match target_q_now {
            Some(q_now) => {
                let agent_gap = self.advantage_correction(inp, q_now, &mut y);
                reward - agent_gap.mul_scalar(self.train.td.advantage_alpha)
            }
            None => reward,
        };
        let y = Tensor::<1>::from_data(TensorData::new(y, [rows]), &inp.team_reward.device());
        let individual = IndividualTargets {
            reward,
            boot: target_chosen,
        };
        Ok((y, n_step_len, individual))
    }

    /// Double Q: the action the online net prefers at t+1. Steps 1..C−1 come from the unroll
    /// (stored masks); step C needs one more online step with a fresh argmax Coordinator from
    /// its state `hc_end`. Returns `[n, R, 1]` and step C's messages and decisions
    /// (`[B, n, P]`, `[n, B, n]`; `None` without comm).
    fn online_next_action(
        &self,
        inp: &Inputs,
        un: &OnlineUnroll,
        online_plain: &CoMixNet,
        hc_end: Option<Tensor<3>>,
    ) -> (Tensor<3, Int>, Option<Heard>) {
        let (b, c) = (inp.b, inp.c);
        let rows = c * b;
        let alive_next = inp.alive.clone().narrow(1, b, rows);
        let present_next = inp.present.clone().narrow(1, b, rows);
        let x_c = un.x_all.clone().narrow(1, c * b, b).without_autodiff();
        let Greedy { q: q_c, heard } = greedy_unroll(
            &online_plain.q,
            online_plain.coord.as_ref(),
            x_c,
            un.h_last.clone().without_autodiff(),
            hc_end,
            alive_next.narrow(1, (c - 1) * b, b),
            present_next.narrow(1, (c - 1) * b, b),
            b,
            0,
        ); // [n, B, A]
        let q_online_next = if c > 1 {
            Tensor::cat(
                vec![
                    un.q.clone().without_autodiff().narrow(1, b, (c - 1) * b),
                    q_c,
                ],
                1,
            )
        } else {
            q_c
        }; // [n, R, A]
        (q_online_next.argmax(2), heard)
    }

    /// Advantage learning (Baird 1999; Bellemare et al. 2016, "Increasing the action gap"):
    /// y ← y − α (Q'_tot(s_t, a*) − Q'_tot(s_t, a_t)), a* the target's greedy joint action,
    /// from the target's Q at steps 0..C−1 (`q_now [n, R, A]`). It keeps the greedy policy and
    /// widens the gap of every other action by 1/(1 − α) (docs/design.md, "Action gap").
    /// Returns each agent's own gap Q'_i(τ_t, a*_i) − Q'_i(τ_t, a_t,i) (`[n, R]`, 0 where i is
    /// not alive), for the per-agent targets.
    fn advantage_correction(&self, inp: &Inputs, q_now: Tensor<3>, y: &mut [f32]) -> Tensor<2> {
        let (n, rows) = (self.dims.n_agents, inp.c * inp.b);
        let alive_t = inp.alive.clone().narrow(1, 0, rows).reshape([n, rows]);
        let chosen = q_now
            .clone()
            .gather(2, inp.actions.clone())
            .reshape([n, rows])
            * alive_t.clone();
        let best = q_now.max_dim(2).reshape([n, rows]) * alive_t;
        let s_now = inp.states.clone().narrow(0, 0, rows);
        let gap = self
            .target_mixer
            .forward(best.clone().swap_dims(0, 1), s_now.clone())
            - self
                .target_mixer
                .forward(chosen.clone().swap_dims(0, 1), s_now); // [R]
        let gap = model::to_vec(gap);
        let alpha = self.train.td.advantage_alpha;
        for (y, g) in y.iter_mut().zip(&gap) {
            *y -= alpha * g;
        }
        best - chosen
    }

    /// Step 4a: the TD loss (thesis eq. 3.7), λ_q · the mean of ℓ(Q_tot − y) over the
    /// loss-carrying steps; a step with Q_tot > y weighs `td.optimistic_weight` (docs/design.md
    /// "Optimistic weighting").
    pub(super) fn td_loss(&self, inp: &Inputs, q_tot: Tensor<1>, y: Tensor<1>) -> Tensor<1> {
        let td = q_tot - y;
        let w = self.train.td.optimistic_weight;
        let mask = if w < 1.0 {
            // 1 − (1 − w)·[Q_tot > y], a constant of the step (no gradient through the test).
            let over = td.clone().greater_elem(0.0).float();
            inp.step_mask.clone() * (over.mul_scalar(w - 1.0) + 1.0)
        } else {
            inp.step_mask.clone()
        };
        let err = elementwise_loss(td, self.train.td.loss, self.train.td.huber_delta);
        (err * mask)
            .sum()
            .mul_scalar(self.train.td.lambda_q / inp.mask_sum)
    }

    /// The Q branch's loss: the TD loss plus, with `train.td.individual` > 0, the per-agent
    /// one, whose value comes back beside it (0 when off).
    pub(super) fn q_loss(
        &self,
        inp: &Inputs,
        un: &OnlineUnroll,
        td_loss: Tensor<1>,
        targets: IndividualTargets,
    ) -> (Tensor<1>, f32) {
        if self.train.td.individual > 0.0 {
            let ind = self.individual_loss(inp, un, targets);
            let value = model::to_vec(ind.clone().without_autodiff())[0];
            (td_loss + ind, value)
        } else {
            (td_loss, 0.0)
        }
    }

    /// Step 4a′: the auxiliary per-agent TD loss (`train.td.individual` = λ; docs/design.md
    /// "Individual utilities"), from the online unroll's chosen Q_i(τ_t, a_t,i) and step 3's
    /// per-agent targets.
    pub(super) fn individual_loss(
        &self,
        inp: &Inputs,
        un: &OnlineUnroll,
        targets: IndividualTargets,
    ) -> Tensor<1> {
        let (n, rows) = (self.dims.n_agents, inp.c * inp.b);
        let chosen =
            un.q.clone()
                .gather(2, inp.actions.clone())
                .reshape([n, rows]); // [n, R]
        // Alive agents at the loss-carrying steps. // [n, R]
        let weight = inp.alive.clone().narrow(1, 0, rows).reshape([n, rows])
            * inp.step_mask.clone().reshape([1, rows]);
        individual_td(
            chosen,
            targets.boot,
            targets.reward,
            Tensor::from_data(
                TensorData::new(inp.host_not_terminal.clone(), [rows]),
                &inp.team_reward.device(),
            ),
            weight,
            self.train.td.gamma,
            (self.train.td.loss, self.train.td.huber_delta),
        )
        .mul_scalar(self.train.td.individual)
    }

    /// Statistics of the Q branch in one download: `[TD loss, mean Q_tot, mean y, ‖Q_self‖,
    /// ‖Q − Q_self‖, alive pairs of L_C]`, then Q `[n·R·A]` and the counted (agent, row)
    /// flags `[n·R]` for the action gap, then `[mean ∂Q_tot/∂q_i, share of active mixer units]`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn q_stats(
        &self,
        inp: &Inputs,
        un: &OnlineUnroll,
        td_loss: &Tensor<1>,
        q_tot: Tensor<1>,
        y: Tensor<1>,
        present_now: &Tensor<3>,
        k: usize,
    ) -> Vec<f32> {
        let (n, rows) = (self.dims.n_agents, inp.c * inp.b);
        let alive_now = inp.alive.clone().narrow(1, 0, rows).reshape([n, rows]);
        let valid_agent =
            alive_now.clone().reshape([n, rows, 1]) * inp.step_mask.clone().reshape([1, rows, 1]); // [n, R, 1]
        let agent_count = valid_agent.clone().sum().clamp_min(1.0);
        let norm_of = |t: Tensor<3>| {
            (t.square().sum_dim(2).sqrt() * valid_agent.clone()).sum() / agent_count.clone()
        };
        let masked_mean = |t: Tensor<1>| (t * inp.step_mask.clone()).sum().div_scalar(inp.mask_sum);
        // The mixer's gain ∂Q_tot/∂q_i at the chosen values, and its active hidden units.
        let chosen =
            un.q.clone()
                .without_autodiff()
                .gather(2, inp.actions.clone())
                .reshape([n, rows])
                * alive_now.clone(); // [n, R]
        let (gain, active) = self.mixer.agent_gain(
            chosen.swap_dims(0, 1),
            inp.states.clone().narrow(0, 0, rows),
        );
        let gain = gain
            .without_autodiff()
            .swap_dims(0, 1)
            .reshape([n, rows, 1]); // [n, R, 1]
        model::to_vec(Tensor::cat(
            vec![
                td_loss.clone().without_autodiff(),
                masked_mean(q_tot.without_autodiff()),
                masked_mean(y),
                norm_of(un.q_self.clone().without_autodiff()),
                norm_of(un.q_coord.clone().without_autodiff()),
                // Σ pair_mask over chunks 0..k: the rates' denominator (also without comm).
                coord_pairs(inp, present_now, k).sum(),
                un.q.clone()
                    .without_autodiff()
                    .reshape([n * rows * self.dims.n_actions]),
                valid_agent.clone().reshape([n * rows]),
                (gain * valid_agent).sum() / agent_count,
                masked_mean(active.without_autodiff()),
            ],
            0,
        ))
    }

    /// Step 4c: the Q branch's backward; host gradients of the agent network and of the
    /// mixer, with their global norms (each clipped separately, docs/design.md "The update").
    pub(super) fn q_backward(&self, td_loss: Tensor<1>) -> QGrads {
        let mut g = td_loss.backward();
        let g_q = host_grads(
            &self.online.q,
            &mut GradientsParams::from_module(&mut g, &self.online.q),
        );
        let g_m = host_grads(
            &self.mixer,
            &mut GradientsParams::from_module(&mut g, &self.mixer),
        );
        QGrads {
            norm_q: global_norm(&g_q),
            norm_m: global_norm(&g_m),
            g_q,
            g_m,
        }
    }

    /// What the update measured, from both branches' statistics.
    fn update_stats(&self, grads: &Grads, inp: &Inputs) -> UpdateStats {
        let (n, rows, a) = (self.dims.n_agents, inp.c * inp.b, self.dims.n_actions);
        let s = &grads.stats;
        let [coord_loss, listened, good, entropy] =
            grads.coord.as_ref().map_or([0.0; 4], |c| c.stats);
        let pair_count = s[5];
        let qa = n * rows * a;
        let (action_gap, action_gap_p5) =
            action_gaps(&s[6..6 + qa], &s[6 + qa..6 + qa + n * rows], a);
        let mixer = 6 + qa + n * rows;
        let per_pair = |x: f32, empty: f32| {
            if pair_count > 0.0 {
                x / pair_count
            } else {
                empty
            }
        };
        let (norm_q, norm_m) = (grads.q.norm_q, grads.q.norm_m);
        UpdateStats {
            td_loss: s[0],
            coord_loss,
            q_tot_mean: s[1],
            target_mean: s[2],
            grad_norm: (norm_q * norm_q + norm_m * norm_m).sqrt(),
            coord_grad_norm: grads.coord.as_ref().map_or(0.0, |c| c.norm),
            n_step_len: grads.n_step_len,
            coord_rate: listened / pair_count.max(1.0),
            good_ratio: per_pair(good, 1.0),
            q_self_norm: s[3],
            q_coord_norm: s[4],
            action_gap,
            action_gap_p5,
            mixer_gain: s[mixer],
            mixer_active: s[mixer + 1],
            grad_norm_q: norm_q,
            grad_norm_mixer: norm_m,
            coord_entropy: per_pair(entropy, 0.0),
            individual_loss: grads.individual_loss,
            applied: true,
        }
    }

    /// Step 5b: the hard target copy on its period, and the Polyak average of the acting
    /// weights θ̄ ← (1 − τ)θ̄ + τθ (the soft target update runs with the optimiser step); before
    /// `train.optim.ema_start` of the planned updates θ̄ ← θ.
    pub(super) fn update_targets(&mut self) {
        let hard = self.train.target.update == TargetUpdate::Hard;
        if hard && self.updates.is_multiple_of(self.train.target.hard_every) {
            self.target_q = self.online.q.valid();
            self.target_mixer = self.mixer.valid();
        }
        let follow = self.progress() < self.train.optim.ema_start;
        if let Some(ema) = self.ema.as_mut() {
            if follow {
                *ema = self.online.valid();
                return;
            }
            let mut avg = host_values(&*ema);
            blend(
                &mut avg,
                &host_values(&self.online),
                self.train.optim.ema_tau,
            );
            *ema = with_values(ema.clone(), avg);
        }
    }

    /// The Coordinator's branch of the update, on its own thread: its replay over the stored
    /// messages of chunks `0..k` ([`Self::coord_replay`]), whose end state goes to the Q branch
    /// at once (double Q); then L_C from the gains the Q branch sends ([`Self::lc_gains`]) and
    /// its backward ([`Self::coord_loss`]).
    pub(super) fn coord_branch(
        &self,
        coord: &Coordinator,
        hc0: &Tensor<3>,
        inp: &Inputs,
        present_now: &Tensor<3>,
        k: usize,
        (from_main, to_main): (Receiver<Option<Tensor<3>>>, SyncSender<Tensor<3>>),
    ) -> Result<CoordGrads, Error> {
        let replayed = self.coord_replay(coord, hc0, inp, present_now, k);
        // The Q branch may have returned early (an error); nothing then waits for it.
        let _ = to_main.send(replayed.hc_end.clone());
        let gain = from_main.recv().map_err(|_| side_failed())?;
        self.coord_loss(coord, replayed, gain, inp, present_now, k)
    }

    /// Step 2: the Coordinator over the stored messages of chunks `0..k`, with gradient.
    pub(super) fn coord_replay(
        &self,
        coord: &Coordinator,
        hc0: &Tensor<3>,
        inp: &Inputs,
        present_now: &Tensor<3>,
        k: usize,
    ) -> Replayed {
        let (c, b) = (inp.c, inp.b);
        let sub = |t: Tensor<3>| chunk_rows(t, c, b, 0, k);
        // [n, C·k, n, 2] logits with gradient; the state after step C−1 (no gradient); the
        // tape that forms the recurrence's weight gradients after the backward.
        let (logits, hc_end, tape) = coord.replay_seq(
            sub(inp.own.clone()),
            table_chunks(inp.table.clone(), c, b, 0, k),
            sub(present_now.clone()),
            hc0.clone().narrow(1, 0, k),
            k,
        );
        Replayed {
            logits,
            hc_end: hc_end.without_autodiff(),
            tape,
        }
    }

    /// L_C (thesis eq. 3.8, opt-out refinement) of the replay from the Q branch's gains
    /// (`None`: no intents, no comm, no L_C), its backward, and its gradient norm (the
    /// Coordinator is not clipped, docs/design.md "The update"; the norm only guards the step).
    pub(super) fn coord_loss(
        &self,
        coord: &Coordinator,
        replayed: Replayed,
        gain: Option<Tensor<3>>,
        inp: &Inputs,
        present_now: &Tensor<3>,
        k: usize,
    ) -> Result<CoordGrads, Error> {
        let d = self.dims;
        let (n, b, c) = (d.n_agents, inp.b, inp.c);
        let sub = |t: Tensor<3>| chunk_rows(t, c, b, 0, k);
        let Replayed { logits, tape, .. } = replayed;
        let Some(gain) = gain else {
            return Ok(CoordGrads {
                grads: Vec::new(),
                norm: 0.0,
                stats: [0.0; 4],
            });
        }; // [n, C·k, n]
        let rows_k = c * k;
        let step_mask_k = inp
            .step_mask
            .clone()
            .reshape([c, b])
            .narrow(1, 0, k)
            .reshape([rows_k]); // [C·k]
        let pair_mask = coord_pairs(inp, present_now, k); // [n, C·k, n]
        let chosen = sub(inp.listen.clone()); // [n, C·k, n] the option taken when acting
        // π_ik = softmax probability of the option chosen for pair (i, k).
        // z = ℓ_1 − ℓ_0. // [n, C·k, n]
        let z = (logits.clone().narrow(3, 1, 1) - logits.narrow(3, 0, 1)).reshape([n, rows_k, n]);
        let p_listen_plain = sigmoid(z.clone()).without_autodiff();
        let pi = decision_factor(z, chosen.clone(), self.train.coord.objective);
        let weight = match self.train.coord.loss {
            CoordLoss::Optout => pair_mask.clone(),
            // One alternative per receiver: its gain spread over its pairs (mean over k).
            CoordLoss::Inverse | CoordLoss::True => {
                pair_mask.clone() / pair_mask.clone().sum_dim(2).clamp_min(1.0)
            }
        };
        // Mean over the loss-carrying steps of chunks 0..k.
        let total = (pi * (gain.clone() * weight)).sum();
        let loss = if k == b {
            total.div_scalar(inp.mask_sum)
        } else {
            total / step_mask_k.sum().clamp_min(1.0)
        };
        let listened = (chosen * pair_mask.clone()).sum();
        let good = (gain.lower_equal_elem(0.0).float() * pair_mask.clone()).sum();
        // Bernoulli entropy of each decision, −p ln p − (1 − p) ln(1 − p). // Σ over pairs
        let p = p_listen_plain.clamp(1e-7, 1.0 - 1e-7);
        let q = p.clone().neg() + 1.0;
        let entropy = ((p.clone() * p.log() + q.clone() * q.log()).neg() * pair_mask).sum();
        let s = model::to_vec(Tensor::cat(
            vec![loss.clone().without_autodiff(), listened, good, entropy],
            0,
        ));
        let grads = coord_host_grads(coord, loss.clone(), tape);
        let norm = global_norm(&grads);
        Ok(CoordGrads {
            grads,
            norm,
            stats: [s[0], s[1], s[2], s[3]],
        })
    }

    /// L_C's gains for chunks `0..k` (`[n, C·k, n]`, no gradient) from the Q branch's plain
    /// outputs: [`Self::coordination_gain`] with the masks chosen when acting.
    pub(super) fn lc_gains(
        &self,
        inp: &Inputs,
        present_now: &Tensor<3>,
        online_plain: &CoMixNet,
        k: usize,
        online: OnlinePlain,
    ) -> Tensor<3> {
        let d = self.dims;
        let (b, c) = (inp.b, inp.c);
        let (rows, rows_k) = (c * b, c * k);
        let sub = |t: Tensor<3>| chunk_rows(t, c, b, 0, k);
        let [g, _, senders, hd] = online.u.dims(); // g: 1 with a shared E, else n
        let u_k = sub(online.u.reshape([g, rows, senders * hd])).reshape([g, rows_k, senders, hd]);
        let states_k = inp
            .states
            .clone()
            .narrow(0, 0, rows)
            .reshape([c, b, d.state_dim])
            .narrow(1, 0, k)
            .reshape([rows_k, d.state_dim]);
        self.coordination_gain(
            &online_plain.q,
            u_k,
            sub(online.q_self),
            sub(online.h),
            sub(online.q),
            sub(inp.listen.clone()),
            sub(present_now.clone()),
            states_k,
        )
    }

    /// The update's no-gradient passes: first the Coordinator's end state for the chunks
    /// `k..B` outside L_C (double Q only), sent as soon as it is ready, then the target
    /// network's greedy unroll over steps `0..=C` (`[n, C·B, A]` for steps `1..=C`). On a thread
    /// of their own, started here, or on the caller's when its results are first needed
    /// ([`SidePlace`]); the same computations in the same order either way. Every input is an
    /// owned, reference-counted clone, so the passes borrow nothing from `self`.
    pub(super) fn side_passes(
        &self,
        inp: &Inputs,
        online_plain: &CoMixNet,
        present_now: &Tensor<3>,
        k: usize,
    ) -> SidePasses {
        let (c, b) = (inp.c, inp.b);
        let coord = online_plain.coord.clone();
        let rest_inputs = match (&coord, &inp.hc0) {
            (Some(_), Some(hc0)) if k < b && self.train.td.double_q => Some((
                chunk_rows(inp.own.clone(), c, b, k, b - k),
                table_chunks(inp.table.clone(), c, b, k, b - k),
                chunk_rows(present_now.clone(), c, b, k, b - k),
                hc0.clone().narrow(1, k, b - k),
            )),
            _ => None,
        };
        let target_q = self.target_q.clone();
        let (obs, h0, hc0) = (inp.obs.clone(), inp.h0.clone(), inp.hc0.clone());
        let (alive, present) = (inp.alive.clone(), inp.present.clone());
        let (send, rest) = std::sync::mpsc::sync_channel(1);
        let advantage = self.train.td.advantage_alpha > 0.0;
        // With stored masks the target reads the stored messages: steps keep_from..C−1.
        let stored = (self.train.td.target_masks == TargetMasks::Stored
            && coord.is_some()
            && target_q.intents.is_some())
        .then(|| inp.table.clone());
        let job = move || {
            let rest_end = match (&coord, rest_inputs) {
                (Some(coord), Some((own, table, present, hc0))) => {
                    Some(coord.end_state_seq(own, table, present, hc0, b - k)) // [n, B − k, 2hc]
                }
                _ => None,
            };
            // The receiver may have returned early (an error); nothing then waits for it.
            let _ = send.send(rest_end);
            let x = target_q.features(obs);
            // Steps 1..=C; from step 0 on with advantage learning (it needs Q'(s_t, ·)).
            let keep_from = usize::from(!advantage);
            match stored {
                Some(table) => {
                    TargetPass::Stored(StoredTarget::unroll(&target_q, x, h0, table, b, keep_from))
                }
                None => TargetPass::Done(
                    greedy_unroll(
                        &target_q,
                        coord.as_ref(),
                        x,
                        h0,
                        hc0,
                        alive,
                        present,
                        b,
                        keep_from,
                    )
                    .q,
                ),
            }
        };
        let (thread, job): (_, Option<SideJob>) = match self.side_place {
            SidePlace::OwnThread => (Some(std::thread::spawn(move || serial(job))), None),
            SidePlace::Caller => (None, Some(Box::new(job))),
        };
        SidePasses {
            rest,
            thread,
            job,
            done: None,
        }
    }

    /// gain_ik = max(0, w̄_i · (maxQ_i(mask with (i, k) flipped) − maxQ_i(mask as chosen))),
    /// re-running only the combination step with the alternative masks; no gradient; 0 at the
    /// self pair. `u`: E_i's first layer ([`crate::model::IntentNet::hidden`]).
    /// `coord_loss = inverse / true`: one alternative per receiver (full inversion / listen to
    /// all), its gain repeated over k. All inputs plain; returns `[n, R, n]`.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn coordination_gain(
        &self,
        qnet: &QNet,
        u: Tensor<4>,
        q_self: Tensor<3>,
        h: Tensor<3>,
        q: Tensor<3>,
        chosen: Tensor<3>,
        present: Tensor<3>,
        states: Tensor<2>,
    ) -> Tensor<3> {
        let [n, rows, _] = q.dims();
        let Some(e) = &qnet.intents else {
            return q.zeros_like().narrow(2, 0, n);
        };
        let max_q = q.max_dim(2); // [n, R, 1]
        let w_bar = if self.train.coord.weights {
            // w̄_i = mean over hm of |A1_target(s)| for agent i.
            self.target_mixer
                .w_bar(states)
                .swap_dims(0, 1)
                .reshape([n, rows, 1])
        } else {
            max_q.ones_like()
        };
        match self.train.coord.loss {
            CoordLoss::Optout => {
                if n < 2 {
                    return max_q.zeros_like(); // [1, R, 1]: no peer
                }
                // Alternative p of receiver i flips its decision about sender j = p + [p ≥ i]
                // alone (the self pair has no decision; only row i of the mask matters for Q_i).
                let flips = peer_flips(n, &self.plain); // [n, 1, n−1, n]
                let c4 = chosen.reshape([n, rows, 1, n]);
                let flipped = c4.clone() + flips.clone() - c4 * flips.mul_scalar(2.0); // XOR
                let alt = flipped * present.reshape([n, rows, 1, n]); // [n, R, n−1, n]
                let alt_q = qnet.combine_listen_alternatives(q_self, h, u, alt); // [n, R·(n−1), A]
                let alt_max = alt_q.max_dim(2).reshape([n, rows, n - 1]);
                to_sender_positions(relu((alt_max - max_q) * w_bar)) // [n, R, n]
            }
            CoordLoss::Inverse | CoordLoss::True => {
                let alt = match self.train.coord.loss {
                    CoordLoss::Inverse => (chosen.neg() + 1.0) * present.clone(),
                    _ => present.clone(),
                };
                let (mean, any) = e.listened(u, alt);
                let alt_max = qnet.combine(q_self, h, mean, any).q.max_dim(2); // [n, R, 1]
                relu((alt_max - max_q) * w_bar).expand([n, rows, n])
            }
        }
    }

    /// Everything for an exact resume: online network, mixer, both targets, both optimiser
    /// states and the update counter, in one checked container.
    pub fn state_bytes(&self) -> Result<Vec<u8>, Error> {
        let err = |e: burn::store::RecordError| Error::Checkpoint {
            message: e.to_string(),
        };
        let online = self
            .online
            .valid()
            .into_record()
            .into_bytes()
            .map_err(err)?;
        let mixer = self.mixer.valid().into_record().into_bytes().map_err(err)?;
        let target_q = self
            .target_q
            .clone()
            .into_record()
            .into_bytes()
            .map_err(err)?;
        let target_mixer = self
            .target_mixer
            .clone()
            .into_record()
            .into_bytes()
            .map_err(err)?;
        let (opt_q, opt_m, opt_c) = (
            self.opt_q.to_bytes(),
            self.opt_m.to_bytes(),
            self.opt_c.to_bytes(),
        );
        let dims = model::words_to_bytes(&self.dims.to_words());
        let meta = model::words_to_bytes(&[self.updates]);
        let ema = match &self.ema {
            Some(ema) => Some(ema.clone().into_record().into_bytes().map_err(err)?),
            None => None,
        };
        let mut sections: Vec<(&str, &[u8])> = vec![
            ("dims", &dims),
            ("meta", &meta),
            ("online", &online),
            ("mixer", &mixer),
            ("target_q", &target_q),
            ("target_mixer", &target_mixer),
            ("opt_q", &opt_q),
            ("opt_mixer", &opt_m),
            ("opt_c", &opt_c),
        ];
        if let Some(ema) = &ema {
            sections.push(("ema", ema));
        }
        Ok(model::encode_sections(
            STATE_MAGIC,
            STATE_VERSION,
            &sections,
        ))
    }

    /// Restore [`Self::state_bytes`]. Nothing changes unless every part decodes and fits.
    pub fn load_state(&mut self, bytes: &[u8]) -> Result<(), Error> {
        let err = |message: String| Error::Checkpoint { message };
        let sections = model::decode_sections(bytes, STATE_MAGIC, STATE_VERSION).map_err(err)?;
        let part = |name: &str| model::section(&sections, name).map_err(err);
        let dims = model::bytes_to_words(part("dims")?).map_err(err)?;
        if dims != self.dims.to_words() {
            return Err(err(format!(
                "network sizes differ: state has {dims:?}, this learner {:?}",
                self.dims.to_words()
            )));
        }
        let meta = model::bytes_to_words(part("meta")?).map_err(err)?;
        let &[updates] = meta.as_slice() else {
            return Err(err(format!("meta: {} words, expected 1", meta.len())));
        };
        fn load<M: Module>(m: M, bytes: &[u8], name: &str) -> Result<M, Error> {
            let record =
                ModuleRecord::from_bytes(Bytes::from_bytes_vec(bytes.to_vec())).map_err(|e| {
                    Error::Checkpoint {
                        message: format!("{name}: {e}"),
                    }
                })?;
            m.try_load_record(record).map_err(|e| Error::Checkpoint {
                message: format!("{name}: {e}"),
            })
        }
        let online = load(self.online.clone(), part("online")?, "online")?;
        let mixer = load(self.mixer.clone(), part("mixer")?, "mixer")?;
        let target_q = load(self.target_q.clone(), part("target_q")?, "target_q")?;
        let target_mixer = load(
            self.target_mixer.clone(),
            part("target_mixer")?,
            "target_mixer",
        )?;
        let opt = |fresh: &HostOptimizer, name: &str, sizes: Vec<usize>| {
            fresh
                .restored(part(name)?, &sizes)
                .map_err(|e| Error::Checkpoint {
                    message: format!("{name}: {e}"),
                })
        };
        let opt_q = opt(&self.opt_q, "opt_q", param_sizes(&online.q))?;
        let opt_m = opt(&self.opt_m, "opt_mixer", param_sizes(&mixer))?;
        let opt_c = opt(&self.opt_c, "opt_c", param_sizes(&online.coord))?;
        // The Polyak average, when this learner keeps one (a state written without it cannot
        // resume such a run exactly, so that is an error, not a silent restart of the average).
        let ema = match &self.ema {
            Some(fresh) => Some(load(fresh.clone(), part("ema")?, "ema")?),
            None => None,
        };
        self.ema = ema;
        self.online = online;
        self.mixer = mixer;
        self.target_q = target_q;
        self.target_mixer = target_mixer;
        self.opt_q = opt_q;
        self.opt_m = opt_m;
        self.opt_c = opt_c;
        self.updates = updates;
        Ok(())
    }

    #[cfg(test)]
    pub(crate) fn online(&self) -> &CoMixNet {
        &self.online
    }

    #[cfg(test)]
    pub(crate) fn online_mut(&mut self) -> &mut CoMixNet {
        &mut self.online
    }

    #[cfg(test)]
    pub(crate) fn mixers_mut(&mut self) -> (&mut Mixer, &mut Mixer) {
        (&mut self.mixer, &mut self.target_mixer)
    }

    #[cfg(test)]
    pub(crate) fn device(&self) -> Device {
        self.plain.clone().autodiff()
    }
}

/// Where an update's no-gradient passes (the target pass, double Q's end state of the chunks
/// outside L_C) run, on two cores (learn/mod.rs, "Three threads share an update").
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum SidePlace {
    /// A third thread beside the Q branch and the Coordinator's: best when the Coordinator's
    /// branch is short (Switch with `coord.batch = 4`), so the two cores share three threads.
    OwnThread,
    /// The Q branch's thread, after its online pass: best when the Coordinator's branch is the
    /// longest anyway (Predator-Prey with per-agent Coordinators). Then each core runs one
    /// thread, and the Coordinator's, the critical path, is not slowed by a third.
    Caller,
}

impl SidePlace {
    /// [`SidePlace::Caller`] when the Q branch and the side passes together cost no more than
    /// 1.2 × the Coordinator's branch, by the counted multiply-adds ([`update_costs`]).
    pub(crate) fn for_costs(costs: &[(Part, f64)]) -> Self {
        let cost = |parts: &[Part]| -> f64 {
            costs
                .iter()
                .filter(|(p, _)| parts.contains(p))
                .map(|(_, c)| c)
                .sum()
        };
        let coord = cost(&[Part::CoordReplay, Part::CoordBackward]);
        let q = cost(&[
            Part::QForward,
            Part::Gains,
            Part::TdTargets,
            Part::QBackward,
        ]);
        let side = cost(&[Part::TargetPass]);
        if coord > 0.0 && q + side <= 1.2 * coord {
            SidePlace::Caller
        } else {
            SidePlace::OwnThread
        }
    }
}

/// What multiplies each decision's gain in L_C (`train.coord.objective`), from the logit
/// margin `z = ℓ_1 − ℓ_0` and the option chosen (`chosen`: 1 = listen), all `[n, R, n]`:
/// `expected` π, the chosen option's probability (σ(z) or 1 − σ(z)); `cross_entropy`
/// −ln(1 − π) = −ln σ(−s) with s = ±z the chosen option's margin.
pub(super) fn decision_factor(
    z: Tensor<3>,
    chosen: Tensor<3>,
    objective: CoordObjective,
) -> Tensor<3> {
    match objective {
        CoordObjective::Expected => {
            let p_listen = sigmoid(z);
            chosen.clone() * p_listen.clone() + (chosen.neg() + 1.0) * (p_listen.neg() + 1.0)
        }
        CoordObjective::CrossEntropy => {
            log_sigmoid((z * (chosen.mul_scalar(2.0) - 1.0)).neg()).neg()
        }
    }
}

/// The update's no-gradient passes ([`Learner::side_passes`]): on their own thread, or a job
/// the caller's thread runs when it first needs their results.
pub(super) struct SidePasses {
    /// The Coordinator's state after step C − 1 for chunks `k..B` (`None`: not needed).
    rest: std::sync::mpsc::Receiver<Option<Tensor<3>>>,
    thread: Option<std::thread::JoinHandle<TargetPass>>,
    job: Option<SideJob>,
    /// The target pass's result once the caller ran the job.
    done: Option<TargetPass>,
}

/// The side passes as a job for the caller's thread.
type SideJob = Box<dyn FnOnce() -> TargetPass + Send>;

impl SidePasses {
    /// Run the passes now if they wait for the caller's thread (no-op otherwise).
    pub(super) fn run_here(&mut self) {
        if let Some(job) = self.job.take() {
            self.done = Some(job());
        }
    }

    /// The Coordinator's end state of chunks `k..B` (`None`: not needed).
    pub(super) fn rest(&mut self) -> Result<Option<Tensor<3>>, Error> {
        self.run_here();
        self.rest.recv().map_err(|_| side_failed())
    }

    /// The target network's Q values at steps `1..=C` (with stored masks, all but step C's
    /// combination: [`TargetPass::finish`]).
    pub(super) fn target(mut self) -> Result<TargetPass, Error> {
        self.run_here();
        match (self.done, self.thread) {
            (Some(q), _) => Ok(q),
            (None, Some(handle)) => handle.join().map_err(|_| side_failed()),
            (None, None) => Err(side_failed()),
        }
    }
}

/// The Q branch's plain outputs that L_C's gains re-run the combination from.
pub(super) struct OnlinePlain {
    /// `[g, R, n, h]` intents' first layer ([`crate::model::IntentNet::hidden`]: g = 1 shared)
    u: Tensor<4>,
    /// `[n, R, A]`
    q_self: Tensor<3>,
    /// `[n, R, h]`
    h: Tensor<3>,
    /// `[n, R, A]`
    q: Tensor<3>,
}

/// The Coordinator's replay ([`Learner::coord_replay`]).
pub(super) struct Replayed {
    /// `[n, C·k, n, 2]` with gradient
    logits: Tensor<4>,
    /// `[n, k, 2hc]` the state after step C−1, plain
    pub(super) hc_end: Tensor<3>,
    tape: SeqTape,
}

/// What the Coordinator's branch hands back: its gradients, their norm, and
/// `[L_C, listened pairs, good pairs, Σ decision entropy]`.
pub(super) struct CoordGrads {
    /// Host gradients in the Coordinator's traversal order (empty: no L_C).
    pub(super) grads: Vec<Option<Vec<f32>>>,
    pub(super) norm: f32,
    pub(super) stats: [f32; 4],
}

/// Step 1's outputs, on the autodiff device. `R = C·B` rows.
pub(super) struct OnlineUnroll {
    /// `[n, (C+1)·B, h]` features of every step (step C feeds double Q's extra step).
    x_all: Tensor<3>,
    /// `[n, B, h]` the recurrent state after step C−1.
    h_last: Tensor<3>,
    /// `[n, R, h]`
    h_seq: Tensor<3>,
    /// `[n, R, A]`
    q_self: Tensor<3>,
    /// `[g, R, n, h]` E's first layer on the stored messages (g = 1 with a shared E; `None`
    /// without comm).
    intents: Option<Tensor<4>>,
    /// `[n, R, A]` Q_i with the stored masks.
    q: Tensor<3>,
    /// `[n, R, A]` Q_i − Q_self_i.
    q_coord: Tensor<3>,
}

impl OnlineUnroll {
    /// The plain copies L_C's gains re-run the combination from (`None` without comm).
    pub(super) fn plain(&self) -> Option<OnlinePlain> {
        self.intents.as_ref().map(|u| OnlinePlain {
            u: u.clone().without_autodiff(),
            q_self: self.q_self.clone().without_autodiff(),
            h: self.h_seq.clone().without_autodiff(),
            q: self.q.clone().without_autodiff(),
        })
    }
}

/// The Q branch's host gradients (agent network, mixer), not clipped, with their norms.
pub(super) struct QGrads {
    pub(super) g_q: Vec<Option<Vec<f32>>>,
    pub(super) g_m: Vec<Option<Vec<f32>>>,
    pub(super) norm_q: f32,
    pub(super) norm_m: f32,
}

/// Step 3's parts of the per-agent targets r_i + γ (1 − terminal) Q'_i(τ_{t+1}, a*_i).
pub(super) struct IndividualTargets {
    /// `[n, R]` r_t,i, less α times the agent's own action gap with advantage learning
    pub(super) reward: Tensor<2>,
    /// `[n, R]` Q'_i(τ_{t+1}, a*_i), the values the mixer combined (0 where i is not alive at t+1)
    pub(super) boot: Tensor<2>,
}

/// ℓ elementwise on TD errors: |δ|, δ² or Huber with `delta` (thesis eq. 3.7; `train.td.loss`).
fn elementwise_loss<const D: usize>(td: Tensor<D>, loss: TdLoss, delta: f32) -> Tensor<D> {
    match loss {
        TdLoss::L1 => td.abs(),
        TdLoss::Mse => td.square(),
        TdLoss::Huber => {
            let abs = td.abs();
            let quad = abs.clone().clamp_max(delta);
            quad.clone().square().mul_scalar(0.5) + (abs - quad).mul_scalar(delta)
        }
    }
}

/// The per-agent one-step TD loss (docs/design.md "Individual utilities"): the `weight`-ed mean
/// of ℓ(Q_i − (r_i + γ (1 − terminal) boot_i)) over agents and rows. `chosen`, `boot`,
/// `reward`, `weight` `[n, R]`; `not_terminal` `[R]`; `loss` = (ℓ, Huber's δ). // `[1]`
pub(super) fn individual_td(
    chosen: Tensor<2>,
    boot: Tensor<2>,
    reward: Tensor<2>,
    not_terminal: Tensor<1>,
    weight: Tensor<2>,
    gamma: f32,
    loss: (TdLoss, f32),
) -> Tensor<1> {
    let rows = not_terminal.dims()[0];
    let y = reward + boot * not_terminal.reshape([1, rows]).mul_scalar(gamma); // [n, R]
    let count = weight.clone().sum().clamp_min(1.0);
    (elementwise_loss(chosen - y, loss.0, loss.1) * weight).sum() / count
}

/// Both branches' gradients and statistics, before any optimiser steps.
pub(super) struct Grads {
    pub(super) q: QGrads,
    pub(super) coord: Option<CoordGrads>,
    /// [`Learner::q_stats`]
    pub(super) stats: Vec<f32>,
    pub(super) n_step_len: f32,
    /// [`Learner::individual_loss`]'s value (0 when off).
    pub(super) individual_loss: f32,
}

impl Grads {
    /// Every loss and gradient norm is finite (else the update must not step).
    pub(super) fn finite(&self) -> bool {
        let (coord_loss, norm_c) = self
            .coord
            .as_ref()
            .map_or((0.0, 0.0), |c| (c.stats[0], c.norm));
        [
            self.stats[0],
            self.individual_loss,
            coord_loss,
            self.q.norm_q,
            self.q.norm_m,
            norm_c,
        ]
        .iter()
        .all(|v| v.is_finite())
    }
}

/// The Coordinator's host gradients of `loss` (traversal order) after a
/// [`Coordinator::replay_seq`]: W_own, b_own, W_peer, W_hh and b_hh entered it as constants, so
/// theirs come from the tape (model/coord_seq.rs), the heads' from autodiff.
pub(super) fn coord_host_grads(
    coord: &Coordinator,
    loss: Tensor<1>,
    tape: SeqTape,
) -> Vec<Option<Vec<f32>>> {
    let mut g = loss.backward();
    let taped = tape.grads(&mut g);
    let mut grads = host_grads(coord, &mut GradientsParams::from_grads(g, coord));
    for (slot, grad) in grads.iter_mut().zip(taped) {
        debug_assert!(
            slot.is_none(),
            "a taped parameter also had an autodiff gradient"
        );
        *slot = grad;
    }
    grads
}

/// `flips[i, 0, p, j]` = 1 where j is receiver i's p-th peer, p + [p ≥ i]. // [n, 1, n−1, n]
fn peer_flips(n: usize, device: &Device) -> Tensor<4> {
    let v: Vec<f32> = (0..n * (n - 1) * n)
        .map(|x| {
            let (i, p, j) = (x / ((n - 1) * n), (x / n) % (n - 1), x % n);
            f32::from(u8::from(j == p + usize::from(p >= i)))
        })
        .collect();
    Tensor::from_data(TensorData::new(v, [n, 1, n - 1, n]), device)
}

/// Per-peer values `[n, R, n−1]` (receiver i's p-th peer, as [`peer_flips`]) at sender
/// positions `[n, R, n]`, 0 at the self pair.
fn to_sender_positions(per_peer: Tensor<3>) -> Tensor<3> {
    let [n, rows, _] = per_peer.dims();
    let device = per_peer.device();
    let pick: Vec<i64> = (0..n * n)
        .map(|ij| {
            let (i, j) = (ij / n, ij % n);
            (i * (n - 1) + if j == i { 0 } else { j - usize::from(j > i) }) as i64
        })
        .collect();
    let not_self: Vec<f32> = (0..n * n)
        .map(|ij| f32::from(u8::from(ij / n != ij % n)))
        .collect();
    let not_self = Tensor::<3>::from_data(TensorData::new(not_self, [n, 1, n]), &device);
    let pick = Tensor::<1, Int>::from_data(TensorData::new(pick, [n * n]), &device);
    per_peer
        .swap_dims(0, 1) // [R, n, n−1]
        .reshape([rows, n * (n - 1)])
        .select(1, pick)
        .reshape([rows, n, n])
        .swap_dims(0, 1)
        * not_self
}

/// pair_mask: i ≠ k, both alive, at the loss-carrying steps of chunks `0..k`. // [n, C·k, n]
fn coord_pairs(inp: &Inputs, present_now: &Tensor<3>, k: usize) -> Tensor<3> {
    let (c, b) = (inp.c, inp.b);
    let step_mask_k = inp
        .step_mask
        .clone()
        .reshape([c, b])
        .narrow(1, 0, k)
        .reshape([1, c * k, 1]);
    chunk_rows(present_now.clone(), c, b, 0, k) * step_mask_k
}

/// 1 before `start`, `last` from `end` on, linear between (fractions of the planned updates;
/// `start = end` is a step there).
fn linear_fall(progress: f64, start: f64, end: f64, last: f64) -> f64 {
    if progress <= start {
        return 1.0;
    }
    let along = if end > start {
        ((progress - start) / (end - start)).min(1.0)
    } else {
        1.0
    };
    1.0 - (1.0 - last) * along
}

/// One optimiser step of `module` on host gradients scaled by `scale`, and with `target`
/// the soft update θ' ← τθ + (1 − τ)θ' from the stepped values.
pub(super) fn step_module<M: Module>(
    opt: &mut HostOptimizer,
    lr: f32,
    module: &mut M,
    grads: &[Option<Vec<f32>>],
    scale: f32,
    target: Option<(&mut M, f32)>,
    measure: bool,
) -> Option<Vec<f64>> {
    let mut values = host_values(module);
    let before = measure.then(|| values.clone());
    opt.step(lr, &mut values, grads, scale);
    // ‖Δθ_k‖² per parameter tensor, when asked (every `log_every`-th update).
    let moved = before.map(|b| {
        b.iter()
            .zip(&values)
            .map(|(old, new)| {
                old.iter()
                    .zip(new)
                    .map(|(a, b)| f64::from(b - a).powi(2))
                    .sum()
            })
            .collect()
    });
    if let Some((target, tau)) = target {
        let mut t = host_values(target);
        blend(&mut t, &values, tau);
        *target = with_values(target.clone(), t);
    }
    *module = with_values(module.clone(), values);
    moved
}

/// [`greedy_unroll`] of `net` over every step `0..=C` of `inp`, as the target pass runs it
/// (tests: the greedy actions a target equal to `net` takes).
#[cfg(test)]
pub(crate) fn greedy_unroll_for_tests(
    net: &CoMixNet,
    x: Tensor<3>,
    inp: &Inputs,
    b: usize,
) -> Tensor<3> {
    let plain = net.valid();
    greedy_unroll(
        &plain.q,
        plain.coord.as_ref(),
        x,
        inp.h0.clone(),
        inp.hc0.clone(),
        inp.alive.clone(),
        inp.present.clone(),
        b,
        0,
    )
    .q
}

/// A side pass that panicked (a bug: its inputs are the update's own, already checked).
pub(super) fn side_failed() -> Error {
    Error::Shape {
        what: "the update's no-gradient passes".into(),
        message: "their thread panicked".into(),
    }
}

/// Unroll `qnet` over `T` steps with fresh messages and argmax Coordinator decisions (how the
/// target network — and the online net's one extra step — act), no gradient.
///
/// * `x [n, T·B, h]` features, `h0 [n, B, h]`, `hc0 [n, B, 2hc]` (with comm)
/// * `alive [n, T·B, 1]`, `present [n, T·B, n]`
///
/// Returns `Q [n, (T − keep_from)·B, A]` for steps `keep_from..T` (earlier steps only warm the
/// recurrent states), and with comm the messages and decisions of those steps.
#[allow(clippy::too_many_arguments)]
fn greedy_unroll(
    qnet: &QNet,
    coord: Option<&Coordinator>,
    x: Tensor<3>,
    h0: Tensor<3>,
    hc0: Option<Tensor<3>>,
    alive: Tensor<3>,
    present: Tensor<3>,
    b: usize,
    keep_from: usize,
) -> Greedy {
    let [n, tb, _] = x.dims();
    let steps = tb / b;
    let kept = (steps - keep_from) * b;
    let (h_seq, _) = qnet.unroll(x.clone(), h0, b); // [n, T·B, h]
    let q_self = qnet.q_self(h_seq.clone()); // [n, T·B, A]
    let alone = |q_self: Tensor<3>| Greedy {
        q: q_self.narrow(1, keep_from * b, kept),
        heard: None,
    };
    let (Some(coord), Some(hc)) = (coord, hc0) else {
        return alone(q_self);
    };
    // m_i = [onehot(i), x_i, onehot(argmax Q_self_i)], zero for the dead. // [n, T·B, P]
    let own = plans(x, q_self.clone(), alive);
    let table = own.clone().swap_dims(0, 1); // [T·B, n, P]
    let (logits, _) = coord.forward_seq(own, table.clone(), present.clone(), hc, b); // [n, T·B, n, 2]
    let logits = logits.narrow(1, keep_from * b, kept);
    // Argmax: listen iff ℓ_1 > ℓ_0 (ties → not listening), present peers only. // [n, kept, n]
    let listen = logits
        .clone()
        .narrow(3, 1, 1)
        .greater(logits.narrow(3, 0, 1))
        .float()
        .reshape([n, kept, n])
        * present.narrow(1, keep_from * b, kept);
    let Some(e) = &qnet.intents else {
        return alone(q_self);
    };
    let table = table.narrow(0, keep_from * b, kept); // [kept, n, P]
    let (mean, any) = e.listened(e.hidden(table.clone()), listen.clone());
    let q = qnet
        .combine(
            q_self.narrow(1, keep_from * b, kept),
            h_seq.narrow(1, keep_from * b, kept),
            mean,
            any,
        )
        .q;
    Greedy {
        q,
        heard: Some(Heard { table, listen }),
    }
}

/// [`greedy_unroll`]'s result.
struct Greedy {
    /// `[n, kept, A]`
    q: Tensor<3>,
    /// The messages sent and the decisions taken at the kept steps (`None` without comm).
    heard: Option<Heard>,
}

/// Messages and listening decisions of some steps: `table [rows, n, P]`, `listen [n, rows, n]`.
pub(super) struct Heard {
    table: Tensor<3>,
    listen: Tensor<3>,
}

/// The side passes' target network values for step 3 (`train.td.target_masks`). Tensors
/// are handles; one value per update moves between two threads.
#[allow(clippy::large_enum_variant)]
pub(super) enum TargetPass {
    /// The target network's own unroll (fresh messages, argmax Coordinator): `[n, kept, A]`.
    Done(Tensor<3>),
    /// Stored masks: all but the combination, which needs step C's decisions from the
    /// double-Q step.
    Stored(StoredTarget),
}

/// The target network's unroll under the online agents' communication, before step C's
/// decisions are known (docs/design.md "Target masks"). Rows: steps `keep_from..=C`.
pub(super) struct StoredTarget {
    /// `[n, kept, A]`
    q_self: Tensor<3>,
    /// `[n, kept, h]`
    h: Tensor<3>,
    /// `[g, kept − B, n, h]` E's first layer on the stored messages of steps `keep_from..C`
    /// (`None`: no such step, C = 1 without advantage learning)
    u_stored: Option<Tensor<4>>,
    keep_from: usize,
    b: usize,
}

impl StoredTarget {
    /// The target's recurrence and Q_self over every step from the stored chunk-start state,
    /// and its intents' first layer on the stored messages (`table [C·B, n, P]`).
    fn unroll(
        qnet: &QNet,
        x: Tensor<3>,
        h0: Tensor<3>,
        table: Tensor<3>,
        b: usize,
        keep_from: usize,
    ) -> Self {
        let [_, tb, _] = x.dims();
        let kept = tb - keep_from * b;
        let (h_seq, _) = qnet.unroll(x, h0, b); // [n, T·B, h]
        let h = h_seq.narrow(1, keep_from * b, kept);
        let q_self = qnet.q_self(h.clone()); // [n, kept, A]
        let stored_rows = kept - b;
        let u_stored = match (&qnet.intents, stored_rows) {
            (Some(e), r) if r > 0 => Some(e.hidden(table.narrow(0, keep_from * b, r))),
            _ => None,
        };
        Self {
            q_self,
            h,
            u_stored,
            keep_from,
            b,
        }
    }
}

impl TargetPass {
    /// Q' at the kept steps `[n, kept, A]`. With stored masks: the stored masks (never
    /// flipped) at steps `keep_from..C`, and at step C the messages and decisions of the
    /// double-Q step (`heard_c`), combined by `qnet` (the target network).
    pub(super) fn finish(
        self,
        qnet: &QNet,
        inp: &Inputs,
        heard_c: Option<Heard>,
    ) -> Result<Tensor<3>, Error> {
        let st = match self {
            TargetPass::Done(q) => return Ok(q),
            TargetPass::Stored(st) => st,
        };
        let (Some(e), Some(heard_c)) = (&qnet.intents, heard_c) else {
            return Err(Error::Shape {
                what: "train.td.target_masks = \"stored\"".into(),
                message: "step C's decisions are missing (needs double Q and comm)".into(),
            });
        };
        let u_c = e.hidden(heard_c.table); // [g, B, n, h]
        let (u, listen) = match st.u_stored {
            Some(u_stored) => {
                let rows = u_stored.dims()[1];
                let stored = inp
                    .stored_listen
                    .clone()
                    .narrow(1, st.keep_from * st.b, rows); // [n, kept − B, n]
                (
                    Tensor::cat(vec![u_stored, u_c], 1),
                    Tensor::cat(vec![stored, heard_c.listen], 1),
                )
            }
            None => (u_c, heard_c.listen),
        };
        let (mean, any) = e.listened(u, listen);
        Ok(qnet.combine(st.q_self, st.h, mean, any).q)
    }
}

/// Chunks `from..from + k` of a `[n, C·B, X]` tensor whose rows are `t·B + b` → `[n, C·k, X]`.
/// A host copy of an int tensor's values (row-major).
fn host_ints<const D: usize>(t: Tensor<D, Int>) -> Result<Vec<i64>, Error> {
    t.into_data()
        .try_into_vec_as::<i64>()
        .map_err(|e| Error::Shape {
            what: "online argmax".into(),
            message: format!("{e:?}"),
        })
}

fn chunk_rows(t: Tensor<3>, c: usize, b: usize, from: usize, k: usize) -> Tensor<3> {
    if from == 0 && k == b {
        return t;
    }
    let [n, _, x] = t.dims();
    t.reshape([n, c, b, x])
        .narrow(2, from, k)
        .reshape([n, c * k, x])
}

/// The same for a message table `[C·B, n, P]` → `[C·k, n, P]`.
fn table_chunks(t: Tensor<3>, c: usize, b: usize, from: usize, k: usize) -> Tensor<3> {
    if from == 0 && k == b {
        return t;
    }
    let [_, n, p] = t.dims();
    t.reshape([c, b, n * p])
        .narrow(1, from, k)
        .reshape([c * k, n, p])
}
