//! A plain-Rust decoding step: the mathematics of `Model::forward` for one new token per row
//! against a KV cache, without candle. At one
//! new token per row every tensor is a few KB, so the ~20 candle ops of a layer cost more in
//! dispatch, allocation and copies than in arithmetic. Here the weights are copied once per
//! `generate` call into panels laid out for the (B, in)·Wᵀ product, with any unmerged LoRA
//! delta folded in, and a step only streams f32 slices.
//!
//! Parallelism: the rows of a step are independent, so the batch is split into one chunk per
//! rayon thread and each chunk runs the whole layer stack; one fork-join per step instead of
//! one per matmul, which matters on a 2-core machine where a join costs as much as a small
//! matmul.

use crate::error::{LmError, Result};
use crate::generate::kv_cache::{KvCache, RowCache};
use crate::kernels::panels::{pack_panels, PANEL};
use crate::kernels::q8::Q8Matrix;
use crate::kernels::{add_assign, rope, Kernels};
use crate::model::linear::Linear;
use crate::model::Model;
use rayon::prelude::*;

/// How `DecodeWeights` holds the weights of its linear layers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecodeFormat {
    /// f32, as trained: a step computes what `Model::forward` computes.
    #[default]
    F32,
    /// 8-bit blocks of 32 (`kernels::q8`): a quarter of the bytes a step streams, each weight
    /// off by at most half its block's scale. For serving large models, not for training.
    Q8,
}

impl DecodeFormat {
    /// `f32` or `q8`.
    pub fn parse(s: &str) -> Option<DecodeFormat> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" => Some(DecodeFormat::F32),
            "q8" | "q8_0" => Some(DecodeFormat::Q8),
            _ => None,
        }
    }
}

/// A linear layer y = x·Wᵀ + b for the decode step.
struct DecodeLinear {
    weight: DecodeMatrix,
    in_f: usize,
    out_f: usize,
    bias: Option<Vec<f32>>,
}

enum DecodeMatrix {
    /// W (out, in) as `kernels::panels`.
    Panels(Vec<f32>),
    Q8(Q8Matrix),
}

impl DecodeLinear {
    /// From a row-major (out, in) weight.
    fn from_rows(
        w: &[f32],
        out_f: usize,
        in_f: usize,
        bias: Option<Vec<f32>>,
        format: DecodeFormat,
    ) -> Self {
        let weight = match format {
            DecodeFormat::F32 => DecodeMatrix::Panels(pack_panels(w, out_f, in_f)),
            DecodeFormat::Q8 => DecodeMatrix::Q8(Q8Matrix::quantize(w, out_f, in_f)),
        };
        DecodeLinear {
            weight,
            in_f,
            out_f,
            bias,
        }
    }

    /// Bytes a step reads for this layer's weights.
    fn bytes(&self) -> usize {
        match &self.weight {
            DecodeMatrix::Panels(p) => 4 * p.len(),
            DecodeMatrix::Q8(q) => q.bytes(),
        }
    }

    /// Linears that read the same input stacked along their outputs (q|k|v, gate|up), so one
    /// pass over x computes all of them. Missing biases are zeros when any part has one.
    fn stacked(parts: &[&Linear], format: DecodeFormat) -> Result<Self> {
        let in_f = parts[0].in_features();
        let mut w = Vec::new();
        let mut out_f = 0;
        for lin in parts {
            if lin.in_features() != in_f {
                return Err(LmError::Generation(format!(
                    "stacked linears read {} and {} features",
                    in_f,
                    lin.in_features()
                )));
            }
            w.extend(effective_weight(lin)?);
            out_f += lin.out_features();
        }
        let bias = if parts.iter().any(|l| l.bias.is_some()) {
            let mut b = Vec::with_capacity(out_f);
            for lin in parts {
                match &lin.bias {
                    Some(p) => b.extend(p.var.as_tensor().flatten_all()?.to_vec1::<f32>()?),
                    None => b.extend(std::iter::repeat_n(0f32, lin.out_features())),
                }
            }
            Some(b)
        } else {
            None
        };
        Ok(Self::from_rows(&w, out_f, in_f, bias, format))
    }
}

