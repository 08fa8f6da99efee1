//! The decoder's training pass without candle's autograd: a forward that keeps exactly the
//! activations its backward needs, and a hand-written backward that writes each trainable
//! weight's gradient once, into one buffer.
//!
//! Through candle's backprop every node of the graph costs a zero-filled accumulator, an add
//! and a fresh allocation for its gradient, on top of the op's own backward; on the small
//! models llmctrl trains that bookkeeping was a third of a training step. Every op here is one
//! of the kernels the autograd ops use (`kernels`, `attention`), so the two paths
//! compute the same function; `tests/train_pass.rs` checks values and gradients against the
//! autograd path, which is itself checked against finite differences.
//!
//! The pass runs on sequences packed without padding (`PackedBatch`); a GRPO group's
//! completions continue their shared prompt, which is computed once for the group. It scores
//! chosen tokens: for a list of (row, target) pairs it returns log p(target | tokens up to the
//! row), with the logits divided by a temperature as the sampler divides them. The LM head
//! runs on those rows only (SFT's prompt tokens never reach it). The backward takes dL/dlogp
//! for the same rows, so any loss built on the log-probabilities (SFT's mean NLL, the GRPO
//! surrogate) can sit on top, computed by candle on the small (G, L) tensor.

use crate::attention::{packed_backward, packed_forward, PackedSeq};
use crate::error::{LmError, Result};
use crate::kernels::matmul::{linear_dw, linear_dx, linear_fwd, mm, View};
use crate::kernels::{add_assign, exp_f32, for_rows, Kernels, RopeTable};
use crate::linear::{Linear, Param};
use crate::model::Model;
use candle_core::backprop::GradStore;
use candle_core::{CpuStorage, DType, Layout, Storage, Tensor};
use rand::rngs::StdRng;
use rand::RngExt;
use std::borrow::Cow;

/// Index of a weight in `Plan::tensors`, and whether it receives a gradient.
#[derive(Clone, Copy)]
struct Slot {
    idx: usize,
    train: bool,
}

#[derive(Clone, Copy)]
struct LoraRef {
    a: usize,
    b: usize,
    r: usize,
    scale: f32,
    dropout: f32,
}

/// One linear layer y = x·Wᵀ (+ b) (+ s·(drop(x)·Aᵀ)·Bᵀ).
#[derive(Clone, Copy)]
struct LinRef {
    w: Slot,
    bias: Option<Slot>,
    lora: Option<LoraRef>,
    out: usize,
    inp: usize,
}

#[derive(Clone)]
struct LayerRef {
    ln1: Slot,
    q: LinRef,
    k: LinRef,
    v: LinRef,
    o: LinRef,
    q_norm: Option<Slot>,
    k_norm: Option<Slot>,
    ln2: Slot,
    gate: LinRef,
    up: LinRef,
    down: LinRef,
}

/// Which tensor is which: the model's weights in a flat list, read-locked during each pass.
#[derive(Clone)]
struct Plan {
    tensors: Vec<Tensor>,
    /// Whether each tensor receives a gradient (its `Param` trains, or it is a LoRA matrix).
    trainable: Vec<bool>,
    embed: Slot,
    layers: Vec<LayerRef>,
    norm: Slot,
    head: LinRef,
}

