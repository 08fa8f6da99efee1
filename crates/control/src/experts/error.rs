//! What can keep an expert from an answer.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum ExpertError {
    #[error("the {method} expert does not apply to {system}: {why}")]
    Unsupported {
        method: &'static str,
        system: &'static str,
        why: &'static str,
    },
    #[error("simulation failed: {0}")]
    Simulation(String),
    #[error("solver did not converge: {0}")]
    NotConverged(String),
    #[error("expected a state of {expected} values, got {got}")]
    StateDimension { expected: usize, got: usize },
}