/// W + (α/r)·B·A when an adapter is attached and not merged, else W; row-major (out, in).
fn effective_weight(lin: &Linear) -> Result<Vec<f32>> {
    let w = lin.weight.var.as_tensor().detach();
    let w = match &lin.lora {
        Some(l) if !l.merged => (w + l.dense_delta()?.detach())?,
        _ => w,
    };
    Ok(w.flatten_all()?.to_vec1::<f32>()?)
}

fn param_vec(p: &crate::model::linear::Param) -> Result<Vec<f32>> {
    Ok(p.var.as_tensor().flatten_all()?.to_vec1::<f32>()?)
}

struct DecodeLayer {
    input_norm: Vec<f32>,
    /// q | k | v: (H + 2·Hkv)·D outputs.
    qkv: DecodeLinear,
    /// Qwen3 per-head RMSNorm weights (D each).
    qk_norm: Option<(Vec<f32>, Vec<f32>)>,
    o: DecodeLinear,
    post_norm: Vec<f32>,
    /// gate | up: 2·I outputs.
    gate_up: DecodeLinear,
    down: DecodeLinear,
}

/// The weights of a model in the layout of `step`, a snapshot: later changes to the model's
/// variables (training) are not seen, so build it once per generation call.
pub struct DecodeWeights {
    hidden: usize,
    vocab: usize,
    intermediate: usize,
    n_heads: usize,
    n_kv_heads: usize,
    head_dim: usize,
    eps: f32,
    /// θ_i = theta^(−2i/D) in f32, computed as `RopeTable` does so positions round the same.
    inv_freq: Vec<f32>,
    /// (V, C) row-major.
    embed: Vec<f32>,
    layers: Vec<DecodeLayer>,
    norm: Vec<f32>,
    head: DecodeLinear,
    /// The ISA the step runs on (`Isa::detect`).
    kernels: Kernels,
    /// Split each product's outputs across the threads instead of the batch's rows: set when
    /// the weights are too large for the caches, where rows split across threads would each
    /// stream every weight (twice the traffic on 2 cores) and a batch of 1 would use one core.
    split_outputs: bool,
}

/// Above this many bytes of weights a step splits each product's outputs across threads.
const SPLIT_OUTPUTS_BYTES: usize = 32 << 20;

impl DecodeWeights {
    /// The f32 weights of `model`.
    pub fn new(model: &Model) -> Result<Self> {
        Self::with_format(model, DecodeFormat::F32)
    }

    /// The weights of `model` held as `format`.
    pub fn with_format(model: &Model, format: DecodeFormat) -> Result<Self> {
        let cfg = &model.cfg;
        let (c, v, d) = (cfg.hidden_size, cfg.vocab_size, cfg.head_dim());
        let embed = param_vec(&model.embed_tokens)?;
        let mut layers = Vec::with_capacity(model.layers.len());
        for layer in &model.layers {
            let a = &layer.self_attn;
            let m = &layer.mlp;
            let qk_norm = match (&a.q_norm, &a.k_norm) {
                (Some(q), Some(k)) => Some((param_vec(q)?, param_vec(k)?)),
                _ => None,
            };
            layers.push(DecodeLayer {
                input_norm: param_vec(&layer.input_layernorm)?,
                qkv: DecodeLinear::stacked(&[&a.q_proj, &a.k_proj, &a.v_proj], format)?,
                qk_norm,
                o: DecodeLinear::stacked(&[&a.o_proj], format)?,
                post_norm: param_vec(&layer.post_attention_layernorm)?,
                gate_up: DecodeLinear::stacked(&[&m.gate_proj, &m.up_proj], format)?,
                down: DecodeLinear::stacked(&[&m.down_proj], format)?,
            });
        }
        let head = match &model.lm_head {
            Some(lin) => DecodeLinear::stacked(&[lin], format)?,
            None => DecodeLinear::from_rows(&embed, v, c, None, format),
        };
        let inv_freq = rope::inv_freq(d, cfg.rope_theta());
        let mut weights = DecodeWeights {
            hidden: c,
            vocab: v,
            intermediate: cfg.intermediate_size,
            n_heads: cfg.num_attention_heads,
            n_kv_heads: cfg.num_kv_heads(),
            head_dim: d,
            eps: cfg.rms_norm_eps as f32,
            inv_freq,
            embed,
            layers,
            norm: param_vec(&model.norm)?,
            head,
            kernels: Kernels::detected(),
            split_outputs: false,
        };
        weights.split_outputs = weights.weight_bytes() > SPLIT_OUTPUTS_BYTES;
        Ok(weights)
    }

