//! One module per `llmctrl` subcommand: its flags (`Args`) and its `run`.

pub mod data;
pub mod expert;
pub mod generate;
pub mod grpo;
pub mod parse;
pub mod prompt;
mod report;
pub mod reward;
pub mod score;
pub mod sft;
pub mod simulate;
pub mod systems;
