//! Group relative policy optimisation (paper §"Stage 2", Eq. L_GRPO; DESIGN.md §8).
//!
//! Each step: draw a state, sample G completions from the current policy (the prompt's KV
//! cache shared by the group), decode and simulate each, score it with the task reward under
//! the curriculum weights of this step, form group-relative advantages, and minimise the
//! clipped surrogate plus β·KL(k3) against the frozen SFT policy, μ passes per batch.
//!
//! Long because it is one training step and its loop (sample, score, advantages, μ passes,
//! log, checkpoint); the objective itself is `grpo_loss`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use candle_core::{Device, Tensor, Var};
use llmctrl_lm::{Completion, Model, PackedBatch, SamplingConfig, Tape};
use llmctrl_tasks::{Record, Reference, RewardBreakdown, Task, Tasks};
use serde::{Deserialize, Serialize};

use crate::checkpoint::{self, Position};
use crate::config::GrpoConfig;
use crate::grpo_loss::{group_advantages, GrpoObjective};
use crate::logs::{GrpoStep, JsonlLog};
use crate::policy::Policy;
use crate::step::{
    clip_and_step, mix_seed, optimizer, progress_bar, restore_state, save_state, TrainError,
};

/// One sampled group, decoded and scored.
pub struct Group {
    pub prompt: Vec<u32>,
    pub completions: Vec<Completion>,
    pub texts: Vec<String>,
    pub rewards: Vec<RewardBreakdown>,
}

/// What a group answers: the prompt text, the state it starts from and what its answers
/// are measured against.
pub struct GroupProblem<'a> {
    /// The task whose horizon the prompt states (the rest of it, for a closed-loop replan).
    pub task: &'a Task,
    /// System and user prompt joined by a blank line (a record's `prompt`).
    pub prompt: String,
    pub initial_state: Vec<f64>,
    pub reference: Reference,
}

impl<'a> GroupProblem<'a> {
    /// A dataset record's own problem: the full horizon from its start.
    pub fn of_record(task: &'a Task, record: &Record) -> Self {
        Self {
            task,
            prompt: record.prompt.clone(),
            initial_state: record.initial_state.clone(),
            reference: record.reference(),
        }
    }
}

/// Samples and scores the G completions of one problem. With `faithfulness_weight` w > 0,
/// each total loses w × [`Task::faithfulness_penalty`] (the second value returned holds the
/// penalties, empty when w = 0).
pub fn sample_group(
    policy: &Policy,
    problem: &GroupProblem,
    sampling: &SamplingConfig,
    g: usize,
    progress: f64,
    faithfulness_weight: f64,
) -> Result<(Group, Vec<f64>, f64, f64), TrainError> {
    let prompt = policy.prompt_ids(&problem.prompt)?;
    let t0 = Instant::now();
    let completions =
        llmctrl_lm::generate_group(&policy.model, &prompt, g, sampling, Some(&policy.tok))?;
    let gen_s = t0.elapsed().as_secs_f64();
    let t1 = Instant::now();
    let (task, s0, reference) = (problem.task, &problem.initial_state, &problem.reference);
    let mut texts = Vec::with_capacity(g);
    let mut rewards = Vec::with_capacity(g);
    let mut penalties = Vec::new();
    for c in &completions {
        let text = policy
            .tok
            .decode(&c.tokens)
            .map_err(|e| TrainError::Policy(e.into()))?;
        let mut r = task.reward(s0, reference, &text, progress);
        if faithfulness_weight > 0.0 {
            let p = task.faithfulness_penalty(s0, &reference.target, &text);
            r.total -= faithfulness_weight * p;
            penalties.push(p);
        }
        rewards.push(r);
        texts.push(text);
    }
    let sim_s = t1.elapsed().as_secs_f64();
    Ok((
        Group {
            prompt,
            completions,
            texts,
            rewards,
        },
        penalties,
        gen_s,
        sim_s,
    ))
}

