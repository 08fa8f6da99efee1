//! The layout of a stage directory (`pretrain/`, `sft/`, `grpo/` of a run, or the `--out` of
//! `llmctrl sft`, `grpo` and `pretrain`), in one place:
//!
//! ```text
//! <stage>/
//!   config.toml      the stage's config (SftConfig, GrpoConfig, PretrainConfig)
//!   checkpoint/      the latest checkpoint (checkpoint.prev/ while a new one is renamed in)
//!   base/            the fresh built-in model training started from (its tokenizer and weights)
//!   model/           the trained policy, trained in full (a HF directory)
//!   adapter/         or the trained LoRA adapter (PEFT), naming its base model
//!   report.json      written last: the stage has finished
//!   logs/            the log of a stage command run on its own (`llmctrl sft --out DIR`);
//!                    a run keeps its stages' logs in its own logs/ instead
//! ```

use std::path::{Path, PathBuf};

/// A training stage, named as its directory in a run and its log.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    Pretrain,
    Sft,
    Grpo,
}

impl Stage {
    /// The three stages in the order a run trains them.
    pub const ALL: [Stage; 3] = [Stage::Pretrain, Stage::Sft, Stage::Grpo];

    /// The stage called `name` ([`Stage::name`]).
    pub fn from_name(name: &str) -> Option<Stage> {
        Stage::ALL.into_iter().find(|s| s.name() == name)
    }

    /// The stage's name: its directory in a run, its log's stem, its label in the output.
    pub fn name(self) -> &'static str {
        match self {
            Stage::Pretrain => "pretrain",
            Stage::Sft => "sft",
            Stage::Grpo => "grpo",
        }
    }

    /// The file name of the stage's JSONL log (`sft.jsonl`).
    pub fn log_name(self) -> String {
        format!("{}.jsonl", self.name())
    }
}

/// The stage's config, written before training starts.
pub const CONFIG_FILE: &str = "config.toml";
/// The stage's report, written when it has finished.
pub const REPORT_FILE: &str = "report.json";
/// The latest checkpoint.
pub const CHECKPOINT_DIR: &str = "checkpoint";
/// The fresh built-in model a stage began with (kept so a resume finds the same one).
pub const BASE_DIR: &str = "base";
/// A policy trained in full: a HF directory.
pub const MODEL_DIR: &str = "model";
/// A policy trained with LoRA: a PEFT adapter.
pub const ADAPTER_DIR: &str = "adapter";

/// Where a training stage writes: its stage directory and its JSONL log.
#[derive(Debug, Clone)]
pub struct StagePaths {
    /// The stage directory: `checkpoint/`, the saved policy and `report.json`.
    pub out: PathBuf,
    /// The JSONL log (`logs/<stage>.jsonl`).
    pub log: PathBuf,
}

impl StagePaths {
    pub fn checkpoint(&self) -> PathBuf {
        checkpoint(&self.out)
    }
    pub fn report(&self) -> PathBuf {
        report(&self.out)
    }
}

/// `dir/config.toml`.
pub fn config(dir: &Path) -> PathBuf {
    dir.join(CONFIG_FILE)
}

/// `dir/report.json`.
pub fn report(dir: &Path) -> PathBuf {
    dir.join(REPORT_FILE)
}

/// `dir/checkpoint/`.
pub fn checkpoint(dir: &Path) -> PathBuf {
    dir.join(CHECKPOINT_DIR)
}

/// The default log of `stage` run on its own into `dir`: `dir/logs/<stage>.jsonl`.
pub fn log(dir: &Path, stage: Stage) -> PathBuf {
    dir.join("logs").join(stage.log_name())
}

/// Whether the stage in `dir` has finished (its `report.json` exists).
pub fn finished(dir: &Path) -> bool {
    report(dir).exists()
}
