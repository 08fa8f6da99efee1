//! One typed config per stage (TOML, unknown keys rejected), with the paper's defaults
//! (DESIGN.md §8; Tables I–II of the paper) and the `smoke`, `quick` and `paper` presets.

use std::path::Path;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::grpo_loss::Aggregation;

#[derive(Debug, Error)]
pub enum ConfigError {
    #[error("reading config {path}: {source}")]
    Read {
        path: String,
        #[source]
        source: std::io::Error,
    },
    #[error("config {path}: {message}")]
    Parse { path: String, message: String },
    #[error("unknown preset '{0}' (expected smoke, quick or paper)")]
    Preset(String),
    #[error("config: {0}")]
    Invalid(String),
}

/// How much compute a run gets.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Preset {
    /// Seconds: for CI and end-to-end tests.
    Smoke,
    /// Minutes per system on 2 CPU cores with the `tiny` model (the CPU default).
    Quick,
    /// A pretraining of 76,800 short prompted examples on a narrower model, then the quick SFT
    /// at four times its replay (format gate 90 %) and the quick GRPO (docs/control-quality.md,
    /// rows 37-39): about an hour per system on 2 CPU cores (issue 11's longer CPU preset).
    Long,
    /// The paper's step counts.
    Paper,
}

impl Preset {
    pub fn parse(s: &str) -> Result<Self, ConfigError> {
        match s {
            "smoke" => Ok(Preset::Smoke),
            "quick" => Ok(Preset::Quick),
            "long" => Ok(Preset::Long),
            "paper" => Ok(Preset::Paper),
            other => Err(ConfigError::Preset(other.to_string())),
        }
    }
}

/// LoRA settings (DESIGN.md §7): the paper's "LoRA-Based Fine-Tuning" section — rank 8,
/// alpha 16, dropout 0.05 on the query and value projections of every attention block.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoraSettings {
    /// Rank r of the update B·A. Default 8: the paper (Table I, "LoRA (rank 8)").
    pub rank: usize,
    /// Scale α: the update is (α / r)·B·A. Default 16: the paper's LoRA section.
    pub alpha: f64,
    /// Dropout on the adapter's input while training. Default 0.05: the paper's LoRA section.
    pub dropout: f64,
    /// The linear layers that get an adapter, by their HF names. Default `q_proj`, `v_proj`:
    /// the paper's "query and value projection layers".
    pub target_modules: Vec<String>,
}

impl Default for LoraSettings {
    fn default() -> Self {
        Self {
            rank: 8,
            alpha: 16.0,
            dropout: 0.05,
            target_modules: vec!["q_proj".into(), "v_proj".into()],
        }
    }
}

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
    /// costs at the end of the horizon (`pretrain::value_scales`). Default off: the paper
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

/// Pretraining of the built-in model on the compact corpus of expert solutions (DESIGN.md §7;
/// not in the paper, whose base model is pretrained): what a base model's pretraining gives a
/// pretrained model, the map from a start to the expert's controls.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PretrainConfig {
    /// Optimizer steps (0: no pretraining).
    pub steps: usize,
    /// Solved starts in the corpus.
    pub samples: usize,
    pub lr: f64,
    pub weight_decay: f64,
    pub warmup_steps: usize,
    pub batch_size: usize,
    pub grad_clip: f64,
    /// Evaluate every this many steps (0 = only at the end).
    pub eval_every: usize,
    /// Held-out corpus examples answered greedily at each evaluation.
    pub eval_samples: usize,
    pub checkpoint_every: usize,
    pub seed: u64,
    /// Every this many examples (0 = none) carries the full reasoning of an optimal
    /// demonstration between the prompt and the plan line, so that the copy of the state into
    /// the plan line is learned across the distance it has in an answer.
    pub reasoning_every: usize,
    /// Share of the other examples written with no prompt at all: the plan line is read, not
    /// scored, and the controls are scored. They teach the map from the plan line to the
    /// controls at a third of the tokens of an example with a prompt.
    pub bare_share: f64,
    /// Weight each control digit by what an error in it costs at the end of the horizon
    /// (its control's sensitivity × its place value; `pretrain::value_scales`).
    pub value_weights: bool,
    /// A first phase of this many steps (0: none) on bare examples alone, before the `steps`
    /// of the mix: the map from the plan line to the controls is learned on the cheapest
    /// examples, then the mix carries it behind the prompt (docs/control-quality.md, row 33).
    pub map_steps: usize,
    /// Examples a step in the map phase.
    pub map_batch_size: usize,
    /// The size of the built-in model that pretraining builds.
    pub model: llmctrl_lm::TinySpec,
}