/// The problem of training step `step`'s state `slot` in the closed loop of
/// `cfg.closed_loop_every` = K, and the replan j it stands at: j is drawn uniformly from
/// {0, K, 2K, …} < N. For j > 0 the current policy plans greedily from the record's start
/// (a failed parse holds zero control, as in the evaluation's loop), its first j controls act
/// on the nominal model, and the problem is the rest of the horizon from the reached state
/// (`rests[j]`, [`Task::remaining`]) with the record's target, scored against the expert
/// re-solved there. The states the loop visits are the policy's own: the prompts it meets
/// when `eval --closed-loop K` replans.
#[allow(clippy::too_many_arguments)]
pub fn closed_loop_problem<'a>(
    policy: &Policy,
    task: &'a Task,
    rests: &'a [Option<Task>],
    record: &Record,
    cfg: &GrpoConfig,
    step: usize,
    slot: usize,
) -> Result<(GroupProblem<'a>, usize), TrainError> {
    let n = task.system().steps();
    let k = cfg.closed_loop_every;
    let replans = n.div_ceil(k.max(1));
    let j = k * (mix_seed(cfg.seed, step as u64, 30 + slot as u64) % replans as u64) as usize;
    let Some(rest) = rests.get(j).and_then(Option::as_ref).filter(|_| j > 0) else {
        return Ok((GroupProblem::of_record(task, record), 0));
    };
    let greedy = SamplingConfig {
        greedy: true,
        max_new_tokens: cfg.max_new_tokens,
        ..SamplingConfig::default()
    };
    let prompt = policy.prompt_ids(&record.prompt)?;
    let plan = llmctrl_lm::generate_group(&policy.model, &prompt, 1, &greedy, Some(&policy.tok))?;
    let text = match plan.first() {
        Some(c) => policy
            .tok
            .decode(&c.tokens)
            .map_err(|e| TrainError::Policy(e.into()))?,
        None => String::new(),
    };
    let controls = task.decode(&text).controls;
    let s_j = task
        .state_after(&record.initial_state, &controls, j)
        .map_err(|e| TrainError::Invalid(format!("closed loop, record {}: {e}", record.id)))?;
    // The expert re-solved there as the evaluation's loop does: orbit raising's cold shooting
    // stalls from most mid-transfer states the policy reaches (with a cold solve alone, the
    // quick preset's runs kept 0 and 3 of their ~30 drawn replans), so it is warm-started
    // from the rest of the record's own expert plan. A state whose rollout fails keeps the
    // record's full-horizon problem.
    let tail = record.controls[j.min(record.controls.len())..].concat();
    let Ok(reference) = rest.replan_reference(&s_j, &record.target, &tail) else {
        return Ok((GroupProblem::of_record(task, record), 0));
    };
    let prompt = rest
        .prompt_with_target(&s_j, &record.target)
        .map_err(|e| TrainError::Invalid(format!("closed loop, record {}: {e}", record.id)))?;
    Ok((
        GroupProblem {
            task: rest,
            prompt: prompt.text(),
            initial_state: s_j,
            reference,
        },
        j,
    ))
}

/// Per-token log-probabilities of a group's completions, from the hand-written training pass
/// (`Model::token_logprobs`), with what their backward needs.
pub struct CompletionLogprobs {
    /// (G, L); a tracked leaf when the pass kept its tape, so a loss built on it has a
    /// gradient here for [`CompletionLogprobs::backward`].
    pub logprobs: Tensor,
    /// (G, L): 1 for a real completion token, 0 for padding.
    pub mask: Tensor,
    tape: Option<Tape>,
    /// Flat (G·L) index of each scored token, in the pass's order.
    slots: Vec<usize>,
}

impl CompletionLogprobs {
    /// Gradients of the weights from `grads`, the store of a loss built on `logprobs`.
    pub fn backward(self, grads: &GradStore) -> Result<GradStore, TrainError> {
        let tape = self.tape.ok_or_else(|| {
            TrainError::Invalid("log-probabilities computed without a tape".into())
        })?;
        let d: Vec<f32> = match grads.get(&self.logprobs) {
            Some(g) => g.flatten_all()?.to_vec1()?,
            None => vec![0.0; self.logprobs.elem_count()],
        };
        let upstream: Vec<f32> = self.slots.iter().map(|&i| d[i]).collect();
        Ok(tape.backward(&upstream)?)
    }
}

