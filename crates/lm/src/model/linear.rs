//! Parameters and the linear layer (optionally frozen, optionally carrying a LoRA adapter).

use crate::autograd::{frozen_matmul, plain_matmul};
use crate::model::lora::LoraLayer;
use candle_core::{Result, Tensor, Var};
use rand::rngs::StdRng;

/// One named weight. Every weight is a `Var` so that switching between full-parameter and
/// frozen training needs no copy; a frozen one is detached wherever it is used.
#[derive(Clone)]
pub struct Param {
    pub var: Var,
    pub trainable: bool,
}

impl Param {
    pub fn new(t: Tensor) -> Result<Self> {
        Ok(Param {
            var: Var::from_tensor(&t)?,
            trainable: false,
        })
    }

    /// The tensor to compute with: tracked if trainable, detached otherwise.
    pub fn t(&self) -> Tensor {
        if self.trainable {
            self.var.as_tensor().clone()
        } else {
            self.var.as_tensor().detach()
        }
    }
}

/// y = x·Wᵀ + b (+ LoRA). `weight` is (out, in) as in HF checkpoints.
#[derive(Clone)]
pub struct Linear {
    pub weight: Param,
    pub bias: Option<Param>,
    pub lora: Option<LoraLayer>,
}

impl Linear {
    pub fn new(weight: Tensor, bias: Option<Tensor>) -> Result<Self> {
        Ok(Linear {
            weight: Param::new(weight)?,
            bias: bias.map(Param::new).transpose()?,
            lora: None,
        })
    }

    pub fn in_features(&self) -> usize {
        self.weight.var.dims()[1]
    }

    pub fn out_features(&self) -> usize {
        self.weight.var.dims()[0]
    }

    /// x: (…, in) → (…, out). `dropout_rng` enables LoRA dropout (training only).
    pub fn forward(&self, x: &Tensor, dropout_rng: Option<&mut StdRng>) -> Result<Tensor> {
        // A frozen weight must not pay for a weight gradient (candle's matmul computes it).
        let mut y = if self.weight.trainable {
            plain_matmul(x, self.weight.var.as_tensor())?
        } else {
            frozen_matmul(x, self.weight.var.as_tensor())?
        };
        if let Some(b) = &self.bias {
            y = y.broadcast_add(&b.t())?;
        }
        if let Some(l) = &self.lora {
            if !l.merged {
                y = (y + l.delta(x, dropout_rng)?)?;
            }
        }
        Ok(y)
    }
}
