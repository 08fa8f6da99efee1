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

use candle_core::{bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Shape, Tensor};

type CResult<T> = candle_core::Result<T>;

/// The contiguous f32 data of a CPU storage, or an error naming the op.
fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, op: &str) -> CResult<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(v) => v.as_slice(),
        _ => bail!("{op}: only f32 tensors are supported"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => bail!("{op}: input must be contiguous"),
    }
}

/// An op on one contiguous f32 CPU tensor, on plain slices; [`F32`] is its candle `CustomOp1`.
pub(crate) trait F32Op1: Send + Sync {
    const NAME: &'static str;
    /// The output and its shape for x with layout l.
    fn fwd(&self, x: &[f32], l: &Layout) -> CResult<(Vec<f32>, Shape)>;
    /// As `CustomOp1::bwd` (none by default).
    fn bwd(&self, _arg: &Tensor, _res: &Tensor, _g: &Tensor) -> CResult<Option<Tensor>> {
        Err(candle_core::Error::BackwardNotSupported { op: Self::NAME })
    }
}

/// As [`F32Op1`], for two inputs.
pub(crate) trait F32Op2: Send + Sync {
    const NAME: &'static str;
    fn fwd(&self, a: &[f32], l1: &Layout, b: &[f32], l2: &Layout) -> CResult<(Vec<f32>, Shape)>;
    /// As `CustomOp2::bwd` (none by default).
    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _res: &Tensor,
        _g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        Err(candle_core::Error::BackwardNotSupported { op: Self::NAME })
    }
}

/// As [`F32Op1`], for three inputs.
pub(crate) trait F32Op3: Send + Sync {
    const NAME: &'static str;
    #[allow(clippy::too_many_arguments)]
    fn fwd(
        &self,
        a: &[f32],
        l1: &Layout,
        b: &[f32],
        l2: &Layout,
        c: &[f32],
        l3: &Layout,
    ) -> CResult<(Vec<f32>, Shape)>;
    /// As `CustomOp3::bwd` (none by default).
    #[allow(clippy::type_complexity)]
    fn bwd(
        &self,
        _a: &Tensor,
        _b: &Tensor,
        _c: &Tensor,
        _res: &Tensor,
        _g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        Err(candle_core::Error::BackwardNotSupported { op: Self::NAME })
    }
}

/// The candle glue of an `F32Op*`, written once: the dtype and layout checks of each input
/// and the output storage.
pub(crate) struct F32<T>(pub T);

impl<T: F32Op1> CustomOp1 for F32<T> {
    fn name(&self) -> &'static str {
        T::NAME
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> CResult<(CpuStorage, Shape)> {
        let (out, shape) = self.0.fwd(f32_data(s, l, T::NAME)?, l)?;
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(&self, arg: &Tensor, res: &Tensor, g: &Tensor) -> CResult<Option<Tensor>> {
        self.0.bwd(arg, res, g)
    }
}

impl<T: F32Op2> CustomOp2 for F32<T> {
    fn name(&self) -> &'static str {
        T::NAME
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> CResult<(CpuStorage, Shape)> {
        let (a, b) = (f32_data(s1, l1, T::NAME)?, f32_data(s2, l2, T::NAME)?);
        let (out, shape) = self.0.fwd(a, l1, b, l2)?;
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>)> {
        self.0.bwd(a, b, res, g)
    }
}

impl<T: F32Op3> CustomOp3 for F32<T> {
    fn name(&self) -> &'static str {
        T::NAME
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
        let a = f32_data(s1, l1, T::NAME)?;
        let b = f32_data(s2, l2, T::NAME)?;
        let c = f32_data(s3, l3, T::NAME)?;
        let (out, shape) = self.0.fwd(a, l1, b, l2, c, l3)?;
        Ok((CpuStorage::F32(out), shape))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        c: &Tensor,
        res: &Tensor,
        g: &Tensor,
    ) -> CResult<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        self.0.bwd(a, b, c, res, g)
    }
}
