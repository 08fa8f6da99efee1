//! What the CLI's integration tests share: the binary, a scratch directory and, for the
//! servers, [`http`]; the helpers several of them use (a successful command, a dataset, a
//! small model).

pub mod http;

use std::path::{Path, PathBuf};
use std::process::Command;

/// The `llmctrl` binary on one thread: the resume checks compare bytes, and floating-point
/// sums must not depend on how work is split between threads.
pub fn bin() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_llmctrl"));
    c.env("RAYON_NUM_THREADS", "1");
    c
}

/// A fresh, empty directory for the test `tag` of this process.
// Not every test binary writes files.
#[allow(dead_code)]
pub fn tmp(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("llmctrl-cli-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// Runs `cmd`, expects success and returns its stdout; a failure shows both streams.
#[allow(dead_code)]
pub fn ok(cmd: &mut Command) -> String {
    let out = cmd.output().expect("llmctrl runs");
    assert!(
        out.status.success(),
        "{:?} failed:\n{}\n{}",
        cmd,
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).to_string()
}

/// `root/data`: a dataset of `samples` solved states of `system` (`llmctrl data`; a built-in
/// name or a system file's path).
#[allow(dead_code)]
pub fn dataset(root: &Path, system: &str, samples: usize) -> PathBuf {
    let data = root.join("data");
    ok(bin()
        .args(["data", "--system", system, "--samples"])
        .arg(samples.to_string())
        .args(["--json", "--out"])
        .arg(&data)
        .stdin(std::process::Stdio::null()));
    data
}

/// `root/name`: an HF directory of a one-layer built-in model with its tokenizer, trained on
/// four copies of `text`, with room for `context` positions.
#[allow(dead_code)]
pub fn tiny_model_dir(root: &Path, name: &str, text: &str, context: usize) -> PathBuf {
    let dir = root.join(name);
    let spec = llmctrl_lm::TinySpec {
        vocab_size: 300,
        hidden_size: 32,
        intermediate_size: 64,
        num_hidden_layers: 1,
        num_attention_heads: 2,
        num_key_value_heads: 1,
        head_dim: 16,
        max_position_embeddings: context,
    };
    let (model, tok) =
        llmctrl_lm::build_tiny(&[text; 4], &spec, 0, &llmctrl_lm::candle_core::Device::Cpu)
            .unwrap();
    llmctrl_lm::save_pretrained(&model, &tok, &dir).unwrap();
    dir
}

/// `llmctrl sft --json` on the double integrator's smoke preset, from `data` into `out`.
#[allow(dead_code)]
pub fn smoke_sft(data: &Path, out: &Path) -> Command {
    let mut c = bin();
    c.args([
        "sft",
        "--system",
        "double_integrator",
        "--preset",
        "smoke",
        "--json",
        "--data",
    ])
    .arg(data)
    .arg("--out")
    .arg(out);
    c
}
