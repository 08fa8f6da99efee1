//! The rewards of DESIGN.md §6: R = w1·R_lqr + w2·R_terminal + w3·R_constraint + w4·R_format
//! + w5·R_aux, with the paper's curriculum over GRPO progress and every component reported.
//!
//! Every component is a continuous, strictly monotone function of the answer with no hard
//! floor, so that the spread inside a group of completions survives group normalisation: a
//! slightly better trajectory always earns a slightly larger reward. Far out, a soft floor
//! ([`soft_floor`]) bounds each component, so that no answer, however absurd, scores −inf or NaN.

use llmctrl_control::cost::{control_magnitude, evaluate, state_error, CostWeights, Metrics};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use serde::{Deserialize, Serialize};

use crate::decoder::{decode, zero_control, Decoded, Defect};
use crate::error::TaskError;
use crate::strategy;

/// What an answer is measured against: the target and the costs of the expert and of zero
/// control from the same start, the two ends of the R_lqr scale.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reference {
    pub target: Vec<f64>,
    /// J of the expert solution (paper weights).
    pub expert_cost: f64,
    pub expert_final_error: f64,
    /// J of zero control.
    pub zero_cost: f64,
    pub zero_final_error: f64,
}

impl Reference {
    /// Solves the expert from `s0` and simulates zero control.
    pub fn compute(sys: &dyn System, s0: &[f64]) -> Result<Self, TaskError> {
        let sol = strategy::expert(sys, s0)?;
        Self::from_expert(sys, s0, &sol.target, &sol.metrics)
    }

    /// The reference from an expert solution already at hand.
    pub fn from_expert(
        sys: &dyn System,
        s0: &[f64],
        target: &[f64],
        expert: &Metrics,
    ) -> Result<Self, TaskError> {
        let zero = Simulator::default()
            .rollout(sys, s0, &zero_control(sys))
            .map_err(|e| TaskError::Simulation(e.to_string()))?;
        let zm = evaluate(sys, &zero, target, &CostWeights::for_system(sys));
        Ok(Self {
            target: target.to_vec(),
            expert_cost: expert.cost,
            expert_final_error: expert.final_error,
            zero_cost: zm.cost,
            zero_final_error: zm.final_error,
        })
    }
}

/// The five component weights.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Weights {
    pub lqr: f64,
    pub terminal: f64,
    pub constraint: f64,
    pub format: f64,
    pub aux: f64,
}

/// The paper's curriculum (§ "Reward Function Design"): format-heavy for the first 40 % of
/// GRPO, balanced to 80 %, control-heavy to the end. The paper gives the phases, not the
/// numbers; these keep Σw = 1 in every phase.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Curriculum {
    /// Progress at which the format-heavy phase ends.
    pub format_until: f64,
    /// Progress at which the balanced phase ends.
    pub balanced_until: f64,
    pub early: Weights,
    pub balanced: Weights,
    pub late: Weights,
}

impl Default for Curriculum {
    fn default() -> Self {
        Self {
            format_until: 0.4,
            balanced_until: 0.8,
            early: Weights {
                lqr: 0.2,
                terminal: 0.15,
                constraint: 0.1,
                format: 0.45,
                aux: 0.1,
            },
            balanced: Weights {
                lqr: 0.3,
                terminal: 0.25,
                constraint: 0.15,
                format: 0.2,
                aux: 0.1,
            },
            late: Weights {
                lqr: 0.4,
                terminal: 0.3,
                constraint: 0.15,
                format: 0.05,
                aux: 0.1,
            },
        }
    }
}

impl Curriculum {
    /// The weights at GRPO progress `progress` ∈ [0, 1] (step / total steps).
    pub fn weights(&self, progress: f64) -> Weights {
        if progress < self.format_until {
            self.early
        } else if progress < self.balanced_until {
            self.balanced
        } else {
            self.late
        }
    }
}

/// How the components are scaled for one system.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RewardConfig {
    /// Final-error scale σ of R_terminal, in state units: exp(−e/σ) and bonuses at σ, σ/3, σ/10.
    pub terminal_scale: f64,
    /// Height of each of the three smoothed terminal bonus steps.
    pub terminal_bonus: f64,
    /// Sharpness of the violation penalty: R_constraint = exp(−k·v) − v.
    pub violation_sharpness: f64,
    pub curriculum: Curriculum,
}

