//! Batched sampling with a KV cache. A group's prompt is prefilled once (`prefill`) and its
//! cache row (`kv_cache`) is shared by the G completion rows; every row then decodes one token
//! per step (`decode`) until EOS, a stop string or the token budget. Each sampled token
//! (`sampling`) comes with its log-probability under the temperature-scaled model distribution
//! before top-k/top-p/min-p truncation (what GRPO's ratio and TRL's `logprobs` use).

pub mod decode;
pub mod kv_cache;
mod prefill;
pub mod sampling;

pub use sampling::{sample_token, Completion, FinishReason, SamplingConfig};

use crate::error::{LmError, Result};
use crate::model::Model;
use crate::tokenizer::Tokenizer;
use decode::DecodeWeights;
use kv_cache::KvCache;
use rand::rngs::StdRng;
use rand::SeedableRng;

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