/// Per-token log-probabilities of each completion under `model` (G, L) with the mask of
/// valid tokens (G, L); `temperature` scales the logits as the sampler did. With `keep`, the
/// result can be differentiated ([`CompletionLogprobs::backward`]).
pub fn completion_logprobs(
    model: &Model,
    prompt: &[u32],
    completions: &[Completion],
    temperature: f64,
    keep: bool,
    device: &Device,
) -> Result<CompletionLogprobs, TrainError> {
    let g = completions.len();
    let p = prompt.len();
    if p == 0 {
        return Err(TrainError::Invalid("empty prompt".into()));
    }
    let l = completions
        .iter()
        .map(|c| c.tokens.len())
        .max()
        .unwrap_or(0)
        .max(1);
    // The prompt once, each completion continuing it: the group's shared prompt is computed
    // once (as the sampler's shared cache), and no row is padded.
    let mut batch = PackedBatch::new();
    let prompt_row = batch.push(prompt);
    let mut mask = vec![0f32; g * l];
    let mut scored = Vec::new();
    let mut slots = Vec::new();
    for (row, c) in completions.iter().enumerate() {
        let start = batch.push_continuation(prompt_row, &c.tokens)?;
        for (k, &tok) in c.tokens.iter().enumerate() {
            mask[row * l + k] = 1.0;
            // Token k is scored from the row before it: the prompt's last token for k = 0.
            let at = if k == 0 {
                prompt_row + p - 1
            } else {
                start + k - 1
            };
            scored.push((at, tok));
            slots.push(row * l + k);
        }
    }
    let (lp, tape) = model.token_logprobs(&batch, &scored, temperature, None, keep)?;
    let mut full = vec![0f32; g * l];
    for (&s, &v) in slots.iter().zip(&lp) {
        full[s] = v;
    }
    let lp = Tensor::from_vec(full, (g, l), device)?;
    let logprobs = if keep {
        Var::from_tensor(&lp)?.as_tensor().clone()
    } else {
        lp
    };
    Ok(CompletionLogprobs {
        logprobs,
        mask: Tensor::from_vec(mask, (g, l), device)?,
        tape,
        slots,
    })
}

/// The outcome of a GRPO run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GrpoReport {
    pub steps: usize,
    /// Mean reward of the fixed eval states (same seeds) before and after training.
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_reward_before: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_reward_after: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_final_error_before: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_final_error_after: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_format_before: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub eval_format_after: f64,
    #[serde(deserialize_with = "crate::step::f64_or_nan")]
    pub wall_s: f64,
    pub policy_dir: PathBuf,
}

/// The task of `record` in `tasks`.
fn task_of<'a>(tasks: &'a dyn Tasks, record: &Record) -> Result<&'a Task, TrainError> {
    tasks
        .task_of(&record.system)
        .map_err(|e| TrainError::Invalid(format!("record {}: {e}", record.id)))
}

/// Mean reward, final error and format compliance of `policy` on `states` with fixed seeds.
pub fn eval_reward(
    policy: &Policy,
    tasks: &dyn Tasks,
    states: &[Record],
    cfg: &GrpoConfig,
) -> Result<(f64, f64, f64), TrainError> {
    let (mut r, mut e, mut f, mut n, mut ne) = (0.0, 0.0, 0.0, 0usize, 0usize);
    for (i, rec) in states.iter().enumerate() {
        let sampling = sampling_config(cfg, mix_seed(cfg.seed, i as u64, 99));
        let problem = GroupProblem::of_record(task_of(tasks, rec)?, rec);
        let (group, _, _, _) = sample_group(
            policy,
            &problem,
            &sampling,
            cfg.group_size,
            1.0,
            cfg.faithfulness_weight,
        )?;
        for b in &group.rewards {
            r += b.total;
            f += (b.format >= 1.0) as u8 as f64;
            n += 1;
            if let Some(fe) = b.final_error {
                e += fe;
                ne += 1;
            }
        }
    }
    let n = n.max(1) as f64;
    Ok((r / n, if ne > 0 { e / ne as f64 } else { f64::NAN }, f / n))
}

