//! The quadratic cost J of DESIGN.md §3 and the trajectory metrics every stage reports.

use serde::{Deserialize, Serialize};

use crate::rollout::Trajectory;
use crate::system::{Channel, System};

pub use crate::problem::CostWeights;

impl CostWeights {
    /// The weights of `sys`'s problem ([`System::cost_weights`]): a system file's own
    /// `[cost]`, the paper's otherwise.
    pub fn for_system(sys: &dyn System) -> Self {
        sys.cost_weights()
    }
}

/// The value a control contributes to effort and cost: angles count by their signed distance
/// from zero, in (−π, π], so that φ = 2π − ε costs like −ε.
pub fn control_magnitude(channel: &Channel, a: f64) -> f64 {
    if channel.periodic {
        signed_angle(a)
    } else {
        a
    }
}

/// Wraps an angle to (−π, π].
pub fn signed_angle(a: f64) -> f64 {
    let w = a.rem_euclid(std::f64::consts::TAU);
    if w > std::f64::consts::PI {
        w - std::f64::consts::TAU
    } else {
        w
    }
}

/// J of a trajectory against `target` (DESIGN.md §3).
pub fn quadratic_cost(sys: &dyn System, traj: &Trajectory, target: &[f64], w: &CostWeights) -> f64 {
    let n = traj.steps();
    let mut j = 0.0;
    for k in 0..n {
        for (i, (s, t)) in traj.state(k).iter().zip(target).enumerate() {
            j += w.q[i] * (s - t) * (s - t);
        }
        for (i, a) in traj.control(k).iter().enumerate() {
            let a = control_magnitude(&sys.controls()[i], *a);
            j += w.r[i] * a * a;
        }
    }
    for (i, (s, t)) in traj.final_state().iter().zip(target).enumerate() {
        j += w.qf[i] * (s - t) * (s - t);
    }
    j
}

/// Euclidean distance between a state and the target.
pub fn state_error(s: &[f64], target: &[f64]) -> f64 {
    s.iter()
        .zip(target)
        .map(|(a, b)| (a - b) * (a - b))
        .sum::<f64>()
        .sqrt()
}

/// Which kind of quantity broke its bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ViolationKind {
    State,
    Control,
}

/// One bound broken: which channel, at which step, and by how much.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Violation {
    pub kind: ViolationKind,
    /// Step index: for states 0 … N (boundary k), for controls 0 … N − 1.
    pub step: usize,
    /// Channel index within the state or control vector.
    pub index: usize,
    pub symbol: String,
    pub value: f64,
    /// Distance outside the bound, in the channel's unit.
    pub excess: f64,
}

/// Every bound the trajectory breaks, at the step boundaries and in the held controls.
/// Periodic controls (angles) wrap and never violate.
pub fn violations(sys: &dyn System, traj: &Trajectory) -> Vec<Violation> {
    let mut out = Vec::new();
    for k in 0..=traj.steps() {
        for (i, (ch, &v)) in sys.states().iter().zip(traj.state(k)).enumerate() {
            let excess = ch.bounds.excess(v);
            if excess > 0.0 {
                out.push(Violation {
                    kind: ViolationKind::State,
                    step: k,
                    index: i,
                    symbol: ch.symbol.clone(),
                    value: v,
                    excess,
                });
            }
        }
    }
    for k in 0..traj.steps() {
        for (i, (ch, &v)) in sys.controls().iter().zip(traj.control(k)).enumerate() {
            let excess = if ch.periodic {
                0.0
            } else {
                ch.bounds.excess(v)
            };
            if excess > 0.0 {
                out.push(Violation {
                    kind: ViolationKind::Control,
                    step: k,
                    index: i,
                    symbol: ch.symbol.clone(),
                    value: v,
                    excess,
                });
            }
        }
    }
    out
}

