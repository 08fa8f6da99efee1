//! The decoder: one struct for the Qwen3, Qwen2 and Llama families, tensor names as in the HF
//! checkpoints (`model.layers.{i}.self_attn.q_proj.weight`, ...). `forward` is the reference
//! forward pass (batch × sequence, autograd through every op, used by prefill and scoring); the
//! training pass (`train_pass`) and the decode step (`decode`) compute the same function
//! without candle and are tested against it.

use crate::attention::causal_attention;
use crate::autograd::{self, RopeTable};
use crate::config::{Config, Family};
use crate::error::{LmError, Result};
use crate::kv_cache::RowCache;
use crate::linear::{Linear, Param};
use crate::lora::LoraConfig;
use candle_core::{DType, Device, Tensor, D};
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use std::collections::HashMap;
use std::sync::Arc;

#[derive(Clone)]
pub struct Attention {
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub o_proj: Linear,
    /// Qwen3 only: RMSNorm over each head's D features of q and k.
    pub q_norm: Option<Param>,
    pub k_norm: Option<Param>,
}

#[derive(Clone)]
pub struct Mlp {
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
}

#[derive(Clone)]
pub struct Layer {
    pub input_layernorm: Param,
    pub self_attn: Attention,
    pub post_attention_layernorm: Param,
    pub mlp: Mlp,
}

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

/// Where an HF tensor lives and the shape it must have.
fn expect(
    t: &mut HashMap<String, Tensor>,
    name: &str,
    shape: &[usize],
    dev: &Device,
) -> Result<Tensor> {
    let x = t.remove(name).ok_or_else(|| LmError::MissingTensor {
        name: name.to_string(),
        expected: shape.to_vec(),
    })?;
    if x.dims() != shape {
        return Err(LmError::ShapeMismatch {
            name: name.to_string(),
            found: x.dims().to_vec(),
            expected: shape.to_vec(),
        });
    }
    let x = x.to_dtype(DType::F32)?;
    // A NaN or inf weight poisons every logit downstream; say which tensor holds it here,
    // where the name is still known, instead of failing later at a sampling step.
    let values = x.flatten_all()?.to_vec1::<f32>()?;
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(LmError::NonFinite(format!(
            "weight `{name}` holds {} at element {i}",
            values[i]
        )));
    }
    Ok(x.to_device(dev)?)
}

