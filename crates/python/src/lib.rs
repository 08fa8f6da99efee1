//! `llmctrl._native`: the Rust side of the `llmctrl` Python package.
//!
//! Thin on purpose (STYLE.md, "pydantic-core, polars"): each function reads its Python
//! arguments, releases the GIL, calls the same crate functions as the `llmctrl` command
//! (`control`, `tasks`, `eval`) and returns what the command's `--json` prints, as plain
//! dicts and lists. Every rule (what a state is, how an answer is decoded and scored) lives in
//! those crates. Every fault, a panic included, is a `ValueError` with the command's message.
//!
//! Long because it is the whole native module: each `#[pyfunction]` is a few lines of
//! argument reading around one crate call, sharing the GIL-release and fault helpers above them.

mod convert;

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::Path;

use llmctrl_control::cost::{evaluate as trajectory_metrics, CostWeights, Metrics};
use llmctrl_control::experts::{self, Solution};
use llmctrl_control::rollout::{Simulator, Trajectory};
use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, SystemKind, NAMES};
use llmctrl_eval::{openrlhf, rewards, CompletionSet, Controller, EvalOptions};
use llmctrl_tasks::input::{self, InputError};
use llmctrl_tasks::{GenerateOptions, Record, Task};
use pyo3::prelude::*;
use rayon::prelude::*;
use serde_json::{json, Value};

use convert::{
    controls_arg, float_arg, from_py, int_arg, items, state_arg, str_list, system_arg, to_py,
    value_error, ControlsArg, StateArg,
};

/// What a call reports when it fails: the message of its `ValueError`.
type Fault = String;

fn fault(e: impl std::fmt::Display) -> Fault {
    e.to_string()
}

/// Runs `f` with the GIL released, so that other Python threads go on while Rust works; a
/// panic in `f` (a bug) becomes a `ValueError` that says so instead of ending the
/// interpreter or surfacing as PyO3's `PanicException`.
fn detached<T, F>(py: Python<'_>, f: F) -> PyResult<T>
where
    T: Send,
    F: FnOnce() -> Result<T, Fault> + Send,
{
    py.detach(move || match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(payload) => {
            let why = payload
                .downcast_ref::<String>()
                .cloned()
                .or_else(|| payload.downcast_ref::<&str>().map(|s| s.to_string()))
                .unwrap_or_else(|| "no message".into());
            Err(format!(
                "internal error in llmctrl (please report it): {why}"
            ))
        }
    })
    .map_err(value_error)
}

/// Runs `f` on `threads` worker threads (all cores when `None`).
fn on_threads<T: Send>(
    threads: Option<usize>,
    f: impl FnOnce() -> Result<T, Fault> + Send,
) -> Result<T, Fault> {
    match threads {
        None => f(),
        Some(n) => rayon::ThreadPoolBuilder::new()
            .num_threads(n)
            .build()
            .map_err(|e| format!("threads: cannot start {n} worker threads: {e}"))?
            .install(f),
    }
}

/// The `threads` argument: `None` (all cores) or a count ≥ 1.
fn threads_arg(obj: Option<&Bound<'_, PyAny>>) -> PyResult<Option<usize>> {
    match obj {
        None => Ok(None),
        Some(o) if o.is_none() => Ok(None),
        Some(o) => {
            let n = int_arg(o, "threads")?;
            if !(1..=4096).contains(&n) {
                return Err(value_error(format!(
                    "threads: {n} is not a thread count (expected 1 to 4096, or None for all cores)"
                )));
            }
            Ok(Some(n as usize))
        }
    }
}

fn load(value: &str) -> Result<input::LoadedSystem, Fault> {
    input::load_system(value).map_err(fault)
}

/// The state a [`StateArg`] gives, checked against `sys` as the CLI's `--state` is.
fn state_of(sys: &dyn System, arg: &StateArg) -> Result<Vec<f64>, InputError> {
    arg.resolve(sys)
}

