//! Print generation and training throughput of a model.
//!
//! cargo run --release -p llmctrl-lm --example throughput -- [MODEL] [--lora] [--train B T] [--steps N] [--new-tokens N]
//!
//! MODEL is a HF directory, a .gguf file, or `tiny` (the default: the built-in architecture,
//! randomly initialised, with the 1024-token vocabulary of its default spec).

use candle_core::Device;
use llmctrl_lm::throughput::{benchmark_model, measure, ThroughputSpec};
use llmctrl_lm::LoraConfig;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let name = args.iter().find(|a| !a.starts_with("--")).cloned();
    let mut spec = ThroughputSpec::default();
    if args.iter().any(|a| a == "--lora") {
        spec.lora = Some(LoraConfig::default());
    }
    if let Some(i) = args.iter().position(|a| a == "--train") {
        spec.train_batch = args.get(i + 1).ok_or("--train B T")?.parse()?;
        spec.train_seq_len = args.get(i + 2).ok_or("--train B T")?.parse()?;
    }
    if let Some(i) = args.iter().position(|a| a == "--steps") {
        spec.train_steps = args.get(i + 1).ok_or("--steps N")?.parse()?;
    }
    if let Some(i) = args.iter().position(|a| a == "--new-tokens") {
        spec.new_tokens = args.get(i + 1).ok_or("--new-tokens N")?.parse()?;
    }
    llmctrl_lm::alloc::keep_freed_memory();
    let dev = Device::Cpu;
    let model = benchmark_model(name.as_deref(), &dev)?;
    let r = measure(&model, &spec)?;
    println!("{}", serde_json::to_string_pretty(&r)?);
    Ok(())
}
