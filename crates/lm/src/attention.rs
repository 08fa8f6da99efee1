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

use crate::kernels::matmul::{mm_with, Gemm, View};

/// The small per-chunk products of attention (k or n = head_dim) go to the gemm crate: the
/// AVX-512 kernel packs a transposed operand per call, which costs as much as these products.
#[allow(clippy::too_many_arguments)]
fn mm(
    dst: &mut [f32],
    off: usize,
    rs: usize,
    acc: bool,
    lhs: View,
    rhs: View,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    par: bool,
) {
    mm_with(
        Gemm::Crate,
        dst,
        off,
        rs,
        acc,
        lhs,
        rhs,
        m,
        n,
        k,
        alpha,
        par,
    )
}
use crate::autograd::{F32Op3, F32};
use crate::kernels::{exp_f32, Kernels};
use candle_core::{bail, Layout, Shape, Tensor};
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

/// One attention block: the `rep` query heads of one kv head over one sequence. Query i sits
/// at key position `off + i` and sees keys 0..=off + i (a shared prefix of `off` keys, then
/// its own causal keys); `tk = off + tq`.
#[derive(Clone, Copy)]
struct Block<'a> {
    /// Query row i of head hh starts at q[q_base + i·q_rs + hh·d].
    q: &'a [f32],
    q_base: usize,
    q_rs: usize,
    /// Key (value) j starts at k[kv_base + j·kv_rs].
    k: &'a [f32],
    v: &'a [f32],
    kv_base: usize,
    kv_rs: usize,
    tq: usize,
    tk: usize,
    off: usize,
    /// First query head of the block and the number of heads sharing its keys.
    hh0: usize,
    rep: usize,
    d: usize,
    /// Optional flags for the tk keys, 0 = padding.
    mask: Option<&'a [u8]>,
}

