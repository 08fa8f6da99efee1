//! The run report: `report/index.html` (self-contained, images by relative path) and
//! `report/README.md`, from a run directory `runs/<name>/{config.toml, eval/, logs/}`. The plots
//! are drawn into `report/plots/`. The results come first — per system the summary table, its
//! plots and sample answers, then the training curves — and the configuration last.

mod document;

use std::path::{Path, PathBuf};

use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, FileSystem};

use crate::controller::ControllerKind;
use crate::error::EvalError;
use crate::evaluate::Evaluation;
use crate::logs::{read_grpo, read_sft};
use crate::output::{read, write_atomic, SUMMARY_FILE, SYSTEM_FILE};
use crate::per_state::StateResult;
use crate::plots::{
    final_error_histogram, grpo_reward_curve, sft_loss_curve, trajectories, PlotFiles,
};
use crate::run_dir::RunDir;
use crate::summary::{ControllerSummary, Summary};

use document::Document;
pub(crate) use document::{esc, figure_html, figure_md, num, CSS};

/// Eval states whose trajectories are drawn.
pub const TRAJECTORY_SAMPLE: usize = 3;

/// Where a run keeps what the report reads.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RunLayout {
    pub run_dir: PathBuf,
    pub config: Option<PathBuf>,
    /// Directories holding `summary.json`: `eval/`, or `eval/<system>/` for a multi-system run.
    pub evals: Vec<PathBuf>,
    /// `logs/*sft*.jsonl` and `logs/<sub>/*sft*.jsonl`.
    pub sft_logs: Vec<PathBuf>,
    /// `logs/*grpo*.jsonl` and `logs/<sub>/*grpo*.jsonl`.
    pub grpo_logs: Vec<PathBuf>,
}

fn sorted_entries(dir: &Path) -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(dir)
        .map(|rd| rd.filter_map(|e| e.ok().map(|e| e.path())).collect())
        .unwrap_or_default();
    v.sort();
    v
}

/// Finds the evaluations, logs and config of a run directory.
pub fn discover(run_dir: &Path) -> RunLayout {
    let mut lay = RunLayout {
        run_dir: run_dir.to_path_buf(),
        ..Default::default()
    };
    let run = RunDir::new(run_dir);
    let cfg = run.config();
    lay.config = cfg.is_file().then_some(cfg);
    let eval = run.eval();
    if eval.join(SUMMARY_FILE).is_file() {
        lay.evals.push(eval.clone());
    }
    for sub in sorted_entries(&eval) {
        if sub.is_dir() && sub.join(SUMMARY_FILE).is_file() {
            lay.evals.push(sub);
        }
    }
    let logs = run.logs();
    let mut files = Vec::new();
    for p in sorted_entries(&logs) {
        if p.is_dir() {
            files.extend(sorted_entries(&p));
        } else {
            files.push(p);
        }
    }
    for f in files {
        let name = f
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        if !name.ends_with(".jsonl") {
            continue;
        }
        if name.contains("grpo") {
            lay.grpo_logs.push(f);
        } else if name.contains("sft") {
            lay.sft_logs.push(f);
        }
    }
    lay
}

/// A label for a log file: its stem, with the subdirectory for per-system logs.
fn log_label(run_dir: &Path, p: &Path) -> String {
    let logs = RunDir::new(run_dir).logs();
    let rel = p.strip_prefix(&logs).unwrap_or(p);
    rel.with_extension("")
        .to_string_lossy()
        .replace(['/', '\\'], "_")
}

/// One system's evaluation with the system it ran on.
pub struct SystemEval {
    pub system: Option<Box<dyn System>>,
    pub eval: Evaluation,
}

/// The controller whose answers the report shows: the last model row (GRPO in a full run),
/// not counting the rows behind the shield (the same answers).
pub fn featured_model(summary: &Summary) -> Option<&ControllerSummary> {
    summary
        .controllers
        .iter()
        .rev()
        .find(|c| c.kind == ControllerKind::Model && c.shield_rate.is_none())
}

