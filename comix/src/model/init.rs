//! Seeded weight initialisation (docs/design.md "The agent network"), generated on our own RNG so that one `u64`
//! seed gives the same network on every backend and every run.
//!
//! burn's initialisers draw from a backend-global RNG, which a caller cannot seed per network;
//! so every value is drawn here from a [`Xoshiro256PlusPlus`] and the parameters are built from
//! the data. Matrices are produced in PyTorch's `[out, in]` orientation (which matters only for
//! the orthogonal init) and stored transposed, `[in, out]`, as our layers multiply `x · W`.

use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// How a weight matrix is initialised; biases follow from it (see [`Init::bias`]).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) enum WeightInit {
    /// Kaiming-normal, fan_in, gain √2: N(0, 2/fan_in); zero bias.
    KaimingNormal,
    /// Xavier-normal: N(0, 2/(fan_in + fan_out)); zero bias.
    XavierNormal,
    /// Orthogonal (gain 1) over the whole `[out, in]` matrix; zero bias.
    Orthogonal,
    /// PyTorch's `nn.Linear` default: weight and bias U(±1/√fan_in).
    TorchDefault,
}

/// The one RNG every initial weight of a network is drawn from.
pub(crate) struct Init {
    rng: Xoshiro256PlusPlus,
    /// Zeros everywhere, no drawing: for a network whose weights are about to be loaded
    /// (the orthogonal init of big matrices costs seconds).
    blank: bool,
}

impl Init {
    pub(crate) fn new(seed: u64) -> Self {
        Self {
            rng: Xoshiro256PlusPlus::seed_from_u64(seed),
            blank: false,
        }
    }

    /// An initialiser that produces zeros (shapes only).
    pub(crate) fn blank() -> Self {
        Self {
            rng: Xoshiro256PlusPlus::seed_from_u64(0),
            blank: true,
        }
    }

    /// `len` draws of N(0, std²) (Box–Muller on f64).
    pub(crate) fn normal(&mut self, len: usize, std: f64) -> Vec<f32> {
        let mut out = Vec::with_capacity(len + 1);
        while out.len() < len {
            // u1 in (0, 1] so that ln(u1) is finite.
            let u1: f64 = 1.0 - self.rng.random::<f64>();
            let u2: f64 = self.rng.random::<f64>();
            let r = (-2.0 * u1.ln()).sqrt();
            let theta = std::f64::consts::TAU * u2;
            out.push((std * r * theta.cos()) as f32);
            out.push((std * r * theta.sin()) as f32);
        }
        out.truncate(len);
        out
    }

    /// `len` draws of U(−bound, bound).
    pub(crate) fn uniform(&mut self, len: usize, bound: f64) -> Vec<f32> {
        (0..len)
            .map(|_| ((self.rng.random::<f64>() * 2.0 - 1.0) * bound) as f32)
            .collect()
    }

    /// A `[rows, cols]` row-major matrix with orthonormal rows (rows ≤ cols) or orthonormal
    /// columns (rows > cols), as `torch.nn.init.orthogonal_`: QR of a Gaussian matrix with the
    /// signs fixed so that R has a positive diagonal (modified Gram–Schmidt gives that directly).
    pub(crate) fn orthogonal(&mut self, rows: usize, cols: usize) -> Vec<f32> {
        // Work on the tall orientation [m, k], m ≥ k, orthonormalising its k columns.
        let (m, k) = if rows >= cols {
            (rows, cols)
        } else {
            (cols, rows)
        };
        let g = self.normal(m * k, 1.0);
        // Column-major copy in f64: q[c] is column c (length m).
        let mut q: Vec<Vec<f64>> = (0..k)
            .map(|c| (0..m).map(|r| f64::from(g[r * k + c])).collect())
            .collect();
        for c in 0..k {
            let (done, rest) = q.split_at_mut(c);
            let col = &mut rest[0];
            for prev in done.iter() {
                let dot = dot(col, prev);
                for (v, p) in col.iter_mut().zip(prev) {
                    *v -= dot * p;
                }
            }
            let norm = dot(col, col).sqrt().max(1e-12);
            for v in col.iter_mut() {
                *v /= norm;
            }
        }
        let mut out = vec![0.0f32; rows * cols];
        for (c, col) in q.iter().enumerate() {
            for (r, v) in col.iter().enumerate() {
                // Tall [m, k]: element (r, c). If we transposed, it is element (c, r) of the result.
                let idx = if rows >= cols {
                    r * cols + c
                } else {
                    c * cols + r
                };
                out[idx] = *v as f32;
            }
        }
        out
    }