/// Forward of one block: returns (o as [rep][tq][d], p as [rep][tq][tk]); p is one chunk of
/// scratch unless `keep`.
fn block_forward(bl: Block, scale: f32, keep: bool) -> (Vec<f32>, Vec<f32>) {
    let Block {
        q,
        k,
        v,
        tq,
        tk,
        off,
        rep,
        d,
        ..
    } = bl;
    let kernels = Kernels::detected();
    let mut o = vec![0f32; rep * tq * d];
    // Without a backward pass one chunk of probabilities at a time is enough.
    let mut p = vec![
        0f32;
        if keep {
            rep * tq * tk
        } else {
            CHUNK.min(tq) * tk
        }
    ];
    // Keys before the first padded one are all real: those rows take the unmasked path.
    let first_pad = match bl.mask {
        Some(m) => (0..tk).find(|&j| m[j] == 0).unwrap_or(tk),
        None => tk,
    };
    let allowed = |j: usize| bl.mask.is_none_or(|m| m[j] != 0);
    let mut oc = vec![0f32; CHUNK.min(tq) * d];
    for hl in 0..rep {
        let hh = bl.hh0 + hl;
        for r0 in (0..tq).step_by(CHUNK) {
            let r1 = (r0 + CHUNK).min(tq);
            let m = r1 - r0;
            let kv_end = off + r1;
            let p_off = if keep { (hl * tq + r0) * tk } else { 0 };
            // Scores of the chunk's queries against the keys they can see: S = scale · Q Kᵀ.
            let qv = View::new(q, bl.q_base + r0 * bl.q_rs + hh * d, bl.q_rs, 1);
            let kt = View::new(k, bl.kv_base, 1, bl.kv_rs);
            mm(&mut p, p_off, tk, false, qv, kt, m, kv_end, d, scale, false);
            for i in 0..m {
                let pos = off + r0 + i;
                let row = &mut p[p_off + i * tk..p_off + i * tk + tk];
                row[pos + 1..].fill(0.0);
                let visible = &mut row[..=pos];
                if pos < first_pad {
                    // Every key up to the query is a real token (right padding).
                    let max = kernels.max_f32(visible);
                    let inv = 1.0 / kernels.exp_sub_sum(visible, max);
                    visible.iter_mut().for_each(|s| *s *= inv);
                    continue;
                }
                let mut max = f32::NEG_INFINITY;
                for (j, &s) in visible.iter().enumerate() {
                    if allowed(j) {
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
                    if allowed(j) {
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
            let pv = View::new(&p, p_off, tk, 1);
            let vv = View::new(v, bl.kv_base, bl.kv_rs, 1);
            let o_off = (hl * tq + r0) * d;
            mm(&mut oc, 0, d, false, pv, vv, m, d, kv_end, 1.0, false);
            o[o_off..o_off + m * d].copy_from_slice(&oc[..m * d]);
        }
    }
    if !keep {
        p = Vec::new();
    }
    (o, p)
}

/// Backward of one block for upstream `go` (laid out as q), given its output `o` (as q) and
/// kept probabilities `p`: returns (dq as [rep][tq][d], dk as [tk][d], dv as [tk][d]).
fn block_backward(
    bl: Block,
    o: &[f32],
    go: &[f32],
    p: &[f32],
    scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let Block {
        q,
        k,
        v,
        tq,
        tk,
        off,
        rep,
        d,
        ..
    } = bl;
    let mut dq = vec![0f32; rep * tq * d];
    let mut dk = vec![0f32; tk * d];
    let mut dv = vec![0f32; tk * d];
    let mut ds = vec![0f32; CHUNK * tk];
    for hl in 0..rep {
        let hh = bl.hh0 + hl;
        for r0 in (0..tq).step_by(CHUNK) {
            let r1 = (r0 + CHUNK).min(tq);
            let m = r1 - r0;
            let kv_end = off + r1;
            let p_off = (hl * tq + r0) * tk;
            let row_off = |i: usize| bl.q_base + (r0 + i) * bl.q_rs + hh * d;
            let gov = View::new(go, row_off(0), bl.q_rs, 1);
            // dP = dO Vᵀ over the visible keys.
            let vt = View::new(v, bl.kv_base, 1, bl.kv_rs);
            mm(&mut ds, 0, tk, false, gov, vt, m, kv_end, d, 1.0, false);
            // dS = scale · P ∘ (dP − rowsum(dO ∘ O)); rowsum(P ∘ dP) equals rowsum(dO ∘ O).
            for i in 0..m {
                let (go_i, o_i) = (
                    &go[row_off(i)..row_off(i) + d],
                    &o[row_off(i)..row_off(i) + d],
                );
                let delta: f32 = go_i.iter().zip(o_i).map(|(a, b)| a * b).sum();
                let pr = &p[p_off + i * tk..p_off + i * tk + kv_end];
                let dr = &mut ds[i * tk..i * tk + kv_end];
                for (x, &pp) in dr.iter_mut().zip(pr) {
                    *x = scale * pp * (*x - delta);
                }
            }
            // dQ = dS K
            let kv = View::new(k, bl.kv_base, bl.kv_rs, 1);
            let dsv = View::new(&ds, 0, tk, 1);
            let dq_off = (hl * tq + r0) * d;
            mm(&mut dq, dq_off, d, false, dsv, kv, m, d, kv_end, 1.0, false);
            // dK += dSᵀ Q
            let dst_t = View::new(&ds, 0, 1, tk);
            let qv = View::new(q, row_off(0), bl.q_rs, 1);
            mm(&mut dk, 0, d, true, dst_t, qv, kv_end, d, m, 1.0, false);
            // dV += Pᵀ dO
            let pt = View::new(p, p_off, 1, tk);
            mm(&mut dv, 0, d, true, pt, gov, kv_end, d, m, 1.0, false);
        }
    }
    (dq, dk, dv)
}

/// Every row of a padded (B, T) batch as a packed sequence of its own.
fn padded_seqs(dims: Dims) -> Vec<PackedSeq> {
    (0..dims.b)
        .map(|b| PackedSeq {
            start: b * dims.t,
            len: dims.t,
            prefix_start: b * dims.t,
            prefix_len: 0,
        })
        .collect()
}

/// Forward of every (batch row, kv head) block of a padded batch, `mask` hiding padded keys;
/// o as (B, T, H·D), plus each block's probabilities when `keep`.
pub(crate) fn forward_all(
    dims: Dims,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scale: f32,
    mask: &Option<AttnKeyMask>,
    keep: bool,
) -> (Vec<f32>, Vec<Vec<f32>>) {
    let Dims { h, hkv, d, .. } = dims;
    let mask = mask.as_ref().map(|m| m.as_slice());
    packed_forward(&padded_seqs(dims), h, hkv, d, q, k, v, scale, keep, mask)
}

/// dq (B, T, H, D), dk and dv (B, T, Hkv, D) for upstream `go` (B, T, H·D), from the
/// inputs, the output `o` and the probabilities `forward_all` kept (they hold the mask).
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
    let Dims { h, hkv, d, .. } = dims;
    packed_backward(&padded_seqs(dims), h, hkv, d, q, k, v, o, go, probs, scale)
}

/// A sequence of a packed batch (no padding): `len` token rows from `start` of the packed
/// (N, ·) arrays, continuing `prefix_len` rows from `prefix_start` (a prompt shared by a
/// GRPO group, computed once) that its queries see as earlier positions.
#[derive(Clone, Copy, Debug)]
pub(crate) struct PackedSeq {
    pub(crate) start: usize,
    pub(crate) len: usize,
    pub(crate) prefix_start: usize,
    pub(crate) prefix_len: usize,
}

/// The keys (or values) one packed block sees, contiguous: its prefix rows then its own,
/// (tk, d) for kv head `g`.
fn gather_kv(x: &[f32], sq: PackedSeq, g: usize, hkv: usize, d: usize) -> Vec<f32> {
    let rows =
        (sq.prefix_start..sq.prefix_start + sq.prefix_len).chain(sq.start..sq.start + sq.len);
    let mut out = Vec::with_capacity((sq.prefix_len + sq.len) * d);
    for r in rows {
        let o = (r * hkv + g) * d;
        out.extend_from_slice(&x[o..o + d]);
    }
    out
}

/// Causal attention over packed sequences: q (N, H, D), k and v (N, Hkv, D) → o (N, H·D),
/// plus each (sequence, kv head) block's probabilities when `keep`. `mask` (N flags, 0 =
/// padding) hides keys of sequences without a prefix.
#[allow(clippy::too_many_arguments)]
pub(crate) fn packed_forward(
    seqs: &[PackedSeq],
    h: usize,
    hkv: usize,
    d: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    scale: f32,
    keep: bool,
    mask: Option<&[u8]>,
) -> (Vec<f32>, Vec<Vec<f32>>) {
    let n = q.len() / (h * d);
    let rep = h / hkv;
    let blocks: Vec<(Vec<f32>, Vec<f32>)> = (0..seqs.len() * hkv)
        .into_par_iter()
        .map(|blk| {
            let (sq, g) = (seqs[blk / hkv], blk % hkv);
            let kv = gathered(sq, g, hkv, d, k, v);
            block_forward(
                seq_block(sq, g, (h, hkv, d), q, k, v, &kv, mask),
                scale,
                keep,
            )
        })
        .collect();
    let mut out = vec![0f32; n * h * d];
    let mut probs = Vec::with_capacity(blocks.len());
    for (blk, (o, p)) in blocks.into_iter().enumerate() {
        let (sq, g) = (seqs[blk / hkv], blk % hkv);
        for hl in 0..rep {
            for i in 0..sq.len {
                let dst = ((sq.start + i) * h + g * rep + hl) * d;
                let src = (hl * sq.len + i) * d;
                out[dst..dst + d].copy_from_slice(&o[src..src + d]);
            }
        }
        probs.push(p);
    }
    (out, probs)
}

/// A sequence's keys and values gathered contiguous when it continues a prefix (prefix rows
/// then its own); None when they can be read in place.
fn gathered(
    sq: PackedSeq,
    g: usize,
    hkv: usize,
    d: usize,
    k: &[f32],
    v: &[f32],
) -> Option<(Vec<f32>, Vec<f32>)> {
    (sq.prefix_len > 0).then(|| (gather_kv(k, sq, g, hkv, d), gather_kv(v, sq, g, hkv, d)))
}

/// The block of kv head `g` over packed sequence `sq`: keys from `kv` when gathered, else
/// in place in `k`, `v`.
#[allow(clippy::too_many_arguments)]
fn seq_block<'a>(
    sq: PackedSeq,
    g: usize,
    (h, hkv, d): (usize, usize, usize),
    q: &'a [f32],
    k: &'a [f32],
    v: &'a [f32],
    kv: &'a Option<(Vec<f32>, Vec<f32>)>,
    mask: Option<&'a [u8]>,
) -> Block<'a> {
    let (k, v, kv_base, kv_rs) = match kv {
        Some((kb, vb)) => (&kb[..], &vb[..], 0, d),
        None => (k, v, (sq.start * hkv + g) * d, hkv * d),
    };
    debug_assert!(
        mask.is_none() || sq.prefix_len == 0,
        "masks apply to unprefixed rows"
    );
    let rep = h / hkv;
    Block {
        q,
        q_base: sq.start * h * d,
        q_rs: h * d,
        k,
        v,
        kv_base,
        kv_rs,
        tq: sq.len,
        tk: sq.prefix_len + sq.len,
        off: sq.prefix_len,
        hh0: g * rep,
        rep,
        d,
        mask: mask.map(|m| &m[sq.start..sq.start + sq.len]),
    }
}

/// Backward of `packed_forward`: dq (N, H, D), dk and dv (N, Hkv, D) for upstream `go`
/// (N, H·D), from the inputs, the output `o` and the kept probabilities. A prefix shared by
/// several sequences collects the key and value gradients of all of them.
#[allow(clippy::too_many_arguments)]
pub(crate) fn packed_backward(
    seqs: &[PackedSeq],
    h: usize,
    hkv: usize,
    d: usize,
    q: &[f32],
    k: &[f32],
    v: &[f32],
    o: &[f32],
    go: &[f32],
    probs: &[Vec<f32>],
    scale: f32,
) -> (Vec<f32>, Vec<f32>, Vec<f32>) {
    let n = q.len() / (h * d);
    let rep = h / hkv;
    let blocks: Vec<_> = (0..seqs.len() * hkv)
        .into_par_iter()
        .map(|blk| {
            let (sq, g) = (seqs[blk / hkv], blk % hkv);
            let kv = gathered(sq, g, hkv, d, k, v);
            let bl = seq_block(sq, g, (h, hkv, d), q, k, v, &kv, None);
            block_backward(bl, o, go, &probs[blk], scale)
        })
        .collect();
    let mut dq = vec![0f32; n * h * d];
    let mut dk = vec![0f32; n * hkv * d];
    let mut dv = vec![0f32; n * hkv * d];
    for (blk, (bq, bk, bv)) in blocks.into_iter().enumerate() {
        let (sq, g) = (seqs[blk / hkv], blk % hkv);
        for hl in 0..rep {
            for i in 0..sq.len {
                let dst = ((sq.start + i) * h + g * rep + hl) * d;
                let src = (hl * sq.len + i) * d;
                dq[dst..dst + d].copy_from_slice(&bq[src..src + d]);
            }
        }
        let rows =
            (sq.prefix_start..sq.prefix_start + sq.prefix_len).chain(sq.start..sq.start + sq.len);
        for (j, r) in rows.enumerate() {
            let dst = (r * hkv + g) * d;
            for (a, b) in dk[dst..dst + d].iter_mut().zip(&bk[j * d..(j + 1) * d]) {
                *a += b;
            }
            for (a, b) in dv[dst..dst + d].iter_mut().zip(&bv[j * d..(j + 1) * d]) {
                *a += b;
            }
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

impl F32Op3 for FusedAttention {
    const NAME: &'static str = "llmctrl-causal-attention";

    fn fwd(
        &self,
        q: &[f32],
        _: &Layout,
        k: &[f32],
        _: &Layout,
        v: &[f32],
        _: &Layout,
    ) -> CResult<(Vec<f32>, Shape)> {
        let Dims { b, t, h, d, .. } = self.dims;
        let (out, probs) = forward_all(self.dims, q, k, v, self.scale, &self.mask, self.keep);
        if self.keep {
            let _ = self.probs.set(probs);
        }
        Ok((out, Shape::from((b, t, h * d))))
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
    let op = F32(FusedAttention {
        dims: Dims { b, t, h, hkv, d },
        scale: scale as f32,
        mask: key_mask,
        keep: track,
        probs: OnceLock::new(),
    });
    let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
    if track {
        q.apply_op3(&k, &v, op)
    } else {
        q.apply_op3_no_bwd(&k, &v, &op)
    }
}
