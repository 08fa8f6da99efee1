//! Rotary position embedding, half-split ("rotate_half") convention of HF Qwen/Llama
//! (Su et al., "RoFormer", 2021, with the halves paired instead of neighbours):
//! out[i] = x[i]·cos θ_i − x[i+D/2]·sin θ_i ; out[i+D/2] = x[i+D/2]·cos θ_i + x[i]·sin θ_i,
//! θ_i = pos · theta^(−2i/D).

use super::rows::for_rows;
use std::sync::Arc;

/// θ_i / pos = theta^(−2i/D) for i < D/2, in f32 as transformers computes it, so long
/// positions round the same way.
pub fn inv_freq(head_dim: usize, theta: f64) -> Vec<f32> {
    (0..head_dim / 2)
        .map(|i| 1.0 / (theta.powf((2 * i) as f64 / head_dim as f64)) as f32)
        .collect()
}

/// Cos/sin tables for one batch of positions, shared by q and k.
#[derive(Clone)]
pub struct RopeTable {
    pub(crate) cos: Arc<Vec<f32>>,
    pub(crate) sin: Arc<Vec<f32>>,
    pub(crate) half: usize,
    pub(crate) n_positions: usize,
}

impl RopeTable {
    /// `positions` lists the position of each (batch, time) slot, batch-major.
    pub fn new(positions: &[usize], head_dim: usize, theta: f64) -> Self {
        let half = head_dim / 2;
        let inv_freq = inv_freq(head_dim, theta);
        let mut cos = Vec::with_capacity(positions.len() * half);
        let mut sin = Vec::with_capacity(positions.len() * half);
        for &p in positions {
            for &f in &inv_freq {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        RopeTable {
            cos: Arc::new(cos),
            sin: Arc::new(sin),
            half,
            n_positions: positions.len(),
        }
    }

    /// out ← x rotated (by −θ when `inverse`, the backward pass) for x laid out as
    /// (positions, heads, D).
    pub(crate) fn rotate(&self, x: &[f32], heads: usize, inverse: bool, out: &mut [f32]) {
        let half = self.half;
        let d = 2 * half;
        let sign = if inverse { -1.0f32 } else { 1.0 };
        let (cos, sin) = (&self.cos, &self.sin);
        for_rows(out, d, |r, o| {
            let slot = r / heads;
            let c = &cos[slot * half..(slot + 1) * half];
            let sn = &sin[slot * half..(slot + 1) * half];
            let xr = &x[r * d..(r + 1) * d];
            for i in 0..half {
                let (a, b) = (xr[i], xr[i + half]);
                let s = sign * sn[i];
                o[i] = a * c[i] - b * s;
                o[i + half] = b * c[i] + a * s;
            }
        });
    }
}