/// What `llmctrl simulate --json` and `llmctrl expert --json` print.
fn outcome(
    sys: &dyn System,
    traj: &Trajectory,
    target: &[f64],
    metrics: &Metrics,
    expert: Option<&Solution>,
) -> Value {
    llmctrl_eval::outcome::outcome_json(sys, traj, target, metrics, expert)
}

/// One row of `llmctrl systems --json`.
fn describe(s: &dyn System) -> Value {
    let mut row = json!({
        "name": s.name(),
        "description": s.description(),
        "states": s.states(),
        "controls": s.controls(),
        "parameters": s.parameters().into_iter().collect::<std::collections::BTreeMap<_, _>>(),
        "horizon_s": s.horizon_s(),
        "steps": s.steps(),
    });
    if let (Some(f), Some(obj)) = (SystemKind::of(s).file(), row.as_object_mut()) {
        let dynamics: serde_json::Map<String, Value> = f
            .dynamics_text()
            .iter()
            .map(|(k, v)| (k.clone(), json!(v)))
            .collect();
        obj.insert("file".into(), json!(f.path()));
        obj.insert("dynamics".into(), Value::Object(dynamics));
        obj.insert(
            "target".into(),
            json!(llmctrl_control::experts::target(
                s,
                &vec![0.0; s.state_dim()]
            )),
        );
        obj.insert(
            "initial".into(),
            json!(f
                .initial_box()
                .iter()
                .map(|b| [b.lo, b.hi])
                .collect::<Vec<_>>()),
        );
    }
    row
}

