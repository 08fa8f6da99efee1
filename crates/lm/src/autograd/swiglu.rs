//! SwiGLU: y = silu(g) ∘ u, one pass forward and one backward (candle composes SiLU's backward
//! from eight elementwise passes over the (B, T, intermediate) tensors). The row kernels are
//! `kernels::rows`.

use super::{CResult, F32Op2, F32Op3, F32};
use crate::kernels::Kernels;
use candle_core::{bail, Layout, Shape, Tensor};

struct SwiGlu;

impl F32Op2 for SwiGlu {
    const NAME: &'static str = "llmctrl-swiglu";

    fn fwd(&self, g: &[f32], l1: &Layout, u: &[f32], l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        if l1.dims() != l2.dims() {
            bail!("swiglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims());
        }
        let mut out = vec![0f32; g.len()];
        let row = *l1.dims().last().unwrap_or(&1);
        Kernels::detected().swiglu_rows(g, u, row, &mut out);
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let grad = grad.contiguous()?;
        // (2, …): [dL/dg, dL/du]
        let both = g.apply_op3_no_bwd(u, &grad, &F32(SwiGluBwd))?;
        Ok((Some(both.get(0)?), Some(both.get(1)?)))
    }
}

/// dg = dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du = dy ∘ silu(g); stacked as (2, …).
struct SwiGluBwd;

impl F32Op3 for SwiGluBwd {
    const NAME: &'static str = "llmctrl-swiglu-bwd";

    fn fwd(
        &self,
        g: &[f32],
        l1: &Layout,
        u: &[f32],
        _l2: &Layout,
        dy: &[f32],
        _l3: &Layout,
    ) -> CResult<(Vec<f32>, Shape)> {
        let n = g.len();
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        let row = *l1.dims().last().unwrap_or(&1);
        Kernels::detected().swiglu_bwd_rows(g, u, dy, row, dg, du);
        let mut dims = vec![2];
        dims.extend_from_slice(l1.dims());
        Ok((out, Shape::from(dims)))
    }
}

/// silu(gate) ∘ up, elementwise, differentiable in both.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
    let (gate, up) = (gate.contiguous()?, up.contiguous()?);
    if gate.track_op() || up.track_op() {
        gate.apply_op2(&up, F32(SwiGlu))
    } else {
        gate.apply_op2_no_bwd(&up, &F32(SwiGlu))
    }
}
