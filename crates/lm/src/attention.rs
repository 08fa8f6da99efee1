//! Fused causal self-attention with grouped-query heads, as one autograd op.
//!
//! Composed from candle ops, attention materialises the (B, H, T, T) score tensor several
//! times over (scores, probabilities, their gradients, the zero-filled accumulators of
//! backprop) and computes the masked upper triangle too. Here one op takes q (B, T, H, D) and
//! k, v (B, T, Hkv, D) straight from the projections and returns o (B, T, H·D): per
//! (batch, kv head) block, row chunks of queries are multiplied only against the keys they can
//! see (about half the work), the softmax is applied in place, and the probabilities are kept
//! for the backward pass, which produces dq, dk and dv with four more chunked products.
//! Blocks run in parallel on rayon; each product is a single-threaded `gemm` call.

use crate::matmul::{mm, View};
use crate::ops::{exp_f32, exp_sub_sum, f32_data, max_f32};
use candle_core::{bail, CpuStorage, CustomOp3, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::{Arc, OnceLock};

/// (B·T) flags, 1 for a real token and 0 for padding.
pub type AttnKeyMask = Arc<Vec<u8>>;

type CResult<T> = candle_core::Result<T>;

/// Query rows per chunk: large enough for an efficient product, small enough that the
/// computed-then-discarded triangle inside a chunk stays a few percent of the work.
const CHUNK: usize = 64;

/// Batch, sequence, query heads, key/value heads, head dimension.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Dims {
    pub(crate) b: usize,
    pub(crate) t: usize,
    pub(crate) h: usize,
    pub(crate) hkv: usize,
    pub(crate) d: usize,
}

impl Dims {
    fn rep(&self) -> usize {
        self.h / self.hkv
    }
}

/// Whether batch row `b` (of sequence length `t`) has a real token at key `j`; causality
/// (j ≤ query position) is the caller's.
fn key_allowed(mask: &Option<AttnKeyMask>, b: usize, t: usize, j: usize) -> bool {
    match mask {
        Some(m) => m[b * t + j] != 0,
        None => true,
    }
}

/// Forward of one (batch, kv head) block: returns (o as [rep][T][D], p as [rep][T][T]).
#[allow(clippy::too_many_arguments)]
fn block_forward(
    dims: Dims,
    blk: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scale: f32,
    mask: &Option<AttnKeyMask>,
    keep: bool,
) -> (Vec<f32>, Vec<f32>) {
    let Dims { t, h, hkv, d, .. } = dims;
    let rep = dims.rep();
    let (b, g) = (blk / hkv, blk % hkv);
    let mut o = vec![0f32; rep * t * d];
    // Without a backward pass one chunk of probabilities at a time is enough.
    let mut p = vec![0f32; if keep { rep * t * t } else { CHUNK.min(t) * t }];
    let kv_off = (b * t * hkv + g) * d;
    // Keys before the first padded one are all real: those rows take the unmasked path.
    let first_pad = match mask {
        Some(m) => (0..t).find(|&j| m[b * t + j] == 0).unwrap_or(t),
        None => t,
    };
    for hl in 0..rep {
        let hh = g * rep + hl;
        for r0 in (0..t).step_by(CHUNK) {
            let r1 = (r0 + CHUNK).min(t);
            let m = r1 - r0;
            let p_off = if keep { (hl * t + r0) * t } else { 0 };
            // Scores of the chunk's queries against keys 0..r1: S = scale · Q Kᵀ.
            let qv = View::new(q, ((b * t + r0) * h + hh) * d, h * d, 1);
            let kt = View::new(k, kv_off, 1, hkv * d);
            mm(&mut p, p_off, t, false, qv, kt, m, r1, d, scale, false);
            for i in 0..m {
                let tq = r0 + i;
                let row = &mut p[p_off + i * t..p_off + i * t + t];
                row[tq + 1..].fill(0.0);
                let visible = &mut row[..=tq];
                if tq < first_pad {
                    // Every key up to the query is a real token (right padding).
                    let max = max_f32(visible);
                    let inv = 1.0 / exp_sub_sum(visible, max);
                    visible.iter_mut().for_each(|s| *s *= inv);
                    continue;
                }
                let mut max = f32::NEG_INFINITY;
                for (j, &s) in visible.iter().enumerate() {
                    if key_allowed(mask, b, t, j) {
                        max = max.max(s);
                    }
                }
                if max == f32::NEG_INFINITY {
                    // A query that sees no key (padding) attends to nothing.
                    visible.fill(0.0);
                    continue;
                }
                let mut sum = 0f32;
                for (j, s) in visible.iter_mut().enumerate() {
                    if key_allowed(mask, b, t, j) {
                        *s = exp_f32(*s - max);
                        sum += *s;
                    } else {
                        *s = 0.0;
                    }
                }
                let inv = 1.0 / sum;
                visible.iter_mut().for_each(|s| *s *= inv);
            }
            // O = P V over the visible keys.
            let pv = View::new(&p, p_off, t, 1);
            let vv = View::new(v, kv_off, hkv * d, 1);
            let o_off = (hl * t + r0) * d;
            let mut oc = vec![0f32; m * d];
            mm(&mut oc, 0, d, false, pv, vv, m, d, r1, 1.0, false);
            o[o_off..o_off + m * d].copy_from_slice(&oc);
        }
    }
    if !keep {
        p = Vec::new();
    }
    (o, p)
}

