//! Attention softmax with the scale, the causal mask and the key-padding mask folded in.

use super::{CResult, F32Op1, F32Op2, F32};
use crate::kernels::{exp_f32, for_rows};
use candle_core::{bail, Layout, Shape, Tensor};
use std::sync::Arc;

/// Which keys each query row may see.
#[derive(Clone)]
pub struct AttnMask {
    /// Queries per head (the innermost row index of the score tensor).
    pub q_len: usize,
    /// Position of the first query relative to the first key (0 without a cache).
    pub q_offset: usize,
    /// Score rows per batch element (kv_heads × group × q_len).
    pub rows_per_batch: usize,
    /// Optional (B, Tk) flags, 1 = real token, 0 = padding.
    pub key_mask: Option<Arc<Vec<u8>>>,
}

struct MaskedSoftmax {
    scale: f32,
    mask: AttnMask,
}

impl F32Op1 for MaskedSoftmax {
    const NAME: &'static str = "llmctrl-masked-softmax";

    fn fwd(&self, x: &[f32], l: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let tk = *l.dims().last().unwrap_or(&1);
        let m = &self.mask;
        if let Some(km) = &m.key_mask {
            let batches = x.len() / tk / m.rows_per_batch.max(1);
            if km.len() != batches * tk {
                bail!(
                    "masked_softmax: key mask has {} flags, expected {}",
                    km.len(),
                    batches * tk
                );
            }
        }
        let scale = self.scale;
        let mut out = vec![0f32; x.len()];
        for_rows(&mut out, tk, |r, o| {
            let b = r / m.rows_per_batch;
            let qpos = r % m.q_len + m.q_offset;
            let last = qpos.min(tk - 1);
            let xr = &x[r * tk..(r + 1) * tk];
            let allowed = |j: usize| match &m.key_mask {
                Some(km) => km[b * tk + j] != 0,
                None => true,
            };
            let mut max = f32::NEG_INFINITY;
            for (j, &v) in xr[..=last].iter().enumerate() {
                if allowed(j) {
                    max = max.max(v * scale);
                }
            }
            if max == f32::NEG_INFINITY {
                // A query that sees no key (a padding query) attends to nothing.
                return;
            }
            let mut sum = 0f32;
            for j in 0..=last {
                if allowed(j) {
                    let e = exp_f32(xr[j] * scale - max);
                    o[j] = e;
                    sum += e;
                }
            }
            let inv = 1.0 / sum;
            for v in o[..=last].iter_mut() {
                *v *= inv;
            }
        });
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        Ok(Some(res.apply_op2_no_bwd(
            &g,
            &F32(SoftmaxBwd { scale: self.scale }),
        )?))
    }
}

/// dx = scale · y ∘ (g − Σ g∘y).
struct SoftmaxBwd {
    scale: f32,
}

impl F32Op2 for SoftmaxBwd {
    const NAME: &'static str = "llmctrl-softmax-bwd";

    fn fwd(&self, y: &[f32], l1: &Layout, g: &[f32], _l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let n = *l1.dims().last().unwrap_or(&1);
        let scale = self.scale;
        let mut out = vec![0f32; y.len()];
        for_rows(&mut out, n, |r, o| {
            let yr = &y[r * n..(r + 1) * n];
            let gr = &g[r * n..(r + 1) * n];
            let dot: f32 = yr.iter().zip(gr).map(|(a, b)| a * b).sum();
            for j in 0..n {
                o[j] = scale * yr[j] * (gr[j] - dot);
            }
        });
        Ok((out, l1.shape().clone()))
    }
}

/// softmax(scale·x) over the last dimension restricted to the keys `mask` allows; masked
/// entries are exactly 0.
pub fn masked_softmax(x: &Tensor, scale: f64, mask: AttnMask) -> CResult<Tensor> {
    let x = x.contiguous()?;
    x.apply_op1(F32(MaskedSoftmax {
        scale: scale as f32,
        mask,
    }))
}
