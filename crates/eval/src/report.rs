//! The run report: `report/index.html` (self-contained, images by relative path) and
//! `report/README.md`, from a run directory `runs/<name>/{config.toml, eval/, logs/}`. The plots
//! are drawn into `report/plots/`. The results come first — per system the summary table, its
//! plots and sample answers, then the training curves — and the configuration last.

use std::fmt::Write as _;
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
use crate::stats::Stats;
use crate::summary::{ControllerSummary, Summary};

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

pub(crate) fn esc(s: &str) -> String {
    s.replace('&', "&amp;")
        .replace('<', "&lt;")
        .replace('>', "&gt;")
        .replace('"', "&quot;")
}

pub(crate) fn num(x: f64) -> String {
    let a = x.abs();
    if x == 0.0 {
        "0".into()
    } else if !(1e-3..1e5).contains(&a) {
        format!("{x:.2e}")
    } else if a >= 100.0 {
        format!("{x:.1}")
    } else {
        format!("{x:.4}")
    }
}

fn pct(x: Option<f64>) -> String {
    x.map_or("–".into(), |v| format!("{:.1} %", 100.0 * v))
}

fn stat(s: &Option<Stats>, f: fn(&Stats) -> f64) -> String {
    s.as_ref().map_or("–".into(), |s| num(f(s)))
}

const COLUMNS: [&str; 16] = [
    "controller",
    "final error mean",
    "final error median",
    "final error p90",
    "J mean",
    "J/J* median",
    "J/J* mean",
    "J/J* p90",
    "constraints ok",
    "effort mean",
    "convergence mean",
    "format compliance",
    "parse success",
    "reasoning chars (mean)",
    "plan start error (mean)",
    "unfaithful",
];

fn row_cells(c: &ControllerSummary) -> Vec<String> {
    vec![
        c.name.clone(),
        stat(&c.final_error, |s| s.mean),
        stat(&c.final_error, |s| s.median),
        stat(&c.final_error, |s| s.p90),
        stat(&c.cost, |s| s.mean),
        stat(&c.cost_ratio, |s| s.median),
        stat(&c.cost_ratio, |s| s.mean),
        stat(&c.cost_ratio, |s| s.p90),
        pct(c.constraint_satisfaction),
        stat(&c.effort, |s| s.mean),
        stat(&c.convergence, |s| s.mean),
        pct(c.format_compliance),
        pct(c.parse_success),
        c.reasoning_chars
            .as_ref()
            .map_or("–".into(), |s| format!("{:.0}", s.mean)),
        stat(&c.plan_start_error, |s| s.mean),
        pct(c.unfaithful_rate),
    ]
}

fn controls_text(r: &StateResult) -> String {
    r.controls
        .iter()
        .map(|row| {
            let v: Vec<String> = row.iter().map(|a| format!("{a:.3}")).collect();
            if row.len() == 1 {
                v[0].clone()
            } else {
                format!("[{}]", v.join(", "))
            }
        })
        .collect::<Vec<_>>()
        .join(", ")
}

fn vec_text(v: &[f64]) -> String {
    let s: Vec<String> = v.iter().map(|x| format!("{x:.4}")).collect();
    format!("({})", s.join(", "))
}

/// What the simulation made of an answer, in one paragraph.
fn outcome_text(r: &StateResult) -> String {
    let mut s = String::new();
    match (&r.metrics, &r.final_state) {
        (Some(m), Some(f)) => {
            let _ = write!(
                s,
                "From s0 = {} the controls reach s_N = {} (target {}): final error {}, J = {}",
                vec_text(&r.initial_state),
                vec_text(f),
                vec_text(&r.target),
                num(m.final_error),
                num(m.cost)
            );
            if let (Some(je), Some(q)) = (r.expert_cost, r.cost_ratio) {
                let _ = write!(
                    s,
                    " against the expert's J* = {} (J/J* = {})",
                    num(je),
                    num(q)
                );
            }
            if m.constraints_satisfied {
                s.push_str("; every bound holds.");
            } else {
                let _ = write!(
                    s,
                    "; {} bound violation(s), the largest {} outside.",
                    m.violations,
                    num(m.max_violation)
                );
            }
        }
        _ => {
            let _ = write!(
                s,
                "The simulation failed: {}.",
                r.simulation_error.as_deref().unwrap_or("unknown reason")
            );
        }
    }
    if let Some(a) = &r.answer {
        if a.fallback {
            s.push_str(" The decoder found no controls and zero control was simulated.");
        }
        if !a.defects.is_empty() {
            let d: Vec<String> = a.defects.iter().take(6).map(|d| d.to_string()).collect();
            let _ = write!(
                s,
                " Decoder: {}{}.",
                d.join("; "),
                if a.defects.len() > 6 { "; …" } else { "" }
            );
        }
    }
    s
}

