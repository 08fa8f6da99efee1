//! How control degrades as the plant moves away from the model (issue 16): evaluations of one
//! system under perturbations of different sizes, open and closed loop, side by side. Each
//! `llmctrl eval` records what it ran under in its `summary.json` ([`Conditions`]: the
//! perturbation file's `size`, the loop); `llmctrl report --eval DIR --eval DIR … --out DIR`
//! reads those summaries and writes `OUT/index.html`, `OUT/README.md` and one figure per
//! system, `OUT/plots/<system>_degradation.{png,svg}`: mean final error and mean J / J*
//! against the size, one curve per controller and loop.

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::error::EvalError;
use crate::output::{read_summary, write_atomic, SUMMARY_FILE};
use crate::plots::{degradation, Curve, PlotFiles};
use crate::report::{esc, figure_html, figure_md, num, ReportFiles, CSS};
use crate::summary::Conditions;

/// One controller of one evaluation: where it sits on the size axis and how it did.
#[derive(Debug, Clone, PartialEq)]
pub struct Point {
    pub system: String,
    pub controller: String,
    /// Replanned every K steps (`None`: open loop).
    pub closed_loop: Option<usize>,
    pub size: f64,
    /// Mean final error over the eval states (`None` when no state simulated).
    pub final_error: Option<f64>,
    /// Mean J / J* over the eval states.
    pub cost_ratio: Option<f64>,
    /// The evaluation directory it comes from.
    pub dir: PathBuf,
}

impl Point {
    /// The curve this point belongs to: the controller and its loop.
    pub fn curve_label(&self) -> String {
        match self.closed_loop {
            None => format!("{}, open loop", self.controller),
            Some(k) => format!("{}, closed loop K = {k}", self.controller),
        }
    }
}

/// The points of the evaluations in `dirs` (each holding a `summary.json`), zero control left
/// out (it plans nothing, so it does not degrade with the plan). Every fault names the
/// directory: fewer than two evaluations, a summary that records no conditions (written before
/// llmctrl recorded them) or a perturbation that states no `size`, two evaluations of the same
/// controller and loop at the same size, no curve with two sizes.
pub fn read_points(dirs: &[PathBuf]) -> Result<Vec<Point>, EvalError> {
    if dirs.len() < 2 {
        return Err(EvalError::Missing(format!(
            "--eval: a degradation plot needs evaluations at two or more perturbation sizes; got {} (give --eval DIR once per `llmctrl eval --out DIR`)",
            dirs.len()
        )));
    }
    let mut points: Vec<Point> = Vec::new();
    for dir in dirs {
        let path = dir.join(SUMMARY_FILE);
        if !path.is_file() {
            return Err(EvalError::Missing(format!(
                "--eval {}: no {SUMMARY_FILE} there (write one with `llmctrl eval --out {}`)",
                dir.display(),
                dir.display()
            )));
        }
        let summary = read_summary(&path)?;
        let Some(c) = &summary.conditions else {
            return Err(EvalError::Missing(format!(
                "{}: records no conditions (it was written before llmctrl recorded the plant and the loop): rerun `llmctrl eval --out {}`",
                path.display(),
                dir.display()
            )));
        };
        let size = size_of(c).ok_or_else(|| {
            EvalError::Missing(format!(
                "{}: its perturbation states no size: add a top-level `size = …` (e.g. `size = 0.1` for 10 %) to the --perturb file and rerun `llmctrl eval --out {}`",
                path.display(),
                dir.display()
            ))
        })?;
        for s in summary.controllers.iter().filter(|s| s.name != "zero") {
            let p = Point {
                system: summary.system.clone(),
                controller: s.name.clone(),
                closed_loop: c.closed_loop,
                size,
                final_error: s.final_error.as_ref().map(|x| x.mean),
                cost_ratio: s.cost_ratio.as_ref().map(|x| x.mean),
                dir: dir.clone(),
            };
            if let Some(q) = points.iter().find(|q| {
                (&q.system, q.curve_label(), q.size) == (&p.system, p.curve_label(), p.size)
            }) {
                return Err(EvalError::Missing(format!(
                    "--eval {} and --eval {} both evaluate {} on {} at size {}: give one evaluation per size and loop",
                    q.dir.display(),
                    p.dir.display(),
                    p.curve_label(),
                    p.system,
                    p.size
                )));
            }
            points.push(p);
        }
    }
    let curves = curves_of(&points);
    if !curves.values().any(|pts| {
        pts.iter()
            .map(|p| p.size.to_bits())
            .collect::<std::collections::HashSet<_>>()
            .len()
            >= 2
    }) {
        return Err(EvalError::Missing(
            "--eval: no controller was evaluated in the same loop at two sizes (each curve needs two points); the sizes given are their perturbation files' `size`".into(),
        ));
    }
    Ok(points)
}

/// The size of an evaluation's perturbation: its file's `size`, 0 on the nominal plant.
fn size_of(c: &Conditions) -> Option<f64> {
    c.size.or((!c.perturbed).then_some(0.0))
}

