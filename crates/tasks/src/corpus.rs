//! The compact pretraining corpus (DESIGN.md §7): many expert solutions, each written as the
//! user prompt of its start, then a reasoning of one line (the plan line that opens every
//! demonstration's reasoning) and the controls in their tags.
//!
//! A model trained from scratch has never seen a number. A pretrained base model brings what
//! this corpus gives the built-in model before its SFT: the map from a start to the expert's
//! controls, seen on tens of thousands of solved states (the experts solve one in 9 µs – 25 ms)
//! instead of the 1,800 long demonstrations. Two skills are learned: reading the state out of
//! the prompt into the plan line (a copy the SFT alone did not learn in 300 steps), and the
//! map from the plan line to the controls. The plan line opens every demonstration's
//! reasoning and the controls close it (`<REASONING>\nPlan: optimal from position x=0.523 m
//! and velocity v=-0.300 m/s.\n…</REASONING>\n<CONTROLS>\n…`): a compact answer is a
//! demonstration without the rest of its reasoning, so both skills are used in the full
//! answer unchanged.
//!
//! Example i draws its start from its own RNG (seed, i) on a stream apart from the
//! demonstrations'; starts that read the same as an excluded state at the written precision
//! (the eval split's) are drawn again, so no eval state is ever trained on.

use std::collections::HashSet;
use std::sync::atomic::{AtomicUsize, Ordering};

use indicatif::{ProgressBar, ProgressStyle};
use rand::RngExt;
use rayon::prelude::*;

use crate::answer::{format_response, written_controls};
use crate::dataset::record_rng;
use crate::decoder::zero_control;
use crate::error::TaskError;
use crate::prompt::Prompt;
use crate::reasoning::{self, plan_line, Context};
use crate::strategy::{self, Strategy, Variant};
use crate::task::Task;
use llmctrl_control::cost::{evaluate, CostWeights};
use llmctrl_control::rollout::Simulator;

/// One solved start in the compact form.
#[derive(Debug, Clone, PartialEq)]
pub struct CompactExample {
    /// The system solved (`Task::name`): a joint run's corpus holds several.
    pub system: &'static str,
    pub initial_state: Vec<f64>,
    /// The prompt of the start, system and user, as in a demonstration (not in the loss).
    pub prompt: String,
    /// The user prompt alone: where the copy of the state into the plan line is learned
    /// first, with no system prompt between them.
    pub user_prompt: String,
    /// The one-line reasoning (the plan line) and the controls in their tags.
    pub completion: String,
    /// The answer of an optimal demonstration from this start: its full reasoning (opening
    /// with the same plan line) and the same controls, for examples in which the controls
    /// learn to read the plan line across the reasoning.
    pub long_completion: String,
    /// The expert's controls as written (3 decimals), row-major N × m.
    pub controls: Vec<f64>,
    /// The target the final error is measured to (orbit raising: the expert's circular orbit).
    pub target: Vec<f64>,
}

/// How to build a corpus.
#[derive(Debug, Clone, PartialEq)]
pub struct CorpusOptions {
    pub samples: usize,
    pub seed: u64,
    /// Share of starts drawn near the state bounds, as the recovery demonstrations are (10 %).
    pub boundary_fraction: f64,
    pub progress: bool,
}

impl Default for CorpusOptions {
    fn default() -> Self {
        Self {
            samples: 20_000,
            seed: 0,
            boundary_fraction: 0.1,
            progress: false,
        }
    }
}

/// Keeps the corpus's RNG streams apart from the demonstrations' (`dataset::record_rng`).
const STREAM: u64 = 0x636f_7270_7573_0001;

/// Draws per example before giving up.
const MAX_ATTEMPTS: usize = 40;

/// A state at the precision it is written in a prompt (3 decimals), for exclusion.
pub fn written_key(s: &[f64]) -> Vec<i64> {
    s.iter().map(|x| (x * 1000.0).round() as i64).collect()
}

/// The compact text of `controls` (row-major, already admissible) applied from `s0`: the
/// prompt of a demonstration, and the answer whose reasoning is the plan line alone.
pub fn compact_text(
    task: &Task,
    s0: &[f64],
    target: &[f64],
    controls: &[f64],
) -> Result<(Prompt, String), TaskError> {
    let sys = task.system();
    let prompt = task.prompt_with_target(s0, target)?;
    let completion = format_response(sys, &plan_line(sys, Variant::Expert, &[], s0), controls);
    Ok((prompt, completion))
}