struct Document<'a> {
    run_name: String,
    config: Option<String>,
    evals: &'a [SystemEval],
    plots: &'a [PlotFiles],
}

fn plot_rel(p: &Path) -> String {
    format!(
        "plots/{}",
        p.file_name()
            .map(|n| n.to_string_lossy())
            .unwrap_or_default()
    )
}

pub(crate) const CSS: &str = "body{font-family:-apple-system,'Segoe UI',Helvetica,Arial,sans-serif;margin:2em auto;max-width:1200px;padding:0 1em;color:#222}\
table{border-collapse:collapse;margin:1em 0;font-size:14px}th,td{border:1px solid #ccc;padding:4px 8px;text-align:right}\
th{background:#f0f3f7}td:first-child,th:first-child{text-align:left;font-weight:600}\
img{max-width:100%;border:1px solid #ddd;margin:0.5em 0}pre{background:#f6f8fa;padding:0.8em;overflow-x:auto;white-space:pre-wrap;font-size:13px}\
.sample{border-left:4px solid #1f77b4;padding-left:1em;margin:1.5em 0}figure{margin:1em 0}figcaption{color:#555;font-size:14px}";

impl Document<'_> {
    fn plots_for(&self, filter: impl Fn(&PlotFiles) -> bool) -> Vec<&PlotFiles> {
        self.plots.iter().filter(|p| filter(p)).collect()
    }

    fn training_plots(&self) -> Vec<&PlotFiles> {
        let systems: Vec<&str> = self
            .evals
            .iter()
            .map(|e| e.eval.summary.system.as_str())
            .collect();
        self.plots_for(|p| !systems.iter().any(|s| p.name.starts_with(&format!("{s}_"))))
    }

    fn system_plots(&self, system: &str) -> Vec<&PlotFiles> {
        self.plots_for(|p| p.name.starts_with(&format!("{system}_")))
    }

    fn html(&self) -> String {
        let mut h = String::new();
        let _ = write!(
            h,
            "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>llmctrl run {}</title>\n<style>{CSS}</style>\n</head>\n<body>\n<h1>llmctrl run <code>{}</code></h1>\n",
            esc(&self.run_name),
            esc(&self.run_name)
        );
        for se in self.evals {
            let s = &se.eval.summary;
            let _ = writeln!(
                h,
                "<h2>Evaluation: {}</h2>\n<p>{} eval states. J/J* is per state: {}.</p>",
                esc(&s.system),
                s.states,
                esc(&s.ratio_definition)
            );
            h.push_str("<table class=\"summary\">\n<thead><tr>");
            for c in COLUMNS {
                let _ = write!(h, "<th>{}</th>", esc(c));
            }
            h.push_str("</tr></thead>\n<tbody>\n");
            for c in &s.controllers {
                h.push_str("<tr>");
                for cell in row_cells(c) {
                    let _ = write!(h, "<td>{}</td>", esc(&cell));
                }
                h.push_str("</tr>\n");
            }
            h.push_str("</tbody>\n</table>\n<ul>\n");
            for c in &s.controllers {
                let _ = writeln!(h, "<li><b>{}</b>: {}</li>", esc(&c.name), esc(&c.source));
            }
            h.push_str("</ul>\n");
            if se.system.is_none() {
                let _ = writeln!(
                    h,
                    "<p>{} is neither a built-in system nor described by a {SYSTEM_FILE} beside its evaluation: its trajectories are not drawn.</p>",
                    esc(&s.system)
                );
            }
            for p in self.system_plots(&s.system) {
                figure_html(&mut h, p);
            }
            match featured_model(s) {
                Some(m) => {
                    let _ = writeln!(h, "<h3>Sample answers of {}</h3>", esc(&m.name));
                    for (label, r) in sample_answers(&se.eval, &m.name) {
                        sample_html(&mut h, label, r);
                    }
                }
                None => h.push_str("<p>No model was evaluated: no answers to show.</p>\n"),
            }
        }
        let training = self.training_plots();
        if !training.is_empty() {
            h.push_str("<h2>Training</h2>\n");
            for p in training {
                figure_html(&mut h, p);
            }
        }
        // The results come first; the settings that made them close the report.
        h.push_str("<h2>Configuration</h2>\n");
        match &self.config {
            Some(c) => {
                let _ = writeln!(h, "<pre>{}</pre>", esc(c));
            }
            None => h.push_str("<p>No <code>config.toml</code> in the run directory.</p>\n"),
        }
        h.push_str("</body>\n</html>\n");
        h
    }

    fn markdown(&self) -> String {
        let mut m = String::new();
        let _ = writeln!(m, "# llmctrl run `{}`\n", self.run_name);
        for se in self.evals {
            let s = &se.eval.summary;
            let _ = writeln!(
                m,
                "## Evaluation: {}\n\n{} eval states. J/J* is per state: {}.\n",
                s.system, s.states, s.ratio_definition
            );
            let _ = writeln!(m, "| {} |", COLUMNS.join(" | "));
            let _ = writeln!(m, "|{}", "---|".repeat(COLUMNS.len()));
            for c in &s.controllers {
                let _ = writeln!(m, "| {} |", row_cells(c).join(" | "));
            }
            m.push('\n');
            for c in &s.controllers {
                let _ = writeln!(m, "- **{}**: {}", c.name, c.source);
            }
            m.push('\n');
            for p in self.system_plots(&s.system) {
                figure_md(&mut m, p);
            }
            if let Some(model) = featured_model(s) {
                let _ = writeln!(m, "### Sample answers of {}\n", model.name);
                for (label, r) in sample_answers(&se.eval, &model.name) {
                    sample_md(&mut m, label, r);
                }
            }
        }
        let training = self.training_plots();
        if !training.is_empty() {
            m.push_str("## Training\n\n");
            for p in training {
                figure_md(&mut m, p);
            }
        }
        m.push_str("## Configuration\n\n");
        match &self.config {
            Some(c) => {
                let _ = writeln!(m, "```toml\n{}\n```\n", c.trim_end());
            }
            None => m.push_str("No `config.toml` in the run directory.\n\n"),
        }
        m
    }
}