impl Default for PretrainConfig {
    fn default() -> Self {
        Self {
            steps: 0,
            samples: 20_000,
            lr: 2e-3,
            weight_decay: 0.01,
            warmup_steps: 50,
            batch_size: 32,
            grad_clip: 1.0,
            eval_every: 0,
            eval_samples: 64,
            checkpoint_every: 200,
            seed: 0,
            reasoning_every: 0,
            bare_share: 0.0,
            value_weights: false,
            map_steps: 0,
            map_batch_size: 128,
            model: llmctrl_lm::TinySpec::default(),
        }
    }
}

impl PretrainConfig {
    /// Optimizer steps of both phases: the map phase, then the mix.
    pub fn total_steps(&self) -> usize {
        self.map_steps + self.steps
    }

    /// The preset for `system` (the built-in model only; a pretrained model skips it).
    pub fn preset(preset: Preset, system: &str, full_parameters: bool) -> Self {
        let base = Self::default();
        if !full_parameters {
            return base;
        }
        // Orbit raising's expert takes 25 ms a start: its corpus is kept small.
        let samples = if system == "orbit_raising" {
            8_000
        } else {
            20_000
        };
        match preset {
            Preset::Smoke => Self {
                steps: 4,
                samples: 64,
                batch_size: 8,
                warmup_steps: 1,
                eval_samples: 4,
                checkpoint_every: 2,
                ..base
            },
            // Detumbling's 30 torques make its examples about twice as long: half the batch
            // keeps the stage near the others' 11 minutes on 2 cores.
            // Every second example carries a reasoning between its plan line and its controls
            // (docs/control-quality.md, rows 20-25; examples with no prompt, `bare_share`,
            // learned the map worse: row 21). Value weights: −40 % final error on the map
            // learned from bare examples (rows 28-29), −5 % within this mix (row 30).
            Preset::Quick => Self {
                steps: 400,
                samples,
                batch_size: if system == "detumbling" { 16 } else { 32 },
                warmup_steps: 30,
                eval_every: 100,
                reasoning_every: 2,
                value_weights: true,
                ..base
            },
            // Row 37 of docs/control-quality.md: 76,800 short prompted examples (a prompt, the
            // plan line and the controls, all scored but the prompt) on a narrower model learn
            // the map behind the prompt to 0.17 (16x better than zero control); the quick mix,
            // half of it long examples, reaches 1.05. Measured on the double integrator only.
            Preset::Long => Self {
                steps: 600,
                samples: samples * 4,
                batch_size: if system == "detumbling" { 64 } else { 128 },
                warmup_steps: 30,
                eval_every: 100,
                reasoning_every: 0,
                bare_share: 0.0,
                value_weights: true,
                model: llmctrl_lm::TinySpec {
                    hidden_size: 192,
                    intermediate_size: 576,
                    head_dim: 48,
                    ..llmctrl_lm::TinySpec::default()
                },
                ..base
            },
            Preset::Paper => Self {
                steps: 6000,
                samples: samples * 4,
                ..base
            },
        }
    }
}

