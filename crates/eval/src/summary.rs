//! One summary row per controller: the statistics of every per-state metric.

use serde::{Deserialize, Serialize};

use crate::closed_loop::ClosedLoop;
use crate::controller::ControllerKind;
use crate::per_state::{StateMetrics, StateResult};
use crate::plant::{Actuator, Plant};
use crate::stats::{fraction, Stats};

/// How the J ratio is aggregated, written into `summary.json` so the number explains itself.
pub const RATIO_DEFINITION: &str =
    "cost_ratio: r_i = J_i / J_expert,i for each eval state i (states where either \
     simulation failed or J_expert,i <= 1e-12 are left out), then mean, median and 90th \
     percentile of r_i; cost_ratio_of_means = mean(J_i) / mean(J_expert,i) over the same states";

/// The summary of one controller over the eval states.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ControllerSummary {
    pub name: String,
    pub kind: ControllerKind,
    /// What the controller is (model path and decoding for a model).
    pub source: String,
    /// Eval states answered.
    pub states: usize,
    /// States whose controls simulated without an integration failure.
    pub simulated: usize,
    pub final_error: Option<Stats>,
    pub cost: Option<Stats>,
    /// Per-state J / J_expert (see [`RATIO_DEFINITION`]).
    pub cost_ratio: Option<Stats>,
    pub cost_ratio_of_means: Option<f64>,
    /// Fraction of states whose trajectory breaks no bound (a failed simulation counts as
    /// breaking).
    pub constraint_satisfaction: Option<f64>,
    pub effort: Option<Stats>,
    pub smoothness: Option<Stats>,
    pub convergence: Option<Stats>,
    /// Model rows only: fraction of answers that follow the protocol.
    pub format_compliance: Option<f64>,
    /// Model rows only: fraction of answers whose numbers were all read.
    pub parse_success: Option<f64>,
    /// Model rows only: fraction of answers that fell back to zero control.
    pub fallback_rate: Option<f64>,
    /// Model rows only: reasoning length, characters.
    pub reasoning_chars: Option<Stats>,
    /// Model rows only: completion length, tokens.
    pub completion_tokens: Option<Stats>,
    /// Model rows only: mean generation wall time per answer, s.
    pub seconds_per_answer: Option<f64>,
    /// Model rows only: ‖start named by the plan line − true start‖ (0 when the plan line
    /// copied the start; about 1e-3 is rounding).
    #[serde(default)]
    pub plan_start_error: Option<Stats>,
    /// Model rows only: ‖claimed final state − simulated final state‖.
    #[serde(default)]
    pub claimed_final_state_error: Option<Stats>,
    /// Model rows only: fraction of answers whose reasoning claims an outcome its controls do
    /// not reach (`claims::Faithfulness::unfaithful`).
    #[serde(default)]
    pub unfaithful_rate: Option<f64>,
    /// Shielded rows only: fraction of states where the shield replaced the model's plan.
    #[serde(default)]
    pub shield_rate: Option<f64>,
}

/// What an evaluation ran under, recorded in `summary.json` so that evaluations of one system
/// under different plants and loops can be set side by side (`llmctrl report --eval`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Conditions {
    /// The plans acted on a plant other than the nominal model (`--perturb`,
    /// `--process-noise`).
    pub perturbed: bool,
    /// How large the perturbation is: its file's `size` (`--process-noise σ` without a file:
    /// σ); 0 on the nominal plant (an empty perturbation file included); `None` for a
    /// perturbation that states none.
    pub size: Option<f64>,
    /// The plant's physical parameters (name, value), as the simulation used them.
    pub plant_parameters: Vec<(String, f64)>,
    pub actuator: Actuator,
    /// Standard deviation of the process noise per state, in its units (empty: none).
    pub process_std: Vec<f64>,
    /// Replanned every K steps (`None`: open loop).
    pub closed_loop: Option<usize>,
    /// Measurement noise of the closed loop, a fraction of each state's half-range.
    pub sensor_noise: f64,
}