impl Plan {
    fn new(model: &Model) -> Plan {
        let mut tensors = Vec::new();
        let mut trainable = Vec::new();
        let mut push = |t: &Tensor, train: bool| {
            tensors.push(t.clone());
            trainable.push(train);
            tensors.len() - 1
        };
        let param = |p: &Param, push: &mut dyn FnMut(&Tensor, bool) -> usize| Slot {
            idx: push(p.var.as_tensor(), p.trainable),
            train: p.trainable,
        };
        let lin = |l: &Linear, push: &mut dyn FnMut(&Tensor, bool) -> usize| {
            let w = param(&l.weight, push);
            let bias = l.bias.as_ref().map(|b| param(b, push));
            let lora = l.lora.as_ref().filter(|a| !a.merged).map(|a| LoraRef {
                a: push(a.a.as_tensor(), true),
                b: push(a.b.as_tensor(), true),
                r: a.a.dims()[0],
                scale: a.scale as f32,
                dropout: a.dropout,
            });
            LinRef {
                w,
                bias,
                lora,
                out: l.out_features(),
                inp: l.in_features(),
            }
        };
        let embed = param(&model.embed_tokens, &mut push);
        let mut layers = Vec::with_capacity(model.layers.len());
        for layer in &model.layers {
            let a = &layer.self_attn;
            let m = &layer.mlp;
            layers.push(LayerRef {
                ln1: param(&layer.input_layernorm, &mut push),
                q: lin(&a.q_proj, &mut push),
                k: lin(&a.k_proj, &mut push),
                v: lin(&a.v_proj, &mut push),
                o: lin(&a.o_proj, &mut push),
                q_norm: a.q_norm.as_ref().map(|p| param(p, &mut push)),
                k_norm: a.k_norm.as_ref().map(|p| param(p, &mut push)),
                ln2: param(&layer.post_attention_layernorm, &mut push),
                gate: lin(&m.gate_proj, &mut push),
                up: lin(&m.up_proj, &mut push),
                down: lin(&m.down_proj, &mut push),
            });
        }
        let norm = param(&model.norm, &mut push);
        let head = match &model.lm_head {
            Some(l) => lin(l, &mut push),
            // Tied: the head is the embedding matrix (V, C), trained when the embedding is.
            None => LinRef {
                w: embed,
                bias: None,
                lora: None,
                out: model.cfg.vocab_size,
                inp: model.cfg.hidden_size,
            },
        };
        Plan {
            tensors,
            trainable,
            embed,
            layers,
            norm,
            head,
        }
    }
}

/// The f32 data of every weight behind its read guard (the storage cannot change while a
/// pass reads it).
fn weight_slices<'a, G: std::ops::Deref<Target = Storage>>(
    guards: &'a [(G, &Layout)],
) -> Result<Vec<&'a [f32]>> {
    guards
        .iter()
        .map(|(g, l)| match &**g {
            Storage::Cpu(CpuStorage::F32(v)) => match l.contiguous_offsets() {
                Some((a, b)) => Ok(&v[a..b]),
                None => Err(LmError::Generation(
                    "training pass: a weight is not contiguous".into(),
                )),
            },
            _ => Err(LmError::Generation(
                "training pass: weights must be f32 on the CPU".into(),
            )),
        })
        .collect()
}

/// What a LoRA adapter's backward needs: its dropout mask (None without dropout) and
/// h = drop(x)·Aᵀ (N, r).
struct LoraActs {
    mask: Option<Vec<f32>>,
    h: Vec<f32>,
}

/// x ∘ mask (the adapter's dropped input), or x itself without dropout.
fn dropped<'a>(x: &'a [f32], mask: Option<&[f32]>) -> Cow<'a, [f32]> {
    match mask {
        Some(m) => Cow::Owned(x.iter().zip(m).map(|(x, m)| x * m).collect()),
        None => Cow::Borrowed(x),
    }
}