pub fn validate_pretrain(c: &PretrainConfig) -> Result<(), ConfigError> {
    let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
    if c.steps > 0 && (c.batch_size == 0 || c.samples < 2) {
        return bad("pretraining needs batch_size >= 1 and samples >= 2");
    }
    if !(c.lr > 0.0 && c.lr.is_finite()) {
        return bad("lr must be a positive number");
    }
    let non_negative = |x: f64| x >= 0.0 && x.is_finite();
    if !non_negative(c.grad_clip) || !non_negative(c.weight_decay) {
        return bad("grad_clip and weight_decay must be >= 0");
    }
    if !(0.0..=1.0).contains(&c.bare_share) {
        return bad("bare_share must be within [0, 1]");
    }
    if c.map_steps > 0 && (c.map_batch_size == 0 || c.samples < 2) {
        return bad("a map phase needs map_batch_size >= 1 and samples >= 2");
    }
    let m = &c.model;
    if m.hidden_size == 0
        || m.num_hidden_layers == 0
        || m.num_hidden_layers > 64
        || m.num_attention_heads == 0
        || m.num_key_value_heads == 0
        || !m.num_attention_heads.is_multiple_of(m.num_key_value_heads)
        || m.head_dim == 0
        || !m.head_dim.is_multiple_of(2)
        || m.hidden_size > 8192
        || m.intermediate_size == 0
        || m.intermediate_size > 32768
        || !(256..=65536).contains(&m.vocab_size)
        || !(64..=32768).contains(&m.max_position_embeddings)
    {
        return bad("model: a built-in model needs 1-64 layers, hidden 1-8192, intermediate 1-32768, heads a multiple of kv heads, an even head_dim, vocab 256-65536 and 64-32768 positions");
    }
    Ok(())
}

/// Group relative policy optimisation. The defaults are the paper's where it gives one:
/// Table I ("Experimental Parameters"), Table II (the step counts per system) and the text of
/// its section "Stage 2: Group Relative Policy Optimization" (DESIGN.md §8; where the text
/// and Table I differ, lr 3e-6 / 1e-6, G 4 / 8, KL 0.01 / 0.05, the table wins). Where the
/// paper is silent the default is TRL's `GRPOConfig`'s, or llmctrl's with its reason.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GrpoConfig {
    /// Optimizer steps, one group of states each. Default 1000: Table II for the double
    /// integrator and orbit raising (`paper_grpo_steps`: Van der Pol 500, detumbling 3000).
    pub steps: usize,
    /// Peak learning rate of AdamW. Default 1e-6: Table I.
    pub lr: f64,
    /// AdamW's decoupled weight decay. Default 0: not in the paper; TRL's (transformers'
    /// `TrainingArguments`) default.
    pub weight_decay: f64,
    /// Linear warm-up steps before the cosine decay. Default 100: the Stage 2 text ("cosine
    /// annealing with 100-step warmup").
    pub warmup_steps: usize,
    /// States per step, each with its own group. Default 1: Table I ("Batch Size 1").
    pub states_per_step: usize,
    /// Completions per state, G. Default 8: Table I ("Candidates per State 8").
    pub group_size: usize,
    /// Sampling temperature of the completions. Default 1.0: Table I.
    pub temperature: f64,
    /// Min-p filter of the sampler (tokens below min-p × the top probability are dropped).
    /// Default 0.1: the Stage 2 text ("min-p filtering (0.1)").
    pub min_p: f64,
    /// Nucleus filter (1 = off). Default 1.0: off, as in TRL's `GRPOConfig`.
    pub top_p: f64,
    /// Top-k filter (0 = off). Default 0: off, as in TRL's `GRPOConfig`.
    pub top_k: usize,
    /// Most new tokens of a completion. Default 768: llmctrl's, room for the paper's
    /// 150-250-word reasoning and the controls.
    pub max_new_tokens: usize,
    /// Clip range ε of the policy ratio. Default 0.2: Table I.
    pub epsilon: f64,
    /// KL coefficient β (k3 estimator against the frozen SFT policy). Default 0.05: Table I
    /// ("KL Coefficient (c) 0.05").
    pub beta: f64,
    /// Divide advantages by the group's reward std. Default off: the paper's advantage is
    /// A = R − mean(R) (its Eq. for A_ij); TRL's `scale_rewards` divides.
    pub scale_rewards_by_std: bool,
    /// How per-token losses become one scalar. Default `grpo` (mean per sequence, then over
    /// sequences): the paper's objective, TRL's `loss_type = "grpo"`; `dr_grpo` and `dapo`
    /// are options.
    pub aggregation: Aggregation,
    /// Optimisation passes over each generation batch, μ. Default 1: TRL's `num_iterations`
    /// (the paper gives none).
    pub inner_iterations: usize,
    /// Leave completions cut at `max_new_tokens` out of the loss. Default on: DAPO's
    /// overlong filtering (Yu et al. 2025; TRL's `mask_truncated_completions`): an answer
    /// cut short is not scored as though it had ended there.
    pub mask_truncated: bool,
    /// Global gradient-norm clip. Default 1.0: the paper's SFT value, and TRL's
    /// `max_grad_norm`.
    pub grad_clip: f64,
    /// Save a checkpoint every this many steps. Default 50: llmctrl's.
    pub checkpoint_every: usize,
    /// Eval-split states whose mean reward is measured before and after. Default 16:
    /// llmctrl's (each costs a greedy generation).
    pub eval_states: usize,
    /// Refuse an SFT model below this format compliance unless forced (`--ignore-gate`).
    /// Default 0.95: the paper's gate (Stage 1: "only models meeting format compliance …
    /// proceed to GRPO training").
    pub format_gate: f64,
    /// Weight w of the faithfulness term (issue 16): each completion's reward loses
    /// w × [`llmctrl_tasks::Task::faithfulness_penalty`], a penalty in [0, 1] for a
    /// reasoning whose claimed final state or final error differs from the simulation of its
    /// own controls (1 from where the evaluation flags it unfaithful). Default 0, the paper's
    /// reward (DESIGN.md §6) bit for bit; logged as the `faithfulness` component when on.
    #[serde(skip_serializing_if = "is_zero")]
    pub faithfulness_weight: f64,
    /// Train in the closed loop of `eval --closed-loop K` with K this value (issue 16): each
    /// step draws a replan j ∈ {0, K, 2K, …} < N of its state; for j > 0 the current policy
    /// plans greedily from the start, its first j controls act on the nominal model, and the
    /// group answers the prompt of what is left (N − j steps from the reached state), scored
    /// against the expert re-solved there. Default 0: open loop, as the paper trains (every
    /// prompt the full horizon from a dataset start); K ≥ N is the open loop too.
    #[serde(skip_serializing_if = "is_zero_steps")]
    pub closed_loop_every: usize,
    /// Seed of every random draw of the stage: the states, the sampling and the closed-loop
    /// replans, all drawn from (seed, step) so a resumed run draws what an uninterrupted one
    /// would. Default 0.
    pub seed: u64,
}

