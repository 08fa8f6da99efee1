//! The KV cache of sampling: per row and per layer, keys and values as flat f32 rows of
//! (T, Hkv, D), appended one position per step. Rows are independent (their own length and
//! positions), so a batch of prompts of different lengths needs no padding, and the G
//! completions of a group share one prefilled prompt row: each reads it as a prefix and
//! appends only its own positions, so the prompt's keys and values are stored and read from
//! memory once per group rather than once per row.

use rayon::prelude::*;
use std::sync::Arc;

/// One sequence's cache.
#[derive(Clone, Debug)]
pub struct RowCache {
    /// Per layer: keys and values of this row's own positions (those after `prefix`), each
    /// (n, Hkv, D) flattened.
    pub layers: Vec<(Vec<f32>, Vec<f32>)>,
    /// Number of cached positions, the prefix's included.
    pub len: usize,
    /// A prompt cache shared with other rows (itself without a prefix); read, never written.
    pub prefix: Option<Arc<RowCache>>,
}

impl RowCache {
    /// A cache of `len` positions held by the row itself.
    pub fn new(layers: Vec<(Vec<f32>, Vec<f32>)>, len: usize) -> Self {
        RowCache {
            layers,
            len,
            prefix: None,
        }
    }

    /// Positions held by the shared prefix.
    pub fn prefix_len(&self) -> usize {
        self.prefix.as_ref().map_or(0, |p| p.len)
    }

    /// Keys and values of layer `l` as two segments in position order: the prefix's, then
    /// the row's own.
    pub fn segments(&self, l: usize) -> ([&[f32]; 2], [&[f32]; 2]) {
        let (k, v) = &self.layers[l];
        match &self.prefix {
            Some(p) => {
                let (pk, pv) = &p.layers[l];
                ([pk, k], [pv, v])
            }
            None => ([&[], k], [&[], v]),
        }
    }

    /// The same cache with the prefix copied in (no sharing).
    pub fn flattened(&self) -> RowCache {
        match &self.prefix {
            None => self.clone(),
            Some(p) => {
                let layers = p
                    .layers
                    .iter()
                    .zip(&self.layers)
                    .map(|((pk, pv), (k, v))| {
                        ([pk.as_slice(), k].concat(), [pv.as_slice(), v].concat())
                    })
                    .collect();
                RowCache::new(layers, self.len)
            }
        }
    }
}

/// The cache of a batch of sequences.
#[derive(Clone, Debug, Default)]
pub struct KvCache {
    pub rows: Vec<RowCache>,
}

impl KvCache {
    /// `n` rows that all start from the same prompt cache (the prompt is computed once and
    /// shared, not copied).
    pub fn fork(prompt: &RowCache, n: usize) -> Self {
        let shared = Arc::new(prompt.flattened());
        let row = RowCache {
            layers: vec![(Vec::new(), Vec::new()); shared.layers.len()],
            len: shared.len,
            prefix: Some(shared),
        };
        KvCache { rows: vec![row; n] }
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
        let (ks, vs) = rows[r].segments(layer);
        // Key t of the row: the prefix's first, then its own.
        fn at(seg: [&[f32]; 2], t: usize, nkv: usize, g: usize, d: usize) -> &[f32] {
            let n0 = seg[0].len() / (nkv * d);
            let (x, t) = if t < n0 {
                (seg[0], t)
            } else {
                (seg[1], t - n0)
            };
            &x[(t * nkv + g) * d..(t * nkv + g + 1) * d]
        }
        let len = (ks[0].len() + ks[1].len()) / (nkv * d);
        let qh = &q[(r * nh + h) * d..(r * nh + h + 1) * d];
        let mut s = Vec::with_capacity(len);
        let mut max = f32::NEG_INFINITY;
        for t in 0..len {
            let kt = at(ks, t, nkv, g, d);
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
            let vt = at(vs, t, nkv, g, d);
            let w = p * inv;
            for (oi, vi) in o.iter_mut().zip(vt) {
                *oi += w * vi;
            }
        }
    };
    let total: usize = rows.iter().map(|r| r.len).sum::<usize>() * nkv * d * rep;
    if total > 1 << 15 {
        out.par_chunks_mut(d)
            .enumerate()
            .for_each(|(i, o)| work(i, o));
    } else {
        out.chunks_mut(d).enumerate().for_each(|(i, o)| work(i, o));
    }
    out
}