/// y (N, out) = x·Wᵀ + b + s·(drop(x)·Aᵀ)·Bᵀ.
fn lin_fwd(
    w: &[&[f32]],
    l: &LinRef,
    x: &[f32],
    n: usize,
    rng: &mut Option<&mut StdRng>,
) -> (Vec<f32>, Option<LoraActs>) {
    let (o, i) = (l.out, l.inp);
    let mut y = vec![0f32; n * o];
    linear_fwd(x, w[l.w.idx], n, i, o, &mut y);
    if let Some(b) = l.bias {
        let bias = w[b.idx];
        for_rows(&mut y, o, |_, row| {
            row.iter_mut().zip(bias).for_each(|(y, b)| *y += b);
        });
    }
    let acts = l.lora.map(|a| {
        // Dropout draws one uniform per input element in row-major order, as LoraLayer::delta.
        let mask = match rng.as_deref_mut() {
            Some(rng) if a.dropout > 0.0 => {
                let keep = 1.0 - a.dropout;
                Some(
                    (0..n * i)
                        .map(|_| {
                            if rng.random::<f32>() < keep {
                                1.0 / keep
                            } else {
                                0.0
                            }
                        })
                        .collect::<Vec<f32>>(),
                )
            }
            _ => None,
        };
        let mut h = vec![0f32; n * a.r];
        linear_fwd(&dropped(x, mask.as_deref()), w[a.a], n, i, a.r, &mut h);
        mm(
            &mut y,
            0,
            o,
            true,
            View::new(&h, 0, a.r, 1),
            View::new(w[a.b], 0, 1, a.r),
            n,
            o,
            a.r,
            a.scale,
            true,
        );
        LoraActs { mask, h }
    });
    (y, acts)
}

/// Gradient buffers, one per tensor of the plan, allocated on first use.
struct Grads {
    bufs: Vec<Option<Vec<f32>>>,
    sizes: Vec<usize>,
}

impl Grads {
    fn new(plan: &Plan) -> Grads {
        Grads {
            bufs: vec![None; plan.tensors.len()],
            sizes: plan.tensors.iter().map(|t| t.elem_count()).collect(),
        }
    }

    fn buf(&mut self, i: usize) -> &mut Vec<f32> {
        let n = self.sizes[i];
        self.bufs[i].get_or_insert_with(|| vec![0f32; n])
    }
}

/// Backward of `lin_fwd`: dx (+)= gy·W (+ the adapter's path), and the gradients of the
/// trainable weight, bias and adapter added into `grads`.
#[allow(clippy::too_many_arguments)]
fn lin_bwd(
    w: &[&[f32]],
    l: &LinRef,
    x: &[f32],
    acts: Option<&LoraActs>,
    gy: &[f32],
    n: usize,
    dx: &mut [f32],
    accumulate: bool,
    grads: &mut Grads,
) {
    let (o, i) = (l.out, l.inp);
    linear_dx(gy, w[l.w.idx], n, o, i, dx, accumulate);
    if l.w.train {
        linear_dw(gy, x, n, o, i, grads.buf(l.w.idx), true);
    }
    if let Some(b) = l.bias.filter(|b| b.train) {
        let db = grads.buf(b.idx);
        for row in gy.chunks_exact(o) {
            db.iter_mut().zip(row).for_each(|(d, g)| *d += g);
        }
    }
    if let (Some(a), Some(acts)) = (l.lora, acts) {
        let r = a.r;
        // gh = s·gy·B (N, r), the gradient at h.
        let mut gh = vec![0f32; n * r];
        mm(
            &mut gh,
            0,
            r,
            false,
            View::new(gy, 0, o, 1),
            View::new(w[a.b], 0, r, 1),
            n,
            r,
            o,
            a.scale,
            true,
        );
        // dB (out, r) += s·gyᵀ·h
        mm(
            grads.buf(a.b),
            0,
            r,
            true,
            View::new(gy, 0, 1, o),
            View::new(&acts.h, 0, r, 1),
            o,
            r,
            n,
            a.scale,
            true,
        );
        // dA (r, in) += ghᵀ·drop(x)
        linear_dw(
            &gh,
            &dropped(x, acts.mask.as_deref()),
            n,
            r,
            i,
            grads.buf(a.a),
            true,
        );
        // dx += (gh·A) ∘ mask
        match &acts.mask {
            None => linear_dx(&gh, w[a.a], n, r, i, dx, true),
            Some(m) => {
                let mut t = vec![0f32; n * i];
                linear_dx(&gh, w[a.a], n, r, i, &mut t, false);
                dx.iter_mut()
                    .zip(t.iter().zip(m))
                    .for_each(|(d, (t, m))| *d += t * m);
            }
        }
    }
}

