//! Supervised fine-tuning (paper §"Stage 1"): next-token NLL on the completion tokens of the
//! expert demonstrations, AdamW with warm-up and cosine decay, gradient clipping and
//! accumulation, periodic evaluation, atomic checkpoints, resume, and the format gate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use llmctrl_lm::{Model, PackedBatch, SamplingConfig};
use llmctrl_tasks::{Record, Task};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Position};
use crate::config::SftConfig;
use crate::logs::{JsonlLog, SftEvalLine, SftLine, TrainStep};
use crate::policy::Policy;
use crate::step::{
    clip_and_step, mix_seed, optimizer, permutation, progress_bar, restore_state, save_state,
    TrainError,
};

/// How a completion token counts in the loss.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Role {
    /// Reasoning text: weight 1.
    Text,
    /// The plan line and the controls (the part that carries the answer): `control_weight`.
    Answer,
    /// Read, not predicted: no loss (a pretraining example's reasoning, kept only so that the
    /// controls learn to find the plan line across it).
    Context,
}

/// One tokenised demonstration.
#[derive(Debug, Clone)]
pub struct Example {
    pub ids: Vec<u32>,
    /// Tokens of the prompt (not in the loss).
    pub prompt_len: usize,
    /// The role of each token after the prompt, EOS included (`ids.len() - prompt_len`).
    pub roles: Vec<Role>,
    /// A factor on each scored token's role weight, one per token after the prompt (empty:
    /// all 1). Pretraining's value weights put it on the digits whose errors move the
    /// final state most.
    pub scales: Vec<f32>,
}

impl Example {
    /// A prompt and a completion, tokenised apart and joined, then EOS. With `control_at`,
    /// the completion's tokens from there on (and EOS) are [`Role::Answer`], the rest text.
    pub fn new(
        prompt: Vec<u32>,
        completion: Vec<u32>,
        control_at: Option<usize>,
        eos: u32,
    ) -> Self {
        let n = completion.len();
        let at = control_at.map_or(n + 1, |c| c.min(n));
        let roles = (0..=n)
            .map(|j| if j >= at { Role::Answer } else { Role::Text })
            .collect();
        Self::from_parts(prompt, vec![(completion, Role::Text)], roles, eos)
    }

    /// A prompt and completion segments, each with one role; EOS takes the last one's.
    pub fn from_segments(prompt: Vec<u32>, segments: Segments, eos: u32) -> Self {
        let mut roles: Vec<Role> = segments
            .iter()
            .flat_map(|(ids, r)| std::iter::repeat_n(*r, ids.len()))
            .collect();
        roles.push(segments.last().map_or(Role::Text, |(_, r)| *r));
        Self::from_parts(prompt, segments, roles, eos)
    }

    fn from_parts(prompt: Vec<u32>, segments: Segments, roles: Vec<Role>, eos: u32) -> Self {
        let prompt_len = prompt.len();
        let mut ids = prompt;
        for (seg, _) in segments {
            ids.extend(seg);
        }
        ids.push(eos);
        debug_assert_eq!(roles.len(), ids.len() - prompt_len);
        Self {
            ids,
            prompt_len,
            roles,
            scales: Vec::new(),
        }
    }

    /// The example with `scales` (one per token after the prompt) on its role weights.
    pub fn with_scales(mut self, scales: Vec<f32>) -> Self {
        debug_assert_eq!(scales.len(), self.roles.len());
        self.scales = scales;
        self
    }

    /// The factor on token `j`'s role weight.
    pub fn scale(&self, j: usize) -> f64 {
        j.checked_sub(self.prompt_len)
            .and_then(|i| self.scales.get(i))
            .map_or(1.0, |&s| s as f64)
    }

    /// The role of token `j` of `ids` (prompt tokens are [`Role::Context`]).
    pub fn role(&self, j: usize) -> Role {
        if j < self.prompt_len {
            Role::Context
        } else {
            self.roles[j - self.prompt_len]
        }
    }
}

/// The line that opens the weighted part of a completion: the plan line.
const PLAN_LINE: &str = "\nPlan: ";
/// The line after the reasoning, from which the rest of a completion is weighted again.
const REASONING_END: &str = "\n</REASONING>";

/// A completion's tokens, piece by piece, each piece with its role.
pub type Segments = Vec<(Vec<u32>, Role)>;

