//! The KV cache of sampling: per row and per layer, keys and values as flat f32 rows of
//! (T, Hkv, D), appended one position per step. Rows are independent (their own length and
//! positions), so a batch of prompts of different lengths needs no padding, and the G
//! completions of a group share one prefilled prompt row: each reads it as a prefix and
//! appends only its own positions, so the prompt's keys and values are stored and read from
//! memory once per group rather than once per row.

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
