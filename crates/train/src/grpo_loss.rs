//! The GRPO objective (the paper's L_GRPO; Shao et al. 2024, DeepSeekMath §4.1; TRL's
//! `GRPOTrainer._compute_loss`).
//!
//! Per completion i of a group and token t:
//!   ρ_it = exp(log π_θ(y_it) − log π_old(y_it)),
//!   ℓ_it = −min(ρ_it A_i, clip(ρ_it, 1 − ε, 1 + ε) A_i) + β · KL_it,
//!   KL_it = exp(r_it) − r_it − 1 with r_it = log π_ref(y_it) − log π_θ(y_it)  (Schulman's k3,
//!   unbiased and ≥ 0),
//! aggregated over the completion-token mask in one of three ways (`Aggregation`).

use candle_core::{DType, Result, Tensor, D};
use serde::{Deserialize, Serialize};

/// Group-relative advantages A_i = R_i − mean(R); divided by the group's standard deviation
/// (population, + 1e-4 as TRL does) when `scale_by_std`.
pub fn group_advantages(rewards: &[f64], scale_by_std: bool) -> Vec<f64> {
    let n = rewards.len().max(1) as f64;
    let mean = rewards.iter().sum::<f64>() / n;
    let std = (rewards.iter().map(|r| (r - mean) * (r - mean)).sum::<f64>() / n).sqrt();
    rewards
        .iter()
        .map(|r| {
            let a = r - mean;
            if scale_by_std {
                a / (std + 1e-4)
            } else {
                a
            }
        })
        .collect()
}

/// How per-token losses become one scalar.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum Aggregation {
    /// Mean over each sequence's tokens, then mean over sequences (the paper, TRL's "grpo").
    #[default]
    Grpo,
    /// Sum over all tokens / (sequences × max completion length) (Liu et al. 2025, Dr. GRPO).
    DrGrpo,
    /// Sum over all tokens / number of tokens (Yu et al. 2025, DAPO token-level mean).
    Dapo,
}

/// Settings of the objective.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GrpoObjective {
    /// Clip range ε (0.2).
    pub epsilon: f64,
    /// KL coefficient β (0.05, DESIGN.md §8).
    pub beta: f64,
    pub aggregation: Aggregation,
    /// The length that Dr. GRPO divides by (the generation's max new tokens).
    pub max_completion_len: usize,
}

/// The loss and the quantities a user debugs GRPO with.
#[derive(Debug, Clone)]
pub struct GrpoLoss {
    /// Scalar loss to backpropagate.
    pub loss: Tensor,
    /// Mean k3 KL over completion tokens.
    pub kl: f64,
    /// Fraction of completion tokens where the clip is active (the gradient is cut).
    pub clip_fraction: f64,
    /// The surrogate part of the loss alone (aggregated like `loss`).
    pub policy_loss: f64,
}

impl GrpoObjective {
    /// The objective from per-token log-probabilities of the sampled tokens.
    ///
    /// `logp` [B, T] comes from a forward pass of the current policy (it carries the gradient);
    /// `old_logp` and `ref_logp` [B, T] from the sampler and the frozen reference; `advantages`
    /// [B]; `mask` [B, T] is 1 on completion tokens that count and 0 on padding (and on
    /// truncated completions when they are masked).
    pub fn loss(
        &self,
        logp: &Tensor,
        old_logp: &Tensor,
        ref_logp: &Tensor,
        advantages: &Tensor,
        mask: &Tensor,
    ) -> Result<GrpoLoss> {
        let (b, t) = logp.dims2()?;
        let adv = advantages.reshape((b, 1))?.to_dtype(logp.dtype())?;
        let mask = mask.to_dtype(logp.dtype())?;
        let ratio = (logp - old_logp.detach())?.exp()?;
        let clipped = ratio.clamp(1.0 - self.epsilon, 1.0 + self.epsilon)?;
        let unclipped_obj = ratio.broadcast_mul(&adv)?;
        let clipped_obj = clipped.broadcast_mul(&adv)?;
        let surrogate = unclipped_obj.minimum(&clipped_obj)?.neg()?;
        let r = (ref_logp.detach() - logp)?;
        let kl = ((r.exp()? - &r)? - 1.0)?;
        let per_token = (&surrogate + (&kl * self.beta)?)?;
        let loss = self.aggregate(&per_token, &mask, b, t)?;
        let policy_loss = self
            .aggregate(&surrogate, &mask, b, t)?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?;
        let tokens = mask
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            .max(1.0);
        let kl_mean = (&kl.detach() * &mask)?
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            / tokens;
        // The clip binds where the clipped objective is the smaller one and differs from the
        // unclipped: ρ > 1 + ε with A > 0, or ρ < 1 − ε with A < 0.
        let active = unclipped_obj
            .detach()
            .gt(&clipped_obj.detach())?
            .to_dtype(logp.dtype())?;
        let clip_fraction = (&active * &mask)?
            .sum_all()?
            .to_dtype(DType::F64)?
            .to_scalar::<f64>()?
            / tokens;
        Ok(GrpoLoss {
            loss,
            kl: kl_mean,
            clip_fraction,
            policy_loss,
        })
    }