/// Forward of every block, in parallel; o scattered to (B, T, H, D), plus each block's
/// probabilities when `keep`.
pub(crate) fn forward_all(
    dims: Dims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scale: f32,
    mask: &Option<AttnKeyMask>,
    keep: bool,
) -> (Vec<f32>, Vec<Vec<f32>>) {
    let Dims { b, t, h, hkv, d } = dims;
    let rep = dims.rep();
    let blocks: Vec<(Vec<f32>, Vec<f32>)> = (0..b * hkv)
        .into_par_iter()
        .map(|blk| block_forward(dims, blk, q, k, v, scale, mask, keep))
        .collect();
    let mut out = vec![0f32; b * t * h * d];
    let mut probs = Vec::with_capacity(blocks.len());
    for (blk, (o, p)) in blocks.into_iter().enumerate() {
        let (bb, g) = (blk / hkv, blk % hkv);
        for hl in 0..rep {
            let hh = g * rep + hl;
            for tq in 0..t {
                let dst = ((bb * t + tq) * h + hh) * d;
                let src = (hl * t + tq) * d;
                out[dst..dst + d].copy_from_slice(&o[src..src + d]);
            }
        }
        probs.push(p);
    }
    (out, probs)
}

/// Backward of one block: returns (dq as [rep][T][D], dk as [T][D], dv as [T][D]).
#[allow(clippy::too_many_arguments)]
fn block_backward(
    dims: Dims,
    blk: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &[f32],
    go: &[f32],
    p: &[f32],
    scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { t, h, hkv, d, .. } = dims;
    let rep = dims.rep();
    let (b, g) = (blk / hkv, blk % hkv);
    let kv_off = (b * t * hkv + g) * d;
    let mut dq = vec![0f32; rep * t * d];
    let mut dk = vec![0f32; t * d];
    let mut dv = vec![0f32; t * d];
    let mut ds = vec![0f32; CHUNK * t];
    for hl in 0..rep {
        let hh = g * rep + hl;
        for r0 in (0..t).step_by(CHUNK) {
            let r1 = (r0 + CHUNK).min(t);
            let m = r1 - r0;
            let p_off = (hl * t + r0) * t;
            let row_off = |i: usize| ((b * t + r0 + i) * h + hh) * d;
            let gov = View::new(go, row_off(0), h * d, 1);
            // dP = dO Vᵀ over the visible keys.
            let vt = View::new(v, kv_off, 1, hkv * d);
            mm(&mut ds, 0, t, false, gov, vt, m, r1, d, 1.0, false);
            // dS = scale · P ∘ (dP − rowsum(dO ∘ O)); rowsum(P ∘ dP) equals rowsum(dO ∘ O).
            for i in 0..m {
                let (go_i, o_i) = (
                    &go[row_off(i)..row_off(i) + d],
                    &o[row_off(i)..row_off(i) + d],
                );
                let delta: f32 = go_i.iter().zip(o_i).map(|(a, b)| a * b).sum();
                let pr = &p[p_off + i * t..p_off + i * t + r1];
                let dr = &mut ds[i * t..i * t + r1];
                for (x, &pp) in dr.iter_mut().zip(pr) {
                    *x = scale * pp * (*x - delta);
                }
            }
            // dQ = dS K
            let kv = View::new(k, kv_off, hkv * d, 1);
            let dsv = View::new(&ds, 0, t, 1);
            mm(
                &mut dq,
                (hl * t + r0) * d,
                d,
                false,
                dsv,
                kv,
                m,
                d,
                r1,
                1.0,
                false,
            );
            // dK += dSᵀ Q
            let dst_t = View::new(&ds, 0, 1, t);
            let qv = View::new(q, row_off(0), h * d, 1);
            mm(&mut dk, 0, d, true, dst_t, qv, r1, d, m, 1.0, false);
            // dV += Pᵀ dO
            let pt = View::new(p, p_off, 1, t);
            mm(&mut dv, 0, d, true, pt, gov, r1, d, m, 1.0, false);
        }
    }
    (dq, dk, dv)
}

