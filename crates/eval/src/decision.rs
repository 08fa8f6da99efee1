//! One decision: a model answers the prompt of one state, its controls are simulated, and the
//! outcome stands next to the optimal expert's from the same state.

use llmctrl_control::cost::{evaluate as trajectory_metrics, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_tasks::prompt::encode;
use llmctrl_tasks::strategy::expert;
use serde::{Deserialize, Serialize};

use crate::answers::answer_prompts;
use crate::controller::ModelPolicy;
use crate::error::EvalError;
use crate::per_state::{cost_ratio, Answer, StateMetrics};

/// A simulated control sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Outcome {
    /// One row per step.
    pub controls: Vec<Vec<f64>>,
    /// s_0 … s_N, one row per step boundary.
    pub states: Vec<Vec<f64>>,
    pub metrics: StateMetrics,
}

/// The model's decision from one state and the expert's.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Decision {
    pub system: String,
    pub initial_state: Vec<f64>,
    pub target: Vec<f64>,
    pub system_prompt: String,
    pub user_prompt: String,
    pub answer: Answer,
    /// The model's (decoded, admissible) controls simulated; `None` when the simulation failed.
    pub model: Option<Outcome>,
    pub model_error: Option<String>,
    pub expert: Outcome,
    /// J_model / J_expert.
    pub cost_ratio: Option<f64>,
}

fn outcome(
    sys: &dyn System,
    s0: &[f64],
    controls: &[f64],
    target: &[f64],
) -> Result<Outcome, String> {
    let traj = Simulator::default()
        .rollout(sys, s0, controls)
        .map_err(|e| e.to_string())?;
    let m = trajectory_metrics(sys, &traj, target, &CostWeights::for_system(sys));
    let rows = |v: &[f64], w: usize| v.chunks(w.max(1)).map(|c| c.to_vec()).collect();
    Ok(Outcome {
        controls: rows(controls, sys.control_dim()),
        states: rows(&traj.states, sys.state_dim()),
        metrics: StateMetrics::from(&m),
    })
}

/// Asks `policy` for the controls from `s0` and simulates them against the expert's.
pub fn decide(sys: &dyn System, s0: &[f64], policy: &ModelPolicy) -> Result<Decision, EvalError> {
    let rec_err = |why: String| EvalError::Record {
        id: format!("{} from {s0:?}", sys.name()),
        why,
    };
    let sol = expert(sys, s0).map_err(|e| rec_err(e.to_string()))?;
    let prompt = encode(sys, s0, &sol.target).map_err(|e| rec_err(e.to_string()))?;
    let (decoded, answer) = answer_prompts(
        sys,
        policy,
        &[(prompt.system.as_str(), prompt.user.as_str())],
        1,
        false,
    )
    .pop()
    .ok_or_else(|| rec_err("the model gave no answer".into()))?;
    let expert_outcome = outcome(sys, s0, &sol.controls, &sol.target).map_err(rec_err)?;
    let (model, model_error) = match outcome(sys, s0, &decoded.controls, &sol.target) {
        Ok(o) => (Some(o), None),
        Err(e) => (None, Some(e)),
    };
    let ratio = cost_ratio(
        model.as_ref().map(|o| o.metrics.cost),
        Some(expert_outcome.metrics.cost),
    );
    Ok(Decision {
        system: sys.name().to_string(),
        initial_state: s0.to_vec(),
        target: sol.target.clone(),
        system_prompt: prompt.system,
        user_prompt: prompt.user,
        answer,
        model,
        model_error,
        expert: expert_outcome,
        cost_ratio: ratio,
    })
}
