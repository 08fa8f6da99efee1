//! The exit status of a failed command: whose fault it was.
//!
//! - 2: the user or a file they gave got something wrong (a flag, a state, a config, a dataset,
//!   a model file, a checkpoint). Rerunning the same command cannot succeed.
//! - 1: the machine failed the job (an I/O error on a good path, a tensor op, a diverged run).
//! - 130: interrupted by Ctrl-C, after a checkpoint was saved.
//!
//! The error types of the library crates say *what* went wrong; this module is the one place
//! that maps them to a status, so every command follows the same rule (README, "What llmctrl
//! promises").

use crate::input::InputError;
use llmctrl_eval::EvalError;
use llmctrl_lm::LmError;
use llmctrl_tasks::error::TaskError;
use llmctrl_train::checkpoint::CheckpointError;
use llmctrl_train::policy::PolicyError;
use llmctrl_train::TrainError;
use std::io::ErrorKind;

pub const INPUT: i32 = 2;
pub const FAILURE: i32 = 1;
pub const INTERRUPTED: i32 = 130;

/// The status for `err`: the first cause in its chain that this module knows decides.
pub fn code(err: &anyhow::Error) -> i32 {
    for cause in err.chain() {
        if let Some(c) = known(cause) {
            return c;
        }
    }
    FAILURE
}

fn known(e: &(dyn std::error::Error + 'static)) -> Option<i32> {
    if e.is::<InputError>() {
        return Some(INPUT);
    }
    if let Some(e) = e.downcast_ref::<TrainError>() {
        return Some(train(e));
    }
    if let Some(e) = e.downcast_ref::<LmError>() {
        return Some(lm(e));
    }
    if let Some(e) = e.downcast_ref::<PolicyError>() {
        return Some(policy(e));
    }
    if let Some(e) = e.downcast_ref::<TaskError>() {
        return Some(task(e));
    }
    if let Some(e) = e.downcast_ref::<EvalError>() {
        return Some(eval(e));
    }
    if let Some(e) = e.downcast_ref::<CheckpointError>() {
        return Some(checkpoint(e));
    }
    if let Some(e) = e.downcast_ref::<std::io::Error>() {
        return Some(io(e.kind()));
    }
    None
}

/// A path that is not there or may not be read was named by the user.
fn io(kind: ErrorKind) -> i32 {
    match kind {
        ErrorKind::NotFound
        | ErrorKind::PermissionDenied
        | ErrorKind::AlreadyExists
        | ErrorKind::NotADirectory
        | ErrorKind::IsADirectory
        | ErrorKind::InvalidData
        | ErrorKind::ReadOnlyFilesystem => INPUT,
        _ => FAILURE,
    }
}

fn train(e: &TrainError) -> i32 {
    match e {
        TrainError::Policy(p) => policy(p),
        TrainError::Checkpoint(c) => checkpoint(c),
        TrainError::Config(_) | TrainError::Invalid(_) => INPUT,
        TrainError::Lm(l) => lm(l),
        TrainError::Io(i) => io(i.kind()),
        TrainError::Interrupted(_) => INTERRUPTED,
        TrainError::Candle(_) | TrainError::Diverged(_) => FAILURE,
    }
}

fn policy(e: &PolicyError) -> i32 {
    match e {
        PolicyError::Lm(l) | PolicyError::Adapter { source: l, .. } => lm(l),
        PolicyError::Invalid(_) => INPUT,
        PolicyError::Candle(_) => FAILURE,
    }
}

fn checkpoint(e: &CheckpointError) -> i32 {
    match e {
        CheckpointError::Io { source, .. } => io(source.kind()),
        _ => INPUT,
    }
}

/// Everything a model file can get wrong is the file's fault; a failing tensor op or a
/// generation fault is the job's.
fn lm(e: &LmError) -> i32 {
    match e {
        LmError::Io { source, .. } => io(source.kind()),
        LmError::Candle(_) | LmError::Generation(_) => FAILURE,
        _ => INPUT,
    }
}

fn task(e: &TaskError) -> i32 {
    match e {
        TaskError::Io { .. } | TaskError::NoDemonstration { .. } => FAILURE,
        _ => INPUT,
    }
}

fn eval(e: &EvalError) -> i32 {
    match e {
        EvalError::Io { .. } | EvalError::Plot { .. } | EvalError::Check(_) => FAILURE,
        _ => INPUT,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_kind_of_fault_gets_its_status() {
        let input = crate::input::input_error("--state: 'x' is not a number");
        assert_eq!(code(&input), INPUT);
        // The cause decides, whatever context was added on top.
        assert_eq!(code(&input.context("while running sft")), INPUT);
        let missing = anyhow::Error::new(std::io::Error::from(ErrorKind::NotFound));
        assert_eq!(code(&missing), INPUT);
        let disk = anyhow::Error::new(std::io::Error::from(ErrorKind::StorageFull));
        assert_eq!(code(&disk), FAILURE);
        let stop = anyhow::Error::new(TrainError::Interrupted("ck".into()));
        assert_eq!(code(&stop), INTERRUPTED);
        let nan = anyhow::Error::new(TrainError::Lm(LmError::NonFinite("weight".into())));
        assert_eq!(code(&nan), INPUT);
        let diverged = anyhow::Error::new(TrainError::Diverged("norm".into()));
        assert_eq!(code(&diverged), FAILURE);
        assert_eq!(code(&anyhow::anyhow!("something else")), FAILURE);
    }
}
