//! The safety shield (issue 16): before a model's plan is applied, it is simulated; a plan that
//! breaks a bound, fails to simulate, or costs more than `max_cost_ratio` × the expert's J is
//! replaced by the fallback, the expert's plan from the same state. Which one acted, and why,
//! is recorded with every decision.
//!
//! The fallback is the expert because it is the one plan llmctrl can vouch for: the
//! demonstrations are verified against every bound. When the fallback breaks a bound too (an
//! infeasible start), the shield keeps the plan that breaks them least and says so.

use llmctrl_control::cost::{evaluate, CostWeights, Metrics};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use serde::{Deserialize, Serialize};

/// When the shield steps in.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ShieldRule {
    /// Reject a plan whose J exceeds this multiple of the expert's (`None`: bounds only).
    pub max_cost_ratio: Option<f64>,
}

impl Default for ShieldRule {
    fn default() -> Self {
        Self {
            max_cost_ratio: Some(10.0),
        }
    }
}

/// Whose plan was applied.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Acting {
    Model,
    Fallback,
}

/// One shield decision.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShieldDecision {
    pub acting: Acting,
    /// Why the model's plan was rejected (or, when it was kept although it breaks a bound,
    /// why the fallback was no better).
    pub reason: Option<String>,
    /// The plan applied, row-major N × m.
    pub controls: Vec<f64>,
}

fn metrics(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    controls: &[f64],
) -> Result<Metrics, String> {
    let traj = Simulator::default()
        .rollout(sys, s0, controls)
        .map_err(|e| e.to_string())?;
    Ok(evaluate(sys, &traj, target, &CostWeights::for_system(sys)))
}

fn violation_text(m: &Metrics) -> String {
    let v = &m.violations[0];
    format!(
        "{} leaves its bound by {:.3} at step {}{}",
        v.symbol,
        v.excess,
        v.step,
        if m.violations.len() > 1 {
            format!(" ({} violations in all)", m.violations.len())
        } else {
            String::new()
        }
    )
}

/// Simulates `plan` from `s0` and applies it or the fallback by `rule`.
pub fn shield(
    sys: &dyn System,
    s0: &[f64],
    target: &[f64],
    plan: &[f64],
    fallback: &[f64],
    rule: &ShieldRule,
) -> ShieldDecision {
    let keep = |reason: Option<String>| ShieldDecision {
        acting: Acting::Model,
        reason,
        controls: plan.to_vec(),
    };
    let replace = |reason: String| ShieldDecision {
        acting: Acting::Fallback,
        reason: Some(reason),
        controls: fallback.to_vec(),
    };
    let backup = metrics(sys, s0, target, fallback);
    let model = match metrics(sys, s0, target, plan) {
        Ok(m) => m,
        Err(e) => return replace(format!("the plan does not simulate: {e}")),
    };
    if !model.violations.is_empty() {
        let why = violation_text(&model);
        return match &backup {
            Ok(b) if b.violations.is_empty() => replace(why),
            Ok(b) if b.max_violation() < model.max_violation() => {
                replace(format!("{why}; the fallback breaks a bound too, but less"))
            }
            _ => keep(Some(format!(
                "{why}; the fallback does no better, so the plan stays"
            ))),
        };
    }
    if let (Some(k), Ok(b)) = (rule.max_cost_ratio, &backup) {
        if b.violations.is_empty() && model.cost > k * b.cost.max(1e-12) {
            return replace(format!(
                "J = {:.4} is more than {k} × the expert's {:.4}",
                model.cost, b.cost
            ));
        }
    }
    keep(None)
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_tasks::dataset::generate_record;
    use llmctrl_tasks::{Strategy, Task};
    use rand::{RngExt, SeedableRng};

    /// Whatever the model proposes, the applied plan never breaks a bound when the expert's
    /// does not, on every system.
    #[test]
    fn the_shield_never_lets_a_bound_breaking_plan_through() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(16);
        for name in llmctrl_control::systems::NAMES {
            let task = Task::new(name).unwrap();
            let sys = task.system();
            let n = if name == "orbit_raising" { 2 } else { 6 };
            for i in 0..n {
                let rec = generate_record(&task, 3, i, Strategy::Optimal).unwrap();
                let expert = rec.expert_controls_flat();
                let m = sys.control_dim();
                for trial in 0..8 {
                    // Bang-bang at the bounds, random, and scaled expert plans.
                    let plan: Vec<f64> = (0..expert.len())
                        .map(|j| {
                            let b = sys.controls()[j % m].bounds;
                            match trial % 3 {
                                0 => {
                                    if rng.random_bool(0.5) {
                                        b.hi
                                    } else {
                                        b.lo
                                    }
                                }
                                1 => b.lo + (b.hi - b.lo) * rng.random::<f64>(),
                                _ => (expert[j] * 4.0).clamp(b.lo, b.hi),
                            }
                        })
                        .collect();
                    for rule in [
                        ShieldRule::default(),
                        ShieldRule {
                            max_cost_ratio: None,
                        },
                    ] {
                        let d = shield(sys, &rec.initial_state, &rec.target, &plan, &expert, &rule);
                        let applied =
                            metrics(sys, &rec.initial_state, &rec.target, &d.controls).unwrap();
                        assert!(
                            applied.violations.is_empty(),
                            "{name}: a plan breaking a bound got through: {d:?}"
                        );
                        if d.acting == Acting::Fallback {
                            assert!(d.reason.is_some());
                        }
                    }
                }
                // The expert's own plan passes untouched.
                let d = shield(
                    sys,
                    &rec.initial_state,
                    &rec.target,
                    &expert,
                    &expert,
                    &ShieldRule::default(),
                );
                assert_eq!(d.acting, Acting::Model, "{name}: {d:?}");
            }
        }
    }

    #[test]
    fn a_costly_plan_is_replaced_and_the_reason_says_why() {
        let task = Task::new("double_integrator").unwrap();
        let sys = task.system();
        let rec = generate_record(&task, 3, 0, Strategy::Optimal).unwrap();
        let expert = rec.expert_controls_flat();
        let zero = vec![0.0; expert.len()];
        let zero_m = metrics(sys, &rec.initial_state, &rec.target, &zero).unwrap();
        let expert_m = metrics(sys, &rec.initial_state, &rec.target, &expert).unwrap();
        let ratio = zero_m.cost / expert_m.cost;
        assert!(ratio > 2.0, "this start needs control ({ratio})");
        let strict = ShieldRule {
            max_cost_ratio: Some(ratio / 2.0),
        };
        let d = shield(
            sys,
            &rec.initial_state,
            &rec.target,
            &zero,
            &expert,
            &strict,
        );
        if zero_m.violations.is_empty() {
            assert_eq!(d.acting, Acting::Fallback);
            assert!(d.reason.unwrap().contains("× the expert's"));
        }
        let lax = ShieldRule {
            max_cost_ratio: Some(ratio * 2.0),
        };
        let d = shield(sys, &rec.initial_state, &rec.target, &zero, &expert, &lax);
        assert_eq!(d.acting == Acting::Model, zero_m.violations.is_empty());
    }
}
