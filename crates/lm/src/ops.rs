//! Autograd-safe kernels. candle-nn's fused `rms_norm`, `softmax_last_dim`, `rope*` and `sdpa`
//! have no backward and silently drop the gradient, so every fused op the model trains through
//! is a `CustomOp` here: a rayon CPU kernel for the forward pass and an explicit backward.
//! The backward passes are themselves kernels applied without autograd (no second order).

use crate::matmul::{mm, View};
use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

type CResult<T> = candle_core::Result<T>;

/// The contiguous f32 data of a CPU storage, or an error naming the op.
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> CResult<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: only f32 tensors are supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{op}: input must be contiguous"),
    }
}

/// Whether this CPU has AVX2 and FMA (checked once).
pub(crate) fn has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        static HAS: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
        *HAS.get_or_init(|| {
            std::arch::is_x86_feature_detected!("avx2")
                && std::arch::is_x86_feature_detected!("fma")
        })
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Parallelise over rows only when there is enough work to pay for the rayon dispatch.
const PAR_MIN_ELEMS: usize = 1 << 14;

pub(crate) fn for_rows<F>(out: &mut [f32], row_len: usize, f: F)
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

/// dst += src elementwise, on the pool when large.
pub(crate) fn add_assign(dst: &mut [f32], src: &[f32]) {
    if dst.len() >= PAR_MIN_ELEMS {
        dst.par_chunks_mut(4096)
            .zip(src.par_chunks(4096))
            .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d += s));
    } else {
        dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
    }
}

/// e^x to within 2 ulp for the softmax, cross-entropy and SiLU kernels. libm's `expf` is a
/// call per element; this branch-free form (Cephes' range reduction and polynomial, rounding
/// by the 1.5·2²³ trick) is inlined and vectorised by the compiler. Exactly 0 below −87.3.
#[inline(always)]
pub fn exp_f32(x: f32) -> f32 {
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const ROUND: f32 = 12_582_912.0; // 1.5 · 2^23
    const LN2_HI: f32 = 0.693_359_4;
    const LN2_LO: f32 = -2.121_944_4e-4;
    let xc = x.clamp(-87.3, 88.3);
    let n = (xc * LOG2E + ROUND) - ROUND;
    let r = xc - n * LN2_HI - n * LN2_LO;
    let mut p = 1.987_569_1e-4f32;
    p = p * r + 1.398_199_9e-3;
    p = p * r + 8.333_452e-3;
    p = p * r + 4.166_579_6e-2;
    p = p * r + 1.666_666_5e-1;
    p = p * r + 0.5;
    let y = p * r * r + r + 1.0;
    let scale = f32::from_bits(((n as i32 + 127) << 23) as u32);
    if x < -87.3 {
        0.0
    } else {
        y * scale
    }
}

/// max(xs), −∞ for an empty slice. Eight independent lanes, because a float `fold` is a serial
/// dependency chain the compiler may not reorder.
#[inline]
pub fn max_f32(xs: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::max_f32(xs) };
    }
    max_f32_portable(xs)
}

#[inline(always)]
fn max_f32_portable(xs: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = xs.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (l, &x) in lanes.iter_mut().zip(c) {
            *l = l.max(x);
        }
    }
    let mut m = lanes.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    for &x in tail {
        m = m.max(x);
    }
    m
}

/// xs ← e^(xs − m) in place; returns the sum of the new values (eight lanes, as `max_f32`).
#[inline]
pub fn exp_sub_sum(xs: &mut [f32], m: f32) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::exp_sub_sum(xs, m) };
    }
    exp_sub_sum_portable(xs, m)
}

#[inline(always)]
fn exp_sub_sum_portable(xs: &mut [f32], m: f32) -> f32 {
    let mut lanes = [0f32; 8];
    let mut chunks = xs.chunks_exact_mut(8);
    for c in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(c.iter_mut()) {
            *x = exp_f32(*x - m);
            *l += *x;
        }
    }
    let mut s: f32 = lanes.iter().sum();
    for x in chunks.into_remainder() {
        *x = exp_f32(*x - m);
        s += *x;
    }
    s
}

/// Σ aᵢ·bᵢ in eight lanes (see `max_f32`).
#[inline]
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::dot_f32(a, b) };
    }
    dot_f32_portable(a, b)
}

