//! Demonstration datasets (DESIGN.md §4): per system, `samples` records split into
//! `train.jsonl` and `eval.jsonl`, each simulated and verified before it is written.
//!
//! Record i draws everything from its own RNG, seeded from (seed, i), and records are
//! collected in index order: the same seed gives the same bytes on any number of threads.

use std::collections::BTreeMap;
use std::io::BufRead;
use std::path::Path;
use std::sync::atomic::{AtomicBool, Ordering};

use indicatif::{ProgressBar, ProgressStyle};
use llmctrl_control::cost::{evaluate, CostWeights, Metrics};
use llmctrl_control::rollout::Simulator;
use rand::rngs::Xoshiro256PlusPlus;
use rand::SeedableRng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::answer::{format_response, word_count, written_controls};
use crate::decoder::{decode, zero_control};
use crate::error::TaskError;
use crate::reasoning::{self, Context, MAX_WORDS, MIN_WORDS};
use crate::reward::Reference;
use crate::strategy::{self, Strategy, Variant};
use crate::task::Task;

/// The metrics a record carries for one control sequence.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Annotations {
    /// J with the paper's weights.
    pub cost: f64,
    pub final_error: f64,
    /// Σ‖a_t‖².
    pub effort: f64,
    /// Σ‖a_{t+1} − a_t‖².
    pub smoothness: f64,
    /// Fraction of steps in which the error decreases.
    pub convergence: f64,
    /// Number of broken bounds (0 for every written demonstration).
    pub violations: usize,
}

impl From<&Metrics> for Annotations {
    fn from(m: &Metrics) -> Self {
        Self {
            cost: m.cost,
            final_error: m.final_error,
            effort: m.effort,
            smoothness: m.smoothness,
            convergence: m.convergence,
            violations: m.violations.len(),
        }
    }
}

/// One demonstration, in the prompt/completion layout that TRL's SFTTrainer reads.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Record {
    pub id: String,
    pub system: String,
    pub initial_state: Vec<f64>,
    pub target: Vec<f64>,
    pub strategy: Strategy,
    pub variant: Variant,
    /// The controller's numbers: gains, weight scales.
    pub strategy_params: BTreeMap<String, f64>,
    /// System prompt and user prompt, joined by a blank line.
    pub prompt: String,
    /// Reasoning and controls in their tags.
    pub completion: String,
    pub system_prompt: String,
    pub user_prompt: String,
    /// The demonstrated controls as written (3 decimals), one row per step.
    pub controls: Vec<Vec<f64>>,
    /// The optimal expert's controls from the same start, one row per step.
    pub expert_controls: Vec<Vec<f64>>,
    /// Metrics of the demonstrated controls.
    pub annotations: Annotations,
    /// Metrics of the optimal expert.
    pub expert: Annotations,
    /// Metrics of zero control (the bottom of the R_lqr scale).
    pub zero_control: Annotations,
    pub reasoning_words: usize,
}

impl Record {
    /// The demonstrated controls, row-major N × m.
    pub fn controls_flat(&self) -> Vec<f64> {
        self.controls.concat()
    }

    /// The optimal expert's controls, row-major N × m.
    pub fn expert_controls_flat(&self) -> Vec<f64> {
        self.expert_controls.concat()
    }

    /// The reward reference of this start, without solving the expert again.
    pub fn reference(&self) -> Reference {
        Reference {
            target: self.target.clone(),
            expert_cost: self.expert.cost,
            expert_final_error: self.expert.final_error,
            zero_cost: self.zero_control.cost,
            zero_final_error: self.zero_control.final_error,
        }
    }
}

/// How to generate a dataset.
#[derive(Debug, Clone, PartialEq)]
pub struct GenerateOptions {
    pub samples: usize,
    pub seed: u64,
    /// Fraction of records in the training split (0.9: 1800 of 2000).
    pub train_fraction: f64,
    /// Draw a progress bar on stderr.
    pub progress: bool,
}

impl Default for GenerateOptions {
    fn default() -> Self {
        Self {
            samples: 2000,
            seed: 0,
            train_fraction: 0.9,
            progress: false,
        }
    }
}

/// A generated dataset: the two splits.
#[derive(Debug, Clone, PartialEq)]
pub struct Dataset {
    pub train: Vec<Record>,
    pub eval: Vec<Record>,
}

/// Draws per record before giving up (an expert that fails, a start it cannot keep in bounds).
const MAX_ATTEMPTS: usize = 40;

