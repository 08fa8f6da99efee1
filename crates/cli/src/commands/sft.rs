//! `llmctrl sft`: supervised fine-tuning on a system's demonstrations.

use std::path::{Path, PathBuf};

use anyhow::Context;
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::{read_jsonl, Record, Task};
use llmctrl_train::config::{self, Preset, SftConfig};
use llmctrl_train::policy::load_policy;
use llmctrl_train::{run_sft, Policy, SftPaths, SftReport};

use crate::input::{input_error, parse_system};

#[derive(clap::Args)]
pub struct Args {
    /// A built-in system name (see `llmctrl systems`) or a system file such as
    /// examples/systems/pendulum.toml (docs/systems.md).
    #[arg(long)]
    pub system: String,
    /// `tiny` (built in, trained from scratch on all parameters), a HF directory or a .gguf
    /// file (LoRA).
    #[arg(long, default_value = "tiny")]
    pub model: String,
    /// Directory with train.jsonl and eval.jsonl (from `llmctrl data`).
    #[arg(long)]
    pub data: PathBuf,
    /// Output directory: the trained policy, checkpoint/, report.json, config.toml, logs/.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file whose keys override the preset (unknown keys are errors).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Start `tiny` from a pretrained model (the `model/` directory `llmctrl pretrain` wrote)
    /// instead of random weights.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// smoke (seconds), quick (minutes on a CPU) or paper (the paper's steps).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Continue from out/checkpoint.
    #[arg(long)]
    pub resume: bool,
    /// Start over in an OUT that holds a finished or interrupted SFT run.
    #[arg(long)]
    pub force: bool,
    /// Where the JSONL log goes (default: OUT/logs/sft.jsonl).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Print the report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Reads `DIR/train.jsonl` and `DIR/eval.jsonl`, checking they belong to `system`.
pub fn read_data(dir: &Path, system: &str) -> anyhow::Result<(Vec<Record>, Vec<Record>)> {
    let read = |name: &str| -> anyhow::Result<Vec<Record>> {
        let p = dir.join(name);
        if !p.exists() {
            return Err(input_error(format!(
                "--data: {} does not exist (run `llmctrl data` first)",
                p.display()
            )));
        }
        let recs = read_jsonl(&p).map_err(|e| input_error(e.to_string()))?;
        if recs.is_empty() {
            return Err(input_error(format!(
                "{}: no records (an empty dataset: run `llmctrl data` to make one)",
                p.display()
            )));
        }
        if let Some(r) = recs.iter().find(|r| r.system != system) {
            return Err(input_error(format!(
                "{}: record {} is for {}, not {system}",
                p.display(),
                r.id,
                r.system
            )));
        }
        Ok(recs)
    };
    use llmctrl_tasks::dataset::{EVAL_FILE, TRAIN_FILE};
    Ok((read(TRAIN_FILE)?, read(EVAL_FILE)?))
}

/// The preset's config with the keys of `file` laid over it. The merge goes through JSON,
/// which keeps a preset's `None` as `null`: TOML has no null, so a round trip through TOML
/// would drop it and the field's serde default would come back (LoRA on the built-in model).
pub fn layered<T>(preset: T, file: Option<&Path>) -> anyhow::Result<T>
where
    T: serde::Serialize + for<'de> serde::Deserialize<'de>,
{
    let Some(path) = file else { return Ok(preset) };
    let text = std::fs::read_to_string(path)
        .map_err(|e| input_error(format!("--config {}: {e}", path.display())))?;
    let overlay: toml::Table = toml::from_str(&text)
        .map_err(|e| input_error(format!("--config {}: {e}", path.display())))?;
    let mut base = match serde_json::to_value(&preset).context("serialising the preset")? {
        serde_json::Value::Object(m) => m,
        _ => anyhow::bail!("a stage config serialises to a table"),
    };
    for (k, v) in overlay {
        if let Some(bad) = non_finite(&v) {
            return Err(input_error(format!(
                "--config {}: {k} holds {bad}: numbers must be finite",
                path.display()
            )));
        }
        let v = serde_json::to_value(v).context("converting the config")?;
        base.insert(k, v);
    }
    serde_json::from_value(serde_json::Value::Object(base))
        .map_err(|e| input_error(format!("--config {}: {e}", path.display())))
}

/// A NaN or infinite float anywhere in `v` (JSON, the merge's medium, has neither).
fn non_finite(v: &toml::Value) -> Option<f64> {
    match v {
        toml::Value::Float(x) if !x.is_finite() => Some(*x),
        toml::Value::Array(a) => a.iter().find_map(non_finite),
        toml::Value::Table(t) => t.values().find_map(non_finite),
        _ => None,
    }
}

pub fn parse_preset(s: &str) -> anyhow::Result<Preset> {
    Preset::parse(s).map_err(|e| input_error(format!("--preset: {e}")))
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
    task: &Task,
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
    let replay = replay_corpus(task, model, eval, cfg, progress)?;
    Ok(run_sft(
        &mut policy,
        task,
        train,
        eval,
        &replay,
        cfg,
        &paths,
        resume,
        progress,
    )?)
}

/// The compact examples SFT replays (`cfg.replay` per micro-batch): the first of the
/// pretraining corpus of the same seed, eval states excluded; none for a pretrained model.
fn replay_corpus(
    task: &Task,
    model: &str,
    eval: &[Record],
    cfg: &SftConfig,
    progress: bool,
) -> anyhow::Result<Vec<llmctrl_tasks::CompactExample>> {
    if cfg.replay == 0 || model != "tiny" {
        return Ok(Vec::new());
    }
    let exclude: Vec<Vec<f64>> = eval.iter().map(|r| r.initial_state.clone()).collect();
    let wanted = (cfg.replay * cfg.grad_accumulation * cfg.steps).clamp(1, 4096);
    let (examples, _) = llmctrl_tasks::corpus::generate(
        task,
        &llmctrl_tasks::CorpusOptions {
            samples: wanted,
            seed: cfg.seed,
            progress,
            ..llmctrl_tasks::CorpusOptions::default()
        },
        &exclude,
    )?;
    Ok(examples)
}

pub fn run(args: Args) -> anyhow::Result<()> {
    let sys = parse_system(&args.system)?;
    let task = Task::from_system(sys);
    let (train, eval) = read_data(&args.data, task.name())?;
    let full = args.model == "tiny";
    let cfg: SftConfig = layered(
        SftConfig::preset(parse_preset(&args.preset)?, task.name(), full),
        args.config.as_deref(),
    )?;
    config::validate_sft(&cfg).map_err(|e| input_error(e.to_string()))?;
    let start = super::guard::stage_out(&args.out, "SFT", &cfg, args.resume, args.force)?;
    let log = args.log.clone().unwrap_or_else(|| {
        llmctrl_train::stage_dir::log(&args.out, llmctrl_train::stage_dir::Stage::Sft)
    });
    let report = sft_stage(
        &task,
        &args.model,
        args.init.as_deref(),
        &train,
        &eval,
        &cfg,
        &args.out,
        log,
        start == super::guard::Start::Resume,
        !args.json,
    )?;
    if args.json {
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_config_file_keeps_the_presets_none() {
        let dir = std::env::temp_dir().join(format!("llmctrl-layered-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("sft.toml");
        std::fs::write(&file, "steps = 3\ncontrol_weight = 2.5\n").unwrap();
        let preset = SftConfig::preset(Preset::Quick, "double_integrator", true);
        assert!(preset.lora.is_none());
        let cfg: SftConfig = layered(preset.clone(), Some(&file)).unwrap();
        assert!(
            cfg.lora.is_none(),
            "a file that does not name lora turned it on"
        );
        assert_eq!((cfg.steps, cfg.control_weight), (3, 2.5));
        assert_eq!(cfg.lr, preset.lr);
        std::fs::write(&file, "lr = nan\n").unwrap();
        let err = layered(preset.clone(), Some(&file))
            .unwrap_err()
            .to_string();
        assert!(err.contains("lr") && err.contains("finite"), "{err}");
        std::fs::write(&file, "stepz = 3\n").unwrap();
        let err = layered(preset, Some(&file)).unwrap_err().to_string();
        assert!(err.contains("stepz"), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
