//! The decoder: one struct for the Qwen3, Qwen2 and Llama families, tensor names as in the HF
//! checkpoints (`model.layers.{i}.self_attn.q_proj.weight`, ...). `forward` is the reference
//! forward pass (batch × sequence, autograd through every op, used by prefill and scoring); the
//! training pass (`train_pass`) and the decode step (`decode`) compute the same function
//! without candle and are tested against it.

mod blocks;
pub mod config;
pub mod gguf;
pub mod linear;
pub mod lora;
pub mod peft;
mod source;
pub mod tiny;
pub mod weights;

pub use blocks::{Attention, Layer, Mlp, Part, PartMut};

use crate::attention::causal_attention;
use crate::autograd::{self, RopeTable};
use crate::error::{LmError, Result};
use crate::model::config::{Config, Family};
use crate::model::linear::{Linear, Param};
use crate::model::lora::LoraConfig;
use candle_core::{DType, Device, Tensor, D};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use source::{linear, param, Checkpoint, RandomInit, ShapeList, TensorSource};
use std::collections::HashMap;
use std::sync::Arc;

/// Keys and values of one layer as produced by a full forward: (B, T, Hkv, D) each.
pub type LayerKv = (Tensor, Tensor);

/// The decoder. `Clone` is shallow (weights shared); see `deep_clone`.
#[derive(Clone)]
pub struct Model {
    pub cfg: Config,
    family: Family,
    pub embed_tokens: Param,
    pub layers: Vec<Layer>,
    pub norm: Param,
    /// None when the LM head is tied to `embed_tokens`.
    pub lm_head: Option<Linear>,
    pub(crate) lora_config: Option<LoraConfig>,
    device: Device,
}

impl Model {
    /// Build from tensors named as in the HF checkpoint (any float dtype; converted to f32).
    pub fn from_tensors(cfg: Config, t: HashMap<String, Tensor>, device: &Device) -> Result<Self> {
        let mut src = Checkpoint { tensors: t, device };
        Self::build(cfg, &mut src, device)
    }

    /// A randomly initialised model: weights ~ N(0, 0.02²) as transformers' `initializer_range`,
    /// norms 1, biases 0. Seeded.
    pub fn random(cfg: Config, seed: u64, device: &Device) -> Result<Self> {
        let mut src = RandomInit {
            rng: StdRng::seed_from_u64(seed),
            device,
        };
        Self::build(cfg, &mut src, device)
    }

    /// Every tensor of the checkpoint with its shape, in HF names.
    pub fn tensor_shapes(cfg: &Config) -> Result<Vec<(String, Vec<usize>)>> {
        let mut list = ShapeList::default();
        Self::build(cfg.clone(), &mut list, &Device::Cpu)?;
        Ok(list.0)
    }

    fn build(cfg: Config, src: &mut dyn TensorSource, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let family = cfg.family()?;
        let (c, v) = (cfg.hidden_size, cfg.vocab_size);
        let embed_tokens = param(src, "model.embed_tokens", &[v, c])?;
        // Not `with_capacity(num_hidden_layers)`: the count comes from a file, and a layer the
        // file does not hold is a missing-tensor error below, not an allocation.
        let mut layers = Vec::new();
        for l in 0..cfg.num_hidden_layers {
            layers.push(Layer::new(&cfg, src, &format!("model.layers.{l}"))?);
        }
        let norm = param(src, "model.norm", &[c])?;
        let lm_head = if cfg.tie_word_embeddings {
            None
        } else {
            Some(linear(src, "lm_head", v, c, false)?)
        };
        Ok(Model {
            cfg,
            family,
            embed_tokens,
            layers,
            norm,
            lm_head,
            lora_config: None,
            device: device.clone(),
        })
    }

    /// Every parameter of the model under its HF module path, in the order of
    /// `tensor_shapes`: the one walk every list of names below comes from.
    pub fn visit_params<'a>(&'a self, f: &mut dyn FnMut(&str, Part<'a>)) {
        f("model.embed_tokens", Part::Param(&self.embed_tokens));
        for (l, layer) in self.layers.iter().enumerate() {
            layer.visit_params(&format!("model.layers.{l}"), f);
        }
        f("model.norm", Part::Param(&self.norm));
        if let Some(h) = &self.lm_head {
            f("lm_head", Part::Linear(h));
        }
    }