/// The reasoning of an optimal demonstration from `s0` whose written controls are `controls`.
fn optimal_reasoning<R: rand::Rng + ?Sized>(
    task: &Task,
    s0: &[f64],
    sol: &llmctrl_control::experts::Solution,
    controls: &[f64],
    rng: &mut R,
) -> Result<String, TaskError> {
    let sys = task.system();
    let sim = Simulator::default();
    let weights = CostWeights::for_system(sys);
    let traj = sim
        .rollout(sys, s0, controls)
        .map_err(|e| TaskError::Simulation(e.to_string()))?;
    let metrics = evaluate(sys, &traj, &sol.target, &weights);
    let zero = sim
        .rollout(sys, s0, &zero_control(sys))
        .map_err(|e| TaskError::Simulation(e.to_string()))?;
    let zero_metrics = evaluate(sys, &zero, &sol.target, &weights);
    let ctx = Context {
        sys,
        s0,
        target: &sol.target,
        strategy: Strategy::Optimal,
        variant: Variant::Expert,
        params: &[],
        trajectory: &traj,
        metrics: &metrics,
        zero: &zero_metrics,
        expert: &sol.metrics,
    };
    Ok(reasoning::synthesize(&ctx, rng))
}

/// Example `index`: a start, its expert solution, and the text.
pub fn compact_example(
    task: &Task,
    opts: &CorpusOptions,
    index: usize,
    exclude: &HashSet<Vec<i64>>,
) -> Result<CompactExample, TaskError> {
    let sys = task.system();
    let mut rng = record_rng(opts.seed ^ STREAM, index as u64);
    let mut why = String::from("no attempt made");
    for _ in 0..MAX_ATTEMPTS {
        let s0 = if rng.random_bool(opts.boundary_fraction.clamp(0.0, 1.0)) {
            strategy::sample_boundary_state(sys, &mut rng)
        } else {
            strategy::sample_initial_state(sys, &mut rng)
        };
        if exclude.contains(&written_key(&s0)) {
            why = "the start is an excluded state".into();
            continue;
        }
        let sol = match strategy::expert(sys, &s0) {
            Ok(s) => s,
            Err(e) => {
                why = e.to_string();
                continue;
            }
        };
        if !sol.metrics.violations.is_empty() {
            why = format!("the expert breaks a bound from {s0:?}");
            continue;
        }
        let controls = written_controls(sys, &sol.controls);
        let (prompt, completion) = compact_text(task, &s0, &sol.target, &controls)?;
        let long_completion = match optimal_reasoning(task, &s0, &sol, &controls, &mut rng) {
            Ok(r) => format_response(sys, &r, &controls),
            Err(e) => {
                why = e.to_string();
                continue;
            }
        };
        return Ok(CompactExample {
            system: task.name(),
            initial_state: s0,
            prompt: prompt.text(),
            user_prompt: prompt.user,
            completion,
            long_completion,
            controls,
            target: sol.target,
        });
    }
    Err(TaskError::NoDemonstration {
        index,
        attempts: MAX_ATTEMPTS,
        why,
    })
}

/// `opts.samples` examples on all cores, in index order (same seed, same corpus). Examples
/// whose expert fails from every draw are left out and counted.
pub fn generate(
    task: &Task,
    opts: &CorpusOptions,
    exclude: &[Vec<f64>],
) -> Result<(Vec<CompactExample>, usize), TaskError> {
    let exclude: HashSet<Vec<i64>> = exclude.iter().map(|s| written_key(s)).collect();
    let bar = if opts.progress {
        let bar = ProgressBar::new(opts.samples as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} solved starts (eta {eta})",
        ) {
            bar.set_style(style);
        }
        bar.set_message(format!("corpus {}", task.name()));
        bar
    } else {
        ProgressBar::hidden()
    };
    let failed = AtomicUsize::new(0);
    let examples: Vec<CompactExample> = (0..opts.samples)
        .into_par_iter()
        .filter_map(|i| {
            let r = compact_example(task, opts, i, &exclude);
            bar.inc(1);
            match r {
                Ok(e) => Some(e),
                Err(_) => {
                    failed.fetch_add(1, Ordering::Relaxed);
                    None
                }
            }
        })
        .collect();
    bar.finish_and_clear();
    let failed = failed.load(Ordering::Relaxed);
    if examples.is_empty() && opts.samples > 0 {
        return Err(TaskError::NoDemonstration {
            index: 0,
            attempts: MAX_ATTEMPTS,
            why: "the expert failed from every start of the corpus".into(),
        });
    }
    Ok((examples, failed))
}
