//! Pretraining of the built-in model on the compact corpus (`llmctrl_tasks::corpus`): the
//! next-token loss on the expert's controls after each plan line, in the loop SFT runs too
//! (`nll`: optimizer, schedule, checkpoints and resume), on the corpus as `corpus` tokenises
//! it. It gives the model trained from scratch what a pretrained base model brings to its
//! SFT: numbers, and the map from a start to controls.

use std::path::{Path, PathBuf};
use std::time::Instant;

use llmctrl_lm::SamplingConfig;
use llmctrl_tasks::{CompactExample, Task, Tasks};
use serde::{Deserialize, Serialize};

use crate::config::PretrainConfig;
use crate::corpus::{split_answer, tokenize_corpus, CorpusForm, CorpusUse};
use crate::example::Example;
use crate::logs::{JsonlLog, PretrainEvalLine, PretrainLine};
use crate::nll::{checkpoint_at, eval_loss, nll_loop, resume_at, NllLoop};
use crate::policy::Policy;
use crate::step::{optimizer, progress_bar, TrainError};
use crate::value_weights::sensitivity_profiles;

/// What an evaluation on held-out corpus examples measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainEval {
    pub step: usize,
    /// Mean NLL of the control tokens.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub loss: f64,
    /// Fraction of greedy answers whose controls could be read.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub parse_success: f64,
    /// Mean |a_model − a_expert| over every control value of the parsed answers.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub control_mae: f64,
    /// Mean final error ‖s_N − s*‖ of the parsed answers, simulated.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub final_error_mean: f64,
    /// Mean final error of zero control from the same starts (the scale to beat).
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub zero_final_error_mean: f64,
    pub answers: usize,
}

/// The outcome of a pretraining run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PretrainReport {
    pub steps: usize,
    pub corpus: usize,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub final_train_loss: f64,
    pub eval: PretrainEval,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub wall_s: f64,
    pub policy_dir: PathBuf,
}

/// Where a pretraining run writes: the stage layout of SFT (`checkpoint/`, `report.json`,
/// the saved model, and the log).
pub type PretrainPaths = crate::stage_dir::StagePaths;
/// What greedy answers to held-out corpus prompts scored.
struct AnswerScores {
    parse_success: f64,
    control_mae: f64,
    final_error_mean: f64,
    zero_final_error_mean: f64,
}

/// The final error of `controls` from `s0`, simulated (NaN when the rollout fails).
fn final_error(task: &Task, s0: &[f64], controls: &[f64], target: &[f64]) -> f64 {
    task.final_error(s0, controls, target).unwrap_or(f64::NAN)
}

/// Greedy answers to held-out corpus prompts: parse rate, control error and final error.
fn eval_answers(
    policy: &Policy,
    tasks: &dyn Tasks,
    corpus: &[CompactExample],
) -> Result<AnswerScores, TrainError> {
    if corpus.is_empty() {
        return Ok(AnswerScores {
            parse_success: f64::NAN,
            control_mae: f64::NAN,
            final_error_mean: f64::NAN,
            zero_final_error_mean: f64::NAN,
        });
    }
    let values = |task: &Task| task.system().steps() * task.system().control_dim();
    let most = tasks.all().into_iter().map(values).max().unwrap_or(0);
    let cfg = SamplingConfig {
        greedy: true,
        // Up to 8 tokens a value ("-1.234, "), the plan line and the tags.
        max_new_tokens: 8 * most + 96,
        ..SamplingConfig::default()
    };
    let prompts: Vec<Vec<u32>> = corpus
        .iter()
        .map(|c| -> Result<Vec<u32>, TrainError> {
            let mut ids = policy.prompt_ids(&c.prompt)?;
            let head = split_answer(&c.completion).0;
            ids.extend(
                policy
                    .tok
                    .encode(head)
                    .map_err(|e| TrainError::Policy(e.into()))?,
            );
            Ok(ids)
        })
        .collect::<Result<_, _>>()?;
    let answers = llmctrl_lm::generate(&policy.model, &prompts, &cfg, Some(&policy.tok))?;
    let (mut parsed, mut err_sum, mut fe_sum, mut zero_sum) = (0usize, 0.0, 0.0, 0.0);
    for (c, a) in corpus.iter().zip(&answers) {
        let task = tasks
            .task_of(c.system)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        let zero = llmctrl_tasks::decoder::zero_control(task.system());
        let text = policy
            .tok
            .decode(&a.tokens)
            .map_err(|e| TrainError::Policy(e.into()))?;
        let decoded = task.decode(&format!("{}{text}", split_answer(&c.completion).0));
        if !decoded.fallback {
            parsed += 1;
            err_sum += decoded
                .controls
                .iter()
                .zip(&c.controls)
                .map(|(a, b)| (a - b).abs())
                .sum::<f64>()
                / values(task) as f64;
            fe_sum += final_error(task, &c.initial_state, &decoded.controls, &c.target);
            zero_sum += final_error(task, &c.initial_state, &zero, &c.target);
        }
    }
    let mean = |s: f64| {
        if parsed > 0 {
            s / parsed as f64
        } else {
            f64::NAN
        }
    };
    Ok(AnswerScores {
        parse_success: parsed as f64 / corpus.len() as f64,
        control_mae: mean(err_sum),
        final_error_mean: mean(fe_sum),
        zero_final_error_mean: mean(zero_sum),
    })
}

