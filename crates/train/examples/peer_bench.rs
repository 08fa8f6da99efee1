//! Seconds per SFT step and per GRPO step on the peer benchmark's model and data, timed like
//! ../shared/peer-bench/bench_sft.py and bench_grpo.py time TRL, so the two can be compared
//! side by side in one session.
//!
//! cargo run --release -p llmctrl-train --example peer_bench -- [DIR] [--sft-steps N]
//!     [--grpo-steps N] [--warmup W]
//!
//! DIR is the peer-bench directory (default ../shared/peer-bench). Both stages train every
//! weight (TRL's benchmark passes no PEFT config), f32, AdamW lr 2e-4 constant, no weight
//! decay, grad-norm clip 1.0.
//! - SFT: batches of 4 records of assets/sft.jsonl in file order, completion-only loss.
//! - GRPO: one prompt of assets/grpo.jsonl per step, G = 8 completions of exactly 450 tokens
//!   (EOS never stops a row, as TRL's min_new_tokens = 450), temperature 1.0, min-p 0.1;
//!   reward −‖ω_N‖ of a 10-step ZOH detumbling rollout (DOPRI5, rtol 1e-8, atol 1e-10) of the
//!   first 30 numbers of the completion, clipped to ±4 and padded with 0 (the peer's parser);
//!   β = 0.05 against a frozen copy of the initial weights, ε = 0.2, per-sequence mean.
//!
//! Prints one JSON object: medians after the warm-up steps, with the GRPO step split into
//! generation, simulation, the reference model's forward pass, and the policy's forward,
//! backward and AdamW step.

use candle_core::{Device, Tensor};
use llmctrl_control::integrators::Tolerances;
use llmctrl_control::rollout::Simulator;
use llmctrl_control::systems::{Detumbling, DetumblingParams};
use llmctrl_lm::optim::AdamWConfig;
use llmctrl_lm::{causal_lm_loss, AdamW, SamplingConfig};
use llmctrl_train::example::Example;
use llmctrl_train::grpo::completion_logprobs;
use llmctrl_train::grpo_loss::{group_advantages, Aggregation, GrpoObjective};
use llmctrl_train::nll::completion_nll_grads;
use llmctrl_train::policy::load_policy;
use llmctrl_train::step::clip_and_step;
use serde_json::{json, Value};
use std::path::PathBuf;
use std::time::Instant;

const G: usize = 8;
const NEW_TOKENS: usize = 450;

fn arg(args: &[String], name: &str, default: usize) -> Result<usize, Box<dyn std::error::Error>> {
    match args.iter().position(|a| a == name) {
        Some(i) => Ok(args.get(i + 1).ok_or(format!("{name} N"))?.parse()?),
        None => Ok(default),
    }
}

fn median(mut v: Vec<f64>) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

fn read_jsonl(path: &PathBuf) -> Result<Vec<Value>, Box<dyn std::error::Error>> {
    let text = std::fs::read_to_string(path).map_err(|e| format!("{}: {e}", path.display()))?;
    Ok(text
        .lines()
        .filter(|l| !l.trim().is_empty())
        .map(serde_json::from_str)
        .collect::<Result<_, _>>()?)
}

