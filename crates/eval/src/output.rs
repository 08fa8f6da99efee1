//! `eval/summary.json` and `eval/per_state.jsonl`: written atomically (temp file + rename, so a
//! reader never sees half a file and an interrupted run leaves no output that looks finished),
//! and read back for plots and the report.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::EvalError;
use crate::evaluate::Evaluation;
use crate::per_state::StateResult;
use crate::summary::Summary;

pub const SUMMARY_FILE: &str = "summary.json";
pub const PER_STATE_FILE: &str = "per_state.jsonl";
/// The copy of a system file that `eval` and `run` keep beside an evaluation of a system
/// read from a file (and in the run directory), so the report can rebuild the system.
pub const SYSTEM_FILE: &str = "system.toml";

/// Writes `bytes` to `path` through a temp file in the same directory and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), EvalError> {
    llmctrl_tasks::atomic::write_atomic(path, bytes).map_err(|e| EvalError::io(path, e))
}

/// `value` as pretty JSON, written atomically.
pub fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<(), EvalError> {
    let mut s = serde_json::to_string_pretty(value).map_err(|e| EvalError::io(path, e))?;
    s.push('\n');
    write_atomic(path, s.as_bytes())
}

/// The files [`write`] produced.
#[derive(Debug, Clone, PartialEq)]
pub struct EvalFiles {
    pub summary: PathBuf,
    pub per_state: PathBuf,
}

/// Writes `summary.json` and `per_state.jsonl` into `dir` (created if missing). The per-state
/// file goes first, so a present summary means both are complete.
pub fn write(eval: &Evaluation, dir: &Path) -> Result<EvalFiles, EvalError> {
    let per_state = dir.join(PER_STATE_FILE);
    let mut lines = String::new();
    for r in &eval.results {
        lines.push_str(&serde_json::to_string(r).map_err(|e| EvalError::io(&per_state, e))?);
        lines.push('\n');
    }
    write_atomic(&per_state, lines.as_bytes())?;
    let summary = dir.join(SUMMARY_FILE);
    write_json(&summary, &eval.summary)?;
    Ok(EvalFiles { summary, per_state })
}

/// Reads `summary.json`.
pub fn read_summary(path: &Path) -> Result<Summary, EvalError> {
    let text = std::fs::read_to_string(path).map_err(|e| EvalError::io(path, e))?;
    serde_json::from_str(&text).map_err(|e| EvalError::Parse {
        path: path.display().to_string(),
        line: e.line(),
        why: e.to_string(),
    })
}

/// Reads `per_state.jsonl` (blank lines skipped; a bad line names its number).
pub fn read_per_state(path: &Path) -> Result<Vec<StateResult>, EvalError> {
    crate::logs::read_lines(path)
}

/// Reads an evaluation written by [`write`] from `dir`.
pub fn read(dir: &Path) -> Result<Evaluation, EvalError> {
    let summary_path = dir.join(SUMMARY_FILE);
    if !summary_path.exists() {
        return Err(EvalError::Missing(format!(
            "{}: no evaluation there (write one with `llmctrl eval`)",
            summary_path.display()
        )));
    }
    Ok(Evaluation {
        summary: read_summary(&summary_path)?,
        results: read_per_state(&dir.join(PER_STATE_FILE))?,
    })
}
