//! Pretraining of the built-in model on the compact corpus (`llmctrl_tasks::corpus`): the
//! next-token loss on the expert's controls after each plan line, with the SFT loop's
//! optimizer, schedule, checkpoints and resume. It gives the model trained from scratch what
//! a pretrained base model brings to its SFT: numbers, and the map from a start to controls.

use std::path::{Path, PathBuf};
use std::time::Instant;

use llmctrl_lm::SamplingConfig;
use llmctrl_tasks::{CompactExample, Task};
use serde::{Deserialize, Serialize};

use crate::config::PretrainConfig;
use crate::logs::{JsonlLog, PretrainEvalLine, PretrainLine};
use crate::policy::Policy;
use crate::sft::{
    checkpoint_at, eval_loss, nll_loop, resume_at, segment_ids, Example, NllLoop, Role,
};
use crate::step::{mix_seed, optimizer, progress_bar, TrainError};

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

/// Where the scored part of a compact answer starts: after the plan line's first word. The
/// `<REASONING>` tag and `Plan:` go with the prompt, so the corpus never teaches that a
/// reasoning starts with the plan line: scored, it did (SFT with replay answered with the
/// plan line alone, 98 tokens). Scoring from `Plan:` on was not enough, since the last prompt
/// token's row predicts the first scored token, `Plan` itself.
const SCORED_AFTER: &str = "Plan:";

/// What a tokenised corpus is for: pretraining scores the whole compact answer; SFT's
/// replay leaves the step from the plan line to `</REASONING>` out of the loss, because in a
/// demonstration the reasoning goes on after its plan line.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CorpusUse {
    Pretrain,
    Replay,
}

/// How [`tokenize_corpus`] writes a corpus.
#[derive(Debug, Clone, PartialEq)]
pub struct CorpusForm {
    pub usage: CorpusUse,
    /// Every other example with the user prompt alone.
    pub user_only: bool,
    /// Every this many examples with a reasoning between the plan line and the controls.
    pub reasoning_every: usize,
    /// Share of the others with no prompt (`PretrainConfig::bare_share`).
    pub bare_share: f64,
    /// With a sensitivity per control value ([`sensitivity_profile`]), the control digits are
    /// weighted by what an error in each costs at the end of the horizon ([`value_scales`]).
    pub value_profile: Option<Vec<f64>>,
    pub seed: u64,
}

impl CorpusForm {
    /// The compact answers behind their full prompts, nothing else.
    pub fn plain(usage: CorpusUse, seed: u64) -> Self {
        Self {
            usage,
            user_only: false,
            reasoning_every: 0,
            bare_share: 0.0,
            value_profile: None,
            seed,
        }
    }
}