/// The metrics of DESIGN.md §9 for one trajectory.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Metrics {
    /// J (DESIGN.md §3).
    pub cost: f64,
    /// ‖s_N − s*‖.
    pub final_error: f64,
    /// Σ‖a_t‖² (angles as signed angles).
    pub effort: f64,
    /// Σ‖a_{t+1} − a_t‖² (angle differences wrapped).
    pub smoothness: f64,
    /// Fraction of steps in which ‖s_t − s*‖ decreases.
    pub convergence: f64,
    pub violations: Vec<Violation>,
}

impl Metrics {
    pub fn satisfies_constraints(&self) -> bool {
        self.violations.is_empty()
    }

    /// Largest excess over all violations (0 when none).
    pub fn max_violation(&self) -> f64 {
        self.violations.iter().map(|v| v.excess).fold(0.0, f64::max)
    }
}

/// Computes all metrics of `traj` against `target`.
pub fn evaluate(sys: &dyn System, traj: &Trajectory, target: &[f64], w: &CostWeights) -> Metrics {
    let n = traj.steps();
    let controls = sys.controls();
    let mut effort = 0.0;
    let mut smoothness = 0.0;
    for k in 0..n {
        for (i, &a) in traj.control(k).iter().enumerate() {
            let a = control_magnitude(&controls[i], a);
            effort += a * a;
        }
        if k + 1 < n {
            for (i, (&a0, &a1)) in traj.control(k).iter().zip(traj.control(k + 1)).enumerate() {
                let d = if controls[i].periodic {
                    signed_angle(a1 - a0)
                } else {
                    a1 - a0
                };
                smoothness += d * d;
            }
        }
    }
    let decreasing = (0..n)
        .filter(|&k| state_error(traj.state(k + 1), target) < state_error(traj.state(k), target))
        .count();
    Metrics {
        cost: quadratic_cost(sys, traj, target, w),
        final_error: state_error(traj.final_state(), target),
        effort,
        smoothness,
        convergence: decreasing as f64 / n.max(1) as f64,
        violations: violations(sys, traj),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rollout::Simulator;
    use crate::systems::DoubleIntegrator;

    #[test]
    fn cost_of_a_resting_origin_is_zero_and_weights_add_up() {
        let sys = DoubleIntegrator::default();
        let sim = Simulator::default();
        let traj = sim.rollout(&sys, &[0.0, 0.0], &[0.0; 10]).unwrap();
        let w = CostWeights::for_system(&sys);
        assert_eq!(quadratic_cost(&sys, &traj, &[0.0, 0.0], &w), 0.0);
        // Constant position x = 1 with zero velocity and zero control: 10·1 + 10·1 = 20.
        let traj = sim.rollout(&sys, &[1.0, 0.0], &[0.0; 10]).unwrap();
        assert!((quadratic_cost(&sys, &traj, &[0.0, 0.0], &w) - 20.0).abs() < 1e-12);
        let m = evaluate(&sys, &traj, &[0.0, 0.0], &w);
        assert_eq!(m.convergence, 0.0);
        assert_eq!(m.final_error, 1.0);
    }

    #[test]
    fn violations_name_the_channel_step_and_excess() {
        let sys = DoubleIntegrator::default();
        let sim = Simulator::default();
        let mut u = vec![0.0; 10];
        u[0] = 3.5;
        let traj = sim.rollout(&sys, &[0.9, 0.0], &u).unwrap();
        let v = violations(&sys, &traj);
        let c = v.iter().find(|v| v.kind == ViolationKind::Control).unwrap();
        assert_eq!((c.step, c.index), (0, 0));
        assert!((c.excess - 0.5).abs() < 1e-12);
        // x leaves [-1, 1] after the first step's push.
        assert!(v
            .iter()
            .any(|v| v.kind == ViolationKind::State && v.symbol == "x"));
    }

    #[test]
    fn angle_effort_uses_the_signed_angle() {
        assert!((signed_angle(std::f64::consts::TAU - 0.1) + 0.1).abs() < 1e-12);
        assert!((signed_angle(0.3) - 0.3).abs() < 1e-12);
    }
}
