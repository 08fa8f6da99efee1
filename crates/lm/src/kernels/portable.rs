//! The reference kernels: plain Rust, any CPU. Every other ISA's twin has the same signature
//! and is tested against these (`kernels::tests`). Reductions run in eight independent lanes,
//! because a float `fold` is a serial dependency chain the compiler may not reorder.

use super::panels::{store_tile, transpose_tiles, PANEL, TILE_ROWS};
use super::q8::BLOCK;

/// e^x to within 2 ulp for the softmax, cross-entropy and SiLU kernels. libm's `expf` is a
/// call per element; this branch-free form (Cephes' range reduction and polynomial, rounding
/// by the 1.5·2²³ trick) is inlined and vectorised by the compiler. Exactly 0 below −87.3.
/// Scalar and the same on every ISA: the twins use it for their tails.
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

/// σ(x) = 1 / (1 + e^(−x)).
#[inline(always)]
pub fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + exp_f32(-x))
}

/// max(xs), −∞ for an empty slice.
#[inline(always)]
pub fn max_f32(xs: &[f32]) -> f32 {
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

/// xs ← e^(xs − m) in place; returns the sum of the new values.
#[inline(always)]
pub fn exp_sub_sum(xs: &mut [f32], m: f32) -> f32 {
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

/// Σ aᵢ·bᵢ.
#[inline(always)]
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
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

/// log Σ e^zᵢ, shifted by the maximum.
#[inline(always)]
pub fn log_sum_exp(z: &[f32]) -> f32 {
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

/// out ← silu(g) ∘ u.
#[inline(always)]
pub fn swiglu_row(g: &[f32], u: &[f32], out: &mut [f32]) {
    for ((y, &a), &b) in out.iter_mut().zip(g).zip(u) {
        *y = a * sigmoid(a) * b;
    }
}

/// dg ← dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du ← dy ∘ silu(g).
#[inline(always)]
pub fn swiglu_bwd_row(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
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

/// y (rows, n) = x (rows, k) times n outputs held as `panels::pack_panels` panels.
pub fn panel_product(panels: &[f32], k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
    let xt = transpose_tiles(x, rows, k);
    for (p, panel) in panels.chunks_exact(k * PANEL).enumerate() {
        let panel = panel.as_chunks::<PANEL>().0;
        for (t, xt) in xt.chunks_exact(k).enumerate() {
            let mut acc = [[0f32; PANEL]; TILE_ROWS];
            for (w, xv) in panel.iter().zip(xt) {
                for r in 0..TILE_ROWS {
                    for j in 0..PANEL {
                        acc[r][j] += xv[r] * w[j];
                    }
                }
            }
            store_tile(&acc, t, rows, p * PANEL, y);
        }
    }
}

/// Attention of one decoded row: its new query heads q (H·D) against its cached keys and
/// values (len, Hkv, D), each in two segments (a shared prefix, then the row's own), the new
/// position already appended; writes (H·D) into `out`. `scores` is scratch.
pub fn attend_row(
    q: &[f32],
    ks: [&[f32]; 2],
    vs: [&[f32]; 2],
    nkv: usize,
    d: usize,
    scores: &mut Vec<f32>,
    out: &mut [f32],
) {
    attend_row_with(q, ks, vs, nkv, d, scores, out, dot_f32, softmax_in_place);
}

/// p ← softmax(p) in place.
pub(super) fn softmax_in_place(s: &mut [f32]) {
    let max = max_f32(s);
    let inv = 1.0 / exp_sub_sum(s, max);
    for x in s.iter_mut() {
        *x *= inv;
    }
}

/// `attend_row` on the given dot product and softmax (the AVX2 twin runs it, with its own,
/// for head dims that are not a multiple of 8). The `rep` query heads of a kv head are
/// handled together, so each cached key and value is read once.
#[allow(clippy::too_many_arguments)]
#[inline(always)]
pub(super) fn attend_row_with(
    q: &[f32],
    ks: [&[f32]; 2],
    vs: [&[f32]; 2],
    nkv: usize,
    d: usize,
    scores: &mut Vec<f32>,
    out: &mut [f32],
    dot: impl Fn(&[f32], &[f32]) -> f32,
    softmax: impl Fn(&mut [f32]),
) {
    let rep = q.len() / (nkv * d);
    let len = (ks[0].len() + ks[1].len()) / (nkv * d);
    let scale = 1.0 / (d as f32).sqrt();
    scores.resize(rep * len, 0.0);
    for g in 0..nkv {
        let qg = &q[g * rep * d..(g + 1) * rep * d];
        let keys = ks
            .iter()
            .flat_map(|k| k.chunks_exact(d).skip(g).step_by(nkv));
        for (t, kt) in keys.enumerate() {
            for (j, qh) in qg.chunks_exact(d).enumerate() {
                scores[j * len + t] = dot(qh, kt) * scale;
            }
        }
        for s in scores.chunks_exact_mut(len) {
            softmax(s);
        }
        let og = &mut out[g * rep * d..(g + 1) * rep * d];
        og.fill(0.0);
        let values = vs
            .iter()
            .flat_map(|v| v.chunks_exact(d).skip(g).step_by(nkv));
        for (t, vt) in values.enumerate() {
            for (j, oh) in og.chunks_exact_mut(d).enumerate() {
                let p = scores[j * len + t];
                for (o, &v) in oh.iter_mut().zip(vt) {
                    *o += p * v;
                }
            }
        }
    }
}

/// yt (n, rows) = W x for 8-bit W (n, k) in blocks of 32 (`qs`, `scales`) and x (rows, k):
/// yt[o·rows + r] = Σ_b scale[o, b] · Σ_{i in b} qs[o, i]·x[r, i].
pub fn q8_product(qs: &[i8], scales: &[f32], k: usize, x: &[f32], rows: usize, yt: &mut [f32]) {
    let blocks = k / BLOCK;
    for (o, (wq, ws)) in qs
        .chunks_exact(k)
        .zip(scales.chunks_exact(blocks))
        .enumerate()
    {
        for r in 0..rows {
            let xr = &x[r * k..(r + 1) * k];
            let mut acc = 0f32;
            for (b, &s) in ws.iter().enumerate() {
                let lo = b * BLOCK;
                let mut part = 0f32;
                for (&q, &xv) in wq[lo..lo + BLOCK].iter().zip(&xr[lo..lo + BLOCK]) {
                    part += q as f32 * xv;
                }
                acc += s * part;
            }
            yt[o * rows + r] = acc;
        }
    }
}
