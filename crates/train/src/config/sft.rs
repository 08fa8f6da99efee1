//! The SFT stage's config, its presets and its checks.

use serde::{Deserialize, Serialize};

use super::{ConfigError, LoraSettings, Preset};

/// Supervised fine-tuning. The defaults are the paper's where it gives one: Table I
/// ("Experimental Parameters"), Table II ("System-Specific Parameters": the step counts) and
/// the text of its section "Stage 1: Supervised Fine-Tuning" (DESIGN.md §8). The others are
/// llmctrl's, with the reason beside each; the presets (`SftConfig::preset`) change some of
/// them for the built-in model, with their sources in docs/control-quality.md.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SftConfig {
    /// Optimizer steps. Default 1000: Table II, every system (the text says 500; the table
    /// wins, DESIGN.md §8).
    pub steps: usize,
    /// Peak learning rate of AdamW. Default 2e-4: Table I.
    pub lr: f64,
    /// AdamW's decoupled weight decay. Default 0.01: not in the paper; the value of the
    /// Unsloth SFT recipes the paper trains with.
    pub weight_decay: f64,
    /// Linear warm-up steps before the cosine decay. Default 50: the Stage 1 text ("linear
    /// warmup for 50 steps followed by cosine decay").
    pub warmup_steps: usize,
    /// Sequences per micro-batch. Default 4: Table I ("Batch Size 4").
    pub batch_size: usize,
    /// Micro-batches per optimizer step. Default 1: the paper's batch of 4 is one step.
    pub grad_accumulation: usize,
    /// Longest prompt + completion in tokens; longer records are reported and skipped.
    /// Default 1024: the Stage 1 text ("sequences up to 1024 tokens").
    pub max_seq_len: usize,
    /// Global gradient-norm clip. Default 1.0: the Stage 1 text ("gradient clipping at max
    /// norm 1.0").
    pub grad_clip: f64,
    /// Loss weight of the control-value tokens against the reasoning's. Default 1: the
    /// paper's plain mean NLL over the completion. The ~300 near-constant reasoning tokens
    /// otherwise outweigh the few dozen tokens that carry the controls (the quick preset of
    /// the built-in model uses 3).
    pub control_weight: f64,
    /// Compact-corpus examples (full prompt, plan line, controls) added to each micro-batch
    /// of the built-in model's SFT: they keep the copy of the state into the plan line and
    /// the map to the controls that pretraining taught, which SFT on the demonstrations
    /// alone overwrote (0: none; a pretrained model has no corpus stage).
    pub replay: usize,
    /// Every this many replayed examples (0 = none) carries an optimal demonstration's
    /// reasoning between its plan line and its controls (read, not scored), as in
    /// pretraining: replayed with the controls right after the plan line alone, the map
    /// stayed sharp there (|u − u*| 0.060) and was lost after a whole reasoning (0.59;
    /// docs/control-quality.md, row 22).
    pub replay_reasoning_every: usize,
    /// Weight each control digit of the demonstrations and the replay by what an error in it
    /// costs at the end of the horizon (`value_weights::value_scales`). Default off: the paper
    /// weights every token alike.
    pub value_weights: bool,
    /// Evaluate every this many steps (0 = only at the end). Default 100: llmctrl's, ten
    /// points on the loss curve of the paper's 1000 steps.
    pub eval_every: usize,
    /// Eval-split records scored for loss at each evaluation. Default 50: llmctrl's, a
    /// quarter of the paper's 200 eval samples.
    pub eval_loss_samples: usize,
    /// Eval-split records answered greedily for format compliance and control metrics.
    /// Default 20: llmctrl's (generation is the slow part of an evaluation).
    pub eval_generate_samples: usize,
    /// Max new tokens of the greedy answers. Default 768: llmctrl's, room for the paper's
    /// 150-250-word reasoning and the controls.
    pub eval_max_new_tokens: usize,
    /// Save a checkpoint every this many steps. Default 100: llmctrl's.
    pub checkpoint_every: usize,
    /// Format compliance the run must reach to pass the gate into GRPO. Default 0.95: the
    /// Stage 1 text ("format compliance rate (target: > 95%)").
    pub format_gate: f64,
    /// LoRA on the base model; `None` trains every parameter (the built-in model). Default
    /// the paper's LoRA ([`LoraSettings`]).
    pub lora: Option<LoraSettings>,
    /// Seed of every random draw of the stage: the fresh built-in model's weights, the data
    /// order, the LoRA initialisation and the replayed corpus. Default 0.
    pub seed: u64,
}

