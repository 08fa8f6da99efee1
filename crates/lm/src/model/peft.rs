//! LoRA adapters on disk in the PEFT layout: `adapter_config.json` and
//! `adapter_model.safetensors` with PEFT's tensor names, so Python PEFT loads what llmctrl
//! trains and back.

use super::lora::LoraConfig;
use crate::error::{LmError, Result};
use crate::model::Model;
use candle_core::{DType, Tensor, Var};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// `adapter_config.json` as PEFT writes it (fields PEFT needs to load; others it defaults).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PeftAdapterConfig {
    pub peft_type: String,
    pub r: usize,
    pub lora_alpha: f64,
    pub lora_dropout: f64,
    pub target_modules: Vec<String>,
    #[serde(default)]
    pub base_model_name_or_path: Option<String>,
    #[serde(default = "default_task")]
    pub task_type: Option<String>,
    #[serde(default)]
    pub bias: Option<String>,
    #[serde(default)]
    pub fan_in_fan_out: bool,
    #[serde(default)]
    pub inference_mode: bool,
    #[serde(default)]
    pub use_rslora: bool,
}

fn default_task() -> Option<String> {
    Some("CAUSAL_LM".into())
}

/// PEFT's name for the adapter tensor of `module` (an HF module path such as
/// `model.layers.0.self_attn.q_proj`).
pub fn peft_name(module: &str, which: char) -> String {
    format!("base_model.model.{module}.lora_{which}.weight")
}

impl Model {
    /// The adapter tensors under their PEFT names.
    pub fn lora_tensors(&self) -> Vec<(String, Var)> {
        let mut out = Vec::new();
        for (name, lin) in self.linears() {
            if let Some(l) = &lin.lora {
                out.push((peft_name(&name, 'A'), l.a.clone()));
                out.push((peft_name(&name, 'B'), l.b.clone()));
            }
        }
        out
    }

    /// Write `adapter_config.json` and `adapter_model.safetensors` in the PEFT layout.
    pub fn save_lora(&self, dir: &Path, base_model_name_or_path: Option<&str>) -> Result<()> {
        let cfg = self
            .lora_config
            .as_ref()
            .ok_or_else(|| LmError::Adapter("the model carries no LoRA adapter".into()))?;
        std::fs::create_dir_all(dir).map_err(|e| LmError::io(dir, e))?;
        let pc = PeftAdapterConfig {
            peft_type: "LORA".into(),
            r: cfg.r,
            lora_alpha: cfg.alpha,
            lora_dropout: cfg.dropout,
            target_modules: cfg.target_modules.clone(),
            base_model_name_or_path: base_model_name_or_path.map(str::to_string),
            task_type: Some("CAUSAL_LM".into()),
            bias: Some("none".into()),
            fan_in_fan_out: false,
            inference_mode: true,
            use_rslora: false,
        };
        let p = dir.join("adapter_config.json");
        let text = serde_json::to_string_pretty(&pc).map_err(|source| LmError::Json {
            path: p.clone(),
            source,
        })?;
        std::fs::write(&p, text).map_err(|e| LmError::io(&p, e))?;
        let tensors: HashMap<String, Tensor> = self
            .lora_tensors()
            .into_iter()
            .map(|(n, v)| (n, v.as_tensor().clone()))
            .collect();
        let p = dir.join("adapter_model.safetensors");
        candle_core::safetensors::save(&tensors, &p).map_err(|e| LmError::Safetensors {
            path: p.clone(),
            msg: e.to_string(),
        })
    }

    /// Load a PEFT LoRA adapter directory onto this model (replacing any adapter).
    pub fn load_lora(&mut self, dir: &Path) -> Result<()> {
        let p = dir.join("adapter_config.json");
        let text = std::fs::read_to_string(&p).map_err(|e| LmError::io(&p, e))?;
        let pc: PeftAdapterConfig =
            serde_json::from_str(&text).map_err(|source| LmError::Json {
                path: p.clone(),
                source,
            })?;
        if pc.peft_type != "LORA" {
            return Err(LmError::Adapter(format!(
                "{}: peft_type `{}` is not LORA",
                p.display(),
                pc.peft_type
            )));
        }
        if pc.use_rslora || pc.fan_in_fan_out {
            return Err(LmError::Adapter(format!(
                "{}: use_rslora / fan_in_fan_out adapters are not supported",
                p.display()
            )));
        }
        let cfg = LoraConfig {
            r: pc.r,
            alpha: pc.lora_alpha,
            dropout: pc.lora_dropout,
            target_modules: pc.target_modules.clone(),
        };
        let sp = dir.join("adapter_model.safetensors");
        let dev = self.device().clone();
        let mut tensors =
            candle_core::safetensors::load(&sp, &dev).map_err(|e| LmError::Safetensors {
                path: sp.clone(),
                msg: e.to_string(),
            })?;
        self.add_lora(&cfg, 0)?;
        let mut used = 0usize;
        for (name, lin) in self.linears_mut() {
            let Some(l) = &mut lin.lora else { continue };
            for (which, var) in [('A', &mut l.a), ('B', &mut l.b)] {
                let key = peft_name(&name, which);
                // PEFT names the adapter `default` inside the model but strips it on save;
                // accept both spellings.
                let alt = key.replace(
                    &format!(".lora_{which}.weight"),
                    &format!(".lora_{which}.default.weight"),
                );
                let t = tensors
                    .remove(&key)
                    .or_else(|| tensors.remove(&alt))
                    .ok_or_else(|| LmError::MissingTensor {
                        name: key.clone(),
                        expected: var.dims().to_vec(),
                    })?;
                if t.dims() != var.dims() {
                    return Err(LmError::ShapeMismatch {
                        name: key,
                        found: t.dims().to_vec(),
                        expected: var.dims().to_vec(),
                    });
                }
                *var = Var::from_tensor(&t.to_dtype(DType::F32)?)?;
                used += 1;
            }
        }
        if used == 0 {
            return Err(LmError::Adapter(format!(
                "{}: no adapter tensor used",
                sp.display()
            )));
        }
        Ok(())
    }
}
