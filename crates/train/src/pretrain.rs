//! Pretraining of the built-in model on the compact corpus (`llmctrl_tasks::corpus`): the
//! next-token loss on the expert's controls after each plan line, with the SFT loop's
//! optimizer, schedule, checkpoints and resume. It gives the model trained from scratch what
//! a pretrained base model brings to its SFT: numbers, and the map from a start to controls.

use std::path::{Path, PathBuf};
use std::time::Instant;

use llmctrl_lm::SamplingConfig;
use llmctrl_tasks::{CompactExample, Task};
use serde::{Deserialize, Serialize};
use serde_json::json;

use crate::config::PretrainConfig;
use crate::logs::JsonlLog;
use crate::policy::Policy;
use crate::sft::{checkpoint_at, eval_loss, nll_loop, resume_at, Example, NllLoop};
use crate::step::{optimizer, progress_bar, TrainError};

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
pub type PretrainPaths = crate::sft::SftPaths;

/// Where the scored part of a compact answer starts: after the plan line's first word. The
/// `<REASONING>` tag and `Plan:` go with the prompt, so the corpus never teaches that a
/// reasoning starts with the plan line: scored, it did (SFT with replay answered with the
/// plan line alone, 98 tokens). Scoring from `Plan:` on was not enough, since the last prompt
/// token's row predicts the first scored token, `Plan` itself.
const SCORED_AFTER: &str = "Plan:";

/// Tokenises corpus examples: the prompt as SFT tokenises a demonstration's, with the
/// answer's opening tag, then the plan line and the controls, which are in the loss. Every
/// other example carries the user prompt alone (`user_only`): behind the 250-token system
/// prompt alone, the copy of the state into the plan line was not found in 200 steps, and
/// learned without it, it did not carry over to the full prompt. The mix learns it on the
/// short form and keeps it on the long one.
///
/// With `reasoning_every` = k > 0, every k-th example is instead the full prompt and the
/// whole reasoning of an optimal demonstration before the plan line: SFT alone never learned
/// to carry the state across those ~300 tokens (row 11 of docs/control-quality.md: 0 of 100
/// plan lines right), while the short copies above it learned.
pub fn tokenize_corpus(
    policy: &Policy,
    corpus: &[CompactExample],
    user_only: bool,
    reasoning_every: usize,
) -> Result<Vec<Example>, TrainError> {
    corpus
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let long = reasoning_every > 0 && i % reasoning_every == 0;
            let prompt = if user_only && !long && i % 2 == 1 {
                &c.user_prompt
            } else {
                &c.prompt
            };
            let completion = if long {
                &c.long_completion
            } else {
                &c.completion
            };
            let (head, answer) = split_answer(completion);
            let enc = |t: &str| {
                policy
                    .tok
                    .encode(t)
                    .map_err(|e| TrainError::Policy(e.into()))
            };
            let mut ids = policy.prompt_ids(prompt)?;
            ids.extend(enc(head)?);
            Ok(Example::new(ids, enc(answer)?, None, policy.eos()))
        })
        .collect()
}

/// The answer's opening (up to and with the last `Plan:`, the plan line's: a reasoning may
/// also have a section headed `Plan:`) and the scored rest.
fn split_answer(completion: &str) -> (&str, &str) {
    let at = completion
        .rfind(SCORED_AFTER)
        .map_or(0, |i| i + SCORED_AFTER.len());
    completion.split_at(at)
}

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
    task: &Task,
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
    let sys = task.system();
    let values = sys.steps() * sys.control_dim();
    let cfg = SamplingConfig {
        greedy: true,
        // Up to 8 tokens a value ("-1.234, "), the plan line and the tags.
        max_new_tokens: 8 * values + 96,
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
    let zero = llmctrl_tasks::decoder::zero_control(sys);
    for (c, a) in corpus.iter().zip(&answers) {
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
                / values as f64;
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
    task: &Task,
    eval_examples: &[Example],
    eval: &[CompactExample],
    cfg: &PretrainConfig,
    step: usize,
) -> Result<PretrainEval, TrainError> {
    let n = cfg.eval_samples.min(eval.len());
    let loss = eval_loss(policy, &eval_examples[..n], cfg.batch_size)?;
    let a = eval_answers(policy, task, &eval[..n])?;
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

fn eval_line(e: &PretrainEval) -> serde_json::Value {
    json!({
        "kind": "eval", "step": e.step, "eval_loss": e.loss, "parse_success": e.parse_success,
        "control_mae": e.control_mae, "final_error_mean": e.final_error_mean,
        "zero_final_error_mean": e.zero_final_error_mean, "answers": e.answers,
    })
}

/// Pretrains `policy` (all parameters trainable) on `train`, evaluating on `eval`.
#[allow(clippy::too_many_arguments)]
pub fn run_pretrain(
    policy: &mut Policy,
    task: &Task,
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
    let examples = tokenize_corpus(policy, train, true, cfg.reasoning_every)?;
    if examples.is_empty() {
        return Err(TrainError::Invalid(
            "the pretraining corpus is empty".into(),
        ));
    }
    let eval_examples = tokenize_corpus(policy, eval, false, 0)?;
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let (mut opt, schedule) =
        optimizer(&vars, cfg.lr, cfg.weight_decay, cfg.warmup_steps, cfg.steps)?;
    let (start_step, keep_lines) = resume_at(
        policy,
        &mut opt,
        &paths.checkpoint(),
        cfg.seed,
        resume,
        "pretrain",
    )?;
    let mut log = JsonlLog::open(&paths.log, keep_lines)?;
    let bar = progress_bar(show_progress, cfg.steps, start_step, "pretrain");
    let settings = NllLoop {
        steps: cfg.steps,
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
    let last_loss = nll_loop(
        policy,
        &mut opt,
        &schedule,
        &vars,
        &examples,
        &[],
        &settings,
        &mut log,
        start_step,
        bar.as_ref(),
        |policy, done, log| {
            let e = evaluate(policy, task, &eval_examples, eval, cfg, done)?;
            log.write(&eval_line(&e))?;
            Ok(())
        },
    )?;
    let final_eval = evaluate(policy, task, &eval_examples, eval, cfg, cfg.steps)?;
    log.write(&eval_line(&final_eval))?;
    checkpoint_at(policy, &opt, &paths.checkpoint(), cfg.steps, cfg.seed, &log)?;
    let policy_dir = policy.save(&paths.out)?;
    let report = PretrainReport {
        steps: cfg.steps,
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Nothing before the plan line's numbers is scored: not the opening tag, and not the
    /// word `Plan`, which the row of the opening tag would learn to predict.
    #[test]
    fn the_scored_answer_starts_inside_the_plan_line() {
        let text = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\n</REASONING>\n<CONTROLS>\n0.1\n</CONTROLS>";
        let (head, scored) = split_answer(text);
        assert_eq!(head, "<REASONING>\nPlan:");
        assert!(scored.starts_with(" optimal from [x=0.1"));
        assert_eq!(format!("{head}{scored}"), text);
    }
}