/// The peer's parser: the numbers inside <CONTROLS> (else the whole text), the first 30 as
/// 10 × 3 torques, missing ones 0, each clipped to ±4.
fn peer_controls(text: &str) -> Vec<f64> {
    let src = match text.find("<CONTROLS>") {
        Some(i) => {
            let rest = &text[i + "<CONTROLS>".len()..];
            &rest[..rest.find("</CONTROLS>").unwrap_or(rest.len())]
        }
        None => text,
    };
    let b = src.as_bytes();
    let mut vals = Vec::new();
    let mut i = 0;
    while i < b.len() && vals.len() < 30 {
        let start = i;
        if b[i] == b'-' && i + 1 < b.len() && b[i + 1].is_ascii_digit() {
            i += 1;
        }
        if i < b.len() && b[i].is_ascii_digit() {
            while i < b.len() && b[i].is_ascii_digit() {
                i += 1;
            }
            if i + 1 < b.len() && b[i] == b'.' && b[i + 1].is_ascii_digit() {
                i += 1;
                while i < b.len() && b[i].is_ascii_digit() {
                    i += 1;
                }
            }
            if let Ok(v) = src[start..i].parse::<f64>() {
                if v.is_finite() {
                    vals.push(v.clamp(-4.0, 4.0));
                }
            }
        } else {
            i = start + 1;
        }
    }
    vals.resize(30, 0.0);
    vals
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    llmctrl_lm::alloc::keep_freed_memory();
    let args: Vec<String> = std::env::args().skip(1).collect();
    let dir = args
        .iter()
        .find(|a| !a.starts_with("--") && !a.chars().all(|c| c.is_ascii_digit()))
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from("../shared/peer-bench"));
    let sft_steps = arg(&args, "--sft-steps", 30)?;
    let grpo_steps = arg(&args, "--grpo-steps", 12)?;
    let warmup = arg(&args, "--warmup", 3)?;
    // The autograd path (candle's backprop through the model's ops), for comparison.
    let autograd = args.iter().any(|a| a == "--autograd");
    let dev = Device::Cpu;
    let model_dir = dir.join("assets/model");
    let adam = AdamWConfig {
        lr: 2e-4,
        weight_decay: 0.0,
        ..Default::default()
    };

    // ---- SFT
    let mut policy = load_policy(model_dir.to_str().ok_or("model path")?, None, &[], 0, &dev)?;
    policy.model.set_all_trainable(true);
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(vars.clone(), adam.clone())?;
    let sft = read_jsonl(&dir.join("assets/sft.jsonl"))?;
    let mut examples = Vec::new();
    for r in &sft {
        let p = policy.prompt_ids(r["prompt"].as_str().ok_or("sft prompt")?)?;
        let completion = policy
            .tok
            .encode(r["completion"].as_str().ok_or("sft completion")?)?;
        examples.push(Example::new(p, completion, None, policy.eos()));
    }
    let pad = policy.tok.pad_id.unwrap_or(policy.eos());
    let mut sft_times = Vec::new();
    let mut sft_tokens = Vec::new();
    for step in 0..sft_steps {
        let batch: Vec<&Example> = (0..4)
            .map(|i| &examples[(step * 4 + i) % examples.len()])
            .collect();
        let t0 = Instant::now();
        let mut grads = if autograd {
            let (ids, attn, loss_mask) = collate(&batch, pad, &dev)?;
            let logits = policy
                .model
                .forward_train(&ids, Some(&attn), &mut rand_rng(step))?;
            let (loss, _) = causal_lm_loss(&logits, &ids, &loss_mask)?;
            loss.backward()?
        } else {
            completion_nll_grads(&policy.model, &batch, Some(&mut rand_rng(step)), 1.0, 1.0)?.2
        };
        clip_and_step(&mut opt, &vars, &mut grads, 1.0)?;
        if step >= warmup {
            sft_times.push(t0.elapsed().as_secs_f64());
            sft_tokens.push(batch.iter().map(|e| e.ids.len()).sum::<usize>() as f64);
        }
    }

    // ---- GRPO (fresh weights, as a separate TRL run would have)
    let mut policy = load_policy(model_dir.to_str().ok_or("model path")?, None, &[], 0, &dev)?;
    policy.model.set_all_trainable(true);
    let reference = policy.model.deep_clone()?;
    let vars: Vec<_> = policy.trainable().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(vars.clone(), adam)?;
    let grpo = read_jsonl(&dir.join("assets/grpo.jsonl"))?;
    let sys = Detumbling::new(DetumblingParams::default());
    let sim = Simulator {
        tol: Tolerances {
            rtol: 1e-8,
            atol: 1e-10,
            ..Default::default()
        },
        ..Default::default()
    };
    let objective = GrpoObjective {
        epsilon: 0.2,
        beta: 0.05,
        aggregation: Aggregation::Grpo,
        max_completion_len: NEW_TOKENS,
    };
    let (mut t_step, mut t_gen, mut t_sim) = (vec![], vec![], vec![]);
    let (mut t_ref, mut t_rest) = (vec![], vec![]);
    for step in 0..grpo_steps {
        let rec = &grpo[step % grpo.len()];
        let t0 = Instant::now();
        let prompt = policy.prompt_ids(rec["prompt"].as_str().ok_or("grpo prompt")?)?;
        let sampling = SamplingConfig {
            temperature: 1.0,
            min_p: 0.1,
            max_new_tokens: NEW_TOKENS,
            stop_strings: vec![],
            eos_ids: vec![u32::MAX],
            seed: step as u64,
            ..Default::default()
        };
        let completions =
            llmctrl_lm::generate_group(&policy.model, &prompt, G, &sampling, Some(&policy.tok))?;
        let gen_s = t0.elapsed().as_secs_f64();
        let t1 = Instant::now();
        let w0: Vec<f64> = rec["w0"]
            .as_array()
            .ok_or("grpo w0")?
            .iter()
            .map(|x| x.as_f64().unwrap_or(0.0))
            .collect();
        let mut rewards = Vec::with_capacity(G);
        for c in &completions {
            let text = policy.tok.decode(&c.tokens)?;
            let r = match sim.rollout(&sys, &w0, &peer_controls(&text)) {
                Ok(tr) => -tr.final_state().iter().map(|x| x * x).sum::<f64>().sqrt(),
                Err(_) => -10.0,
            };
            rewards.push(r);
        }
        let sim_s = t1.elapsed().as_secs_f64();
        let t2 = Instant::now();
        let adv = group_advantages(&rewards, true);
        let l = NEW_TOKENS;
        let mut old = vec![0f32; G * l];
        for (row, c) in completions.iter().enumerate() {
            old[row * l..row * l + c.logprobs.len()].copy_from_slice(&c.logprobs);
        }
        let old = Tensor::from_vec(old, (G, l), &dev)?;
        let adv = Tensor::from_vec(adv.iter().map(|&a| a as f32).collect::<Vec<_>>(), G, &dev)?;
        let (ref_s, mut grads) = if autograd {
            let (ref_lp, _) = autograd_logprobs(&reference, &prompt, &completions, pad, &dev)?;
            let ref_s = t2.elapsed().as_secs_f64();
            let (lp, mask) = autograd_logprobs(&policy.model, &prompt, &completions, pad, &dev)?;
            let out = objective.loss(&lp, &old, &ref_lp.detach(), &adv, &mask)?;
            (ref_s, out.loss.backward()?)
        } else {
            let ref_lp = completion_logprobs(&reference, &prompt, &completions, 1.0, false, &dev)?;
            let ref_s = t2.elapsed().as_secs_f64();
            let lp = completion_logprobs(&policy.model, &prompt, &completions, 1.0, true, &dev)?;
            let out = objective.loss(&lp.logprobs, &old, &ref_lp.logprobs, &adv, &lp.mask)?;
            (ref_s, lp.backward(&out.loss.backward()?)?)
        };
        clip_and_step(&mut opt, &vars, &mut grads, 1.0)?;
        if step >= warmup {
            t_gen.push(gen_s);
            t_sim.push(sim_s);
            t_ref.push(ref_s);
            t_rest.push(t2.elapsed().as_secs_f64() - ref_s);
            t_step.push(t0.elapsed().as_secs_f64());
        }
    }
    let sft_s = median(sft_times.clone());
    let grpo_s = median(t_step);
    println!(
        "{}",
        serde_json::to_string_pretty(&json!({
            "path": if autograd { "autograd" } else { "training pass" },
            "sft_seconds_per_step": sft_s,
            "sft_tokens_per_s": median(sft_tokens) / sft_s,
            "sft_steps_timed": sft_times.len(),
            "grpo_seconds_per_step": grpo_s,
            "grpo_breakdown_median_seconds": {
                "generation": median(t_gen),
                "simulation": median(t_sim),
                "reference_forward": median(t_ref),
                "policy_forward_backward_adamw": median(t_rest),
            },
            "grpo_generated_tokens_per_s": (G * NEW_TOKENS) as f64 / grpo_s,
        }))?
    );
    Ok(())
}

