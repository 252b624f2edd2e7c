//! Where an update's time goes (`comix bench train`; docs/design.md "Speed"): the update's
//! parts run one after another on the caller's thread, each timed, and the multiply-adds each
//! part's products cost, counted from the sizes.

use std::time::{Duration, Instant};

use super::batch::Inputs;
use super::learner::{Grads, Learner};
use crate::Error;
use crate::config::TrainConfig;
use crate::fast::serial;
use crate::model::NetDims;
use crate::replay::Batch;
use burn::module::Module;
use burn::tensor::Tensor;

/// One part of an update ([`Learner::update`]'s steps, split where the time goes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// The target network's greedy unroll over steps 0..=C (and the Coordinator's end state of
    /// the chunks outside L_C, with double Q).
    TargetPass,
    /// The Coordinator over the stored messages, with gradient.
    CoordReplay,
    /// The online unroll (gradient) and Q_tot.
    QForward,
    /// L_C's gains: the combination re-run with each flipped mask.
    Gains,
    /// TD targets (double Q's extra online step, the target mixer, n-step sums).
    TdTargets,
    /// The TD loss, the Q branch's statistics and its backward.
    QBackward,
    /// L_C and the Coordinator's backward (with the tape's products).
    CoordBackward,
    /// The optimiser steps and the target update.
    Steps,
}

impl Part {
    /// Every part, in the order [`Learner::profile`] runs them.
    pub const ALL: [Part; 8] = [
        Part::TargetPass,
        Part::CoordReplay,
        Part::QForward,
        Part::Gains,
        Part::TdTargets,
        Part::QBackward,
        Part::CoordBackward,
        Part::Steps,
    ];

    /// A short name for tables.
    pub fn name(self) -> &'static str {
        match self {
            Part::TargetPass => "target pass",
            Part::CoordReplay => "Coordinator replay",
            Part::QForward => "Q forward",
            Part::Gains => "L_C gains",
            Part::TdTargets => "TD targets",
            Part::QBackward => "Q backward",
            Part::CoordBackward => "Coordinator backward",
            Part::Steps => "optimiser steps",
        }
    }
}

/// Multiply-adds of the products of one update, by part (`b × c` = batch × chunk, L_C on the
/// first `k` chunks), counted from the sizes as the code forms them; elementwise work, the
/// mixer's hypernetworks and the optimiser steps are left out (they are a small share), so
/// [`Part::Steps`] counts 0. A backward costs twice its forward's products (the input and the
/// weight gradients).
pub fn update_costs(dims: &NetDims, train: &TrainConfig) -> Vec<(Part, f64)> {
    let (b, c) = (
        train.replay.batch_size as f64,
        train.replay.chunk_len as f64,
    );
    let k = match train.coord.batch {
        0 => b,
        x => (x as f64).min(b),
    };
    let n = dims.n_agents as f64;
    let (h, a, p) = (
        dims.hidden as f64,
        dims.n_actions as f64,
        dims.msg_dim() as f64,
    );
    let hc = dims.coord_hidden as f64;
    // Per (agent, row): the feature extractor, the GRU, the Q_self head.
    let fe: f64 = {
        let d = dims.fe_input() as f64;
        if dims.fe_layers == 3 {
            d * 4.0 * h + 4.0 * h * 2.0 * h + 2.0 * h * h
        } else {
            d * 2.0 * h + 2.0 * h * h
        }
    };
    let gru = 2.0 * h * 3.0 * h;
    let head = h * a;
    // Per (receiver, row): E_i's first layer on the n senders, the mean, E_i's last layer
    // on the mean, the combination; `alternative` is what the gains pay per flipped mask
    // (mean, last layer, the ū-dependent part of the combination), `once` per row.
    let (intents, mean, combine, alternative, once) = if dims.comm {
        // ū's map M into the combination (width m, cost m_u), what follows it (post), and
        // what does not depend on ū.
        let (combine, m, post, once) = match dims.combine {
            crate::config::Combine::Additive => (gru + head, 3.0 * h, head, h * 3.0 * h),
            crate::config::Combine::Gated => (2.0 * h * h + h * a, h, h * a, h * h),
        };
        let m_u = h * m;
        let shared = dims.q_slots() == 1;
        // A shared Q side projects every sender once (l2 then M) and an alternative is a
        // mean of n projected rows (`QNet::combine_listen_alternatives`).
        let (alternative, once) = if shared {
            (n * m + post, once + h * h + m_u)
        } else {
            (n * h + h * h + m_u + post, once)
        };
        // One shared E (`share = all`) runs its first layer once per sender, not per receiver.
        let first = if shared { p * h } else { n * p * h };
        (first + h * h, n * h, combine, alternative, once)
    } else {
        (0.0, 0.0, 0.0, 0.0, 0.0)
    };
    // Per (row): every receiver's BiGRU over its n − 1 peers (2n slots), then the heads.
    let coord_heads = if dims.comm && dims.n_agents > 1 {
        n * (n - 1.0) * (2.0 * hc * hc + hc * 2.0)
    } else {
        0.0
    };
    let coord = if dims.comm && dims.n_agents > 1 {
        let g = 3.0 * hc;
        // m_j·W_peer per slot and position, or once per sender and direction when one
        // Coordinator serves every receiver (`agent.share`).
        let peer = if dims.coord_slots() == 1 {
            2.0 * n * p * g
        } else {
            2.0 * n * (n - 1.0) * p * g
        };
        peer + 2.0 * n * (n - 1.0) * hc * g // h·W_hh
            + n * 2.0 * p * g // m_i·W_own, both directions
            + coord_heads
    } else {
        0.0
    };
    let q_side = |rows: f64| rows * n * (gru + head + intents + mean + combine);
    let rows = b * c;
    let steps_total = b * (c + 1.0);
    let flips = if dims.comm { n - 1.0 } else { 0.0 };
    // With stored masks the target pass runs no Coordinator (`train.td.target_masks`).
    let target_coord = match train.td.target_masks {
        crate::config::TargetMasks::Own => steps_total * coord,
        crate::config::TargetMasks::Stored => 0.0,
    };
    let target = steps_total * n * fe + q_side(steps_total) + target_coord;
    // Only the end state of the chunks outside L_C: no heads (`Coordinator::end_state_seq`).
    let rest = if train.td.double_q && k < b {
        (b - k) * c * (coord - coord_heads)
    } else {
        0.0
    };
    let q_forward = steps_total * n * fe + q_side(rows);
    let gains = k * c * n * (flips * alternative + once); // on L_C's chunks only
    // Double Q: one more online step (FE done) with a fresh Coordinator and intents.
    let td = if train.td.double_q {
        b * n * (gru + head + intents + mean + combine) + b * coord
    } else {
        0.0
    };
    vec![
        (Part::TargetPass, target + rest),
        (Part::CoordReplay, k * c * coord),
        (Part::QForward, q_forward),
        (Part::Gains, gains),
        (Part::TdTargets, td),
        (Part::QBackward, 2.0 * q_forward),
        (Part::CoordBackward, 2.0 * k * c * coord),
        (Part::Steps, 0.0),
    ]
}