impl Conditions {
    /// The conditions of an evaluation of `nominal` on `plant` (`None`: the nominal model),
    /// in `closed_loop` (`None`: open loop).
    pub fn of(
        nominal: &dyn llmctrl_control::system::System,
        plant: Option<&Plant>,
        closed_loop: Option<&ClosedLoop>,
    ) -> Self {
        let params = |sys: &dyn llmctrl_control::system::System| {
            sys.parameters()
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect()
        };
        // A perturbation that changes nothing (an empty file) has size 0 without saying so.
        let unchanged = |p: &Plant| Plant::from_toml_for(nominal, "").is_ok_and(|n| n == *p);
        let (size, plant_parameters, actuator, process_std) = match plant {
            Some(p) => (
                p.size.or(unchanged(p).then_some(0.0)),
                params(p.system().as_ref()),
                p.actuator,
                p.noise.process_std.clone(),
            ),
            None => (Some(0.0), params(nominal), Actuator::default(), Vec::new()),
        };
        Self {
            perturbed: plant.is_some(),
            size,
            plant_parameters,
            actuator,
            process_std,
            closed_loop: closed_loop.map(|c| c.every),
            sensor_noise: closed_loop.map_or(0.0, |c| c.sensor_noise),
        }
    }
}

/// The contents of `eval/summary.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    pub system: String,
    /// Eval states used.
    pub states: usize,
    pub ratio_definition: String,
    pub controllers: Vec<ControllerSummary>,
    /// The plant and loop the evaluation ran under (`None` in a summary written before
    /// llmctrl recorded them).
    #[serde(default)]
    pub conditions: Option<Conditions>,
}

impl Summary {
    pub fn controller(&self, name: &str) -> Option<&ControllerSummary> {
        self.controllers.iter().find(|c| c.name == name)
    }
}

fn stats_of(rows: &[&StateResult], f: impl Fn(&StateResult) -> Option<f64>) -> Option<Stats> {
    let v: Vec<f64> = rows.iter().filter_map(|r| f(r)).collect();
    Stats::of(&v)
}