impl Model {
    /// Build from tensors named as in the HF checkpoint (any float dtype; converted to f32).
    pub fn from_tensors(
        cfg: Config,
        mut t: HashMap<String, Tensor>,
        device: &Device,
    ) -> Result<Self> {
        cfg.validate()?;
        let family = cfg.family()?;
        let (c, v, i) = (cfg.hidden_size, cfg.vocab_size, cfg.intermediate_size);
        let (h, kv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
        let dev = device;
        let lin = |t: &mut HashMap<String, Tensor>, n: &str, o: usize, i: usize, bias: bool| {
            let w = expect(t, &format!("{n}.weight"), &[o, i], dev)?;
            let b = if bias {
                Some(expect(t, &format!("{n}.bias"), &[o], dev)?)
            } else {
                None
            };
            Ok::<_, LmError>(Linear::new(w, b)?)
        };
        let embed = expect(&mut t, "model.embed_tokens.weight", &[v, c], dev)?;
        // Not `with_capacity(num_hidden_layers)`: the count comes from a file, and a layer the
        // file does not hold is a missing-tensor error below, not an allocation.
        let mut layers = Vec::new();
        for l in 0..cfg.num_hidden_layers {
            let p = format!("model.layers.{l}");
            let (qn, kn) = if family == Family::Qwen3 {
                (
                    Some(Param::new(expect(
                        &mut t,
                        &format!("{p}.self_attn.q_norm.weight"),
                        &[d],
                        dev,
                    )?)?),
                    Some(Param::new(expect(
                        &mut t,
                        &format!("{p}.self_attn.k_norm.weight"),
                        &[d],
                        dev,
                    )?)?),
                )
            } else {
                (None, None)
            };
            let qb = cfg.qkv_bias();
            layers.push(Layer {
                input_layernorm: Param::new(expect(
                    &mut t,
                    &format!("{p}.input_layernorm.weight"),
                    &[c],
                    dev,
                )?)?,
                self_attn: Attention {
                    q_proj: lin(&mut t, &format!("{p}.self_attn.q_proj"), h * d, c, qb)?,
                    k_proj: lin(&mut t, &format!("{p}.self_attn.k_proj"), kv * d, c, qb)?,
                    v_proj: lin(&mut t, &format!("{p}.self_attn.v_proj"), kv * d, c, qb)?,
                    o_proj: lin(
                        &mut t,
                        &format!("{p}.self_attn.o_proj"),
                        c,
                        h * d,
                        cfg.o_bias(),
                    )?,
                    q_norm: qn,
                    k_norm: kn,
                },
                post_attention_layernorm: Param::new(expect(
                    &mut t,
                    &format!("{p}.post_attention_layernorm.weight"),
                    &[c],
                    dev,
                )?)?,
                mlp: Mlp {
                    gate_proj: lin(&mut t, &format!("{p}.mlp.gate_proj"), i, c, false)?,
                    up_proj: lin(&mut t, &format!("{p}.mlp.up_proj"), i, c, false)?,
                    down_proj: lin(&mut t, &format!("{p}.mlp.down_proj"), c, i, false)?,
                },
            });
        }
        let norm = Param::new(expect(&mut t, "model.norm.weight", &[c], dev)?)?;
        let lm_head = if cfg.tie_word_embeddings {
            None
        } else if t.contains_key("lm_head.weight") {
            Some(lin(&mut t, "lm_head", v, c, false)?)
        } else {
            return Err(LmError::MissingTensor {
                name: "lm_head.weight".into(),
                expected: vec![v, c],
            });
        };
        Ok(Model {
            cfg,
            family,
            embed_tokens: Param::new(embed)?,
            layers,
            norm,
            lm_head,
            lora_config: None,
            device: device.clone(),
        })
    }

    /// A randomly initialised model: weights ~ N(0, 0.02²) as transformers' `initializer_range`,
    /// norms 1, biases 0. Seeded.
    pub fn random(cfg: Config, seed: u64, device: &Device) -> Result<Self> {
        cfg.validate()?;
        let mut rng = StdRng::seed_from_u64(seed);
        let mut t = HashMap::new();
        for (name, shape) in Self::tensor_shapes(&cfg)? {
            let n: usize = shape.iter().product();
            let data: Vec<f32> = if name.ends_with("norm.weight") {
                vec![1.0; n]
            } else if name.ends_with(".bias") {
                vec![0.0; n]
            } else {
                (0..n).map(|_| 0.02 * normal(&mut rng)).collect()
            };
            t.insert(name, Tensor::from_vec(data, shape, device)?);
        }
        Self::from_tensors(cfg, t, device)
    }

    /// Every tensor of the checkpoint with its shape, in HF names.
    pub fn tensor_shapes(cfg: &Config) -> Result<Vec<(String, Vec<usize>)>> {
        let family = cfg.family()?;
        let (c, v, i) = (cfg.hidden_size, cfg.vocab_size, cfg.intermediate_size);
        let (h, kv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
        let mut out = vec![("model.embed_tokens.weight".to_string(), vec![v, c])];
        for l in 0..cfg.num_hidden_layers {
            let p = format!("model.layers.{l}");
            out.push((format!("{p}.input_layernorm.weight"), vec![c]));
            out.push((format!("{p}.post_attention_layernorm.weight"), vec![c]));
            for (n, o, inp) in [
                ("q_proj", h * d, c),
                ("k_proj", kv * d, c),
                ("v_proj", kv * d, c),
            ] {
                out.push((format!("{p}.self_attn.{n}.weight"), vec![o, inp]));
                if cfg.qkv_bias() {
                    out.push((format!("{p}.self_attn.{n}.bias"), vec![o]));
                }
            }
            out.push((format!("{p}.self_attn.o_proj.weight"), vec![c, h * d]));
            if cfg.o_bias() {
                out.push((format!("{p}.self_attn.o_proj.bias"), vec![c]));
            }
            if family == Family::Qwen3 {
                out.push((format!("{p}.self_attn.q_norm.weight"), vec![d]));
                out.push((format!("{p}.self_attn.k_norm.weight"), vec![d]));
            }
            out.push((format!("{p}.mlp.gate_proj.weight"), vec![i, c]));
            out.push((format!("{p}.mlp.up_proj.weight"), vec![i, c]));
            out.push((format!("{p}.mlp.down_proj.weight"), vec![c, i]));
        }
        out.push(("model.norm.weight".to_string(), vec![c]));
        if !cfg.tie_word_embeddings {
            out.push(("lm_head.weight".to_string(), vec![v, c]));
        }
        Ok(out)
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
        for (l, layer) in self.layers.iter().enumerate() {
            let p = format!("model.layers.{l}");
            let a = &layer.self_attn;
            let m = &layer.mlp;
            for (n, lin) in [
                ("self_attn.q_proj", &a.q_proj),
                ("self_attn.k_proj", &a.k_proj),
                ("self_attn.v_proj", &a.v_proj),
                ("self_attn.o_proj", &a.o_proj),
                ("mlp.gate_proj", &m.gate_proj),
                ("mlp.up_proj", &m.up_proj),
                ("mlp.down_proj", &m.down_proj),
            ] {
                out.push((format!("{p}.{n}"), lin));
            }
        }
        if let Some(h) = &self.lm_head {
            out.push(("lm_head".to_string(), h));
        }
        out
    }

    pub fn linears_mut(&mut self) -> Vec<(String, &mut Linear)> {
        let mut out = Vec::new();
        for (l, layer) in self.layers.iter_mut().enumerate() {
            let p = format!("model.layers.{l}");
            let a = &mut layer.self_attn;
            let m = &mut layer.mlp;
            out.push((format!("{p}.self_attn.q_proj"), &mut a.q_proj));
            out.push((format!("{p}.self_attn.k_proj"), &mut a.k_proj));
            out.push((format!("{p}.self_attn.v_proj"), &mut a.v_proj));
            out.push((format!("{p}.self_attn.o_proj"), &mut a.o_proj));
            out.push((format!("{p}.mlp.gate_proj"), &mut m.gate_proj));
            out.push((format!("{p}.mlp.up_proj"), &mut m.up_proj));
            out.push((format!("{p}.mlp.down_proj"), &mut m.down_proj));
        }
        if let Some(h) = &mut self.lm_head {
            out.push(("lm_head".to_string(), h));
        }
        out
    }

    /// Every base parameter under its HF tensor name (LoRA tensors excluded).
    pub fn params(&self) -> Vec<(String, &Param)> {
        let mut out = vec![("model.embed_tokens.weight".to_string(), &self.embed_tokens)];
        for (l, layer) in self.layers.iter().enumerate() {
            let p = format!("model.layers.{l}");
            out.push((
                format!("{p}.input_layernorm.weight"),
                &layer.input_layernorm,
            ));
            out.push((
                format!("{p}.post_attention_layernorm.weight"),
                &layer.post_attention_layernorm,
            ));
            if let Some(n) = &layer.self_attn.q_norm {
                out.push((format!("{p}.self_attn.q_norm.weight"), n));
            }
            if let Some(n) = &layer.self_attn.k_norm {
                out.push((format!("{p}.self_attn.k_norm.weight"), n));
            }
        }
        out.push(("model.norm.weight".to_string(), &self.norm));
        for (name, lin) in self.linears() {
            out.push((format!("{name}.weight"), &lin.weight));
            if let Some(b) = &lin.bias {
                out.push((format!("{name}.bias"), b));
            }
        }
        out
    }

    fn params_mut(&mut self) -> Vec<&mut Param> {
        let mut out = vec![&mut self.embed_tokens, &mut self.norm];
        for layer in self.layers.iter_mut() {
            out.push(&mut layer.input_layernorm);
            out.push(&mut layer.post_attention_layernorm);
            let a = &mut layer.self_attn;
            let m = &mut layer.mlp;
            if let Some(n) = &mut a.q_norm {
                out.push(n);
            }
            if let Some(n) = &mut a.k_norm {
                out.push(n);
            }
            for lin in [
                &mut a.q_proj,
                &mut a.k_proj,
                &mut a.v_proj,
                &mut a.o_proj,
                &mut m.gate_proj,
                &mut m.up_proj,
                &mut m.down_proj,
            ] {
                out.push(&mut lin.weight);
                if let Some(b) = &mut lin.bias {
                    out.push(b);
                }
            }
        }
        if let Some(h) = &mut self.lm_head {
            out.push(&mut h.weight);
            if let Some(b) = &mut h.bias {
                out.push(b);
            }
        }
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

    fn head(&self, h: &Tensor) -> Result<Tensor> {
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

    /// Run a prompt (batch 1) and return its cache row plus the logits (V,) of its last token.
    pub fn prefill(&self, prompt: &[u32]) -> Result<(RowCache, Vec<f32>)> {
        if prompt.is_empty() {
            return Err(LmError::Generation("empty prompt".into()));
        }
        let ids = Tensor::from_slice(prompt, (1, prompt.len()), &self.device)?;
        let (h, kvs) = self.forward_hidden(&ids, None, None, true)?;
        let last = h.narrow(1, prompt.len() - 1, 1)?;
        let logits: Vec<f32> = self.head(&last)?.flatten_all()?.to_vec1()?;
        let mut layers = Vec::with_capacity(kvs.len());
        for (k, v) in kvs {
            layers.push((k.flatten_all()?.to_vec1()?, v.flatten_all()?.to_vec1()?));
        }
        Ok((RowCache::new(layers, prompt.len()), logits))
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