#[inline(always)]
fn dot_f32_portable(a: &[f32], b: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = ca
        .remainder()
        .iter()
        .zip(cb.remainder())
        .map(|(x, y)| x * y)
        .sum();
    for (x, y) in ca.zip(cb) {
        for i in 0..8 {
            lanes[i] += x[i] * y[i];
        }
    }
    lanes.iter().sum::<f32>() + tail
}

/// 1/sqrt(mean(x²) + eps), the RMSNorm factor of one row.
#[inline]
pub(crate) fn rms_factor(x: &[f32], eps: f32) -> f32 {
    1.0 / (dot_f32(x, x) / x.len() as f32 + eps).sqrt()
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
        rms_norm_rows(x, w, self.eps, &mut out);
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
        // A frozen (detached) weight needs no gradient: skip the reduction over all rows.
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&g, &RmsNormDw { eps: self.eps })?)
        } else {
            None
        };
        Ok((Some(dx), dw))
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
        let mut out = vec![0f32; x.len()];
        rms_norm_dx_rows(x, w, g, self.eps, &mut out, false);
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
        let out = rms_norm_dw_rows(x, g, self.eps, c);
        Ok((CpuStorage::F32(out), Shape::from(c)))
    }
}

/// Rows of `out` (the length of `w` each) ← x / sqrt(mean(x²) + eps) ∘ w.
pub(crate) fn rms_norm_rows(x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
    let c = w.len();
    for_rows(out, c, |r, o| {
        let xr = &x[r * c..(r + 1) * c];
        let inv = rms_factor(xr, eps);
        for i in 0..c {
            o[i] = xr[i] * inv * w[i];
        }
    });
}

/// dL/dx of RMSNorm for upstream `g`, row by row: r·(g∘w − n·mean(g∘w∘n)), n = x·r. Added into
/// `out` when `accumulate` (a residual branch), else written.
pub(crate) fn rms_norm_dx_rows(
    x: &[f32],
    w: &[f32],
    g: &[f32],
    eps: f32,
    out: &mut [f32],
    accumulate: bool,
) {
    let c = w.len();
    for_rows(out, c, |r, o| {
        let xr = &x[r * c..(r + 1) * c];
        let gr = &g[r * c..(r + 1) * c];
        let inv = rms_factor(xr, eps);
        let mut lanes = [0f32; 8];
        for i in 0..c {
            lanes[i % 8] += gr[i] * w[i] * xr[i];
        }
        let mean = lanes.iter().sum::<f32>() * inv / c as f32;
        if accumulate {
            for i in 0..c {
                o[i] += inv * (gr[i] * w[i] - xr[i] * inv * mean);
            }
        } else {
            for i in 0..c {
                o[i] = inv * (gr[i] * w[i] - xr[i] * inv * mean);
            }
        }
    });
}

/// dL/dw of RMSNorm: Σ over rows of g ∘ x · r, for rows of length `c`.
pub(crate) fn rms_norm_dw_rows(x: &[f32], g: &[f32], eps: f32, c: usize) -> Vec<f32> {
    let rows = x.len() / c.max(1);
    {
        let partial = |range: std::ops::Range<usize>| {
            let mut acc = vec![0f32; c];
            for r in range {
                let xr = &x[r * c..(r + 1) * c];
                let gr = &g[r * c..(r + 1) * c];
                let inv = rms_factor(xr, eps);
                for i in 0..c {
                    acc[i] += gr[i] * xr[i] * inv;
                }
            }
            acc
        };
        let chunk = 64usize;
        let n_chunks = rows.div_ceil(chunk);
        (0..n_chunks)
            .into_par_iter()
            .map(|k| partial(k * chunk..((k + 1) * chunk).min(rows)))
            .reduce(
                || vec![0f32; c],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                    a
                },
            )
    }
}

/// RMSNorm over the last dimension with a backward pass for both `x` and `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
    let x = x.contiguous()?;
    let op = RmsNorm { eps: eps as f32 };
    if x.track_op() || weight.track_op() {
        x.apply_op2(weight, op)
    } else {
        x.apply_op2_no_bwd(weight, &op)
    }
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
        let mut out = vec![0f32; x.len()];
        self.table.rotate(x, self.heads, self.inverse, &mut out);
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

#[inline]
pub(crate) fn log_sum_exp(z: &[f32]) -> f32 {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::log_sum_exp(z) };
    }
    log_sum_exp_portable(z)
}

