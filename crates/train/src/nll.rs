//! The next-token NLL that SFT and pretraining train on: a micro-batch's loss and
//! gradients, the mean over a held-out set, and the training loop both stages run (seeded
//! batches, accumulation, clipping, the log, checkpoints and resume).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::backprop::GradStore;
use llmctrl_lm::Model;
use rand::rngs::StdRng;
use rand::SeedableRng;

use crate::checkpoint::{self, Position};
use crate::example::Example;
use crate::logs::{JsonlLog, SftLine, TrainStep};
use crate::packing::{pack, pack_weighted};
use crate::policy::Policy;
use crate::step::{clip_and_step, mix_seed, permutation, restore_state, save_state, TrainError};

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
