//! Supervised fine-tuning (paper §"Stage 1"): next-token NLL on the completion tokens of the
//! expert demonstrations, AdamW with warm-up and cosine decay, gradient clipping and
//! accumulation, periodic evaluation, atomic checkpoints, resume, and the format gate.

use std::path::{Path, PathBuf};
use std::time::Instant;

use llmctrl_lm::SamplingConfig;
use llmctrl_tasks::{Record, Tasks};
use serde::{Deserialize, Serialize};

use crate::config::SftConfig;
use crate::corpus::{tokenize_corpus, CorpusForm, CorpusUse};
use crate::example::{completion_segments, Example};
use crate::logs::{JsonlLog, SftEvalLine, SftLine};
use crate::nll::{checkpoint_at, eval_loss, nll_loop, resume_at, NllLoop};
use crate::policy::Policy;
use crate::step::{optimizer, progress_bar, TrainError};
use crate::value_weights::{profile_of, segment_scales, sensitivity_profiles, ValueProfiles};

/// Tokenises `records` as prompt ids then completion ids then EOS; records longer than
/// `max_len` are left out and returned by index so the caller can report them.
pub fn tokenize(
    policy: &Policy,
    records: &[Record],
    max_len: usize,
) -> Result<(Vec<Example>, Vec<usize>), TrainError> {
    tokenize_weighted(policy, records, max_len, None)
}

/// [`tokenize`] with the control digits weighted by each record's system's profile in
/// `value_profiles` ([`crate::value_weights::value_scales`]).
pub fn tokenize_weighted(
    policy: &Policy,
    records: &[Record],
    max_len: usize,
    value_profiles: Option<&ValueProfiles>,
) -> Result<(Vec<Example>, Vec<usize>), TrainError> {
    let mut out = Vec::with_capacity(records.len());
    let mut skipped = Vec::new();
    for (i, r) in records.iter().enumerate() {
        let p = policy.prompt_ids(&r.prompt)?;
        let segments = completion_segments(policy, &r.completion)?;
        let scales = match value_profiles {
            // Only a completion cut into its answer pieces ends with the control values.
            Some(profiles) if segments.len() > 1 => Some(segment_scales(
                policy,
                &segments,
                profile_of(profiles, &r.system)?,
            )?),
            _ => None,
        };
        let mut e = Example::from_segments(p, segments, policy.eos());
        if let Some(s) = scales {
            e = e.with_scales(s);
        }
        if e.ids.len() > max_len {
            skipped.push(i);
            continue;
        }
        out.push(e);
    }
    Ok((out, skipped))
}
/// What an evaluation on the eval split measured.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftEval {
    pub step: usize,
    /// Mean completion-token NLL.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub loss: f64,
    /// Fraction of greedy answers that follow the protocol.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub format_compliance: f64,
    /// Fraction of greedy answers whose controls could be read.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub parse_success: f64,
    /// Mean final error of the parsed answers (NaN when none parsed).
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub final_error_mean: f64,
    /// Mean J_model / J_expert of the parsed answers.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub cost_ratio_mean: f64,
    pub answers: usize,
}

/// The outcome of an SFT run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SftReport {
    pub steps: usize,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub final_train_loss: f64,
    pub eval: Option<SftEval>,
    /// Format compliance reached the gate (DESIGN.md §8: 95 %).
    pub gate_passed: bool,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub format_gate: f64,
    /// Training records longer than max_seq_len, left out.
    pub skipped_too_long: usize,
    pub trainable_params: usize,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub wall_s: f64,
    /// Where the trained policy was saved.
    pub policy_dir: PathBuf,
}
/// Greedy answers for `records`: format compliance, parse success and control quality.
pub fn eval_answers(
    policy: &Policy,
    tasks: &dyn Tasks,
    records: &[Record],
    max_new_tokens: usize,
) -> Result<(f64, f64, f64, f64), TrainError> {
    if records.is_empty() {
        return Ok((f64::NAN, f64::NAN, f64::NAN, f64::NAN));
    }
    let cfg = SamplingConfig {
        greedy: true,
        max_new_tokens,
        ..SamplingConfig::default()
    };
    let prompts: Vec<Vec<u32>> = records
        .iter()
        .map(|r| policy.prompt_ids(&r.prompt))
        .collect::<Result<_, _>>()?;
    let completions = llmctrl_lm::generate(&policy.model, &prompts, &cfg, Some(&policy.tok))?;
    let (mut ok, mut parsed, mut err_sum, mut ratio_sum) = (0usize, 0usize, 0.0, 0.0);
    for (r, c) in records.iter().zip(&completions) {
        let text = policy
            .tok
            .decode(&c.tokens)
            .map_err(|e| TrainError::Policy(e.into()))?;
        let task = tasks
            .task_of(&r.system)
            .map_err(|e| TrainError::Invalid(e.to_string()))?;
        let decoded = task.decode(&text);
        if decoded.format_ok() {
            ok += 1;
        }
        let b = task.reward_decoded(&r.initial_state, &r.reference(), &decoded, 1.0);
        if b.parsed {
            if let (Some(e), Some(j)) = (b.final_error, b.cost) {
                parsed += 1;
                err_sum += e;
                ratio_sum += j / r.expert.cost.max(1e-12);
            }
        }
    }
    let n = records.len() as f64;
    let mean = |s: f64| {
        if parsed > 0 {
            s / parsed as f64
        } else {
            f64::NAN
        }
    };
    Ok((
        ok as f64 / n,
        parsed as f64 / n,
        mean(err_sum),
        mean(ratio_sum),
    ))
}

