//! The model configuration, read straight from a Hugging Face `config.json` of the Qwen3, Qwen2
//! or Llama families.

use crate::error::{LmError, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

/// Which checkpoint family the config describes; it decides the two architectural switches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Family {
    /// Per-head RMSNorm on q and k (`self_attn.q_norm`, `self_attn.k_norm`), no biases.
    Qwen3,
    /// Biases on q, k and v projections.
    Qwen2,
    /// Llama / SmolLM / Mistral-style: no qk-norm, biases only if `attention_bias`.
    Llama,
}

/// Rotary-embedding parameters as transformers v5 writes them (`rope_parameters`).
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct RopeParameters {
    pub rope_theta: f64,
    #[serde(default)]
    pub rope_type: Option<String>,
}

/// EOS may be one id or a list of ids in HF configs.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
#[serde(untagged)]
pub enum TokenIds {
    One(u32),
    Many(Vec<u32>),
}

impl TokenIds {
    pub fn to_vec(&self) -> Vec<u32> {
        match self {
            TokenIds::One(id) => vec![*id],
            TokenIds::Many(ids) => ids.clone(),
        }
    }
}

/// The subset of a HF `config.json` this decoder uses. Unknown fields are ignored on purpose:
/// real checkpoints carry dozens of fields (dtype, transformers_version, ...) that do not change
/// the mathematics.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Config {
    pub model_type: String,
    pub vocab_size: usize,
    pub hidden_size: usize,
    pub intermediate_size: usize,
    pub num_hidden_layers: usize,
    pub num_attention_heads: usize,
    #[serde(default)]
    pub num_key_value_heads: Option<usize>,
    #[serde(default)]
    pub head_dim: Option<usize>,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    /// transformers < 5 writes `rope_theta` at top level; v5 nests it in `rope_parameters`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_theta: Option<f64>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_parameters: Option<RopeParameters>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub rope_scaling: Option<serde_json::Value>,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: usize,
    #[serde(default)]
    pub tie_word_embeddings: bool,
    #[serde(default)]
    pub attention_bias: bool,
    #[serde(default = "default_act")]
    pub hidden_act: String,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub bos_token_id: Option<TokenIds>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub eos_token_id: Option<TokenIds>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub pad_token_id: Option<u32>,
    #[serde(default)]
    pub architectures: Vec<String>,
}

fn default_eps() -> f64 {
    1e-6
}
fn default_max_pos() -> usize {
    4096
}
fn default_act() -> String {
    "silu".to_string()
}

impl Config {
    /// Read and validate a `config.json`.
    pub fn from_file(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| LmError::io(path, e))?;
        let cfg: Config = serde_json::from_str(&text).map_err(|source| LmError::Json {
            path: path.to_path_buf(),
            source,
        })?;
        cfg.validate()?;
        Ok(cfg)
    }

    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    pub fn family(&self) -> Result<Family> {
        match self.model_type.as_str() {
            "qwen3" => Ok(Family::Qwen3),
            "qwen2" => Ok(Family::Qwen2),
            "llama" | "mistral" => Ok(Family::Llama),
            other => Err(LmError::Config(format!(
                "model_type `{other}` is not supported; expected qwen3, qwen2 or llama"
            ))),
        }
    }

    pub fn num_kv_heads(&self) -> usize {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> usize {
        self.head_dim
            .unwrap_or(self.hidden_size / self.num_attention_heads)
    }

    pub fn rope_theta(&self) -> f64 {
        self.rope_parameters
            .as_ref()
            .map(|p| p.rope_theta)
            .or(self.rope_theta)
            .unwrap_or(10_000.0)
    }

    /// Whether q/k/v projections carry a bias.
    pub fn qkv_bias(&self) -> bool {
        match self.family() {
            Ok(Family::Qwen2) => true,
            _ => self.attention_bias,
        }
    }

    /// Whether the output projection carries a bias (Llama `attention_bias` applies to o_proj
    /// too; Qwen2 has none there).
    pub fn o_bias(&self) -> bool {
        match self.family() {
            Ok(Family::Qwen2) => false,
            _ => self.attention_bias,
        }
    }

    pub fn eos_ids(&self) -> Vec<u32> {
        self.eos_token_id
            .as_ref()
            .map(TokenIds::to_vec)
            .unwrap_or_default()
    }

    pub fn validate(&self) -> Result<()> {
        self.family()?;
        // Sizes come from a file and are checked before anything is allocated from them: a
        // `num_hidden_layers` of 1e15 used to abort on a 512 PB allocation. The limits are far
        // above any model this CPU code can hold, and far below what overflows.
        let sizes = [
            ("vocab_size", self.vocab_size, 1 << 22),
            ("hidden_size", self.hidden_size, 1 << 16),
            ("intermediate_size", self.intermediate_size, 1 << 18),
            ("num_hidden_layers", self.num_hidden_layers, 1 << 10),
            ("num_attention_heads", self.num_attention_heads, 1 << 10),
            ("num_key_value_heads", self.num_kv_heads(), 1 << 10),
            (
                "max_position_embeddings",
                self.max_position_embeddings,
                1 << 22,
            ),
        ];
        for (name, v, max) in sizes {
            if v == 0 || v > max {
                return Err(LmError::Config(format!(
                    "{name} = {v} is out of range (1..={max})"
                )));
            }
        }
        if let Some(d) = self.head_dim {
            if d == 0 || d > 1 << 12 {
                return Err(LmError::Config(format!(
                    "head_dim = {d} is out of range (1..=4096)"
                )));
            }
        } else if self.hidden_size < self.num_attention_heads {
            return Err(LmError::Config(format!(
                "hidden_size {} is smaller than num_attention_heads {}",
                self.hidden_size, self.num_attention_heads
            )));
        }
        if !(self.rms_norm_eps.is_finite() && self.rms_norm_eps > 0.0) {
            return Err(LmError::Config(format!(
                "rms_norm_eps = {} must be a positive number",
                self.rms_norm_eps
            )));
        }
        let theta = self.rope_theta();
        if !(theta.is_finite() && theta > 1.0) {
            return Err(LmError::Config(format!(
                "rope_theta = {theta} must be a finite number above 1"
            )));
        }
        if self.hidden_act != "silu" {
            return Err(LmError::Config(format!(
                "hidden_act `{}` is not supported; expected silu",
                self.hidden_act
            )));
        }
        if !self.num_attention_heads.is_multiple_of(self.num_kv_heads()) {
            return Err(LmError::Config(format!(
                "num_attention_heads {} is not a multiple of num_key_value_heads {}",
                self.num_attention_heads,
                self.num_kv_heads()
            )));
        }
        if !self.head_dim().is_multiple_of(2) {
            return Err(LmError::Config(format!(
                "head_dim {} must be even for rotary embeddings",
                self.head_dim()
            )));
        }
        let rope_type = self
            .rope_parameters
            .as_ref()
            .and_then(|p| p.rope_type.clone())
            .or_else(|| {
                self.rope_scaling.as_ref().and_then(|s| {
                    s.get("rope_type")
                        .or_else(|| s.get("type"))
                        .and_then(|v| v.as_str())
                        .map(str::to_string)
                })
            });
        if let Some(t) = rope_type {
            if t != "default" {
                return Err(LmError::Config(format!(
                    "rope type `{t}` is not supported; only the default rotary embedding is"
                )));
            }
        }
        Ok(())
    }
}
