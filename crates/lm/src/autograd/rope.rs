//! Rotary position embedding as an autograd op: the rotation by −θ is the transpose of the
//! rotation by θ, hence its backward pass. The tables and the kernel are `kernels::rope`.

use super::{CResult, F32Op1, F32};
use crate::kernels::RopeTable;
use candle_core::{bail, Layout, Shape, Tensor};

impl RopeTable {
    /// Rotate `x` of shape (B, T, H, D), B·T equal to the number of positions of the table.
    pub fn apply(&self, x: &Tensor) -> CResult<Tensor> {
        let x = x.contiguous()?;
        let dims = x.dims();
        if dims.len() != 4 || dims[0] * dims[1] != self.n_positions || dims[3] != 2 * self.half {
            bail!(
                "rope: input {:?} does not match {} positions of head_dim {}",
                dims,
                self.n_positions,
                2 * self.half
            );
        }
        x.apply_op1(F32(RopeOp {
            table: self.clone(),
            heads: dims[2],
            inverse: false,
        }))
    }
}

struct RopeOp {
    table: RopeTable,
    heads: usize,
    /// Rotation by −θ: the transpose of the rotation, hence its backward pass.
    inverse: bool,
}

impl F32Op1 for RopeOp {
    const NAME: &'static str = "llmctrl-rope";

    fn fwd(&self, x: &[f32], l: &Layout) -> CResult<(Vec<f32>, Shape)> {
        let mut out = vec![0f32; x.len()];
        self.table.rotate(x, self.heads, self.inverse, &mut out);
        Ok((out, l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        let g = g.contiguous()?;
        let inv = F32(RopeOp {
            table: self.table.clone(),
            heads: self.heads,
            inverse: !self.inverse,
        });
        Ok(Some(g.apply_op1_no_bwd(&inv)?))
    }
}
