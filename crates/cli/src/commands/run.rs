//! `llmctrl run`: the whole pipeline for one system or all four — data → SFT → GRPO → eval →
//! report — each stage skipped when its output already exists, so an interrupted run
//! continues where it stopped.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use llmctrl_eval::{Controller, EvalOptions, ModelPolicy, RunDir, Stage};
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::{GenerateOptions, Task};
use llmctrl_train::config::{GrpoConfig, Preset, PretrainConfig, SftConfig};
use llmctrl_train::{stage_dir, Policy};
use serde::Serialize;

use super::grpo::grpo_stage;
use super::pretrain::pretrain_stage;
use super::sft::sft_stage;
use crate::args::{layered, parse_preset, read_data, SystemValue};
use crate::input::{input_error, load_system, LoadedSystem, SystemFile};

#[derive(clap::Args)]
pub struct Args {
    /// A built-in system name, a system file such as examples/systems/pendulum.toml
    /// (docs/systems.md), or `all` for the four built-in systems (one run directory each).
    #[arg(long, default_value = "double_integrator", value_parser = SystemValue { all: true })]
    pub system: String,
    /// smoke (seconds: a plumbing check), quick (the CPU default) or paper (the paper's steps).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// `tiny` (built in, trained from scratch), a HF directory or a .gguf file (LoRA).
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// The run directory (`runs/<name>`); with `--system all`, one subdirectory per system.
    #[arg(long)]
    pub out: PathBuf,
    /// Dataset size (default: 2000, or 40 for smoke).
    #[arg(long)]
    pub samples: Option<usize>,
    /// Eval-split states evaluated per controller (default: smoke 4, quick 100, paper 200).
    #[arg(long)]
    pub eval_states: Option<usize>,
    /// TOML overrides for the pretraining stage (the built-in model only; `steps = 0` skips it).
    #[arg(long)]
    pub pretrain_config: Option<PathBuf>,
    /// TOML overrides for the SFT stage.
    #[arg(long)]
    pub sft_config: Option<PathBuf>,
    /// TOML overrides for the GRPO stage.
    #[arg(long)]
    pub grpo_config: Option<PathBuf>,
    /// Seed of every stage: the dataset, the model's initial weights, the sampling and the
    /// data order (each stage's `seed`; the same seed makes the same run).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Run GRPO even when SFT missed the format gate (implied by the smoke preset).
    #[arg(long)]
    pub ignore_gate: bool,
}

/// Everything a run was made with, written to `config.toml`.
#[derive(Serialize)]
struct RunConfig<'a> {
    system: &'a str,
    /// The system file as given to `--system` (its text is kept in the run directory as
    /// `system.toml`); absent for a built-in system.
    #[serde(skip_serializing_if = "Option::is_none")]
    system_file: Option<&'a str>,
    preset: &'a str,
    model: &'a str,
    samples: usize,
    seed: u64,
    eval_states: usize,
    pretrain: &'a PretrainConfig,
    sft: &'a SftConfig,
    grpo: &'a GrpoConfig,
}

fn stage(name: &str, run: &RunDir) {
    eprintln!("== {name} ({})", run.root().display());
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let preset = parse_preset(&args.preset)?;
    let systems: Vec<LoadedSystem> = if args.system == "all" {
        llmctrl_control::systems::NAMES
            .iter()
            .map(|s| load_system(s))
            .collect::<anyhow::Result<_>>()?
    } else {
        vec![load_system(&args.system)?]
    };
    let several = systems.len() > 1;
    for loaded in systems {
        let name = loaded.sys.name();
        let dir = if several {
            args.out.join(name)
        } else {
            args.out.clone()
        };
        run_one(&args, preset, loaded, &dir)
            .with_context(|| format!("run of {name} in {}", dir.display()))?;
    }
    Ok(())
}