/// Points grouped by (system, curve label), each group sorted by size.
fn curves_of(points: &[Point]) -> BTreeMap<(String, String), Vec<&Point>> {
    let mut m: BTreeMap<(String, String), Vec<&Point>> = BTreeMap::new();
    for p in points {
        m.entry((p.system.clone(), p.curve_label()))
            .or_default()
            .push(p);
    }
    for v in m.values_mut() {
        v.sort_by(|a, b| a.size.total_cmp(&b.size));
    }
    m
}

/// Reads the evaluations in `dirs` and writes the degradation report into `out`:
/// `index.html`, `README.md` and `plots/<system>_degradation.{png,svg}`.
pub fn write_degradation_report(dirs: &[PathBuf], out: &Path) -> Result<ReportFiles, EvalError> {
    let points = read_points(dirs)?;
    let curves = curves_of(&points);
    let systems: Vec<String> = {
        let mut s: Vec<String> = points.iter().map(|p| p.system.clone()).collect();
        s.sort();
        s.dedup();
        s
    };
    let plots_dir = out.join("plots");
    let mut plots = Vec::new();
    for system in &systems {
        let of = |value: fn(&Point) -> Option<f64>| -> Vec<Curve> {
            curves
                .iter()
                .filter(|((s, _), _)| s == system)
                .map(|((_, label), pts)| Curve {
                    label: label.clone(),
                    closed_loop: pts[0].closed_loop.is_some(),
                    points: pts
                        .iter()
                        .filter_map(|p| Some((p.size, value(p)?)))
                        .collect(),
                })
                .collect()
        };
        plots.push(degradation(
            system,
            "perturbation size (the --perturb file's `size`)",
            &of(|p| p.final_error),
            &of(|p| p.cost_ratio),
            &plots_dir,
        )?);
    }
    let html = out.join("index.html");
    let markdown = out.join("README.md");
    write_atomic(
        &html,
        degradation_html(&systems, &curves, &plots).as_bytes(),
    )?;
    write_atomic(
        &markdown,
        degradation_markdown(&systems, &curves, &plots).as_bytes(),
    )?;
    Ok(ReportFiles {
        html,
        markdown,
        plots,
    })
}

type Curves<'a> = BTreeMap<(String, String), Vec<&'a Point>>;

fn cell(x: Option<f64>) -> String {
    x.map_or("–".into(), num)
}

fn degradation_html(systems: &[String], curves: &Curves<'_>, plots: &[PlotFiles]) -> String {
    let mut h = format!(
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<title>llmctrl degradation</title>\n<style>{CSS}</style>\n</head>\n<body>\n<h1>Degradation with the size of the perturbation</h1>\n<p>J/J* divides by the J of the open-loop expert on the same plant, so a closed-loop expert can score below 1.</p>\n"
    );
    for system in systems {
        let _ = writeln!(h, "<h2>{}</h2>", esc(system));
        for p in plots
            .iter()
            .filter(|p| p.name == format!("{system}_degradation"))
        {
            figure_html(&mut h, p);
        }
        h.push_str("<table class=\"summary\">\n<thead><tr><th>controller and loop</th><th>size</th><th>final error mean</th><th>J/J* mean</th><th>evaluation</th></tr></thead>\n<tbody>\n");
        for ((_, label), pts) in curves.iter().filter(|((s, _), _)| s == system) {
            for p in pts {
                let _ = writeln!(
                    h,
                    "<tr><td>{}</td><td>{}</td><td>{}</td><td>{}</td><td><code>{}</code></td></tr>",
                    esc(label),
                    num(p.size),
                    cell(p.final_error),
                    cell(p.cost_ratio),
                    esc(&p.dir.display().to_string())
                );
            }
        }
        h.push_str("</tbody>\n</table>\n");
    }
    h.push_str("</body>\n</html>\n");
    h
}

fn degradation_markdown(systems: &[String], curves: &Curves<'_>, plots: &[PlotFiles]) -> String {
    let mut m = String::from(
        "# Degradation with the size of the perturbation\n\nJ/J* divides by the J of the open-loop expert on the same plant, so a closed-loop expert can score below 1.\n\n",
    );
    for system in systems {
        let _ = writeln!(m, "## {system}\n");
        for p in plots
            .iter()
            .filter(|p| p.name == format!("{system}_degradation"))
        {
            figure_md(&mut m, p);
        }
        m.push_str("| controller and loop | size | final error mean | J/J* mean | evaluation |\n|---|---|---|---|---|\n");
        for ((_, label), pts) in curves.iter().filter(|((s, _), _)| s == system) {
            for p in pts {
                let _ = writeln!(
                    m,
                    "| {label} | {} | {} | {} | `{}` |",
                    num(p.size),
                    cell(p.final_error),
                    cell(p.cost_ratio),
                    p.dir.display()
                );
            }
        }
        m.push('\n');
    }
    m
}