    /// `visit_params` by mutable reference.
    pub fn visit_params_mut<'a>(&'a mut self, f: &mut dyn FnMut(&str, PartMut<'a>)) {
        f("model.embed_tokens", PartMut::Param(&mut self.embed_tokens));
        for (l, layer) in self.layers.iter_mut().enumerate() {
            layer.visit_params_mut(&format!("model.layers.{l}"), f);
        }
        f("model.norm", PartMut::Param(&mut self.norm));
        if let Some(h) = &mut self.lm_head {
            f("lm_head", PartMut::Linear(h));
        }
    }

    pub fn device(&self) -> &Device {
        &self.device
    }

    pub fn family(&self) -> Family {
        self.family
    }

    /// Every linear layer with its HF module path (`model.layers.0.self_attn.q_proj`).
    pub fn linears(&self) -> Vec<(String, &Linear)> {
        let mut out = Vec::new();
        self.visit_params(&mut |name, part| {
            if let Part::Linear(l) = part {
                out.push((name.to_string(), l));
            }
        });
        out
    }

    pub fn linears_mut(&mut self) -> Vec<(String, &mut Linear)> {
        let mut out = Vec::new();
        self.visit_params_mut(&mut |name, part| {
            if let PartMut::Linear(l) = part {
                out.push((name.to_string(), l));
            }
        });
        out
    }

    /// Every base parameter under its HF tensor name (LoRA tensors excluded): the single
    /// weights first, then the linear layers' weights and biases, each in walk order (the
    /// order of the optimiser's variables, and so of its saved moments).
    pub fn params(&self) -> Vec<(String, &Param)> {
        let mut single = Vec::new();
        let mut linear = Vec::new();
        self.visit_params(&mut |name, part| match part {
            Part::Param(p) => single.push((format!("{name}.weight"), p)),
            Part::Linear(l) => {
                linear.push((format!("{name}.weight"), &l.weight));
                if let Some(b) = &l.bias {
                    linear.push((format!("{name}.bias"), b));
                }
            }
        });
        single.extend(linear);
        single
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        let mut out = Vec::new();
        self.visit_params_mut(&mut |_, part| match part {
            PartMut::Param(p) => out.push(p),
            PartMut::Linear(l) => {
                out.push(&mut l.weight);
                if let Some(b) = &mut l.bias {
                    out.push(b);
                }
            }
        });
        out
    }

    /// An independent copy (e.g. the frozen reference policy of GRPO). `clone()` shares the
    /// weight storage, so training one clone would move the other.
    pub fn deep_clone(&self) -> Result<Model> {
        let mut m = self.clone();
        for p in m.params_mut() {
            // `detach` drops the variable flag, so `from_tensor` copies the storage.
            p.var = candle_core::Var::from_tensor(&p.var.as_tensor().detach())?;
        }
        for (_, lin) in m.linears_mut() {
            if let Some(l) = &mut lin.lora {
                l.a = candle_core::Var::from_tensor(&l.a.as_tensor().detach())?;
                l.b = candle_core::Var::from_tensor(&l.b.as_tensor().detach())?;
            }
        }
        Ok(m)
    }

    /// Full-parameter training (true) or a frozen base (false).
    pub fn set_all_trainable(&mut self, trainable: bool) {
        for p in self.params_mut() {
            p.trainable = trainable;
        }
    }

    /// The variables an optimiser updates, with their names: LoRA A/B (PEFT names) when the
    /// model carries adapters, else every trainable base weight (HF names).
    pub fn trainable_vars(&self) -> Vec<(String, candle_core::Var)> {
        let mut out: Vec<_> = self
            .params()
            .into_iter()
            .filter(|(_, p)| p.trainable)
            .map(|(n, p)| (n, p.var.clone()))
            .collect();
        out.extend(self.lora_tensors());
        out
    }

    /// Number of scalars the optimiser updates.
    pub fn num_trainable_params(&self) -> usize {
        self.trainable_vars()
            .iter()
            .map(|(_, v)| v.elem_count())
            .sum()
    }

    /// Number of scalars in the base model.
    pub fn num_params(&self) -> usize {
        self.params().iter().map(|(_, p)| p.var.elem_count()).sum()
    }

    /// The base weights as a name → tensor map (HF names), e.g. for saving.
    pub fn state_dict(&self) -> HashMap<String, Tensor> {
        self.params()
            .into_iter()
            .map(|(n, p)| (n, p.var.as_tensor().clone()))
            .collect()
    }

    fn embed(&self, ids: &Tensor) -> Result<Tensor> {
        let dims = ids.dims().to_vec();
        let flat = ids.flatten_all()?;
        let e = self.embed_tokens.t().index_select(&flat, 0)?;
        let mut shape = dims;
        shape.push(self.cfg.hidden_size);
        Ok(e.reshape(shape)?)
    }