/// Refuses to continue a run of a system file whose text has changed since the run began
/// (its data and models are of the old system), then keeps the text as `DIR/system.toml`.
fn keep_system_file(file: &SystemFile, run: &RunDir) -> anyhow::Result<()> {
    let copy = run.system_file();
    if let Ok(old) = std::fs::read_to_string(&copy) {
        if old != file.text {
            return Err(input_error(format!(
                "{} was started with another version of {} (its copy is {}): restore the file, or start over in another --out",
                run.root().display(),
                file.path,
                copy.display()
            )));
        }
        return Ok(());
    }
    llmctrl_train::checkpoint::write_atomic(&copy, file.text.as_bytes())?;
    Ok(())
}

fn run_one(args: &Args, preset: Preset, loaded: LoadedSystem, dir: &Path) -> anyhow::Result<()> {
    let run = RunDir::new(dir);
    let system = loaded.sys.name();
    let task = Task::from_system(loaded.sys);
    let full = args.model == "tiny";
    let pretrain_cfg: PretrainConfig = layered(
        PretrainConfig {
            seed: args.seed,
            ..PretrainConfig::preset(preset, system, full)
        },
        args.pretrain_config.as_deref(),
    )?;
    let sft_cfg: SftConfig = layered(
        SftConfig {
            seed: args.seed,
            ..SftConfig::preset(preset, system, full)
        },
        args.sft_config.as_deref(),
    )?;
    let grpo_cfg: GrpoConfig = layered(
        GrpoConfig {
            seed: args.seed,
            ..GrpoConfig::preset(preset, system, full)
        },
        args.grpo_config.as_deref(),
    )?;
    let samples = args
        .samples
        .unwrap_or(if preset == Preset::Smoke { 40 } else { 2000 });
    let eval_states = args.eval_states.unwrap_or(match preset {
        Preset::Smoke => 4,
        Preset::Quick | Preset::Long => 100,
        Preset::Paper => 200,
    });
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let cfg = RunConfig {
        system,
        system_file: loaded.file.as_ref().map(|f| f.path.as_str()),
        preset: &args.preset,
        model: &args.model,
        samples,
        seed: args.seed,
        eval_states,
        pretrain: &pretrain_cfg,
        sft: &sft_cfg,
        grpo: &grpo_cfg,
    };
    // A run directory continues only the run it holds: other settings would mix two runs'
    // stages in one report.
    super::guard::same_config(&run.config(), &cfg)?;
    if let Some(file) = &loaded.file {
        keep_system_file(file, &run)?;
    }
    llmctrl_train::checkpoint::write_atomic(&run.config(), toml::to_string(&cfg)?.as_bytes())?;
    let mut times: Vec<(&str, f64)> = Vec::new();

    let data_dir = run.data();
    if !data_dir.join(llmctrl_tasks::dataset::EVAL_FILE).exists() {
        stage("data", &run);
        let t = Instant::now();
        let data = task.generate(&GenerateOptions {
            samples,
            seed: args.seed,
            progress: true,
            ..GenerateOptions::default()
        })?;
        llmctrl_tasks::dataset::write_dataset(&data_dir, &data)?;
        times.push(("data", t.elapsed().as_secs_f64()));
    }
    let (train, eval) = read_data(&data_dir, system)?;
    let device = Device::Cpu;

    let pretrain_dir = run.stage(Stage::Pretrain);
    let pretrained = full && pretrain_cfg.total_steps() > 0;
    if pretrained && !stage_dir::finished(&pretrain_dir) {
        stage("pretrain", &run);
        let t = Instant::now();
        let resume = stage_dir::checkpoint(&pretrain_dir).exists();
        let r = pretrain_stage(
            &task,
            &train,
            &eval,
            &pretrain_cfg,
            &pretrain_dir,
            run.log(Stage::Pretrain),
            resume,
            true,
        )?;
        eprintln!(
            "pretrain: {} steps on {} solved starts, eval loss {:.4}, control error {:.4}, final error {:.4} (zero control {:.4}; parse {:.1} %)",
            r.steps,
            r.corpus,
            r.eval.loss,
            r.eval.control_mae,
            r.eval.final_error_mean,
            r.eval.zero_final_error_mean,
            100.0 * r.eval.parse_success
        );
        times.push(("pretrain", t.elapsed().as_secs_f64()));
    }
    let init = pretrained.then(|| pretrain_dir.join(stage_dir::MODEL_DIR));

    let sft_dir = run.stage(Stage::Sft);
    if !stage_dir::finished(&sft_dir) {
        stage("sft", &run);
        let t = Instant::now();
        let resume = stage_dir::checkpoint(&sft_dir).exists();
        let r = sft_stage(
            &task,
            &args.model,
            init.as_deref(),
            &train,
            &eval,
            &sft_cfg,
            &sft_dir,
            run.log(Stage::Sft),
            resume,
            true,
        )?;
        let e = r.eval.as_ref();
        eprintln!(
            "sft: format compliance {:.1} % (gate {}), eval loss {:.4}",
            100.0 * e.map_or(f64::NAN, |e| e.format_compliance),
            if r.gate_passed {
                "passed"
            } else {
                "not passed"
            },
            e.map_or(f64::NAN, |e| e.loss)
        );
        times.push(("sft", t.elapsed().as_secs_f64()));
    }
    let base = (!full).then_some(args.model.as_str());

    let grpo_dir = run.stage(Stage::Grpo);
    if !stage_dir::finished(&grpo_dir) {
        stage("grpo", &run);
        let t = Instant::now();
        let resume = stage_dir::checkpoint(&grpo_dir).exists();
        // The smoke preset is a plumbing check: its few SFT steps cannot reach the gate.
        let ignore_gate = args.ignore_gate || preset == Preset::Smoke;
        let r = grpo_stage(
            &task,
            &args.model,
            &sft_dir,
            &train,
            &eval,
            &grpo_cfg,
            &grpo_dir,
            run.log(Stage::Grpo),
            resume,
            ignore_gate,
            true,
        )?;
        eprintln!(
            "grpo: eval reward {:.4} -> {:.4}, final error {:.4} -> {:.4}, format {:.1} % -> {:.1} %",
            r.eval_reward_before, r.eval_reward_after, r.eval_final_error_before, r.eval_final_error_after, 100.0 * r.eval_format_before, 100.0 * r.eval_format_after
        );
        times.push(("grpo", t.elapsed().as_secs_f64()));
    }

    let eval_dir = run.eval();
    if !eval_dir.join(llmctrl_eval::output::SUMMARY_FILE).exists() {
        stage("eval", &run);
        let t = Instant::now();
        let mut controllers = vec![Controller::Expert, Controller::Zero];
        for trained in [Stage::Sft, Stage::Grpo] {
            let trained_dir = run.stage(trained);
            let p = Policy::load_trained(&trained_dir, base, &device)?;
            let source = trained_dir.display().to_string();
            controllers.push(Controller::model(
                ModelPolicy::new(trained.name(), &source, p.model, p.tok)
                    .with_max_new_tokens(sft_cfg.eval_max_new_tokens),
            ));
        }
        let evaluation = llmctrl_eval::evaluate(
            task.system(),
            &eval,
            &controllers,
            &EvalOptions {
                limit: Some(eval_states),
                progress: true,
                // Each model also behind the safety shield (rows `sft+shield`, `grpo+shield`).
                shield: Some(llmctrl_eval::shield::ShieldRule::default()),
                ..EvalOptions::default()
            },
        )?;
        llmctrl_eval::write(&evaluation, &eval_dir)?;
        times.push(("eval", t.elapsed().as_secs_f64()));
    }
    stage("report", &run);
    let files = llmctrl_eval::write_report(dir)?;
    for (s, secs) in &times {
        eprintln!("time {s}: {secs:.1} s");
    }
    println!("{}: report in {}", system, files.html.display());
    Ok(())
}
