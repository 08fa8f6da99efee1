//! What can go wrong in a task: an unknown system, a state of the wrong size, a failed expert.

use thiserror::Error;

#[derive(Debug, Error)]
pub enum TaskError {
    #[error("unknown system {0:?}: expected one of double_integrator, van_der_pol, orbit_raising, detumbling")]
    UnknownSystem(String),
    #[error("{system} has {expected} state variables, got {got} values")]
    StateDimension {
        system: &'static str,
        expected: usize,
        got: usize,
    },
    #[error("state component {index} is not finite")]
    NonFiniteState { index: usize },
    #[error("the expert found no solution from {state:?}: {why}")]
    Expert { state: Vec<f64>, why: String },
    #[error("{system}: no steps remain after step {start} of {steps}")]
    NoStepsLeft {
        system: &'static str,
        start: usize,
        steps: usize,
    },
    #[error("simulation failed: {0}")]
    Simulation(String),
    #[error("no verified demonstration for record {index} after {attempts} attempts: {why}")]
    NoDemonstration {
        index: usize,
        attempts: usize,
        why: String,
    },
    #[error("an example of {system:?} in a run of {expected}")]
    ForeignSystem { system: String, expected: String },
    #[error("a joint run needs at least one system")]
    NoSystems,
    #[error("{0} is named twice in a joint run")]
    DuplicateSystem(String),
    #[error("{path}: {why}")]
    Io { path: String, why: String },
    #[error("{path}, line {line}: {why}")]
    Record {
        path: String,
        line: usize,
        why: String,
    },
}