/// Summarises `results` per controller; `controllers` gives (name, kind, source) in row order.
pub fn summarize(
    system: &str,
    states: usize,
    controllers: Vec<(String, ControllerKind, String)>,
    results: &[StateResult],
) -> Summary {
    let rows = controllers
        .into_iter()
        .map(|(name, kind, source)| {
            let rs: Vec<&StateResult> = results.iter().filter(|r| r.controller == name).collect();
            let metric = |f: fn(&StateMetrics) -> f64| stats_of(&rs, |r| r.metrics.as_ref().map(f));
            let ratio_rows: Vec<(f64, f64)> = rs
                .iter()
                .filter(|r| r.cost_ratio.is_some())
                .filter_map(|r| Some((r.metrics.as_ref()?.cost, r.expert_cost?)))
                .collect();
            let cost_ratio_of_means = (!ratio_rows.is_empty()).then(|| {
                ratio_rows.iter().map(|p| p.0).sum::<f64>()
                    / ratio_rows.iter().map(|p| p.1).sum::<f64>()
            });
            let answers: Vec<_> = rs.iter().filter_map(|r| r.answer.as_ref()).collect();
            let is_model = kind == ControllerKind::Model;
            let seconds = answers.iter().map(|a| a.seconds).sum::<f64>();
            ControllerSummary {
                states: rs.len(),
                simulated: rs.iter().filter(|r| r.metrics.is_some()).count(),
                final_error: metric(|m| m.final_error),
                cost: metric(|m| m.cost),
                cost_ratio: stats_of(&rs, |r| r.cost_ratio),
                cost_ratio_of_means,
                constraint_satisfaction: fraction(
                    rs.iter()
                        .map(|r| r.metrics.as_ref().is_some_and(|m| m.constraints_satisfied)),
                ),
                effort: metric(|m| m.effort),
                smoothness: metric(|m| m.smoothness),
                convergence: metric(|m| m.convergence),
                format_compliance: is_model
                    .then(|| fraction(answers.iter().map(|a| a.format_ok)))
                    .flatten(),
                parse_success: is_model
                    .then(|| fraction(answers.iter().map(|a| a.parsed)))
                    .flatten(),
                fallback_rate: is_model
                    .then(|| fraction(answers.iter().map(|a| a.fallback)))
                    .flatten(),
                reasoning_chars: is_model
                    .then(|| {
                        Stats::of(
                            &answers
                                .iter()
                                .map(|a| a.reasoning_chars as f64)
                                .collect::<Vec<_>>(),
                        )
                    })
                    .flatten(),
                completion_tokens: is_model
                    .then(|| {
                        Stats::of(&answers.iter().map(|a| a.tokens as f64).collect::<Vec<_>>())
                    })
                    .flatten(),
                seconds_per_answer: (is_model && !answers.is_empty())
                    .then(|| seconds / answers.len() as f64),
                plan_start_error: stats_of(&rs, |r| r.faithfulness.as_ref()?.start_error),
                claimed_final_state_error: stats_of(&rs, |r| {
                    r.faithfulness.as_ref()?.final_state_error
                }),
                unfaithful_rate: is_model
                    .then(|| {
                        fraction(
                            rs.iter()
                                .filter_map(|r| r.faithfulness.as_ref())
                                .map(|f| f.unfaithful),
                        )
                    })
                    .flatten(),
                shield_rate: fraction(
                    rs.iter()
                        .filter_map(|r| r.shield.as_ref())
                        .map(|d| d.acting == crate::shield::Acting::Fallback),
                ),
                name,
                kind,
                source,
            }
        })
        .collect();
    Summary {
        system: system.to_string(),
        states,
        ratio_definition: RATIO_DEFINITION.to_string(),
        controllers: rows,
        conditions: None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::per_state::cost_ratio;

    fn row(controller: &str, kind: ControllerKind, j: f64, je: f64, ok: bool) -> StateResult {
        StateResult {
            system: "double_integrator".into(),
            controller: controller.into(),
            kind,
            record_id: "r".into(),
            index: 0,
            initial_state: vec![0.0, 0.0],
            target: vec![0.0, 0.0],
            controls: vec![],
            final_state: Some(vec![0.0, 0.0]),
            metrics: Some(StateMetrics {
                final_error: j / 10.0,
                cost: j,
                constraints_satisfied: ok,
                violations: usize::from(!ok),
                max_violation: 0.0,
                effort: 0.0,
                smoothness: 0.0,
                convergence: 1.0,
            }),
            simulation_error: None,
            expert_cost: Some(je),
            cost_ratio: cost_ratio(Some(j), Some(je)),
            answer: None,
            faithfulness: None,
            shield: None,
        }
    }

    #[test]
    fn the_cost_ratio_is_per_state_then_aggregated() {
        // J = 2, 3, 12 against J* = 1, 1, 4: ratios 2, 3, 3 (mean 8/3, median 3);
        // ratio of means (2 + 3 + 12) / (1 + 1 + 4) = 17/6.
        let rows = vec![
            row("m", ControllerKind::Zero, 2.0, 1.0, true),
            row("m", ControllerKind::Zero, 3.0, 1.0, false),
            row("m", ControllerKind::Zero, 12.0, 4.0, true),
        ];
        let s = summarize(
            "double_integrator",
            3,
            vec![("m".into(), ControllerKind::Zero, "zero control".into())],
            &rows,
        );
        let c = s.controller("m").unwrap();
        let r = c.cost_ratio.as_ref().unwrap();
        assert!((r.mean - 8.0 / 3.0).abs() < 1e-12);
        assert!((r.median - 3.0).abs() < 1e-12);
        assert!((c.cost_ratio_of_means.unwrap() - 17.0 / 6.0).abs() < 1e-12);
        assert!((c.constraint_satisfaction.unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.cost.as_ref().unwrap().mean - 17.0 / 3.0).abs() < 1e-12);
        // Format metrics belong to model rows only.
        assert_eq!(c.format_compliance, None);
        assert_eq!(c.parse_success, None);
    }

    #[test]
    fn a_zero_expert_cost_leaves_the_state_out_of_the_ratio() {
        assert_eq!(cost_ratio(Some(1.0), Some(0.0)), None);
        assert_eq!(cost_ratio(None, Some(1.0)), None);
        assert_eq!(cost_ratio(Some(3.0), Some(2.0)), Some(1.5));
        let mut rows = vec![
            row("m", ControllerKind::Zero, 2.0, 1.0, true),
            row("m", ControllerKind::Zero, 5.0, 0.0, true),
        ];
        rows[1].cost_ratio = None;
        let s = summarize(
            "double_integrator",
            2,
            vec![("m".into(), ControllerKind::Zero, String::new())],
            &rows,
        );
        let c = s.controller("m").unwrap();
        assert_eq!(c.cost_ratio.as_ref().unwrap().n, 1);
        assert!((c.cost_ratio_of_means.unwrap() - 2.0).abs() < 1e-12);
    }
}
