//! LoRA (Hu et al. 2021): W' = W0 + (α/r)·B·A with A (r, in) Kaiming-uniform and B (out, r)
//! zero, so training starts from the base model exactly. Adapters are saved and loaded in the
//! PEFT layout (`peft`) so Python PEFT reads them and back.

use crate::error::{LmError, Result};
use crate::model::Model;
use candle_core::{DType, Device, Tensor, Var};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};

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
}