    /// Whether each product splits its outputs across threads (on for weights past 32 MiB;
    /// the rows of a step are split otherwise). Both compute the same bits; this overrides
    /// the size rule, for benchmarks and tests.
    pub fn set_split_outputs(&mut self, on: bool) {
        self.split_outputs = on;
    }

    /// Bytes of linear-layer weights a step streams (the embedding is looked up, not read).
    pub fn weight_bytes(&self) -> usize {
        self.head.bytes()
            + self
                .layers
                .iter()
                .map(|l| l.qkv.bytes() + l.o.bytes() + l.gate_up.bytes() + l.down.bytes())
                .sum::<usize>()
    }

    /// One decoding step: append `tokens[r]` to row r of `cache`
    /// and return the logits (B, V) row-major.
    pub fn step(&self, tokens: &[u32], cache: &mut KvCache) -> Result<Vec<f32>> {
        let b = tokens.len();
        if b != cache.rows.len() {
            return Err(LmError::Generation(format!(
                "{} tokens for {} cache rows",
                b,
                cache.rows.len()
            )));
        }
        if let Some(&t) = tokens.iter().find(|&&t| t as usize >= self.vocab) {
            return Err(LmError::Generation(format!(
                "token id {t} is outside the vocabulary of {} tokens",
                self.vocab
            )));
        }
        let kv_row = self.n_kv_heads * self.head_dim;
        for (r, row) in cache.rows.iter().enumerate() {
            let own = row.len.saturating_sub(row.prefix_len());
            let prefix_ok = row.prefix.as_ref().is_none_or(|p| {
                p.prefix.is_none()
                    && p.layers.len() == self.layers.len()
                    && p.layers
                        .iter()
                        .all(|(k, v)| k.len() == p.len * kv_row && v.len() == p.len * kv_row)
            });
            let consistent = prefix_ok
                && row.len >= row.prefix_len()
                && row.layers.len() == self.layers.len()
                && row
                    .layers
                    .iter()
                    .all(|(k, v)| k.len() == own * kv_row && v.len() == own * kv_row);
            if !consistent {
                return Err(LmError::Generation(format!(
                    "cache row {r} does not hold {} layers of {} cached positions",
                    self.layers.len(),
                    row.len
                )));
            }
        }
        let mut logits = vec![0f32; b * self.vocab];
        let chunk = b.div_ceil(rayon::current_num_threads().max(1)).max(1);
        if chunk >= b || self.split_outputs {
            self.step_rows(tokens, &mut cache.rows, &mut logits);
        } else {
            logits
                .par_chunks_mut(chunk * self.vocab)
                .zip(cache.rows.par_chunks_mut(chunk))
                .zip(tokens.par_chunks(chunk))
                .for_each(|((l, rows), t)| self.step_rows(t, rows, l));
        }
        Ok(logits)
    }

