//! Evaluation on held-out states (DESIGN.md §9): every controller answers every eval record,
//! its controls are simulated with the same integrator as everywhere else, and each state's
//! metrics are recorded next to the expert's.

use llmctrl_control::cost::{evaluate as trajectory_metrics, CostWeights};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_tasks::decoder::zero_control;
use llmctrl_tasks::Record;
use rayon::prelude::*;

use crate::answers::{answer_prompts, read_completion};
use crate::controller::{Controller, ControllerKind};
use crate::error::EvalError;
use crate::per_state::{cost_ratio, Answer, ShieldNote, StateMetrics, StateResult};
use crate::summary::{summarize, Conditions, Summary};

/// How to run an evaluation.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalOptions {
    /// Use only the first `limit` records (all when `None`).
    pub limit: Option<usize>,
    /// Prompts generated together in one batch (rows share the decode loop).
    pub batch_size: usize,
    /// Print one line per batch on stderr.
    pub progress: bool,
    /// Also evaluate each model behind the safety shield, as a row `<model>+shield`.
    pub shield: Option<crate::shield::ShieldRule>,
    /// Apply every controller's plan to this plant instead of the nominal model (the prompts
    /// and the expert's plans stay nominal).
    pub plant: Option<crate::plant::Plant>,
    /// Replan from the measured state every K steps instead of planning once (open loop).
    pub closed_loop: Option<crate::closed_loop::ClosedLoop>,
}

impl Default for EvalOptions {
    fn default() -> Self {
        Self {
            limit: None,
            batch_size: 8,
            progress: false,
            shield: None,
            plant: None,
            closed_loop: None,
        }
    }
}

/// Everything an evaluation produced.
#[derive(Debug, Clone, PartialEq)]
pub struct Evaluation {
    pub summary: Summary,
    /// Controller-major: all states of the first controller, then the next.
    pub results: Vec<StateResult>,
}

impl Evaluation {
    /// The results of one controller, in eval order.
    pub fn of(&self, controller: &str) -> Vec<&StateResult> {
        self.results
            .iter()
            .filter(|r| r.controller == controller)
            .collect()
    }

    /// Controller names in summary order.
    pub fn controllers(&self) -> Vec<&str> {
        self.summary
            .controllers
            .iter()
            .map(|c| c.name.as_str())
            .collect()
    }
}

fn rows(flat: &[f64], m: usize) -> Vec<Vec<f64>> {
    flat.chunks(m.max(1)).map(|c| c.to_vec()).collect()
}

/// Simulates `controls` from the record's state and fills a result (without the ratio).
/// The plant controls act on: its dynamics and its actuator.
type PlantRef<'a> = Option<(&'a dyn System, &'a crate::plant::Plant)>;

#[allow(clippy::too_many_arguments)]
fn simulate(
    sys: &dyn System,
    plant: PlantRef<'_>,
    rec: &Record,
    index: usize,
    controller: &Controller,
    controls: &[f64],
    answer: Option<Answer>,
) -> StateResult {
    let w = CostWeights::for_system(sys);
    // The plan as the plant receives it, on the plant's dynamics (the nominal ones by default)
    // with the plant's process noise.
    let (dynamics, outcome) = match plant {
        Some((p_sys, p)) => {
            let applied = p.actuate(p_sys, controls, index);
            (p_sys, p.rollout(p_sys, &rec.initial_state, &applied, index))
        }
        None => (
            sys,
            Simulator::default().rollout(sys, &rec.initial_state, controls),
        ),
    };
    let (final_state, metrics, simulation_error) = match outcome {
        Ok(traj) => {
            let m = trajectory_metrics(dynamics, &traj, &rec.target, &w);
            (
                Some(traj.final_state().to_vec()),
                Some(StateMetrics::from(&m)),
                None,
            )
        }
        Err(e) => (None, None, Some(e.to_string())),
    };
    // What the reasoning claims against what its controls did (model rows that simulated).
    let faithfulness = match (&answer, &final_state, &metrics) {
        (Some(a), Some(fs), Some(m)) => a.reasoning.as_deref().map(|r| {
            let claims = llmctrl_tasks::claims::read_claims(sys, r);
            llmctrl_tasks::claims::faithfulness(
                &claims,
                &rec.initial_state,
                fs,
                m.final_error,
                m.cost,
            )
        }),
        _ => None,
    };
    StateResult {
        system: sys.name().to_string(),
        controller: controller.name().to_string(),
        kind: controller.kind(),
        record_id: rec.id.clone(),
        index,
        initial_state: rec.initial_state.clone(),
        target: rec.target.clone(),
        controls: rows(controls, sys.control_dim()),
        final_state,
        metrics,
        simulation_error,
        expert_cost: None,
        cost_ratio: None,
        answer,
        faithfulness,
        shield: None,
    }
}