/// Draws every plot a run has data for into `plots_dir`.
pub fn write_plots(
    lay: &RunLayout,
    evals: &[SystemEval],
    plots_dir: &Path,
) -> Result<Vec<PlotFiles>, EvalError> {
    let mut out = Vec::new();
    for p in &lay.grpo_logs {
        let log = read_grpo(p)?;
        if !log.is_empty() {
            let label = log_label(&lay.run_dir, p);
            out.push(grpo_reward_curve(&log, plots_dir, &label)?);
        }
    }
    for p in &lay.sft_logs {
        let log = read_sft(p)?;
        if !log.train.is_empty() || !log.eval.is_empty() {
            let label = log_label(&lay.run_dir, p);
            out.push(sft_loss_curve(&log, plots_dir, &label)?);
        }
    }
    for se in evals {
        let Some(sys) = &se.system else { continue };
        // Trajectories of every model row (the shielded rows are in the table only); zero
        // control when the run has no model.
        let mut rows: Vec<&str> = se
            .eval
            .summary
            .controllers
            .iter()
            .filter(|c| c.kind == ControllerKind::Model && c.shield_rate.is_none())
            .map(|c| c.name.as_str())
            .collect();
        if rows.is_empty() && se.eval.summary.controller("zero").is_some() {
            rows.push("zero");
        }
        if se.eval.summary.controller("expert").is_some() {
            for c in rows {
                out.extend(trajectories(
                    sys.as_ref(),
                    &se.eval,
                    c,
                    TRAJECTORY_SAMPLE,
                    plots_dir,
                )?);
            }
        }
        out.push(final_error_histogram(&se.eval, plots_dir)?);
    }
    Ok(out)
}

/// The files of a written report.
#[derive(Debug, Clone, PartialEq)]
pub struct ReportFiles {
    pub html: PathBuf,
    pub markdown: PathBuf,
    pub plots: Vec<PlotFiles>,
}

/// The system an evaluation ran on: a built-in by name, or the copy of its system file
/// ([`SYSTEM_FILE`]) beside the evaluation or in the run directory, when it has that name.
fn system_of(name: &str, eval_dir: &Path, run_dir: &Path) -> Option<Box<dyn System>> {
    by_name(name).or_else(|| {
        [eval_dir, run_dir].iter().find_map(|d| {
            let f = FileSystem::from_path(d.join(SYSTEM_FILE)).ok()?;
            (f.name() == name).then(|| Box::new(f) as Box<dyn System>)
        })
    })
}

/// Reads the run in `run_dir` and writes `report/index.html`, `report/README.md` and
/// `report/plots/`.
pub fn write_report(run_dir: &Path) -> Result<ReportFiles, EvalError> {
    let run = RunDir::new(run_dir);
    let lay = discover(run_dir);
    if lay.evals.is_empty() {
        return Err(EvalError::Missing(format!(
            "{}: no eval/summary.json (nor eval/<system>/summary.json); run `llmctrl eval --out {}` first",
            run_dir.display(),
            run.eval().display()
        )));
    }
    let evals = lay
        .evals
        .iter()
        .map(|d| {
            let eval = read(d)?;
            Ok(SystemEval {
                system: system_of(&eval.summary.system, d, run_dir),
                eval,
            })
        })
        .collect::<Result<Vec<_>, EvalError>>()?;
    let report_dir = run.report();
    let plots = write_plots(&lay, &evals, &run.plots())?;
    let config = match &lay.config {
        Some(p) => Some(std::fs::read_to_string(p).map_err(|e| EvalError::io(p, e))?),
        None => None,
    };
    let doc = Document {
        run_name: run_dir
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| run_dir.display().to_string()),
        config,
        evals: &evals,
        plots: &plots,
    };
    let html = report_dir.join("index.html");
    let markdown = report_dir.join("README.md");
    write_atomic(&html, doc.html().as_bytes())?;
    write_atomic(&markdown, doc.markdown().as_bytes())?;
    Ok(ReportFiles {
        html,
        markdown,
        plots,
    })
}

/// Three answers of `controller`: the best, the median and the worst final error.
pub fn sample_answers<'a>(
    eval: &'a Evaluation,
    controller: &str,
) -> Vec<(&'static str, &'a StateResult)> {
    let mut rows: Vec<&StateResult> = eval
        .of(controller)
        .into_iter()
        .filter(|r| r.answer.is_some())
        .collect();
    let err = |r: &StateResult| r.metrics.as_ref().map_or(f64::INFINITY, |m| m.final_error);
    rows.sort_by(|a, b| err(a).total_cmp(&err(b)));
    match rows.len() {
        0 => vec![],
        1 => vec![("only", rows[0])],
        2 => vec![("best", rows[0]), ("worst", rows[1])],
        n => vec![
            ("best", rows[0]),
            ("median", rows[n / 2]),
            ("worst", rows[n - 1]),
        ],
    }
}
