//! One module per `llmctrl` subcommand: its flags (`Args`) and its `run`.

pub mod expert;
pub mod generate;
mod report;
pub mod score;
pub mod simulate;
pub mod systems;