    /// A weight matrix in our `[in, out]` layout (row-major), drawn as `init` prescribes.
    pub(crate) fn weight(&mut self, init: WeightInit, d_in: usize, d_out: usize) -> Vec<f32> {
        if self.blank {
            return vec![0.0; d_in * d_out];
        }
        match init {
            WeightInit::KaimingNormal => self.normal(d_in * d_out, (2.0 / d_in as f64).sqrt()),
            WeightInit::XavierNormal => {
                self.normal(d_in * d_out, (2.0 / (d_in + d_out) as f64).sqrt())
            }
            WeightInit::TorchDefault => self.uniform(d_in * d_out, 1.0 / (d_in as f64).sqrt()),
            WeightInit::Orthogonal => transpose(&self.orthogonal(d_out, d_in), d_out, d_in),
        }
    }

    /// The bias that goes with a weight initialised by `init`.
    pub(crate) fn bias(&mut self, init: WeightInit, d_in: usize, d_out: usize) -> Vec<f32> {
        if self.blank {
            return vec![0.0; d_out];
        }
        match init {
            WeightInit::TorchDefault => self.uniform(d_out, 1.0 / (d_in as f64).sqrt()),
            _ => vec![0.0; d_out],
        }
    }
}

/// Dot product with 8 independent accumulators (so it vectorises; the orthogonal init of the
/// big Coordinator matrices is O(m·k²) of these).
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut acc = [0.0f64; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f64 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for ((s, &xv), &yv) in acc.iter_mut().zip(x).zip(y) {
            *s += xv * yv;
        }
    }
    acc.iter().sum::<f64>() + tail
}

/// Transpose a row-major `[rows, cols]` matrix.
pub(crate) fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; rows * cols];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = m[r * cols + c];
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gram(m: &[f32], rows: usize, cols: usize, by_rows: bool) -> Vec<f64> {
        let k = if by_rows { rows } else { cols };
        let mut g = vec![0.0; k * k];
        for a in 0..k {
            for b in 0..k {
                g[a * k + b] = if by_rows {
                    (0..cols)
                        .map(|c| f64::from(m[a * cols + c]) * f64::from(m[b * cols + c]))
                        .sum()
                } else {
                    (0..rows)
                        .map(|r| f64::from(m[r * cols + a]) * f64::from(m[r * cols + b]))
                        .sum()
                };
            }
        }
        g
    }

    #[test]
    fn orthogonal_is_orthonormal_both_ways() {
        let mut init = Init::new(3);
        // Tall (3H × in, as a GRU's stacked weight): orthonormal columns.
        let tall = init.orthogonal(12, 5);
        let g = gram(&tall, 12, 5, false);
        for a in 0..5 {
            for b in 0..5 {
                let want = if a == b { 1.0 } else { 0.0 };
                assert!(
                    (g[a * 5 + b] - want).abs() < 1e-5,
                    "tall gram[{a},{b}] = {}",
                    g[a * 5 + b]
                );
            }
        }
        // Wide: orthonormal rows.
        let wide = init.orthogonal(4, 9);
        let g = gram(&wide, 4, 9, true);
        for a in 0..4 {
            for b in 0..4 {
                let want = if a == b { 1.0 } else { 0.0 };
                assert!((g[a * 4 + b] - want).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn same_seed_same_values_and_normal_has_the_right_spread() {
        let a = Init::new(7).normal(20_000, 0.5);
        let b = Init::new(7).normal(20_000, 0.5);
        assert_eq!(a, b);
        let mean = a.iter().map(|&v| f64::from(v)).sum::<f64>() / a.len() as f64;
        let var = a
            .iter()
            .map(|&v| (f64::from(v) - mean).powi(2))
            .sum::<f64>()
            / a.len() as f64;
        assert!(mean.abs() < 0.02, "mean {mean}");
        assert!((var.sqrt() - 0.5).abs() < 0.02, "std {}", var.sqrt());
        assert_ne!(Init::new(8).normal(4, 1.0), Init::new(7).normal(4, 1.0));
    }
}
