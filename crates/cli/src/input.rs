//! Faults in what the user gave us: a flag value, a file, a state. They exit with code 2.

use std::fmt;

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

/// The system called `name`, or an input fault listing the known names.
pub fn parse_system(name: &str) -> anyhow::Result<Box<dyn llmctrl_control::system::System>> {
    llmctrl_control::systems::by_name(name).ok_or_else(|| {
        input_error(format!(
            "unknown system '{name}' (expected one of: {})",
            llmctrl_control::systems::NAMES.join(", ")
        ))
    })
}

/// A comma-separated state such as `0.5,-0.3`, checked against the system's dimension.
pub fn parse_state(
    sys: &dyn llmctrl_control::system::System,
    text: &str,
) -> anyhow::Result<Vec<f64>> {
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
