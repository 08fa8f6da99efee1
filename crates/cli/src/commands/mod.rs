//! One module per `llmctrl` subcommand: its flags (`Args`) and its `run`.

pub mod control;
pub mod data;
pub mod eval;
pub mod expert;
pub mod generate;
pub mod grpo;
pub mod joint;
mod outcome;
pub mod parse;
pub mod pretrain;
pub mod prompt;
pub mod report;
pub mod reward;
pub mod run;
pub mod score;
pub mod serve;
pub mod serve_reward;
pub mod sft;
pub mod simulate;
mod stages;
pub mod systems;
