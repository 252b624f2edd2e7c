//! The Coordinator over a sequence of steps (thesis eq. 3.2–3.3; docs/design.md "Speed"): the
//! layout of every receiver's BiGRU, the input projections of all steps and positions computed
//! before the recurrence, and the learner's replay, whose weight gradients are formed after the
//! backward in one product each ([`SeqTape`]).
//!
//! Why: receiver i's sequence holds the n − 1 peers, each position one GRU step of 2n slots
//! (both directions of every receiver) over only the batch rows. Per position, the products
//! `[m_i, m_j]·W_ih` and `h·W_hh` have a few rows, and autodiff would also make one small weight
//! gradient per position (`[2n, P, 3hc]`, a sum of those few rows) — most of an update's time
//! on Predator-Prey (docs/notebook/2026-12-20-pp-speed.md). The input projections do not
//! depend on the state, so they run on all rows at once; the weight gradients are sums over
//! positions, so they are one product of the gathered inputs and the per-position gradients.

use burn::tensor::activation::relu;
use burn::tensor::{Device, Int, Tensor, TensorData};

use super::layers::{fold, grouped_affine, grouped_matmul, gru_update};
use super::net::Coordinator;
use crate::fast::gru_gates;

/// Who sits where in the receivers' sequences, for `rows` rows of `n` agents.
struct Layout {
    n: usize,
    /// n − 1 positions per sequence.
    k_len: usize,
    /// 2n GRU slots, slot `dir·n + i`.
    slots: usize,
    /// `senders[k][s]`: the sender at position k of slot s.
    senders: Vec<Tensor<1, Int>>,
    /// The same on the host: `seq_senders[k][s]`.
    seq_senders: Vec<Vec<usize>>,
    /// `peer_rows[k][s]` = dir(s)·n + sender: the row of a per-direction, per-sender table.
    peer_rows: Vec<Tensor<1, Int>>,
    /// `mask[s, r, k]` = present[i, r, j], j the sender at position k of slot s. // [2n, rows, n−1, 1]
    mask: Tensor<4>,
}

impl Layout {
    /// Position k of receiver i is sender j(i, k) = k + [k ≥ i]; the backward slot of i reads
    /// i's sequence reversed.
    fn new(present: Tensor<3>, device: &Device) -> Self {
        let [n, rows, _] = present.dims();
        let (k_len, slots) = (n - 1, 2 * n);
        let sender = |i: usize, k: usize| k + usize::from(k >= i);
        let seq_sender = |s: usize, k: usize| {
            let (dir, i) = (s / n, s % n);
            sender(i, if dir == 0 { k } else { k_len - 1 - k })
        };
        let seq_senders: Vec<Vec<usize>> = (0..k_len)
            .map(|k| (0..slots).map(|s| seq_sender(s, k)).collect())
            .collect();
        let senders = seq_senders
            .iter()
            .map(|v| index(v.iter().map(|&j| j as i64).collect(), device))
            .collect();
        let peer_rows = seq_senders
            .iter()
            .map(|v| {
                let rows = v.iter().enumerate().map(|(s, &j)| ((s / n) * n + j) as i64);
                index(rows.collect(), device)
            })
            .collect();
        let mask_pick: Vec<i64> = (0..slots)
            .flat_map(|s| (0..k_len).map(move |k| ((s % n) * n + seq_sender(s, k)) as i64))
            .collect();
        let mask = present
            .permute([1, 0, 2])
            .reshape([rows, n * n])
            .select(1, index(mask_pick, device))
            .reshape([rows, slots, k_len, 1])
            .permute([1, 0, 2, 3]);
        Self {
            n,
            k_len,
            slots,
            senders,
            seq_senders,
            peer_rows,
            mask,
        }
    }

    /// The present flags of position k at rows `from..from + b`. // [2n, b, 1]
    fn mask_at(&self, k: usize, from: usize, b: usize) -> Tensor<3> {
        self.mask
            .clone()
            .narrow(1, from, b)
            .narrow(2, k, 1)
            .reshape([self.slots, b, 1])
    }

