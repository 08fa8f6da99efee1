//! The policy being trained: a model, its tokenizer, and how it is saved and loaded.
//!
//! A policy trained with LoRA is saved as a PEFT adapter (`adapter/`) that names its base
//! model; one trained in full (the built-in `tiny` model) as a Hugging Face directory
//! (`model/`). `load_trained` reads either back.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor, Var};
use llmctrl_lm::{LoraConfig, Model, Tokenizer};
use thiserror::Error;

use crate::config::LoraSettings;
use crate::stage_dir::{ADAPTER_DIR, MODEL_DIR};

#[derive(Debug, Error)]
pub enum PolicyError {
    #[error(transparent)]
    Lm(#[from] llmctrl_lm::LmError),
    #[error(transparent)]
    Candle(#[from] candle_core::Error),
    #[error("{0}")]
    Invalid(String),
    /// A PEFT adapter that does not fit its model or cannot be read.
    #[error("adapter {}: {source}", path.display())]
    Adapter {
        path: PathBuf,
        #[source]
        source: llmctrl_lm::LmError,
    },
}

/// A model, its tokenizer, and where its base weights came from.
pub struct Policy {
    pub model: Model,
    pub tok: Tokenizer,
    /// The base model spec (`tiny`, a HF directory or a `.gguf` file) for adapter configs.
    pub base: String,
    /// Whether training touches LoRA adapters only.
    pub lora: bool,
}

pub use llmctrl_tasks::prompt::{render_prompt, PROMPT_SEPARATOR};

/// Every printable ASCII character, added to the tokenizer corpus of an untrained `tiny` so
/// that any prompt tokenises.
fn printable() -> String {
    (32u8..127).map(char::from).collect()
}

/// The one model loader of llmctrl: the policy `spec` names, with the PEFT LoRA adapter in
/// `adapter` applied on top when given.
///
/// `spec` is what every `--model` takes:
/// - `tiny`: the built-in architecture with random weights from `seed` (noise until trained),
///   its BPE tokenizer trained on `tiny_corpus` and every printable character;
/// - a Hugging Face directory (config.json, *.safetensors, tokenizer.json), such as the
///   `model/` of a stage trained in full;
/// - a `.gguf` file.
///
/// A trained stage directory is read by [`Policy::load_trained`], which finds its `model/` or
/// `adapter/` and loads that through this function.
pub fn load_policy(
    spec: &str,
    adapter: Option<&Path>,
    tiny_corpus: &[String],
    seed: u64,
    device: &Device,
) -> Result<Policy, PolicyError> {
    let mut policy = if spec == "tiny" {
        let mut corpus = tiny_corpus.to_vec();
        corpus.push(printable());
        Policy::tiny(&corpus, seed, device)?
    } else {
        let path = Path::new(spec);
        if !path.exists() {
            return Err(PolicyError::Invalid(format!(
                "model '{spec}' is neither `tiny` nor an existing HF directory or .gguf file"
            )));
        }
        let (model, tok) = llmctrl_lm::weights::load_path(path, device)?;
        Policy {
            model,
            tok,
            base: spec.to_string(),
            lora: false,
        }
    };
    if let Some(dir) = adapter {
        if !dir.join("adapter_config.json").is_file() {
            return Err(PolicyError::Invalid(format!(
                "adapter {}: no adapter_config.json there (expected a PEFT LoRA directory)",
                dir.display()
            )));
        }
        policy
            .model
            .load_lora(dir)
            .map_err(|source| PolicyError::Adapter {
                path: dir.to_path_buf(),
                source,
            })?;
        policy.lora = true;
    }
    Ok(policy)
}

impl Policy {
    /// The built-in `tiny` model: a BPE tokenizer trained on `corpus` and a fresh model.
    pub fn tiny(corpus: &[String], seed: u64, device: &Device) -> Result<Self, PolicyError> {
        Self::tiny_with(corpus, &llmctrl_lm::TinySpec::default(), seed, device)
    }

    /// [`Policy::tiny`] of another size.
    pub fn tiny_with(
        corpus: &[String],
        spec: &llmctrl_lm::TinySpec,
        seed: u64,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let (model, tok) = llmctrl_lm::build_tiny(corpus, spec, seed, device)?;
        Ok(Self {
            model,
            tok,
            base: "tiny".into(),
            lora: false,
        })
    }

    /// Makes every weight trainable (full fine-tuning), or adds LoRA adapters and freezes the
    /// base.
    pub fn prepare_training(
        &mut self,
        lora: Option<&LoraSettings>,
        seed: u64,
    ) -> Result<(), PolicyError> {
        match lora {
            None => {
                self.model.set_all_trainable(true);
                self.lora = false;
            }
            Some(l) => {
                self.model.set_all_trainable(false);
                let cfg = LoraConfig {
                    r: l.rank,
                    alpha: l.alpha,
                    dropout: l.dropout,
                    target_modules: l.target_modules.clone(),
                };
                self.model.add_lora(&cfg, seed)?;
                self.lora = true;
            }
        }
        Ok(())
    }

    /// Token ids of a prompt, ready for the answer to follow.
    pub fn prompt_ids(&self, prompt: &str) -> Result<Vec<u32>, PolicyError> {
        Ok(self.tok.encode(&render_prompt(prompt))?)
    }

    pub fn eos(&self) -> u32 {
        self.tok.eos_ids.first().copied().unwrap_or(0)
    }

    /// The variables the optimizer updates, with their names (sorted, so the order is stable).
    pub fn trainable(&self) -> Vec<(String, Var)> {
        let mut vars = self.model.trainable_vars();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        vars
    }

    /// The trainable tensors by name, for checkpoints.
    pub fn trainable_tensors(&self) -> HashMap<String, Tensor> {
        self.trainable()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect()
    }

    /// Restores trainable tensors saved by [`Policy::trainable_tensors`].
    pub fn set_trainable_tensors(
        &self,
        tensors: &HashMap<String, Tensor>,
    ) -> Result<(), PolicyError> {
        for (name, var) in self.trainable() {
            let t = tensors.get(&name).ok_or_else(|| {
                PolicyError::Invalid(format!("checkpoint has no tensor '{name}'"))
            })?;
            if t.dims() != var.dims() {
                return Err(PolicyError::Invalid(format!(
                    "checkpoint tensor '{name}' has shape {:?}, the model {:?}",
                    t.dims(),
                    var.dims()
                )));
            }
            var.set(&t.to_dtype(var.dtype())?)?;
        }
        Ok(())
    }

    /// Saves the trained policy under `dir`: `adapter/` (PEFT) or `model/` (HF).
    pub fn save(&self, dir: &Path) -> Result<PathBuf, PolicyError> {
        if self.lora {
            let out = dir.join(ADAPTER_DIR);
            self.model.save_lora(&out, Some(&self.base))?;
            Ok(out)
        } else {
            let out = dir.join(MODEL_DIR);
            llmctrl_lm::save_pretrained(&self.model, &self.tok, &out)?;
            Ok(out)
        }
    }

    /// Loads a policy saved by [`Policy::save`] under `dir` (a stage directory) through
    /// [`load_policy`]. An adapter needs its base: the one recorded in `adapter_config.json`,
    /// unless `base` overrides it.
    pub fn load_trained(
        dir: &Path,
        base: Option<&str>,
        device: &Device,
    ) -> Result<Self, PolicyError> {
        let adapter = dir.join(ADAPTER_DIR);
        if adapter.join("adapter_config.json").exists() {
            let recorded = read_adapter_base(&adapter)?;
            let base_spec = base.map(str::to_string).or(recorded).ok_or_else(|| {
                PolicyError::Invalid(format!(
                    "{}: the adapter names no base model; pass --model",
                    adapter.display()
                ))
            })?;
            // The random `tiny` cannot be rebuilt: a LoRA on it names its saved base/ instead.
            if base_spec == "tiny" {
                return Err(PolicyError::Invalid(format!(
                    "model '{base_spec}' is neither `tiny` nor an existing HF directory or .gguf file"
                )));
            }
            return load_policy(&base_spec, Some(&adapter), &[], 0, device);
        }
        let model_dir = dir.join(MODEL_DIR);
        if model_dir.join("config.json").exists() {
            return load_policy(&model_dir.display().to_string(), None, &[], 0, device);
        }
        Err(PolicyError::Invalid(format!(
            "{} holds no trained policy (expected adapter/adapter_config.json or model/config.json)",
            dir.display()
        )))
    }
}

fn read_adapter_base(dir: &Path) -> Result<Option<String>, PolicyError> {
    let p = dir.join("adapter_config.json");
    let text = std::fs::read_to_string(&p)
        .map_err(|e| PolicyError::Invalid(format!("{}: {e}", p.display())))?;
    let v: serde_json::Value = serde_json::from_str(&text)
        .map_err(|e| PolicyError::Invalid(format!("{}: {e}", p.display())))?;
    Ok(v.get("base_model_name_or_path")
        .and_then(|b| b.as_str())
        .map(str::to_string))
}

/// Serialises tensors to safetensors bytes (sorted names: same tensors, same bytes).
pub fn tensors_to_bytes(tensors: &HashMap<String, Tensor>) -> Result<Vec<u8>, PolicyError> {
    let mut items: Vec<(&String, &Tensor)> = tensors.iter().collect();
    items.sort_by(|a, b| a.0.cmp(b.0));
    safetensors::serialize(items, None)
        .map_err(|e| PolicyError::Invalid(format!("serialising tensors: {e}")))
}

pub fn tensors_from_bytes(
    bytes: &[u8],
    device: &Device,
) -> Result<HashMap<String, Tensor>, PolicyError> {
    Ok(candle_core::safetensors::load_buffer(bytes, device)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn prompt_ids_encode_the_rendered_prompt() {
        let prompt = "System.\n\nUser: x = 1 m.";
        let p = Policy::tiny(&[prompt.to_string()], 0, &Device::Cpu).unwrap();
        assert_eq!(render_prompt(prompt), format!("{prompt}\n"));
        assert_eq!(
            p.prompt_ids(prompt).unwrap(),
            p.tok.encode(&render_prompt(prompt)).unwrap()
        );
    }
}
