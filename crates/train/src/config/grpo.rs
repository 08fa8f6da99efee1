//! The GRPO stage's config, its presets, the paper's step counts and its checks.

use serde::{Deserialize, Serialize};

use super::{ConfigError, Preset};
use crate::grpo_loss::Aggregation;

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