/// A padded micro-batch for the autograd path (`--autograd`): ids (B, T), attention mask
/// (B, T), loss mask (B, T) on the targets.
fn collate(
    examples: &[&Example],
    pad: u32,
    device: &Device,
) -> candle_core::Result<(Tensor, Tensor, Tensor)> {
    let t = examples.iter().map(|e| e.ids.len()).max().unwrap_or(1);
    let b = examples.len();
    let mut ids = vec![pad; b * t];
    let mut attn = vec![0u32; b * t];
    let mut loss = vec![0f32; b * t];
    for (row, e) in examples.iter().enumerate() {
        for (j, &id) in e.ids.iter().enumerate() {
            ids[row * t + j] = id;
            attn[row * t + j] = 1;
            // Position j is a loss target when it lies in the completion (EOS included).
            if j >= e.prompt_len {
                loss[row * t + j] = 1.0;
            }
        }
    }
    Ok((
        Tensor::from_vec(ids, (b, t), device)?,
        Tensor::from_vec(attn, (b, t), device)?,
        Tensor::from_vec(loss, (b, t), device)?,
    ))
}

/// Completion log-probabilities (G, L) and mask through candle's autograd (`--autograd`).
fn autograd_logprobs(
    model: &llmctrl_lm::Model,
    prompt: &[u32],
    completions: &[llmctrl_lm::Completion],
    pad: u32,
    dev: &Device,
) -> Result<(Tensor, Tensor), Box<dyn std::error::Error>> {
    let (g, p) = (completions.len(), prompt.len());
    let l = completions
        .iter()
        .map(|c| c.tokens.len())
        .max()
        .unwrap_or(1);
    let t = p + l;
    let mut ids = vec![pad; g * t];
    let mut attn = vec![0u32; g * t];
    let mut mask = vec![0f32; g * l];
    for (row, c) in completions.iter().enumerate() {
        for (j, &id) in prompt.iter().chain(&c.tokens).enumerate() {
            ids[row * t + j] = id;
            attn[row * t + j] = 1;
        }
        mask[row * l..row * l + c.tokens.len()].fill(1.0);
    }
    let ids = Tensor::from_vec(ids, (g, t), dev)?;
    let attn = Tensor::from_vec(attn, (g, t), dev)?;
    let logits = model.forward(&ids, Some(&attn))?;
    let lp = llmctrl_lm::next_token_logprobs(&logits, &ids)?.narrow(1, p - 1, l)?;
    Ok((lp, Tensor::from_vec(mask, (g, l), dev)?))
}

/// The dropout RNG of the training forward (no LoRA here, so it draws nothing).
fn rand_rng(step: usize) -> rand::rngs::StdRng {
    rand::SeedableRng::seed_from_u64(step as u64)
}
