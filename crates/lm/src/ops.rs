//! Autograd-safe kernels. candle-nn's fused `rms_norm`, `softmax_last_dim`, `rope*` and `sdpa`
//! have no backward and silently drop the gradient, so every fused op the model trains through
//! is a `CustomOp` here: a rayon CPU kernel for the forward pass and an explicit backward.
//! The backward passes are themselves kernels applied without autograd (no second order).

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

type CResult<T> = candle_core::Result<T>;

/// The contiguous f32 data of a CPU storage, or an error naming the op.
fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> CResult<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: only f32 tensors are supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{op}: input must be contiguous"),
    }
}

/// Parallelise over rows only when there is enough work to pay for the rayon dispatch.
const PAR_MIN_ELEMS: usize = 1 << 14;

fn for_rows<F>(out: &mut [f32], row_len: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync + Send,
{
    if out.len() >= PAR_MIN_ELEMS {
        out.par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    } else {
        out.chunks_mut(row_len)
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    }
}

// ---------------------------------------------------------------------------------------------
// RMSNorm: y = x / sqrt(mean(x²) + eps) · w, over the last dimension.

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let w = f32_data(s2, l2, self.name())?;
        let c = w.len();
        if l1.dims().last() != Some(&c) {
            bail!("rms_norm: last dim of {:?} != weight len {c}", l1.dims());
        }
        let mut out = vec![0f32; x.len()];
        let eps = self.eps;
        for_rows(&mut out, c, |r, o| {
            let xr = &x[r * c..(r + 1) * c];
            let ms = xr.iter().map(|v| v * v).sum::<f32>() / c as f32;
            let inv = 1.0 / (ms + eps).sqrt();
            for i in 0..c {
                o[i] = xr[i] * inv * w[i];
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &RmsNormDx { eps: self.eps })?;
        let dw = x.apply_op2_no_bwd(&g, &RmsNormDw { eps: self.eps })?;
        Ok((Some(dx), Some(dw)))
    }
}

/// dx = r·(g∘w − n·mean(g∘w∘n)) with r = 1/sqrt(mean(x²)+eps), n = x·r.
struct RmsNormDx {
    eps: f32,
}

impl CustomOp3 for RmsNormDx {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm-dx"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let w = f32_data(s2, l2, self.name())?;
        let g = f32_data(s3, l3, self.name())?;
        let c = w.len();
        let mut out = vec![0f32; x.len()];
        let eps = self.eps;
        for_rows(&mut out, c, |r, o| {
            let xr = &x[r * c..(r + 1) * c];
            let gr = &g[r * c..(r + 1) * c];
            let ms = xr.iter().map(|v| v * v).sum::<f32>() / c as f32;
            let inv = 1.0 / (ms + eps).sqrt();
            let mut dot = 0f32;
            for i in 0..c {
                dot += gr[i] * w[i] * xr[i] * inv;
            }
            let mean = dot / c as f32;
            for i in 0..c {
                o[i] = inv * (gr[i] * w[i] - xr[i] * inv * mean);
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// dw_i = Σ_rows g_i · x_i · r.
struct RmsNormDw {
    eps: f32,
}

impl CustomOp2 for RmsNormDw {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm-dw"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
        let c = *l1.dims().last().unwrap_or(&1);
        let rows = x.len() / c.max(1);
        let eps = self.eps;
        let partial = |range: std::ops::Range<usize>| {
            let mut acc = vec![0f32; c];
            for r in range {
                let xr = &x[r * c..(r + 1) * c];
                let gr = &g[r * c..(r + 1) * c];
                let ms = xr.iter().map(|v| v * v).sum::<f32>() / c as f32;
                let inv = 1.0 / (ms + eps).sqrt();
                for i in 0..c {
                    acc[i] += gr[i] * xr[i] * inv;
                }
            }
            acc
        };
        let chunk = 64usize;
        let n_chunks = rows.div_ceil(chunk);
        let out = (0..n_chunks)
            .into_par_iter()
            .map(|k| partial(k * chunk..((k + 1) * chunk).min(rows)))
            .reduce(
                || vec![0f32; c],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                    a
                },
            );
        Ok((CpuStorage::F32(out), Shape::from(c)))
    }
}

/// RMSNorm over the last dimension with a backward pass for both `x` and `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
    let x = x.contiguous()?;
    x.apply_op2(weight, RmsNorm { eps: eps as f32 })
}

// ---------------------------------------------------------------------------------------------
// Rotary position embedding, half-split ("rotate_half") convention of HF Qwen/Llama:
// out[i] = x[i]·cos θ_i − x[i+D/2]·sin θ_i ; out[i+D/2] = x[i+D/2]·cos θ_i + x[i]·sin θ_i,
// θ_i = pos · theta^(−2i/D).

/// Cos/sin tables for one batch of positions, shared by q and k.
#[derive(Clone)]
pub struct RopeTable {
    cos: Arc<Vec<f32>>,
    sin: Arc<Vec<f32>>,
    half: usize,
    n_positions: usize,
}

impl RopeTable {
    /// `positions` lists the position of each (batch, time) slot, batch-major.
    pub fn new(positions: &[usize], head_dim: usize, theta: f64) -> Self {
        let half = head_dim / 2;
        // inv_freq in f32 as transformers computes it, so long positions round the same way.
        let inv_freq: Vec<f32> = (0..half)
            .map(|i| 1.0 / (theta.powf((2 * i) as f64 / head_dim as f64)) as f32)
            .collect();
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

    /// Rotate `x` of shape (B, T, H, D), B·T equal to the number of positions of the table.
    pub fn apply(&self, x: &Tensor) -> CResult<Tensor> {
        let x = x.contiguous()?;
        let dims = x.dims();
        if dims.len() != 4 || dims[0] * dims[1] != self.n_positions || dims[3] != 2 * self.half {
            bail!(
                "rope: input {:?} does not match {} positions of head_dim {}",
                dims,
                self.n_positions,
                2 * self.half
            );
        }
        x.apply_op1(RopeOp {
            table: self.clone(),
            heads: dims[2],
            inverse: false,
        })
    }
}

struct RopeOp {
    table: RopeTable,
    heads: usize,
    /// Rotation by −θ: the transpose of the rotation, hence its backward pass.
    inverse: bool,
}

impl CustomOp1 for RopeOp {
    fn name(&self) -> &'static str {
        "llmctrl-rope"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s, l, self.name())?;
        let half = self.table.half;
        let d = 2 * half;
        let heads = self.heads;
        let sign = if self.inverse { -1.0f32 } else { 1.0 };
        let (cos, sin) = (&self.table.cos, &self.table.sin);
        let mut out = vec![0f32; x.len()];
        for_rows(&mut out, d, |r, o| {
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
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        let inv = RopeOp {
            table: self.table.clone(),
            heads: self.heads,
            inverse: !self.inverse,
        };
        Ok(Some(g.apply_op1_no_bwd(&inv)?))
    }
}

// ---------------------------------------------------------------------------------------------
// Attention softmax with the scale, the causal mask and the key-padding mask folded in.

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
                    let e = (xr[j] * scale - max).exp();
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

// ---------------------------------------------------------------------------------------------
// Cross-entropy per row: loss_i = w_i · (logsumexp(z_i) − z_i[t_i]).

struct CrossEntropy {
    targets: Arc<Vec<u32>>,
    weights: Arc<Vec<f32>>,
}

impl CustomOp1 for CrossEntropy {
    fn name(&self) -> &'static str {
        "llmctrl-cross-entropy"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CResult<(CpuStorage, Shape)> {
        let z = f32_data(s, l, self.name())?;
        let v = *l.dims().last().unwrap_or(&1);
        let n = z.len() / v;
        if self.targets.len() != n || self.weights.len() != n {
            bail!(
                "cross_entropy: {} rows but {} targets",
                n,
                self.targets.len()
            );
        }
        if let Some(&t) = self.targets.iter().find(|&&t| t as usize >= v) {
            bail!("cross_entropy: target id {t} outside the vocabulary of {v}");
        }
        let out: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|r| {
                let w = self.weights[r];
                if w == 0.0 {
                    return 0.0;
                }
                let zr = &z[r * v..(r + 1) * v];
                w * (log_sum_exp(zr) - zr[self.targets[r] as usize])
            })
            .collect();
        Ok((CpuStorage::F32(out), Shape::from(n)))
    }

    fn bwd(&self, z: &Tensor, _res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        Ok(Some(z.apply_op2_no_bwd(
            &g,
            &CrossEntropyBwd {
                targets: self.targets.clone(),
                weights: self.weights.clone(),
            },
        )?))
    }
}

pub(crate) fn log_sum_exp(z: &[f32]) -> f32 {
    let max = z.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    let s: f32 = z.iter().map(|x| (x - max).exp()).sum();
    max + s.ln()
}

/// dz_i = g_i · w_i · (softmax(z_i) − onehot(t_i)).
struct CrossEntropyBwd {
    targets: Arc<Vec<u32>>,
    weights: Arc<Vec<f32>>,
}

impl CustomOp2 for CrossEntropyBwd {
    fn name(&self) -> &'static str {
        "llmctrl-cross-entropy-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let z = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
        let v = *l1.dims().last().unwrap_or(&1);
        let mut out = vec![0f32; z.len()];
        for_rows(&mut out, v, |r, o| {
            let k = g[r] * self.weights[r];
            if k == 0.0 {
                return;
            }
            let zr = &z[r * v..(r + 1) * v];
            let lse = log_sum_exp(zr);
            for j in 0..v {
                o[j] = k * (zr[j] - lse).exp();
            }
            o[self.targets[r] as usize] -= k;
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Per-row weighted cross-entropy of `logits` (N, V) against `targets`; returns (N,).
/// A weight of 0 removes a row (prompt or padding token) from loss and gradient.
pub fn cross_entropy_rows(logits: &Tensor, targets: &[u32], weights: &[f32]) -> CResult<Tensor> {
    let logits = logits.contiguous()?;
    logits.apply_op1(CrossEntropy {
        targets: Arc::new(targets.to_vec()),
        weights: Arc::new(weights.to_vec()),
    })
}

// ---------------------------------------------------------------------------------------------
// Frozen linear: candle's matmul backward always computes the weight gradient. A frozen layer
// computes its output without autograd and re-attaches only dL/dx = g·W.

struct AttachInputGrad {
    /// (out, in)
    weight: Tensor,
}

impl CustomOp2 for AttachInputGrad {
    fn name(&self) -> &'static str {
        "llmctrl-frozen-linear"
    }

    fn cpu_fwd(
        &self,
        _s1: &CpuStorage,
        _l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let y = f32_data(s2, l2, self.name())?;
        Ok((CpuStorage::F32(y.to_vec()), l2.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        _y: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let out = self.weight.dim(0)?;
        let g2 = g.contiguous()?.reshape(((), out))?;
        let dx = g2.matmul(&self.weight)?.reshape(x.shape())?;
        Ok((Some(dx), None))
    }
}

/// x·Wᵀ for (…, in) → (…, out) where `weight` (out, in) gets no gradient.
pub fn frozen_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    // The weight may be a Var: detach it so no path from the loss reaches it.
    let weight = weight.detach();
    let y = plain_matmul(&x.detach(), &weight)?;
    if !x.track_op() {
        return Ok(y);
    }
    x.apply_op2(&y, AttachInputGrad { weight })
}

/// x·Wᵀ for (…, in) → (…, out) with ordinary autograd.
pub fn plain_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().unwrap_or(&1);
    let out = weight.dim(0)?;
    let x2 = x.reshape(((), inp))?;
    let y = x2.matmul(&weight.t()?)?;
    let mut od = dims;
    if let Some(l) = od.last_mut() {
        *l = out;
    }
    y.reshape(od)
}