/// The systems, as `llmctrl systems --json` lists them: every built-in, or the named ones
/// (built-in names or system files, loaded and checked).
#[pyfunction]
#[pyo3(signature = (names=None))]
fn systems(py: Python<'_>, names: Option<&Bound<'_, PyAny>>) -> PyResult<Py<PyAny>> {
    let names: Option<Vec<String>> = match names {
        None => None,
        Some(n) if n.is_none() => None,
        Some(n) => Some(
            items(n, "names")?
                .iter()
                .map(system_arg)
                .collect::<PyResult<_>>()?,
        ),
    };
    let out = detached(py, move || {
        let all: Vec<Box<dyn System>> = match names {
            None => NAMES.iter().filter_map(|n| by_name(n)).collect(),
            Some(names) => names
                .iter()
                .map(|n| load(n).map(|l| l.sys))
                .collect::<Result<_, _>>()?,
        };
        Ok(Value::Array(
            all.iter().map(|s| describe(s.as_ref())).collect(),
        ))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// Simulates `controls` (N numbers, or N vectors) from `state` with the one integrator, as
/// `llmctrl simulate --json`: controls, states, times, target, cost, final error, effort,
/// smoothness, convergence and violations.
#[pyfunction]
fn simulate(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    state: &Bound<'_, PyAny>,
    controls: &Bound<'_, PyAny>,
) -> PyResult<Py<PyAny>> {
    let (system, state, controls) = (
        system_arg(system)?,
        state_arg(state)?,
        controls_arg(controls)?,
    );
    let out = detached(py, move || {
        let loaded = load(&system)?;
        let sys = loaded.sys.as_ref();
        let s0 = state_of(sys, &state).map_err(fault)?;
        let u = match &controls {
            ControlsArg::Json(text) => input::parse_controls(sys, text, "controls"),
            ControlsArg::Items(items) => input::controls_from_items(sys, items, "controls"),
        }
        .map_err(fault)?;
        let traj = Simulator::default().rollout(sys, &s0, &u).map_err(fault)?;
        let target = llmctrl_control::experts::target(sys, &s0);
        let metrics = trajectory_metrics(sys, &traj, &target, &CostWeights::for_system(sys));
        Ok(outcome(sys, &traj, &target, &metrics, None))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// Solves the optimal-control problem from `state` (`method`: `lqr`, `sqp` or `pmp`; the
/// system's expert by default), as `llmctrl expert --json`.
#[pyfunction]
#[pyo3(signature = (system, state, method=None))]
fn expert(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    state: &Bound<'_, PyAny>,
    method: Option<String>,
) -> PyResult<Py<PyAny>> {
    let (system, state) = (system_arg(system)?, state_arg(state)?);
    let out = detached(py, move || {
        let loaded = load(&system)?;
        let sys = loaded.sys.as_ref();
        let s0 = state_of(sys, &state).map_err(fault)?;
        let method = method
            .as_deref()
            .map(input::parse_method)
            .transpose()
            .map_err(fault)?;
        let sol = experts::solve(sys, &s0, method, &CostWeights::for_system(sys)).map_err(fault)?;
        Ok(outcome(
            sys,
            &sol.trajectory,
            &sol.target,
            &sol.metrics,
            Some(&sol),
        ))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// The prompt the model sees for `state`: `system` and `user` (the two chat turns), `text`
/// (the plain prompt, `system + "\n\n" + user`, as a dataset record's `prompt`) and `target`.
#[pyfunction]
fn prompt(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    state: &Bound<'_, PyAny>,
) -> PyResult<Py<PyAny>> {
    let (system, state) = (system_arg(system)?, state_arg(state)?);
    let out = detached(py, move || {
        let task = Task::from_system(load(&system)?.sys);
        let s0 = state_of(task.system(), &state).map_err(fault)?;
        // Orbit raising's target is the circular orbit the expert reaches: one solve.
        let target = llmctrl_control::experts::target(task.system(), &s0);
        let p = task.prompt_with_target(&s0, &target).map_err(fault)?;
        Ok(json!({
            "system": p.system,
            "user": p.user,
            "text": p.text(),
            "target": target,
        }))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// Decodes a model's answer, as `llmctrl parse --json`: `controls` (one row per step),
/// `defects`, `fallback`, `format_ok`, `format_penalty`.
#[pyfunction]
fn parse(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    text: &Bound<'_, PyAny>,
) -> PyResult<Py<PyAny>> {
    let system = system_arg(system)?;
    let text: String = text
        .extract()
        .map_err(|_| value_error("text: expected the model's answer as a string"))?;
    let out = detached(py, move || {
        let task = Task::from_system(load(&system)?.sys);
        let d = task.decode(&text);
        Ok(json!({
            "controls": llmctrl_eval::outcome::rows(&d.controls, task.system().control_dim()),
            "defects": d.defects,
            "fallback": d.fallback,
            "format_ok": d.format_ok(),
            "format_penalty": d.format_penalty(),
        }))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// The states of a batch, one per row; a fault names the row.
fn batch_states(sys: &dyn System, states: &[StateArg]) -> Result<Vec<Vec<f64>>, Fault> {
    states
        .iter()
        .enumerate()
        .map(|(i, s)| state_of(sys, s).map_err(|e| format!("states[{i}]: {e}")))
        .collect()
}

/// The reward of every completion from its own state, as `llmctrl reward --json` gives for
/// one (`llmctrl_eval::rewards`, which `llmctrl serve-reward` calls too).
fn reward_batch(
    task: &Task,
    states: &[Vec<f64>],
    texts: &[String],
    progress: f64,
) -> Result<Vec<Value>, Fault> {
    let scored = rewards::score_batch(task, states, texts, progress)
        .map_err(|e| format!("states[{}]: {}", e.row, e.message))?;
    Ok(scored.iter().map(rewards::Scored::to_json).collect())
}

/// Scores `completions[i]` from `states[i]` at GRPO `progress` ∈ [0, 1] (the curriculum's
/// weights): one dict per completion, as `llmctrl reward --json`. Runs on all cores, or on
/// `threads` workers, with the GIL released.
#[pyfunction]
#[pyo3(signature = (system, states, completions, progress=None, threads=None))]
fn reward(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    states: &Bound<'_, PyAny>,
    completions: &Bound<'_, PyAny>,
    progress: Option<&Bound<'_, PyAny>>,
    threads: Option<&Bound<'_, PyAny>>,
) -> PyResult<Py<PyAny>> {
    let system = system_arg(system)?;
    let progress = match progress {
        Some(p) if !p.is_none() => float_arg(p, "--progress")?,
        _ => 0.0,
    };
    let states: Vec<StateArg> = items(states, "states")?
        .iter()
        .enumerate()
        .map(|(i, s)| {
            state_arg(s).map_err(|e| value_error(format!("states[{i}]: {}", e.value(py))))
        })
        .collect::<PyResult<_>>()?;
    let texts = str_list(completions, "completions")?;
    let threads = threads_arg(threads)?;
    if states.len() != texts.len() {
        return Err(value_error(format!(
            "states and completions differ in length: {} states, {} completions (give each completion its own state)",
            states.len(),
            texts.len()
        )));
    }
    let out = detached(py, move || {
        input::check_progress(progress).map_err(fault)?;
        let task = Task::from_system(load(&system)?.sys);
        let s0 = batch_states(task.system(), &states)?;
        on_threads(threads, || reward_batch(&task, &s0, &texts, progress))
    })?;
    Ok(to_py(py, &Value::Array(out))?.unbind())
}

/// OpenRLHF's `reward_func(queries, prompts, labels)` (`llmctrl.openrlhf`): each row's system
/// and start come from its label, a bare start's system is `system` (`$LLMCTRL_SYSTEM`), and
/// the answer is the query without its prompt, all read by `llmctrl_eval::openrlhf` as
/// `llmctrl serve-reward` reads them. Returns `{"rewards", "scores", "extra_logs"}` with one
/// number per row in every list.
#[pyfunction]
#[pyo3(signature = (queries, prompts, labels, system=None, progress=None, threads=None))]
fn openrlhf_reward(
    py: Python<'_>,
    queries: &Bound<'_, PyAny>,
    prompts: &Bound<'_, PyAny>,
    labels: &Bound<'_, PyAny>,
    system: Option<String>,
    progress: Option<&Bound<'_, PyAny>>,
    threads: Option<&Bound<'_, PyAny>>,
) -> PyResult<Py<PyAny>> {
    let queries = str_list(queries, "queries")?;
    // A prompt that is no text (None) leaves its query whole.
    let prompts: Vec<Option<String>> = items(prompts, "prompts")?
        .iter()
        .map(|p| p.extract::<String>().ok())
        .collect();
    let labels: Vec<Value> = items(labels, "labels")?
        .iter()
        .enumerate()
        .map(|(i, l)| from_py(l, &format!("labels[{i}]")))
        .collect::<PyResult<_>>()?;
    let progress = match progress {
        Some(p) if !p.is_none() => float_arg(p, "--progress")?,
        _ => 1.0,
    };
    let threads = threads_arg(threads)?;
    let out = detached(py, move || {
        input::check_progress(progress).map_err(fault)?;
        let defaults = openrlhf::Defaults {
            system: system.as_deref().filter(|s| !s.trim().is_empty()),
            source: "$LLMCTRL_SYSTEM",
        };
        let rows = openrlhf::read_rows(&queries, &prompts, &labels, defaults)?;
        let mut tasks: HashMap<String, Task> = HashMap::new();
        for (i, row) in rows.iter().enumerate() {
            if !tasks.contains_key(&row.system) {
                let sys = load(&row.system)
                    .map_err(|e| format!("labels[{i}]: {e}"))?
                    .sys;
                tasks.insert(row.system.clone(), Task::from_system(sys));
            }
        }
        let task_of = |name: &str| {
            tasks
                .get(name)
                .ok_or_else(|| format!("no system '{name}' was loaded"))
        };
        let scored = on_threads(threads, || openrlhf::score_rows(&rows, &task_of, progress))?;
        Ok(openrlhf::reply(&scored))
    })?;
    Ok(to_py(py, &out)?.unbind())
}

/// The demonstration dataset of `llmctrl data --samples SAMPLES --seed SEED`: `{"train":
/// [...], "eval": [...]}`, each record a dict ready for `datasets.Dataset.from_list`. With
/// `out`, also writes `out/train.jsonl` and `out/eval.jsonl` byte for byte as `data` does.
#[pyfunction]
#[pyo3(signature = (system, samples=None, seed=None, out=None))]
fn dataset(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    samples: Option<&Bound<'_, PyAny>>,
    seed: Option<&Bound<'_, PyAny>>,
    out: Option<&Bound<'_, PyAny>>,
) -> PyResult<Py<PyAny>> {
    let system = system_arg(system)?;
    let samples = samples
        .filter(|s| !s.is_none())
        .map(|s| int_arg(s, "--samples"))
        .transpose()?
        .unwrap_or(2000);
    let seed = match seed.filter(|s| !s.is_none()) {
        None => 0,
        Some(s) => {
            let v = int_arg(s, "--seed")?;
            u64::try_from(v).map_err(|_| {
                value_error(format!(
                    "--seed: {v} is not a seed (expected 0 to 2^64 - 1)"
                ))
            })?
        }
    };
    let out = out.filter(|o| !o.is_none()).map(system_arg).transpose()?;
    let data = detached(py, move || {
        let samples = input::check_samples(samples).map_err(fault)?;
        let task = Task::from_system(load(&system)?.sys);
        let opts = GenerateOptions {
            samples,
            seed,
            progress: false,
            ..GenerateOptions::default()
        };
        let data = task.generate(&opts).map_err(fault)?;
        if let Some(dir) = &out {
            let dir = Path::new(dir);
            if dir.exists() && !dir.is_dir() {
                return Err(format!(
                    "out: {} is a file; a dataset is a directory (train.jsonl and eval.jsonl)",
                    dir.display()
                ));
            }
            llmctrl_tasks::dataset::write_dataset(dir, &data).map_err(fault)?;
        }
        let split = |records: &[Record]| {
            records
                .iter()
                .map(serde_json::to_value)
                .collect::<Result<Vec<_>, _>>()
                .map(Value::Array)
                .map_err(fault)
        };
        Ok(json!({ "train": split(&data.train)?, "eval": split(&data.eval)? }))
    })?;
    Ok(to_py(py, &data)?.unbind())
}

/// The completions of `records`, as `llmctrl eval --completions FILE` reads them.
///
/// Built through [`CompletionSet::read`], the one constructor every version of the eval
/// crate keeps, so that the set is exactly what the command reads from a file.
fn completion_set(
    name: &str,
    records: &[Record],
    texts: &[String],
) -> Result<CompletionSet, Fault> {
    static CALLS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let n = CALLS.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let path = std::env::temp_dir().join(format!(
        "llmctrl-completions-{}-{n}.jsonl",
        std::process::id()
    ));
    let mut lines = String::new();
    for (rec, text) in records.iter().zip(texts) {
        lines.push_str(&json!({ "record_id": rec.id, "completion": text }).to_string());
        lines.push('\n');
    }
    let written = std::fs::write(&path, lines)
        .map_err(|e| format!("writing {}: {e}", path.display()))
        .and_then(|()| CompletionSet::read(name, &path).map_err(fault));
    let _ = std::fs::remove_file(&path);
    written
}

/// One eval start as given: a state, or a whole record (a dict from [`dataset`] or a line
/// of `eval.jsonl`).
enum Start {
    State(StateArg),
    Record(Box<Record>),
}

/// Evaluates `completions[i]` answered from `states[i]` with the metrics and summary of
/// `llmctrl eval --completions`: `{"summary": {...}, "per_state": [...]}`, with the expert
/// and zero control beside them. A state is a list of numbers (its record, the expert's
/// plan and the prompt are made here) or a record dict (its expert controls are used, as
/// `eval` uses them). With `out`, also writes `summary.json` and `per_state.jsonl` there, for
/// `llmctrl report`.
#[pyfunction]
#[pyo3(signature = (system, states, completions, name="completions".to_string(), source=None, out=None, threads=None))]
#[allow(clippy::too_many_arguments)]
fn evaluate(
    py: Python<'_>,
    system: &Bound<'_, PyAny>,
    states: &Bound<'_, PyAny>,
    completions: &Bound<'_, PyAny>,
    name: String,
    source: Option<String>,
    out: Option<&Bound<'_, PyAny>>,
    threads: Option<&Bound<'_, PyAny>>,
) -> PyResult<Py<PyAny>> {
    let system = system_arg(system)?;
    let mut starts = Vec::new();
    for (i, s) in items(states, "states")?.iter().enumerate() {
        let what = format!("states[{i}]");
        starts.push(if s.is_instance_of::<pyo3::types::PyDict>() {
            let v = from_py(s, &what)?;
            let rec: Record = serde_json::from_value(v)
                .map_err(|e| value_error(format!("{what}: not a dataset record ({e})")))?;
            Start::Record(Box::new(rec))
        } else {
            Start::State(state_arg(s).map_err(|e| value_error(format!("{what}: {}", e.value(py))))?)
        });
    }
    let texts = str_list(completions, "completions")?;
    let out = out.filter(|o| !o.is_none()).map(system_arg).transpose()?;
    let threads = threads_arg(threads)?;
    if starts.len() != texts.len() {
        return Err(value_error(format!(
            "states and completions differ in length: {} states, {} completions",
            starts.len(),
            texts.len()
        )));
    }
    if starts.is_empty() {
        return Err(value_error("states: no states to evaluate"));
    }
    let source = source.unwrap_or_else(|| "llmctrl.evaluate".into());
    let result = detached(py, move || {
        let loaded = load(&system)?;
        let sys = loaded.sys.as_ref();
        on_threads(threads, || {
            let records: Vec<Record> = starts
                .par_iter()
                .enumerate()
                .map(|(i, start)| match start {
                    Start::Record(r) => Ok((**r).clone()),
                    Start::State(arg) => {
                        let s0 = state_of(sys, arg).map_err(|e| format!("states[{i}]: {e}"))?;
                        llmctrl_eval::starts::record_for_state(sys, i, &s0)
                            .map_err(|e| format!("states[{i}]: {e}"))
                    }
                })
                .collect::<Result<_, _>>()?;
            let mut seen = std::collections::HashSet::with_capacity(records.len());
            for (i, rec) in records.iter().enumerate() {
                if !seen.insert(rec.id.as_str()) {
                    return Err(format!(
                        "states[{i}]: record {} appears twice (each record is answered once)",
                        rec.id
                    ));
                }
            }
            let mut set = completion_set(&name, &records, &texts)?;
            set.source = source.clone();
            let controllers = [
                Controller::Expert,
                Controller::Zero,
                Controller::Completions(Box::new(set)),
            ];
            let eval = llmctrl_eval::evaluate(sys, &records, &controllers, &EvalOptions::default())
                .map_err(fault)?;
            if let Some(dir) = &out {
                llmctrl_eval::write(&eval, Path::new(dir)).map_err(fault)?;
                if let Some(file) = &loaded.file {
                    // As `llmctrl eval` does: the report rebuilds the system from this copy.
                    let copy = Path::new(dir).join(llmctrl_eval::output::SYSTEM_FILE);
                    llmctrl_eval::output::write_atomic(&copy, file.text.as_bytes())
                        .map_err(fault)?;
                }
            }
            let per_state = eval
                .results
                .iter()
                .map(serde_json::to_value)
                .collect::<Result<Vec<_>, _>>()
                .map_err(fault)?;
            Ok(json!({
                "summary": serde_json::to_value(&eval.summary).map_err(fault)?,
                "per_state": per_state,
            }))
        })
    })?;
    Ok(to_py(py, &result)?.unbind())
}

/// The Rust core of the `llmctrl` package (import `llmctrl`, not this module).
#[pymodule]
fn _native(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    m.add_function(wrap_pyfunction!(systems, m)?)?;
    m.add_function(wrap_pyfunction!(simulate, m)?)?;
    m.add_function(wrap_pyfunction!(expert, m)?)?;
    m.add_function(wrap_pyfunction!(prompt, m)?)?;
    m.add_function(wrap_pyfunction!(parse, m)?)?;
    m.add_function(wrap_pyfunction!(reward, m)?)?;
    m.add_function(wrap_pyfunction!(openrlhf_reward, m)?)?;
    m.add_function(wrap_pyfunction!(dataset, m)?)?;
    m.add_function(wrap_pyfunction!(evaluate, m)?)?;
    Ok(())
}