    fn aggregate(&self, per_token: &Tensor, mask: &Tensor, b: usize, _t: usize) -> Result<Tensor> {
        let masked = (per_token * mask)?;
        match self.aggregation {
            Aggregation::Grpo => {
                let lens = mask.sum(D::Minus1)?.clamp(1.0, f64::INFINITY)?;
                let per_seq = (masked.sum(D::Minus1)? / lens)?;
                per_seq.mean_all()
            }
            Aggregation::DrGrpo => masked.sum_all()? / (b * self.max_completion_len.max(1)) as f64,
            Aggregation::Dapo => {
                let tokens = mask.sum_all()?.clamp(1.0, f64::INFINITY)?;
                masked.sum_all()?.div(&tokens)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn obj(aggregation: Aggregation) -> GrpoObjective {
        GrpoObjective {
            epsilon: 0.2,
            beta: 0.05,
            aggregation,
            max_completion_len: 4,
        }
    }

    #[test]
    fn advantages_of_a_hand_made_group() {
        let a = group_advantages(&[1.0, 2.0, 3.0, 6.0], false);
        assert_eq!(a, vec![-2.0, -1.0, 0.0, 3.0]);
        let s = group_advantages(&[1.0, 2.0, 3.0, 6.0], true);
        let std = (14.0f64 / 4.0).sqrt();
        for (x, y) in s.iter().zip(&a) {
            assert!((x - y / (std + 1e-4)).abs() < 1e-12);
        }
        assert!(
            group_advantages(&[5.0; 8], true).iter().all(|&x| x == 0.0),
            "no spread, no signal"
        );
    }

    /// One token, one sequence: loss value and d loss / d logp against the formula.
    fn single(logp: f64, old: f64, adv: f64) -> (f64, f64, f64) {
        let dev = Device::Cpu;
        let v = Var::from_tensor(&Tensor::new(&[[logp]], &dev).unwrap()).unwrap();
        let old = Tensor::new(&[[old]], &dev).unwrap();
        let reference = old.clone();
        let adv = Tensor::new(&[adv], &dev).unwrap();
        let mask = Tensor::new(&[[1.0f64]], &dev).unwrap();
        let out = obj(Aggregation::Grpo)
            .loss(v.as_tensor(), &old, &reference, &adv, &mask)
            .unwrap();
        let grads = out.loss.backward().unwrap();
        let g = grads
            .get(v.as_tensor())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f64>()
            .unwrap()[0];
        (out.loss.to_scalar::<f64>().unwrap(), g, out.clip_fraction)
    }

    #[test]
    fn surrogate_value_and_gradient_inside_and_outside_the_clip() {
        let beta = 0.05;
        // Inside: ρ = e^0.1 ≈ 1.105 < 1.2. ℓ = −ρA + β(e^{−0.1} + 0.1 − 1); dℓ/dlogp = −ρA + β(1 − e^{−0.1}).
        let rho = 0.1f64.exp();
        for adv in [1.5, -0.7] {
            let (l, g, clip) = single(0.1, 0.0, adv);
            let kl = (-0.1f64).exp() + 0.1 - 1.0;
            assert!((l - (-rho * adv + beta * kl)).abs() < 1e-12);
            assert!((g - (-rho * adv + beta * (1.0 - (-0.1f64).exp()))).abs() < 1e-12);
            assert_eq!(clip, 0.0);
            assert_eq!(g < 0.0, adv > 0.0, "raise good tokens, lower bad ones");
        }
        // Outside with A > 0: ρ = e^0.5 > 1.2, the clipped branch is the min → no policy gradient.
        let (l, g, clip) = single(0.5, 0.0, 2.0);
        let kl = (-0.5f64).exp() + 0.5 - 1.0;
        assert!((l - (-1.2 * 2.0 + beta * kl)).abs() < 1e-12);
        assert!(
            (g - beta * (1.0 - (-0.5f64).exp())).abs() < 1e-12,
            "only the KL pulls back"
        );
        assert_eq!(clip, 1.0);
        // Outside with A < 0: ρ large, the unclipped branch is the min → the gradient stays.
        let (_, g, clip) = single(0.5, 0.0, -2.0);
        assert!((g - (0.5f64.exp() * 2.0 + beta * (1.0 - (-0.5f64).exp()))).abs() < 1e-12);
        assert_eq!(clip, 0.0);
        // Below the range with A < 0: clipped at 0.8 → no policy gradient.
        let (_, g, clip) = single(-0.5, 0.0, -2.0);
        assert!((g - beta * (1.0 - 0.5f64.exp())).abs() < 1e-12);
        assert_eq!(clip, 1.0);
    }

    #[test]
    fn k3_kl_is_non_negative_and_zero_when_the_policies_agree() {
        let dev = Device::Cpu;
        let logp = Tensor::new(&[[-1.0f64, -2.0, -0.3]], &dev).unwrap();
        let mask = Tensor::ones((1, 3), DType::F64, &dev).unwrap();
        let adv = Tensor::new(&[0.0f64], &dev).unwrap();
        let same = obj(Aggregation::Grpo)
            .loss(&logp, &logp, &logp, &adv, &mask)
            .unwrap();
        assert_eq!(same.kl, 0.0);
        for shift in [-3.0, -0.5, 0.2, 2.0] {
            let reference = (&logp + shift).unwrap();
            let out = obj(Aggregation::Grpo)
                .loss(&logp, &logp, &reference, &adv, &mask)
                .unwrap();
            let expected = shift.exp() - shift - 1.0;
            assert!(out.kl > 0.0 && (out.kl - expected).abs() < 1e-12);
        }
    }

    #[test]
    fn aggregations_match_hand_computation() {
        // Two sequences with 3 and 1 valid tokens; ratio 1 everywhere and β = 0, so each token's
        // loss is −A_i: sequence 0 has A = 1 (loss −1 per token), sequence 1 A = −2 (loss 2).
        let dev = Device::Cpu;
        let logp = Tensor::zeros((2, 4), DType::F64, &dev).unwrap();
        let adv = Tensor::new(&[1.0f64, -2.0], &dev).unwrap();
        let mask = Tensor::new(&[[1.0f64, 1.0, 1.0, 0.0], [1.0, 0.0, 0.0, 0.0]], &dev).unwrap();
        let run = |agg| {
            let o = GrpoObjective {
                beta: 0.0,
                ..obj(agg)
            };
            o.loss(&logp, &logp, &logp, &adv, &mask)
                .unwrap()
                .loss
                .to_scalar::<f64>()
                .unwrap()
        };
        // grpo: mean(−3/3, 2/1) = 0.5; dr_grpo: (−3 + 2)/(2·4) = −0.125; dapo: (−3 + 2)/4 = −0.25.
        assert!((run(Aggregation::Grpo) - 0.5).abs() < 1e-12);
        assert!((run(Aggregation::DrGrpo) + 0.125).abs() < 1e-12);
        assert!((run(Aggregation::Dapo) + 0.25).abs() < 1e-12);
    }
}