/// Tokenises corpus examples: the prompt as SFT tokenises a demonstration's, with the
/// answer's opening tag and `Plan:`, then the plan line and the controls, which are in the
/// loss. Every other example carries the user prompt alone (`user_only`): behind the
/// 250-token system prompt alone, the copy of the state into the plan line was not found in
/// 200 steps, and learned without it, it did not carry over to the full prompt. The mix
/// learns it on the short form and keeps it on the long one.
///
/// With `reasoning_every` = k > 0, every k-th example (full prompt) carries, between its plan
/// line and its controls, the first lines of an optimal demonstration's reasoning (a random
/// number of them, all to none: seeded by `seed` and the index), read but not scored. The
/// controls then learn to find the plan line's start at every distance an answer puts
/// between them, not only right before them.
pub fn tokenize_corpus(
    policy: &Policy,
    corpus: &[CompactExample],
    form: &CorpusForm,
) -> Result<Vec<Example>, TrainError> {
    corpus
        .iter()
        .enumerate()
        .map(|(i, c)| {
            let long = form.reasoning_every > 0 && i % form.reasoning_every == 0;
            let draw = (mix_seed(form.seed, i as u64, 13) >> 11) as f64 / (1u64 << 53) as f64;
            let bare = !long && draw < form.bare_share;
            let prompt = if form.user_only && !long && i % 2 == 1 {
                &c.user_prompt
            } else {
                &c.prompt
            };
            let enc = |t: &str| {
                policy
                    .tok
                    .encode(t)
                    .map_err(|e| TrainError::Policy(e.into()))
            };
            let (head, answer) = split_answer(&c.completion);
            let mut ids = if bare {
                Vec::new()
            } else {
                policy.prompt_ids(prompt)?
            };
            ids.extend(enc(head)?);
            // Pretraining reads a random number of the reasoning's lines, as written; SFT's
            // replay reads the whole reasoning in half its draws, with its digits scrambled
            // (rows 20-25 of docs/control-quality.md: the scrambled form cost pretraining's
            // map, 0.128 against 0.056, and kept SFT's controls on the plan line).
            let filler = if long {
                let k = mix_seed(form.seed, i as u64, 11);
                match form.usage {
                    CorpusUse::Pretrain => {
                        reasoning_prefix(&c.long_completion, k, false).to_string()
                    }
                    CorpusUse::Replay => scramble_digits(
                        reasoning_prefix(&c.long_completion, k, true),
                        mix_seed(form.seed, i as u64, 17),
                    ),
                }
            } else {
                String::new()
            };
            let mut pieces = answer_pieces(answer, &filler, form.usage);
            if bare {
                // With no prompt the plan line's start cannot be predicted, only read.
                pieces[0].1 = Role::Context;
            }
            let text: String = pieces.iter().map(|(t, _)| *t).collect();
            let mut ranges = Vec::with_capacity(pieces.len());
            let mut at = 0;
            for (t, role) in &pieces {
                ranges.push((at..at + t.len(), *role));
                at += t.len();
            }
            match segment_ids(policy, &text, &ranges)? {
                Some(segments) => {
                    let scales = match &form.value_profile {
                        Some(profile) => Some(segment_scales(policy, &segments, profile)?),
                        None => None,
                    };
                    let e = Example::from_segments(ids, segments, policy.eos());
                    Ok(match scales {
                        Some(s) => e.with_scales(s),
                        None => e,
                    })
                }
                None => Ok(Example::new(ids, enc(answer)?, Some(0), policy.eos())),
            }
        })
        .collect()
}

/// The pieces of a compact answer after `Plan:` (` optimal from … .\n</REASONING>\n<CONTROLS>\n
/// 0.1, …\n</CONTROLS>`) with `filler` after the plan line, and the role of each.
fn answer_pieces<'a>(answer: &'a str, filler: &'a str, usage: CorpusUse) -> Vec<(&'a str, Role)> {
    let plan_end = answer.find('\n').map_or(answer.len(), |i| i + 1);
    let controls = answer
        .find(CONTROLS_OPEN)
        .map_or(plan_end, |i| i + CONTROLS_OPEN.len())
        .max(plan_end);
    let (plan, rest) = answer.split_at(plan_end);
    let (transition, values) = rest.split_at(controls - plan_end);
    let step = match (usage, filler.is_empty()) {
        (CorpusUse::Pretrain, true) => Role::Answer,
        _ => Role::Context,
    };
    let mut pieces = vec![(plan, Role::Answer)];
    if !filler.is_empty() {
        pieces.push((filler, Role::Context));
    }
    pieces.push((transition, step));
    pieces.push((values, Role::Answer));
    pieces.retain(|(t, _)| !t.is_empty());
    pieces
}

const CONTROLS_OPEN: &str = "<CONTROLS>\n";

/// The mean [`Task::control_sensitivity`] of the expert's controls (row-major N × m) over
/// the first of `starts` (up to 32): one figure per control value, in the answer's order.
/// `None` when no rollout succeeds.
pub fn sensitivity_profile<'a>(
    task: &Task,
    starts: impl IntoIterator<Item = (&'a [f64], Vec<f64>)>,
) -> Option<Vec<f64>> {
    let rows: Vec<Vec<f64>> = starts
        .into_iter()
        .take(32)
        .filter_map(|(s0, u)| task.control_sensitivity(s0, &u))
        .collect();
    let len = rows.first()?.len();
    let mut mean = vec![0.0; len];
    for r in rows.iter().filter(|r| r.len() == len) {
        for (m, v) in mean.iter_mut().zip(r) {
            *m += v / rows.len() as f64;
        }
    }
    mean.iter().all(|m| m.is_finite()).then_some(mean)
}