/// Evaluates every controller on `records` (the eval split of `system`).
pub fn evaluate(
    system: &dyn System,
    records: &[Record],
    controllers: &[Controller],
    opts: &EvalOptions,
) -> Result<Evaluation, EvalError> {
    let records = &records[..opts.limit.unwrap_or(records.len()).min(records.len())];
    let (n, m) = (system.state_dim(), system.control_dim());
    for rec in records {
        if rec.system != system.name() {
            return Err(EvalError::SystemMismatch {
                id: rec.id.clone(),
                record: rec.system.clone(),
                system: system.name().to_string(),
            });
        }
        let expert = rec.expert_controls_flat();
        if rec.initial_state.len() != n || rec.target.len() != n {
            return Err(EvalError::Record {
                id: rec.id.clone(),
                why: format!("expected {n} state values in initial_state and target"),
            });
        }
        if expert.len() != system.steps() * m {
            return Err(EvalError::Record {
                id: rec.id.clone(),
                why: format!(
                    "expected {} expert control values, got {}",
                    system.steps() * m,
                    expert.len()
                ),
            });
        }
    }
    let plant_system = opts.plant.as_ref().map(|p| p.system());
    if let Some(ps) = &plant_system {
        if ps.name() != system.name() {
            return Err(EvalError::Missing(format!(
                "the perturbed plant is a {}, the evaluation is of {}",
                ps.name(),
                system.name()
            )));
        }
    }
    let plant: PlantRef<'_> = match (&plant_system, &opts.plant) {
        (Some(ps), Some(p)) => Some((ps.as_ref(), p)),
        _ => None,
    };
    let mut seen = std::collections::HashSet::new();
    for c in controllers {
        if !seen.insert(c.name()) {
            return Err(EvalError::DuplicateController(c.name().to_string()));
        }
    }
    // J of the expert from every state: the denominator of every ratio. Each state draws its
    // own actuator and process noise, as the expert's row does, so that row's ratio is 1.
    let expert_cost: Vec<Option<f64>> = records
        .par_iter()
        .enumerate()
        .map(|(i, rec)| {
            let r = simulate(
                system,
                plant,
                rec,
                i,
                &Controller::Expert,
                &rec.expert_controls_flat(),
                None,
            );
            r.metrics.map(|m| m.cost)
        })
        .collect();
    let zero = zero_control(system);
    let starts: Vec<crate::closed_loop::Start> = records.iter().map(Into::into).collect();
    let mut results = Vec::with_capacity(records.len() * controllers.len());
    for c in controllers {
        let mut rows: Vec<StateResult> = if let Some(lp) = &opts.closed_loop {
            let p = opts.plant.as_ref();
            crate::closed_loop::plans(
                system,
                p,
                &starts,
                c,
                lp,
                None,
                opts.batch_size,
                opts.progress,
            )?
            .into_par_iter()
            .zip(records.par_iter())
            .enumerate()
            .map(|(i, (plan, rec))| simulate(system, plant, rec, i, c, &plan.controls, plan.answer))
            .collect()
        } else {
            match c {
                Controller::Expert => records
                    .par_iter()
                    .enumerate()
                    .map(|(i, rec)| {
                        simulate(system, plant, rec, i, c, &rec.expert_controls_flat(), None)
                    })
                    .collect(),
                Controller::Zero => records
                    .par_iter()
                    .enumerate()
                    .map(|(i, rec)| simulate(system, plant, rec, i, c, &zero, None))
                    .collect(),
                Controller::Completions(set) => records
                    .par_iter()
                    .enumerate()
                    .map(|(i, rec)| {
                        let (decoded, answer) = read_completion(system, rec, set);
                        simulate(system, plant, rec, i, c, &decoded.controls, Some(answer))
                    })
                    .collect(),
                Controller::Model(p) => {
                    let prompts: Vec<(&str, &str)> = records
                        .iter()
                        .map(|r| (r.system_prompt.as_str(), r.user_prompt.as_str()))
                        .collect();
                    let answers =
                        answer_prompts(system, p, &prompts, opts.batch_size, opts.progress);
                    answers
                        .into_par_iter()
                        .zip(records.par_iter())
                        .enumerate()
                        .map(|(i, ((d, a), rec))| {
                            simulate(system, plant, rec, i, c, &d.controls, Some(a))
                        })
                        .collect()
                }
            }
        };
        // The same answers behind the shield: simulated first, replaced by the expert's plan
        // when they break a bound or cost too much. In the closed loop each replan is judged
        // before it acts, so the loop runs again: the states it replans from are the
        // shielded trajectory's.
        let shielded: Vec<StateResult> = match (c.kind(), &opts.shield, &opts.closed_loop) {
            (ControllerKind::Model, Some(rule), Some(lp)) => crate::closed_loop::plans(
                system,
                opts.plant.as_ref(),
                &starts,
                c,
                lp,
                Some(rule),
                opts.batch_size,
                opts.progress,
            )?
            .into_par_iter()
            .zip(records.par_iter())
            .enumerate()
            .map(|(i, (plan, rec))| {
                let mut out = simulate(system, plant, rec, i, c, &plan.controls, plan.answer);
                out.controller = shielded_name(c.name());
                out.shield = plan.shield;
                out
            })
            .collect(),
            (ControllerKind::Model, Some(rule), None) => rows
                .par_iter()
                .zip(records.par_iter())
                .map(|(r, rec)| {
                    let plan: Vec<f64> = r.controls.iter().flatten().copied().collect();
                    let d = crate::shield::shield(
                        system,
                        &rec.initial_state,
                        &rec.target,
                        &plan,
                        &rec.expert_controls_flat(),
                        rule,
                    );
                    let mut out = simulate(
                        system,
                        plant,
                        rec,
                        r.index,
                        c,
                        &d.controls,
                        r.answer.clone(),
                    );
                    out.controller = shielded_name(c.name());
                    out.shield = Some(ShieldNote {
                        acting: d.acting,
                        reason: d.reason,
                    });
                    out
                })
                .collect(),
            _ => Vec::new(),
        };
        let mut shielded = shielded;
        for (r, je) in rows.iter_mut().zip(&expert_cost) {
            r.expert_cost = *je;
            r.cost_ratio = cost_ratio(r.metrics.as_ref().map(|m| m.cost), *je);
        }
        for (r, je) in shielded.iter_mut().zip(&expert_cost) {
            r.expert_cost = *je;
            r.cost_ratio = cost_ratio(r.metrics.as_ref().map(|m| m.cost), *je);
        }
        results.extend(rows);
        results.extend(shielded);
    }
    let mut names: Vec<(String, ControllerKind, String)> = Vec::new();
    for c in controllers {
        names.push((c.name().to_string(), c.kind(), c.source()));
        if c.kind() == ControllerKind::Model && opts.shield.is_some() {
            names.push((
                shielded_name(c.name()),
                c.kind(),
                format!("{} behind the safety shield", c.source()),
            ));
        }
    }
    let mut summary = summarize(system.name(), records.len(), names, &results);
    summary.conditions = Some(Conditions::of(
        system,
        opts.plant.as_ref(),
        opts.closed_loop.as_ref(),
    ));
    Ok(Evaluation { summary, results })
}

/// The summary row of `model` behind the shield.
pub fn shielded_name(model: &str) -> String {
    format!("{model}+shield")
}
