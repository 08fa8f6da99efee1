//! Fuzz-style tests of the model loaders (issue 12): random and mutated GGUF files, mutated
//! `config.json` files and mutated safetensors headers. Every one must load or be refused
//! with an error; none may panic, and none may allocate without bound.
//!
//! Memory is bounded for real: the test process runs under an address-space limit of its
//! current size plus 3 GiB, so a loader that trusted a hostile size (a `num_hidden_layers` of
//! 1e15, a tensor of [2^40, 2^40]) would abort the process on its allocation. Overcommit
//! would otherwise let a huge zeroed allocation pass unnoticed.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};

use candle_core::quantized::gguf_file::{self, Value};
use candle_core::quantized::{GgmlDType, QTensor};
use candle_core::{Device, Tensor};
use llmctrl_lm::gguf::load_gguf;
use llmctrl_lm::weights::load_hf_model;
use rand::rngs::StdRng;
use rand::{RngExt, SeedableRng};

fn limit_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        static ONCE: std::sync::Once = std::sync::Once::new();
        ONCE.call_once(|| {
            let status = std::fs::read_to_string("/proc/self/status").unwrap();
            let vm_kb: u64 = status
                .lines()
                .find_map(|l| l.strip_prefix("VmSize:"))
                .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
                .unwrap();
            let limit = vm_kb * 1024 + (3 << 30);
            let r = libc::rlimit {
                rlim_cur: limit,
                rlim_max: libc::RLIM_INFINITY,
            };
            // SAFETY: setrlimit with a valid struct only lowers this process's soft limit.
            assert_eq!(unsafe { libc::setrlimit(libc::RLIMIT_AS, &r) }, 0);
        });
    }
}