    /// The step for a chunk of rows.
    fn step_rows(&self, tokens: &[u32], rows: &mut [RowCache], logits: &mut [f32]) {
        let b = tokens.len();
        let (c, i_f) = (self.hidden, self.intermediate);
        let (nh, nkv, d) = (self.n_heads, self.n_kv_heads, self.head_dim);
        let half = d / 2;
        let (q_n, kv_n) = (nh * d, nkv * d);
        let qkv_n = q_n + 2 * kv_n;
        let eps = self.eps;

        // Cos/sin of each row's own position, shared by every layer and head.
        let mut cos = vec![0f32; b * half];
        let mut sin = vec![0f32; b * half];
        for (r, row) in rows.iter().enumerate() {
            for (j, &f) in self.inv_freq.iter().enumerate() {
                let a = row.len as f32 * f;
                cos[r * half + j] = a.cos();
                sin[r * half + j] = a.sin();
            }
        }

        // 1. Embedding: (B, C)
        let mut x = vec![0f32; b * c];
        for (xr, &t) in x.chunks_exact_mut(c).zip(tokens) {
            xr.copy_from_slice(&self.embed[t as usize * c..(t as usize + 1) * c]);
        }
        let mut hn = vec![0f32; b * c];
        let mut qkv = vec![0f32; b * qkv_n];
        let mut att = vec![0f32; b * q_n];
        let mut delta = vec![0f32; b * c];
        let mut gate_up = vec![0f32; b * 2 * i_f];
        let mut act = vec![0f32; b * i_f];
        let max_len = rows.iter().map(|r| r.len + 1).max().unwrap_or(1);
        let mut scores = vec![0f32; nh * max_len];

        for (li, layer) in self.layers.iter().enumerate() {
            // 2. Pre-norm attention block.
            self.kernels
                .rms_norm_rows(&x, &layer.input_norm, eps, &mut hn);
            self.matmul(&layer.qkv, &hn, b, &mut qkv); // (B, (H + 2·Hkv)·D)
            let pos = Positions {
                cos: &cos,
                sin: &sin,
            };
            if self.split_outputs && b > 1 {
                // Rows are independent here: their attention runs in parallel while the
                // products split their outputs.
                rows.par_iter_mut()
                    .zip(qkv.par_chunks_mut(qkv_n))
                    .zip(att.par_chunks_mut(q_n))
                    .enumerate()
                    .for_each_init(Vec::new, |scores, (r, ((row, qkv_r), att_r))| {
                        self.attend_new(li, layer, r, row, qkv_r, &pos, scores, att_r)
                    });
            } else {
                for (r, ((row, qkv_r), att_r)) in rows
                    .iter_mut()
                    .zip(qkv.chunks_exact_mut(qkv_n))
                    .zip(att.chunks_exact_mut(q_n))
                    .enumerate()
                {
                    self.attend_new(li, layer, r, row, qkv_r, &pos, &mut scores, att_r);
                }
            }
            self.matmul(&layer.o, &att, b, &mut delta);
            add_assign(&mut x, &delta);
            // 3. Pre-norm SwiGLU MLP: down(silu(gate(h)) ∘ up(h)).
            self.kernels
                .rms_norm_rows(&x, &layer.post_norm, eps, &mut hn);
            self.matmul(&layer.gate_up, &hn, b, &mut gate_up);
            for (ar, gu) in act.chunks_exact_mut(i_f).zip(gate_up.chunks_exact(2 * i_f)) {
                let (g, u) = gu.split_at(i_f);
                self.kernels.swiglu_row(g, u, ar);
            }
            self.matmul(&layer.down, &act, b, &mut delta);
            add_assign(&mut x, &delta);
        }
        for row in rows.iter_mut() {
            row.len += 1;
        }
        // 4. Final norm and head: (B, V)
        self.kernels.rms_norm_rows(&x, &self.norm, eps, &mut hn);
        self.matmul(&self.head, &hn, b, logits);
    }
}

