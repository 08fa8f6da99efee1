//! Where a model's tensors come from when it is built: a checkpoint, a seeded
//! initialisation, or a list of the names and shapes the blocks ask for (`tensor_shapes`).

use super::normal;
use crate::error::{LmError, Result};
use crate::model::linear::{Linear, Param};
use candle_core::{DType, Device, Tensor};
use rand::rngs::StdRng;
use std::collections::HashMap;

/// Where a block's tensors come from: a checkpoint's tensors, a seeded initialisation, or a
/// list of the names and shapes asked for. Blocks ask in the order of `tensor_shapes`.
pub(super) trait TensorSource {
    /// The tensor `name` with shape `shape`, f32.
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor>;
}

/// The tensors of a checkpoint, by HF name (any float dtype; converted to f32).
pub(super) struct Checkpoint<'a> {
    pub(super) tensors: HashMap<String, Tensor>,
    pub(super) device: &'a Device,
}

impl TensorSource for Checkpoint<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let x = self
            .tensors
            .remove(name)
            .ok_or_else(|| LmError::MissingTensor {
                name: name.to_string(),
                expected: shape.to_vec(),
            })?;
        if x.dims() != shape {
            return Err(LmError::ShapeMismatch {
                name: name.to_string(),
                found: x.dims().to_vec(),
                expected: shape.to_vec(),
            });
        }
        let x = x.to_dtype(DType::F32)?;
        // A NaN or inf weight poisons every logit downstream; say which tensor holds it here,
        // where the name is still known, instead of failing later at a sampling step.
        let values = x.flatten_all()?.to_vec1::<f32>()?;
        if let Some(i) = values.iter().position(|v| !v.is_finite()) {
            return Err(LmError::NonFinite(format!(
                "weight `{name}` holds {} at element {i}",
                values[i]
            )));
        }
        Ok(x.to_device(self.device)?)
    }
}

/// transformers' initialisation: weights ~ N(0, 0.02²) (`initializer_range`), norms 1,
/// biases 0, drawn in the order the blocks ask for them.
pub(super) struct RandomInit<'a> {
    pub(super) rng: StdRng,
    pub(super) device: &'a Device,
}

impl TensorSource for RandomInit<'_> {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        let n: usize = shape.iter().product();
        let data: Vec<f32> = if name.ends_with("norm.weight") {
            vec![1.0; n]
        } else if name.ends_with(".bias") {
            vec![0.0; n]
        } else {
            (0..n).map(|_| 0.02 * normal(&mut self.rng)).collect()
        };
        Ok(Tensor::from_vec(data, shape, self.device)?)
    }
}

/// Records what the blocks ask for and hands out empty placeholders: the names and shapes of
/// `tensor_shapes` come from the same constructors that load a checkpoint.
#[derive(Default)]
pub(super) struct ShapeList(pub(super) Vec<(String, Vec<usize>)>);

impl TensorSource for ShapeList {
    fn take(&mut self, name: &str, shape: &[usize]) -> Result<Tensor> {
        self.0.push((name.to_string(), shape.to_vec()));
        Ok(Tensor::zeros(0, DType::F32, &Device::Cpu)?)
    }
}

/// The weight `<path>.weight` of shape `shape`.
pub(super) fn param(src: &mut dyn TensorSource, path: &str, shape: &[usize]) -> Result<Param> {
    Ok(Param::new(src.take(&format!("{path}.weight"), shape)?)?)
}

/// The linear layer `path`: weight (out, inp) and, with `bias`, a bias (out).
pub(super) fn linear(
    src: &mut dyn TensorSource,
    path: &str,
    out: usize,
    inp: usize,
    bias: bool,
) -> Result<Linear> {
    let w = src.take(&format!("{path}.weight"), &[out, inp])?;
    let b = if bias {
        Some(src.take(&format!("{path}.bias"), &[out])?)
    } else {
        None
    };
    Ok(Linear::new(w, b)?)
}