    /// The messages each slot reads at position k, every row: `table [rows, n, P]` →
    /// `[2n, rows, P]`.
    fn peer_messages(&self, table: &Tensor<3>, k: usize) -> Tensor<3> {
        table
            .clone()
            .select(1, self.senders[k].clone())
            .swap_dims(0, 1)
    }
}

fn index(v: Vec<i64>, device: &Device) -> Tensor<1, Int> {
    let len = v.len();
    Tensor::<1, Int>::from_data(TensorData::new(v, [len]), device)
}

/// What the replay keeps of the senders' side to form W_peer's gradient.
enum PeerInputs {
    /// Per-receiver W_peer: per position k, the messages every slot read. // [2n, rows, P] each
    PerSlot(Vec<Tensor<3>>),
    /// One W_peer per direction (`agent.share`): the message table. // [rows, n, P]
    Table(Box<Tensor<3>>),
}

/// Input projections of every position k and row: `gi[k] = m_i·W_own + b + m_j·W_peer[s]`,
/// j the sender at k (`[2n, rows, 3hc]` each), and what the replay needs of the inputs.
/// The weights are given: the Coordinator's own, or their plain copies (the replay).
///
/// With one W_peer per direction (a shared Coordinator) `m_j·W_peer` does not depend on the
/// receiver, so it runs once per sender and direction and each slot gathers its sender's.
fn input_projections(
    lay: &Layout,
    own_w: (Tensor<3>, Tensor<3>),
    peer_w: Tensor<2>,
    own: Tensor<3>,
    table: &Tensor<3>,
) -> (Vec<Tensor<3>>, PeerInputs) {
    let [n, rows, p] = own.dims();
    let g = own_w.0.dims()[2] / 2;
    // Weight slots: 2n, or 2 when one Coordinator serves every receiver (`agent.share`).
    let w_slots = peer_w.dims()[1] / g;
    // The receiver part, both directions, all rows at once. // [2n, rows, 3hc]
    let own_proj = grouped_affine(own, own_w.0, own_w.1)
        .reshape([n, rows, 2, g])
        .permute([2, 0, 1, 3])
        .reshape([lay.slots, rows, g]);
    if w_slots == 2 && lay.slots > 2 {
        // Every sender's message through both directions' W_peer. // [2n (dir·n + j), rows, 3hc]
        let proj = table
            .clone()
            .reshape([rows * n, p])
            .matmul(peer_w)
            .reshape([rows, n, 2, g])
            .permute([2, 1, 0, 3])
            .reshape([2 * n, rows, g]);
        let gi = (0..lay.k_len)
            .map(|k| own_proj.clone() + proj.clone().select(0, lay.peer_rows[k].clone()))
            .collect();
        return (gi, PeerInputs::Table(Box::new(table.clone())));
    }
    // W_peer per slot, a strided view (gemm reads it in place). // [2n, P, 3hc]
    let w_peer = peer_w.reshape([p, w_slots, g]).swap_dims(0, 1);
    let (gi, m_j) = (0..lay.k_len)
        .map(|k| {
            let m_j = lay.peer_messages(table, k); // [2n, rows, P]
            (
                own_proj.clone() + grouped_matmul(m_j.clone(), w_peer.clone()),
                m_j,
            )
        })
        .unzip();
    (gi, PeerInputs::PerSlot(m_j))
}

impl Coordinator {
    /// [`Coordinator::forward_seq`]: the input projections first, then T steps × (n − 1)
    /// positions of the recurrence, then the heads on every output at once.
    pub(crate) fn run_seq(
        &self,
        own: Tensor<3>,
        table: Tensor<3>,
        present: Tensor<3>,
        h0: Tensor<3>,
        b: usize,
    ) -> (Tensor<4>, Tensor<3>) {
        let [n, rows, _] = own.dims();
        let hc = self.hidden;
        let device = own.device();
        if n < 2 {
            return (Tensor::zeros([n, rows, n, 2], &device), h0);
        }
        let lay = Layout::new(present, &device);
        let (gi, _) = input_projections(
            &lay,
            (self.own.weight.val(), self.own.bias.val()),
            self.peer.val(),
            own,
            &table,
        );
        let (outs, h) = self.recur(&lay, &gi, split_directions(h0, hc), rows / b, b, true);
        self.heads(&lay, outs, h)
    }

