//! Batched sampling with a KV cache. A group's prompt is prefilled once and its cache row is
//! cloned into the G completion rows; every row then decodes one token per step until EOS, a
//! stop string or the token budget. Each sampled token comes with its log-probability under the
//! temperature-scaled model distribution before top-k/top-p/min-p truncation (what GRPO's ratio
//! and TRL's `logprobs` use).

use crate::decode::DecodeWeights;
use crate::error::{LmError, Result};
use crate::kv_cache::KvCache;
use crate::model::Model;
use crate::tokenizer::Tokenizer;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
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

/// Whether the tail of `tokens` decodes to text containing a stop string.
fn hits_stop(tokens: &[u32], stops: &[String], tok: Option<&Tokenizer>) -> Result<bool> {
    let Some(tok) = tok else { return Ok(false) };
    if stops.is_empty() {
        return Ok(false);
    }
    let longest = stops.iter().map(|s| s.len()).max().unwrap_or(0);
    // A token decodes to at least one byte, so the last `longest` tokens cover any stop string
    // that the newest token completed; a few more cover partial UTF-8 at the window edge.
    let from = tokens.len().saturating_sub(longest + 4);
    let text = tok.decode(&tokens[from..])?;
    Ok(stops.iter().any(|s| text.contains(s.as_str())))
}

/// Sample one completion for each of `prompts` (different lengths are fine: rows have their
/// own caches). `tok` is needed only for stop strings and default EOS ids.
pub fn generate(
    model: &Model,
    prompts: &[Vec<u32>],
    cfg: &SamplingConfig,
    tok: Option<&Tokenizer>,
) -> Result<Vec<Completion>> {
    let mut cache = KvCache::default();
    let mut first = Vec::with_capacity(prompts.len());
    for p in prompts {
        check_room(model, p)?;
        let (row, logits) = model.prefill(p)?;
        cache.rows.push(row);
        first.push(logits);
    }
    decode_loop(model, cache, first, cfg, tok)
}

/// Sample `n` completions of one prompt (a GRPO group): the prompt is prefilled once.
pub fn generate_group(
    model: &Model,
    prompt: &[u32],
    n: usize,
    cfg: &SamplingConfig,
    tok: Option<&Tokenizer>,
) -> Result<Vec<Completion>> {
    check_room(model, prompt)?;
    let (row, logits) = model.prefill(prompt)?;
    let cache = KvCache::fork(&row, n);
    decode_loop(model, cache, vec![logits; n], cfg, tok)
}

/// A prompt must leave room for at least one new token in the model's context.
fn check_room(model: &Model, prompt: &[u32]) -> Result<()> {
    let max = model.cfg.max_position_embeddings;
    if prompt.len() >= max {
        return Err(LmError::Generation(format!(
            "the prompt has {} tokens and leaves no room in the model's {max} positions",
            prompt.len()
        )));
    }
    Ok(())
}

fn decode_loop(
    model: &Model,
    mut cache: KvCache,
    mut logits: Vec<Vec<f32>>,
    cfg: &SamplingConfig,
    tok: Option<&Tokenizer>,
) -> Result<Vec<Completion>> {
    let n = cache.rows.len();
    let eos: Vec<u32> = if cfg.eos_ids.is_empty() {
        tok.map(|t| t.eos_ids.clone()).unwrap_or_default()
    } else {
        cfg.eos_ids.clone()
    };
    let max_pos = model.cfg.max_position_embeddings;
    let vocab = model.cfg.vocab_size;
    // The candle graph is the reference; decoding one token per row is far cheaper without it.
    let weights = DecodeWeights::new(model)?;
    let mut rng = StdRng::seed_from_u64(cfg.seed);
    let mut out: Vec<Completion> = (0..n)
        .map(|_| Completion {
            tokens: Vec::new(),
            logprobs: Vec::new(),
            finish: FinishReason::MaxTokens,
        })
        .collect();
    // Room for every new position up front: growing the caches step by step copies them and
    // faults in fresh pages over and over.
    let kv_row = model.cfg.num_kv_heads() * model.cfg.head_dim();
    let room = cfg.max_new_tokens.min(max_pos) * kv_row;
    for row in cache.rows.iter_mut() {
        for (k, v) in row.layers.iter_mut() {
            k.reserve(room);
            v.reserve(room);
        }
    }
    // `active[i]` = index into `out` of cache row i.
    let mut active: Vec<usize> = (0..n).collect();
    for step in 0..cfg.max_new_tokens {
        let mut sampled = Vec::with_capacity(active.len());
        let mut keep = Vec::with_capacity(active.len());
        for (row, &i) in active.iter().enumerate() {
            let (t, lp) = sample_token(&logits[row], cfg, &mut rng)?;
            let c = &mut out[i];
            c.tokens.push(t);
            c.logprobs.push(lp);
            let done = if eos.contains(&t) {
                c.finish = FinishReason::Eos;
                true
            } else if hits_stop(&c.tokens, &cfg.stop_strings, tok)? {
                c.finish = FinishReason::StopString;
                true
            } else {
                false
            };
            keep.push(!done);
            sampled.push(t);
        }
        // A row whose prompt and completion fill the context ends here with what it has (so
        // that prompt + completion can still be scored in one pass); the others go on.
        for (row, k) in keep.iter_mut().enumerate() {
            if *k && cache.rows[row].len + 1 >= max_pos {
                *k = false;
                out[active[row]].finish = FinishReason::ContextLimit;
            }
        }
        let next: Vec<u32> = sampled
            .iter()
            .zip(&keep)
            .filter_map(|(&t, &k)| k.then_some(t))
            .collect();
        cache.retain(&keep);
        active = active
            .into_iter()
            .zip(&keep)
            .filter_map(|(i, &k)| k.then_some(i))
            .collect();
        if active.is_empty() || step + 1 == cfg.max_new_tokens {
            break;
        }
        let flat = weights.step(&next, &mut cache)?;
        logits = flat.chunks(vocab).map(|c| c.to_vec()).collect();
    }
    Ok(out)
}