/// SplitMix64 finaliser (Steele, Lea & Flood 2014): decorrelates the seeds of adjacent records.
fn splitmix64(mut z: u64) -> u64 {
    z = z.wrapping_add(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The RNG of record `index` under `seed` (the strategy plan uses index `u64::MAX`).
pub fn record_rng(seed: u64, index: u64) -> Xoshiro256PlusPlus {
    Xoshiro256PlusPlus::seed_from_u64(splitmix64(seed) ^ splitmix64(index.wrapping_add(1)))
}

fn rows(controls: &[f64], m: usize) -> Vec<Vec<f64>> {
    controls.chunks(m.max(1)).map(|c| c.to_vec()).collect()
}

/// Generates and verifies record `index` of the given strategy.
pub fn generate_record(
    task: &Task,
    seed: u64,
    index: usize,
    strategy: Strategy,
) -> Result<Record, TaskError> {
    let sys = task.system();
    let sim = Simulator::default();
    let weights = CostWeights::for_system(sys);
    let mut rng = record_rng(seed, index as u64);
    let mut why = String::from("no attempt made");
    // An expert with an objective of its own (a file's `maximize r`) pushes the state as far
    // as the bounds let it, so from most starts near a bound it breaks one (orbit raising from
    // r = 1.9 passes r = 2): its recovery starts move halfway back towards the initial
    // distribution after each such failure, to the nearest start it recovers from. Every
    // other expert keeps the boundary starts as drawn.
    let pulls_back = sys.expert_objective().is_some();
    let mut reach = 1.0;
    for _ in 0..MAX_ATTEMPTS {
        let s0 = if strategy == Strategy::Recovery {
            strategy::sample_boundary_state_within(sys, &mut rng, reach)
        } else {
            strategy::sample_initial_state(sys, &mut rng)
        };
        let optimal = match strategy::expert(sys, &s0) {
            Ok(s) => s,
            Err(e) => {
                why = e.to_string();
                continue;
            }
        };
        if !optimal.metrics.violations.is_empty() {
            why = format!("the expert breaks a bound from {s0:?}");
            if pulls_back {
                reach *= 0.5;
            }
            continue;
        }
        let plan = match strategy::demonstrate(sys, &s0, strategy, &optimal, &mut rng) {
            Ok(p) => p,
            Err(e) => {
                why = e.to_string();
                continue;
            }
        };
        let target = optimal.target.clone();
        // Verification: the written (rounded) controls are what gets simulated and annotated.
        let written = written_controls(sys, &plan.controls);
        let traj = match sim.rollout(sys, &s0, &written) {
            Ok(t) => t,
            Err(e) => {
                why = e.to_string();
                continue;
            }
        };
        let metrics = evaluate(sys, &traj, &target, &weights);
        if !metrics.violations.is_empty() {
            why = format!("the {} demonstration breaks a bound", plan.variant.name());
            continue;
        }
        let zero = sim
            .rollout(sys, &s0, &zero_control(sys))
            .map_err(|e| TaskError::Simulation(e.to_string()))?;
        let zero_metrics = evaluate(sys, &zero, &target, &weights);
        let ctx = Context {
            sys,
            s0: &s0,
            target: &target,
            strategy,
            variant: plan.variant,
            params: &plan.params,
            trajectory: &traj,
            metrics: &metrics,
            zero: &zero_metrics,
            expert: &optimal.metrics,
        };
        let text = reasoning::synthesize(&ctx, &mut rng);
        let words = word_count(&text);
        let prompt = task.prompt_with_target(&s0, &target)?;
        let completion = format_response(sys, &text, &written);
        let decoded = decode(sys, &completion);
        let round_trip = decoded.defects.is_empty()
            && decoded
                .controls
                .iter()
                .zip(&written)
                .all(|(a, b)| (a - b).abs() < 1e-9);
        if !round_trip || !(MIN_WORDS..=MAX_WORDS).contains(&words) {
            why =
                format!("the completion does not verify (round trip {round_trip}, {words} words)");
            continue;
        }
        let m = sys.control_dim();
        return Ok(Record {
            id: format!("{}-{index:05}", sys.name()),
            system: sys.name().to_string(),
            initial_state: s0,
            target,
            strategy,
            variant: plan.variant,
            strategy_params: plan.params.into_iter().collect(),
            prompt: prompt.text(),
            completion,
            system_prompt: prompt.system,
            user_prompt: prompt.user,
            controls: rows(&written, m),
            expert_controls: rows(&optimal.controls, m),
            annotations: Annotations::from(&metrics),
            expert: Annotations::from(&optimal.metrics),
            zero_control: Annotations::from(&zero_metrics),
            reasoning_words: words,
        });
    }
    Err(TaskError::NoDemonstration {
        index,
        attempts: MAX_ATTEMPTS,
        why,
    })
}

impl Task {
    /// Generates the demonstration dataset (all cores).
    pub fn generate(&self, opts: &GenerateOptions) -> Result<Dataset, TaskError> {
        generate(self, opts)
    }
}

/// Generates `opts.samples` records on all cores and splits them.
pub fn generate(task: &Task, opts: &GenerateOptions) -> Result<Dataset, TaskError> {
    let mut plan_rng = record_rng(opts.seed, u64::MAX);
    let plan = strategy::plan(opts.samples, &mut plan_rng);
    let bar = if opts.progress {
        let bar = ProgressBar::new(opts.samples as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{msg} [{elapsed_precise}] {wide_bar} {pos}/{len} records (eta {eta})",
        ) {
            bar.set_style(style);
        }
        bar.set_message(task.system().name());
        bar
    } else {
        ProgressBar::hidden()
    };
    let failed = AtomicBool::new(false);
    let results: Vec<Result<Record, TaskError>> = plan
        .par_iter()
        .enumerate()
        .map(|(i, &s)| {
            if failed.load(Ordering::Relaxed) {
                return Err(TaskError::NoDemonstration {
                    index: i,
                    attempts: 0,
                    why: "stopped after an earlier record failed".into(),
                });
            }
            let r = generate_record(task, opts.seed, i, s);
            if r.is_err() {
                failed.store(true, Ordering::Relaxed);
            }
            bar.inc(1);
            r
        })
        .collect();
    bar.finish_and_clear();
    // Report the first record that really failed, not one stopped because of it.
    let mut records = Vec::with_capacity(results.len());
    let mut first_err = None;
    for r in results {
        match r {
            Ok(rec) => records.push(rec),
            Err(e @ TaskError::NoDemonstration { attempts: 0, .. }) => {
                first_err.get_or_insert(e);
            }
            Err(e) => return Err(e),
        }
    }
    if let Some(e) = first_err {
        return Err(e);
    }
    let n_train = ((opts.samples as f64) * opts.train_fraction).round() as usize;
    let eval = records.split_off(n_train.min(records.len()));
    Ok(Dataset {
        train: records,
        eval,
    })
}

/// Writes records as JSON lines.
pub fn write_jsonl(path: &Path, records: &[Record]) -> Result<(), TaskError> {
    let io = |e: std::io::Error| TaskError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    };
    let mut out = Vec::new();
    for r in records {
        serde_json::to_writer(&mut out, r).map_err(|e| io(e.into()))?;
        out.push(b'\n');
    }
    // Whole or not at all: a kill mid-write keeps the old file, and two writers to the same
    // directory each rename a complete file of their own into place.
    crate::atomic::write_atomic(path, &out).map_err(io)
}

/// The train split of a dataset directory.
pub const TRAIN_FILE: &str = "train.jsonl";
/// The eval split of a dataset directory.
pub const EVAL_FILE: &str = "eval.jsonl";

/// Writes `train.jsonl` and `eval.jsonl` into `dir` (created if missing).
pub fn write_dataset(dir: &Path, data: &Dataset) -> Result<(), TaskError> {
    std::fs::create_dir_all(dir).map_err(|e| TaskError::Io {
        path: dir.display().to_string(),
        why: e.to_string(),
    })?;
    write_jsonl(&dir.join(TRAIN_FILE), &data.train)?;
    write_jsonl(&dir.join(EVAL_FILE), &data.eval)
}

/// Reads records from a JSON-lines file; blank lines are skipped, a bad line is an error that
/// names the file and line.
pub fn read_jsonl(path: &Path) -> Result<Vec<Record>, TaskError> {
    let file = std::fs::File::open(path).map_err(|e| TaskError::Io {
        path: path.display().to_string(),
        why: e.to_string(),
    })?;
    let mut out = Vec::new();
    for (i, line) in std::io::BufReader::new(file).lines().enumerate() {
        let line = line.map_err(|e| TaskError::Io {
            path: path.display().to_string(),
            why: e.to_string(),
        })?;
        if line.trim().is_empty() {
            continue;
        }
        let rec = serde_json::from_str(&line).map_err(|e| TaskError::Record {
            path: path.display().to_string(),
            line: i + 1,
            why: e.to_string(),
        })?;
        out.push(rec);
    }
    Ok(out)
}