    /// The state after [`Coordinator::forward_seq`]'s last step, `[n, b, 2hc]`, and nothing
    /// else: the recurrence does not read the heads, so they are skipped (the learner's end
    /// state of the chunks outside L_C, docs/design.md "Speed"). The same numbers as
    /// `forward_seq(…).1`.
    pub fn end_state_seq(
        &self,
        own: Tensor<3>,
        table: Tensor<3>,
        present: Tensor<3>,
        h0: Tensor<3>,
        b: usize,
    ) -> Tensor<3> {
        let [n, rows, _] = own.dims();
        let hc = self.hidden;
        if n < 2 {
            return h0;
        }
        let lay = Layout::new(present, &own.device());
        let (gi, _) = input_projections(
            &lay,
            (self.own.weight.val(), self.own.bias.val()),
            self.peer.val(),
            own,
            &table,
        );
        let (_, h) = self.recur(&lay, &gi, split_directions(h0, hc), rows / b, b, false);
        Tensor::cat(vec![h.clone().narrow(0, 0, n), h.narrow(0, n, n)], 2)
    }

    /// The recurrence over `steps` steps × (n − 1) positions from `h [2n, b, hc]`, the input
    /// projections `gi` given: (every position's output if `keep_outs`, the last state).
    fn recur(
        &self,
        lay: &Layout,
        gi: &[Tensor<3>],
        mut h: Tensor<3>,
        steps: usize,
        b: usize,
        keep_outs: bool,
    ) -> (Vec<Tensor<3>>, Tensor<3>) {
        let hc = self.hidden;
        let mut outs = Vec::with_capacity(if keep_outs { steps * lay.k_len } else { 0 });
        for t in 0..steps {
            for (k, gi_k) in gi.iter().enumerate() {
                let m_k = lay.mask_at(k, t * b, b);
                let h_new = gru_update(gi_k.clone().narrow(1, t * b, b), &self.hh, h.clone(), hc);
                // Present: take the step; absent: skip it (state unchanged, output 0).
                h = h.clone() + (h_new - h) * m_k.clone();
                if keep_outs {
                    outs.push(h.clone() * m_k);
                }
            }
        }
        (outs, h)
    }

    /// [`Coordinator::forward_seq`] with gradient, for the learner's replay: the same numbers,
    /// but W_own, b_own, W_peer, W_hh and b_hh enter as constants and their gradients come from
    /// the [`SeqTape`] after the backward; the heads' (LayerNorm, head1, head2) come from
    /// autodiff as usual. Call on the autodiff device's Coordinator.
    pub fn replay_seq(
        &self,
        own: Tensor<3>,
        table: Tensor<3>,
        present: Tensor<3>,
        h0: Tensor<3>,
        b: usize,
    ) -> (Tensor<4>, Tensor<3>, SeqTape) {
        let [n, rows, _] = own.dims();
        let (hc, g) = (self.hidden, 3 * self.hidden);
        let plain = |t: Tensor<3>| t.without_autodiff();
        let own = plain(own);
        let device = own.device(); // plain
        if n < 2 {
            let logits = Tensor::zeros([n, rows, n, 2], &device);
            return (logits, h0, SeqTape::empty(n, own));
        }
        let table = plain(table);
        let lay = Layout::new(plain(present), &device);
        let (gi, peer_inputs) = input_projections(
            &lay,
            (plain(self.own.weight.val()), plain(self.own.bias.val())),
            self.peer.val().without_autodiff(),
            own.clone(),
            &table,
        );
        let (w_hh, b_hh) = (plain(self.hh.weight.val()), plain(self.hh.bias.val()));
        let slots = lay.slots;
        let mut h = split_directions(h0, hc); // [2n, b, hc]
        let mut tape = SeqTape {
            n,
            weight_slots: w_hh.dims()[0],
            b,
            steps: rows / b,
            gi: Vec::new(),
            gh: Vec::new(),
            h_prev: Vec::new(),
            own,
            peer_inputs,
            assign: sender_assignment(&lay, &device),
        };
        let mut outs = Vec::with_capacity(rows / b * lay.k_len);
        for t in 0..rows / b {
            for (k, gi_k) in gi.iter().enumerate() {
                let m_k = lay.mask_at(k, t * b, b);
                // Leaves that stand for gi and gh: d loss / d leaf is the gradient the weights'
                // products need. gi's leaf carries the value; gh's is 0 added to h·W_hh + b_hh.
                let gi_leaf = gi_k.clone().narrow(1, t * b, b).autodiff().require_grad();
                let gh_leaf = Tensor::<3>::zeros([slots, b, g], &device)
                    .autodiff()
                    .require_grad();
                let gh = grouped_affine(h.clone(), w_hh.clone(), b_hh.clone()) + gh_leaf.clone();
                tape.h_prev.push(plain(h.clone()));
                let h_new = gru_gates(gi_leaf.clone(), gh, h.clone());
                h = h.clone() + (h_new - h) * m_k.clone();
                outs.push(h.clone() * m_k);
                tape.gi.push(gi_leaf);
                tape.gh.push(gh_leaf);
            }
        }
        let (logits, h1) = self.heads(&lay, outs, h);
        (logits, h1, tape)
    }

