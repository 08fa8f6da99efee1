//! `llmctrl`: train language models to act as reasoning controllers for dynamical systems.

mod args;
mod commands;
mod endpoint;
mod exit;
mod guard;
mod input;
mod model;
mod server;

use clap::{Parser, Subcommand};

/// llmctrl: language-model controllers for dynamical systems, trained by SFT and GRPO.
#[derive(Parser)]
#[command(name = "llmctrl", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// List the built-in systems with their parameters, bounds and horizons.
    Systems(commands::systems::Args),
    /// Simulate a control sequence from a state and print the trajectory, cost and violations.
    Simulate(commands::simulate::Args),
    /// Solve the optimal-control problem from a state with an expert solver.
    Expert(commands::expert::Args),
    /// Print the system and user prompts the model sees for a state.
    Prompt(commands::prompt::Args),
    /// Decode a model response (stdin) into controls and list its defects.
    Parse(commands::parse::Args),
    /// Score a model response (stdin) from a state, component by component.
    Reward(commands::reward::Args),
    /// Generate a system's demonstration dataset (train.jsonl and eval.jsonl).
    Data(commands::data::Args),
    /// Sample a completion from a model (tiny, a HF directory or a GGUF file).
    Generate(commands::generate::Args),
    /// Print the mean negative log-likelihood per token of a text under a model.
    Score(commands::score::Args),
    /// Evaluate the expert, zero control and models on a system's eval split.
    Eval(Box<commands::eval::Args>),
    /// Write a run's report (report/index.html, README.md and plots) from its directory, or
    /// with --eval the degradation plots of several evaluations against perturbation size.
    Report(commands::report::Args),
    /// One decision: the model's reasoning and controls from a state, simulated next to the expert's.
    Control(commands::control::Args),
    /// Pretrain the built-in model on many expert solutions in the compact form.
    Pretrain(commands::pretrain::Args),
    /// Supervised fine-tuning on a system's demonstrations.
    Sft(commands::sft::Args),
    /// Improve an SFT policy by GRPO in simulation.
    Grpo(commands::grpo::Args),
    /// The whole pipeline: data, SFT, GRPO, evaluation and report (resumable).
    Run(commands::run::Args),
    /// Serve a model behind the OpenAI API (/v1/completions, /v1/chat/completions, streaming).
    Serve(commands::serve::Args),
    /// Serve llmctrl's rewards over HTTP for RL engines (OpenRLHF's remote reward, /v1/reward).
    ServeReward(commands::serve_reward::Args),
}

fn main() {
    // A closed pipe (`llmctrl systems | head -3`) ends the process quietly, as Unix tools do,
    // instead of a panic in `println!`. Rust ignores SIGPIPE by default; restoring the default
    // action makes the write end the process with status 141 (sockets are unaffected: std
    // writes to them with MSG_NOSIGNAL).
    #[cfg(unix)]
    // SAFETY: called first thing, before any thread exists; SIG_DFL is a valid action.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    llmctrl_lm::alloc::keep_freed_memory();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Systems(args) => commands::systems::run(args),
        Command::Simulate(args) => commands::simulate::run(args),
        Command::Expert(args) => commands::expert::run(args),
        Command::Prompt(args) => commands::prompt::run(args),
        Command::Parse(args) => commands::parse::run(args),
        Command::Reward(args) => commands::reward::run(args),
        Command::Data(args) => commands::data::run(args),
        Command::Generate(args) => commands::generate::run(args),
        Command::Score(args) => commands::score::run(args),
        Command::Eval(args) => commands::eval::run(*args),
        Command::Report(args) => commands::report::run(args),
        Command::Control(args) => commands::control::run(args),
        Command::Pretrain(args) => commands::pretrain::run(args),
        Command::Sft(args) => commands::sft::run(args),
        Command::Grpo(args) => commands::grpo::run(args),
        Command::Run(args) => commands::run::run(args),
        Command::Serve(args) => commands::serve::run(args),
        Command::ServeReward(args) => commands::serve_reward::run(args),
    };
    if let Err(err) = result {
        eprintln!("error: {err:#}");
        std::process::exit(exit::code(&err));
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use clap::CommandFactory;

    /// `llmctrl <command> --help` is a manual: every flag of every command says what it does.
    #[test]
    fn every_flag_has_a_help_text() {
        let cli = Cli::command();
        let mut missing = Vec::new();
        for cmd in cli.get_subcommands() {
            for arg in cmd.get_arguments() {
                let id = arg.get_id().as_str();
                if id == "help" || id == "version" {
                    continue;
                }
                if arg.get_help().is_none() && arg.get_long_help().is_none() {
                    missing.push(format!("{} --{}", cmd.get_name(), id));
                }
            }
        }
        assert!(missing.is_empty(), "flags without help: {missing:?}");
    }

    /// Each `--system` lists the built-in systems in its help.
    #[test]
    fn the_system_flag_lists_the_built_in_systems() {
        let cli = Cli::command();
        for cmd in cli.get_subcommands() {
            let Some(arg) = cmd.get_arguments().find(|a| a.get_id() == "system") else {
                continue;
            };
            let values: Vec<String> = arg
                .get_possible_values()
                .iter()
                .map(|v| v.get_name().to_string())
                .collect();
            for name in llmctrl_control::systems::NAMES {
                assert!(
                    values.iter().any(|v| v == name),
                    "{}: {values:?}",
                    cmd.get_name()
                );
            }
        }
    }
}