fn scratch(tag: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("llmctrl-fuzz-{tag}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

/// A small but complete llama GGUF: one layer, hidden 8, two heads, a byte-level vocabulary.
fn valid_gguf() -> Vec<u8> {
    let dev = Device::Cpu;
    let (v, h, f) = (16usize, 8usize, 16usize);
    let t = |dims: &[usize], seed: u64| {
        let mut rng = StdRng::seed_from_u64(seed);
        let n: usize = dims.iter().product();
        let data: Vec<f32> = (0..n).map(|_| rng.random::<f32>() - 0.5).collect();
        QTensor::quantize(&Tensor::from_vec(data, dims, &dev).unwrap(), GgmlDType::F32).unwrap()
    };
    let tensors = vec![
        ("token_embd.weight", t(&[v, h], 1)),
        ("output_norm.weight", t(&[h], 2)),
        ("blk.0.attn_norm.weight", t(&[h], 3)),
        ("blk.0.ffn_norm.weight", t(&[h], 4)),
        ("blk.0.attn_q.weight", t(&[h, h], 5)),
        ("blk.0.attn_k.weight", t(&[h / 2, h], 6)),
        ("blk.0.attn_v.weight", t(&[h / 2, h], 7)),
        ("blk.0.attn_output.weight", t(&[h, h], 8)),
        ("blk.0.ffn_gate.weight", t(&[f, h], 9)),
        ("blk.0.ffn_up.weight", t(&[f, h], 10)),
        ("blk.0.ffn_down.weight", t(&[h, f], 11)),
    ];
    let mut tokens: Vec<Value> = ["a", "b", "c", "d", "ab", "cd", "<|endoftext|>"]
        .iter()
        .map(|s| Value::String(s.to_string()))
        .collect();
    while tokens.len() < v {
        tokens.push(Value::String(format!("t{}", tokens.len())));
    }
    let meta: Vec<(&str, Value)> = vec![
        ("general.architecture", Value::String("llama".into())),
        ("llama.embedding_length", Value::U32(h as u32)),
        ("llama.attention.head_count", Value::U32(2)),
        ("llama.attention.head_count_kv", Value::U32(1)),
        ("llama.feed_forward_length", Value::U32(f as u32)),
        ("llama.block_count", Value::U32(1)),
        ("llama.context_length", Value::U32(64)),
        ("llama.attention.layer_norm_rms_epsilon", Value::F32(1e-5)),
        ("tokenizer.ggml.model", Value::String("gpt2".into())),
        ("tokenizer.ggml.tokens", Value::Array(tokens)),
        (
            "tokenizer.ggml.merges",
            Value::Array(vec![
                Value::String("a b".into()),
                Value::String("c d".into()),
            ]),
        ),
        ("tokenizer.ggml.eos_token_id", Value::U32(6)),
    ];
    let meta_refs: Vec<(&str, &Value)> = meta.iter().map(|(k, v)| (*k, v)).collect();
    let tensor_refs: Vec<(&str, &QTensor)> = tensors.iter().map(|(k, t)| (*k, t)).collect();
    let mut cursor = std::io::Cursor::new(Vec::new());
    gguf_file::write(&mut cursor, &meta_refs, &tensor_refs).unwrap();
    cursor.into_inner()
}

/// Loads `bytes` as a GGUF file; a panic fails the test with the mutation that caused it.
fn try_gguf(dir: &Path, bytes: &[u8], what: &str) -> bool {
    let path = dir.join("m.gguf");
    std::fs::write(&path, bytes).unwrap();
    match catch_unwind(AssertUnwindSafe(|| load_gguf(&path, &Device::Cpu))) {
        Ok(r) => r.is_ok(),
        Err(_) => panic!("load_gguf panicked on {what}"),
    }
}

#[test]
fn random_and_mutated_gguf_files_never_panic() {
    limit_memory();
    let dir = scratch("gguf");
    let good = valid_gguf();
    assert!(
        try_gguf(&dir, &good, "the valid file"),
        "the valid GGUF did not load"
    );
    let mut rng = StdRng::seed_from_u64(12);
    // Truncations.
    for _ in 0..150 {
        let n = rng.random_range(0..good.len());
        try_gguf(&dir, &good[..n], &format!("a truncation at {n}"));
    }
    // Random bytes, with and without a valid magic and version.
    for i in 0..100 {
        let n = rng.random_range(0..4096);
        let mut b: Vec<u8> = (0..n).map(|_| rng.random()).collect();
        if i % 2 == 0 && b.len() >= 8 {
            b[..8].copy_from_slice(&[b'G', b'G', b'U', b'F', 3, 0, 0, 0]);
        }
        try_gguf(&dir, &b, &format!("random bytes #{i}"));
    }
    // Flipped bytes anywhere, and hostile 32/64-bit numbers over the header's count, length,
    // dimension and offset fields (the first few kilobytes hold them all).
    let header = good.len().min(4096);
    let hostile: [u64; 7] = [0, 1, u64::MAX, 1 << 40, 1 << 62, u32::MAX as u64, 1 << 31];
    for i in 0..400 {
        let mut b = good.clone();
        if i % 2 == 0 {
            for _ in 0..rng.random_range(1..8) {
                let at = rng.random_range(0..b.len());
                b[at] = rng.random();
            }
        } else {
            let at = rng.random_range(0..header - 8);
            let v = hostile[rng.random_range(0..hostile.len())];
            if rng.random_bool(0.5) {
                b[at..at + 8].copy_from_slice(&v.to_le_bytes());
            } else {
                b[at..at + 4].copy_from_slice(&(v as u32).to_le_bytes());
            }
        }
        try_gguf(&dir, &b, &format!("mutation #{i}"));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

/// The GGUF faults the issue names, one by one: each is an error, not a panic.
#[test]
fn zero_heads_and_huge_counts_in_gguf_are_errors() {
    limit_memory();
    let dir = scratch("gguf-named");
    let good = valid_gguf();
    let patch = |key: &str, v: u32| -> Vec<u8> {
        // The value follows the key's bytes and its 4-byte type tag.
        let k = key.as_bytes();
        let at = good
            .windows(k.len())
            .position(|w| w == k)
            .unwrap_or_else(|| panic!("{key} not in the file"))
            + k.len()
            + 4;
        let mut b = good.clone();
        b[at..at + 4].copy_from_slice(&v.to_le_bytes());
        b
    };
    for (key, v) in [
        ("llama.attention.head_count\0", 0u32),
        ("llama.attention.head_count_kv", 0),
        ("llama.embedding_length", 0),
        ("llama.block_count", u32::MAX),
        ("llama.context_length", u32::MAX),
        ("llama.feed_forward_length", u32::MAX),
    ] {
        let key_only = key.trim_end_matches('\0');
        // `head_count` is a prefix of `head_count_kv`: find the one followed by its type tag.
        let b = if key.ends_with('\0') {
            let k = key_only.as_bytes();
            let at = good
                .windows(k.len() + 4)
                .position(|w| &w[..k.len()] == k && w[k.len()..] == 4u32.to_le_bytes())
                .unwrap()
                + k.len()
                + 4;
            let mut b = good.clone();
            b[at..at + 4].copy_from_slice(&v.to_le_bytes());
            b
        } else {
            patch(key_only, v)
        };
        let path = dir.join("m.gguf");
        std::fs::write(&path, &b).unwrap();
        let r = catch_unwind(AssertUnwindSafe(|| load_gguf(&path, &Device::Cpu)))
            .unwrap_or_else(|_| panic!("{key_only} = {v} panicked"));
        assert!(r.is_err(), "{key_only} = {v} loaded");
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/qwen3")
}

fn copy_fixture(dir: &Path) {
    for f in ["config.json", "model.safetensors"] {
        std::fs::copy(fixture().join(f), dir.join(f)).unwrap();
    }
}

fn try_hf(dir: &Path, what: &str) -> bool {
    match catch_unwind(AssertUnwindSafe(|| load_hf_model(dir, &Device::Cpu))) {
        Ok(r) => r.is_ok(),
        Err(_) => panic!("load_hf_model panicked on {what}"),
    }
}

#[test]
fn mutated_config_json_never_panics() {
    limit_memory();
    let dir = scratch("config");
    copy_fixture(&dir);
    assert!(try_hf(&dir, "the fixture"));
    let text = std::fs::read_to_string(fixture().join("config.json")).unwrap();
    let base: serde_json::Map<String, serde_json::Value> = serde_json::from_str(&text).unwrap();
    let hostile = [
        serde_json::json!(0),
        serde_json::json!(-1),
        serde_json::json!(1),
        serde_json::json!(1e15),
        serde_json::json!(1_000_000_000_000_000u64),
        serde_json::json!(u64::MAX),
        serde_json::json!(1.5),
        serde_json::json!(-1e308),
        serde_json::json!("32"),
        serde_json::json!(null),
        serde_json::json!([1, 2]),
    ];
    let keys: Vec<String> = base.keys().cloned().collect();
    // Every key gets every hostile value.
    for k in &keys {
        for v in &hostile {
            let mut m = base.clone();
            m.insert(k.clone(), v.clone());
            std::fs::write(dir.join("config.json"), serde_json::to_string(&m).unwrap()).unwrap();
            try_hf(&dir, &format!("{k} = {v}"));
        }
    }
    // The sizes the issue names are refused up front.
    for (k, v) in [
        ("num_hidden_layers", serde_json::json!(1e15 as u64)),
        ("hidden_size", serde_json::json!(1u64 << 40)),
        ("max_position_embeddings", serde_json::json!(1u64 << 40)),
        ("num_attention_heads", serde_json::json!(0)),
    ] {
        let mut m = base.clone();
        m.insert(k.to_string(), v.clone());
        std::fs::write(dir.join("config.json"), serde_json::to_string(&m).unwrap()).unwrap();
        assert!(!try_hf(&dir, &format!("{k} = {v}")), "{k} = {v} loaded");
    }
    // Random byte mutations of the text.
    let mut rng = StdRng::seed_from_u64(3);
    for i in 0..200 {
        let mut b = text.clone().into_bytes();
        for _ in 0..rng.random_range(1..4) {
            let at = rng.random_range(0..b.len());
            b[at] = b"0123456789-.e\",:{}[]"[rng.random_range(0..20)];
        }
        std::fs::write(dir.join("config.json"), &b).unwrap();
        try_hf(&dir, &format!("config mutation #{i}"));
    }
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn mutated_safetensors_headers_never_panic() {
    limit_memory();
    let dir = scratch("safetensors");
    copy_fixture(&dir);
    let good = std::fs::read(fixture().join("model.safetensors")).unwrap();
    let header_len = u64::from_le_bytes(good[..8].try_into().unwrap()) as usize;
    let mut rng = StdRng::seed_from_u64(4);
    for i in 0..300 {
        let mut b = good.clone();
        match i % 3 {
            // The length prefix.
            0 => {
                let v: u64 = [0, 1, u64::MAX, 1 << 40, header_len as u64 + 1, 7][i / 3 % 6];
                b[..8].copy_from_slice(&v.to_le_bytes());
            }
            // Digits and punctuation of the JSON header (shapes, offsets, dtypes).
            1 => {
                for _ in 0..rng.random_range(1..5) {
                    let at = rng.random_range(8..8 + header_len);
                    b[at] = b"0123456789,[]\"FU"[rng.random_range(0..16)];
                }
            }
            // A truncation anywhere.
            _ => b.truncate(rng.random_range(0..good.len())),
        }
        std::fs::write(dir.join("model.safetensors"), &b).unwrap();
        try_hf(&dir, &format!("safetensors mutation #{i}"));
    }
    // A NaN weight is a named error (the sampler used to panic on the NaN logits it made).
    let mut tensors: HashMap<String, Tensor> =
        candle_core::safetensors::load(fixture().join("model.safetensors"), &Device::Cpu).unwrap();
    let name = "model.layers.0.mlp.up_proj.weight";
    let w = tensors[name].clone();
    let mut values: Vec<f32> = w.flatten_all().unwrap().to_vec1().unwrap();
    values[3] = f32::NAN;
    tensors.insert(
        name.to_string(),
        Tensor::from_vec(values, w.dims(), &Device::Cpu).unwrap(),
    );
    candle_core::safetensors::save(&tensors, dir.join("model.safetensors")).unwrap();
    let err = load_hf_model(&dir, &Device::Cpu)
        .err()
        .expect("a NaN weight loaded");
    assert!(err.to_string().contains(name), "{err}");
    std::fs::remove_dir_all(&dir).unwrap();
}
