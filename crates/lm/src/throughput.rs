//! Throughput of generation and training on this machine, the figures of issue 4: new tokens
//! per second at batch 1 and 8 (one prompt, a GRPO group), and training tokens per second for
//! forward + backward + AdamW (full-parameter or LoRA).

use crate::error::LmError;
use crate::error::Result;
use crate::generate::{generate_group, SamplingConfig};
use crate::model::lora::LoraConfig;
use crate::model::Model;
use crate::optim::{AdamW, AdamWConfig};
use crate::train_pass::PackedBatch;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};
use serde::{Deserialize, Serialize};
use std::time::Instant;

/// What to time; defaults follow the peer benchmark (200-token prompt, 450 new tokens;
/// training batch 4 × 650 tokens).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ThroughputSpec {
    pub prompt_len: usize,
    /// New tokens per generated row; 0 skips the generation figures.
    pub new_tokens: usize,
    pub train_batch: usize,
    pub train_seq_len: usize,
    /// Timed training steps (after one warm-up step).
    pub train_steps: usize,
    /// LoRA training instead of full-parameter training.
    pub lora: Option<LoraConfig>,
    pub seed: u64,
}

impl Default for ThroughputSpec {
    fn default() -> Self {
        ThroughputSpec {
            prompt_len: 200,
            new_tokens: 450,
            train_batch: 4,
            train_seq_len: 650,
            train_steps: 3,
            lora: None,
            seed: 0,
        }
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ThroughputReport {
    pub generate_batch1_tokens_per_s: f64,
    pub generate_batch8_tokens_per_s: f64,
    pub train_tokens_per_s: f64,
    pub train_seconds_per_step: f64,
    pub trainable_params: usize,
    pub total_params: usize,
}

fn gen_rate(model: &Model, prompt: &[u32], n: usize, new: usize, seed: u64) -> Result<f64> {
    let cfg = SamplingConfig {
        max_new_tokens: new,
        stop_strings: vec![],
        // No EOS: every row runs the full budget, as the peer benchmark does.
        eos_ids: vec![u32::MAX],
        seed,
        ..Default::default()
    };
    let t = Instant::now();
    let out = generate_group(model, prompt, n, &cfg, None)?;
    let tokens: usize = out.iter().map(|c| c.tokens.len()).sum();
    Ok(tokens as f64 / t.elapsed().as_secs_f64())
}

/// Time generation and training of `model` (which is cloned for training, so it is left as is).
pub fn measure(model: &Model, spec: &ThroughputSpec) -> Result<ThroughputReport> {
    let mut rng = StdRng::seed_from_u64(spec.seed);
    let v = model.cfg.vocab_size as u32;
    let prompt: Vec<u32> = (0..spec.prompt_len)
        .map(|_| rng.random_range(0..v))
        .collect();
    // Warm-up (allocator, thread pool), then the timed runs.
    let (b1, b8) = if spec.new_tokens > 0 {
        gen_rate(model, &prompt, 1, 8, spec.seed)?;
        (
            gen_rate(model, &prompt, 1, spec.new_tokens, spec.seed)?,
            gen_rate(model, &prompt, 8, spec.new_tokens, spec.seed)?,
        )
    } else {
        (f64::NAN, f64::NAN)
    };

    // Own copies of the weights, so training does not write into `model`'s variables.
    let mut m = model.deep_clone()?;
    match &spec.lora {
        Some(l) => m.add_lora(l, spec.seed)?,
        None => m.set_all_trainable(true),
    }
    let vars: Vec<_> = m.trainable_vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = AdamW::new(vars, AdamWConfig::default())?;
    let (b, t) = (spec.train_batch, spec.train_seq_len);
    let ids: Vec<u32> = (0..b * t).map(|_| rng.random_range(0..v)).collect();
    // The training pass on b independent rows, every next token scored.
    let mut batch = PackedBatch::new();
    let mut scored = Vec::new();
    for row in ids.chunks_exact(t) {
        let start = batch.push(row);
        scored.extend((0..t - 1).map(|j| (start + j, row[j + 1])));
    }
    let n = scored.len() as f32;
    let mut step = |rng: &mut StdRng| -> Result<()> {
        let (_, tape) = m.token_logprobs(&batch, &scored, 1.0, Some(rng), true)?;
        let tape = tape.ok_or_else(|| LmError::Generation("no tape".into()))?;
        let grads = tape.backward(&vec![-1.0 / n; scored.len()])?;
        opt.step(&grads)?;
        Ok(())
    };
    step(&mut rng)?;
    let t0 = Instant::now();
    for _ in 0..spec.train_steps.max(1) {
        step(&mut rng)?;
    }
    let per_step = t0.elapsed().as_secs_f64() / spec.train_steps.max(1) as f64;
    Ok(ThroughputReport {
        generate_batch1_tokens_per_s: b1,
        generate_batch8_tokens_per_s: b8,
        train_tokens_per_s: (b * t) as f64 / per_step,
        train_seconds_per_step: per_step,
        trainable_params: m.num_trainable_params(),
        total_params: m.num_params(),
    })
}

/// The model a benchmark names: `tiny` or nothing gives the built-in architecture with random
/// weights and its default vocabulary; anything else is a HF directory or a `.gguf` file.
pub fn benchmark_model(name: Option<&str>, device: &candle_core::Device) -> Result<Model> {
    match name {
        None | Some("tiny") => {
            let s = crate::model::tiny::TinySpec::default();
            Model::random(
                crate::model::tiny::tiny_config(&s, s.vocab_size, 0, Some(1)),
                0,
                device,
            )
        }
        Some(p) => Ok(crate::model::weights::load_path(std::path::Path::new(p), device)?.0),
    }
}
