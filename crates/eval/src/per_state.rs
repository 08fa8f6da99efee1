//! The rows of `per_state.jsonl`: one controller on one eval state — its simulated controls,
//! their metrics next to the expert's, and the model's answer.

use llmctrl_control::cost::Metrics;
use llmctrl_lm::generation::FinishReason;
use llmctrl_tasks::decoder::Defect;
use serde::{Deserialize, Serialize};

use crate::controller::ControllerKind;

/// The metrics of one simulated control sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateMetrics {
    /// ‖s_N − s*‖ (state units mixed, as in the paper).
    pub final_error: f64,
    /// J with the paper's weights (DESIGN.md §3).
    pub cost: f64,
    /// No state or control bound broken at any step boundary.
    pub constraints_satisfied: bool,
    pub violations: usize,
    /// Largest distance outside a bound (0 when none).
    pub max_violation: f64,
    /// Σ‖a_t‖².
    pub effort: f64,
    /// Σ‖a_{t+1} − a_t‖².
    pub smoothness: f64,
    /// Fraction of steps in which ‖s_t − s*‖ decreases.
    pub convergence: f64,
}

impl From<&Metrics> for StateMetrics {
    fn from(m: &Metrics) -> Self {
        Self {
            final_error: m.final_error,
            cost: m.cost,
            constraints_satisfied: m.satisfies_constraints(),
            violations: m.violations.len(),
            max_violation: m.max_violation(),
            effort: m.effort,
            smoothness: m.smoothness,
            convergence: m.convergence,
        }
    }
}

/// What a model said and what the decoder made of it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Answer {
    /// The input text the model saw (after the prompt style was applied).
    pub prompt: String,
    /// The raw completion.
    pub response: String,
    /// The text between the reasoning tags, when the section was found.
    pub reasoning: Option<String>,
    /// Characters of the (trimmed) reasoning; 0 when missing.
    pub reasoning_chars: usize,
    /// The answer follows the protocol: all tags, N well-formed steps, nothing extra
    /// (clipping and wrapping aside).
    pub format_ok: bool,
    /// The decoder read exactly N × m finite numbers: the simulated controls are all the
    /// model's own (possibly clipped) values.
    pub parsed: bool,
    /// Nothing could be read and zero control was simulated instead.
    pub fallback: bool,
    pub defects: Vec<Defect>,
    pub tokens: usize,
    pub finish: Option<FinishReason>,
    /// Wall time of the generation, per answer of its batch, s.
    pub seconds: f64,
    /// Why generation failed (the answer is then empty and zero control is simulated).
    pub error: Option<String>,
}

/// One controller on one eval state.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct StateResult {
    pub system: String,
    pub controller: String,
    pub kind: ControllerKind,
    pub record_id: String,
    /// Position of the record in the eval split.
    pub index: usize,
    pub initial_state: Vec<f64>,
    pub target: Vec<f64>,
    /// The simulated controls, one row per step.
    pub controls: Vec<Vec<f64>>,
    /// s_N, when the simulation ran.
    pub final_state: Option<Vec<f64>>,
    pub metrics: Option<StateMetrics>,
    /// Why the simulation failed, when it did.
    pub simulation_error: Option<String>,
    /// J of the expert's controls from this state (simulated here, like every row).
    pub expert_cost: Option<f64>,
    /// J / J_expert of this state (None when either is missing or J_expert ≤ 1e-12).
    pub cost_ratio: Option<f64>,
    /// The model's answer (model rows only).
    pub answer: Option<Answer>,
    /// The reasoning's claims against the simulation of the answer's controls (model rows
    /// whose reasoning was found and whose controls simulated).
    #[serde(default)]
    pub faithfulness: Option<llmctrl_tasks::claims::Faithfulness>,
    /// Shielded rows only: whose plan was applied, and why the model's was rejected.
    #[serde(default)]
    pub shield: Option<ShieldNote>,
}

/// What the shield decided on one state (the applied controls are the row's `controls`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ShieldNote {
    pub acting: crate::shield::Acting,
    pub reason: Option<String>,
}

/// J / J_expert of one state, when both exist and J_expert is not (numerically) zero.
pub fn cost_ratio(cost: Option<f64>, expert_cost: Option<f64>) -> Option<f64> {
    match (cost, expert_cost) {
        (Some(j), Some(je)) if je > 1e-12 && j.is_finite() => Some(j / je),
        _ => None,
    }
}
