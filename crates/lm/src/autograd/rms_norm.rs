//! RMSNorm (Zhang & Sennrich, 2019): y = x / sqrt(mean(x²) + eps) · w over the last
//! dimension, with a backward pass for both x and the weight. The row kernels are
//! `kernels::rows`.

use super::{CResult, F32Op2, F32Op3, F32};
use crate::kernels::Kernels;
use candle_core::{bail, Layout, Shape, Tensor};

struct RmsNorm {
    eps: f32,
}

impl F32Op2 for RmsNorm {
    const NAME: &'static str = "llmctrl-rms-norm";

    fn fwd(&self, x: &[f32], l1: &Layout, w: &[f32], _l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let c = w.len();
        if l1.dims().last() != Some(&c) {
            bail!("rms_norm: last dim of {:?} != weight len {c}", l1.dims());
        }
        let mut out = vec![0f32; x.len()];
        Kernels::detected().rms_norm_rows(x, w, self.eps, &mut out);
        Ok((out, l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        w: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        let g = g.contiguous()?;
        let dx = x.apply_op3_no_bwd(w, &g, &F32(RmsNormDx { eps: self.eps }))?;
        // A frozen (detached) weight needs no gradient: skip the reduction over all rows.
        let dw = if w.track_op() {
            Some(x.apply_op2_no_bwd(&g, &F32(RmsNormDw { eps: self.eps }))?)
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

impl F32Op3 for RmsNormDx {
    const NAME: &'static str = "llmctrl-rms-norm-dx";

    fn fwd(
        &self,
        x: &[f32],
        l1: &Layout,
        w: &[f32],
        _l2: &Layout,
        g: &[f32],
        _l3: &Layout,
    ) -> CResult<(Vec<f32>, Shape)> {
        let mut out = vec![0f32; x.len()];
        Kernels::detected().rms_norm_dx_rows(x, w, g, self.eps, &mut out, false);
        Ok((out, l1.shape().clone()))
    }
}

/// dw_i = Σ_rows g_i · x_i · r.
struct RmsNormDw {
    eps: f32,
}

impl F32Op2 for RmsNormDw {
    const NAME: &'static str = "llmctrl-rms-norm-dw";

    fn fwd(&self, x: &[f32], l1: &Layout, g: &[f32], _l2: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let c = *l1.dims().last().unwrap_or(&1);
        let out = Kernels::detected().rms_norm_dw_rows(x, g, self.eps, c);
        Ok((out, Shape::from(c)))
    }
}

/// RMSNorm over the last dimension with a backward pass for both `x` and `weight`.
pub fn rms_norm(x: &Tensor, weight: &Tensor, eps: f64) -> CResult<Tensor> {
    let x = x.contiguous()?;
    let op = F32(RmsNorm { eps: eps as f32 });
    if x.track_op() || weight.track_op() {
        x.apply_op2(weight, op)
    } else {
        x.apply_op2_no_bwd(weight, &op)
    }
}
