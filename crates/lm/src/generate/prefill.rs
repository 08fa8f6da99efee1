//! Prefill: a prompt through the reference forward pass, keeping each layer's keys and
//! values for the decode step.

use super::kv_cache::RowCache;
use crate::error::{LmError, Result};
use crate::model::Model;
use candle_core::Tensor;

impl Model {
    /// Run a prompt (batch 1) and return its cache row plus the logits (V,) of its last token.
    pub fn prefill(&self, prompt: &[u32]) -> Result<(RowCache, Vec<f32>)> {
        if prompt.is_empty() {
            return Err(LmError::Generation("empty prompt".into()));
        }
        let ids = Tensor::from_slice(prompt, (1, prompt.len()), self.device())?;
        let (h, kvs) = self.forward_hidden(&ids, None, None, true)?;
        let last = h.narrow(1, prompt.len() - 1, 1)?;
        let logits: Vec<f32> = self.head(&last)?.flatten_all()?.to_vec1()?;
        let mut layers = Vec::with_capacity(kvs.len());
        for (k, v) in kvs {
            layers.push((k.flatten_all()?.to_vec1()?, v.flatten_all()?.to_vec1()?));
        }
        Ok((RowCache::new(layers, prompt.len()), logits))
    }
}