    /// Logits (…, V) of final hidden states (…, C).
    pub(crate) fn head(&self, h: &Tensor) -> Result<Tensor> {
        Ok(match &self.lm_head {
            Some(lin) => lin.forward(h, None)?,
            None if self.embed_tokens.trainable => {
                autograd::plain_matmul(h, self.embed_tokens.var.as_tensor())?
            }
            None => autograd::frozen_matmul(h, self.embed_tokens.var.as_tensor())?,
        })
    }

    /// Logits (B, T, V) for `input_ids` (B, T) u32. `attention_mask` (B, T), 1 for real tokens
    /// and 0 for padding, hides padded keys; pad on the right (positions are 0..T as in HF's
    /// forward without explicit position ids). Deterministic: LoRA dropout is off.
    pub fn forward(&self, input_ids: &Tensor, attention_mask: Option<&Tensor>) -> Result<Tensor> {
        let (h, _) = self.forward_hidden(input_ids, attention_mask, None, false)?;
        self.head(&h)
    }

    /// `forward` with LoRA dropout drawn from `rng` (the training forward).
    pub fn forward_train(
        &self,
        input_ids: &Tensor,
        attention_mask: Option<&Tensor>,
        rng: &mut StdRng,
    ) -> Result<Tensor> {
        let (h, _) = self.forward_hidden(input_ids, attention_mask, Some(rng), false)?;
        self.head(&h)
    }

