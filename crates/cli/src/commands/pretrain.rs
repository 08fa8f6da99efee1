//! `llmctrl pretrain`: the built-in model's pretraining on many expert solutions in the
//! compact form (DESIGN.md §7), before its SFT on the reasoning format.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::task_set::shuffled_union;
use llmctrl_tasks::{corpus, CorpusOptions, Record, Task, Tasks};
use llmctrl_train::config::{self, PretrainConfig};
use llmctrl_train::stage_dir::Stage;
use llmctrl_train::{run_pretrain, Policy, PretrainPaths, PretrainReport};

use super::sft::{base_policy, eval_starts};
use crate::args::{StageArgs, SystemArgs};
use crate::input::input_error;

#[derive(clap::Args)]
pub struct Args {
    #[command(flatten)]
    pub system: SystemArgs,
    // The tokenizer is trained on --data's demonstrations, and no eval state enters the
    // corpus; OUT/model/ is the pretrained base for `sft --init`.
    #[command(flatten)]
    pub stage: StageArgs,
}

/// Corpus examples held out for the pretraining evaluation.
const HELD_OUT: usize = 256;

/// The pretraining stage: a fresh `tiny` (tokenizer from the demonstrations), the compact
/// corpus (eval states excluded), and the run into `out`. A joint run's corpus is an equal
/// share of `cfg.samples` from each system, in a seeded order; each system holds out its share.
#[allow(clippy::too_many_arguments)]
pub fn pretrain_stage(
    tasks: &dyn Tasks,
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
    let t = std::time::Instant::now();
    let all = tasks.all();
    let n = all.len();
    let (mut train_lists, mut held_lists, mut failed) = (Vec::new(), Vec::new(), 0);
    for task in &all {
        let exclude = eval_starts(eval, task);
        let (mut examples, f) = corpus::generate(
            task,
            &CorpusOptions {
                samples: (cfg.samples + HELD_OUT).div_ceil(n),
                seed: cfg.seed,
                progress,
                ..CorpusOptions::default()
            },
            &exclude,
        )?;
        failed += f;
        let held = (HELD_OUT / n).min(examples.len() / 2);
        held_lists.push(examples.split_off(examples.len() - held));
        train_lists.push(examples);
    }
    let (examples, held) = match n {
        1 => (train_lists.concat(), held_lists.concat()),
        // The held-out checks read the first examples: one of each system in turn.
        _ => (
            shuffled_union(train_lists, cfg.seed),
            llmctrl_tasks::task_set::interleave(held_lists),
        ),
    };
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
    let paths = PretrainPaths {
        out: out.to_path_buf(),
        log,
    };
    Ok(run_pretrain(
        &mut policy,
        tasks,
        &examples,
        &held,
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
    let cfg: PretrainConfig =
        stage.config(PretrainConfig::preset(stage.preset()?, task.name(), true))?;
    if cfg.total_steps() == 0 {
        return Err(input_error(
            "--config: steps = 0 and map_steps = 0 mean no pretraining",
        ));
    }
    config::validate_pretrain(&cfg).map_err(|e| input_error(e.to_string()))?;
    let (resume, log) = stage.start(Stage::Pretrain, "pretraining", &cfg)?;
    let report = pretrain_stage(
        &task,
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