impl RewardConfig {
    /// Defaults scaled to the system: σ is 10 % of the mean half-width of the state box
    /// (0.1 for the unit boxes, ≈ 0.058 for orbit raising).
    pub fn for_system(sys: &dyn System) -> Self {
        let half: f64 = sys
            .states()
            .iter()
            .map(|c| 0.5 * (c.bounds.hi - c.bounds.lo))
            .sum::<f64>()
            / sys.state_dim().max(1) as f64;
        Self {
            terminal_scale: 0.1 * half,
            terminal_bonus: 0.2,
            violation_sharpness: 5.0,
            curriculum: Curriculum::default(),
        }
    }
}

/// One answer's reward, component by component, for logging.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RewardBreakdown {
    pub total: f64,
    /// 1 at the expert's J, 0 at zero control's, continuous on a log scale beyond both, with
    /// a soft floor of −10 ([`soft_floor`]).
    pub lqr: f64,
    /// Exponential plus smoothed stepped bonus on the final error, in [0, 1].
    pub terminal: f64,
    /// 1 when no bound is touched, decreasing in the total excess towards a soft floor of −10.
    pub constraint: f64,
    /// 1 − Σ format penalties of the decoder's defects.
    pub format: f64,
    /// Monotone-convergence fraction minus control persistence near the target.
    pub aux: f64,
    pub weights: Weights,
    /// J of the decoded controls (paper weights), when the rollout succeeded.
    pub cost: Option<f64>,
    pub final_error: Option<f64>,
    /// Normalised bound excess v (states and clipped controls, relative to each channel's
    /// half-width), summed over the trajectory and divided by the N + 1 step boundaries.
    pub violation: f64,
    /// Whether the decoder read controls (false: the zero-control fallback was scored).
    pub parsed: bool,
}

/// How far below its knee a component may fall: the lowest a component can score is
/// `knee − FLOOR_DEPTH`.
pub const FLOOR_DEPTH: f64 = 9.0;

/// `x` above `knee`; below it, a soft floor `knee − D·tanh((knee − x)/D)` that meets the
/// identity with the same slope at the knee and approaches `knee − D` (D = [`FLOOR_DEPTH`]).
///
/// Components keep growing without a floor in the range that matters (a worse answer scores
/// lower), but are bounded: ten controls of 1.7e308 once gave a total of −inf, and one such
/// completion turned a whole GRPO group's advantages into NaN. NaN scores as the floor.
pub fn soft_floor(x: f64, knee: f64) -> f64 {
    if x.is_nan() {
        return knee - FLOOR_DEPTH;
    }
    if x >= knee {
        return x;
    }
    knee - FLOOR_DEPTH * ((knee - x) / FLOOR_DEPTH).tanh()
}

fn sigmoid(x: f64) -> f64 {
    1.0 / (1.0 + (-x).exp())
}

/// R_lqr: ρ = ln(J/J*) / ln(J0/J*) on costs offset by a small ε, R = 1 − ρ. The denominator
/// is at least ln 2 so that starts where zero control is nearly optimal do not blow it up.
pub fn lqr_component(cost: f64, reference: &Reference) -> f64 {
    let eps = 1e-6 + 1e-3 * reference.zero_cost.abs();
    let (j, js, j0) = (
        cost.max(0.0) + eps,
        reference.expert_cost.max(0.0) + eps,
        reference.zero_cost.max(0.0) + eps,
    );
    let span = (j0 / js).ln().max(std::f64::consts::LN_2);
    // Above: at most 1 + ln((J* + ε)/ε)/span, reached at J = 0. Below: the soft floor from −1,
    // twice zero control's distance from the expert on the log scale.
    soft_floor(1.0 - (j / js).ln() / span, -1.0).min(1.0 + ((js / eps).ln() / span).min(1e3))
}