fn sampling_config(cfg: &GrpoConfig, seed: u64) -> SamplingConfig {
    SamplingConfig {
        greedy: false,
        temperature: cfg.temperature,
        top_k: cfg.top_k,
        top_p: cfg.top_p,
        min_p: cfg.min_p,
        max_new_tokens: cfg.max_new_tokens,
        seed,
        ..SamplingConfig::default()
    }
}

/// Where a GRPO run writes: its stage directory and its log.
pub type GrpoPaths = crate::stage_dir::StagePaths;

fn mean(v: impl Iterator<Item = f64>) -> f64 {
    let (s, n) = v.fold((0.0, 0usize), |(s, n), x| (s + x, n + 1));
    if n == 0 {
        f64::NAN
    } else {
        s / n as f64
    }
}

/// Runs GRPO on `policy` (prepared for training) against the frozen `reference`.
#[allow(clippy::too_many_arguments)]
pub fn run_grpo(
    policy: &mut Policy,
    reference: &Model,
    tasks: &dyn Tasks,
    train: &[Record],
    eval: &[Record],
    cfg: &GrpoConfig,
    paths: &GrpoPaths,
    resume: bool,
    show_progress: bool,
) -> Result<GrpoReport, TrainError> {
    crate::config::validate_grpo(cfg)?;
    if train.is_empty() {
        return Err(TrainError::Invalid(
            "GRPO needs at least one training state".into(),
        ));
    }
    crate::interrupt::install();
    let started = Instant::now();
    let device = policy.model.device().clone();
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let (mut opt, schedule) =
        optimizer(&vars, cfg.lr, cfg.weight_decay, cfg.warmup_steps, cfg.steps)?;
    let objective = GrpoObjective {
        epsilon: cfg.epsilon,
        beta: cfg.beta,
        aggregation: cfg.aggregation,
        max_completion_len: cfg.max_new_tokens,
    };
    let eval_states = &eval[..cfg.eval_states.min(eval.len())];
    // The rest of the problem at each replan j of the closed loop (index j; None elsewhere).
    // One system's: a joint run's systems have their own horizons.
    let rests: Vec<Option<Task>> = match (cfg.closed_loop_every, tasks.all().as_slice()) {
        (0, _) => Vec::new(),
        (k, [task]) => (0..task.system().steps())
            .map(|j| (j > 0 && j % k == 0).then(|| task.remaining(j)).transpose())
            .collect::<Result<_, _>>()
            .map_err(|e| TrainError::Invalid(format!("closed loop: {e}")))?,
        (_, several) => {
            return Err(TrainError::Invalid(format!(
                "closed_loop_every is for one system's GRPO; this run has {}",
                several.len()
            )))
        }
    };
    let mut start_step = 0;
    let mut keep_lines = None;
    let mut before = None;
    if resume && checkpoint::exists(&paths.checkpoint()) {
        let pos = restore_state(policy, &mut opt, &paths.checkpoint(), cfg.seed, &device)?;
        start_step = pos.step;
        keep_lines = Some(pos.log_lines);
        if let (Some(r), Some(e), Some(f)) = (
            pos.extra.get("eval_reward_before"),
            pos.extra.get("eval_final_error_before"),
            pos.extra.get("eval_format_before"),
        ) {
            before = Some((*r, *e, *f));
        }
        eprintln!("grpo: resuming at step {start_step}");
    }
    let before = match before {
        Some(b) => b,
        None => eval_reward(policy, tasks, eval_states, cfg)?,
    };
    let mut extra = BTreeMap::new();
    extra.insert("eval_reward_before".to_string(), before.0);
    extra.insert("eval_final_error_before".to_string(), before.1);
    extra.insert("eval_format_before".to_string(), before.2);
    let mut log = JsonlLog::open(&paths.log, keep_lines)?;
    let bar = progress_bar(show_progress, cfg.steps, start_step, "grpo");
    for step in start_step..cfg.steps {
        let lr = schedule.lr(step);
        opt.set_lr(lr);
        let progress = step as f64 / cfg.steps.max(1) as f64;
        let (mut t_gen, mut t_sim, mut t_back) = (0.0, 0.0, 0.0);
        let mut all_rewards: Vec<RewardBreakdown> = Vec::new();
        let mut zero_std_groups = 0usize;
        let mut batches = Vec::with_capacity(cfg.states_per_step);
        let mut replan_steps = Vec::new();
        let mut all_penalties = Vec::new();
        for s in 0..cfg.states_per_step {
            let pick =
                (mix_seed(cfg.seed, step as u64, 10 + s as u64) % train.len() as u64) as usize;
            let sampling = sampling_config(cfg, mix_seed(cfg.seed, step as u64, 20 + s as u64));
            let task = task_of(tasks, &train[pick])?;
            let problem = if cfg.closed_loop_every > 0 {
                let (p, j) = closed_loop_problem(policy, task, &rests, &train[pick], cfg, step, s)?;
                replan_steps.push(j);
                p
            } else {
                GroupProblem::of_record(task, &train[pick])
            };
            let (group, penalties, gen_s, sim_s) = sample_group(
                policy,
                &problem,
                &sampling,
                cfg.group_size,
                progress,
                cfg.faithfulness_weight,
            )?;
            all_penalties.extend(penalties);
            t_gen += gen_s;
            t_sim += sim_s;
            let totals: Vec<f64> = group.rewards.iter().map(|r| r.total).collect();
            let adv = group_advantages(&totals, cfg.scale_rewards_by_std);
            if adv.iter().all(|a| a.abs() < 1e-12) {
                zero_std_groups += 1;
            }
            all_rewards.extend(group.rewards.iter().cloned());
            batches.push((group, adv));
        }
        // Old-policy log-probabilities are those the sampler recorded; the reference's come
        // from one forward pass of the frozen SFT model.
        let t2 = Instant::now();
        let mut prepared = Vec::with_capacity(batches.len());
        for (group, adv) in &batches {
            let l = group
                .completions
                .iter()
                .map(|c| c.tokens.len())
                .max()
                .unwrap_or(0)
                .max(1);
            let mut old = vec![0f32; group.completions.len() * l];
            let mut trunc = vec![1f32; group.completions.len() * l];
            for (row, c) in group.completions.iter().enumerate() {
                for (j, &lp) in c.logprobs.iter().enumerate() {
                    old[row * l + j] = lp;
                }
                if cfg.mask_truncated && c.finish.truncated() {
                    trunc[row * l..(row + 1) * l].fill(0.0);
                }
            }
            let old = Tensor::from_vec(old, (group.completions.len(), l), &device)?;
            let trunc = Tensor::from_vec(trunc, (group.completions.len(), l), &device)?;
            let ref_lp = completion_logprobs(
                reference,
                &group.prompt,
                &group.completions,
                cfg.temperature,
                false,
                &device,
            )?
            .logprobs;
            let adv = Tensor::from_vec(
                adv.iter().map(|&a| a as f32).collect::<Vec<_>>(),
                group.completions.len(),
                &device,
            )?;
            prepared.push((old, ref_lp.detach(), adv, trunc));
        }
        let (mut kl_sum, mut clip_sum, mut pl_sum, mut gn_sum, mut n_upd) =
            (0.0, 0.0, 0.0, 0.0, 0usize);
        for _ in 0..cfg.inner_iterations {
            for ((group, _), (old, ref_lp, adv, trunc)) in batches.iter().zip(&prepared) {
                if trunc.sum_all()?.to_scalar::<f32>()? == 0.0 {
                    continue;
                }
                let clp = completion_logprobs(
                    &policy.model,
                    &group.prompt,
                    &group.completions,
                    cfg.temperature,
                    true,
                    &device,
                )?;
                let mask = (&clp.mask * trunc)?;
                let out = objective.loss(&clp.logprobs, old, ref_lp, adv, &mask)?;
                let loss = (&out.loss / cfg.states_per_step as f64)?;
                let mut grads = clp.backward(&loss.backward()?)?;
                let gn = clip_and_step(&mut opt, &vars, &mut grads, cfg.grad_clip)?;
                kl_sum += out.kl;
                clip_sum += out.clip_fraction;
                pl_sum += out.policy_loss;
                gn_sum += gn;
                n_upd += 1;
            }
        }
        t_back += t2.elapsed().as_secs_f64();
        let totals: Vec<f64> = all_rewards.iter().map(|r| r.total).collect();
        let reward_mean = mean(totals.iter().copied());
        let reward_std = (mean(totals.iter().map(|r| (r - reward_mean).powi(2)))).sqrt();
        let upd = n_upd.max(1) as f64;
        let done = step + 1;
        let completion_len = mean(
            batches
                .iter()
                .flat_map(|(g, _)| g.completions.iter().map(|c| c.tokens.len() as f64)),
        );
        let mut components = vec![
            ("lqr", mean(all_rewards.iter().map(|r| r.lqr))),
            ("terminal", mean(all_rewards.iter().map(|r| r.terminal))),
            ("constraint", mean(all_rewards.iter().map(|r| r.constraint))),
            ("format", mean(all_rewards.iter().map(|r| r.format))),
            ("aux", mean(all_rewards.iter().map(|r| r.aux))),
        ];
        if cfg.faithfulness_weight > 0.0 {
            // The mean penalty in [0, 1], before its weight.
            components.push(("faithfulness", mean(all_penalties.iter().copied())));
        }
        log.write(&GrpoStep {
            step: done,
            reward_mean,
            reward_std: Some(reward_std),
            rewards: totals,
            components: components
                .into_iter()
                .map(|(k, v)| (k.to_string(), v))
                .collect(),
            zero_std_fraction: Some(zero_std_groups as f64 / cfg.states_per_step as f64),
            kl: Some(kl_sum / upd),
            clip_fraction: Some(clip_sum / upd),
            policy_loss: Some(pl_sum / upd),
            replan_steps: (cfg.closed_loop_every > 0).then_some(replan_steps),
            grad_norm: Some(gn_sum / upd),
            updates: Some(n_upd),
            lr: Some(lr),
            completion_len: Some(completion_len),
            format_compliance: Some(mean(
                all_rewards.iter().map(|r| (r.format >= 1.0) as u8 as f64),
            )),
            final_error_mean: Some(mean(all_rewards.iter().filter_map(|r| r.final_error))),
            time_generation_s: Some(t_gen),
            time_simulation_s: Some(t_sim),
            time_backward_s: Some(t_back),
        })?;
        if let Some(b) = &bar {
            b.set_position(done as u64);
            b.set_message(format!("reward {reward_mean:.3}"));
        }
        let interrupted = crate::interrupt::requested();
        if (cfg.checkpoint_every > 0 && done % cfg.checkpoint_every == 0)
            || interrupted
            || done == cfg.steps
        {
            save_state(
                policy,
                &opt,
                &paths.checkpoint(),
                &Position {
                    step: done,
                    seed: cfg.seed,
                    log_lines: log.lines(),
                    extra: extra.clone(),
                },
            )?;
        }
        if interrupted {
            return Err(TrainError::Interrupted(paths.checkpoint()));
        }
    }
    if let Some(b) = &bar {
        b.finish_and_clear();
    }
    let after = eval_reward(policy, tasks, eval_states, cfg)?;
    let policy_dir = policy.save(&paths.out)?;
    let report = GrpoReport {
        steps: cfg.steps,
        eval_reward_before: before.0,
        eval_reward_after: after.0,
        eval_final_error_before: before.1,
        eval_final_error_after: after.1,
        eval_format_before: before.2,
        eval_format_after: after.2,
        wall_s: started.elapsed().as_secs_f64(),
        policy_dir,
    };
    crate::step::write_report(&paths.report(), &report)?;
    Ok(report)
}

/// Reads the report of a finished stage in `dir`.
pub fn read_report(dir: &Path) -> Result<GrpoReport, TrainError> {
    crate::step::read_report(dir)
}
