//! Evaluation on held-out states (DESIGN.md §9): every controller answers every eval record,
//! its controls are simulated with the same integrator as everywhere else, and each state's
//! metrics are recorded next to the expert's.

use std::time::Instant;

use llmctrl_control::cost::{evaluate as trajectory_metrics, CostWeights, Metrics};
use llmctrl_control::rollout::Simulator;
use llmctrl_control::system::System;
use llmctrl_lm::generation::{generate, FinishReason};
use llmctrl_tasks::decoder::{decode, zero_control, Decoded, Defect};
use llmctrl_tasks::Record;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::controller::{render_prompt, Controller, ControllerKind, ModelPolicy};
use crate::error::EvalError;
use crate::summary::{summarize, Summary};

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

/// Whether the decoder read every number of the answer (no fallback, count, dimension or
/// finiteness defect).
pub fn parse_succeeded(d: &Decoded) -> bool {
    !d.fallback
        && !d.defects.iter().any(|x| {
            matches!(
                x,
                Defect::NoControls
                    | Defect::WrongCount { .. }
                    | Defect::WrongDimension { .. }
                    | Defect::NonFinite { .. }
            )
        })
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

/// The model's answers to (system prompt, user prompt) pairs, generated in batches of
/// `batch_size`; never fails: a failed generation is an empty answer that says why.
pub fn answer_prompts(
    sys: &dyn System,
    policy: &ModelPolicy,
    prompts: &[(&str, &str)],
    batch_size: usize,
    progress: bool,
) -> Vec<(Decoded, Answer)> {
    let tok = &policy.tokenizer;
    let max_pos = policy.model.cfg.max_position_embeddings;
    let mut out = Vec::with_capacity(prompts.len());
    let batch = batch_size.max(1);
    for (b, chunk) in prompts.chunks(batch).enumerate() {
        let t0 = Instant::now();
        let texts: Vec<String> = chunk
            .iter()
            .map(|(system, user)| render_prompt(tok, system, user, policy.prompt_style))
            .collect();
        let encoded: Vec<Result<Vec<u32>, String>> = texts
            .iter()
            .map(|t| {
                // No BOS is added: the training stage encodes `render_prompt(prompt)` as it is
                // (llmctrl_train::policy::Policy::prompt_ids), and answers must see the same ids.
                let ids = tok.encode(t).map_err(|e| e.to_string())?;
                if ids.is_empty() {
                    return Err("the prompt encodes to no tokens".into());
                }
                if ids.len() + 1 >= max_pos {
                    return Err(format!(
                        "the prompt has {} tokens, the model's context is {max_pos}",
                        ids.len()
                    ));
                }
                Ok(ids)
            })
            .collect();
        let ok: Vec<Vec<u32>> = encoded.iter().filter_map(|e| e.clone().ok()).collect();
        let longest = ok.iter().map(Vec::len).max().unwrap_or(0);
        // Generation stops with an error at the context length: budget within it.
        let budget = policy
            .max_new_tokens
            .min(max_pos.saturating_sub(longest + 1));
        let generated = if ok.is_empty() || budget == 0 {
            Ok(Vec::new())
        } else {
            generate(&policy.model, &ok, &policy.sampling(budget), Some(tok))
        };
        let secs = t0.elapsed().as_secs_f64() / chunk.len() as f64;
        let mut completions = match &generated {
            Ok(c) => c.clone().into_iter(),
            Err(_) => Vec::new().into_iter(),
        };
        for (text, enc) in texts.into_iter().zip(encoded) {
            let (response, tokens, finish, error) = match (&enc, &generated) {
                (Err(why), _) => (String::new(), 0, None, Some(why.clone())),
                (Ok(_), Err(e)) => (String::new(), 0, None, Some(e.to_string())),
                (Ok(_), Ok(_)) => match completions.next() {
                    Some(c) => match tok.decode(&c.tokens) {
                        Ok(s) => (s, c.tokens.len(), Some(c.finish), None),
                        Err(e) => (
                            String::new(),
                            c.tokens.len(),
                            Some(c.finish),
                            Some(e.to_string()),
                        ),
                    },
                    None => (String::new(), 0, None, Some("no token budget left".into())),
                },
            };
            out.push(read_answer(
                sys, text, response, tokens, finish, secs, error,
            ));
        }
        if progress {
            eprintln!(
                "eval {}: {} batch {}/{} ({:.1} s per answer)",
                sys.name(),
                policy.name,
                b + 1,
                prompts.len().div_ceil(batch),
                secs
            );
        }
    }
    out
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
    let mut results = Vec::with_capacity(records.len() * controllers.len());
    for c in controllers {
        let mut rows: Vec<StateResult> = if let Some(lp) = &opts.closed_loop {
            let p = opts.plant.as_ref();
            crate::closed_loop::plans(system, p, records, c, lp, opts.batch_size, opts.progress)?
                .into_par_iter()
                .zip(records.par_iter())
                .enumerate()
                .map(|(i, ((u, a), rec))| simulate(system, plant, rec, i, c, &u, a))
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
        // when they break a bound or cost too much.
        let shielded: Vec<StateResult> = match (c.kind(), &opts.shield) {
            (ControllerKind::Model, Some(rule)) => rows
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
    summary.conditions = Some(crate::summary::Conditions::of(system, opts));
    Ok(Evaluation { summary, results })
}

/// A completion from a [`crate::controller::CompletionSet`] for `rec`, decoded; a record it
/// does not answer, or failed to, is an empty answer that says why (zero control is simulated).
fn read_completion(
    sys: &dyn System,
    rec: &Record,
    set: &crate::controller::CompletionSet,
) -> (Decoded, Answer) {
    let (response, error) = match (set.answers.get(&rec.id), set.failures.get(&rec.id)) {
        (Some(t), _) => (t.clone(), None),
        (None, Some(why)) => (String::new(), Some(why.clone())),
        (None, None) => (
            String::new(),
            Some(format!("no completion for record {}", rec.id)),
        ),
    };
    let d = set.details.get(&rec.id).copied().unwrap_or_default();
    read_answer(
        sys,
        rec.prompt.clone(),
        response,
        d.tokens,
        d.finish,
        d.seconds,
        error,
    )
}

/// Decodes `response` and describes it as an [`Answer`]: the one place where a model's
/// text (generated here or elsewhere) becomes the controls and the format metrics.
fn read_answer(
    sys: &dyn System,
    prompt: String,
    response: String,
    tokens: usize,
    finish: Option<FinishReason>,
    seconds: f64,
    error: Option<String>,
) -> (Decoded, Answer) {
    let decoded = decode(sys, &response);
    let reasoning_chars = decoded
        .reasoning
        .as_deref()
        .map(|r| r.trim().chars().count())
        .unwrap_or(0);
    let answer = Answer {
        prompt,
        reasoning: decoded.reasoning.clone(),
        reasoning_chars,
        format_ok: decoded.format_ok(),
        parsed: parse_succeeded(&decoded),
        fallback: decoded.fallback,
        defects: decoded.defects.clone(),
        tokens,
        finish,
        seconds,
        error,
        response,
    };
    (decoded, answer)
}

/// The summary row of `model` behind the shield.
pub fn shielded_name(model: &str) -> String {
    format!("{model}+shield")
}

/// J / J_expert of one state, when both exist and J_expert is not (numerically) zero.
pub fn cost_ratio(cost: Option<f64>, expert_cost: Option<f64>) -> Option<f64> {
    match (cost, expert_cost) {
        (Some(j), Some(je)) if je > 1e-12 && j.is_finite() => Some(j / je),
        _ => None,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_tasks::dataset::generate_record;
    use llmctrl_tasks::{Strategy, Task};

    #[test]
    fn a_demonstration_parses_and_a_truncated_one_does_not() {
        let task = Task::new("double_integrator").unwrap();
        let rec = generate_record(&task, 1, 0, Strategy::Optimal).unwrap();
        let d = decode(task.system(), &rec.completion);
        assert!(parse_succeeded(&d) && d.format_ok());
        // Cut inside the controls: fewer than N values, no closing tag.
        let cut = &rec.completion[..rec.completion.len() - 30];
        let d = decode(task.system(), cut);
        assert!(!parse_succeeded(&d) && !d.format_ok());
        // Reasoning alone: nothing to read, zero control.
        let d = decode(task.system(), "<REASONING>push left</REASONING>");
        assert!(d.fallback && !parse_succeeded(&d));
    }
}