#[inline(always)]
fn log_sum_exp_portable(z: &[f32]) -> f32 {
    let max = max_f32(z);
    let mut lanes = [0f32; 8];
    let chunks = z.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (l, &x) in lanes.iter_mut().zip(c) {
            *l += exp_f32(x - max);
        }
    }
    let s: f32 = lanes.iter().sum::<f32>() + tail.iter().map(|&x| exp_f32(x - max)).sum::<f32>();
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
                o[j] = k * exp_f32(zr[j] - lse);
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
// SwiGLU: y = silu(g) ∘ u, one pass forward and one backward (candle composes SiLU's backward
// from eight elementwise passes over the (B, T, intermediate) tensors).

#[inline(always)]
fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

struct SwiGlu;

impl CustomOp2 for SwiGlu {
    fn name(&self) -> &'static str {
        "llmctrl-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let g = f32_data(s1, l1, self.name())?;
        let u = f32_data(s2, l2, self.name())?;
        if l1.dims() != l2.dims() {
            bail!("swiglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims());
        }
        let mut out = vec![0f32; g.len()];
        let row = *l1.dims().last().unwrap_or(&1);
        swiglu_rows(g, u, row, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // (2, …): [dL/dg, dL/du]
        let both = g.apply_op3_no_bwd(u, &grad, &SwiGluBwd)?;
        Ok((Some(both.get(0)?), Some(both.get(1)?)))
    }
}

/// dg = dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du = dy ∘ silu(g); stacked as (2, …).
struct SwiGluBwd;

impl CustomOp3 for SwiGluBwd {
    fn name(&self) -> &'static str {
        "llmctrl-swiglu-bwd"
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
        let g = f32_data(s1, l1, self.name())?;
        let u = f32_data(s2, l2, self.name())?;
        let dy = f32_data(s3, l3, self.name())?;
        let n = g.len();
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        let row = *l1.dims().last().unwrap_or(&1);
        swiglu_bwd_rows(g, u, dy, row, dg, du);
        let mut dims = vec![2];
        dims.extend_from_slice(l1.dims());
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// out ← silu(g) ∘ u for rows of length `row`.
pub(crate) fn swiglu_rows(g: &[f32], u: &[f32], row: usize, out: &mut [f32]) {
    for_rows(out, row, |r, o| {
        let span = r * row..(r + 1) * row;
        swiglu_row(&g[span.clone()], &u[span], o);
    });
}

#[inline]
fn swiglu_row(g: &[f32], u: &[f32], out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::swiglu_row(g, u, out) };
    }
    swiglu_row_portable(g, u, out)
}

#[inline(always)]
pub(crate) fn swiglu_row_portable(g: &[f32], u: &[f32], out: &mut [f32]) {
    for ((y, &a), &b) in out.iter_mut().zip(g).zip(u) {
        *y = a * sigmoid(a) * b;
    }
}

#[inline]
fn swiglu_bwd_row(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if has_avx2_fma() {
        // SAFETY: AVX2 and FMA were detected on this CPU at run time.
        return unsafe { simd::swiglu_bwd_row(g, u, dy, dg, du) };
    }
    swiglu_bwd_row_portable(g, u, dy, dg, du)
}

#[inline(always)]
fn swiglu_bwd_row_portable(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
    let n = g
        .len()
        .min(u.len())
        .min(dy.len())
        .min(dg.len())
        .min(du.len());
    for j in 0..n {
        let sg = sigmoid(g[j]);
        let silu = g[j] * sg;
        du[j] = dy[j] * silu;
        dg[j] = dy[j] * u[j] * (sg + silu * (1.0 - sg));
    }
}

/// dg ← dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du ← dy ∘ silu(g).
pub(crate) fn swiglu_bwd_rows(
    g: &[f32],
    u: &[f32],
    dy: &[f32],
    row: usize,
    dg: &mut [f32],
    du: &mut [f32],
) {
    let n = g.len();
    {
        let kernel = |(r, (dgr, dur)): (usize, (&mut [f32], &mut [f32]))| {
            let span = r * row..(r + 1) * row;
            swiglu_bwd_row(&g[span.clone()], &u[span.clone()], &dy[span], dgr, dur);
        };
        if n >= PAR_MIN_ELEMS {
            dg.par_chunks_mut(row)
                .zip(du.par_chunks_mut(row))
                .enumerate()
                .for_each(kernel);
        } else {
            dg.chunks_mut(row)
                .zip(du.chunks_mut(row))
                .enumerate()
                .for_each(kernel);
        }
    }
}

