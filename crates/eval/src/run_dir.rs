//! The layout of a run directory (DESIGN.md §10), in one place: `llmctrl run` writes it, the
//! report and the smoke check read it.
//!
//! ```text
//! runs/<name>/
//!   config.toml      everything the run was made with (RunConfig in the CLI)
//!   system.toml      the copy of a system file (runs of a system read from a file only)
//!   data/            train.jsonl, eval.jsonl
//!   pretrain/        the built-in model's pretraining (a stage directory)
//!   sft/             SFT (a stage directory: config.toml, report.json, model/ or adapter/)
//!   grpo/            GRPO (a stage directory)
//!   logs/            pretrain.jsonl, sft.jsonl, grpo.jsonl
//!   eval/            summary.json, per_state.jsonl (or eval/<system>/ for several systems)
//!   report/          index.html, README.md, plots/
//! ```

use std::path::{Path, PathBuf};

pub use llmctrl_train::stage_dir::Stage;
use llmctrl_train::stage_dir::CONFIG_FILE;

use crate::output::SYSTEM_FILE;

/// A run directory (`runs/<name>`): the paths of everything in it.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct RunDir {
    root: PathBuf,
}

impl RunDir {
    pub fn new(root: impl Into<PathBuf>) -> Self {
        Self { root: root.into() }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    /// `config.toml`: the settings of the whole run.
    pub fn config(&self) -> PathBuf {
        self.root.join(CONFIG_FILE)
    }

    /// `system.toml`: the kept copy of the system file the run is of.
    pub fn system_file(&self) -> PathBuf {
        self.root.join(SYSTEM_FILE)
    }

    /// `data/`: the dataset (train.jsonl, eval.jsonl).
    pub fn data(&self) -> PathBuf {
        self.root.join("data")
    }

    /// The stage directory of `stage` (`pretrain/`, `sft/`, `grpo/`).
    pub fn stage(&self, stage: Stage) -> PathBuf {
        self.root.join(stage.name())
    }

    /// `logs/`: the training logs.
    pub fn logs(&self) -> PathBuf {
        self.root.join("logs")
    }

    /// `logs/<stage>.jsonl`.
    pub fn log(&self, stage: Stage) -> PathBuf {
        self.logs().join(stage.log_name())
    }

    /// `eval/`: the evaluation (summary.json, per_state.jsonl).
    pub fn eval(&self) -> PathBuf {
        self.root.join("eval")
    }

    /// `report/`: index.html, README.md and plots/.
    pub fn report(&self) -> PathBuf {
        self.root.join("report")
    }

    /// `report/plots/`.
    pub fn plots(&self) -> PathBuf {
        self.report().join("plots")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_layout_is_the_designs() {
        let run = RunDir::new("runs/x");
        let rel = |p: PathBuf| p.strip_prefix("runs/x").unwrap().display().to_string();
        assert_eq!(rel(run.config()), "config.toml");
        assert_eq!(rel(run.system_file()), "system.toml");
        assert_eq!(rel(run.data()), "data");
        assert_eq!(rel(run.stage(Stage::Pretrain)), "pretrain");
        assert_eq!(rel(run.stage(Stage::Sft)), "sft");
        assert_eq!(rel(run.stage(Stage::Grpo)), "grpo");
        assert_eq!(rel(run.log(Stage::Grpo)), "logs/grpo.jsonl");
        assert_eq!(rel(run.eval()), "eval");
        assert_eq!(rel(run.plots()), "report/plots");
    }
}
