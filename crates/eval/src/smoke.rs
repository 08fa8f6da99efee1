//! `smoke_check`: verifies that a finished run directory holds every output and that each
//! parses (the end-to-end test of `llmctrl run --preset smoke` calls it).

use std::path::{Path, PathBuf};

use crate::error::EvalError;
use crate::logs::{read_grpo, read_sft};
use crate::output::read;
use crate::report::discover;
use crate::run_dir::RunDir;

/// The PNG file signature (RFC 2083 §12.11).
pub const PNG_SIGNATURE: [u8; 8] = [0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];

/// What the check found.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SmokeReport {
    /// (system, controller names) per evaluation.
    pub evals: Vec<(String, Vec<String>)>,
    pub pngs: Vec<PathBuf>,
    pub svgs: Vec<PathBuf>,
    pub logs: Vec<PathBuf>,
}

fn fail(msg: String) -> EvalError {
    EvalError::Check(msg)
}

/// Whether `path` starts with the PNG signature.
pub fn is_png(path: &Path) -> bool {
    std::fs::read(path).is_ok_and(|b| b.starts_with(&PNG_SIGNATURE))
}

/// Parses `path` as XML with an `<svg>` root; returns the number of elements.
pub fn check_svg(path: &Path) -> Result<usize, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    let doc = roxmltree::Document::parse(&text)
        .map_err(|e| fail(format!("{}: not XML: {e}", path.display())))?;
    if doc.root_element().tag_name().name() != "svg" {
        return Err(fail(format!(
            "{}: the root element is not <svg>",
            path.display()
        )));
    }
    Ok(doc.descendants().filter(|n| n.is_element()).count())
}

/// Checks the run in `run_dir`: every evaluation reads back with one summary row per
/// controller and each row covers every state; the logs parse; the report exists, every plot
/// is a valid PNG or SVG and the report references each one.
pub fn smoke_check(run_dir: &Path) -> Result<SmokeReport, EvalError> {
    let lay = discover(run_dir);
    if lay.evals.is_empty() {
        return Err(fail(format!("{}: no eval/summary.json", run_dir.display())));
    }
    let mut out = SmokeReport::default();
    for dir in &lay.evals {
        let eval = read(dir)?;
        let s = &eval.summary;
        let mut names: Vec<String> = Vec::new();
        for r in &eval.results {
            if !names.contains(&r.controller) {
                names.push(r.controller.clone());
            }
        }
        let rows: Vec<String> = s.controllers.iter().map(|c| c.name.clone()).collect();
        if rows != names {
            return Err(fail(format!(
                "{}: summary rows {rows:?} differ from the controllers of per_state.jsonl {names:?}",
                dir.display()
            )));
        }
        for c in &s.controllers {
            let n = eval.of(&c.name).len();
            if n != s.states || c.states != s.states {
                return Err(fail(format!(
                    "{}: controller {} has {n} per-state rows and {} in the summary, expected {}",
                    dir.display(),
                    c.name,
                    c.states,
                    s.states
                )));
            }
        }
        out.evals.push((s.system.clone(), rows));
    }
    for p in &lay.sft_logs {
        read_sft(p)?;
        out.logs.push(p.clone());
    }
    for p in &lay.grpo_logs {
        read_grpo(p)?;
        out.logs.push(p.clone());
    }
    let report = RunDir::new(run_dir).report();
    let html_path = report.join("index.html");
    let md_path = report.join("README.md");
    let html = std::fs::read_to_string(&html_path).map_err(|e| EvalError::io(&html_path, e))?;
    let md = std::fs::read_to_string(&md_path).map_err(|e| EvalError::io(&md_path, e))?;
    if !html.contains("<table") {
        return Err(fail(format!("{}: no summary table", html_path.display())));
    }
    let plots = RunDir::new(run_dir).plots();
    let mut entries: Vec<PathBuf> = std::fs::read_dir(&plots)
        .map_err(|e| EvalError::io(&plots, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .collect();
    entries.sort();
    for p in entries {
        let name = p
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_default();
        let ext = p.extension().and_then(|e| e.to_str()).unwrap_or("");
        match ext {
            "png" => {
                if !is_png(&p) {
                    return Err(fail(format!("{}: not a PNG", p.display())));
                }
                out.pngs.push(p.clone());
            }
            "svg" => {
                check_svg(&p)?;
                out.svgs.push(p.clone());
            }
            _ => continue,
        }
        let rel = format!("plots/{name}");
        if !html.contains(&rel) || !md.contains(&rel) {
            return Err(fail(format!(
                "{rel} exists but the report does not reference it"
            )));
        }
    }
    if out.pngs.is_empty() || out.pngs.len() != out.svgs.len() {
        return Err(fail(format!(
            "{}: expected each plot as PNG and SVG, found {} PNG and {} SVG",
            plots.display(),
            out.pngs.len(),
            out.svgs.len()
        )));
    }
    Ok(out)
}
