//! `llmctrl-lm`: the language model of llmctrl — a decoder-only transformer of the Qwen3, Qwen2
//! and Llama families with autograd through every op, LoRA, weights I/O (HF safetensors, GGUF,
//! PEFT adapters), tokenizers (tokenizer.json, GGUF vocabulary, BPE training for the built-in
//! `tiny` model), KV-cache generation and sampling, AdamW and a throughput benchmark.
//!
//! - `model`: the decoder and what builds it (config, linear and LoRA layers, PEFT adapters,
//!   safetensors and GGUF weights, the built-in `tiny` model); its `forward` is the reference;
//! - `kernels`: one module per instruction set, and the matrix product;
//! - `autograd`: the reference forward pass's ops, one file each;
//! - `attention`: fused causal attention (autograd op and the training pass's kernels);
//! - `train_pass`: the training pass without candle's autograd;
//! - `generate`: sampling, the KV cache, prefill and the decode step;
//! - `tokenizer`, `optim`, `throughput`, `alloc`.

pub mod alloc;
pub mod attention;
pub mod autograd;
pub mod error;
pub mod generate;
pub mod kernels;
pub mod model;
pub mod optim;
pub mod throughput;
pub mod tokenizer;
pub mod train_pass;

// The modules under `model/` and `generate/` keep their former crate-level paths.
pub use generate::{self as generation, decode, kv_cache};
pub use model::{config, gguf, linear, lora, tiny, weights};

pub use candle_core;
pub use config::{Config, Family};
pub use decode::{DecodeFormat, DecodeWeights};
pub use error::{LmError, Result};
pub use generate::{generate, generate_group, Completion, FinishReason, SamplingConfig};
pub use gguf::load_gguf;
pub use kv_cache::{KvCache, RowCache};
pub use lora::{LoraConfig, LoraLayer};
pub use model::{causal_lm_loss, next_token_logprobs, Model};
pub use optim::{AdamW, AdamWConfig};
pub use tiny::{build_tiny, save_pretrained, tiny_config, tiny_model, TinySpec};
pub use tokenizer::{train_bpe, Tokenizer};
pub use train_pass::{PackedBatch, Tape};
pub use weights::{load_hf, load_hf_model};
