//! The backward pass of the training pass: each trainable weight's gradient, written once.

use crate::attention::packed_backward;
use crate::error::{LmError, Result};
use crate::kernels::matmul::{linear_dw, linear_dx, mm, View};
use crate::kernels::{add_assign, Kernels};
use candle_core::backprop::GradStore;
use candle_core::{DType, Tensor};

use super::forward::{dropped, LoraActs};
use super::{weight_slices, LayerActs, LinRef, Plan, Slot, Tape};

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
