//! `llmctrl run`: the whole pipeline for one system or all four — data → SFT → GRPO → eval →
//! report — each stage skipped when its output already exists, so an interrupted run
//! continues where it stopped.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use llmctrl_eval::{EvalOptions, RunDir, Stage};
use llmctrl_tasks::{GenerateOptions, Task};
use llmctrl_train::config::{GrpoConfig, Preset, PretrainConfig, SftConfig};
use llmctrl_train::stage_dir;
use serde::Serialize;

use super::stages::{banner, train_stages, trained_controllers, Training};
use crate::args::{layered, parse_preset, read_data, SystemValue};
use crate::input::{input_error, load_system, LoadedSystem, SystemFile};

#[derive(clap::Args)]
pub struct Args {
    /// A built-in system name, a system file such as examples/systems/pendulum.toml
    /// (docs/systems.md), or `all` for the four built-in systems (one run directory each).
    #[arg(long, default_value = "double_integrator", value_parser = SystemValue { all: true })]
    pub system: String,
    /// smoke (seconds: a plumbing check), quick (the CPU default), long (about an hour per
    /// system on a CPU) or paper (the paper's steps).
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
    /// With `--system all`: after the four runs, train one model on their data together
    /// (`OUT/joint`), evaluate it on each system's eval states and compare it with each
    /// system's own model (`OUT/joint/comparison.md`).
    #[arg(long)]
    pub joint: bool,
}

/// Eval-split states evaluated per controller.
fn eval_states(args: &Args, preset: Preset) -> usize {
    args.eval_states.unwrap_or(match preset {
        Preset::Smoke => 4,
        Preset::Quick | Preset::Long => 100,
        Preset::Paper => 200,
    })
}

/// The config a run records for one stage: the one it asked for, or, for a stage whose
/// directory was finished before the run began (copied in from another run), the stage's own
/// `config.toml`, as it wrote it.
#[derive(Serialize)]
#[serde(untagged)]
enum StageConfig<'a, T> {
    Requested(&'a T),
    Recorded(toml::Table),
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
    /// Stages whose directory was already finished when the run began (copied in): the run
    /// did not train them, and records the config in their own `config.toml`.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    copied: Vec<&'static str>,
    /// Of the copied stages, those without a readable `config.toml`: the config recorded for
    /// them is the one this run asked for, not the one that trained them.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    unrecorded: Vec<&'static str>,
    pretrain: StageConfig<'a, PretrainConfig>,
    sft: StageConfig<'a, SftConfig>,
    grpo: StageConfig<'a, GrpoConfig>,
}

/// The stages of `run` that were finished before the run began: on its first start, every
/// finished stage it would train; later, the ones its `config.toml` lists as copied.
fn copied_stages(run: &RunDir, pretrained: bool) -> anyhow::Result<Vec<Stage>> {
    let path = run.config();
    let Ok(text) = std::fs::read_to_string(&path) else {
        return Ok(Stage::ALL
            .into_iter()
            .filter(|s| *s != Stage::Pretrain || pretrained)
            .filter(|s| stage_dir::finished(&run.stage(*s)))
            .collect());
    };
    let saved: toml::Table =
        toml::from_str(&text).map_err(|e| input_error(format!("{}: {e}", path.display())))?;
    Ok(saved
        .get("copied")
        .and_then(|v| v.as_array())
        .into_iter()
        .flatten()
        .filter_map(|v| v.as_str().and_then(Stage::from_name))
        .collect())
}