/// R_terminal on the final error `e`: exp(−e/σ) plus three bonuses that switch on smoothly
/// (logistic in ln e) below σ, σ/3 and σ/10, normalised to 1 at e = 0.
pub fn terminal_component(e: f64, cfg: &RewardConfig) -> f64 {
    let s = cfg.terminal_scale.max(1e-12);
    let e = if e.is_nan() { f64::INFINITY } else { e };
    let le = (e.max(0.0) + 1e-12).ln();
    let bonus: f64 = [1.0, 3.0, 10.0]
        .iter()
        .map(|d| sigmoid(((s / d).ln() - le) / 0.3))
        .sum::<f64>()
        * cfg.terminal_bonus;
    ((-e / s).exp() + bonus) / (1.0 + 3.0 * cfg.terminal_bonus)
}

/// R_constraint = exp(−k·v) − v for the total normalised excess v: a validity bonus of 1 that
/// fades as bounds are broken, and a penalty that keeps growing.
pub fn constraint_component(v: f64, cfg: &RewardConfig) -> f64 {
    soft_floor((-cfg.violation_sharpness * v).exp() - v, -1.0).min(1.0)
}

fn half_width(b: llmctrl_control::system::Interval) -> f64 {
    (0.5 * (b.hi - b.lo)).max(1e-12)
}

/// Scores `text` as an answer from `s0`.
pub fn reward(
    sys: &dyn System,
    s0: &[f64],
    reference: &Reference,
    text: &str,
    progress: f64,
    cfg: &RewardConfig,
) -> RewardBreakdown {
    let decoded = decode(sys, text);
    reward_decoded(sys, s0, reference, &decoded, progress, cfg)
}