/// silu(gate) ∘ up, elementwise, differentiable in both.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
    let (gate, up) = (gate.contiguous()?, up.contiguous()?);
    if gate.track_op() || up.track_op() {
        gate.apply_op2(&up, SwiGlu)
    } else {
        gate.apply_op2_no_bwd(&up, &SwiGlu)
    }
}

// ---------------------------------------------------------------------------------------------
// Linear: y = x·Wᵀ as one op. Through candle's matmul the weight enters as a transposed view,
// so its gradient arrives transposed and is accumulated by a strided add, and candle always
// computes the weight gradient, so a frozen layer (LoRA) would cost as much as a trained one.
// Here the backward pass writes dL/dx = g·W and, only when the weight trains, dL/dW = gᵀ·x
// straight into contiguous (N, in) and (out, in) buffers.

/// y (rows, out) = x (rows, inp) · Wᵀ for W (out, inp); element (i, o) of Wᵀ is W[o, i].
pub(crate) fn linear_fwd(x: &[f32], w: &[f32], rows: usize, inp: usize, out: usize, y: &mut [f32]) {
    let (xv, wt) = (View::new(x, 0, inp, 1), View::new(w, 0, 1, inp));
    mm(y, 0, out, false, xv, wt, rows, out, inp, 1.0, true);
}

/// dx (rows, inp) (+)= g (rows, out) · W (out, inp).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_dx(
    g: &[f32],
    w: &[f32],
    rows: usize,
    out: usize,
    inp: usize,
    dx: &mut [f32],
    accumulate: bool,
) {
    let (gv, wv) = (View::new(g, 0, out, 1), View::new(w, 0, inp, 1));
    mm(dx, 0, inp, accumulate, gv, wv, rows, inp, out, 1.0, true);
}

/// dW (out, inp) (+)= gᵀ (out, rows) · x (rows, inp).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_dw(
    g: &[f32],
    x: &[f32],
    rows: usize,
    out: usize,
    inp: usize,
    dw: &mut [f32],
    accumulate: bool,
) {
    let (gt, xv) = (View::new(g, 0, 1, out), View::new(x, 0, inp, 1));
    mm(dw, 0, inp, accumulate, gt, xv, out, inp, rows, 1.0, true);
}

struct LinearOp {
    /// Compute dL/dW in the backward pass (false for a frozen weight).
    weight_grad: bool,
}

impl CustomOp2 for LinearOp {
    fn name(&self) -> &'static str {
        "llmctrl-linear"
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
        let (rows, inp) = l1.shape().dims2()?;
        let (out, win) = l2.shape().dims2()?;
        if win != inp {
            bail!("linear: input has {inp} features, weight expects {win}");
        }
        let mut y = vec![0f32; rows * out];
        linear_fwd(x, w, rows, inp, out, &mut y);
        Ok((CpuStorage::F32(y), Shape::from((rows, out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = g.apply_op2_no_bwd(w, &LinearDx)?;
        let dw = if self.weight_grad {
            Some(g.apply_op2_no_bwd(x, &LinearDw)?)
        } else {
            None
        };
        Ok((Some(dx), dw))
    }
}

/// dL/dx = g (N, out) · W (out, in).
struct LinearDx;

impl CustomOp2 for LinearDx {
    fn name(&self) -> &'static str {
        "llmctrl-linear-dx"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let g = f32_data(s1, l1, self.name())?;
        let w = f32_data(s2, l2, self.name())?;
        let (rows, out) = l1.shape().dims2()?;
        let (_, inp) = l2.shape().dims2()?;
        let mut dx = vec![0f32; rows * inp];
        linear_dx(g, w, rows, out, inp, &mut dx, false);
        Ok((CpuStorage::F32(dx), Shape::from((rows, inp))))
    }
}

/// dL/dW = gᵀ (out, N) · x (N, in).
struct LinearDw;

impl CustomOp2 for LinearDw {
    fn name(&self) -> &'static str {
        "llmctrl-linear-dw"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let g = f32_data(s1, l1, self.name())?;
        let x = f32_data(s2, l2, self.name())?;
        let (rows, out) = l1.shape().dims2()?;
        let (_, inp) = l2.shape().dims2()?;
        let mut dw = vec![0f32; out * inp];
        linear_dw(g, x, rows, out, inp, &mut dw, false);
        Ok((CpuStorage::F32(dw), Shape::from((out, inp))))
    }
}

fn linear(x: &Tensor, weight: &Tensor, weight_grad: bool) -> CResult<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().unwrap_or(&1);
    let out = weight.dim(0)?;
    let x2 = x.reshape(((), inp))?.contiguous()?;
    let weight = weight.contiguous()?;
    let op = LinearOp { weight_grad };
    let y = if x2.track_op() || (weight_grad && weight.track_op()) {
        x2.apply_op2(&weight, op)?
    } else {
        x2.apply_op2_no_bwd(&weight, &op)?
    };
    let mut od = dims;
    if let Some(l) = od.last_mut() {
        *l = out;
    }
    y.reshape(od)
}