/// dq (B, T, H, D), dk and dv (B, T, Hkv, D) for upstream `go` (B, T, H·D), from the
/// inputs, the output `o` and the probabilities `forward_all` kept.
#[allow(clippy::too_many_arguments)]
pub(crate) fn backward_all(
    dims: Dims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &[f32],
    go: &[f32],
    probs: &[Vec<f32>],
    scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Dims { b, t, h, hkv, d } = dims;
    let rep = dims.rep();
    let blocks: Vec<_> = (0..b * hkv)
        .into_par_iter()
        .map(|blk| block_backward(dims, blk, q, k, v, o, go, &probs[blk], scale))
        .collect();
    let mut dq = vec![0f32; b * t * h * d];
    let mut dk = vec![0f32; b * t * hkv * d];
    let mut dv = vec![0f32; b * t * hkv * d];
    for (blk, (bq, bk, bv)) in blocks.into_iter().enumerate() {
        let (bb, g) = (blk / hkv, blk % hkv);
        for tq in 0..t {
            for hl in 0..rep {
                let dst = ((bb * t + tq) * h + g * rep + hl) * d;
                let src = (hl * t + tq) * d;
                dq[dst..dst + d].copy_from_slice(&bq[src..src + d]);
            }
            let dst = ((bb * t + tq) * hkv + g) * d;
            dk[dst..dst + d].copy_from_slice(&bk[tq * d..(tq + 1) * d]);
            dv[dst..dst + d].copy_from_slice(&bv[tq * d..(tq + 1) * d]);
        }
    }
    (dq, dk, dv)
}

struct FusedAttention {
    dims: Dims,
    scale: f32,
    mask: Option<AttnKeyMask>,
    /// Whether the probabilities are kept for the backward pass (only when grads are tracked).
    keep: bool,
    probs: OnceLock<Vec<Vec<f32>>>,
}

impl CustomOp3 for FusedAttention {
    fn name(&self) -> &'static str {
        "llmctrl-causal-attention"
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
        let q = f32_data(s1, l1, self.name())?;
        let k = f32_data(s2, l2, self.name())?;
        let v = f32_data(s3, l3, self.name())?;
        let Dims { b, t, h, d, .. } = self.dims;
        let (out, probs) = forward_all(self.dims, q, k, v, self.scale, &self.mask, self.keep);
        if self.keep {
            let _ = self.probs.set(probs);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, t, h * d))))
    }

    fn bwd(
        &self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dims = self.dims;
        let flat = |x: &Tensor| -> CResult<Vec<f32>> { x.contiguous()?.flatten_all()?.to_vec1() };
        let (qd, kd, vd, od, gd) = (flat(q)?, flat(k)?, flat(v)?, flat(res)?, flat(grad)?);
        let recomputed;
        let probs = match self.probs.get() {
            Some(p) => p,
            None => {
                recomputed = forward_all(dims, &qd, &kd, &vd, self.scale, &self.mask, true).1;
                &recomputed
            }
        };
        let (dq, dk, dv) = backward_all(dims, &qd, &kd, &vd, &od, &gd, probs, self.scale);
        let dev = q.device();
        Ok((
            Some(Tensor::from_vec(dq, q.shape(), dev)?),
            Some(Tensor::from_vec(dk, k.shape(), dev)?),
            Some(Tensor::from_vec(dv, v.shape(), dev)?),
        ))
    }
}

/// softmax(scale · q kᵀ + causal/padding mask) v for q (B, T, H, D) and k, v (B, T, Hkv, D);
/// returns (B, T, H·D). `key_mask` (B·T flags, 1 = real token) hides padded keys; pad on the
/// right. Differentiable in q, k and v.
pub fn causal_attention(
    q: &Tensor,
    k: &Tensor,
    v: &Tensor,
    scale: f64,
    key_mask: Option<AttnKeyMask>,
) -> CResult<Tensor> {
    let (b, t, h, d) = q.dims4()?;
    let (bk, tk, hkv, dk) = k.dims4()?;
    if (bk, tk, dk) != (b, t, d) || v.dims() != k.dims() || hkv == 0 || h % hkv != 0 {
        bail!(
            "attention: q {:?}, k {:?}, v {:?} are not (B, T, H, D) / (B, T, Hkv, D) with Hkv | H",
            q.dims(),
            k.dims(),
            v.dims()
        );
    }
    if let Some(m) = &key_mask {
        if m.len() != b * t {
            bail!(
                "attention: key mask has {} flags, expected {}",
                m.len(),
                b * t
            );
        }
    }
    let track = q.track_op() || k.track_op() || v.track_op();
    let op = FusedAttention {
        dims: Dims { b, t, h, hkv, d },
        scale: scale as f32,
        mask: key_mask,
        keep: track,
        probs: OnceLock::new(),
    };
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    if track {
        q.apply_op3(&k, &v, op)
    } else {
        q.apply_op3_no_bwd(&k, &v, &op)
    }
}