/// Tokenises `text` cut into `pieces` (byte ranges ending just after a newline), each with its
/// role. The pieces' tokens must join to the whole text's (they do for the byte-level BPE,
/// which never merges across a newline); where they do not, `None`.
pub fn segment_ids(
    policy: &Policy,
    text: &str,
    pieces: &[(std::ops::Range<usize>, Role)],
) -> Result<Option<Segments>, TrainError> {
    let enc = |t: &str| {
        policy
            .tok
            .encode(t)
            .map_err(|e| TrainError::Policy(e.into()))
    };
    let whole = enc(text)?;
    let mut out = Vec::with_capacity(pieces.len());
    let mut joined = Vec::with_capacity(whole.len());
    for (range, role) in pieces {
        let ids = enc(&text[range.clone()])?;
        joined.extend_from_slice(&ids);
        out.push((ids, *role));
    }
    Ok((joined == whole).then_some(out))
}

/// Tokenises a completion into its roles: the plan line (wherever it stands) and everything
/// from the end of the reasoning on are [`Role::Answer`], the rest reasoning text. A
/// completion without a plan line is all text, and so is one whose pieces do not tokenise
/// as the whole.
pub fn completion_segments(policy: &Policy, completion: &str) -> Result<Segments, TrainError> {
    let all_text = |policy: &Policy| -> Result<Segments, TrainError> {
        let ids = policy
            .tok
            .encode(completion)
            .map_err(|e| TrainError::Policy(e.into()))?;
        Ok(vec![(ids, Role::Text)])
    };
    let Some(p) = completion.find(PLAN_LINE).map(|i| i + 1) else {
        return all_text(policy);
    };
    let plan_end = completion[p..]
        .find('\n')
        .map_or(completion.len(), |i| p + i + 1);
    let end = completion[plan_end.saturating_sub(1)..]
        .find(REASONING_END)
        .map_or(plan_end, |i| plan_end - 1 + i + 1)
        .max(plan_end);
    let n = completion.len();
    let pieces = [
        (0..p, Role::Text),
        (p..plan_end, Role::Answer),
        (plan_end..end, Role::Text),
        (end..n, Role::Answer),
    ];
    let pieces: Vec<_> = pieces.into_iter().filter(|(r, _)| !r.is_empty()).collect();
    match segment_ids(policy, completion, &pieces)? {
        Some(s) => Ok(s),
        None => all_text(policy),
    }
}

/// Tokenises `records` as prompt ids then completion ids then EOS; records longer than
/// `max_len` are left out and returned by index so the caller can report them.
pub fn tokenize(
    policy: &Policy,
    records: &[Record],
    max_len: usize,
) -> Result<(Vec<Example>, Vec<usize>), TrainError> {
    tokenize_weighted(policy, records, max_len, None)
}