fn is_zero(x: &f64) -> bool {
    *x == 0.0
}

fn is_zero_steps(x: &usize) -> bool {
    *x == 0
}

impl Default for GrpoConfig {
    fn default() -> Self {
        Self {
            steps: 1000,
            lr: 1e-6,
            weight_decay: 0.0,
            warmup_steps: 100,
            states_per_step: 1,
            group_size: 8,
            temperature: 1.0,
            min_p: 0.1,
            top_p: 1.0,
            top_k: 0,
            max_new_tokens: 768,
            epsilon: 0.2,
            beta: 0.05,
            scale_rewards_by_std: false,
            aggregation: Aggregation::Grpo,
            inner_iterations: 1,
            mask_truncated: true,
            grad_clip: 1.0,
            checkpoint_every: 50,
            eval_states: 16,
            format_gate: 0.95,
            faithfulness_weight: 0.0,
            closed_loop_every: 0,
            seed: 0,
        }
    }
}

/// The paper's GRPO step count per system (DESIGN.md §3).
pub fn paper_grpo_steps(system: &str) -> usize {
    match system {
        "van_der_pol" => 500,
        "detumbling" => 3000,
        _ => 1000,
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

impl GrpoConfig {
    pub fn preset(preset: Preset, system: &str, full_parameters: bool) -> Self {
        let base = Self::default();
        match preset {
            Preset::Paper => Self {
                steps: paper_grpo_steps(system),
                ..base
            },
            // The tiny model learns at a higher rate than a 4B LoRA; fewer warm-up steps.
            Preset::Quick => Self {
                steps: 60,
                max_new_tokens: 1024,
                // 2e-5 moved the built-in model by a KL of 0.002 in 60 steps: nothing.
                lr: if full_parameters { 1e-4 } else { 5e-6 },
                warmup_steps: 5,
                checkpoint_every: 20,
                ..base
            },
            // Row 37 measured the quick GRPO on the long pretraining: −17 % final error on SFT.
            Preset::Long => Self::preset(Preset::Quick, system, full_parameters),
            Preset::Smoke => Self {
                steps: 4,
                lr: if full_parameters { 2e-5 } else { 5e-6 },
                warmup_steps: 1,
                group_size: 4,
                max_new_tokens: 48,
                checkpoint_every: 2,
                eval_states: 2,
                ..base
            },
        }
    }
}

/// Reads a TOML config of type `T`, rejecting unknown keys with the file and key named.
pub fn load_toml<T: for<'de> Deserialize<'de>>(path: &Path) -> Result<T, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
        path: path.display().to_string(),
        source,
    })?;
    toml::from_str(&text).map_err(|e| ConfigError::Parse {
        path: path.display().to_string(),
        message: e.to_string(),
    })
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

