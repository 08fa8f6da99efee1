//! `llmctrl-lm`: the language model of llmctrl — a decoder-only transformer of the Qwen3, Qwen2
//! and Llama families with autograd through every op, LoRA, weights I/O (HF safetensors, GGUF,
//! PEFT adapters), tokenizers (tokenizer.json, GGUF vocabulary, BPE training for the built-in
//! `tiny` model), KV-cache generation and sampling, AdamW and a throughput benchmark.

pub mod alloc;
pub mod attention;
pub mod autograd;
pub mod config;
pub mod decode;
pub mod error;
pub mod kernels;
pub mod kv_cache;
pub mod linear;
pub mod lora;
pub mod model;
pub mod train_pass;

pub use config::{Config, Family};
pub use decode::{DecodeFormat, DecodeWeights};
pub use error::{LmError, Result};
pub use kv_cache::{KvCache, RowCache};
pub use lora::{LoraConfig, LoraLayer};
pub use model::{causal_lm_loss, next_token_logprobs, Model};
pub use train_pass::{PackedBatch, Tape};
pub mod generation;
pub mod optim;
pub mod tokenizer;
pub mod weights;

pub use generation::{generate, generate_group, Completion, FinishReason, SamplingConfig};
pub use optim::{AdamW, AdamWConfig};
pub use tokenizer::{train_bpe, Tokenizer};
pub use weights::{load_hf, load_hf_model};
pub mod gguf;
pub mod tiny;

pub use gguf::load_gguf;
pub use tiny::{build_tiny, save_pretrained, tiny_config, tiny_model, TinySpec};
pub mod throughput;
pub use candle_core;
