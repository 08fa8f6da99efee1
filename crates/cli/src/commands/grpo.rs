//! `llmctrl grpo`: improve an SFT policy by GRPO in simulation.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::{Record, Task, Tasks};
use llmctrl_train::config::{self, GrpoConfig};
use llmctrl_train::stage_dir::Stage;
use llmctrl_train::{run_grpo, GrpoPaths, GrpoReport, Policy};

use crate::args::{StageArgs, SystemArgs};
use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// The base model of the SFT stage: `tiny`, a HF directory or a .gguf file.
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// The SFT output directory (its adapter/ or model/).
    #[arg(long)]
    pub adapter: PathBuf,
    /// Train even if the SFT policy did not reach the format gate.
    #[arg(long)]
    pub ignore_gate: bool,
    #[command(flatten)]
    pub stage: StageArgs,
}

/// The GRPO stage: the SFT policy in `sft_dir` (checked against the format gate unless
/// `ignore_gate`) improved into `out`, with the SFT policy as the frozen reference.
#[allow(clippy::too_many_arguments)]
pub fn grpo_stage(
    tasks: &dyn Tasks,
    model: &str,
    sft_dir: &Path,
    train: &[Record],
    eval: &[Record],
    cfg: &GrpoConfig,
    out: &Path,
    log: PathBuf,
    resume: bool,
    ignore_gate: bool,
    progress: bool,
) -> anyhow::Result<GrpoReport> {
    config::validate_grpo(cfg).map_err(|e| input_error(e.to_string()))?;
    let sft = llmctrl_train::sft::read_report(sft_dir).map_err(|e| {
        input_error(format!(
            "--adapter: {e} (is it the output directory of `llmctrl sft`?)"
        ))
    })?;
    let compliance = sft.eval.as_ref().map_or(0.0, |e| e.format_compliance);
    if compliance < cfg.format_gate && !ignore_gate {
        return Err(input_error(format!(
            "the SFT policy's format compliance is {:.1} %, below the gate of {:.0} %; train SFT longer or pass --ignore-gate",
            100.0 * compliance,
            100.0 * cfg.format_gate
        )));
    }
    let device = Device::Cpu;
    let base = (model != "tiny").then_some(model);
    let mut policy = Policy::load_trained(sft_dir, base, &device)
        .map_err(|e| input_error(format!("--adapter: {e}")))?;
    // The frozen reference is the SFT policy as loaded (a deep copy: `Clone` shares weights).
    let reference = policy.model.deep_clone()?;
    // With an adapter only the adapter trains; a full model trains every weight.
    policy.model.set_all_trainable(!policy.lora);
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    llmctrl_train::checkpoint::write_atomic(
        &llmctrl_train::stage_dir::config(out),
        toml::to_string(cfg)?.as_bytes(),
    )?;
    let paths = GrpoPaths {
        out: out.to_path_buf(),
        log,
    };
    Ok(run_grpo(
        &mut policy,
        &reference,
        tasks,
        train,
        eval,
        cfg,
        &paths,
        resume,
        progress,
    )?)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let task = Task::from_system(args.system.system()?);
    let stage = &args.stage;
    let (train, eval) = stage.read_data(task.name())?;
    let full = args.model == "tiny";
    let cfg: GrpoConfig = stage.config(GrpoConfig::preset(stage.preset()?, task.name(), full))?;
    config::validate_grpo(&cfg).map_err(|e| input_error(e.to_string()))?;
    let (resume, log) = stage.start(Stage::Grpo, "GRPO", &cfg)?;
    let report = grpo_stage(
        &task,
        &args.model,
        &args.adapter,
        &train,
        &eval,
        &cfg,
        &stage.out,
        log,
        resume,
        args.ignore_gate,
        !stage.json,
    )?;
    if stage.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        println!(
            "grpo {}: {} steps in {:.1} s; eval reward {:.4} -> {:.4}, final error {:.4} -> {:.4}, format {:.1} % -> {:.1} %",
            task.name(),
            report.steps,
            report.wall_s,
            report.eval_reward_before,
            report.eval_reward_after,
            report.eval_final_error_before,
            report.eval_final_error_after,
            100.0 * report.eval_format_before,
            100.0 * report.eval_format_after
        );
        println!("policy saved to {}", report.policy_dir.display());
    }
    Ok(())
}
