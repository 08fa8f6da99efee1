//! The KV cache of sampling: per row and per layer, keys and values as flat f32 rows of
//! (T, Hkv, D), appended one position per step. Rows are independent (their own length and
//! positions), so a batch of prompts of different lengths needs no padding, and the G
//! completions of a group start from clones of one prefilled prompt row.

use rayon::prelude::*;

/// One sequence's cache.
#[derive(Clone, Debug)]
pub struct RowCache {
    /// Per layer: keys and values, each (len, Hkv, D) flattened.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
    /// Number of cached positions.
    pub len: usize,
}

/// The cache of a batch of sequences.
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    pub rows: Vec<RowCache>,
}

impl KvCache {
    /// `n` rows that all start from the same prompt cache (the prompt is computed once).
    pub fn fork(prompt: &RowCache, n: usize) -> Self {
        KvCache {
            rows: vec![prompt.clone(); n],
        }
    }

    /// Drop the rows whose `keep` flag is false (finished sequences).
    pub fn retain(&mut self, keep: &[bool]) {
        let mut i = 0;
        self.rows.retain(|_| {
            let k = keep[i];
            i += 1;
            k
        });
    }
}

/// Attention of one new query per row against that row's cache after appending the new key
/// and value: q (B, H, D), k and v (B, Hkv, D) flattened; returns (B, H·D).
#[allow(clippy::too_many_arguments)]
pub fn attend_cached(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    layer: usize,
    cache: &mut KvCache,
    nh: usize,
    nkv: usize,
    d: usize,
) -> Vec<f32> {
    let rep = nh / nkv;
    let scale = 1.0 / (d as f32).sqrt();
    for (r, row) in cache.rows.iter_mut().enumerate() {
        let (kc, vc) = &mut row.layers[layer];
        kc.extend_from_slice(&k[r * nkv * d..(r + 1) * nkv * d]);
        vc.extend_from_slice(&v[r * nkv * d..(r + 1) * nkv * d]);
    }
    let rows = &cache.rows;
    let mut out = vec![0f32; rows.len() * nh * d];
    let work = |idx: usize, o: &mut [f32]| {
        let (r, h) = (idx / nh, idx % nh);
        let g = h / rep;
        let (kc, vc) = &rows[r].layers[layer];
        let len = kc.len() / (nkv * d);
        let qh = &q[(r * nh + h) * d..(r * nh + h + 1) * d];
        let mut s = Vec::with_capacity(len);
        let mut max = f32::NEG_INFINITY;
        for t in 0..len {
            let kt = &kc[(t * nkv + g) * d..(t * nkv + g + 1) * d];
            let dot: f32 = qh.iter().zip(kt).map(|(a, b)| a * b).sum::<f32>() * scale;
            max = max.max(dot);
            s.push(dot);
        }
        let mut sum = 0f32;
        for x in s.iter_mut() {
            *x = (*x - max).exp();
            sum += *x;
        }
        let inv = 1.0 / sum;
        for (t, &p) in s.iter().enumerate() {
            let vt = &vc[(t * nkv + g) * d..(t * nkv + g + 1) * d];
            let w = p * inv;
            for (oi, vi) in o.iter_mut().zip(vt) {
                *oi += w * vi;
            }
        }
    };
    let total: usize = rows.iter().map(|r| r.layers[layer].0.len()).sum::<usize>() * rep;
    if total > 1 << 15 {
        out.par_chunks_mut(d)
            .enumerate()
            .for_each(|(i, o)| work(i, o));
    } else {
        out.chunks_mut(d).enumerate().for_each(|(i, o)| work(i, o));
    }
    out
}