fn evaluate(
    policy: &Policy,
    tasks: &dyn Tasks,
    eval_examples: &[Example],
    eval: &[Record],
    cfg: &SftConfig,
    step: usize,
) -> Result<SftEval, TrainError> {
    let n_loss = cfg.eval_loss_samples.min(eval_examples.len());
    let loss = eval_loss(policy, &eval_examples[..n_loss], cfg.batch_size)?;
    let n_gen = cfg.eval_generate_samples.min(eval.len());
    let (format_compliance, parse_success, final_error_mean, cost_ratio_mean) =
        eval_answers(policy, tasks, &eval[..n_gen], cfg.eval_max_new_tokens)?;
    Ok(SftEval {
        step,
        loss,
        format_compliance,
        parse_success,
        final_error_mean,
        cost_ratio_mean,
        answers: n_gen,
    })
}

/// Where an SFT run writes: its stage directory and its log.
pub type SftPaths = crate::stage_dir::StagePaths;

/// Runs SFT on `policy` (already prepared for training: LoRA added or all weights trainable).
#[allow(clippy::too_many_arguments)]
pub fn run_sft(
    policy: &mut Policy,
    tasks: &dyn Tasks,
    train: &[Record],
    eval: &[Record],
    replay: &[llmctrl_tasks::CompactExample],
    cfg: &SftConfig,
    paths: &SftPaths,
    resume: bool,
    show_progress: bool,
) -> Result<SftReport, TrainError> {
    crate::config::validate_sft(cfg)?;
    crate::interrupt::install();
    let started = Instant::now();
    let value_profiles = if cfg.value_weights {
        let starts = train.iter().map(|r| {
            (
                r.system.as_str(),
                r.initial_state.as_slice(),
                r.expert_controls.iter().flatten().copied().collect(),
            )
        });
        Some(sensitivity_profiles(tasks, starts)?)
    } else {
        None
    };
    let (examples, skipped) =
        tokenize_weighted(policy, train, cfg.max_seq_len, value_profiles.as_ref())?;
    if !skipped.is_empty() {
        eprintln!(
            "sft: {} of {} training records are longer than max_seq_len = {} tokens and are skipped",
            skipped.len(),
            train.len(),
            cfg.max_seq_len
        );
    }
    if examples.is_empty() {
        return Err(TrainError::Invalid(
            "no training record fits max_seq_len".into(),
        ));
    }
    let (eval_examples, _) = tokenize(policy, eval, cfg.max_seq_len)?;
    let replay_examples = tokenize_corpus(
        policy,
        replay,
        &CorpusForm {
            reasoning_every: cfg.replay_reasoning_every,
            value_profiles: value_profiles.clone(),
            ..CorpusForm::plain(CorpusUse::Replay, cfg.seed)
        },
    )?;
    if cfg.replay > 0 && replay_examples.is_empty() {
        return Err(TrainError::Invalid(
            "replay > 0 needs a compact corpus (the built-in model's pretraining stage)".into(),
        ));
    }
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let trainable_params: usize = vars.iter().map(|v| v.elem_count()).sum();
    let (mut opt, schedule) =
        optimizer(&vars, cfg.lr, cfg.weight_decay, cfg.warmup_steps, cfg.steps)?;
    let (start_step, keep_lines) = resume_at(
        policy,
        &mut opt,
        &paths.checkpoint(),
        cfg.seed,
        resume,
        "sft",
    )?;
    let mut log = JsonlLog::open(&paths.log, keep_lines)?;
    let bar = progress_bar(show_progress, cfg.steps, start_step, "sft");
    let mut last_eval = None;
    let settings = NllLoop {
        steps: cfg.steps,
        batch_size: cfg.batch_size,
        grad_accumulation: cfg.grad_accumulation,
        grad_clip: cfg.grad_clip,
        control_weight: cfg.control_weight,
        replay: cfg.replay,
        eval_every: cfg.eval_every,
        checkpoint_every: cfg.checkpoint_every,
        seed: cfg.seed,
        checkpoint: paths.checkpoint(),
        stage: "SFT",
    };
    let last_loss = nll_loop(
        policy,
        &mut opt,
        &schedule,
        &vars,
        &examples,
        &replay_examples,
        &settings,
        &mut log,
        start_step,
        bar.as_ref(),
        |policy, done, log| {
            let e = evaluate(policy, tasks, &eval_examples, eval, cfg, done)?;
            log.write(&eval_line(&e))?;
            last_eval = Some(e);
            Ok(())
        },
    )?;
    let final_eval = evaluate(policy, tasks, &eval_examples, eval, cfg, cfg.steps)?;
    log.write(&eval_line(&final_eval))?;
    checkpoint_at(policy, &opt, &paths.checkpoint(), cfg.steps, cfg.seed, &log)?;
    let policy_dir = policy.save(&paths.out)?;
    let gate_passed = final_eval.format_compliance >= cfg.format_gate;
    let report = SftReport {
        steps: cfg.steps,
        final_train_loss: last_loss,
        eval: Some(final_eval).or(last_eval),
        gate_passed,
        format_gate: cfg.format_gate,
        skipped_too_long: skipped.len(),
        trainable_params,
        wall_s: started.elapsed().as_secs_f64(),
        policy_dir,
    };
    crate::step::write_report(&paths.report(), &report)?;
    Ok(report)
}

fn eval_line(e: &SftEval) -> SftLine {
    SftLine::Eval(SftEvalLine {
        step: e.step,
        eval_loss: Some(e.loss),
        format_compliance: Some(e.format_compliance),
        parse_success: Some(e.parse_success),
        final_error_mean: Some(e.final_error_mean),
        cost_ratio_mean: Some(e.cost_ratio_mean),
        answers: Some(e.answers),
    })
}
/// Reads the report of a finished stage in `dir`.
pub fn read_report(dir: &Path) -> Result<SftReport, TrainError> {
    crate::step::read_report(dir)
}
