//! The built-in `tiny` model (DESIGN.md §7): a Qwen3-architecture decoder of a few million
//! parameters and a byte-level BPE trained on the caller's corpus (the task texts), saved in
//! the HF layout so any HF tool can open it.

use crate::error::{LmError, Result};
use crate::model::config::{Config, RopeParameters, TokenIds};
use crate::model::Model;
use crate::tokenizer::{train_bpe, Tokenizer};
use candle_core::Device;
use serde::{Deserialize, Serialize};
use std::path::Path;

/// The size of the built-in model. The default is ≈ 3.4 M parameters with a 1024-token
/// vocabulary: small enough to train from scratch on 2 CPU cores in minutes.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TinySpec {
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    pub num_key_value_heads: usize,
    pub head_dim: usize,
    /// Longest sequence (prompt + completion) the model is built for.
    pub max_position_embeddings: usize,
}

impl Default for TinySpec {
    fn default() -> Self {
        TinySpec {
            vocab_size: 1024,
            hidden_size: 256,
            intermediate_size: 768,
            num_hidden_layers: 4,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            head_dim: 64,
            max_position_embeddings: 2048,
        }
    }
}

/// The Qwen3 `config.json` of the built-in model for a tokenizer with `eos`/`pad` ids.
pub fn tiny_config(spec: &TinySpec, vocab_size: usize, eos: u32, pad: Option<u32>) -> Config {
    Config {
        model_type: "qwen3".into(),
        vocab_size,
        hidden_size: spec.hidden_size,
        intermediate_size: spec.intermediate_size,
        num_hidden_layers: spec.num_hidden_layers,
        num_attention_heads: spec.num_attention_heads,
        num_key_value_heads: Some(spec.num_key_value_heads),
        head_dim: Some(spec.head_dim),
        rms_norm_eps: 1e-6,
        rope_theta: None,
        rope_parameters: Some(RopeParameters {
            rope_theta: 10_000.0,
            rope_type: Some("default".into()),
        }),
        rope_scaling: None,
        max_position_embeddings: spec.max_position_embeddings,
        tie_word_embeddings: true,
        attention_bias: false,
        hidden_act: "silu".into(),
        bos_token_id: None,
        eos_token_id: Some(TokenIds::One(eos)),
        pad_token_id: pad,
        architectures: vec!["Qwen3ForCausalLM".into()],
    }
}

/// A randomly initialised model for `tok` (seeded).
pub fn tiny_model(spec: &TinySpec, tok: &Tokenizer, seed: u64, device: &Device) -> Result<Model> {
    let eos = *tok
        .eos_ids
        .first()
        .ok_or_else(|| LmError::Tokenizer("tokenizer has no EOS token".into()))?;
    let cfg = tiny_config(spec, tok.vocab_size(), eos, tok.pad_id);
    Model::random(cfg, seed, device)
}

/// Train the tokenizer on `corpus` and build a fresh model for it.
pub fn build_tiny<S: AsRef<str> + Send + Sync>(
    corpus: &[S],
    spec: &TinySpec,
    seed: u64,
    device: &Device,
) -> Result<(Model, Tokenizer)> {
    let tok = train_bpe(corpus, spec.vocab_size)?;
    let model = tiny_model(spec, &tok, seed, device)?;
    Ok((model, tok))
}

/// Save a model and its tokenizer as a HF directory (`config.json`, `model.safetensors`,
/// `tokenizer.json`, `tokenizer_config.json`).
pub fn save_pretrained(model: &Model, tok: &Tokenizer, dir: &Path) -> Result<()> {
    model.save_hf(dir)?;
    tok.save_hf(dir)
}
