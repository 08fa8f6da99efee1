//! Faults in what the user gave us: a flag value, a file, a state. They exit with code 2.

use std::fmt;

use llmctrl_control::system::System;

/// A user-input fault, with a message that names the flag, value or file and what was expected.
#[derive(Debug)]
pub struct InputError(pub String);

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for InputError {}

/// Wraps a message as an input fault.
pub fn input_error(msg: impl Into<String>) -> anyhow::Error {
    anyhow::Error::new(InputError(msg.into()))
}

pub use llmctrl_tasks::input::{LoadedSystem, SystemFile};

/// The system a `--system` value names: a built-in name (`llmctrl systems`) or a system file
/// (`llmctrl_tasks::input::load_system`, which the Python package shares), as an input fault.
pub fn load_system(value: &str) -> anyhow::Result<LoadedSystem> {
    llmctrl_tasks::input::load_system(value).map_err(|e| input_error(e.0))
}

/// A comma-separated state such as `0.5,-0.3`, checked against the system's dimension, its
/// finiteness and its bounds (`llmctrl_tasks::input::parse_state`).
pub fn parse_state(sys: &dyn System, text: &str) -> anyhow::Result<Vec<f64>> {
    llmctrl_tasks::input::parse_state(sys, text).map_err(|e| input_error(e.0))
}

/// Reads the whole of a file, or of stdin when `path` is `-`.
pub fn read_text(path: &str) -> anyhow::Result<String> {
    use std::io::Read;
    if path == "-" {
        let mut s = String::new();
        std::io::stdin()
            .read_to_string(&mut s)
            .map_err(|e| input_error(format!("reading stdin: {e}")))?;
        Ok(s)
    } else {
        std::fs::read_to_string(path).map_err(|e| input_error(format!("reading '{path}': {e}")))
    }
}
