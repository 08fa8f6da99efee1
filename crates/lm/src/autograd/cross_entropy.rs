//! Cross-entropy per row: loss_i = w_i · (logsumexp(z_i) − z_i[t_i]), and its backward
//! dz_i = g_i · w_i · (softmax(z_i) − onehot(t_i)).

use super::{CResult, F32Op1, F32Op2, F32};
use crate::kernels::{exp_f32, for_rows, Kernels};
use candle_core::{bail, Layout, Shape, Tensor};
use rayon::prelude::*;
use std::sync::Arc;

struct CrossEntropy {
    targets: Arc<Vec<u32>>,
    weights: Arc<Vec<f32>>,
}

impl F32Op1 for CrossEntropy {
    const NAME: &'static str = "llmctrl-cross-entropy";

    fn fwd(&self, z: &[f32], l: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let v = *l.dims().last().unwrap_or(&1);
        let n = z.len() / v;
        if self.targets.len() != n || self.weights.len() != n {
            bail!(
                "cross_entropy: {} rows but {} targets",
                n,
                self.targets.len()
            );
        }
        if let Some(&t) = self.targets.iter().find(|&&t| t as usize >= v) {
            bail!("cross_entropy: target id {t} outside the vocabulary of {v}");
        }
        let kernels = Kernels::detected();
        let out: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|r| {
                let w = self.weights[r];
                if w == 0.0 {
                    return 0.0;
                }
                let zr = &z[r * v..(r + 1) * v];
                w * (kernels.log_sum_exp(zr) - zr[self.targets[r] as usize])
            })
            .collect();
        Ok((out, Shape::from(n)))
    }

    fn bwd(&self, z: &Tensor, _res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        Ok(Some(z.apply_op2_no_bwd(
            &g,
            &F32(CrossEntropyBwd {
                targets: self.targets.clone(),
                weights: self.weights.clone(),
            }),
        )?))
    }
}

/// dz_i = g_i · w_i · (softmax(z_i) − onehot(t_i)).
struct CrossEntropyBwd {
    targets: Arc<Vec<u32>>,
    weights: Arc<Vec<f32>>,
}

impl F32Op2 for CrossEntropyBwd {
    const NAME: &'static str = "llmctrl-cross-entropy-bwd";

    fn fwd(&self, z: &[f32], l1: &Layout, g: &[f32], _l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let v = *l1.dims().last().unwrap_or(&1);
        let mut out = vec![0f32; z.len()];
        let kernels = Kernels::detected();
        for_rows(&mut out, v, |r, o| {
            let k = g[r] * self.weights[r];
            if k == 0.0 {
                return;
            }
            let zr = &z[r * v..(r + 1) * v];
            let lse = kernels.log_sum_exp(zr);
            for j in 0..v {
                o[j] = k * exp_f32(zr[j] - lse);
            }
            o[self.targets[r] as usize] -= k;
        });
        Ok((out, l1.shape().clone()))
    }
}

/// Per-row weighted cross-entropy of `logits` (N, V) against `targets`; returns (N,).
/// A weight of 0 removes a row (prompt or padding token) from loss and gradient.
pub fn cross_entropy_rows(logits: &Tensor, targets: &[u32], weights: &[f32]) -> CResult<Tensor> {
    let logits = logits.contiguous()?;
    logits.apply_op1(F32(CrossEntropy {
        targets: Arc::new(targets.to_vec()),
        weights: Arc::new(weights.to_vec()),
    }))
}
