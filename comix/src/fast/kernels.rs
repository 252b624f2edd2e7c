//! The optimisers' and the target update's inner loops over one parameter's values, each
//! compiled for the widest vector unit this CPU has ([`multiversion!`](super::simd)); the
//! optimisers around them are `crate::learn::optim`.

/// Per-step constants of [`adam_step`].
#[derive(Clone, Copy)]
pub(crate) struct AdamConsts {
    pub(crate) lr: f32,
    pub(crate) scale: f32,
    pub(crate) wd: f32,
    /// Decoupled decay λ (0 = none; exact: θ − 0 = θ).
    pub(crate) dwd: f32,
    pub(crate) b1: f32,
    pub(crate) b2: f32,
    /// √(1 − β₂ᵗ) / (1 − β₁ᵗ)
    pub(crate) factor: f32,
    /// ε √(1 − β₂ᵗ)
    pub(crate) eps: f32,
}

multiversion! {
/// Adam on one parameter (burn 0.22's order of operations): g ← s·g + λθ;
/// m ← β₁m + (1 − β₁)g; v ← β₂v + (1 − β₂)g²; θ ← θ − lr · (f·m) / (√v + ε'); with
/// decoupled decay first θ ← θ − lr·λ'·θ (AdamW).
pub(crate) adam_step(p: &mut [f32], g: &[f32], m: &mut [f32], v: &mut [f32], k: AdamConsts) -> () {
    let (c1, c2) = (1.0 - k.b1, 1.0 - k.b2);
    let shrink = k.lr * k.dwd;
    for (((p, &g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
        let g = *p * k.wd + g * k.scale;
        *p -= *p * shrink;
        *m = *m * k.b1 + g * c1;
        *v = *v * k.b2 + g * g * c2;
        *p -= (*m * k.factor) / (v.sqrt() + k.eps) * k.lr;
    }
}
}

/// Per-step constants of [`rms_step`].
#[derive(Clone, Copy)]
pub(crate) struct RmsConsts {
    pub(crate) lr: f32,
    pub(crate) scale: f32,
    pub(crate) wd: f32,
    pub(crate) dwd: f32,
    pub(crate) alpha: f32,
    pub(crate) eps: f32,
}

multiversion! {
/// RMSprop without momentum: g ← s·g + λθ; v ← αv + (1 − α)g²; θ ← θ − lr · g / (√v + ε).
pub(crate) rms_step(p: &mut [f32], g: &[f32], v: &mut [f32], k: RmsConsts) -> () {
    let c = 1.0 - k.alpha;
    let shrink = k.lr * k.dwd;
    for ((p, &g), v) in p.iter_mut().zip(g).zip(v.iter_mut()) {
        let g = *p * k.wd + g * k.scale;
        *p -= *p * shrink;
        *v = *v * k.alpha + g * g * c;
        *p -= g / (v.sqrt() + k.eps) * k.lr;
    }
}
}

multiversion! {
/// θ' ← (1 − τ)θ' + τθ, elementwise.
pub(crate) blend_into(target: &mut [f32], online: &[f32], tau: f32) -> () {
    let keep = 1.0 - tau;
    for (t, &o) in target.iter_mut().zip(online) {
        *t = *t * keep + o * tau;
    }
}
}

multiversion! {
/// Σ x² in f64 (eight partial sums, so it vectorises).
pub(crate) sum_squares(x: &[f32]) -> f64 {
    let mut acc = [0.0f64; 8];
    let chunks = x.chunks_exact(8);
    let rest = chunks.remainder();
    for c in chunks {
        for (a, &v) in acc.iter_mut().zip(c) {
            *a += f64::from(v) * f64::from(v);
        }
    }
    acc.iter().sum::<f64>() + rest.iter().map(|&v| f64::from(v) * f64::from(v)).sum::<f64>()
}
}
