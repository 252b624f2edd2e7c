//! The speed layer: code that exists only to make the same arithmetic fast on these CPUs, kept
//! apart from the algorithm so that `model` and `learn` read as the thesis's maths.
//!
//! * `simd.rs` — `multiversion!`: a hot loop compiled for AVX-512, AVX2 + FMA and the baseline,
//!   the widest picked at run time;
//! * `fused.rs` — a GRU step's gate arithmetic as one burn backend operation with a
//!   hand-written backward (`gru_gates`);
//! * `kernels.rs` — the optimisers' and the soft target update's per-parameter loops;
//! * [`serial`] — burn's kernels on a one-thread pool, for threads that share the two cores.
//!
//! Each piece has a test against the plain composition it replaces (`fused.rs`'s against burn's
//! own GRU ops, the kernels' against burn's optimisers in `learn/optim.rs`).

#[macro_use]
mod simd;
mod fused;
mod kernels;

pub(crate) use fused::gru_gates;
pub(crate) use kernels::{AdamConsts, RmsConsts, adam_step, blend_into, rms_step, sum_squares};

thread_local! {
    static SERIAL: rayon::ThreadPool = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .thread_name(|_| "comix-serial".into())
        .build()
        .expect("a one-thread rayon pool");
}

/// Run `f` with burn's rayon-parallel kernels serial: on a one-worker rayon pool of the calling
/// thread, so a matmul that burn-flex would split across the global pool runs inline instead.
///
/// The learner's update already runs three threads of its own and acting a fourth, on two
/// cores here; burn's splitting of each small matmul on top only added hand-offs between
/// threads and spinning workers (≈ 10–20 % of samples in the scheduler).
pub fn serial<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    SERIAL.with(|pool| pool.install(f))
}