/// Run `f`, add its wall time to `part`'s entry.
fn timed<R>(times: &mut [(Part, Duration)], part: Part, f: impl FnOnce() -> R) -> R {
    let start = Instant::now();
    let out = f();
    if let Some(entry) = times.iter_mut().find(|(p, _)| *p == part) {
        entry.1 += start.elapsed();
    }
    out
}

impl Learner {
    /// One update on `batch` with its parts run one after another on this thread, each timed
    /// ([`Part::ALL`] order): the same computations as [`Self::update`] in the same order within
    /// each branch, so the weights after it are the same; only the threads are gone. For
    /// `comix bench train`.
    pub fn profile(&mut self, batch: &Batch) -> Result<Vec<(Part, Duration)>, Error> {
        let inp = Inputs::new(
            batch,
            &self.dims,
            self.train.replay.burn_in,
            self.train.td.bootstrap_truncation,
            &self.plain,
        )?;
        let k = match self.train.coord.batch {
            0 => inp.b,
            x => x.min(inp.b),
        };
        let mut times: Vec<(Part, Duration)> =
            Part::ALL.iter().map(|&p| (p, Duration::ZERO)).collect();
        let grads = serial(|| self.profiled_gradients(&inp, k, &mut times))?;
        self.updates += 1;
        if grads.finite() {
            timed(&mut times, Part::Steps, || {
                self.apply_steps(grads);
                self.update_targets();
            });
        }
        Ok(times)
    }