/// The activations of one decoder layer that its backward reads.
struct LayerActs {
    x_in: Vec<f32>,
    hn1: Vec<f32>,
    q_pre: Vec<f32>,
    k_pre: Vec<f32>,
    q: Vec<f32>,
    k: Vec<f32>,
    v: Vec<f32>,
    attn: Vec<f32>,
    probs: Vec<Vec<f32>>,
    x_mid: Vec<f32>,
    hn2: Vec<f32>,
    g: Vec<f32>,
    u: Vec<f32>,
    act: Vec<f32>,
    /// q, k, v, o, gate, up, down
    lora: [Option<LoraActs>; 7],
}

/// Everything the backward of one pass needs; returned by [`Model::token_logprobs`] when asked
/// to keep activations.
pub struct Tape {
    plan: Plan,
    seqs: Vec<PackedSeq>,
    heads: (usize, usize, usize),
    ids: Vec<u32>,
    targets: Vec<u32>,
    rope: RopeTable,
    layers: Vec<LayerActs>,
    /// Input of the final norm at the scored positions (S, C) and its output.
    x_sel: Vec<f32>,
    h_sel: Vec<f32>,
    head_lora: Option<LoraActs>,
    positions: Vec<usize>,
    /// Softmax of the scaled logits at the scored positions (S, V).
    probs: Vec<f32>,
    temperature: f32,
    /// RMSNorm epsilon of the model.
    eps: f32,
}

/// Token sequences for [`Model::token_logprobs`], packed one after another without padding.
/// A sequence may continue an earlier one (a GRPO group's completions continue their shared
/// prompt): its tokens see the earlier one's as preceding positions, and the shared tokens
/// are computed once for the whole group.
#[derive(Debug, Clone, Default)]
pub struct PackedBatch {
    ids: Vec<u32>,
    seqs: Vec<PackedSeq>,
}

impl PackedBatch {
    pub fn new() -> Self {
        Self::default()
    }

    /// Append an independent sequence; returns the row of its first token.
    pub fn push(&mut self, tokens: &[u32]) -> usize {
        let start = self.ids.len();
        if !tokens.is_empty() {
            self.ids.extend_from_slice(tokens);
            self.seqs.push(PackedSeq {
                start,
                len: tokens.len(),
                prefix_start: start,
                prefix_len: 0,
            });
        }
        start
    }

    /// Append `tokens` as the continuation of the independent sequence that starts at row
    /// `prefix`; returns the row of its first token.
    pub fn push_continuation(&mut self, prefix: usize, tokens: &[u32]) -> Result<usize> {
        let base = self
            .seqs
            .iter()
            .find(|s| s.start == prefix && s.prefix_len == 0)
            .copied()
            .ok_or_else(|| {
                LmError::Generation(format!(
                    "no independent sequence starts at row {prefix} to continue"
                ))
            })?;
        let start = self.ids.len();
        if !tokens.is_empty() {
            self.ids.extend_from_slice(tokens);
            self.seqs.push(PackedSeq {
                start,
                len: tokens.len(),
                prefix_start: base.start,
                prefix_len: base.len,
            });
        }
        Ok(start)
    }

    /// The packed token ids, one row each.
    pub fn ids(&self) -> &[u32] {
        &self.ids
    }

    /// Number of token rows.
    pub fn len(&self) -> usize {
        self.ids.len()
    }

    pub fn is_empty(&self) -> bool {
        self.ids.is_empty()
    }

    /// Position of each row in its sequence (a continuation starts after its prefix).
    fn positions(&self) -> Vec<usize> {
        let mut pos = vec![0usize; self.ids.len()];
        for s in &self.seqs {
            for i in 0..s.len {
                pos[s.start + i] = s.prefix_len + i;
            }
        }
        pos
    }
}