/// x·Wᵀ for (…, in) → (…, out) where `weight` (out, in) gets no gradient; dL/dx still flows.
pub fn frozen_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    // The weight may be a Var: detach it so no path from the loss reaches it.
    linear(x, &weight.detach(), false)
}

/// x·Wᵀ for (…, in) → (…, out), differentiable in x and W.
pub fn plain_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    linear(x, weight, true)
}

#[cfg(test)]
mod exp_tests {
    use super::{dot_f32, exp_f32, exp_sub_sum, log_sum_exp, max_f32};

    /// The AVX2 kernels against the portable ones, on lengths that leave a scalar tail.
    #[test]
    #[cfg(target_arch = "x86_64")]
    fn simd_kernels_match_portable() {
        use super::*;
        if !has_avx2_fma() {
            eprintln!("no AVX2/FMA on this CPU: nothing to compare");
            return;
        }
        for n in [1usize, 7, 8, 9, 100, 1027] {
            let g: Vec<f32> = (0..n)
                .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.21)
                .collect();
            let u: Vec<f32> = (0..n).map(|i| ((i * 11 % 17) as f32 - 8.0) * 0.3).collect();
            let y: Vec<f32> = (0..n).map(|i| ((i * 5 % 13) as f32 - 6.0) * 0.1).collect();
            let close = |a: &[f32], b: &[f32], what: &str| {
                for (i, (x, y)) in a.iter().zip(b).enumerate() {
                    assert!(
                        (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
                        "{what}[{i}] n={n}: {x} vs {y}"
                    );
                }
            };
            // SAFETY (all calls below): AVX2 and FMA were detected above.
            unsafe {
                assert_eq!(simd::max_f32(&g), max_f32_portable(&g));
                let (mut a, mut b) = (g.clone(), g.clone());
                let m = max_f32_portable(&g);
                let (sa, sb) = (
                    simd::exp_sub_sum(&mut a, m),
                    exp_sub_sum_portable(&mut b, m),
                );
                close(&a, &b, "exp_sub_sum");
                close(&[sa], &[sb], "exp_sub_sum total");
                close(&[simd::dot_f32(&g, &u)], &[dot_f32_portable(&g, &u)], "dot");
                close(
                    &[simd::log_sum_exp(&g)],
                    &[log_sum_exp_portable(&g)],
                    "log_sum_exp",
                );
                let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
                simd::swiglu_row(&g, &u, &mut a);
                swiglu_row_portable(&g, &u, &mut b);
                close(&a, &b, "swiglu");
                let (mut ga, mut ua, mut gb, mut ub) =
                    (vec![0f32; n], vec![0f32; n], vec![0f32; n], vec![0f32; n]);
                simd::swiglu_bwd_row(&g, &u, &y, &mut ga, &mut ua);
                swiglu_bwd_row_portable(&g, &u, &y, &mut gb, &mut ub);
                close(&ga, &gb, "swiglu dg");
                close(&ua, &ub, "swiglu du");
            }
        }
    }

