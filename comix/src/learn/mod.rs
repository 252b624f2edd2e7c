//! The CoMix learner, pure: takes a replay [`Batch`], updates the networks, returns
//! [`UpdateStats`] (docs/design.md "The update"; thesis §3.2, eq. 3.7–3.8).
//!
//! Start reading at [`Learner::update`]; it is one paragraph per step:
//!
//! 1. **Online unroll** (autodiff) over the chunk from the stored state `hidden0`, with the
//!    messages and masks stored at acting time (own features, GRU, Q_self and intents are
//!    recomputed with current weights); `chosen_q = Q_i(a_i)` masked by alive; `q_tot = Mixer`.
//! 2. **Coordinator replay** (autodiff) over the stored messages with its carried state: the
//!    logits whose probabilities π the Coordinator loss moves.
//! 3. **TD target** from the target network (plain device, never on the autodiff graph)
//!    unrolled over `obs[0..=C]` with its own messages and the shared Coordinator in argmax
//!    mode; double Q takes the online net's preferred action.
//! 4. **Losses and steps**: `l1`/`mse`/`huber` TD loss; Coordinator loss L_C = Σ gain · π with
//!    gains from re-running only the combination with flipped masks (no gradient), weighted by
//!    the target mixer's w̄_i; one backward per graph; Adam (or RMSprop) with global-norm
//!    clipping for the Q networks and mixer, a separate Adam for the Coordinator (host-fused
//!    loops, `optim.rs`); soft or hard target update.
//!
//! Three threads share an update: the Q branch (1, 3, L_C's gains, the TD part of 4) on the
//! caller's, the Coordinator's branch (2, L_C and its backward; a separate graph, it shares no
//! parameter with the Q branch) on a scoped thread, and the no-gradient passes of 3 on a third,
//! or on the caller's after step 1 where the Coordinator's branch is the longest anyway
//! (`SidePlace`, chosen from the counted multiply-adds); each runs burn's kernels inline
//! ([`crate::fast::serial`]). The order of every computation is fixed, so an update is
//! deterministic, and the same wherever the side passes ran.
//!
//! [`Learner::state_bytes`] / [`Learner::load_state`] hold everything for an exact resume.
//! [`Learner::profile`] runs an update's parts one after another and times them, beside their
//! multiply-adds ([`update_costs`]), for `comix bench train` (docs/design.md "Speed").

mod batch;
mod diagnostics;
mod learner;
pub(crate) mod optim;
mod profile;
mod schedule;

pub use crate::replay::Batch;
pub use learner::{Learner, UpdateStats};
pub use profile::{Part, update_costs};

#[cfg(test)]
mod tests;
