//! What the train crate's integration tests share: a small built-in model and the records it
//! trains on.

use llmctrl_lm::candle_core::Device;
use llmctrl_lm::TinySpec;
use llmctrl_tasks::{GenerateOptions, Record, Task};
use llmctrl_train::Policy;

#[allow(dead_code)]
/// `samples` solved states of `task` (seed `seed`), split into training and eval records.
pub fn data(task: &Task, samples: usize, seed: u64) -> (Vec<Record>, Vec<Record>) {
    let d = task
        .generate(&GenerateOptions {
            samples,
            seed,
            ..GenerateOptions::default()
        })
        .unwrap();
    (d.train, d.eval)
}

#[allow(dead_code)]
/// A one-layer built-in model with its tokenizer trained on the records' prompts and
/// completions, with room for `context` positions (detumbling's answers are the longest).
pub fn policy(records: &[Record], context: usize) -> Policy {
    let corpus: Vec<String> = records
        .iter()
        .map(|r| format!("{}\n{}", r.prompt, r.completion))
        .collect();
    policy_of_texts(&corpus, context)
}

/// The same model with its tokenizer trained on `corpus`.
#[allow(dead_code)]
pub fn policy_of_texts(corpus: &[String], context: usize) -> Policy {
    let spec = TinySpec {
        max_position_embeddings: context,
        ..SPEC
    };
    Policy::tiny_with(corpus, &spec, 0, &Device::Cpu).unwrap()
}

const SPEC: TinySpec = TinySpec {
    vocab_size: 300,
    hidden_size: 32,
    intermediate_size: 64,
    num_hidden_layers: 1,
    num_attention_heads: 2,
    num_key_value_heads: 1,
    head_dim: 16,
    max_position_embeddings: 1024,
};