/// The rotary tables of the step's rows: (B, D/2) each.
struct Positions<'a> {
    cos: &'a [f32],
    sin: &'a [f32],
}

impl DecodeWeights {
    /// Row r's new token in layer `li`: norms and rotates its q and k heads, appends k and v to
    /// its cache and attends, writing (H·D) into `att`.
    #[allow(clippy::too_many_arguments)]
    fn attend_new(
        &self,
        li: usize,
        layer: &DecodeLayer,
        r: usize,
        row: &mut RowCache,
        qkv: &mut [f32],
        pos: &Positions,
        scores: &mut Vec<f32>,
        att: &mut [f32],
    ) {
        let (nh, nkv, d) = (self.n_heads, self.n_kv_heads, self.head_dim);
        let half = d / 2;
        let (q, kv) = qkv.split_at_mut(nh * d);
        let (k, v) = kv.split_at_mut(nkv * d);
        let (cs, sn) = (
            &pos.cos[r * half..(r + 1) * half],
            &pos.sin[r * half..(r + 1) * half],
        );
        let (q_norm, k_norm) = match &layer.qk_norm {
            Some((qw, kw)) => (Some(qw), Some(kw)),
            None => (None, None),
        };
        for (heads, norm) in [(&mut *q, q_norm), (&mut *k, k_norm)] {
            for hd in heads.chunks_exact_mut(d) {
                if let Some(w) = norm {
                    let inv = self.kernels.rms_factor(hd, self.eps);
                    for (x, &w) in hd.iter_mut().zip(w) {
                        *x = *x * inv * w;
                    }
                }
                rope_in_place(hd, cs, sn);
            }
        }
        let (kc, vc) = &mut row.layers[li];
        kc.extend_from_slice(k);
        vc.extend_from_slice(v);
        let (ks, vs) = row.segments(li);
        self.kernels.attend_row(q, ks, vs, nkv, d, scores, att);
    }
}

/// Half-split RoPE of one head, the convention of `kernels::RopeTable`.
fn rope_in_place(x: &mut [f32], cos: &[f32], sin: &[f32]) {
    let (lo, hi) = x.split_at_mut(cos.len());
    for (((a, b), &c), &s) in lo.iter_mut().zip(hi.iter_mut()).zip(cos).zip(sin) {
        let (x0, x1) = (*a, *b);
        *a = x0 * c - x1 * s;
        *b = x1 * c + x0 * s;
    }
}

impl DecodeWeights {
    /// y (rows, out) = x (rows, in)·Wᵀ + b.
    fn matmul(&self, lin: &DecodeLinear, x: &[f32], rows: usize, y: &mut [f32]) {
        let y = &mut y[..rows * lin.out_f];
        let threads = rayon::current_num_threads();
        if self.split_outputs && threads > 1 && lin.out_f >= 2 * PANEL {
            // Whole panels per thread, so a split computes exactly what one thread would.
            let chunk = lin.out_f.div_ceil(threads).next_multiple_of(PANEL);
            let parts: Vec<(usize, Vec<f32>)> = (0..lin.out_f)
                .step_by(chunk)
                .collect::<Vec<_>>()
                .into_par_iter()
                .map(|o0| {
                    let o1 = (o0 + chunk).min(lin.out_f);
                    let mut part = vec![0f32; rows * (o1 - o0)];
                    self.columns(lin, o0..o1, x, rows, &mut part);
                    (o0, part)
                })
                .collect();
            for (o0, part) in parts {
                let w = part.len() / rows;
                for (yr, pr) in y.chunks_exact_mut(lin.out_f).zip(part.chunks_exact(w)) {
                    yr[o0..o0 + w].copy_from_slice(pr);
                }
            }
        } else {
            self.columns(lin, 0..lin.out_f, x, rows, y);
        }
        if let Some(bias) = &lin.bias {
            for yr in y.chunks_exact_mut(lin.out_f) {
                add_assign(yr, bias);
            }
        }
    }