impl Model {
    /// For each (row, target) of `scored`: log p(target | the row's token and those before
    /// it) under softmax(logits / `temperature`). With `keep`, also the tape for
    /// [`Tape::backward`]; `dropout` draws LoRA dropout as `forward_train` does.
    pub fn token_logprobs(
        &self,
        batch: &PackedBatch,
        scored: &[(usize, u32)],
        temperature: f64,
        mut dropout: Option<&mut StdRng>,
        keep: bool,
    ) -> Result<(Vec<f32>, Option<Tape>)> {
        let kernels = Kernels::detected();
        let n = batch.len();
        let cfg = &self.cfg;
        let (nh, nkv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
        let (c, vocab) = (cfg.hidden_size, cfg.vocab_size);
        if n == 0 {
            return Err(LmError::Generation("training pass: empty batch".into()));
        }
        if let Some(&bad) = batch
            .ids
            .iter()
            .chain(scored.iter().map(|(_, t)| t))
            .find(|&&i| i as usize >= vocab)
        {
            return Err(LmError::Generation(format!(
                "token id {bad} outside the vocabulary of {vocab}"
            )));
        }
        if let Some(&(p, _)) = scored.iter().find(|(p, _)| *p >= n) {
            return Err(LmError::Generation(format!(
                "scored row {p} outside a batch of {n} tokens"
            )));
        }
        if !(temperature > 0.0 && temperature.is_finite()) {
            return Err(LmError::Generation(format!(
                "temperature must be positive, got {temperature}"
            )));
        }
        let plan = Plan::new(self);
        let guards: Vec<_> = plan
            .tensors
            .iter()
            .map(|t| t.storage_and_layout())
            .collect();
        let w = weight_slices(&guards)?;
        let seqs = batch.seqs.clone();
        let rope = RopeTable::new(&batch.positions(), d, cfg.rope_theta());
        let scale = 1.0 / (d as f32).sqrt();
        let eps = cfg.rms_norm_eps as f32;

        // Embedding (N, C).
        let emb = w[plan.embed.idx];
        let mut x = vec![0f32; n * c];
        for (row, &id) in x.chunks_exact_mut(c).zip(&batch.ids) {
            row.copy_from_slice(&emb[id as usize * c..(id as usize + 1) * c]);
        }
        let mut layers = Vec::with_capacity(if keep { plan.layers.len() } else { 0 });
        for l in &plan.layers {
            let mut hn1 = vec![0f32; n * c];
            kernels.rms_norm_rows(&x, w[l.ln1.idx], eps, &mut hn1);
            let (q_pre, lq) = lin_fwd(&w, &l.q, &hn1, n, &mut dropout);
            let (k_pre, lk) = lin_fwd(&w, &l.k, &hn1, n, &mut dropout);
            let (v, lv) = lin_fwd(&w, &l.v, &hn1, n, &mut dropout);
            let normed = |pre: &[f32], s: Option<Slot>| match s {
                Some(s) => {
                    let mut o = vec![0f32; pre.len()];
                    kernels.rms_norm_rows(pre, w[s.idx], eps, &mut o);
                    o
                }
                None => pre.to_vec(),
            };
            let (qn, kn) = (normed(&q_pre, l.q_norm), normed(&k_pre, l.k_norm));
            let mut q = vec![0f32; qn.len()];
            let mut k = vec![0f32; kn.len()];
            rope.rotate(&qn, nh, false, &mut q);
            rope.rotate(&kn, nkv, false, &mut k);
            let (attn, probs) = packed_forward(&seqs, nh, nkv, d, &q, &k, &v, scale, keep, None);
            let (ao, lo) = lin_fwd(&w, &l.o, &attn, n, &mut dropout);
            let mut x_mid = ao;
            add_assign(&mut x_mid, &x);
            let mut hn2 = vec![0f32; n * c];
            kernels.rms_norm_rows(&x_mid, w[l.ln2.idx], eps, &mut hn2);
            let (g, lg) = lin_fwd(&w, &l.gate, &hn2, n, &mut dropout);
            let (u, lu) = lin_fwd(&w, &l.up, &hn2, n, &mut dropout);
            let mut act = vec![0f32; g.len()];
            kernels.swiglu_rows(&g, &u, l.gate.out, &mut act);
            let (dn, ld) = lin_fwd(&w, &l.down, &act, n, &mut dropout);
            let mut x_out = dn;
            add_assign(&mut x_out, &x_mid);
            let x_in = std::mem::replace(&mut x, x_out);
            if keep {
                layers.push(LayerActs {
                    x_in,
                    hn1,
                    q_pre,
                    k_pre,
                    q,
                    k,
                    v,
                    attn,
                    probs,
                    x_mid,
                    hn2,
                    g,
                    u,
                    act,
                    lora: [lq, lk, lv, lo, lg, lu, ld],
                });
            }
        }
        // Final norm and head at the scored positions only: (S, C) → (S, V).
        let s = scored.len();
        let positions: Vec<usize> = scored.iter().map(|p| p.0).collect();
        let targets: Vec<u32> = scored.iter().map(|p| p.1).collect();
        let mut x_sel = vec![0f32; s * c];
        for (row, &p) in x_sel.chunks_exact_mut(c).zip(&positions) {
            row.copy_from_slice(&x[p * c..(p + 1) * c]);
        }
        drop(x);
        let mut h_sel = vec![0f32; s * c];
        kernels.rms_norm_rows(&x_sel, w[plan.norm.idx], eps, &mut h_sel);
        let (mut z, head_lora) = lin_fwd(&w, &plan.head, &h_sel, s, &mut None);
        let inv_t = 1.0 / temperature as f32;
        let mut logp = vec![0f32; s];
        {
            use rayon::prelude::*;
            logp.par_iter_mut()
                .zip(z.par_chunks_mut(vocab))
                .zip(&targets)
                .for_each(|((lp, zr), &tg)| {
                    if inv_t != 1.0 {
                        zr.iter_mut().for_each(|v| *v *= inv_t);
                    }
                    let lse = kernels.log_sum_exp(zr);
                    *lp = zr[tg as usize] - lse;
                    if keep {
                        // The backward needs softmax(z/τ): keep it in place of the logits.
                        zr.iter_mut().for_each(|v| *v = exp_f32(*v - lse));
                    }
                });
        }
        if logp.iter().any(|v| !v.is_finite()) {
            return Err(LmError::Generation(
                "training pass: a log-probability is not finite (diverged weights?)".into(),
            ));
        }
        drop(w);
        drop(guards);
        let tape = keep.then(|| Tape {
            plan,
            seqs,
            heads: (nh, nkv, d),
            ids: batch.ids.to_vec(),
            targets,
            rope,
            layers,
            x_sel,
            h_sel,
            head_lora,
            positions,
            probs: z,
            temperature: temperature as f32,
            eps,
        });
        Ok((logp, tape))
    }
}

impl Tape {
    /// Gradients of a loss L with respect to every trainable weight, given dL/dlogp for the
    /// positions of the forward pass, as a candle `GradStore` keyed by the model's variables.
    pub fn backward(self, dlogp: &[f32]) -> Result<GradStore> {
        let kernels = Kernels::detected();
        let Tape {
            plan,
            seqs,
            heads: (nh, nkv, d),
            ids,
            targets,
            rope,
            mut layers,
            x_sel,
            h_sel,
            head_lora,
            positions,
            mut probs,
            temperature,
            eps,
        } = self;
        if dlogp.len() != positions.len() {
            return Err(LmError::Generation(format!(
                "backward: {} upstream gradients for {} positions",
                dlogp.len(),
                positions.len()
            )));
        }
        let guards: Vec<_> = plan
            .tensors
            .iter()
            .map(|t| t.storage_and_layout())
            .collect();
        let w = weight_slices(&guards)?;
        let n = ids.len();
        let c = plan
            .layers
            .first()
            .map(|l| l.q.inp)
            .unwrap_or(plan.head.inp);
        let vocab = plan.head.out;
        let s = positions.len();
        let mut grads = Grads::new(&plan);
        let inv_t = 1.0 / temperature;
        // Head: logp = z[t]/τ − lse(z/τ) ⇒ dz = dlogp · (onehot − p) / τ, in place of p.
        {
            use rayon::prelude::*;
            probs
                .par_chunks_mut(vocab)
                .zip(dlogp)
                .zip(&targets)
                .for_each(|((pr, &g), &tg)| {
                    let k = -g * inv_t;
                    pr.iter_mut().for_each(|v| *v *= k);
                    pr[tg as usize] += g * inv_t;
                });
        }
        let dz = probs;
        let mut dh_sel = vec![0f32; s * c];
        lin_bwd(
            &w,
            &plan.head,
            &h_sel,
            head_lora.as_ref(),
            &dz,
            s,
            &mut dh_sel,
            false,
            &mut grads,
        );
        drop(dz);
        // Final norm at the scored rows, scattered back into the residual gradient (N, C).
        let mut dxs = vec![0f32; s * c];
        kernels.rms_norm_dx_rows(&x_sel, w[plan.norm.idx], &dh_sel, eps, &mut dxs, false);
        if plan.norm.train {
            let dw = kernels.rms_norm_dw_rows(&x_sel, &dh_sel, eps, c);
            add_assign(grads.buf(plan.norm.idx), &dw);
        }
        let mut dx = vec![0f32; n * c];
        for (row, &p) in dxs.chunks_exact(c).zip(&positions) {
            dx[p * c..(p + 1) * c]
                .iter_mut()
                .zip(row)
                .for_each(|(d, g)| *d += g);
        }
        let scale = 1.0 / (d as f32).sqrt();
        for (l, a) in plan.layers.iter().zip(layers.iter_mut()).rev() {
            let [lq, lk, lv, lo, lg, lu, ld] = std::mem::take(&mut a.lora);
            // MLP: x_out = x_mid + down(swiglu(gate(hn2), up(hn2))).
            let inter = l.gate.out;
            let mut d_act = vec![0f32; n * inter];
            lin_bwd(
                &w,
                &l.down,
                &a.act,
                ld.as_ref(),
                &dx,
                n,
                &mut d_act,
                false,
                &mut grads,
            );
            let mut dg = vec![0f32; n * inter];
            let mut du = vec![0f32; n * inter];
            kernels.swiglu_bwd_rows(&a.g, &a.u, &d_act, inter, &mut dg, &mut du);
            drop(d_act);
            let mut dhn2 = vec![0f32; n * c];
            lin_bwd(
                &w,
                &l.gate,
                &a.hn2,
                lg.as_ref(),
                &dg,
                n,
                &mut dhn2,
                false,
                &mut grads,
            );
            lin_bwd(
                &w,
                &l.up,
                &a.hn2,
                lu.as_ref(),
                &du,
                n,
                &mut dhn2,
                true,
                &mut grads,
            );
            drop((dg, du));
            // dx (now dL/dx_mid) += RMSNorm backward of hn2.
            kernels.rms_norm_dx_rows(&a.x_mid, w[l.ln2.idx], &dhn2, eps, &mut dx, true);
            if l.ln2.train {
                let dw = kernels.rms_norm_dw_rows(&a.x_mid, &dhn2, eps, c);
                add_assign(grads.buf(l.ln2.idx), &dw);
            }
            drop(dhn2);
            // Attention: x_mid = x_in + o(attn(rope(norm(q(hn1))), rope(norm(k(hn1))), v(hn1))).
            let mut d_attn = vec![0f32; n * nh * d];
            lin_bwd(
                &w,
                &l.o,
                &a.attn,
                lo.as_ref(),
                &dx,
                n,
                &mut d_attn,
                false,
                &mut grads,
            );
            let (dq, dk, dv) = packed_backward(
                &seqs, nh, nkv, d, &a.q, &a.k, &a.v, &a.attn, &d_attn, &a.probs, scale,
            );
            drop(d_attn);
            a.probs = Vec::new();
            let mut dqn = vec![0f32; dq.len()];
            let mut dkn = vec![0f32; dk.len()];
            rope.rotate(&dq, nh, true, &mut dqn);
            rope.rotate(&dk, nkv, true, &mut dkn);
            let unnorm = |pre: &[f32], gn: Vec<f32>, s: Option<Slot>, grads: &mut Grads| match s {
                Some(s) => {
                    let mut o = vec![0f32; gn.len()];
                    kernels.rms_norm_dx_rows(pre, w[s.idx], &gn, eps, &mut o, false);
                    if s.train {
                        let dw = kernels.rms_norm_dw_rows(pre, &gn, eps, d);
                        add_assign(grads.buf(s.idx), &dw);
                    }
                    o
                }
                None => gn,
            };
            let dq_pre = unnorm(&a.q_pre, dqn, l.q_norm, &mut grads);
            let dk_pre = unnorm(&a.k_pre, dkn, l.k_norm, &mut grads);
            let mut dhn1 = vec![0f32; n * c];
            lin_bwd(
                &w,
                &l.q,
                &a.hn1,
                lq.as_ref(),
                &dq_pre,
                n,
                &mut dhn1,
                false,
                &mut grads,
            );
            lin_bwd(
                &w,
                &l.k,
                &a.hn1,
                lk.as_ref(),
                &dk_pre,
                n,
                &mut dhn1,
                true,
                &mut grads,
            );
            lin_bwd(
                &w,
                &l.v,
                &a.hn1,
                lv.as_ref(),
                &dv,
                n,
                &mut dhn1,
                true,
                &mut grads,
            );
            kernels.rms_norm_dx_rows(&a.x_in, w[l.ln1.idx], &dhn1, eps, &mut dx, true);
            if l.ln1.train {
                let dw = kernels.rms_norm_dw_rows(&a.x_in, &dhn1, eps, c);
                add_assign(grads.buf(l.ln1.idx), &dw);
            }
            // This layer's activations are no longer needed.
            *a = LayerActs::empty();
        }
        if plan.embed.train {
            let de = grads.buf(plan.embed.idx);
            for (row, &id) in dx.chunks_exact(c).zip(&ids) {
                de[id as usize * c..(id as usize + 1) * c]
                    .iter_mut()
                    .zip(row)
                    .for_each(|(d, g)| *d += g);
            }
        }
        drop(w);
        drop(guards);
        // candle's GradStore has no public constructor: take the (empty) one of a constant.
        let dev = plan.tensors[0].device().clone();
        let mut store = Tensor::zeros((), DType::F32, &dev)?.backward()?;
        for (i, buf) in grads.bufs.into_iter().enumerate() {
            if let (true, Some(g)) = (plan.trainable[i], buf) {
                let tensor = &plan.tensors[i];
                store.insert(tensor, Tensor::from_vec(g, tensor.shape(), &dev)?);
            }
        }
        Ok(store)
    }
}

impl LayerActs {
    fn empty() -> LayerActs {
        LayerActs {
            x_in: Vec::new(),
            hn1: Vec::new(),
            q_pre: Vec::new(),
            k_pre: Vec::new(),
            q: Vec::new(),
            k: Vec::new(),
            v: Vec::new(),
            attn: Vec::new(),
            probs: Vec::new(),
            x_mid: Vec::new(),
            hn2: Vec::new(),
            g: Vec::new(),
            u: Vec::new(),
            act: Vec::new(),
            lora: [None, None, None, None, None, None, None],
        }
    }
}