    /// The dispatched reductions (AVX2 where the CPU has it) against f64 arithmetic, on a
    /// length that leaves a scalar tail.
    #[test]
    fn reductions_match_f64() {
        let xs: Vec<f32> = (0..1003)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.13)
            .collect();
        let ys: Vec<f32> = (0..1003)
            .map(|i| ((i * 11 % 17) as f32 - 8.0) * 0.2)
            .collect();
        let max = xs.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(max_f32(&xs), max);
        let want: f64 = xs.iter().map(|&x| ((x - max) as f64).exp()).sum();
        let mut e = xs.clone();
        let got = exp_sub_sum(&mut e, max) as f64;
        assert!((got - want).abs() < 1e-5 * want, "{got} vs {want}");
        assert!((e[7] as f64 - ((xs[7] - max) as f64).exp()).abs() < 1e-6);
        let lse = max as f64 + want.ln();
        assert!((log_sum_exp(&xs) as f64 - lse).abs() < 1e-5 * lse.abs().max(1.0));
        let dot: f64 = xs.iter().zip(&ys).map(|(&a, &b)| a as f64 * b as f64).sum();
        assert!((dot_f32(&xs, &ys) as f64 - dot).abs() < 1e-4 * dot.abs().max(1.0));
    }

    #[test]
    fn exp_matches_f64_exp_to_float_precision() {
        let mut worst = 0f64;
        let mut x = -87.0f32;
        while x < 88.0 {
            let want = (x as f64).exp();
            let rel = ((exp_f32(x) as f64 - want) / want).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "worst relative error {worst}");
        assert_eq!(exp_f32(0.0), 1.0);
        assert_eq!(exp_f32(-100.0), 0.0);
        assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
    }
}

/// The elementwise kernels with AVX2 and FMA intrinsics. The crate is built for baseline
/// x86-64, and even with AVX2 enabled LLVM keeps `exp_f32` scalar (its saturating float→int
/// cast and the clamp defeat the vectoriser), which made the attention softmax a tenth of a
/// training step.
#[cfg(target_arch = "x86_64")]
pub(crate) mod simd {
    use std::arch::x86_64::*;

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn load(a: &[f32; 8]) -> __m256 {
        // SAFETY: `a` is 8 initialised floats and the load is unaligned.
        unsafe { _mm256_loadu_ps(a.as_ptr()) }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn store(a: &mut [f32; 8], v: __m256) {
        // SAFETY: `a` is 8 writable floats and the store is unaligned.
        unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) }
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn hsum(v: __m256) -> f32 {
        let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
    }

    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn hmax(v: __m256) -> f32 {
        let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
        let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
        _mm_cvtss_f32(_mm_max_ss(s, _mm_movehdup_ps(s)))
    }

