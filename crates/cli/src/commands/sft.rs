//! `llmctrl sft`: supervised fine-tuning on a system's demonstrations.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::task_set::shuffled_union;
use llmctrl_tasks::{Record, Task, Tasks};
use llmctrl_train::config::{self, SftConfig};
use llmctrl_train::policy::load_policy;
use llmctrl_train::stage_dir::Stage;
use llmctrl_train::{run_sft, Policy, SftPaths, SftReport};

use crate::args::{StageArgs, SystemArgs};
use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    /// `tiny` (built in, trained from scratch on all parameters), a HF directory or a .gguf
    /// file (LoRA).
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// Start `tiny` from a pretrained model (the `model/` directory `llmctrl pretrain` wrote)
    /// instead of random weights.
    #[arg(long)]
    pub init: Option<PathBuf>,
    #[command(flatten)]
    pub stage: StageArgs,
}

/// The policy to fine-tune: a fresh `tiny` (kept in OUT/base so a resume finds the same
/// tokenizer and initial weights), a `tiny` pretrained by `llmctrl pretrain` (`init`, its
/// `model/` directory), or a pretrained model.
#[allow(clippy::too_many_arguments)]
pub fn base_policy(
    model: &str,
    init: Option<&Path>,
    spec: &llmctrl_lm::TinySpec,
    train: &[Record],
    out: &Path,
    seed: u64,
    resume: bool,
    device: &Device,
) -> anyhow::Result<Policy> {
    if model != "tiny" {
        return crate::model::load_base("--model", model);
    }
    if let Some(dir) = init {
        let spec = dir.display().to_string();
        if !dir.join("config.json").exists() {
            return Err(input_error(format!(
                "--init: {spec} holds no pretrained model (expected {spec}/config.json from `llmctrl pretrain`)"
            )));
        }
        return crate::model::load_base("--init", &spec);
    }
    let base_dir = out.join("base");
    if resume && base_dir.join("config.json").exists() {
        // Its `base` names base/, as the adapter config of a LoRA on it must.
        let p = load_policy(&base_dir.display().to_string(), None, &[], 0, device)?;
        return Ok(p);
    }
    let corpus: Vec<String> = train
        .iter()
        .flat_map(|r| [r.prompt.clone(), r.completion.clone()])
        .collect();
    let p = Policy::tiny_with(&corpus, spec, seed, device)?;
    llmctrl_lm::save_pretrained(&p.model, &p.tok, &base_dir)
        .context("saving the tiny base model")?;
    Ok(Policy {
        base: base_dir.display().to_string(),
        ..p
    })
}

/// The SFT stage: the base policy, prepared for training, fine-tuned into `out`.
#[allow(clippy::too_many_arguments)]
pub fn sft_stage(
    tasks: &dyn Tasks,
    model: &str,
    init: Option<&Path>,
    train: &[Record],
    eval: &[Record],
    cfg: &SftConfig,
    out: &Path,
    log: PathBuf,
    resume: bool,
    progress: bool,
) -> anyhow::Result<SftReport> {
    let device = Device::Cpu;
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    let mut policy = base_policy(
        model,
        init,
        &llmctrl_lm::TinySpec::default(),
        train,
        out,
        cfg.seed,
        resume,
        &device,
    )?;
    llmctrl_train::checkpoint::write_atomic(
        &llmctrl_train::stage_dir::config(out),
        toml::to_string(cfg)?.as_bytes(),
    )?;
    policy.prepare_training(cfg.lora.as_ref(), cfg.seed)?;
    let paths = SftPaths {
        out: out.to_path_buf(),
        log,
    };
    let replay = replay_corpus(tasks, model, eval, cfg, progress)?;
    Ok(run_sft(
        &mut policy,
        tasks,
        train,
        eval,
        &replay,
        cfg,
        &paths,
        resume,
        progress,
    )?)
}

/// The starts of `task`'s records in `eval`: what a corpus of that system must leave out.
pub fn eval_starts(eval: &[Record], task: &Task) -> Vec<Vec<f64>> {
    eval.iter()
        .filter(|r| r.system == task.name())
        .map(|r| r.initial_state.clone())
        .collect()
}

/// The compact examples SFT replays (`cfg.replay` per micro-batch): the first of the
/// pretraining corpus of the same seed, eval states excluded; none for a pretrained model.
/// A joint run replays an equal share of each system's, in a seeded order.
fn replay_corpus(
    tasks: &dyn Tasks,
    model: &str,
    eval: &[Record],
    cfg: &SftConfig,
    progress: bool,
) -> anyhow::Result<Vec<llmctrl_tasks::CompactExample>> {
    if cfg.replay == 0 || model != "tiny" {
        return Ok(Vec::new());
    }
    let wanted = (cfg.replay * cfg.grad_accumulation * cfg.steps).clamp(1, 4096);
    let all = tasks.all();
    let mut lists = Vec::with_capacity(all.len());
    for task in &all {
        let exclude = eval_starts(eval, task);
        let (examples, _) = llmctrl_tasks::corpus::generate(
            task,
            &llmctrl_tasks::CorpusOptions {
                samples: wanted.div_ceil(all.len()),
                seed: cfg.seed,
                progress,
                ..llmctrl_tasks::CorpusOptions::default()
            },
            &exclude,
        )?;
        lists.push(examples);
    }
    Ok(match lists.len() {
        1 => lists.pop().unwrap_or_default(),
        _ => shuffled_union(lists, cfg.seed),
    })
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let task = Task::from_system(args.system.system()?);
    let stage = &args.stage;
    let (train, eval) = stage.read_data(task.name())?;
    let full = args.model == "tiny";
    let cfg: SftConfig = stage.config(SftConfig::preset(stage.preset()?, task.name(), full))?;
    config::validate_sft(&cfg).map_err(|e| input_error(e.to_string()))?;
    let (resume, log) = stage.start(Stage::Sft, "SFT", &cfg)?;
    let report = sft_stage(
        &task,
        &args.model,
        args.init.as_deref(),
        &train,
        &eval,
        &cfg,
        &stage.out,
        log,
        resume,
        !stage.json,
    )?;
    if stage.json {
        println!("{}", serde_json::to_string_pretty(&report)?);
    } else {
        let e = report.eval.as_ref();
        println!(
            "sft {}: {} steps in {:.1} s, train loss {:.4}, eval loss {:.4}, format compliance {:.1} % (gate {:.0} %: {}), parse {:.1} %, final error {:.4}",
            task.name(),
            report.steps,
            report.wall_s,
            report.final_train_loss,
            e.map_or(f64::NAN, |e| e.loss),
            100.0 * e.map_or(f64::NAN, |e| e.format_compliance),
            100.0 * report.format_gate,
            if report.gate_passed { "passed" } else { "NOT passed" },
            100.0 * e.map_or(f64::NAN, |e| e.parse_success),
            e.map_or(f64::NAN, |e| e.final_error_mean),
        );
        println!("policy saved to {}", report.policy_dir.display());
    }
    Ok(())
}
