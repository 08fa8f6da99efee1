//! The model a command's `--model` and `--adapter` name, loaded through the one loader
//! ([`llmctrl_train::policy::load_policy`]), with its faults said in the flags' words.

use std::path::Path;

use llmctrl_lm::candle_core::Device;
use llmctrl_lm::LmError;
use llmctrl_train::policy::{load_policy, PolicyError};
use llmctrl_train::Policy;

use crate::input::input_error;

/// Loads `--model spec` (`tiny`: random weights from `seed`, its tokenizer trained on
/// `tiny_corpus`) with `--adapter` applied when given. A model or adapter that is not there,
/// or a config it cannot read, is the user's fault (exit 2).
pub fn load(
    spec: &str,
    adapter: Option<&Path>,
    tiny_corpus: &[String],
    seed: u64,
) -> anyhow::Result<Policy> {
    if spec != "tiny" && !Path::new(spec).exists() {
        return Err(input_error(format!(
            "--model {spec}: no such file or directory (expected `tiny`, a HF model directory or a .gguf file)"
        )));
    }
    if let Some(dir) = adapter {
        if !dir.join("adapter_config.json").is_file() {
            return Err(input_error(format!(
                "--adapter {}: no adapter_config.json there (expected a PEFT LoRA directory)",
                dir.display()
            )));
        }
    }
    load_policy(spec, adapter, tiny_corpus, seed, &Device::Cpu).map_err(|e| match e {
        PolicyError::Lm(e @ (LmError::Config(_) | LmError::Io { .. })) => {
            input_error(format!("--model {spec}: {e}"))
        }
        PolicyError::Adapter { path, source } => {
            anyhow::Error::new(source).context(format!("loading --adapter {}", path.display()))
        }
        e => anyhow::Error::new(e).context(format!("loading --model {spec}")),
    })
}

/// [`load`] of a stage's `--init` or `--model` to fine-tune (never `tiny`: the caller builds
/// a fresh one), its faults named by `flag`.
pub fn load_base(flag: &str, spec: &str) -> anyhow::Result<Policy> {
    load_policy(spec, None, &[], 0, &Device::Cpu).map_err(|e| input_error(format!("{flag}: {e}")))
}

/// The note a command prints before it acts with the untrained `tiny`.
pub fn note_random_tiny(seed: u64) {
    eprintln!(
        "note: `--model tiny` is the built-in architecture with random weights (seed {seed}); \
         pass the directory of a trained tiny model for meaningful output"
    );
}
