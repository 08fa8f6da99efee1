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
//!
//! `mod.rs` holds the plan of the weights, the packed batch and the tape; `forward` the pass
//! that fills the tape, `backward` the pass that reads it.

mod backward;
mod forward;

use forward::LoraActs;

use crate::attention::PackedSeq;
use crate::error::{LmError, Result};
use crate::kernels::RopeTable;
use crate::model::linear::{Linear, Param};
use crate::model::Model;
use candle_core::{CpuStorage, Layout, Storage, Tensor};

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
