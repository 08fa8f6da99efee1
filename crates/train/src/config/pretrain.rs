//! The pretraining stage's config (the built-in model only), its presets and its checks.

use serde::{Deserialize, Serialize};

use super::{ConfigError, Preset};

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
    /// (its control's sensitivity × its place value; `value_weights::value_scales`).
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