/// The scales of a tokenised example's completion (one per token, EOS included): the value
/// scales on the last segment (the control values; tags hold no digit), 1 elsewhere.
pub fn segment_scales(
    policy: &Policy,
    segments: &crate::sft::Segments,
    profile: &[f64],
) -> Result<Vec<f32>, TrainError> {
    let mut out = Vec::new();
    for (k, (ids, _)) in segments.iter().enumerate() {
        if k + 1 == segments.len() {
            out.extend(value_scales(policy, ids, profile)?);
        } else {
            out.extend(std::iter::repeat_n(1.0, ids.len()));
        }
    }
    out.push(1.0);
    Ok(out)
}

/// Bounds of a value weight: the digits that barely move the final state still have to be
/// written, and one digit must not outweigh a whole answer.
const VALUE_SCALE: (f64, f64) = (0.25, 4.0);

/// A weight per token of the control values' text (`-0.699, 0.009, …\n</CONTROLS>`): a digit
/// at place 10^p of value i weighs S_i·10^p / (S_max / 10), clamped to [`VALUE_SCALE`], where
/// S is `profile` (so the tenths of the most sensitive value weigh 1); a sign weighs what its
/// value's leading place does; everything else 1. A token weighs as its heaviest digit or
/// sign (1 without one).
///
/// The cross-entropy of a digit does not know what the digit is worth: on the double
/// integrator the first control's tenths move the final position 20 times more than the
/// last control's, and a wrong first control was 0.34 of the 0.84 mean final error of a
/// pretrained model (docs/control-quality.md).
pub fn value_scales(policy: &Policy, ids: &[u32], profile: &[f64]) -> Result<Vec<f32>, TrainError> {
    let pieces: Vec<String> = ids
        .iter()
        .map(|&id| policy.tok.decode(&[id]))
        .collect::<Result<_, _>>()
        .map_err(|e| TrainError::Policy(e.into()))?;
    let text: String = pieces.concat();
    let weights = char_value_scales(&text, profile);
    let mut chars = text.chars().zip(weights);
    Ok(pieces
        .iter()
        .map(|p| {
            let signed: Vec<f64> = chars
                .by_ref()
                .take(p.chars().count())
                .filter(|(c, _)| c.is_ascii_digit() || *c == '-' || *c == '+')
                .map(|(_, w)| w)
                .collect();
            signed.into_iter().reduce(f64::max).unwrap_or(1.0) as f32
        })
        .collect())
}

/// The weight of each character of `text` ([`value_scales`]).
fn char_value_scales(text: &str, profile: &[f64]) -> Vec<f64> {
    let chars: Vec<char> = text.chars().collect();
    let mut out = vec![1.0; chars.len()];
    let s_max = profile.iter().cloned().fold(0.0f64, f64::max);
    if s_max <= 0.0 || !s_max.is_finite() {
        return out;
    }
    let number = |c: char| c.is_ascii_digit() || c == '-' || c == '+' || c == '.';
    let (mut k, mut value) = (0, 0);
    while k < chars.len() {
        if !number(chars[k]) {
            k += 1;
            continue;
        }
        let start = k;
        while k < chars.len() && number(chars[k]) {
            k += 1;
        }
        let run = &chars[start..k];
        let dot = run.iter().position(|&c| c == '.').unwrap_or(run.len());
        let s = profile.get(value).copied().unwrap_or(s_max / 10.0);
        let weight =
            |p: i32| (s * 10f64.powi(p) / (s_max / 10.0)).clamp(VALUE_SCALE.0, VALUE_SCALE.1);
        let mut lead = VALUE_SCALE.0;
        for (j, &c) in run.iter().enumerate() {
            if c.is_ascii_digit() {
                let p = if j < dot {
                    (dot - j - 1) as i32
                } else {
                    -((j - dot) as i32)
                };
                out[start + j] = weight(p);
                lead = lead.max(out[start + j]);
            }
        }
        for (j, &c) in run.iter().enumerate() {
            if c == '-' || c == '+' {
                out[start + j] = lead;
            }
        }
        value += 1;
    }
    out
}

