//! The reference forward pass's autograd ops, one file per op. candle-nn's fused `rms_norm`,
//! `softmax_last_dim`, `rope*` and `sdpa` have no backward and silently drop the gradient, so
//! every fused op the model trains through is a `CustomOp` here: a CPU kernel from `kernels`
//! for the forward pass and an explicit backward. The backward passes are themselves kernels
//! applied without autograd (no second order). `Model::forward` runs on these; the training
//! pass (`train_pass`) runs the same kernels without candle and is tested against them.

mod cross_entropy;
mod linear;
mod rms_norm;
mod rope;
mod softmax;
mod swiglu;

pub use crate::kernels::RopeTable;
pub use cross_entropy::cross_entropy_rows;
pub use linear::{frozen_matmul, plain_matmul};
pub use rms_norm::rms_norm;
pub use softmax::{masked_softmax, AttnMask};
pub use swiglu::swiglu;

use candle_core::{bail, CpuStorage, Layout};

type CResult<T> = candle_core::Result<T>;

/// The contiguous f32 data of a CPU storage, or an error naming the op.
pub(crate) fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> CResult<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: only f32 tensors are supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{op}: input must be contiguous"),
    }
}
