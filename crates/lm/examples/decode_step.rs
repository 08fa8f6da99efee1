//! Time the plain-Rust decode step of a model: f32 and 8-bit weights, at several batch sizes.
//!
//! cargo run --release -p llmctrl-lm --example decode_step -- MODEL [--rows 1,8,32] [--steps N]
//!     [--format f32|q8] [--kernels]
//!
//! MODEL is a HF directory, a .gguf file, or `tiny` (the built-in architecture, random
//! weights). Prints, per format and batch size, the milliseconds of one step, the new tokens
//! per second, and the weight bytes a step streams per second.

use candle_core::Device;
use llmctrl_lm::throughput::benchmark_model;
use llmctrl_lm::{DecodeFormat, DecodeWeights, KvCache};
use std::time::Instant;

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let value = |flag: &str| {
        args.iter()
            .position(|a| a == flag)
            .and_then(|i| args.get(i + 1).cloned())
    };
    let name = args.first().filter(|a| !a.starts_with("--")).cloned();
    let rows: Vec<usize> = value("--rows")
        .unwrap_or_else(|| "1,8,32".into())
        .split(',')
        .map(|s| s.trim().parse())
        .collect::<Result<_, _>>()?;
    let steps: usize = value("--steps").unwrap_or_else(|| "16".into()).parse()?;
    llmctrl_lm::alloc::keep_freed_memory();
    if args.iter().any(|a| a == "--kernels") {
        kernel_only(&rows)?;
    }
    let dev = Device::Cpu;
    let model = benchmark_model(name.as_deref(), &dev)?;
    let v = model.cfg.vocab_size as u32;
    let prompt: Vec<u32> = (0..32u32).map(|t| (t * 131 + 7) % v).collect();
    let (row, _) = model.prefill(&prompt)?;
    println!("format rows  ms/step  tok/s  weight GB/s");
    let formats: Vec<DecodeFormat> = match value("--format") {
        Some(f) => vec![DecodeFormat::parse(&f).ok_or("--format f32|q8")?],
        None => vec![DecodeFormat::F32, DecodeFormat::Q8],
    };
    for format in formats {
        let weights = DecodeWeights::with_format(&model, format)?;
        for &b in &rows {
            let mut cache = KvCache {
                rows: vec![row.clone(); b],
            };
            // Room for every new position, as `generate` and the server make.
            let kv_row = model.cfg.num_kv_heads() * model.cfg.head_dim();
            for r in cache.rows.iter_mut() {
                for (k, v) in r.layers.iter_mut() {
                    k.reserve((steps + 2) * kv_row);
                    v.reserve((steps + 2) * kv_row);
                }
            }
            let tokens: Vec<u32> = (0..b as u32).map(|r| (r * 17 + 3) % v).collect();
            weights.step(&tokens, &mut cache)?; // warm-up: pages and caches
            let t0 = Instant::now();
            for _ in 0..steps {
                weights.step(&tokens, &mut cache)?;
            }
            let s = t0.elapsed().as_secs_f64() / steps as f64;
            println!(
                "{:>6} {:>4} {:>8.2} {:>6.0} {:>12.2}",
                format!("{format:?}"),
                b,
                1e3 * s,
                b as f64 / s,
                weights.weight_bytes() as f64 / s / 1e9
            );
        }
    }
    Ok(())
}

/// The 8-bit product alone on a SmolLM2 gate|up shape (3072 × 576), per ISA: multiply-adds
/// per second and weight bytes per second.
fn kernel_only(rows: &[usize]) -> Result<(), Box<dyn std::error::Error>> {
    use llmctrl_lm::kernels::{q8::Q8Matrix, Kernels};
    let (n, k) = (3072, 576);
    let w: Vec<f32> = (0..n * k)
        .map(|i| ((i * 7919) % 1000) as f32 / 500.0 - 1.0)
        .collect();
    let q = Q8Matrix::quantize(&w, n, k);
    println!("isa      rows  us/product  GMAC/s  weight GB/s");
    for kernels in Kernels::available() {
        for &b in rows {
            let x: Vec<f32> = (0..b * k).map(|i| (i % 13) as f32 / 13.0).collect();
            let mut yt = vec![0f32; n * b];
            q.product(kernels, 0..n, &x, b, &mut yt);
            let reps = 50;
            let t0 = Instant::now();
            for _ in 0..reps {
                q.product(kernels, 0..n, &x, b, &mut yt);
            }
            let s = t0.elapsed().as_secs_f64() / reps as f64;
            println!(
                "{:<8} {:>4} {:>11.1} {:>7.2} {:>12.2}",
                kernels.isa().name(),
                b,
                1e6 * s,
                (n * k * b) as f64 / s / 1e9,
                q.bytes() as f64 / s / 1e9
            );
        }
    }
    Ok(())
}