pub(crate) fn figure_html(h: &mut String, p: &PlotFiles) {
    let _ = writeln!(
        h,
        "<figure><img src=\"{}\" alt=\"{}\"><figcaption>{} (<a href=\"{}\">SVG</a>)</figcaption></figure>",
        esc(&plot_rel(&p.png)),
        esc(&p.title),
        esc(&p.title),
        esc(&plot_rel(&p.svg))
    );
}

pub(crate) fn figure_md(m: &mut String, p: &PlotFiles) {
    let _ = writeln!(
        m,
        "![{}]({})\n\n{} ([SVG]({}))\n",
        p.title,
        plot_rel(&p.png),
        p.title,
        plot_rel(&p.svg)
    );
}

fn sample_html(h: &mut String, label: &str, r: &StateResult) {
    let Some(a) = &r.answer else { return };
    let _ = writeln!(
        h,
        "<div class=\"sample\">\n<h4>{} final error: state {} ({})</h4>",
        esc(label),
        r.index,
        esc(&r.record_id)
    );
    let _ = writeln!(
        h,
        "<details><summary>Prompt</summary><pre>{}</pre></details>",
        esc(&a.prompt)
    );
    let _ = writeln!(
        h,
        "<p><b>Reasoning</b> ({} characters)</p><pre>{}</pre>",
        a.reasoning_chars,
        esc(a
            .reasoning
            .as_deref()
            .unwrap_or("(no reasoning section)")
            .trim())
    );
    let _ = writeln!(
        h,
        "<p><b>Controls simulated</b></p><pre>{}</pre>",
        esc(&controls_text(r))
    );
    let _ = writeln!(h, "<p><b>Outcome</b>: {}</p>", esc(&outcome_text(r)));
    let _ = writeln!(
        h,
        "<details><summary>Raw response ({} tokens)</summary><pre>{}</pre></details>\n</div>",
        a.tokens,
        esc(&a.response)
    );
}

fn fence(text: &str) -> String {
    // A fence longer than any backtick run inside the text.
    let longest = text.split(|c| c != '`').map(str::len).max().unwrap_or(0);
    "`".repeat(longest.max(2) + 1)
}

fn sample_md(m: &mut String, label: &str, r: &StateResult) {
    let Some(a) = &r.answer else { return };
    let _ = writeln!(
        m,
        "#### {label} final error: state {} ({})\n",
        r.index, r.record_id
    );
    let f = fence(&a.prompt);
    let _ = writeln!(m, "Prompt:\n\n{f}text\n{}\n{f}\n", a.prompt.trim_end());
    let reasoning = a
        .reasoning
        .as_deref()
        .unwrap_or("(no reasoning section)")
        .trim();
    let f = fence(reasoning);
    let _ = writeln!(
        m,
        "Reasoning ({} characters):\n\n{f}text\n{reasoning}\n{f}\n",
        a.reasoning_chars
    );
    let _ = writeln!(m, "Controls simulated: `{}`\n", controls_text(r));
    let _ = writeln!(m, "Outcome: {}\n", outcome_text(r));
}
