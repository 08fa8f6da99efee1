//! Attention softmax with the scale, the causal mask and the key-padding mask folded in.

use super::{f32_data, CResult};
use crate::kernels::{exp_f32, for_rows};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, Layout, Shape, Tensor};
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

impl CustomOp1 for MaskedSoftmax {
    fn name(&self) -> &'static str {
        "llmctrl-masked-softmax"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s, l, self.name())?;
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
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        Ok(Some(
            res.apply_op2_no_bwd(&g, &SoftmaxBwd { scale: self.scale })?,
        ))
    }
}

/// dx = scale · y ∘ (g − Σ g∘y).
struct SoftmaxBwd {
    scale: f32,
}

impl CustomOp2 for SoftmaxBwd {
    fn name(&self) -> &'static str {
        "llmctrl-softmax-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let y = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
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
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// softmax(scale·x) over the last dimension restricted to the keys `mask` allows; masked
/// entries are exactly 0.
pub fn masked_softmax(x: &Tensor, scale: f64, mask: AttnMask) -> CResult<Tensor> {
    let x = x.contiguous()?;
    x.apply_op1(MaskedSoftmax {
        scale: scale as f32,
        mask,
    })
}
