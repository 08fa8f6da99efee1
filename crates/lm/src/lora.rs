//! LoRA (Hu et al. 2021): W' = W0 + (α/r)·B·A with A (r, in) Kaiming-uniform and B (out, r)
//! zero, so training starts from the base model exactly. Adapters are saved and loaded in the
//! PEFT layout so Python PEFT reads them and back.

use crate::error::{LmError, Result};
use crate::model::Model;
use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;

/// LoRA hyper-parameters; defaults from DESIGN.md §7 (r 8, α 16, dropout 0.05, q_proj+v_proj).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LoraConfig {
    /// Rank r of A (r, in) and B (out, r).
    pub r: usize,
    /// α; the update is scaled by α / r.
    pub alpha: f64,
    /// Dropout probability on the adapter input during training.
    pub dropout: f64,
    /// Module names (last path component: q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj,
    /// down_proj) that receive an adapter.
    pub target_modules: Vec<String>,
}

impl Default for LoraConfig {
    fn default() -> Self {
        LoraConfig {
            r: 8,
            alpha: 16.0,
            dropout: 0.05,
            target_modules: vec!["q_proj".into(), "v_proj".into()],
        }
    }
}

/// The adapter of one linear layer.
#[derive(Clone)]
pub struct LoraLayer {
    /// (r, in)
    pub a: Var,
    /// (out, r)
    pub b: Var,
    /// α / r
    pub scale: f64,
    pub dropout: f32,
    /// Whether B·A has been added into the base weight (then the adapter path is skipped).
    pub merged: bool,
}

impl LoraLayer {
    /// A ~ U(−1/√in, 1/√in) (PEFT's `kaiming_uniform_(a=√5)`), B = 0.
    pub fn new(
        in_f: usize,
        out_f: usize,
        cfg: &LoraConfig,
        rng: &mut StdRng,
        dev: &Device,
    ) -> Result<Self> {
        let bound = 1.0 / (in_f as f32).sqrt();
        let a: Vec<f32> = (0..cfg.r * in_f)
            .map(|_| (rng.random::<f32>() * 2.0 - 1.0) * bound)
            .collect();
        let a = Tensor::from_vec(a, (cfg.r, in_f), dev)?;
        let b = Tensor::zeros((out_f, cfg.r), DType::F32, dev)?;
        Ok(LoraLayer {
            a: Var::from_tensor(&a)?,
            b: Var::from_tensor(&b)?,
            scale: cfg.alpha / cfg.r as f64,
            dropout: cfg.dropout as f32,
            merged: false,
        })
    }

    /// (α/r)·(drop(x)·Aᵀ)·Bᵀ for x (…, in) → (…, out).
    pub fn delta(&self, x: &Tensor, rng: Option<&mut StdRng>) -> candle_core::Result<Tensor> {
        let x = match rng {
            Some(rng) if self.dropout > 0.0 => {
                let keep = 1.0 - self.dropout;
                let n = x.elem_count();
                let mask: Vec<f32> = (0..n)
                    .map(|_| {
                        if rng.random::<f32>() < keep {
                            1.0 / keep
                        } else {
                            0.0
                        }
                    })
                    .collect();
                (x * Tensor::from_vec(mask, x.shape(), x.device())?)?
            }
            _ => x.clone(),
        };
        let h = crate::autograd::plain_matmul(&x, self.a.as_tensor())?;
        let d = crate::autograd::plain_matmul(&h, self.b.as_tensor())?;
        d * self.scale
    }

    /// B·A·(α/r), the dense update, (out, in).
    pub fn dense_delta(&self) -> candle_core::Result<Tensor> {
        self.b.as_tensor().matmul(self.a.as_tensor())? * self.scale
    }
}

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
    /// Attach fresh adapters to every target module and freeze everything else.
    pub fn add_lora(&mut self, cfg: &LoraConfig, seed: u64) -> Result<()> {
        if cfg.r == 0 {
            return Err(LmError::Adapter("LoRA rank r must be at least 1".into()));
        }
        let mut rng = StdRng::seed_from_u64(seed);
        let dev = self.device().clone();
        let mut found = 0usize;
        self.set_all_trainable(false);
        for (name, lin) in self.linears_mut() {
            let short = name.rsplit('.').next().unwrap_or("");
            if cfg.target_modules.iter().any(|t| t == short) {
                lin.lora = Some(LoraLayer::new(
                    lin.in_features(),
                    lin.out_features(),
                    cfg,
                    &mut rng,
                    &dev,
                )?);
                found += 1;
            }
        }
        if found == 0 {
            return Err(LmError::Adapter(format!(
                "no module matches target_modules {:?}",
                cfg.target_modules
            )));
        }
        self.lora_config = Some(cfg.clone());
        Ok(())
    }

    /// Add B·A·(α/r) into every adapted base weight (for fast inference).
    pub fn merge_lora(&mut self) -> Result<()> {
        for (_, lin) in self.linears_mut() {
            if let Some(l) = &mut lin.lora {
                if !l.merged {
                    let w = (lin.weight.var.as_tensor() + l.dense_delta()?)?;
                    lin.weight.var.set(&w)?;
                    l.merged = true;
                }
            }
        }
        Ok(())
    }

    /// Undo `merge_lora`.
    pub fn unmerge_lora(&mut self) -> Result<()> {
        for (_, lin) in self.linears_mut() {
            if let Some(l) = &mut lin.lora {
                if l.merged {
                    let w = (lin.weight.var.as_tensor() - l.dense_delta()?)?;
                    lin.weight.var.set(&w)?;
                    l.merged = false;
                }
            }
        }
        Ok(())
    }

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