    /// [`Self::gradients`], serial and timed by part.
    fn profiled_gradients(
        &self,
        inp: &Inputs,
        k: usize,
        times: &mut [(Part, Duration)],
    ) -> Result<Grads, Error> {
        let rows = inp.c * inp.b;
        let online_plain = self.online.valid();
        let present_now = inp.present.clone().narrow(1, 0, rows);
        let (rest, target) = timed(times, Part::TargetPass, || {
            let mut side = self.side_passes(inp, &online_plain, &present_now, k);
            let rest = side.rest();
            let target = side.target();
            (rest, target)
        });
        let (rest, target) = (rest?, target?);
        let replayed = match (&self.online.coord, &inp.hc0) {
            (Some(coord), Some(hc0)) => Some(timed(times, Part::CoordReplay, || {
                self.coord_replay(coord, hc0, inp, &present_now, k)
            })),
            _ => None,
        };
        let (un, q_tot) = timed(times, Part::QForward, || {
            let un = self.online_unroll(inp);
            let q_tot = self.online_q_tot(inp, &un);
            (un, q_tot)
        });
        let gain = timed(times, Part::Gains, || {
            un.plain()
                .map(|online| self.lc_gains(inp, &present_now, &online_plain, k, online))
        });
        let hc_end = replayed.as_ref().map(|r| match &rest {
            Some(rest) => Tensor::cat(vec![r.hc_end.clone(), rest.clone()], 1),
            None => r.hc_end.clone(),
        });
        let (y, n_step_len, individual) = timed(times, Part::TdTargets, || {
            self.td_targets(inp, &un, &online_plain, hc_end, target)
        })?;
        let (stats, q, individual_loss) = timed(times, Part::QBackward, || {
            let td_loss = self.td_loss(inp, q_tot.clone(), y.clone());
            let stats = self.q_stats(inp, &un, &td_loss, q_tot, y, &present_now, k);
            let (loss, individual_loss) = self.q_loss(inp, &un, td_loss, individual);
            (stats, self.q_backward(loss), individual_loss)
        });
        let coord = match (&self.online.coord, replayed) {
            (Some(coord), Some(replayed)) => Some(timed(times, Part::CoordBackward, || {
                self.coord_loss(coord, replayed, gain, inp, &present_now, k)
            })?),
            _ => None,
        };
        Ok(Grads {
            q,
            coord,
            stats,
            n_step_len,
            individual_loss,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{AgentConfig, Combine, Config};
    use crate::env::EnvInfo;

    fn dims(comm: bool) -> NetDims {
        let agent = AgentConfig {
            hidden: 4,
            coord_hidden: 2,
            mixer_hidden: 2,
            fe_layers: 2,
            comm,
            combine: Combine::Additive,
            ..AgentConfig::default()
        };
        let info = EnvInfo {
            n_agents: 3,
            n_actions: 5,
            obs_dim: 6,
            state_dim: 18,
            episode_limit: 10,
        };
        NetDims::new(&agent, &info)
    }

    fn train(b: usize, c: usize, coord_batch: usize) -> TrainConfig {
        let mut t = Config::default().train;
        t.replay.batch_size = b;
        t.replay.chunk_len = c;
        t.coord.batch = coord_batch;
        t.td.double_q = true;
        t
    }

    fn cost(costs: &[(Part, f64)], part: Part) -> f64 {
        costs.iter().find(|(p, _)| *p == part).map(|x| x.1).unwrap()
    }

    #[test]
    fn the_coordinator_costs_count_every_slot_and_position_by_hand() {
        // n = 3, h = 4, A = 5: P = 12; hc = 2, g = 6. Per row: 2n(n−1) = 12 (slot, position)
        // steps of m_j·W_peer (12·6) + h·W_hh (2·6) = 84 → 1 008; W_own: 3·2·12·6 = 432;
        // heads: 6 pairs × (2·2·2 + 2·2) = 72. Sum 1 512 per row.
        let d = dims(true);
        let costs = update_costs(&d, &train(4, 3, 2));
        assert_eq!(cost(&costs, Part::CoordReplay), 2.0 * 3.0 * 1512.0);
        assert_eq!(cost(&costs, Part::CoordBackward), 2.0 * 2.0 * 3.0 * 1512.0);
        // The target pass runs it on all 4·(3 + 1) rows, double Q's rest on 2·3 more without
        // the heads.
        let fe = 6.0 * 8.0 + 8.0 * 4.0; // 80
        let q_row = 96.0 + 20.0 + (3.0 * 12.0 * 4.0 + 16.0) + 12.0 + 96.0 + 20.0; // 404
        let target = 16.0 * 3.0 * (fe + q_row) + 16.0 * 1512.0 + 6.0 * (1512.0 - 72.0);
        assert_eq!(cost(&costs, Part::TargetPass), target);
        assert_eq!(cost(&costs, Part::Steps), 0.0);
        // The gains: L_C's 2·3 rows × 3 receivers × (2 flips × (mean 12 + last layer 16 + GRU2's
        // input projection 48 + head 20) + GRU2's hidden projection 48 once).
        assert_eq!(cost(&costs, Part::Gains), 6.0 * 3.0 * (2.0 * 96.0 + 48.0));
        // Shared (`share = all`): per flip a mean of 3 projected senders (3·12) + head 20; per
        // row GRU2's hidden projection 48 and each sender's l2 (16) and input projection (48).
        let shared = NetDims {
            share: crate::config::Share::All,
            ..d
        };
        let costs = update_costs(&shared, &train(4, 3, 2));
        assert_eq!(
            cost(&costs, Part::Gains),
            6.0 * 3.0 * (2.0 * 56.0 + 48.0 + 64.0)
        );
    }

    #[test]
    fn without_comm_only_the_q_side_costs() {
        let d = dims(false);
        let costs = update_costs(&d, &train(4, 3, 0));
        for part in [Part::CoordReplay, Part::CoordBackward, Part::Gains] {
            assert_eq!(cost(&costs, part), 0.0, "{}", part.name());
        }
        // Q forward: FE on 16 rows × 3 agents (80 each), GRU + head on 12 rows × 3 (116 each).
        assert_eq!(cost(&costs, Part::QForward), 48.0 * 80.0 + 36.0 * 116.0);
        assert_eq!(
            cost(&costs, Part::QBackward),
            2.0 * cost(&costs, Part::QForward)
        );
    }
}
