//! The report's text: the summary tables, the figures and the sample answers of each
//! system, and the configuration, written as HTML and as Markdown.

use std::fmt::Write as _;
use std::path::Path;

use super::{featured_model, sample_answers, SystemEval};
use crate::output::SYSTEM_FILE;
use crate::per_state::StateResult;
use crate::plots::PlotFiles;
use crate::stats::Stats;
use crate::summary::ControllerSummary;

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

pub(super) struct Document<'a> {
    pub(super) run_name: String,
    pub(super) config: Option<String>,
    pub(super) evals: &'a [SystemEval],
    pub(super) plots: &'a [PlotFiles],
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

    pub(super) fn html(&self) -> String {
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

    pub(super) fn markdown(&self) -> String {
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
