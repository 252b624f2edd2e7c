//! Which thread runs which step of [`Learner::update`] (learn/mod.rs, "Three threads share
//! an update"): the Q branch on the caller's thread, the Coordinator's branch on a scoped
//! thread (a separate graph: it shares no parameter with the Q branch), the no-gradient passes
//! of step 3 on a third; the optimiser steps, the Coordinator's beside the Q networks'. Every
//! computation's order is fixed, so an update is deterministic whatever the timing.

use std::sync::mpsc::sync_channel;

use burn::module::Module;
use burn::tensor::Tensor;

use super::diagnostics::module_norms;
use super::learner::{Grads, Learner, side_failed, step_module};
use super::optim::clip_scale;
use crate::Error;
use crate::config::TargetUpdate;
use crate::fast::serial;
use crate::learn::batch::Inputs;

impl Learner {
    /// Steps 1–4 of an update on `inp` (L_C on chunks `0..k`): both branches' gradients and
    /// statistics, nothing applied yet.
    pub(super) fn gradients(&self, inp: &Inputs, k: usize) -> Result<Grads, Error> {
        let rows = inp.c * inp.b;
        let online_plain = self.online.valid(); // the same weights, no gradient
        let present_now = inp.present.clone().narrow(1, 0, rows); // [n, R, n]
        // ---- 0. The no-gradient passes, on a second thread. They depend only on the batch
        // and the weights before this step, and on these small shapes most of the online pass
        // is single-threaded op overhead, so they run beside it.
        let mut side = self.side_passes(inp, &online_plain, &present_now, k);
        let (present_now, online_plain) = (&present_now, &online_plain);
        serial(move || {
            std::thread::scope(|scope| -> Result<Grads, Error> {
                let (to_coord, from_main) = sync_channel::<Option<Tensor<3>>>(1);
                let (to_main, from_coord) = sync_channel::<Tensor<3>>(1);
                // ---- 2. The Coordinator's branch (its replay with gradient, L_C, backward).
                let coord_branch = match (&self.online.coord, &inp.hc0) {
                    (Some(coord), Some(hc0)) => Some(scope.spawn(move || {
                        serial(move || {
                            self.coord_branch(coord, hc0, inp, present_now, k, (from_main, to_main))
                        })
                    })),
                    _ => None,
                };
                // ---- 1. Online unroll (gradient); L_C's gains (no gradient) at once, while
                // the Coordinator's branch still replays: they need only this branch's outputs.
                let un = self.online_unroll(inp);
                let _ =
                    to_coord
                        .send(un.plain().map(|online| {
                            self.lc_gains(inp, present_now, online_plain, k, online)
                        }));
                let q_tot = self.online_q_tot(inp, &un); // [R]
                // ---- 3a. The side passes, here if they are this thread's (`SidePlace`).
                side.run_here();
                // The Coordinator's end state after step C−1 (no gradient): chunks 0..k from
                // its branch, the rest (double Q only) from the side thread.
                let hc_end = match &coord_branch {
                    Some(_) => {
                        let mut hc_end = from_coord.recv().map_err(|_| side_failed())?; // [n, k, 2hc]
                        if let Some(rest) = side.rest()? {
                            hc_end = Tensor::cat(vec![hc_end, rest], 1); // [n, B, 2hc]
                        }
                        Some(hc_end)
                    }
                    None => None,
                };
                // ---- 3. TD targets, from the target network's unroll on the side thread.
                let target = side.target()?;
                let (y, n_step_len, individual) =
                    self.td_targets(inp, &un, online_plain, hc_end, target)?;
                // ---- 4. TD loss (and the per-agent one), the Q branch's statistics and
                // backward; the Coordinator's.
                let td_loss = self.td_loss(inp, q_tot.clone(), y.clone());
                let stats = self.q_stats(inp, &un, &td_loss, q_tot, y, present_now, k);
                let (loss, individual_loss) = self.q_loss(inp, &un, td_loss, individual);
                let q = self.q_backward(loss);
                let coord = match coord_branch {
                    Some(handle) => Some(handle.join().map_err(|_| side_failed())??),
                    None => None,
                };
                Ok(Grads {
                    q,
                    coord,
                    stats,
                    n_step_len,
                    individual_loss,
                })
            })
        })
    }

    /// Step 5a: host-fused optimiser steps (clip scale, decay, moments, step) and the soft
    /// target update; the Coordinator's on a thread of its own, the Q networks' and the
    /// mixer's here. Measures each module's ‖Δθ‖ every `log_every`-th update.
    pub(super) fn apply_steps(&mut self, grads: Grads) {
        let measure = self.updates.is_multiple_of(self.train.log_every.max(1));
        let lr_scale = self.lr_scale();
        let lr_q = (self.train.optim.lr * lr_scale) as f32;
        let lr_c = (self.train.coord.lr * lr_scale * self.coord_lr_scale()) as f32;
        let clip = self.train.optim.grad_clip;
        let tau = match self.train.target.update {
            TargetUpdate::Soft => Some(self.train.target.tau),
            TargetUpdate::Hard => None,
        };
        let q = grads.q;
        let g_c = grads.coord.map(|c| c.grads);
        let Self {
            online,
            mixer,
            target_q,
            target_mixer,
            opt_q,
            opt_m,
            opt_c,
            ..
        } = self;
        let (d_q, d_m, d_c) = std::thread::scope(|scope| {
            let coord_step = match (online.coord.as_mut(), g_c) {
                (Some(coord), Some(g)) => Some(
                    scope.spawn(move || step_module(opt_c, lr_c, coord, &g, 1.0, None, measure)),
                ),
                _ => None,
            };
            let (s_q, s_m) = (clip_scale(q.norm_q, clip), clip_scale(q.norm_m, clip));
            let d_q = step_module(
                opt_q,
                lr_q,
                &mut online.q,
                &q.g_q,
                s_q,
                tau.map(|t| (&mut *target_q, t)),
                measure,
            );
            let d_m = step_module(
                opt_m,
                lr_q,
                mixer,
                &q.g_m,
                s_m,
                tau.map(|t| (&mut *target_mixer, t)),
                measure,
            );
            let d_c = coord_step.and_then(|h| h.join().ok().flatten());
            (d_q, d_m, d_c)
        });
        if let (Some(d_q), Some(d_m)) = (d_q, d_m) {
            self.step_norms = module_norms(&self.online, d_q, d_m, d_c);
        }
    }
}