/// `text` with every digit replaced by a random one (seeded), signs, points and words kept.
///
/// A reasoning's numbers (distances, predicted states, the effort, the cost) all follow from
/// the controls in a demonstration, so controls trained behind them learn to read them. A
/// model writes them wrong, and its controls followed its own wrong numbers (row 23 of
/// docs/control-quality.md: right plan line, controls −1.000, −0.000, …). Behind scrambled
/// numbers, the plan line is the one thing the controls can read.
fn scramble_digits(text: &str, seed: u64) -> String {
    let mut state = seed;
    text.chars()
        .map(|ch| {
            if ch.is_ascii_digit() {
                state = mix_seed(state, 1, 19);
                char::from(b'0' + (state % 10) as u8)
            } else {
                ch
            }
        })
        .collect()
}

/// The first lines of the reasoning after the plan line of `long` (a whole optimal answer
/// that opens with its plan line): as many as `k` picks from none to all, or, with
/// `whole_half`, all of them for half the draws (the distance of a whole answer).
fn reasoning_prefix(long: &str, k: u64, whole_half: bool) -> &str {
    let Some(start) = long
        .find('\n')
        .and_then(|a| long[a + 1..].find('\n').map(|b| a + 1 + b + 1))
    else {
        return "";
    };
    let end = long.find("</REASONING>").unwrap_or(start).max(start);
    let body = &long[start..end];
    let cuts: Vec<usize> = std::iter::once(0)
        .chain(body.match_indices('\n').map(|(i, _)| i + 1))
        .collect();
    let take = if whole_half && (k >> 32) & 1 == 1 {
        body.len()
    } else {
        cuts[(k % cuts.len() as u64) as usize]
    };
    &body[..take]
}