fn evaluate(
    policy: &Policy,
    tasks: &dyn Tasks,
    eval_examples: &[Example],
    eval: &[CompactExample],
    cfg: &PretrainConfig,
    step: usize,
) -> Result<PretrainEval, TrainError> {
    let n = cfg.eval_samples.min(eval.len());
    let loss = eval_loss(policy, &eval_examples[..n], cfg.batch_size)?;
    let a = eval_answers(policy, tasks, &eval[..n])?;
    Ok(PretrainEval {
        step,
        loss,
        parse_success: a.parse_success,
        control_mae: a.control_mae,
        final_error_mean: a.final_error_mean,
        zero_final_error_mean: a.zero_final_error_mean,
        answers: n,
    })
}

fn eval_line(e: &PretrainEval) -> PretrainLine {
    PretrainLine::Eval(PretrainEvalLine {
        step: e.step,
        eval_loss: Some(e.loss),
        parse_success: Some(e.parse_success),
        control_mae: Some(e.control_mae),
        final_error_mean: Some(e.final_error_mean),
        zero_final_error_mean: Some(e.zero_final_error_mean),
        answers: Some(e.answers),
    })
}

/// Pretrains `policy` (all parameters trainable) on `train`, evaluating on `eval`.
#[allow(clippy::too_many_arguments)]
pub fn run_pretrain(
    policy: &mut Policy,
    tasks: &dyn Tasks,
    train: &[CompactExample],
    eval: &[CompactExample],
    cfg: &PretrainConfig,
    paths: &PretrainPaths,
    resume: bool,
    show_progress: bool,
) -> Result<PretrainReport, TrainError> {
    crate::config::validate_pretrain(cfg)?;
    crate::interrupt::install();
    let started = Instant::now();
    let value_profiles = if cfg.value_weights {
        let starts = train
            .iter()
            .map(|c| (c.system, c.initial_state.as_slice(), c.controls.clone()));
        Some(sensitivity_profiles(tasks, starts)?)
    } else {
        None
    };
    let form = CorpusForm {
        usage: CorpusUse::Pretrain,
        user_only: true,
        reasoning_every: cfg.reasoning_every,
        bare_share: cfg.bare_share,
        value_profiles,
        seed: cfg.seed,
    };
    let examples = tokenize_corpus(policy, train, &form)?;
    if examples.is_empty() {
        return Err(TrainError::Invalid(
            "the pretraining corpus is empty".into(),
        ));
    }
    // The map phase reads the same solved starts, all bare.
    let map_examples = if cfg.map_steps > 0 {
        let bare = CorpusForm {
            reasoning_every: 0,
            bare_share: 1.0,
            ..form.clone()
        };
        tokenize_corpus(policy, train, &bare)?
    } else {
        Vec::new()
    };
    let eval_examples = tokenize_corpus(
        policy,
        eval,
        &CorpusForm::plain(CorpusUse::Pretrain, cfg.seed),
    )?;
    let total = cfg.total_steps();
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    // The map phase decays to zero on its own schedule; the mix then continues on the
    // schedule of a run of both phases' length, a warm restart at a fraction of the peak.
    let (mut opt, schedule) = optimizer(&vars, cfg.lr, cfg.weight_decay, cfg.warmup_steps, total)?;
    let map_schedule = crate::schedule::WarmupCosine {
        total_steps: cfg.map_steps,
        ..schedule
    };
    let (start_step, keep_lines) = resume_at(
        policy,
        &mut opt,
        &paths.checkpoint(),
        cfg.seed,
        resume,
        "pretrain",
    )?;
    let mut log = JsonlLog::open(&paths.log, keep_lines)?;
    let bar = progress_bar(show_progress, total, start_step, "pretrain");
    let mix = NllLoop {
        steps: total,
        batch_size: cfg.batch_size,
        grad_accumulation: 1,
        grad_clip: cfg.grad_clip,
        control_weight: 1.0,
        replay: 0,
        eval_every: cfg.eval_every,
        checkpoint_every: cfg.checkpoint_every,
        seed: cfg.seed,
        checkpoint: paths.checkpoint(),
        stage: "pretraining",
    };
    // Both phases evaluate the same held-out examples into the same log.
    let mut eval_at = |policy: &Policy, done: usize, log: &mut JsonlLog| {
        let e = evaluate(policy, tasks, &eval_examples, eval, cfg, done)?;
        log.write(&eval_line(&e))?;
        Ok(())
    };
    let mut last_loss = f64::NAN;
    if start_step < cfg.map_steps {
        let map = NllLoop {
            steps: cfg.map_steps,
            batch_size: cfg.map_batch_size,
            ..mix.clone()
        };
        last_loss = nll_loop(
            policy,
            &mut opt,
            &map_schedule,
            &vars,
            &map_examples,
            &[],
            &map,
            &mut log,
            start_step,
            bar.as_ref(),
            &mut eval_at,
        )?;
    }
    if cfg.steps > 0 {
        last_loss = nll_loop(
            policy,
            &mut opt,
            &schedule,
            &vars,
            &examples,
            &[],
            &mix,
            &mut log,
            start_step.max(cfg.map_steps),
            bar.as_ref(),
            &mut eval_at,
        )?;
    }
    let final_eval = evaluate(policy, tasks, &eval_examples, eval, cfg, total)?;
    log.write(&eval_line(&final_eval))?;
    checkpoint_at(policy, &opt, &paths.checkpoint(), total, cfg.seed, &log)?;
    let policy_dir = policy.save(&paths.out)?;
    let report = PretrainReport {
        steps: total,
        corpus: train.len(),
        final_train_loss: last_loss,
        eval: final_eval,
        wall_s: started.elapsed().as_secs_f64(),
        policy_dir,
    };
    crate::step::write_report(&paths.report(), &report)?;
    Ok(report)
}

/// Reads the report of a finished pretraining in `dir`.
pub fn read_report(dir: &Path) -> Result<PretrainReport, TrainError> {
    crate::step::read_report(dir)
}
