//! The flag groups several commands share, flattened into each (`#[command(flatten)]`), with
//! the parsing of their values: one help text and one check per flag.
//!
//! - [`SystemArgs`]: `--system`, a built-in system or a system file.
//! - [`ModelArgs`]: `--model` and `--adapter` of the commands that run one model.
//! - [`DecodingArgs`]: how `eval` and `control` have a model answer.
//! - [`StageArgs`]: the data, output, config and restart flags of `pretrain`, `sft` and `grpo`.

use std::ffi::OsStr;
use std::path::{Path, PathBuf};

use anyhow::Context;
use clap::builder::{PossibleValue, TypedValueParser};
use llmctrl_control::system::System;
use llmctrl_eval::{Decoding, ModelPolicy, PromptStyle};
use llmctrl_tasks::{read_jsonl, Record};
use llmctrl_train::config::Preset;
use llmctrl_train::stage_dir::{self, Stage};
use llmctrl_train::Policy;

use crate::guard;
use crate::input::{input_error, load_system, LoadedSystem};

/// The value of a `--system` flag: any text, checked when the command loads it (a built-in
/// name, or a system file: docs/systems.md). Its `--help` lists the built-in systems; a file
/// is read by [`load_system`], so a typo in a name and a missing file get one message.
#[derive(Clone, Copy, Debug, Default)]
pub struct SystemValue {
    /// `run` also takes `all`: the four built-in systems.
    pub all: bool,
}

impl TypedValueParser for SystemValue {
    type Value = String;

    fn parse_ref(
        &self,
        cmd: &clap::Command,
        arg: Option<&clap::Arg>,
        value: &OsStr,
    ) -> Result<String, clap::Error> {
        clap::builder::StringValueParser::new().parse_ref(cmd, arg, value)
    }

    fn possible_values(&self) -> Option<Box<dyn Iterator<Item = PossibleValue> + '_>> {
        let builtins = llmctrl_control::systems::NAMES
            .iter()
            .map(PossibleValue::new);
        let all = self.all.then(|| PossibleValue::new("all"));
        Some(Box::new(builtins.chain(all)))
    }
}

/// `--system`.
#[derive(clap::Args, Debug, Clone)]
pub struct SystemArgs {
    /// The system: a built-in name (`llmctrl systems` shows their equations, bounds and
    /// horizons) or a system file such as examples/systems/pendulum.toml (docs/systems.md).
    #[arg(long, value_parser = SystemValue::default())]
    pub system: String,
}

impl SystemArgs {
    /// The system and, for a system file, its text.
    pub fn load(&self) -> anyhow::Result<LoadedSystem> {
        load_system(&self.system)
    }

    /// The system alone.
    pub fn system(&self) -> anyhow::Result<Box<dyn System>> {
        self.load().map(|l| l.sys)
    }
}

/// `--model` and `--adapter` of a command that runs one model.
#[derive(clap::Args, Debug, Clone)]
pub struct ModelArgs {
    /// The model: a trained policy (the model/ directory of a stage, e.g. runs/x/grpo/model),
    /// any HF model directory (config.json, *.safetensors, tokenizer.json), a .gguf file
    /// (llama architecture), or `tiny` (the built-in architecture with random weights: noise,
    /// for trying the command).
    #[arg(long)]
    pub model: String,
    /// A LoRA adapter directory in the PEFT layout (adapter_config.json,
    /// adapter_model.safetensors) to apply on top of the model, e.g. runs/x/sft/adapter.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
}

impl ModelArgs {
    /// The model through the one loader (`tiny`: random weights from `seed`, its tokenizer
    /// trained on `tiny_corpus`).
    pub fn load(&self, tiny_corpus: &[String], seed: u64) -> anyhow::Result<Policy> {
        crate::model::load(&self.model, self.adapter.as_deref(), tiny_corpus, seed)
    }

    /// The default name of the model: its adapter's or its own directory name.
    pub fn default_name(&self) -> String {
        default_name(&self.model, self.adapter.as_deref())
    }
}

/// The default name of model `spec` (with `adapter`): the adapter's or the model's directory
/// name.
pub fn default_name(spec: &str, adapter: Option<&Path>) -> String {
    let from = adapter.unwrap_or_else(|| Path::new(spec));
    from.file_stem()
        .map(|s| s.to_string_lossy().to_string())
        .filter(|s| !s.is_empty() && s != "." && s != "..")
        .unwrap_or_else(|| "model".into())
}