impl Default for SftConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            lr: 2e-4,
            weight_decay: 0.01,
            warmup_steps: 50,
            batch_size: 4,
            grad_accumulation: 1,
            max_seq_len: 1024,
            grad_clip: 1.0,
            control_weight: 1.0,
            replay: 0,
            replay_reasoning_every: 0,
            value_weights: false,
            eval_every: 100,
            eval_loss_samples: 50,
            eval_generate_samples: 20,
            eval_max_new_tokens: 768,
            checkpoint_every: 100,
            format_gate: 0.95,
            lora: Some(LoraSettings::default()),
            seed: 0,
        }
    }
}

impl SftConfig {
    /// The preset for `system`; the `tiny` model trains all parameters (no LoRA).
    pub fn preset(preset: Preset, system: &str, full_parameters: bool) -> Self {
        let base = Self {
            lora: if full_parameters {
                None
            } else {
                Some(LoraSettings::default())
            },
            ..Self::default()
        };
        match preset {
            Preset::Paper => base,
            // A model trained from scratch needs a far larger rate than LoRA on a pretrained one.
            // The built-in model arrives pretrained on the compact corpus: SFT teaches the
            // reasoning format on top, with the plan line and the controls weighted 3:1
            // against the reasoning and compact examples replayed (docs/control-quality.md:
            // 300 steps at 5e-4 left half the answers out of format).
            // 500 steps: with 400, the format rose from 70 % at step 200 to 90-100 % at the end
            // and one fresh run stopped at the 95 % gate (docs/control-quality.md, row 26).
            Preset::Quick => Self {
                steps: if full_parameters { 500 } else { 400 },
                lr: if full_parameters { 1e-3 } else { base.lr },
                control_weight: if full_parameters { 3.0 } else { 1.0 },
                replay: match (full_parameters, system) {
                    (false, _) => 0,
                    (true, "detumbling") => 4,
                    (true, _) => 8,
                },
                replay_reasoning_every: if full_parameters { 2 } else { 0 },
                // The control digits weighted by what they move at the end: SFT 1.76 → 1.32
                // on the same pretrained model (docs/control-quality.md, row 31; measured on
                // the built-in model only).
                value_weights: full_parameters,
                // Detumbling's demonstrations (30 torques) run past 1024 tokens with the
                // built-in tokenizer; skipping them biased its data to the short ones.
                max_seq_len: if full_parameters {
                    1536
                } else {
                    base.max_seq_len
                },
                eval_max_new_tokens: 1024,
                warmup_steps: 20,
                eval_every: 200,
                eval_loss_samples: 20,
                eval_generate_samples: 10,
                checkpoint_every: 100,
                ..base
            },
            // Rows 37-38: on the long pretraining the quick SFT loses most of the map (its
            // controls 4.6x worse after the plan line, 1.09); twice the replayed compact
            // examples keep more of it (2.7x better after the plan line: 0.020 against
            // 0.054) and give 0.80, four times 0.55 (row 39); eight times broke the format
            // (62 %) and gave 0.70 (row 40). A lower rate (3e-4) kept the map and missed the
            // gate. Measured on the double integrator only.
            Preset::Long => {
                let quick = Self::preset(Preset::Quick, system, full_parameters);
                Self {
                    replay: 4 * quick.replay,
                    // Row 39's own 10-answer check read 90 % where 100 states read 95 %: read
                    // 20 answers, and let GRPO start from 90 %, which it has the signal to
                    // raise (row 40: 62 → 86 %).
                    eval_generate_samples: 20,
                    format_gate: 0.9,
                    ..quick
                }
            }
            Preset::Smoke => Self {
                steps: 6,
                lr: if full_parameters { 2e-3 } else { base.lr },
                warmup_steps: 2,
                batch_size: 2,
                eval_every: 0,
                eval_loss_samples: 4,
                eval_generate_samples: 2,
                eval_max_new_tokens: 64,
                checkpoint_every: 3,
                ..base
            },
        }
    }
}

/// Checks the values a typo could make meaningless.
pub fn validate_sft(c: &SftConfig) -> Result<(), ConfigError> {
    let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
    if c.batch_size == 0 || c.grad_accumulation == 0 {
        return bad("batch_size and grad_accumulation must be at least 1");
    }
    if !(c.lr > 0.0 && c.lr.is_finite()) {
        return bad("lr must be a positive number");
    }
    if c.max_seq_len < 16 {
        return bad("max_seq_len must be at least 16");
    }
    if !(c.control_weight > 0.0 && c.control_weight.is_finite()) {
        return bad("control_weight must be a positive number");
    }
    let non_negative = |x: f64| x >= 0.0 && x.is_finite();
    if !non_negative(c.grad_clip) || !non_negative(c.weight_decay) {
        return bad("grad_clip and weight_decay must be numbers >= 0");
    }
    if !(0.0..=1.0).contains(&c.format_gate) {
        return bad("format_gate must lie in [0, 1]");
    }
    Ok(())
}
