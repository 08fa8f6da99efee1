//! Linear: y = x·Wᵀ as one op. Through candle's matmul the weight enters as a transposed
//! view, so its gradient arrives transposed and is accumulated by a strided add, and candle
//! always computes the weight gradient, so a frozen layer (LoRA) would cost as much as a
//! trained one. Here the backward pass writes dL/dx = g·W and, only when the weight trains,
//! dL/dW = gᵀ·x straight into contiguous (N, in) and (out, in) buffers.

use super::{CResult, F32Op2, F32};
use crate::kernels::matmul::{linear_dw, linear_dx, linear_fwd};
use candle_core::{bail, Layout, Shape, Tensor};

struct LinearOp {
    /// Compute dL/dW in the backward pass (false for a frozen weight).
    weight_grad: bool,
}

impl F32Op2 for LinearOp {
    const NAME: &'static str = "llmctrl-linear";

    fn fwd(&self, x: &[f32], l1: &Layout, w: &[f32], l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let (rows, inp) = l1.shape().dims2()?;
        let (out, win) = l2.shape().dims2()?;
        if win != inp {
            bail!("linear: input has {inp} features, weight expects {win}");
        }
        let mut y = vec![0f32; rows * out];
        linear_fwd(x, w, rows, inp, out, &mut y);
        Ok((y, Shape::from((rows, out))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = g.apply_op2_no_bwd(w, &F32(LinearDx))?;
        let dw = if self.weight_grad {
            Some(g.apply_op2_no_bwd(x, &F32(LinearDw))?)
        } else {
            None
        };
        Ok((Some(dx), dw))
    }
}

/// dL/dx = g (N, out) · W (out, in).
struct LinearDx;

impl F32Op2 for LinearDx {
    const NAME: &'static str = "llmctrl-linear-dx";

    fn fwd(&self, g: &[f32], l1: &Layout, w: &[f32], l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let (rows, out) = l1.shape().dims2()?;
        let (_, inp) = l2.shape().dims2()?;
        let mut dx = vec![0f32; rows * inp];
        linear_dx(g, w, rows, out, inp, &mut dx, false);
        Ok((dx, Shape::from((rows, inp))))
    }
}

/// dL/dW = gᵀ (out, N) · x (N, in).
struct LinearDw;

impl F32Op2 for LinearDw {
    const NAME: &'static str = "llmctrl-linear-dw";

    fn fwd(&self, g: &[f32], l1: &Layout, x: &[f32], l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let (rows, out) = l1.shape().dims2()?;
        let (_, inp) = l2.shape().dims2()?;
        let mut dw = vec![0f32; out * inp];
        linear_dw(g, x, rows, out, inp, &mut dw, false);
        Ok((dw, Shape::from((out, inp))))
    }
}

fn linear(x: &Tensor, weight: &Tensor, weight_grad: bool) -> CResult<Tensor> {
    let dims = x.dims().to_vec();
    let inp = *dims.last().unwrap_or(&1);
    let out = weight.dim(0)?;
    let x2 = x.reshape(((), inp))?.contiguous()?;
    let weight = weight.contiguous()?;
    let op = F32(LinearOp { weight_grad });
    let y = if x2.track_op() || (weight_grad && weight.track_op()) {
        x2.apply_op2(&weight, op)?
    } else {
        x2.apply_op2_no_bwd(&weight, &op)?
    };
    let mut od = dims;
    if let Some(l) = od.last_mut() {
        *l = out;
    }
    y.reshape(od)
}

/// x·Wᵀ for (…, in) → (…, out) where `weight` (out, in) gets no gradient; dL/dx still flows.
pub fn frozen_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    // The weight may be a Var: detach it so no path from the loss reaches it.
    linear(x, &weight.detach(), false)
}

/// x·Wᵀ for (…, in) → (…, out), differentiable in x and W.
pub fn plain_matmul(x: &Tensor, weight: &Tensor) -> CResult<Tensor> {
    linear(x, weight, true)
}
