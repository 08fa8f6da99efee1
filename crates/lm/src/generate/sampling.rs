//! Drawing one token from the logits: greedy, temperature, top-k, top-p and min-p, with the
//! token's log-probability under the temperature-scaled distribution before truncation.

use crate::error::{LmError, Result};
use rand::rngs::StdRng;
use rand::RngExt;
use serde::{Deserialize, Serialize};

/// Sampling settings; defaults are the GRPO ones of DESIGN.md §8 (temperature 1, min-p 0.1).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SamplingConfig {
    /// Pick the most likely token (temperature and filters are then ignored).
    pub greedy: bool,
    pub temperature: f64,
    /// Keep only the k most likely tokens (0 = off).
    pub top_k: usize,
    /// Keep the smallest set of tokens whose probability reaches p (1.0 = off).
    pub top_p: f64,
    /// Drop tokens whose probability is below min_p × the top probability (0 = off).
    pub min_p: f64,
    pub max_new_tokens: usize,
    /// Stop when the decoded completion contains one of these (e.g. `</CONTROLS>`).
    pub stop_strings: Vec<String>,
    /// Stop on these token ids; empty means the tokenizer's EOS ids.
    pub eos_ids: Vec<u32>,
    pub seed: u64,
}

impl Default for SamplingConfig {
    fn default() -> Self {
        SamplingConfig {
            greedy: false,
            temperature: 1.0,
            top_k: 0,
            top_p: 1.0,
            min_p: 0.1,
            max_new_tokens: 512,
            stop_strings: vec!["</CONTROLS>".into()],
            eos_ids: Vec::new(),
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FinishReason {
    Eos,
    StopString,
    MaxTokens,
    /// The sequence filled the model's context (`max_position_embeddings`) before it ended.
    ContextLimit,
}

impl FinishReason {
    /// Whether the completion was cut off rather than ended by the model.
    pub fn truncated(self) -> bool {
        matches!(self, FinishReason::MaxTokens | FinishReason::ContextLimit)
    }
}

/// One completion: the sampled ids (the EOS token included when it ended the sequence) and
/// the log-probability of each.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Completion {
    pub tokens: Vec<u32>,
    pub logprobs: Vec<f32>,
    pub finish: FinishReason,
}

/// Draw one token from `logits` (V,); returns the token and its log-probability.
///
/// Logits that are not all finite are an error, not a draw: NaN compares false with every
/// threshold, so the candidate set would come out empty (a model with corrupt weights used to
/// panic here), and a greedy pick among NaNs is meaningless.
pub fn sample_token(logits: &[f32], cfg: &SamplingConfig, rng: &mut StdRng) -> Result<(u32, f32)> {
    if let Some(i) = logits.iter().position(|z| !z.is_finite()) {
        return Err(LmError::NonFinite(format!(
            "the model's logit for token {i} is {} (are its weights finite?)",
            logits[i]
        )));
    }
    if logits.is_empty() {
        return Err(LmError::Generation("the model produced no logits".into()));
    }
    Ok(sample_finite(logits, cfg, rng))
}

fn sample_finite(logits: &[f32], cfg: &SamplingConfig, rng: &mut StdRng) -> (u32, f32) {
    let t = if cfg.greedy {
        1.0
    } else {
        cfg.temperature.max(1e-6) as f32
    };
    let lse = crate::kernels::Kernels::detected()
        .log_sum_exp(&logits.iter().map(|z| z / t).collect::<Vec<_>>());
    let logp = |i: usize| logits[i] / t - lse;
    if cfg.greedy {
        let mut best = 0usize;
        for (i, &z) in logits.iter().enumerate() {
            if z > logits[best] {
                best = i;
            }
        }
        return (best as u32, logp(best));
    }
    if cfg.top_k == 0 && cfg.top_p >= 1.0 {
        // Only min-p (or nothing) truncates: the kept set does not depend on the order, so
        // draw from it in token-id order without sorting.
        let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) / t;
        let floor = if cfg.min_p > 0.0 {
            top + (cfg.min_p as f32).ln()
        } else {
            f32::NEG_INFINITY
        };
        let probs: Vec<(usize, f32)> = (0..logits.len())
            .filter(|&i| logits[i] / t >= floor || logits[i] / t == top)
            .map(|i| (i, crate::kernels::exp_f32(logp(i))))
            .collect();
        let total: f32 = probs.iter().map(|p| p.1).sum();
        let mut u = rng.random::<f32>() * total;
        let mut pick = probs[probs.len() - 1].0;
        for &(i, p) in &probs {
            if u < p {
                pick = i;
                break;
            }
            u -= p;
        }
        return (pick as u32, logp(pick));
    }
    // Candidates sorted by probability (ties by id, so the order is total), then truncated by
    // top-k, min-p and top-p. Tokens that can pass min-p lie within ln(min_p) of the top logit
    // and form a prefix of that order, so only they need sorting (a full sort of the vocabulary
    // per row is most of the cost of a step otherwise); the margin absorbs rounding and the
    // exact test below still decides.
    let mut idx: Vec<usize> = Vec::new();
    if cfg.min_p > 0.0 {
        let top = logits.iter().copied().fold(f32::NEG_INFINITY, f32::max) / t;
        let floor = top + (cfg.min_p as f32).ln() - 1e-3 * (1.0 + top.abs());
        idx.extend((0..logits.len()).filter(|&i| logits[i] / t >= floor));
    }
    if idx.is_empty() {
        idx.extend(0..logits.len());
    }
    idx.sort_unstable_by(|&a, &b| logits[b].total_cmp(&logits[a]).then(a.cmp(&b)));
    if cfg.top_k > 0 {
        idx.truncate(cfg.top_k.max(1));
    }
    let probs: Vec<f32> = idx.iter().map(|&i| logp(i).exp()).collect();
    let pmax = probs[0];
    let mut keep = probs.len();
    if cfg.min_p > 0.0 {
        keep = probs
            .iter()
            .take_while(|&&p| p >= cfg.min_p as f32 * pmax)
            .count()
            .max(1);
    }
    if cfg.top_p < 1.0 {
        let mut acc = 0f32;
        let mut n = 0;
        for &p in &probs[..keep] {
            acc += p;
            n += 1;
            if acc >= cfg.top_p as f32 {
                break;
            }
        }
        keep = n.max(1);
    }
    let total: f32 = probs[..keep].iter().sum();
    let mut u = rng.random::<f32>() * total;
    let mut pick = idx[keep - 1];
    for (k, &p) in probs[..keep].iter().enumerate() {
        if u < p {
            pick = idx[k];
            break;
        }
        u -= p;
    }
    (pick as u32, logp(pick))
}
