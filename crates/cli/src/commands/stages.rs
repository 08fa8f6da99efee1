//! The training stages of a run (pretraining, SFT, GRPO, each skipped where finished) and the
//! evaluation of the two trained models: one system's `run` and the joint run (`run --system
//! all --joint`) both go through here, so the order, the resume rule and the printed lines
//! are written once.

use std::time::Instant;

use llmctrl_eval::{Controller, ModelPolicy, RunDir, Stage};
use llmctrl_lm::candle_core::Device;
use llmctrl_tasks::{Record, Tasks};
use llmctrl_train::config::{GrpoConfig, PretrainConfig, SftConfig};
use llmctrl_train::{stage_dir, Policy};

use super::grpo::grpo_stage;
use super::pretrain::pretrain_stage;
use super::sft::sft_stage;

/// What the three training stages of one run need.
pub struct Training<'a> {
    /// The task of each record (one system, or the joint run's several).
    pub tasks: &'a dyn Tasks,
    /// `tiny` or a base model's spec (`--model`).
    pub model: &'a str,
    /// Whether the pretraining stage runs (the built-in model with pretraining steps).
    pub pretrained: bool,
    pub train: &'a [Record],
    /// The eval states the stages' own checks read.
    pub eval: &'a [Record],
    pub pretrain: &'a PretrainConfig,
    pub sft: &'a SftConfig,
    pub grpo: &'a GrpoConfig,
    /// GRPO starts even when SFT missed its format gate.
    pub ignore_gate: bool,
    /// The run's name in the banners and result lines: empty for a system's own run,
    /// `joint` for the joint one.
    pub label: &'a str,
}

impl Training<'_> {
    /// `sft` or, for a labelled run, `sft (joint)`: the head of a stage's result line.
    fn head(&self, stage: &str) -> String {
        if self.label.is_empty() {
            stage.to_string()
        } else {
            format!("{stage} ({})", self.label)
        }
    }
}

/// The line that opens a stage of `run`: `== sft (DIR)`, or `== joint sft (DIR)` for a run
/// labelled `joint`.
pub fn banner(label: &str, stage: &str, run: &RunDir) {
    let sep = if label.is_empty() { "" } else { " " };
    eprintln!("== {label}{sep}{stage} ({})", run.root().display());
}

/// Runs each unfinished stage of `run` in turn (a stage with a checkpoint resumes from it).
/// Returns the wall time, in seconds, of each stage that ran here.
pub fn train_stages(t: &Training, run: &RunDir) -> anyhow::Result<Vec<(&'static str, f64)>> {
    let mut times = Vec::new();
    let pretrain_dir = run.stage(Stage::Pretrain);
    if t.pretrained && !stage_dir::finished(&pretrain_dir) {
        banner(t.label, "pretrain", run);
        let clock = Instant::now();
        let resume = stage_dir::checkpoint(&pretrain_dir).exists();
        let r = pretrain_stage(
            t.tasks,
            t.train,
            t.eval,
            t.pretrain,
            &pretrain_dir,
            run.log(Stage::Pretrain),
            resume,
            true,
        )?;
        eprintln!(
            "{}: {} steps on {} solved starts, eval loss {:.4}, control error {:.4}, final error {:.4} (zero control {:.4}; parse {:.1} %)",
            t.head("pretrain"),
            r.steps,
            r.corpus,
            r.eval.loss,
            r.eval.control_mae,
            r.eval.final_error_mean,
            r.eval.zero_final_error_mean,
            100.0 * r.eval.parse_success
        );
        times.push(("pretrain", clock.elapsed().as_secs_f64()));
    }
    let init = t
        .pretrained
        .then(|| pretrain_dir.join(stage_dir::MODEL_DIR));

    let sft_dir = run.stage(Stage::Sft);
    if !stage_dir::finished(&sft_dir) {
        banner(t.label, "sft", run);
        let clock = Instant::now();
        let resume = stage_dir::checkpoint(&sft_dir).exists();
        let r = sft_stage(
            t.tasks,
            t.model,
            init.as_deref(),
            t.train,
            t.eval,
            t.sft,
            &sft_dir,
            run.log(Stage::Sft),
            resume,
            true,
        )?;
        let e = r.eval.as_ref();
        eprintln!(
            "{}: format compliance {:.1} % (gate {}), eval loss {:.4}",
            t.head("sft"),
            100.0 * e.map_or(f64::NAN, |e| e.format_compliance),
            if r.gate_passed {
                "passed"
            } else {
                "not passed"
            },
            e.map_or(f64::NAN, |e| e.loss)
        );
        times.push(("sft", clock.elapsed().as_secs_f64()));
    }

    let grpo_dir = run.stage(Stage::Grpo);
    if !stage_dir::finished(&grpo_dir) {
        banner(t.label, "grpo", run);
        let clock = Instant::now();
        let resume = stage_dir::checkpoint(&grpo_dir).exists();
        let r = grpo_stage(
            t.tasks,
            t.model,
            &sft_dir,
            t.train,
            t.eval,
            t.grpo,
            &grpo_dir,
            run.log(Stage::Grpo),
            resume,
            t.ignore_gate,
            true,
        )?;
        eprintln!(
            "{}: eval reward {:.4} -> {:.4}, final error {:.4} -> {:.4}, format {:.1} % -> {:.1} %",
            t.head("grpo"),
            r.eval_reward_before,
            r.eval_reward_after,
            r.eval_final_error_before,
            r.eval_final_error_after,
            100.0 * r.eval_format_before,
            100.0 * r.eval_format_after
        );
        times.push(("grpo", clock.elapsed().as_secs_f64()));
    }
    Ok(times)
}

/// The controllers a run's evaluation compares: the expert, zero control and the run's SFT
/// and GRPO models, named `{prefix}sft` and `{prefix}grpo`. `base` is the base model of an
/// adapter run (`None` for the built-in model, whose stages hold whole models).
pub fn trained_controllers(
    run: &RunDir,
    base: Option<&str>,
    prefix: &str,
    max_new_tokens: usize,
) -> anyhow::Result<Vec<Controller>> {
    let device = Device::Cpu;
    let mut controllers = vec![Controller::Expert, Controller::Zero];
    for trained in [Stage::Sft, Stage::Grpo] {
        let dir = run.stage(trained);
        let p = Policy::load_trained(&dir, base, &device)?;
        controllers.push(Controller::model(
            ModelPolicy::new(
                &format!("{prefix}{}", trained.name()),
                &dir.display().to_string(),
                p.model,
                p.tok,
            )
            .with_max_new_tokens(max_new_tokens),
        ));
    }
    Ok(controllers)
}