    /// LayerNorm and the two head layers on every output `outs[t·(n−1) + k]` (`[2n, b, hc]`),
    /// back to sender positions; the final state `h [2n, b, hc]` as `[n, b, 2hc]`.
    fn heads(&self, lay: &Layout, outs: Vec<Tensor<3>>, h: Tensor<3>) -> (Tensor<4>, Tensor<3>) {
        let (n, k_len, hc) = (lay.n, lay.k_len, self.hidden);
        let device = h.device();
        let per_step: Vec<Tensor<4>> = outs
            .chunks(k_len)
            .map(|o| Tensor::stack::<4>(o.to_vec(), 2)) // [2n, b, n−1, hc]
            .collect();
        let out = Tensor::cat(per_step, 1); // [2n, rows, n−1, hc], backward half reversed
        let rows = out.dims()[1];
        let scores = Tensor::cat(
            vec![out.clone().narrow(0, 0, n), out.narrow(0, n, n).flip([2])],
            3,
        ); // [n, rows, n−1, 2hc]
        let h1 = Tensor::cat(vec![h.clone().narrow(0, 0, n), h.narrow(0, n, n)], 2); // [n, b, 2hc]
        let mut z = scores.reshape([n, rows * k_len, 2 * hc]);
        if let Some(ln) = &self.ln {
            z = ln.forward(z);
        }
        let logits = self.head2.forward(relu(self.head1.forward(z))); // [n, rows·(n−1), 2]
        // Back to sender positions j: logit (i, j) sits at k = j − [j > i]; the self pair reads
        // position 0 and is zeroed.
        let pick: Vec<i64> = (0..n)
            .flat_map(|i| {
                (0..n).map(move |j| {
                    (i * k_len + if j == i { 0 } else { j - usize::from(j > i) }) as i64
                })
            })
            .collect();
        let not_self: Vec<f32> = (0..n * n)
            .map(|ij| f32::from(u8::from(ij / n != ij % n)))
            .collect();
        let not_self = Tensor::<4>::from_data(TensorData::new(not_self, [n, 1, n, 1]), &device);
        let logits = logits
            .reshape([n, rows, k_len, 2])
            .permute([1, 0, 2, 3])
            .reshape([rows, n * k_len, 2])
            .select(1, index(pick, &device))
            .reshape([rows, n, n, 2])
            .permute([1, 0, 2, 3])
            * not_self;
        (logits, h1)
    }
}

/// `assign[dir, j, i·(n−1) + k]` = 1 where slot `dir·n + i` reads sender j at position k.
/// // [2, n, n·(n−1)]
fn sender_assignment(lay: &Layout, device: &Device) -> Tensor<3> {
    let (n, k_len) = (lay.n, lay.k_len);
    let mut a = vec![0.0f32; 2 * n * n * k_len];
    for (k, senders) in lay.seq_senders.iter().enumerate() {
        for (s, &j) in senders.iter().enumerate() {
            let (dir, i) = (s / n, s % n);
            a[(dir * n + j) * n * k_len + i * k_len + k] = 1.0;
        }
    }
    Tensor::from_data(TensorData::new(a, [2, n, n * k_len]), device)
}