pub fn validate_grpo(c: &GrpoConfig) -> Result<(), ConfigError> {
    let bad = |m: &str| Err(ConfigError::Invalid(m.to_string()));
    if c.group_size < 2 {
        return bad("group_size must be at least 2: a group of one has no relative advantage");
    }
    if c.states_per_step == 0 || c.inner_iterations == 0 {
        return bad("states_per_step and inner_iterations must be at least 1");
    }
    if !(c.epsilon > 0.0 && c.epsilon < 1.0) {
        return bad("epsilon must lie in (0, 1)");
    }
    let number = |x: f64| x.is_finite();
    if !(number(c.lr) && c.lr > 0.0) {
        return bad("lr must be a positive number");
    }
    if !(number(c.beta) && c.beta >= 0.0) {
        return bad("beta must be a number ≥ 0");
    }
    if !(number(c.temperature) && c.temperature > 0.0) {
        return bad("temperature must be a finite number > 0");
    }
    if !(number(c.top_p) && c.top_p > 0.0 && c.top_p <= 1.0) {
        return bad("top_p must lie in (0, 1] (1 turns it off)");
    }
    if !(number(c.min_p) && (0.0..1.0).contains(&c.min_p)) {
        return bad("min_p must lie in [0, 1) (0 turns it off)");
    }
    if !(number(c.grad_clip) && c.grad_clip >= 0.0) {
        return bad("grad_clip must be a number ≥ 0 (0 turns it off)");
    }
    if !(number(c.weight_decay) && c.weight_decay >= 0.0) {
        return bad("weight_decay must be a number ≥ 0");
    }
    if !(0.0..=1.0).contains(&c.format_gate) {
        return bad("format_gate must lie in [0, 1]");
    }
    if c.max_new_tokens == 0 {
        return bad("max_new_tokens must be at least 1");
    }
    if !(number(c.faithfulness_weight) && c.faithfulness_weight >= 0.0) {
        return bad("faithfulness_weight must be a number ≥ 0 (0 turns the term off)");
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_papers_tables() {
        let s = SftConfig::default();
        assert_eq!(
            (
                s.lr,
                s.warmup_steps,
                s.batch_size,
                s.max_seq_len,
                s.grad_clip
            ),
            (2e-4, 50, 4, 1024, 1.0)
        );
        let g = GrpoConfig::default();
        assert_eq!(
            (g.lr, g.warmup_steps, g.states_per_step, g.group_size),
            (1e-6, 100, 1, 8)
        );
        assert_eq!(
            (g.temperature, g.min_p, g.epsilon, g.beta),
            (1.0, 0.1, 0.2, 0.05)
        );
        assert_eq!(g.aggregation, Aggregation::Grpo);
        assert_eq!(
            GrpoConfig::preset(Preset::Paper, "detumbling", false).steps,
            3000
        );
        assert_eq!(
            GrpoConfig::preset(Preset::Paper, "van_der_pol", false).steps,
            500
        );
    }

    #[test]
    fn toml_overrides_and_unknown_keys_are_rejected() {
        let dir = std::env::temp_dir().join(format!("llmctrl-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let good = dir.join("grpo.toml");
        std::fs::write(&good, "steps = 7\naggregation = \"dapo\"\nbeta = 0.0\n").unwrap();
        let g: GrpoConfig = load_toml(&good).unwrap();
        assert_eq!(
            (g.steps, g.aggregation, g.beta, g.group_size),
            (7, Aggregation::Dapo, 0.0, 8)
        );
        let bad = dir.join("bad.toml");
        std::fs::write(&bad, "stepz = 7\n").unwrap();
        let err = load_toml::<GrpoConfig>(&bad).unwrap_err().to_string();
        assert!(err.contains("stepz") && err.contains("bad.toml"), "{err}");
        assert!(validate_grpo(&GrpoConfig { group_size: 1, ..g }).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
