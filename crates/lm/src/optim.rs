//! AdamW (Loshchilov & Hutter 2019, Algorithm 2) with decoupled weight decay, as in
//! `torch.optim.AdamW`: θ ← θ − lr·(m̂/(√v̂ + ε) + λ·θ).

use candle_core::backprop::GradStore;
use candle_core::{Result, Tensor, Var};

#[derive(Debug, Clone, PartialEq)]
pub struct AdamWConfig {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
}

impl Default for AdamWConfig {
    /// torch's defaults except lr, which is the paper's SFT rate (DESIGN.md §8).
    fn default() -> Self {
        AdamWConfig {
            lr: 2e-4,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.01,
        }
    }
}

pub struct AdamW {
    pub cfg: AdamWConfig,
    vars: Vec<(Var, Tensor, Tensor)>,
    step: usize,
}

impl AdamW {
    pub fn new(vars: Vec<Var>, cfg: AdamWConfig) -> Result<Self> {
        let vars = vars
            .into_iter()
            .map(|v| {
                let m = v.zeros_like()?;
                let s = v.zeros_like()?;
                Ok((v, m, s))
            })
            .collect::<Result<Vec<_>>>()?;
        Ok(AdamW { cfg, vars, step: 0 })
    }

    pub fn set_lr(&mut self, lr: f64) {
        self.cfg.lr = lr;
    }

    /// The first and second moments of every variable, in the order given to `new`, for
    /// checkpoints.
    pub fn moments(&self) -> Vec<(Tensor, Tensor)> {
        self.vars
            .iter()
            .map(|(_, m, v)| (m.clone(), v.clone()))
            .collect()
    }

    /// Restores the step count and moments saved from an optimizer over the same variables.
    pub fn restore(&mut self, step: usize, moments: Vec<(Tensor, Tensor)>) -> Result<()> {
        if moments.len() != self.vars.len() {
            candle_core::bail!(
                "optimizer state has {} variables, the model {}",
                moments.len(),
                self.vars.len()
            );
        }
        for ((var, m, v), (m_new, v_new)) in self.vars.iter_mut().zip(moments) {
            if m_new.dims() != var.dims() || v_new.dims() != var.dims() {
                candle_core::bail!(
                    "optimizer moment shape {:?} does not match {:?}",
                    m_new.dims(),
                    var.dims()
                );
            }
            *m = m_new;
            *v = v_new;
        }
        self.step = step;
        Ok(())
    }

    pub fn step_count(&self) -> usize {
        self.step
    }

    /// One update from the gradients in `grads`; variables without a gradient are left alone.
    pub fn step(&mut self, grads: &GradStore) -> Result<()> {
        self.step += 1;
        let c = &self.cfg;
        let bc1 = 1.0 - c.beta1.powi(self.step as i32);
        let bc2 = 1.0 - c.beta2.powi(self.step as i32);
        for (var, m, v) in self.vars.iter_mut() {
            let Some(g) = grads.get(var.as_tensor()) else {
                continue;
            };
            *m = ((&*m * c.beta1)? + (g * (1.0 - c.beta1))?)?;
            *v = ((&*v * c.beta2)? + (g.sqr()? * (1.0 - c.beta2))?)?;
            let mhat = (&*m / bc1)?;
            let vhat = (&*v / bc2)?;
            let upd = (mhat / (vhat.sqrt()? + c.eps)?)?;
            let theta = var.as_tensor();
            let next = ((theta * (1.0 - c.lr * c.weight_decay))? - (upd * c.lr)?)?;
            var.set(&next)?;
        }
        Ok(())
    }
}

/// Global L2 norm of the gradients of `vars`.
pub fn grad_norm(vars: &[Var], grads: &GradStore) -> Result<f64> {
    let mut s = 0f64;
    for v in vars {
        if let Some(g) = grads.get(v.as_tensor()) {
            s += g.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
        }
    }
    Ok(s.sqrt())
}