/// `[n, b, 2hc]` (forward | backward) → `[2n, b, hc]` (slot `dir·n + i`).
fn split_directions(h0: Tensor<3>, hc: usize) -> Tensor<3> {
    Tensor::cat(vec![h0.clone().narrow(2, 0, hc), h0.narrow(2, hc, hc)], 0)
}

/// What [`Coordinator::replay_seq`] keeps to form the gradients of the recurrence's weights
/// after the backward: per step t and position k (index `t·(n−1) + k`) the leaves standing for
/// gi and gh and the state before the step; the inputs the projections were made of.
pub struct SeqTape {
    n: usize,
    /// W_hh's slots: 2n, or 2 with one Coordinator for every receiver.
    weight_slots: usize,
    b: usize,
    steps: usize,
    gi: Vec<Tensor<3>>,
    gh: Vec<Tensor<3>>,
    /// `[2n, b, hc]` plain
    h_prev: Vec<Tensor<3>>,
    /// `[n, rows, P]` plain
    own: Tensor<3>,
    /// The senders' side of the input projections, plain.
    peer_inputs: PeerInputs,
    /// `[2, n, n·(n−1)]` 0/1: `assign[dir, j, i·(n−1) + k]` = 1 where receiver i's slot of
    /// direction dir reads sender j at position k (sums the slots' gradients per sender).
    assign: Tensor<3>,
}

impl SeqTape {
    fn empty(n: usize, own: Tensor<3>) -> Self {
        Self {
            n,
            weight_slots: 2 * n,
            b: 0,
            steps: 0,
            gi: Vec::new(),
            gh: Vec::new(),
            h_prev: Vec::new(),
            assign: Tensor::zeros([2, n, 0], &own.device()),
            own,
            peer_inputs: PeerInputs::PerSlot(Vec::new()),
        }
    }

    /// The number of the Coordinator's leading parameters whose gradients [`Self::grads`]
    /// gives (W_own, b_own, W_peer, W_hh, b_hh, in its traversal order).
    pub const PARAMS: usize = 5;

