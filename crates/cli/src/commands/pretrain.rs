//! `llmctrl pretrain`: the built-in model's pretraining on many expert solutions in the
//! compact form (DESIGN.md §7), before its SFT on the reasoning format.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::{corpus, CorpusOptions, Record, Task};
use llmctrl_train::config::{self, PretrainConfig};
use llmctrl_train::{run_pretrain, Policy, PretrainPaths, PretrainReport};

use super::sft::{base_policy, layered, parse_preset, read_data};
use crate::input::{input_error, parse_system};

#[derive(clap::Args)]
pub struct Args {
    /// A built-in system name (see `llmctrl systems`) or a system file such as
    /// examples/systems/pendulum.toml (docs/systems.md).
    #[arg(long)]
    pub system: String,
    /// Directory with train.jsonl and eval.jsonl (from `llmctrl data`): the tokenizer is
    /// trained on the demonstrations, and no eval state enters the corpus.
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory: model/ (the pretrained base for `sft --init`), base/, checkpoint/,
    /// report.json, logs/.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file whose keys override the preset (unknown keys are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// smoke (seconds), quick (minutes on a CPU) or paper (longer).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Continue from out/checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Where the JSONL log goes (default: OUT/logs/pretrain.jsonl).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Start over in an OUT that holds a finished or interrupted pretraining.
    #[arg(long)]
    pub force: bool,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Corpus examples held out for the pretraining evaluation.
const HELD_OUT: usize = 256;

/// The pretraining stage: a fresh `tiny` (tokenizer from the demonstrations), the compact
/// corpus (eval states excluded), and the run into `out`.
#[allow(clippy::too_many_arguments)]
pub fn pretrain_stage(
    task: &Task,
    train: &[Record],
    eval: &[Record],
    cfg: &PretrainConfig,
    out: &Path,
    log: PathBuf,
    resume: bool,
    progress: bool,
) -> anyhow::Result<PretrainReport> {
    config::validate_pretrain(cfg).map_err(|e| input_error(e.to_string()))?;
    let device = Device::Cpu;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    llmctrl_train::checkpoint::write_atomic(
        &llmctrl_train::stage_dir::config(out),
        toml::to_string(cfg)?.as_bytes(),
    )?;
    let mut policy: Policy = base_policy(
        "tiny", None, &cfg.model, train, out, cfg.seed, resume, &device,
    )?;
    policy.prepare_training(None, cfg.seed)?;
    let exclude: Vec<Vec<f64>> = eval.iter().map(|r| r.initial_state.clone()).collect();
    let t = std::time::Instant::now();
    let (mut examples, failed) = corpus::generate(
        task,
        &CorpusOptions {
            samples: cfg.samples + HELD_OUT,
            seed: cfg.seed,
            progress,
            ..CorpusOptions::default()
        },
        &exclude,
    )?;
    if progress {
        eprintln!(
            "pretrain: {} solved starts in {:.1} s{}",
            examples.len(),
            t.elapsed().as_secs_f64(),
            if failed > 0 {
                format!(" ({failed} left out: the expert failed from every draw)")
            } else {
                String::new()
            }
        );
    }
    let held = examples.split_off(
        examples
            .len()
            .saturating_sub(HELD_OUT.min(examples.len() / 2)),
    );
    let paths = PretrainPaths {
        out: out.to_path_buf(),
        log,
    };
    Ok(run_pretrain(
        &mut policy,
        task,
        &examples,
        &held,
        cfg,
        &paths,
        resume,
        progress,
    )?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sys = parse_system(&args.system)?;
    let task = Task::from_system(sys);
    let (train, eval) = read_data(&args.data, task.name())?;
    let cfg: PretrainConfig = layered(
        PretrainConfig::preset(parse_preset(&args.preset)?, task.name(), true),
        args.config.as_deref(),
    )?;
    if cfg.total_steps() == 0 {
        return Err(input_error(
            "--config: steps = 0 and map_steps = 0 mean no pretraining",
        ));
    }
    config::validate_pretrain(&cfg).map_err(|e| input_error(e.to_string()))?;
    let start = super::guard::stage_out(&args.out, "pretraining", &cfg, args.resume, args.force)?;
    let report = pretrain_stage(
        &task,
        &train,
        &eval,
        &cfg,
        &args.out,
        args.log.clone().unwrap_or_else(|| {
            llmctrl_train::stage_dir::log(&args.out, llmctrl_train::stage_dir::Stage::Pretrain)
        }),
        start == super::guard::Start::Resume,
        !args.json,
    )?;
    if args.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "pretrain {}: {} steps on {} solved starts in {:.1} s, train loss {:.4}, eval loss {:.4}, parse {:.1} %, control error {:.4}, final error {:.4} (zero control {:.4})",
            task.name(),
            report.steps,
            report.corpus,
            report.wall_s,
            report.final_train_loss,
            report.eval.loss,
            100.0 * report.eval.parse_success,
            report.eval.control_mae,
            report.eval.final_error_mean,
            report.eval.zero_final_error_mean,
        );
        println!("pretrained model saved to {}", report.policy_dir.display());
    }
    Ok(())
}