/// The config `stage` recorded in its own directory, when it has a readable one.
fn recorded_config(run: &RunDir, stage: Stage) -> Option<toml::Table> {
    let text = std::fs::read_to_string(stage_dir::config(&run.stage(stage))).ok()?;
    toml::from_str(&text).ok()
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let preset = parse_preset(&args.preset)?;
    if args.out.exists() && !args.out.is_dir() {
        return Err(input_error(format!(
            "--out {} is a file; `run` writes a directory (config.toml, data/, sft/, grpo/, eval/, report/, …)",
            args.out.display()
        )));
    }
    if args.joint && args.system != "all" {
        return Err(input_error(format!(
            "--joint trains one model for all four systems: it needs --system all (got --system {})",
            args.system
        )));
    }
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
    if args.joint {
        let dir = args.out.join(super::joint::JOINT_DIR);
        super::joint::run_joint(
            &args,
            preset,
            &llmctrl_control::systems::NAMES,
            eval_states(&args, preset),
        )
        .with_context(|| format!("joint run in {}", dir.display()))?;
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

/// The three stage configs of a run: the preset for `name` (a system, or the joint run's
/// name), the run's seed, and the `--*-config` overlays.
pub fn stage_configs(
    args: &Args,
    preset: Preset,
    name: &str,
) -> anyhow::Result<(PretrainConfig, SftConfig, GrpoConfig)> {
    let full = args.model == "tiny";
    Ok((
        layered(
            PretrainConfig {
                seed: args.seed,
                ..PretrainConfig::preset(preset, name, full)
            },
            args.pretrain_config.as_deref(),
        )?,
        layered(
            SftConfig {
                seed: args.seed,
                ..SftConfig::preset(preset, name, full)
            },
            args.sft_config.as_deref(),
        )?,
        layered(
            GrpoConfig {
                seed: args.seed,
                ..GrpoConfig::preset(preset, name, full)
            },
            args.grpo_config.as_deref(),
        )?,
    ))
}

fn run_one(args: &Args, preset: Preset, loaded: LoadedSystem, dir: &Path) -> anyhow::Result<()> {
    let run = RunDir::new(dir);
    let system = loaded.sys.name();
    let task = Task::from_system(loaded.sys);
    let full = args.model == "tiny";
    let (pretrain_cfg, sft_cfg, grpo_cfg) = stage_configs(args, preset, system)?;
    let samples = args
        .samples
        .unwrap_or(if preset == Preset::Smoke { 40 } else { 2000 });
    let eval_states = eval_states(args, preset);
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let pretrained = full && pretrain_cfg.total_steps() > 0;
    let first_start = !run.config().exists();
    let copied = copied_stages(&run, pretrained)?;
    let mut unrecorded = Vec::new();
    let mut recorded = |stage: Stage| -> Option<toml::Table> {
        if !copied.contains(&stage) {
            return None;
        }
        let t = recorded_config(&run, stage);
        if t.is_none() {
            unrecorded.push(stage.name());
        }
        if first_start {
            eprintln!(
                "note: {} was finished before this run began: it is kept, and {}",
                run.stage(stage).display(),
                if t.is_some() {
                    "config.toml records the config it was trained with (its own config.toml)"
                } else {
                    "it has no config.toml: the run's config.toml lists it as unrecorded"
                }
            );
        }
        t
    };
    let pretrain = match recorded(Stage::Pretrain) {
        Some(t) => StageConfig::Recorded(t),
        None => StageConfig::Requested(&pretrain_cfg),
    };
    let sft = match recorded(Stage::Sft) {
        Some(t) => StageConfig::Recorded(t),
        None => StageConfig::Requested(&sft_cfg),
    };
    let grpo = match recorded(Stage::Grpo) {
        Some(t) => StageConfig::Recorded(t),
        None => StageConfig::Requested(&grpo_cfg),
    };
    let cfg = RunConfig {
        system,
        system_file: loaded.file.as_ref().map(|f| f.path.as_str()),
        preset: &args.preset,
        model: &args.model,
        samples,
        seed: args.seed,
        eval_states,
        copied: copied.iter().map(|s| s.name()).collect(),
        unrecorded,
        pretrain,
        sft,
        grpo,
    };
    // A run directory continues only the run it holds: other settings would mix two runs'
    // stages in one report.
    crate::guard::same_config(&run.config(), &cfg)?;
    if let Some(file) = &loaded.file {
        keep_system_file(file, &run)?;
    }
    llmctrl_train::checkpoint::write_atomic(&run.config(), toml::to_string(&cfg)?.as_bytes())?;
    let mut times: Vec<(&str, f64)> = Vec::new();

    let data_dir = run.data();
    if !data_dir.join(llmctrl_tasks::dataset::EVAL_FILE).exists() {
        banner("", "data", &run);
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
    times.extend(train_stages(
        &Training {
            tasks: &task,
            model: &args.model,
            pretrained,
            train: &train,
            eval: &eval,
            pretrain: &pretrain_cfg,
            sft: &sft_cfg,
            grpo: &grpo_cfg,
            // The smoke preset is a plumbing check: its few SFT steps cannot reach the gate.
            ignore_gate: args.ignore_gate || preset == Preset::Smoke,
            label: "",
        },
        &run,
    )?);
    let base = (!full).then_some(args.model.as_str());

    let eval_dir = run.eval();
    if !eval_dir.join(llmctrl_eval::output::SUMMARY_FILE).exists() {
        banner("", "eval", &run);
        let t = Instant::now();
        let controllers = trained_controllers(&run, base, "", sft_cfg.eval_max_new_tokens)?;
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
    banner("", "report", &run);
    let files = llmctrl_eval::write_report(dir)?;
    for (s, secs) in &times {
        eprintln!("time {s}: {secs:.1} s");
    }
    println!("{}: report in {}", system, files.html.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A finished stage copied into a fresh run directory is recorded with its own config,
    /// not the preset's; one without a config says so; later starts keep to the first.
    #[test]
    fn a_copied_stage_is_recorded_with_its_own_config() {
        let root = std::env::temp_dir().join(format!("llmctrl-run-copied-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let run = RunDir::new(&root);
        let sft = run.stage(Stage::Sft);
        std::fs::create_dir_all(&sft).unwrap();
        std::fs::write(stage_dir::report(&sft), "{}").unwrap();
        std::fs::write(stage_dir::config(&sft), "steps = 7\nlr = 0.5\n").unwrap();
        assert_eq!(copied_stages(&run, true).unwrap(), vec![Stage::Sft]);
        let t = recorded_config(&run, Stage::Sft).unwrap();
        assert_eq!(t["steps"].as_integer(), Some(7));
        // The pretraining is not counted when the run does not pretrain.
        let pre = run.stage(Stage::Pretrain);
        std::fs::create_dir_all(&pre).unwrap();
        std::fs::write(stage_dir::report(&pre), "{}").unwrap();
        assert_eq!(copied_stages(&run, false).unwrap(), vec![Stage::Sft]);
        assert!(recorded_config(&run, Stage::Pretrain).is_none());
        // Once the run has a config.toml, its list decides, whatever is finished since.
        std::fs::write(run.config(), "copied = [\"sft\"]\n").unwrap();
        assert_eq!(copied_stages(&run, true).unwrap(), vec![Stage::Sft]);
        std::fs::write(run.config(), "system = \"double_integrator\"\n").unwrap();
        assert!(copied_stages(&run, true).unwrap().is_empty());
        std::fs::remove_dir_all(&root).unwrap();
    }
}
