//! What can go wrong while evaluating, plotting or reporting.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum EvalError {
    #[error("{path}: {why}")]
    Io { path: String, why: String },
    #[error("{path}, line {line}: {why}")]
    Parse {
        path: String,
        line: usize,
        why: String,
    },
    #[error("record {id} is a {record} state, but this evaluation is of {system}")]
    SystemMismatch {
        id: String,
        record: String,
        system: String,
    },
    #[error("record {id}: {why}")]
    Record { id: String, why: String },
    #[error("two controllers are both named {0:?}: give each a distinct name")]
    DuplicateController(String),
    #[error("plot {path}: {why}")]
    Plot { path: String, why: String },
    #[error("{0}")]
    Missing(String),
    #[error("smoke check failed: {0}")]
    Check(String),
}

impl EvalError {
    pub(crate) fn io(path: &std::path::Path, e: impl std::fmt::Display) -> Self {
        EvalError::Io {
            path: path.display().to_string(),
            why: e.to_string(),
        }
    }
}