/// [`tokenize`] with the control digits weighted by `value_profile`
/// (`pretrain::value_scales`).
pub fn tokenize_weighted(
    policy: &Policy,
    records: &[Record],
    max_len: usize,
    value_profile: Option<&[f64]>,
) -> Result<(Vec<Example>, Vec<usize>), TrainError> {
    let mut out = Vec::with_capacity(records.len());
    let mut skipped = Vec::new();
    for (i, r) in records.iter().enumerate() {
        let p = policy.prompt_ids(&r.prompt)?;
        let segments = completion_segments(policy, &r.completion)?;
        let scales = match value_profile {
            // Only a completion cut into its answer pieces ends with the control values.
            Some(profile) if segments.len() > 1 => {
                Some(crate::pretrain::segment_scales(policy, &segments, profile)?)
            }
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

/// A micro-batch as the training pass takes it: the examples packed without padding, and
/// the (row, target) pairs of the loss, one per completion token (EOS included), each scored
/// from the row of the token before it.
pub fn pack(examples: &[&Example]) -> (PackedBatch, Vec<(usize, u32)>) {
    let (batch, scored, _) = pack_weighted(examples, 1.0);
    (batch, scored)
}

/// The fewest shared tokens worth packing once.
const MIN_SHARED: usize = 16;

/// The prompt tokens that the examples of a micro-batch starting like its longest prompt
/// share (the system prompt and the fixed start of the user prompt), at most each one's
/// prompt less a token, and which examples share them. Examples that start otherwise (a
/// pretraining example with the user prompt alone) are packed on their own. (0, none) when
/// fewer than two examples share at least 16 tokens.
fn shared_prefix(examples: &[&Example]) -> (usize, Vec<bool>) {
    let none = (0, vec![false; examples.len()]);
    let Some(reference) = examples.iter().max_by_key(|e| e.prompt_len) else {
        return none;
    };
    // Keep at least one prompt token of each example outside the prefix, so that the first
    // scored token is predicted from a row of the example's own.
    let common: Vec<usize> = examples
        .iter()
        .map(|e| {
            let same = reference
                .ids
                .iter()
                .zip(&e.ids)
                .take_while(|(a, b)| a == b)
                .count();
            same.min(e.prompt_len.saturating_sub(1))
        })
        .collect();
    let member: Vec<bool> = common.iter().map(|&c| c >= MIN_SHARED).collect();
    if member.iter().filter(|&&m| m).count() < 2 {
        return none;
    }
    let n = common
        .iter()
        .zip(&member)
        .filter(|(_, &m)| m)
        .map(|(&c, _)| c)
        .min()
        .unwrap_or(0);
    (n, member)
}

/// [`pack`] with each scored token's loss weight: `control_weight` for the plan line and
/// the controls, 1 for the rest of the completion. The prompt tokens that all examples share
/// (the system prompt) are packed once and the examples continue them: causal attention
/// makes this the same computation as one copy per example, at a fraction of the cost.
pub fn pack_weighted(
    examples: &[&Example],
    control_weight: f64,
) -> (PackedBatch, Vec<(usize, u32)>, Vec<f64>) {
    let mut batch = PackedBatch::new();
    let mut scored = Vec::new();
    let mut weights = Vec::new();
    let (shared, member) = shared_prefix(examples);
    let first = member.iter().position(|&m| m);
    let prefix = first.map(|i| batch.push(&examples[i].ids[..shared]));
    for (e, &m) in examples.iter().zip(&member) {
        let (start, skip) = match prefix {
            Some(p) if m => (
                batch
                    .push_continuation(p, &e.ids[shared..])
                    .expect("the prefix row was pushed above"),
                shared,
            ),
            _ => (batch.push(&e.ids), 0),
        };
        for j in e.prompt_len.max(1)..e.ids.len() {
            let w = match e.role(j) {
                Role::Context => continue,
                Role::Text => 1.0,
                Role::Answer => control_weight,
            } * e.scale(j);
            // Row of token j − 1, the one that predicts token j (never in the prefix).
            scored.push((start + j - 1 - skip, e.ids[j]));
            weights.push(w);
        }
    }
    (batch, scored, weights)
}

/// Mean completion-token NLL of a micro-batch (unweighted, comparable across settings), its
/// token count, and the gradients of `scale` × the weighted mean Σ wᵢ·nllᵢ / Σ wᵢ, the
/// control values weighted by `control_weight` (the training pass, LoRA dropout drawn from
/// `dropout`).
pub fn completion_nll_grads(
    model: &Model,
    examples: &[&Example],
    dropout: Option<&mut StdRng>,
    scale: f64,
    control_weight: f64,
) -> Result<(f64, usize, GradStore), TrainError> {
    let (batch, scored, weights) = pack_weighted(examples, control_weight);
    if scored.is_empty() {
        return Err(TrainError::Invalid(
            "a micro-batch has no completion tokens".into(),
        ));
    }
    let (lp, tape) = model.token_logprobs(&batch, &scored, 1.0, dropout, true)?;
    let n = lp.len();
    let loss = -lp.iter().map(|&x| x as f64).sum::<f64>() / n as f64;
    let total: f64 = weights.iter().sum();
    let upstream: Vec<f32> = weights
        .iter()
        .map(|w| (-scale * w / total) as f32)
        .collect();
    let tape = tape.ok_or_else(|| TrainError::Invalid("training pass kept no tape".into()))?;
    Ok((loss, n, tape.backward(&upstream)?))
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

/// Mean completion NLL over `examples` (no gradient).
pub fn eval_loss(policy: &Policy, examples: &[Example], batch: usize) -> Result<f64, TrainError> {
    let (mut total, mut tokens) = (0.0, 0usize);
    for chunk in examples.chunks(batch.max(1)) {
        let refs: Vec<&Example> = chunk.iter().collect();
        let (batch, scored) = pack(&refs);
        if scored.is_empty() {
            continue;
        }
        let (lp, _) = policy
            .model
            .token_logprobs(&batch, &scored, 1.0, None, false)?;
        total -= lp.iter().map(|&x| x as f64).sum::<f64>();
        tokens += lp.len();
    }
    Ok(total / tokens.max(1) as f64)
}

/// Greedy answers for `records`: format compliance, parse success and control quality.
pub fn eval_answers(
    policy: &Policy,
    task: &Task,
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
    task: &Task,
    eval_examples: &[Example],
    eval: &[Record],
    cfg: &SftConfig,
    step: usize,
) -> Result<SftEval, TrainError> {
    let n_loss = cfg.eval_loss_samples.min(eval_examples.len());
    let loss = eval_loss(policy, &eval_examples[..n_loss], cfg.batch_size)?;
    let n_gen = cfg.eval_generate_samples.min(eval.len());
    let (format_compliance, parse_success, final_error_mean, cost_ratio_mean) =
        eval_answers(policy, task, &eval[..n_gen], cfg.eval_max_new_tokens)?;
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
    task: &Task,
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
    let value_profile = if cfg.value_weights {
        let starts = train.iter().map(|r| {
            (
                r.initial_state.as_slice(),
                r.expert_controls.iter().flatten().copied().collect(),
            )
        });
        Some(
            crate::pretrain::sensitivity_profile(task, starts).ok_or_else(|| {
                TrainError::Invalid("value_weights: no rollout of the data succeeded".into())
            })?,
        )
    } else {
        None
    };
    let (examples, skipped) =
        tokenize_weighted(policy, train, cfg.max_seq_len, value_profile.as_deref())?;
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
    let replay_examples = crate::pretrain::tokenize_corpus(
        policy,
        replay,
        &crate::pretrain::CorpusForm {
            reasoning_every: cfg.replay_reasoning_every,
            value_profile: value_profile.clone(),
            ..crate::pretrain::CorpusForm::plain(crate::pretrain::CorpusUse::Replay, cfg.seed)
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
            let e = evaluate(policy, task, &eval_examples, eval, cfg, done)?;
            log.write(&eval_line(&e))?;
            last_eval = Some(e);
            Ok(())
        },
    )?;
    let final_eval = evaluate(policy, task, &eval_examples, eval, cfg, cfg.steps)?;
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

/// Where a stage starts: step 0 with a fresh log, or, with `resume` and a checkpoint in
/// `dir`, its step and the log lines it had written (weights and optimizer restored).
pub fn resume_at(
    policy: &Policy,
    opt: &mut llmctrl_lm::AdamW,
    dir: &Path,
    seed: u64,
    resume: bool,
    stage: &str,
) -> Result<(usize, Option<usize>), TrainError> {
    if !(resume && checkpoint::exists(dir)) {
        return Ok((0, None));
    }
    let pos = restore_state(policy, opt, dir, seed, &policy.model.device().clone())?;
    eprintln!("{stage}: resuming at step {}", pos.step);
    Ok((pos.step, Some(pos.log_lines)))
}

/// Saves the checkpoint of step `step` (weights, optimizer, position, log length) in `dir`.
pub fn checkpoint_at(
    policy: &Policy,
    opt: &llmctrl_lm::AdamW,
    dir: &Path,
    step: usize,
    seed: u64,
    log: &JsonlLog,
) -> Result<(), TrainError> {
    let pos = Position {
        step,
        seed,
        log_lines: log.lines(),
        extra: BTreeMap::new(),
    };
    save_state(policy, opt, dir, &pos)
}

/// The settings of a next-token training loop (SFT and pretraining share it).
#[derive(Debug, Clone)]
pub struct NllLoop {
    pub steps: usize,
    pub batch_size: usize,
    pub grad_accumulation: usize,
    pub grad_clip: f64,
    /// Loss weight of the control-value tokens (1: plain mean NLL).
    pub control_weight: f64,
    /// Examples of the replay set added to each micro-batch.
    pub replay: usize,
    /// Call the evaluation every this many steps (0: never inside the loop).
    pub eval_every: usize,
    pub checkpoint_every: usize,
    pub seed: u64,
    pub checkpoint: PathBuf,
    /// The stage's name in errors.
    pub stage: &'static str,
}

/// Steps `start_step..steps` of next-token training on `examples`: seeded epoch
/// permutations, gradient accumulation, clipping, the JSONL log, periodic `eval` and
/// checkpoints, and Ctrl-C. Returns the last step's mean loss.
#[allow(clippy::too_many_arguments)]
pub fn nll_loop<E>(
    policy: &mut Policy,
    opt: &mut llmctrl_lm::AdamW,
    schedule: &crate::schedule::WarmupCosine,
    vars: &[candle_core::Var],
    examples: &[Example],
    replay: &[Example],
    s: &NllLoop,
    log: &mut JsonlLog,
    start_step: usize,
    bar: Option<&indicatif::ProgressBar>,
    mut eval: E,
) -> Result<f64, TrainError>
where
    E: FnMut(&Policy, usize, &mut JsonlLog) -> Result<(), TrainError>,
{
    let per_step = s.batch_size * s.grad_accumulation;
    let mut last_loss = f64::NAN;
    let mut perm_cache: Option<(usize, Vec<usize>)> = None;
    let mut replay_perm: Option<(usize, Vec<usize>)> = None;
    for step in start_step..s.steps {
        let t0 = Instant::now();
        let lr = schedule.lr(step);
        opt.set_lr(lr);
        let mut rng = StdRng::seed_from_u64(mix_seed(s.seed, step as u64, 1));
        let mut grads: Option<GradStore> = None;
        let mut loss_sum = 0.0;
        let mut tokens = 0;
        for micro in 0..s.grad_accumulation {
            let batch: Vec<&Example> = (0..s.batch_size)
                .map(|j| {
                    let g = step * per_step + micro * s.batch_size + j;
                    let epoch = g / examples.len();
                    if perm_cache.as_ref().is_none_or(|(e, _)| *e != epoch) {
                        perm_cache = Some((
                            epoch,
                            permutation(examples.len(), mix_seed(s.seed, epoch as u64, 2)),
                        ));
                    }
                    &examples[perm_cache
                        .as_ref()
                        .map(|(_, p)| p[g % examples.len()])
                        .unwrap_or(0)]
                })
                .collect();
            let mut batch = batch;
            if !replay.is_empty() {
                for j in 0..s.replay {
                    let g = (step * s.grad_accumulation + micro) * s.replay + j;
                    let epoch = g / replay.len();
                    if replay_perm.as_ref().is_none_or(|(e, _)| *e != epoch) {
                        replay_perm = Some((
                            epoch,
                            permutation(replay.len(), mix_seed(s.seed, epoch as u64, 4)),
                        ));
                    }
                    let at = replay_perm
                        .as_ref()
                        .map(|(_, p)| p[g % replay.len()])
                        .unwrap_or(0);
                    batch.push(&replay[at]);
                }
            }
            let (loss, n, g) = completion_nll_grads(
                &policy.model,
                &batch,
                Some(&mut rng),
                1.0 / s.grad_accumulation as f64,
                s.control_weight,
            )?;
            loss_sum += loss;
            tokens += n;
            grads = Some(match grads {
                None => g,
                Some(mut acc) => {
                    for v in vars {
                        if let Some(new) = g.get(v.as_tensor()) {
                            let sum = match acc.get(v.as_tensor()) {
                                Some(old) => (old + new)?,
                                None => new.clone(),
                            };
                            acc.insert(v.as_tensor(), sum);
                        }
                    }
                    acc
                }
            });
        }
        let mut grads = grads.ok_or_else(|| TrainError::Invalid("no gradient computed".into()))?;
        let grad_norm = clip_and_step(opt, vars, &mut grads, s.grad_clip)?;
        last_loss = loss_sum / s.grad_accumulation as f64;
        if !last_loss.is_finite() {
            return Err(TrainError::Diverged(format!(
                "{} loss became {last_loss} at step {step}",
                s.stage
            )));
        }
        let done = step + 1;
        // The same line type for SFT and pretraining (`SftLine::Train` and
        // `PretrainLine::Train` serialise alike).
        log.write(&SftLine::Train(TrainStep {
            step: done,
            loss: last_loss,
            lr: Some(lr),
            grad_norm: Some(grad_norm),
            tokens: Some(tokens),
            step_s: Some(t0.elapsed().as_secs_f64()),
        }))?;
        if s.eval_every > 0 && done % s.eval_every == 0 && done < s.steps {
            eval(policy, done, log)?;
        }
        if let Some(b) = bar {
            b.set_position(done as u64);
            b.set_message(format!("loss {last_loss:.4}"));
        }
        let interrupted = crate::interrupt::requested();
        if (s.checkpoint_every > 0 && done % s.checkpoint_every == 0) || interrupted {
            checkpoint_at(policy, opt, &s.checkpoint, done, s.seed, log)?;
        }
        if interrupted {
            return Err(TrainError::Interrupted(s.checkpoint.clone()));
        }
    }
    if let Some(b) = bar {
        b.finish_and_clear();
    }
    Ok(last_loss)
}

/// Reads the report of a finished stage in `dir`.
pub fn read_report(dir: &Path) -> Result<SftReport, TrainError> {
    crate::step::read_report(dir)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    fn fixture_model() -> Model {
        let dir =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../lm/tests/fixtures/qwen3");
        llmctrl_lm::weights::load_hf_model(&dir, &Device::Cpu).unwrap()
    }

    /// The log-probabilities of a packed batch equal those of one row per example.
    fn assert_scores_as_separate_copies(
        model: &Model,
        refs: &[&Example],
        packed: &PackedBatch,
        scored: &[(usize, u32)],
    ) {
        let mut separate = PackedBatch::new();
        let mut scored_sep = Vec::new();
        for e in refs {
            let start = separate.push(&e.ids);
            for j in e.prompt_len..e.ids.len() {
                scored_sep.push((start + j - 1, e.ids[j]));
            }
        }
        let (a, _) = model
            .token_logprobs(packed, scored, 1.0, None, false)
            .unwrap();
        let (b, _) = model
            .token_logprobs(&separate, &scored_sep, 1.0, None, false)
            .unwrap();
        assert_eq!(a.len(), b.len());
        for (x, y) in a.iter().zip(&b) {
            assert!((x - y).abs() < 1e-5, "{x} vs {y}");
        }
    }

    /// A token's loss weight is its role's weight times its scale; an example without scales
    /// weighs as before, and context tokens stay out whatever their scale.
    #[test]
    fn scales_multiply_the_role_weights() {
        let plain = Example::from_segments(
            vec![5, 6],
            vec![(vec![7, 8], Role::Text), (vec![9, 10], Role::Answer)],
            0,
        );
        let (_, _, w) = pack_weighted(&[&plain], 3.0);
        assert_eq!(w, [1.0, 1.0, 3.0, 3.0, 3.0]);
        let scaled = Example::from_segments(
            vec![5, 6],
            vec![
                (vec![7], Role::Context),
                (vec![8], Role::Text),
                (vec![9, 10], Role::Answer),
            ],
            0,
        )
        .with_scales(vec![4.0, 2.0, 0.25, 4.0, 1.0]);
        let (_, scored, w) = pack_weighted(&[&scaled], 3.0);
        assert_eq!(scored.len(), 4, "the context token is not scored");
        assert_eq!(w, [2.0, 0.75, 12.0, 3.0]);
    }

    /// Packing the shared prompt once gives every scored token the log-probability it has
    /// when each example carries its own copy of the prompt.
    #[test]
    fn a_shared_prompt_packed_once_scores_as_separate_copies() {
        let model = fixture_model();
        let v = model.cfg.vocab_size as u32;
        let prefix: Vec<u32> = (0..20u32).map(|t| (t * 7 + 1) % v).collect();
        let examples: Vec<Example> = (0..3u32)
            .map(|r| {
                let mut prompt = prefix.clone();
                prompt.extend((0..3 + r).map(|t| (t * 5 + r * 11 + 2) % v));
                let completion: Vec<u32> = (0..6 + r).map(|t| (t * 3 + r + 4) % v).collect();
                Example::new(prompt, completion, Some(2), 0)
            })
            .collect();
        let refs: Vec<&Example> = examples.iter().collect();
        assert_eq!(shared_prefix(&refs), (20, vec![true; 3]));
        let (shared, scored, weights) = pack_weighted(&refs, 3.0);
        assert_scores_as_separate_copies(&model, &refs, &shared, &scored);
        // The weights: 1 for text, 3 for the answer's tokens (EOS included).
        let expect: Vec<f64> = refs
            .iter()
            .flat_map(|e| {
                (e.prompt_len..e.ids.len()).map(|j| match e.role(j) {
                    Role::Answer => 3.0,
                    _ => 1.0,
                })
            })
            .collect();
        assert_eq!(weights, expect);
    }

    /// An example that starts otherwise (a user prompt alone) is packed on its own, and the
    /// others still share their prefix: the scores equal one copy per example.
    #[test]
    fn examples_outside_the_shared_prompt_are_packed_alone() {
        let model = fixture_model();
        let v = model.cfg.vocab_size as u32;
        let prefix: Vec<u32> = (0..20u32).map(|t| (t * 7 + 1) % v).collect();
        let mut examples: Vec<Example> = (0..3u32)
            .map(|r| {
                let mut prompt = prefix.clone();
                prompt.extend((0..3 + r).map(|t| (t * 5 + r * 11 + 2) % v));
                let completion: Vec<u32> = (0..6 + r).map(|t| (t * 3 + r + 4) % v).collect();
                Example::new(prompt, completion, Some(2), 0)
            })
            .collect();
        let alone: Vec<u32> = (0..5u32).map(|t| (t * 13 + 3) % v).collect();
        examples.insert(1, Example::new(alone, vec![5, 6, 7], None, 0));
        let refs: Vec<&Example> = examples.iter().collect();
        assert_eq!(shared_prefix(&refs), (20, vec![true, false, true, true]));
        let (packed, scored, _) = pack_weighted(&refs, 1.0);
        assert_scores_as_separate_copies(&model, &refs, &packed, &scored);
    }

    /// The plan line (first, as the reasoning now writes it, or last, as older datasets do)
    /// and everything from `</REASONING>` on are the answer; the rest is text; the pieces'
    /// tokens are the whole completion's.
    #[test]
    fn the_plan_line_and_the_controls_are_the_answer_wherever_the_plan_stands() {
        let first = "<REASONING>\nPlan: optimal from position x=0.302 m.\nWe start here.\nMore text.\n</REASONING>\n<CONTROLS>\n0.100, -0.200\n</CONTROLS>";
        let last = "<REASONING>\nWe start here.\nPlan: optimal from position x=0.302 m.\n</REASONING>\n<CONTROLS>\n0.100, -0.200\n</CONTROLS>";
        let spec = llmctrl_lm::TinySpec {
            hidden_size: 16,
            intermediate_size: 32,
            num_hidden_layers: 1,
            num_attention_heads: 2,
            num_key_value_heads: 1,
            head_dim: 8,
            vocab_size: 300,
            max_position_embeddings: 256,
        };
        let corpus = vec![first.to_string(), last.to_string()];
        let policy = Policy::tiny_with(&corpus, &spec, 0, &Device::Cpu).unwrap();
        let decode = |ids: &[u32]| policy.tok.decode(ids).unwrap();
        for (text, plan_piece) in [(first, 1), (last, 1)] {
            let segments = completion_segments(&policy, text).unwrap();
            let joined: Vec<u32> = segments.iter().flat_map(|(ids, _)| ids.clone()).collect();
            assert_eq!(joined, policy.tok.encode(text).unwrap());
            let roles: Vec<Role> = segments.iter().map(|(_, r)| *r).collect();
            let plan = decode(&segments[plan_piece].0);
            assert_eq!(plan, "Plan: optimal from position x=0.302 m.\n", "{text}");
            assert_eq!(segments[plan_piece].1, Role::Answer);
            let tail = decode(&segments.last().unwrap().0);
            assert!(tail.starts_with("</REASONING>\n<CONTROLS>"), "{tail}");
            assert_eq!(*roles.last().unwrap(), Role::Answer);
            assert!(roles[..plan_piece].iter().all(|r| *r == Role::Text));
        }
        // No plan line: all text, nothing weighted.
        let plain = completion_segments(&policy, "<REASONING>\nno plan\n</REASONING>").unwrap();
        assert!(plain.iter().all(|(_, r)| *r == Role::Text));
    }
}