/// How a model answers a prompt in `eval` and `control`.
#[derive(clap::Args, Debug, Clone)]
pub struct DecodingArgs {
    /// Sample the answers (temperature --temperature, min-p 0.1, seeded by --seed) instead of
    /// decoding greedily.
    #[arg(long)]
    pub sample: bool,
    /// Sampling temperature with --sample (> 0).
    #[arg(long, default_value_t = 1.0)]
    pub temperature: f64,
    /// Seed of the sampler with --sample and of the random `tiny` weights (and, in `eval`, of
    /// the sensor and process noise).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Most new tokens per answer.
    #[arg(long, default_value_t = 768)]
    pub max_tokens: usize,
    /// Wrap prompts in the model's ChatML template (system and user turns) instead of plain
    /// text; use it for chat models the run did not train.
    #[arg(long)]
    pub chat: bool,
}

impl DecodingArgs {
    /// Refuses a temperature the sampler cannot use.
    pub fn check(&self) -> anyhow::Result<()> {
        if self.sample && !(self.temperature > 0.0 && self.temperature.is_finite()) {
            return Err(input_error(format!(
                "--temperature {}: expected a number > 0",
                self.temperature
            )));
        }
        Ok(())
    }

    /// `policy` answering as these flags say.
    pub fn apply(&self, policy: ModelPolicy) -> ModelPolicy {
        let policy = policy
            .with_max_new_tokens(self.max_tokens)
            .with_prompt_style(if self.chat {
                PromptStyle::Chat
            } else {
                PromptStyle::Plain
            });
        if !self.sample {
            return policy;
        }
        policy.with_decoding(Decoding::Sampled {
            temperature: self.temperature,
            min_p: 0.1,
            top_p: 1.0,
            seed: self.seed,
        })
    }
}

/// The flags of a training stage run on its own (`pretrain`, `sft`, `grpo`).
#[derive(clap::Args, Debug, Clone)]
pub struct StageArgs {
    /// Directory with train.jsonl and eval.jsonl (from `llmctrl data`): the states to train
    /// and evaluate on.
    #[arg(long)]
    pub data: PathBuf,
    /// The stage directory to write: config.toml, checkpoint/, the trained policy (model/ or
    /// adapter/), report.json, and logs/ unless --log says otherwise.
    #[arg(long)]
    pub out: PathBuf,
    /// TOML file whose keys override the preset (unknown keys are errors; the keys are the
    /// fields of the stage's config, written to OUT/config.toml).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The preset the config starts from: smoke (seconds: a plumbing check), quick (minutes
    /// on a CPU), long (about an hour per system on a CPU) or paper (the paper's steps).
    #[arg(long, default_value = "quick")]
    pub preset: String,
    /// Continue the interrupted run in OUT from OUT/checkpoint (its config must be the one it
    /// started with).
    #[arg(long)]
    pub resume: bool,
    /// Start over in an OUT that holds a finished or interrupted run of this stage.
    #[arg(long)]
    pub force: bool,
    /// Where the JSONL log goes (default: OUT/logs/<stage>.jsonl).
    #[arg(long)]
    pub log: Option<PathBuf>,
    /// Print the stage's report as JSON instead of a summary line.
    #[arg(long)]
    pub json: bool,
}

impl StageArgs {
    /// `--preset`.
    pub fn preset(&self) -> anyhow::Result<Preset> {
        parse_preset(&self.preset)
    }

    /// The preset's config `preset` with the keys of `--config` laid over it.
    pub fn config<T>(&self, preset: T) -> anyhow::Result<T>
    where
        T: serde::Serialize + for<'de> serde::Deserialize<'de>,
    {
        layered(preset, self.config.as_deref())
    }

    /// The train and eval records of `--data`, checked to belong to `system`.
    pub fn read_data(&self, system: &str) -> anyhow::Result<(Vec<Record>, Vec<Record>)> {
        read_data(&self.data, system)
    }

    /// Checks `--out` for `stage` (`what` names it in messages) run with `cfg`, clearing it
    /// under `--force`; returns whether training resumes and where the log goes.
    pub fn start<T: serde::Serialize>(
        &self,
        stage: Stage,
        what: &str,
        cfg: &T,
    ) -> anyhow::Result<(bool, PathBuf)> {
        let start = guard::stage_out(&self.out, what, cfg, self.resume, self.force)?;
        let log = self
            .log
            .clone()
            .unwrap_or_else(|| stage_dir::log(&self.out, stage));
        Ok((start == guard::Start::Resume, log))
    }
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

/// `--preset`: smoke, quick, long or paper.
pub fn parse_preset(s: &str) -> anyhow::Result<Preset> {
    Preset::parse(s).map_err(|e| input_error(format!("--preset: {e}")))
}

#[cfg(test)]
mod tests {
    use super::*;
    use llmctrl_train::config::SftConfig;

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