    /// y (rows, o1 − o0) = the outputs o0..o1 of x (rows, in)·Wᵀ, no bias; o0 is a multiple of
    /// the panel width.
    fn columns(
        &self,
        lin: &DecodeLinear,
        outputs: std::ops::Range<usize>,
        x: &[f32],
        rows: usize,
        y: &mut [f32],
    ) {
        let k = lin.in_f;
        match &lin.weight {
            DecodeMatrix::Panels(panels) => {
                let (p0, p1) = (outputs.start / PANEL, outputs.end.div_ceil(PANEL));
                let panels = &panels[p0 * k * PANEL..p1 * k * PANEL];
                self.kernels.panel_product(panels, k, x, rows, y);
            }
            DecodeMatrix::Q8(q) => {
                // The kernels read x at the padded width and write output-major.
                let padded;
                let x = if q.k_padded == k {
                    &x[..rows * k]
                } else {
                    let mut xp = vec![0f32; rows * q.k_padded];
                    for (d, s) in xp.chunks_exact_mut(q.k_padded).zip(x.chunks_exact(k)) {
                        d[..k].copy_from_slice(s);
                    }
                    padded = xp;
                    &padded
                };
                let n = outputs.len();
                let mut yt = vec![0f32; n * rows];
                q.product(self.kernels, outputs, x, rows, &mut yt);
                for (j, col) in yt.chunks_exact(rows).enumerate() {
                    for (r, &v) in col.iter().enumerate() {
                        y[r * n + j] = v;
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::tiny::{tiny_config, TinySpec};
    use candle_core::Device;

    /// The step on every ISA this CPU runs agrees with the step on the portable kernels (the
    /// path of CPUs without AVX2/FMA); the integration tests check the detected ISA against
    /// candle.
    #[test]
    fn every_isa_steps_as_portable() {
        // Head dims of one and two AVX2 registers and one between; caches shorter and longer than the
        // eight-key blocks of the score kernel, with a tail.
        for head_dim in [8usize, 16, 12] {
            let spec = TinySpec {
                vocab_size: 77,
                hidden_size: 32,
                intermediate_size: 40,
                num_hidden_layers: 2,
                num_attention_heads: 4,
                num_key_value_heads: 2,
                head_dim,
                max_position_embeddings: 64,
            };
            let model = Model::random(tiny_config(&spec, 77, 0, None), 7, &Device::Cpu).unwrap();
            let mut cache = KvCache::default();
            let long: Vec<u32> = (0..19).map(|i| (i * 5 % 77) as u32).collect();
            for p in [&[1u32, 2, 3][..], &[9], &[4, 4, 4, 4, 4, 4, 4], &long] {
                cache.rows.push(model.prefill(p).unwrap().0);
            }
            // Two rows sharing the long prompt as a prefix, as a GRPO group does.
            let group = KvCache::fork(&model.prefill(&long).unwrap().0, 2);
            cache.rows.extend(group.rows);
            let mut portable = DecodeWeights::new(&model).unwrap();
            portable.kernels = Kernels::portable();
            for kernels in Kernels::available() {
                let mut fast = DecodeWeights::new(&model).unwrap();
                fast.kernels = kernels;
                let (mut a_cache, mut b_cache) = (cache.clone(), cache.clone());
                for step in 0..4u32 {
                    let tokens = [step, 10 + step, 20 + step, 30 + step, 40 + step, 50 + step];
                    let a = fast.step(&tokens, &mut a_cache).unwrap();
                    let b = portable.step(&tokens, &mut b_cache).unwrap();
                    let err = a
                        .iter()
                        .zip(&b)
                        .map(|(x, y)| (x - y).abs())
                        .fold(0f32, f32::max);
                    let isa = kernels.isa().name();
                    assert!(
                        err < 1e-4,
                        "{isa}: d {head_dim} step {step}: max |Δlogit| = {err}"
                    );
                }
            }
        }
    }
}
