//! The forward pass of the training pass: log-probabilities of the scored tokens, and the
//! activations the backward reads.

use crate::attention::packed_forward;
use crate::error::{LmError, Result};
use crate::kernels::matmul::{linear_fwd, mm, View};
use crate::kernels::{add_assign, exp_f32, for_rows, Kernels, RopeTable};
use crate::model::Model;
use rand::rngs::StdRng;
use rand::RngExt;
use std::borrow::Cow;

use super::{weight_slices, LayerActs, LinRef, PackedBatch, Plan, Slot, Tape};

/// What a LoRA adapter's backward needs: its dropout mask (None without dropout) and
/// h = drop(x)·Aᵀ (N, r).
pub(super) struct LoraActs {
    pub(super) mask: Option<Vec<f32>>,
    pub(super) h: Vec<f32>,
}

/// x ∘ mask (the adapter's dropped input), or x itself without dropout.
pub(super) fn dropped<'a>(x: &'a [f32], mask: Option<&[f32]>) -> Cow<'a, [f32]> {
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