/// Scores an answer the decoder has already read.
pub fn reward_decoded(
    sys: &dyn System,
    s0: &[f64],
    reference: &Reference,
    decoded: &Decoded,
    progress: f64,
    cfg: &RewardConfig,
) -> RewardBreakdown {
    let weights = cfg.curriculum.weights(progress);
    let format = 1.0 - decoded.format_penalty();
    let m = sys.control_dim();
    let clipped: f64 = decoded
        .defects
        .iter()
        .map(|d| match d {
            Defect::Clipped {
                index,
                value,
                clipped,
                ..
            } => (value - clipped).abs() / half_width(sys.controls()[*index % m].bounds),
            _ => 0.0,
        })
        .sum();
    let rollout = Simulator::default().rollout(sys, s0, &decoded.controls);
    let (lqr, terminal, state_excess, aux, cost, final_error) = match rollout {
        Ok(traj) => {
            let metrics = evaluate(sys, &traj, &reference.target, &CostWeights::for_system(sys));
            let excess: f64 = metrics
                .violations
                .iter()
                .map(|v| v.excess / half_width(sys.states()[v.index].bounds))
                .sum();
            let s = cfg.terminal_scale.max(1e-12);
            let a_max2: f64 = sys
                .controls()
                .iter()
                .map(|c| {
                    let h = if c.periodic {
                        std::f64::consts::PI
                    } else {
                        c.bounds.hi.abs().max(c.bounds.lo.abs())
                    };
                    h * h
                })
                .sum();
            let steps = traj.steps().max(1);
            let persistence: f64 = (0..traj.steps())
                .map(|k| {
                    let near = (-state_error(traj.state(k), &reference.target) / s).exp();
                    let a2: f64 = traj
                        .control(k)
                        .iter()
                        .zip(sys.controls())
                        .map(|(a, c)| control_magnitude(c, *a).powi(2))
                        .sum();
                    near * a2 / a_max2.max(1e-12)
                })
                .sum::<f64>()
                / steps as f64;
            (
                lqr_component(metrics.cost, reference),
                terminal_component(metrics.final_error, cfg),
                excess,
                metrics.convergence - persistence,
                Some(metrics.cost),
                Some(metrics.final_error),
            )
        }
        // Admissible controls rarely fail to simulate; when they do the answer scores like a
        // trajectory twice as costly (log scale) as zero control, with no terminal credit.
        Err(_) => (-1.0, 0.0, 1.0, 0.0, None, None),
    };
    // Excess per step boundary: a bound broken for the whole horizon costs about its depth,
    // not N times it.
    // Reported as a number: an overflow to inf (controls of 1e308) would be JSON null.
    let violation = ((state_excess + clipped) / (sys.steps() + 1) as f64).min(f64::MAX);
    let violation = if violation.is_nan() {
        f64::MAX
    } else {
        violation
    };
    let constraint = constraint_component(violation, cfg);
    let total = weights.lqr * lqr
        + weights.terminal * terminal
        + weights.constraint * constraint
        + weights.format * format
        + weights.aux * aux;
    // Each component is finite and bounded (soft floors above; terminal, format and aux lie in
    // fixed ranges), so the total is too; the guard keeps a NaN weight from leaking out.
    let total = if total.is_finite() { total } else { -1e3 };
    let cost = cost.map(|c| if c.is_finite() { c } else { f64::MAX });
    let final_error = final_error.map(|e| if e.is_finite() { e } else { f64::MAX });
    RewardBreakdown {
        total,
        lqr,
        terminal,
        constraint,
        format,
        aux,
        weights,
        cost,
        final_error,
        violation,
        parsed: !decoded.fallback,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn reference() -> Reference {
        Reference {
            target: vec![0.0, 0.0],
            expert_cost: 1.0,
            expert_final_error: 0.01,
            zero_cost: 20.0,
            zero_final_error: 0.5,
        }
    }

    #[test]
    fn lqr_component_maps_expert_to_one_and_zero_control_to_zero() {
        let r = reference();
        assert!((lqr_component(1.0, &r) - 1.0).abs() < 1e-12);
        assert!(lqr_component(20.0, &r).abs() < 1e-12);
        // Continuous and strictly decreasing beyond both ends: no floor, no ceiling.
        assert!(lqr_component(0.5, &r) > 1.0);
        assert!(lqr_component(200.0, &r) < lqr_component(100.0, &r));
    }

    #[test]
    fn terminal_component_decreases_strictly_and_is_one_at_zero_error() {
        let cfg = RewardConfig {
            terminal_scale: 0.1,
            terminal_bonus: 0.2,
            violation_sharpness: 5.0,
            curriculum: Curriculum::default(),
        };
        assert!((terminal_component(0.0, &cfg) - 1.0).abs() < 1e-6);
        let mut prev = f64::INFINITY;
        for i in 0..400 {
            let e = 1e-4 * 1.03f64.powi(i);
            let r = terminal_component(e, &cfg);
            assert!(r < prev, "not decreasing at e = {e}");
            prev = r;
        }
    }

    #[test]
    fn constraint_component_is_one_when_valid_and_has_no_hard_floor() {
        let cfg = RewardConfig {
            terminal_scale: 0.1,
            terminal_bonus: 0.2,
            violation_sharpness: 5.0,
            curriculum: Curriculum::default(),
        };
        assert_eq!(constraint_component(0.0, &cfg), 1.0);
        // Strictly decreasing through the soft floor's knee and well beyond it ...
        let mut prev = f64::INFINITY;
        for i in 0..200 {
            let v = 0.05 * i as f64;
            let r = constraint_component(v, &cfg);
            assert!(r < prev, "not decreasing at v = {v}");
            prev = r;
        }
        // ... and bounded however large the excess.
        for v in [1e3, 1e300, f64::INFINITY, f64::NAN] {
            let r = constraint_component(v, &cfg);
            assert!(r.is_finite() && r >= -1.0 - FLOOR_DEPTH, "{v} -> {r}");
        }
    }

    #[test]
    fn the_soft_floor_meets_the_identity_smoothly_and_bounds_it() {
        for knee in [-1.0, 0.0, 2.5] {
            assert_eq!(soft_floor(knee + 0.3, knee), knee + 0.3);
            // The slope at the knee is 1 from both sides.
            let h = 1e-6;
            let below = (soft_floor(knee, knee) - soft_floor(knee - h, knee)) / h;
            assert!((below - 1.0).abs() < 1e-5);
            for x in [-1e308, f64::NEG_INFINITY, f64::NAN] {
                let y = soft_floor(x, knee);
                assert!(y.is_finite() && y >= knee - FLOOR_DEPTH);
            }
        }
    }

    #[test]
    fn curriculum_moves_weight_from_format_to_control() {
        let c = Curriculum::default();
        let (e, m, l) = (c.weights(0.1), c.weights(0.5), c.weights(0.9));
        assert!(e.format > m.format && m.format > l.format);
        assert!(e.lqr < m.lqr && m.lqr < l.lqr);
        for w in [e, m, l] {
            let sum = w.lqr + w.terminal + w.constraint + w.format + w.aux;
            assert!((sum - 1.0).abs() < 1e-12);
        }
    }
}
