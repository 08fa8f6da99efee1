//! RMSNorm (Zhang & Sennrich, 2019): y = x / sqrt(mean(x²) + eps) · w over the last
//! dimension, with a backward pass for both x and the weight. The row kernels are
//! `kernels::rows`.

use super::{f32_data, CResult};
use crate::kernels::Kernels;
use candle_core::{bail, CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor};

struct RmsNorm {
    eps: f32,
}

impl CustomOp2 for RmsNorm {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let w = f32_data(s2, l2, self.name())?;
        let c = w.len();
        if l1.dims().last() != Some(&c) {
            bail!("rms_norm: last dim of {:?} != weight len {c}", l1.dims());
        }
        let mut out = vec![0f32; x.len()];
        Kernels::detected().rms_norm_rows(x, w, self.eps, &mut out);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &RmsNormDx { eps: self.eps })?;
        // A frozen (detached) weight needs no gradient: skip the reduction over all rows.
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&g, &RmsNormDw { eps: self.eps })?)
        } else {
            None
        };
        Ok((Some(dx), dw))
    }
}

/// dx = r·(g∘w − n·mean(g∘w∘n)) with r = 1/sqrt(mean(x²)+eps), n = x·r.
struct RmsNormDx {
    eps: f32,
}

impl CustomOp3 for RmsNormDx {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm-dx"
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
        let x = f32_data(s1, l1, self.name())?;
        let w = f32_data(s2, l2, self.name())?;
        let g = f32_data(s3, l3, self.name())?;
        let mut out = vec![0f32; x.len()];
        Kernels::detected().rms_norm_dx_rows(x, w, g, self.eps, &mut out, false);
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// dw_i = Σ_rows g_i · x_i · r.
struct RmsNormDw {
    eps: f32,
}

impl CustomOp2 for RmsNormDw {
    fn name(&self) -> &'static str {
        "llmctrl-rms-norm-dw"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let x = f32_data(s1, l1, self.name())?;
        let g = f32_data(s2, l2, self.name())?;
        let c = *l1.dims().last().unwrap_or(&1);
        let out = Kernels::detected().rms_norm_dw_rows(x, g, self.eps, c);
        Ok((CpuStorage::F32(out), Shape::from(c)))
    }
}

/// RMSNorm over the last dimension with a backward pass for both `x` and `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
    let x = x.contiguous()?;
    let op = RmsNorm { eps: eps as f32 };
    if x.track_op() || weight.track_op() {
        x.apply_op2(weight, op)
    } else {
        x.apply_op2_no_bwd(weight, &op)
    }
}
