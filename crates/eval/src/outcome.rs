//! A simulated control sequence as one JSON object: what `llmctrl simulate --json` and
//! `llmctrl expert --json` print and what the Python package returns, written once.

use llmctrl_control::cost::Metrics;
use llmctrl_control::experts::Solution;
use llmctrl_control::rollout::Trajectory;
use llmctrl_control::system::System;
use serde_json::{json, Value};

/// A row-major flat array as rows of `width` values.
pub fn rows(flat: &[f64], width: usize) -> Vec<Vec<f64>> {
    flat.chunks(width.max(1)).map(<[f64]>::to_vec).collect()
}

/// The system, the trajectory and its metrics, and the expert's method when one solved it.
pub fn outcome_json(
    sys: &dyn System,
    traj: &Trajectory,
    target: &[f64],
    metrics: &Metrics,
    expert: Option<&Solution>,
) -> Value {
    let mut obj = json!({
        "system": sys.name(),
        "controls": rows(&traj.controls, traj.control_dim),
        "states": rows(&traj.states, traj.state_dim),
        "times": traj.times,
        "target": target,
        "cost": metrics.cost,
        "final_error": metrics.final_error,
        "effort": metrics.effort,
        "smoothness": metrics.smoothness,
        "convergence": metrics.convergence,
        "violations": metrics.violations,
    });
    if let Some(sol) = expert {
        obj["method"] = json!(sol.method.name());
        obj["sqp_iterations"] = json!(sol.sqp_iterations);
        obj["pmp_residual"] = json!(sol.pmp_residual);
    }
    obj
}
