//! SwiGLU: y = silu(g) ∘ u, one pass forward and one backward (candle composes SiLU's backward
//! from eight elementwise passes over the (B, T, intermediate) tensors). The row kernels are
//! `kernels::rows`.

use super::{f32_data, CResult};
use crate::kernels::Kernels;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};

struct SwiGlu;

impl CustomOp2 for SwiGlu {
    fn name(&self) -> &'static str {
        "llmctrl-swiglu"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let g = f32_data(s1, l1, self.name())?;
        let u = f32_data(s2, l2, self.name())?;
        if l1.dims() != l2.dims() {
            bail!("swiglu: gate {:?} and up {:?} differ", l1.dims(), l2.dims());
        }
        let mut out = vec![0f32; g.len()];
        let row = *l1.dims().last().unwrap_or(&1);
        Kernels::detected().swiglu_rows(g, u, row, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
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
        let both = g.apply_op3_no_bwd(u, &grad, &SwiGluBwd)?;
        Ok((Some(both.get(0)?), Some(both.get(1)?)))
    }
}

/// dg = dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du = dy ∘ silu(g); stacked as (2, …).
struct SwiGluBwd;

impl CustomOp3 for SwiGluBwd {
    fn name(&self) -> &'static str {
        "llmctrl-swiglu-bwd"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let g = f32_data(s1, l1, self.name())?;
        let u = f32_data(s2, l2, self.name())?;
        let dy = f32_data(s3, l3, self.name())?;
        let n = g.len();
        let mut out = vec![0f32; 2 * n];
        let (dg, du) = out.split_at_mut(n);
        let row = *l1.dims().last().unwrap_or(&1);
        Kernels::detected().swiglu_bwd_rows(g, u, dy, row, dg, du);
        let mut dims = vec![2];
        dims.extend_from_slice(l1.dims());
        Ok((CpuStorage::F32(out), Shape::from(dims)))
    }
}

/// silu(gate) ∘ up, elementwise, differentiable in both.
pub fn swiglu(gate: &Tensor, up: &Tensor) -> CResult<Tensor> {
    let (gate, up) = (gate.contiguous()?, up.contiguous()?);
    if gate.track_op() || up.track_op() {
        gate.apply_op2(&up, SwiGlu)
    } else {
        gate.apply_op2_no_bwd(&up, &SwiGlu)
    }
}
