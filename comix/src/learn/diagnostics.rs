//! Diagnostics of an update that explain a collapse before it shows in the return
//! (docs/design.md, "Diagnostics"): the greedy action gap, and per-module weight and step
//! norms. Pure host arithmetic over values the update already downloaded.

use super::optim::{host_values, param_sizes};
use crate::model::{CoMixNet, Mixer};

/// Mean and 5th percentile over the counted (agent, row) pairs of `Q(best) − Q(second best)`.
/// `q` is `[n·R·A]` (agent-major), `counted` `[n·R]` (> 0 where the pair counts).
pub(crate) fn action_gaps(q: &[f32], counted: &[f32], n_actions: usize) -> (f32, f32) {
    let mut gaps: Vec<f32> = q
        .chunks_exact(n_actions)
        .zip(counted)
        .filter(|(_, c)| **c > 0.0)
        .map(|(row, _)| {
            let (mut best, mut second) = (f32::NEG_INFINITY, f32::NEG_INFINITY);
            for &v in row {
                if v > best {
                    second = best;
                    best = v;
                } else if v > second {
                    second = v;
                }
            }
            if second.is_finite() {
                best - second
            } else {
                0.0
            }
        })
        .collect();
    if gaps.is_empty() {
        return (0.0, 0.0);
    }
    let mean = gaps.iter().sum::<f32>() / gaps.len() as f32;
    gaps.sort_by(f32::total_cmp);
    let p5 = gaps[(gaps.len() - 1) * 5 / 100];
    (mean, p5)
}

/// The Q network's modules in its traversal order (`QNet`'s fields: fe, gru, ln, head,
/// intents, additive, gated), as (name, number of parameter tensors).
fn q_groups(net: &CoMixNet) -> [(&'static str, usize); 5] {
    let q = &net.q;
    let count = |sizes: Vec<usize>| sizes.len();
    let combine = q.additive.as_ref().map_or(0, |m| count(param_sizes(m)))
        + q.gated.as_ref().map_or(0, |m| count(param_sizes(m)));
    [
        ("fe", count(param_sizes(&q.fe))),
        (
            "gru",
            count(param_sizes(&q.gru)) + q.ln.as_ref().map_or(0, |m| count(param_sizes(m))),
        ),
        ("q_self", count(param_sizes(&q.head))),
        (
            "intents",
            q.intents.as_ref().map_or(0, |m| count(param_sizes(m))),
        ),
        ("combine", combine),
    ]
}

/// Per-module L2 norms from per-parameter squared norms in traversal order: the Q network's
/// groups from `q`, then `coord` and `mixer`.
fn grouped(
    net: &CoMixNet,
    q: &[f64],
    coord: Option<&[f64]>,
    mixer: &[f64],
) -> Vec<(&'static str, f32)> {
    let mut out = Vec::with_capacity(7);
    let mut at = 0;
    for (name, len) in q_groups(net) {
        let end = (at + len).min(q.len());
        out.push((name, q[at..end].iter().sum::<f64>().sqrt() as f32));
        at = end;
    }
    if let Some(c) = coord {
        out.push(("coord", c.iter().sum::<f64>().sqrt() as f32));
    }
    out.push(("mixer", mixer.iter().sum::<f64>().sqrt() as f32));
    out
}

/// Squared L2 norm of every parameter tensor of `m`, in traversal order.
fn squares<M: burn::module::Module>(m: &M) -> Vec<f64> {
    host_values(m)
        .iter()
        .map(|v| v.iter().map(|x| f64::from(*x).powi(2)).sum())
        .collect()
}

/// ‖θ‖ of each module of the online network and the mixer.
pub(crate) fn weight_norms(net: &CoMixNet, mixer: &Mixer) -> Vec<(&'static str, f32)> {
    let coord = net.coord.as_ref().map(squares);
    grouped(net, &squares(&net.q), coord.as_deref(), &squares(mixer))
}

/// ‖Δθ‖ of each module from the per-parameter squared steps of the three optimisers.
pub(crate) fn module_norms(
    net: &CoMixNet,
    q: Vec<f64>,
    mixer: Vec<f64>,
    coord: Option<Vec<f64>>,
) -> Vec<(&'static str, f32)> {
    grouped(net, &q, coord.as_deref(), &mixer)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn action_gap_is_best_minus_second_over_counted_rows() {
        // Three rows of 3 actions; the middle one is not counted.
        let q = [1.0, 3.0, 2.0, 9.0, 0.0, 0.0, 5.0, 5.0, 4.0];
        let (mean, p5) = action_gaps(&q, &[1.0, 0.0, 1.0], 3);
        assert_eq!(mean, 0.5, "gaps 1 and 0");
        assert_eq!(p5, 0.0);
        assert_eq!(action_gaps(&q, &[0.0; 3], 3), (0.0, 0.0));
    }
}