    /// Final hidden states (B, T, C) and, if `collect_kv`, each layer's rotated keys and values.
    pub fn forward_hidden(
        &self,
        input_ids: &Tensor,
        attention_mask: Option<&Tensor>,
        mut rng: Option<&mut StdRng>,
        collect_kv: bool,
    ) -> Result<(Tensor, Vec<LayerKv>)> {
        let (b, t) = input_ids.dims2()?;
        let cfg = &self.cfg;
        let (nh, nkv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
        let key_mask = match attention_mask {
            Some(m) => {
                let m: Vec<u32> = m.to_dtype(DType::U32)?.flatten_all()?.to_vec1()?;
                if m.len() != b * t {
                    return Err(LmError::Generation(format!(
                        "attention mask has {} entries, expected {}",
                        m.len(),
                        b * t
                    )));
                }
                Some(Arc::new(m.into_iter().map(|x| (x != 0) as u8).collect()))
            }
            None => None,
        };
        let positions: Vec<usize> = (0..b).flat_map(|_| 0..t).collect();
        let rope = RopeTable::new(&positions, d, cfg.rope_theta());
        let scale = 1.0 / (d as f64).sqrt();
        let eps = cfg.rms_norm_eps;
        let mut kvs = Vec::new();

        // 1. Embedding: (B, T) → (B, T, C)
        let mut x = self.embed(input_ids)?;
        for layer in &self.layers {
            let a = &layer.self_attn;
            // 2. Pre-norm attention block.
            let hn = autograd::rms_norm(&x, &layer.input_layernorm.t(), eps)?;
            let q = a
                .q_proj
                .forward(&hn, rng.as_deref_mut())?
                .reshape((b, t, nh, d))?;
            let k = a
                .k_proj
                .forward(&hn, rng.as_deref_mut())?
                .reshape((b, t, nkv, d))?;
            let v = a
                .v_proj
                .forward(&hn, rng.as_deref_mut())?
                .reshape((b, t, nkv, d))?;
            let (q, k) = match (&a.q_norm, &a.k_norm) {
                (Some(qn), Some(kn)) => (
                    autograd::rms_norm(&q, &qn.t(), eps)?,
                    autograd::rms_norm(&k, &kn.t(), eps)?,
                ),
                _ => (q, k),
            };
            // (B, T, H, D) rotated
            let q = rope.apply(&q)?;
            let k = rope.apply(&k)?;
            if collect_kv {
                kvs.push((k.detach(), v.detach()));
            }
            // (B, T, H·D): fused causal attention, probabilities kept for its backward.
            let o = causal_attention(&q, &k, &v, scale, key_mask.clone())?;
            let o = a.o_proj.forward(&o, rng.as_deref_mut())?;
            x = (x + o)?;
            // 3. Pre-norm SwiGLU MLP: down(silu(gate(h)) ∘ up(h)).
            let hn = autograd::rms_norm(&x, &layer.post_attention_layernorm.t(), eps)?;
            let g = layer.mlp.gate_proj.forward(&hn, rng.as_deref_mut())?;
            let u = layer.mlp.up_proj.forward(&hn, rng.as_deref_mut())?;
            let m = layer
                .mlp
                .down_proj
                .forward(&autograd::swiglu(&g, &u)?, rng.as_deref_mut())?;
            x = (x + m)?;
        }
        // 4. Final norm: (B, T, C)
        let x = autograd::rms_norm(&x, &self.norm.t(), eps)?;
        Ok((x, kvs))
    }
}

/// Standard normal draw (Box–Muller), so initialisation depends only on the seed.
pub(crate) fn normal(rng: &mut StdRng) -> f32 {
    let u1: f64 = rng.random::<f64>().max(1e-300);
    let u2: f64 = rng.random::<f64>();
    ((-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()) as f32
}

/// Log-probabilities of each next token: for logits (B, T, V) and ids (B, T), entry (b, t) is
/// log p(ids[b, t+1] | ids[b, ..=t]) for t < T−1; shape (B, T−1). Differentiable.
pub fn next_token_logprobs(logits: &Tensor, ids: &Tensor) -> Result<Tensor> {
    let (b, t, v) = logits.dims3()?;
    let z = logits.narrow(1, 0, t - 1)?.reshape((b * (t - 1), v))?;
    let tgt: Vec<u32> = ids.narrow(1, 1, t - 1)?.flatten_all()?.to_vec1()?;
    let w = vec![1f32; tgt.len()];
    let nll = autograd::cross_entropy_rows(&z, &tgt, &w)?;
    Ok(nll.neg()?.reshape((b, t - 1))?)
}

/// Mean next-token cross-entropy over positions whose `loss_mask` (B, T) entry for the *target*
/// token is non-zero (completion-only SFT loss). Returns a scalar tensor and the token count.
pub fn causal_lm_loss(
    logits: &Tensor,
    ids: &Tensor,
    loss_mask: &Tensor,
) -> Result<(Tensor, usize)> {
    let (b, t, v) = logits.dims3()?;
    let z = logits.narrow(1, 0, t - 1)?.reshape((b * (t - 1), v))?;
    let tgt: Vec<u32> = ids.narrow(1, 1, t - 1)?.flatten_all()?.to_vec1()?;
    let w: Vec<f32> = loss_mask
        .narrow(1, 1, t - 1)?
        .to_dtype(DType::F32)?
        .flatten_all()?
        .to_vec1()?;
    let n = w.iter().filter(|&&x| x != 0.0).count();
    let nll = autograd::cross_entropy_rows(&z, &tgt, &w)?;
    let loss = (nll.sum_all()? / (n.max(1) as f64))?;
    Ok((loss, n))
}

/// Argmax over the last dimension of a (…, V) tensor.
pub fn argmax_last(t: &Tensor) -> Result<Vec<u32>> {
    Ok(t.argmax(D::Minus1)?.flatten_all()?.to_vec1()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tiny::{tiny_config, TinySpec};

    /// The walk over a built model meets exactly the tensors `tensor_shapes` lists (the
    /// constructors' requests), in the same order and with the same shapes, for each family
    /// with and without biases and a tied head.
    #[test]
    fn walk_meets_the_checkpoint_tensors_in_order() {
        let spec = TinySpec {
            vocab_size: 40,
            hidden_size: 16,
            intermediate_size: 24,
            num_hidden_layers: 2,
            num_attention_heads: 4,
            num_key_value_heads: 2,
            head_dim: 4,
            max_position_embeddings: 32,
        };
        for (model_type, bias, tie) in [
            ("qwen3", false, true),
            ("qwen2", false, false),
            ("llama", true, false),
        ] {
            let mut cfg = tiny_config(&spec, 40, 0, None);
            cfg.model_type = model_type.into();
            cfg.attention_bias = bias;
            cfg.tie_word_embeddings = tie;
            let model = Model::random(cfg.clone(), 3, &Device::Cpu).unwrap();
            let mut walked = Vec::new();
            model.visit_params(&mut |name, part| match part {
                Part::Param(p) => walked.push((format!("{name}.weight"), p.var.dims().to_vec())),
                Part::Linear(l) => {
                    walked.push((format!("{name}.weight"), l.weight.var.dims().to_vec()));
                    if let Some(b) = &l.bias {
                        walked.push((format!("{name}.bias"), b.var.dims().to_vec()));
                    }
                }
            });
            assert_eq!(walked, Model::tensor_shapes(&cfg).unwrap(), "{model_type}");
            let mut names: Vec<String> = model.params().into_iter().map(|(n, _)| n).collect();
            names.sort();
            let mut want: Vec<String> = walked.into_iter().map(|(n, _)| n).collect();
            want.sort();
            assert_eq!(names, want, "{model_type}: params");
        }
    }
}
