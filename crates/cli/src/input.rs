//! Faults in what the user gave us: a flag value, a file, a state. They exit with code 2.

use std::fmt;
use std::path::Path;

use llmctrl_control::system::System;
use llmctrl_control::systems::{by_name, FileSystem, NAMES};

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

/// A system file a `--system` value named: where it is and what it said when it was read.
#[derive(Debug, Clone, PartialEq)]
pub struct SystemFile {
    /// The path as given on the command line.
    pub path: String,
    pub text: String,
}

/// The system a `--system` value names, and its file when it is not a built-in.
pub struct LoadedSystem {
    pub sys: Box<dyn System>,
    pub file: Option<SystemFile>,
}

/// Whether a `--system` value names a file rather than a built-in system: it ends in `.toml`
/// or is an existing file.
pub fn names_a_file(value: &str) -> bool {
    value.ends_with(".toml") || Path::new(value).is_file()
}

/// The system a `--system` value names: a built-in name (`llmctrl systems`) or a system file
/// (`examples/systems/pendulum.toml`; format in docs/systems.md). A file that does not load is
/// an input fault whose message starts with `file:line:column:`.
pub fn load_system(value: &str) -> anyhow::Result<LoadedSystem> {
    if let Some(sys) = by_name(value) {
        return Ok(LoadedSystem { sys, file: None });
    }
    let path = Path::new(value);
    if path.is_dir() {
        return Err(input_error(format!(
            "--system {value}: a directory; expected a system file (*.toml, such as examples/systems/pendulum.toml) or one of: {}",
            NAMES.join(", ")
        )));
    }
    if !names_a_file(value) {
        return Err(input_error(format!(
            "unknown system '{value}' (expected one of: {}, or a system file such as examples/systems/pendulum.toml)",
            NAMES.join(", ")
        )));
    }
    let text = std::fs::read(path).map_err(|e| {
        input_error(format!(
            "--system {value}: cannot read the system file: {e}"
        ))
    })?;
    let text = String::from_utf8(text).map_err(|e| {
        input_error(format!(
            "--system {value}: not a text file (byte {} is not UTF-8); expected a TOML system file",
            e.utf8_error().valid_up_to()
        ))
    })?;
    let sys = FileSystem::from_toml(&text, value).map_err(|e| input_error(e.to_string()))?;
    Ok(LoadedSystem {
        sys: Box::new(sys),
        file: Some(SystemFile {
            path: value.to_string(),
            text,
        }),
    })
}

/// The system a `--system` value names (see [`load_system`]).
pub fn parse_system(value: &str) -> anyhow::Result<Box<dyn System>> {
    load_system(value).map(|l| l.sys)
}

/// A comma-separated state such as `0.5,-0.3`, checked against the system's dimension.
pub fn parse_state(sys: &dyn System, text: &str) -> anyhow::Result<Vec<f64>> {
    let values: Vec<f64> = text
        .split(',')
        .map(|part| {
            let part = part.trim();
            part.parse::<f64>()
                .map_err(|_| input_error(format!("--state: '{part}' is not a number")))
        })
        .collect::<anyhow::Result<_>>()?;
    let n = sys.state_dim();
    if values.len() != n {
        let symbols: Vec<&str> = sys.states().iter().map(|c| c.symbol.as_str()).collect();
        return Err(input_error(format!(
            "--state: {} has {n} state values ({}), got {}",
            sys.name(),
            symbols.join(", "),
            values.len()
        )));
    }
    if let Some(i) = values.iter().position(|v| !v.is_finite()) {
        return Err(input_error(format!(
            "--state: value {} ({}) is not finite",
            i + 1,
            sys.states()[i].symbol
        )));
    }
    sys.check_state(&values)
        .map_err(|why| input_error(format!("--state: {why}")))?;
    Ok(values)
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