/// The answer's opening (up to and with the plan line's `Plan:`) and the scored rest.
fn split_answer(completion: &str) -> (&str, &str) {
    let at = completion
        .find(SCORED_AFTER)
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
    let value_profile = if cfg.value_weights {
        let starts = train
            .iter()
            .map(|c| (c.initial_state.as_slice(), c.controls.clone()));
        Some(sensitivity_profile(task, starts).ok_or_else(|| {
            TrainError::Invalid("value_weights: no rollout of the corpus succeeded".into())
        })?)
    } else {
        None
    };
    let form = CorpusForm {
        usage: CorpusUse::Pretrain,
        user_only: true,
        reasoning_every: cfg.reasoning_every,
        bare_share: cfg.bare_share,
        value_profile,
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
        let e = evaluate(policy, task, &eval_examples, eval, cfg, done)?;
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
    let final_eval = evaluate(policy, task, &eval_examples, eval, cfg, total)?;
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

    const LONG: &str = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\nWe start here.\nA second line.\n</REASONING>\n<CONTROLS>\n0.1, 0.2\n</CONTROLS>";

    /// The filler is whole lines of the reasoning after the plan line: none, some or all.
    #[test]
    fn the_reasoning_prefix_is_whole_lines_after_the_plan_line() {
        let picks: Vec<&str> = (0..3).map(|k| reasoning_prefix(LONG, k, true)).collect();
        assert_eq!(
            picks,
            ["", "We start here.\n", "We start here.\nA second line.\n"]
        );
        assert_eq!(reasoning_prefix(LONG, 3, true), "");
        let whole = "We start here.\nA second line.\n";
        assert_eq!(reasoning_prefix(LONG, 1 << 32, true), whole);
        // Without whole_half, 2^32 picks as any k does: 2^32 mod 3 = 1 line.
        assert_eq!(reasoning_prefix(LONG, 1 << 32, false), "We start here.\n");
        assert_eq!(reasoning_prefix("no lines", 1, true), "");
    }

    /// Pieces join back to a whole answer; only the plan line and the control values are
    /// scored once a reasoning or SFT's replay sits between them.
    #[test]
    fn pieces_score_the_plan_line_and_the_controls() {
        let compact = "<REASONING>\nPlan: optimal from [x=0.1, v=0.2].\n</REASONING>\n<CONTROLS>\n0.1, 0.2\n</CONTROLS>";
        let (head, answer) = split_answer(compact);
        let filler = reasoning_prefix(LONG, 2, false);
        let long = answer_pieces(answer, filler, CorpusUse::Pretrain);
        let text: String = long.iter().map(|(t, _)| *t).collect();
        assert_eq!(format!("{head}{text}"), LONG);
        let roles: Vec<Role> = long.iter().map(|(_, r)| *r).collect();
        assert_eq!(
            roles,
            [Role::Answer, Role::Context, Role::Context, Role::Answer]
        );
        assert_eq!(long[3].0, "0.1, 0.2\n</CONTROLS>");
        let plain = answer_pieces(answer, "", CorpusUse::Pretrain);
        assert!(plain.iter().all(|(_, r)| *r == Role::Answer));
        let replay = answer_pieces(answer, "", CorpusUse::Replay);
        let roles: Vec<Role> = replay.iter().map(|(_, r)| *r).collect();
        assert_eq!(roles, [Role::Answer, Role::Context, Role::Answer]);
        assert_eq!(replay[1].0, "</REASONING>\n<CONTROLS>\n");
    }

    /// Scrambling keeps everything but the digits, and is reproducible.
    #[test]
    fn scrambled_text_keeps_its_shape() {
        let text = "x = -0.168, v = 0.010 after 5 steps; cost 2.420.\n";
        let a = scramble_digits(text, 3);
        assert_eq!(a, scramble_digits(text, 3));
        assert_ne!(a, text);
        assert_eq!(a.len(), text.len());
        for (x, y) in a.chars().zip(text.chars()) {
            assert_eq!(x.is_ascii_digit(), y.is_ascii_digit());
            if !y.is_ascii_digit() {
                assert_eq!(x, y);
            }
        }
    }

    /// A digit weighs its control's sensitivity times its place value, relative to the
    /// tenths of the most sensitive control, within the bounds; a sign weighs its value's
    /// leading place; separators weigh 1.
    #[test]
    fn value_weights_follow_sensitivity_and_place() {
        let profile = [2.0, 0.2];
        let text = "-1.25, 0.03\n</CONTROLS>";
        let w = char_value_scales(text, &profile);
        let at = |c: usize| w[c];
        // "-1.25": ones 2·1/0.2 = 10 → 4, tenths 1, hundredths 0.1 → 0.25; the sign 4.
        assert_eq!(at(0), 4.0);
        assert_eq!(at(1), 4.0);
        assert_eq!(at(2), 1.0, "the point");
        assert!((at(3) - 1.0).abs() < 1e-12);
        assert_eq!(at(4), 0.25);
        assert_eq!(at(5), 1.0, "the comma");
        // "0.03" of the second value (S = 0.2): ones 1, tenths 0.1 → 0.25.
        assert!((at(7) - 1.0).abs() < 1e-12);
        assert_eq!(at(9), 0.25);
        assert!(w[11..].iter().all(|&x| x == 1.0), "the closing tag");
        // A value past the profile weighs as a tenth of the most sensitive one.
        let extra = char_value_scales("0.1, 0.1, 0.1", &profile);
        assert!((extra[12] - 0.25).abs() < 1e-12);
        // No profile to speak of: all 1.
        assert!(char_value_scales("1.0", &[0.0]).iter().all(|&x| x == 1.0));
    }
}
