//! One typed config per stage (TOML, unknown keys rejected), with the paper's defaults
//! (DESIGN.md §8; Tables I–II of the paper) and the `smoke`, `quick` and `paper` presets.

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

mod grpo;
mod pretrain;
mod sft;

pub use grpo::{paper_grpo_steps, validate_grpo, GrpoConfig};
pub use pretrain::{validate_pretrain, PretrainConfig};
pub use sft::{validate_sft, SftConfig};

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("reading config {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("unknown preset '{0}' (expected smoke, quick or paper)")]
    Preset(String),
    #[error("config: {0}")]
    Invalid(String),
}

/// How much compute a run gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Seconds: for CI and end-to-end tests.
    Smoke,
    /// Minutes per system on 2 CPU cores with the `tiny` model (the CPU default).
    Quick,
    /// A pretraining of 76,800 short prompted examples on a narrower model, then the quick SFT
    /// at four times its replay (format gate 90 %) and the quick GRPO (docs/control-quality.md,
    /// rows 37-39): about an hour per system on 2 CPU cores (issue 11's longer CPU preset).
    Long,
    /// The paper's step counts.
    Paper,
}

impl Preset {
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        match s {
            "smoke" => Ok(Preset::Smoke),
            "quick" => Ok(Preset::Quick),
            "long" => Ok(Preset::Long),
            "paper" => Ok(Preset::Paper),
            other => Err(ConfigError::Preset(other.to_string())),
        }
    }
}

/// LoRA settings (DESIGN.md §7): the paper's "LoRA-Based Fine-Tuning" section — rank 8,
/// alpha 16, dropout 0.05 on the query and value projections of every attention block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraSettings {
    /// Rank r of the update B·A. Default 8: the paper (Table I, "LoRA (rank 8)").
    pub rank: usize,
    /// Scale α: the update is (α / r)·B·A. Default 16: the paper's LoRA section.
    pub alpha: f64,
    /// Dropout on the adapter's input while training. Default 0.05: the paper's LoRA section.
    pub dropout: f64,
    /// The linear layers that get an adapter, by their HF names. Default `q_proj`, `v_proj`:
    /// the paper's "query and value projection layers".
    pub target_modules: Vec<String>,
}

impl Default for LoraSettings {
    fn default() -> Self {
        Self {
            rank: 8,
            alpha: 16.0,
            dropout: 0.05,
            target_modules: vec!["q_proj".into(), "v_proj".into()],
        }
    }
}

/// Reads a TOML config of type `T`, rejecting unknown keys with the file and key named.
pub fn load_toml<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.display().to_string(),
        message: e.to_string(),
    })
}

#[cfg(test)]
mod tests;