    /// e^x for each lane, Cephes' `expf` (Moshier, Cephes Math Library, 1984): x = n·ln2 + r,
    /// |r| ≤ ln2/2, e^r by a degree-6 polynomial, 2^n through the exponent bits; ≈1 ulp.
    /// Lanes below −87.3 give (nearly) 0 rather than a denormal.
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn exp(x: __m256) -> __m256 {
        let x = _mm256_min_ps(
            _mm256_max_ps(x, _mm256_set1_ps(-87.336_55)),
            _mm256_set1_ps(88.376_26),
        );
        let n = _mm256_floor_ps(_mm256_fmadd_ps(
            x,
            _mm256_set1_ps(std::f32::consts::LOG2_E),
            _mm256_set1_ps(0.5),
        ));
        // ln2 in two parts so that n·ln2 is exact in its high part.
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
        let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
        let mut y = _mm256_set1_ps(1.987_569_1e-4);
        for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
            y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
        }
        let y = _mm256_fmadd_ps(
            y,
            _mm256_mul_ps(r, r),
            _mm256_add_ps(r, _mm256_set1_ps(1.0)),
        );
        let pow2n = _mm256_slli_epi32::<23>(_mm256_add_epi32(
            _mm256_cvtps_epi32(n),
            _mm256_set1_epi32(127),
        ));
        _mm256_mul_ps(y, _mm256_castsi256_ps(pow2n))
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn max_f32(xs: &[f32]) -> f32 {
        let (c, tail) = xs.as_chunks::<8>();
        let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
        for x in c {
            m = _mm256_max_ps(m, load(x));
        }
        tail.iter().fold(hmax(m), |a, &b| a.max(b))
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn exp_sub_sum(xs: &mut [f32], m: f32) -> f32 {
        let (c, tail) = xs.as_chunks_mut::<8>();
        let mv = _mm256_set1_ps(m);
        let mut sum = _mm256_setzero_ps();
        for x in c.iter_mut() {
            let e = exp(_mm256_sub_ps(load(x), mv));
            store(x, e);
            sum = _mm256_add_ps(sum, e);
        }
        let mut s = hsum(sum);
        for x in tail {
            *x = super::exp_f32(*x - m);
            s += *x;
        }
        s
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
        let n = a.len().min(b.len());
        let (ca, ta) = a[..n].as_chunks::<8>();
        let (cb, tb) = b[..n].as_chunks::<8>();
        let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
        let mut pairs = ca.chunks_exact(2).zip(cb.chunks_exact(2));
        for (x, y) in &mut pairs {
            s0 = _mm256_fmadd_ps(load(&x[0]), load(&y[0]), s0);
            s1 = _mm256_fmadd_ps(load(&x[1]), load(&y[1]), s1);
        }
        if ca.len() % 2 == 1 {
            let k = ca.len() - 1;
            s0 = _mm256_fmadd_ps(load(&ca[k]), load(&cb[k]), s0);
        }
        hsum(_mm256_add_ps(s0, s1)) + ta.iter().zip(tb).map(|(x, y)| x * y).sum::<f32>()
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn log_sum_exp(z: &[f32]) -> f32 {
        let max = max_f32(z);
        let (c, tail) = z.as_chunks::<8>();
        let mv = _mm256_set1_ps(max);
        let mut sum = _mm256_setzero_ps();
        for x in c {
            sum = _mm256_add_ps(sum, exp(_mm256_sub_ps(load(x), mv)));
        }
        let s = hsum(sum) + tail.iter().map(|&x| super::exp_f32(x - max)).sum::<f32>();
        max + s.ln()
    }

    /// σ(g) per lane, as 1 / (1 + e^(−g)).
    #[inline]
    #[target_feature(enable = "avx2,fma")]
    fn sigmoid(g: __m256) -> __m256 {
        let one = _mm256_set1_ps(1.0);
        _mm256_div_ps(
            one,
            _mm256_add_ps(one, exp(_mm256_sub_ps(_mm256_setzero_ps(), g))),
        )
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn swiglu_row(g: &[f32], u: &[f32], out: &mut [f32]) {
        let n = g.len().min(u.len()).min(out.len());
        let (gc, gt) = g[..n].as_chunks::<8>();
        let (uc, ut) = u[..n].as_chunks::<8>();
        let (oc, ot) = out[..n].as_chunks_mut::<8>();
        for ((o, g), u) in oc.iter_mut().zip(gc).zip(uc) {
            let g = load(g);
            store(o, _mm256_mul_ps(_mm256_mul_ps(g, sigmoid(g)), load(u)));
        }
        for ((o, &g), &u) in ot.iter_mut().zip(gt).zip(ut) {
            *o = g * super::sigmoid(g) * u;
        }
    }

    #[target_feature(enable = "avx2,fma")]
    pub(crate) fn swiglu_bwd_row(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
        let n = g
            .len()
            .min(u.len())
            .min(dy.len())
            .min(dg.len())
            .min(du.len());
        let (gc, _) = g[..n].as_chunks::<8>();
        let (uc, _) = u[..n].as_chunks::<8>();
        let (yc, _) = dy[..n].as_chunks::<8>();
        let (dgc, _) = dg[..n].as_chunks_mut::<8>();
        let (duc, _) = du[..n].as_chunks_mut::<8>();
        let one = _mm256_set1_ps(1.0);
        for ((((g, u), y), dgv), duv) in gc.iter().zip(uc).zip(yc).zip(dgc).zip(duc) {
            let (g, u, y) = (load(g), load(u), load(y));
            let sg = sigmoid(g);
            let silu = _mm256_mul_ps(g, sg);
            store(duv, _mm256_mul_ps(y, silu));
            // dg = dy·u·(σ + silu·(1 − σ))
            let t = _mm256_fmadd_ps(silu, _mm256_sub_ps(one, sg), sg);
            store(dgv, _mm256_mul_ps(_mm256_mul_ps(y, u), t));
        }
        for j in gc.len() * 8..n {
            let sg = super::sigmoid(g[j]);
            let silu = g[j] * sg;
            du[j] = dy[j] * silu;
            dg[j] = dy[j] * u[j] * (sg + silu * (1.0 - sg));
        }
    }
}