    /// Take the leaves' gradients out of `grads` and form the weight gradients, host vectors in
    /// the Coordinator's parameter order ([`Self::PARAMS`] of them; `None` each without peers).
    ///
    /// * `dW_peer[s] = Σ_{t,k} m_j(s, t, k)ᵀ · dgi(s, t, k)`
    /// * `dW_own[i] = Σ_t m_i(t)ᵀ · Σ_k dgi(dir·n + i, t, k)`, both directions side by side
    /// * `dW_hh[s] = Σ_{t,k} h(s, t, k)ᵀ · dgh(s, t, k)`; the biases are the sums of dgi, dgh.
    pub fn grads(self, grads: &mut burn::tensor::Gradients) -> Vec<Option<Vec<f32>>> {
        if self.gi.is_empty() {
            return vec![None; Self::PARAMS];
        }
        let (n, b, steps) = (self.n, self.b, self.steps);
        let (k_len, slots) = (n - 1, 2 * n);
        let take = |leaves: &[Tensor<3>], grads: &mut burn::tensor::Gradients| -> Vec<Tensor<3>> {
            leaves
                .iter()
                .map(|leaf| {
                    leaf.grad_remove(grads)
                        .unwrap_or_else(|| leaf.clone().without_autodiff().zeros_like())
                })
                .collect()
        };
        let (d_gi, d_gh) = (take(&self.gi, grads), take(&self.gh, grads));
        let g = d_gi[0].dims()[2];
        // Position-major, rows t·b + r inside: [2n, (n−1)·rows, ·].
        let by_position = |v: &[Tensor<3>]| -> Tensor<3> {
            let per_k = (0..k_len)
                .map(|k| Tensor::cat((0..steps).map(|t| v[t * k_len + k].clone()).collect(), 1))
                .collect();
            Tensor::cat(per_k, 1)
        };
        let rows = steps * b;
        let d_gi_all = by_position(&d_gi); // [2n, (n−1)·rows, 3hc]
        let d_gh_all = by_position(&d_gh);
        let h_all = by_position(&self.h_prev); // [2n, (n−1)·rows, hc]
        // With shared weights (`agent.share`) the slots of one weight slot fold together, so
        // one product also sums their gradients (`layers::fold`).
        let (ws, wo) = (self.weight_slots, self.weight_slots / 2);
        let d_peer = match self.peer_inputs {
            PeerInputs::PerSlot(m_j) => {
                let m_all = Tensor::cat(m_j, 1); // [2n, (n−1)·rows, P]
                let p = m_all.dims()[2];
                fold(m_all, ws)
                    .swap_dims(1, 2)
                    .matmul(fold(d_gi_all.clone(), ws)) // [2n | 2, P, 3hc]
                    .swap_dims(0, 1)
                    .reshape([p, ws * g])
            }
            PeerInputs::Table(table) => {
                // Each sender's gradient summed over the slots that read it, per direction,
                // then one product with the table. // [2, n (sender), rows·3hc]
                let per_sender = self.assign.matmul(
                    d_gi_all.clone().reshape([slots, k_len, rows * g]).reshape([
                        2,
                        n * k_len,
                        rows * g,
                    ]),
                );
                let p = table.dims()[2];
                let d = per_sender
                    .reshape([2, n, rows, g])
                    .permute([0, 2, 1, 3])
                    .reshape([2, rows * n, g]);
                let t = (*table).reshape([rows * n, p]).transpose(); // [P, rows·n]
                let cols: Vec<Tensor<2>> = (0..2)
                    .map(|dir| {
                        t.clone()
                            .matmul(d.clone().narrow(0, dir, 1).reshape([rows * n, g]))
                    })
                    .collect();
                Tensor::cat(cols, 1) // [P, 2·3hc]
            }
        };
        // Σ_k dgi, each receiver's two directions side by side. // [n, rows, 2·3hc]
        let d_own_proj = d_gi_all
            .reshape([slots, k_len, rows, g])
            .sum_dim(1)
            .reshape([2, n, rows, g])
            .permute([1, 2, 0, 3])
            .reshape([n, rows, 2 * g]);
        let d_own_proj = fold(d_own_proj, wo);
        let d_own_w = fold(self.own, wo)
            .swap_dims(1, 2)
            .matmul(d_own_proj.clone()); // [n | 1, P, 2·3hc]
        let d_own_b = d_own_proj.sum_dim(1); // [n | 1, 1, 2·3hc]
        let (h_all, d_gh_all) = (fold(h_all, ws), fold(d_gh_all, ws));
        let d_hh_w = h_all.swap_dims(1, 2).matmul(d_gh_all.clone()); // [2n | 2, hc, 3hc]
        let d_hh_b = d_gh_all.sum_dim(1); // [2n | 2, 1, 3hc]
        let host = |t: Tensor<3>| Some(super::to_vec(t));
        vec![
            host(d_own_w),
            host(d_own_b),
            Some(super::to_vec(d_peer)),
            host(d_hh_w),
            host(d_hh_b),
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::{Combine, Share};
    use crate::model::CoMixNet;
    use crate::model::NetDims;
    use crate::model::default_device;
    use crate::model::init::Init;
    use crate::model::layers::tests::{assert_close, data, random};
    use crate::model::net::tests::{dims, with_random_biases};

    /// n = 4 agents, T = 3 steps of b = 2 rows; some peers absent, differently per row.
    fn inputs(d: &NetDims, seed: u64) -> (Tensor<3>, Tensor<3>, Tensor<3>, Tensor<3>) {
        let dev = default_device();
        let (n, steps, b, p, hc) = (d.n_agents, 3, 2, d.msg_dim(), d.coord_hidden);
        let rows = steps * b;
        let mut init = Init::new(seed);
        let own = random(&mut init, [n, rows, p], &dev);
        let table = random(&mut init, [rows, n, p], &dev);
        let h0 = random(&mut init, [n, b, 2 * hc], &dev);
        let pv: Vec<f32> = (0..n * rows * n)
            .map(|x| {
                let (i, r, j) = (x / (rows * n), (x / n) % rows, x % n);
                f32::from(u8::from(i != j && (i + 2 * r + 3 * j) % 5 != 0))
            })
            .collect();
        let present = Tensor::<3>::from_data(TensorData::new(pv, [n, rows, n]), &dev);
        (own, table, present, h0)
    }

    fn dims4(ln: bool) -> NetDims {
        NetDims {
            n_agents: 4,
            ..dims(true, Combine::Additive, ln, 2)
        }
    }

    fn dims4_shared(ln: bool, share: Share) -> NetDims {
        NetDims { share, ..dims4(ln) }
    }

    /// `t [g, a, b]` with each weight slot repeated `r` times in place: `[g·r, a, b]`.
    fn repeat_slots(t: Tensor<3>, r: usize) -> Tensor<3> {
        let [g, a, b] = t.dims();
        t.reshape([g, 1, a, b])
            .expand([g, r, a, b])
            .reshape([g * r, a, b])
    }

    /// The per-receiver Coordinator whose every receiver holds `shared`'s weights.
    fn tiled(shared: &Coordinator, n: usize) -> Coordinator {
        let [p, two_g] = shared.peer.val().dims();
        let g = two_g / 2;
        let peer = shared
            .peer
            .val()
            .reshape([p, 2, 1, g])
            .expand([p, 2, n, g])
            .reshape([p, 2 * n * g]);
        let lin = |l: &crate::model::layers::StackedLinear, r: usize| {
            crate::model::layers::StackedLinear {
                weight: burn::module::Param::from_tensor(repeat_slots(l.weight.val(), r)),
                bias: burn::module::Param::from_tensor(repeat_slots(l.bias.val(), r)),
            }
        };
        Coordinator {
            own: lin(&shared.own, n),
            peer: burn::module::Param::from_tensor(peer),
            hh: lin(&shared.hh, n),
            ln: shared
                .ln
                .as_ref()
                .map(|ln| crate::model::layers::StackedLayerNorm {
                    gamma: burn::module::Param::from_tensor(repeat_slots(ln.gamma.val(), n)),
                    beta: burn::module::Param::from_tensor(repeat_slots(ln.beta.val(), n)),
                }),
            head1: lin(&shared.head1, n),
            head2: lin(&shared.head2, n),
            hidden: shared.hidden,
        }
    }

    #[test]
    fn a_shared_coordinator_equals_every_receiver_holding_its_weights() {
        let dev = default_device();
        for ln in [false, true] {
            let d = dims4_shared(ln, Share::Coord);
            let net = with_random_biases(CoMixNet::new(d, 3, &dev), 7);
            let shared = net.coord.as_ref().unwrap();
            // One set of weights per direction, not per receiver.
            assert_eq!(shared.hh.weight.val().dims()[0], 2, "W_hh slots");
            assert_eq!(shared.own.weight.val().dims()[0], 1, "W_own slots");
            assert_eq!(
                shared.peer.val().dims()[1],
                2 * 3 * d.coord_hidden,
                "W_peer"
            );
            let per_receiver = tiled(shared, d.n_agents);
            let (own, table, present, h0) = inputs(&d, 11);
            let (l, h) =
                shared.forward_seq(own.clone(), table.clone(), present.clone(), h0.clone(), 2);
            let (l_ref, h_ref) = per_receiver.forward_seq(own, table, present, h0, 2);
            assert_close(&data(l), &data(l_ref), 1e-5, "logits");
            assert_close(&data(h), &data(h_ref), 1e-5, "final state");
        }
    }

    #[test]
    fn the_sequence_equals_one_forward_per_step_with_the_state_carried() {
        let dev = default_device();
        for ln in [false, true] {
            let d = dims4(ln);
            let net = with_random_biases(CoMixNet::new(d, 3, &dev), 7);
            let coord = net.coord.as_ref().unwrap();
            let (own, table, present, h0) = inputs(&d, 11);
            let (b, steps) = (2, 3);
            let (logits, h_end) =
                coord.forward_seq(own.clone(), table.clone(), present.clone(), h0.clone(), b);
            let h0_start = h0.clone();
            let mut h = h0;
            let mut want = Vec::new();
            for t in 0..steps {
                let (l, h1) = coord.forward(
                    own.clone().narrow(1, t * b, b),
                    table.clone().narrow(0, t * b, b),
                    present.clone().narrow(1, t * b, b),
                    h,
                );
                want.push(l);
                h = h1;
            }
            let want = Tensor::cat(want, 1);
            assert_close(&data(logits), &data(want), 1e-5, "logits");
            assert_close(&data(h_end.clone()), &data(h), 1e-5, "final state");
            // The end state alone is the same state, to the bit (the same recurrence).
            let alone = coord.end_state_seq(own, table, present, h0_start, b);
            assert_eq!(data(alone), data(h_end), "end state without the heads");
        }
    }

    /// A loss of the logits and the final state with random weights on both.
    fn loss_of(logits: Tensor<4>, h_end: Tensor<3>, seed: u64) -> Tensor<1> {
        let dev = logits.device().without_autodiff();
        let mut init = Init::new(seed);
        let w_l = Tensor::<4>::from_data(
            TensorData::new(
                init.normal(logits.dims().iter().product(), 1.0),
                logits.dims(),
            ),
            &dev,
        );
        let w_h = random(&mut init, h_end.dims(), &dev);
        (logits * w_l).sum() + (h_end * w_h).sum()
    }

    #[test]
    fn the_replays_gradients_equal_autodiff_through_every_position() {
        // Parameters as autodiff leaves (the biases randomised on the plain device first).
        struct Leaves;
        impl burn::module::ModuleMapper for Leaves {
            fn map_float<const D: usize>(
                &mut self,
                p: burn::module::Param<Tensor<D>>,
            ) -> burn::module::Param<Tensor<D>> {
                p.map(|t| t.autodiff().require_grad())
            }
        }
        for (ln, share) in [
            (false, Share::None),
            (true, Share::None),
            (false, Share::Coord),
            (true, Share::All),
        ] {
            let d = dims4_shared(ln, share);
            let net = with_random_biases(CoMixNet::new(d, 5, &default_device()), 9);
            let net = burn::module::Module::map(net, &mut Leaves);
            let coord = net.coord.as_ref().unwrap();
            let (own, table, present, h0) = inputs(&d, 13);
            // Autodiff through the whole sequence.
            let (l, h) =
                coord.forward_seq(own.clone(), table.clone(), present.clone(), h0.clone(), 2);
            let g_ref = loss_of(l.clone(), h.clone(), 1).backward();
            // The replay: the same numbers, the recurrence's gradients from the tape.
            let (l2, h2, tape) = coord.replay_seq(own, table, present, h0, 2);
            assert_close(&data(l2.clone()), &data(l), 1e-6, "logits");
            assert_close(&data(h2.clone()), &data(h), 1e-6, "final state");
            let mut g = loss_of(l2, h2, 1).backward();
            let taped = tape.grads(&mut g);
            let grad = |p: &burn::module::Param<Tensor<3>>, g: &burn::tensor::Gradients| {
                data(p.val().grad(g).expect("a gradient"))
            };
            let peer_ref = data(coord.peer.val().grad(&g_ref).expect("W_peer gradient"));
            let want = [
                grad(&coord.own.weight, &g_ref),
                grad(&coord.own.bias, &g_ref),
                peer_ref,
                grad(&coord.hh.weight, &g_ref),
                grad(&coord.hh.bias, &g_ref),
            ];
            let names = ["W_own", "b_own", "W_peer", "W_hh", "b_hh"];
            for ((got, want), name) in taped.into_iter().zip(want).zip(names) {
                let got = got.expect("a taped gradient");
                let scale = want.iter().fold(0.0f32, |m, x| m.max(x.abs()));
                assert!(scale > 0.0, "{name}: the reference gradient is zero");
                let rel: Vec<f32> = got.iter().map(|x| x / scale).collect();
                let rel_want: Vec<f32> = want.iter().map(|x| x / scale).collect();
                assert_close(&rel, &rel_want, 1e-4, name);
            }
            // The heads' gradients come from autodiff in both.
            assert!(
                coord.own.weight.val().grad(&g).is_none(),
                "W_own is taped only"
            );
            for (p, name) in [
                (&coord.head1.weight, "head1"),
                (&coord.head2.weight, "head2"),
            ] {
                assert_close(&grad(p, &g), &grad(p, &g_ref), 1e-4, name);
            }
            if let Some(ln) = &coord.ln {
                assert_close(&grad(&ln.gamma, &g), &grad(&ln.gamma, &g_ref), 1e-4, "LN");
            }
        }
    }
}
