//! Parity with Hugging Face transformers and PEFT on the fixtures written by
//! `scripts/lm_parity_fixtures.py` (tiny random checkpoints, f32, eager attention).

use candle_core::{DType, Device, Tensor};
use llmctrl_lm::generation::{generate, SamplingConfig};
use llmctrl_lm::weights::load_hf_model;
use llmctrl_lm::{LoraConfig, Model};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn expected(name: &str) -> std::collections::HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name).join("expected.safetensors"), &Device::Cpu)
        .expect("fixture expected.safetensors")
}

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn logits_of(model: &Model, exp: &std::collections::HashMap<String, Tensor>) -> Tensor {
    let ids = exp["input_ids"].to_dtype(DType::U32).unwrap();
    let mask = exp["attention_mask"].to_dtype(DType::U32).unwrap();
    model.forward(&ids, Some(&mask)).unwrap()
}

fn check_family(name: &str) {
    let model = load_hf_model(&fixture(name), &Device::Cpu).unwrap();
    let exp = expected(name);
    let logits = logits_of(&model, &exp);
    let diff = max_abs_diff(&logits, &exp["logits"]);
    assert!(diff < 1e-4, "{name}: max |logit − HF| = {diff}");

    // Greedy generation token for token (HF ran with no EOS stop).
    let prompt: Vec<u32> = exp["prompt"]
        .to_dtype(DType::U32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let want: Vec<u32> = exp["greedy"]
        .to_dtype(DType::U32)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let cfg = SamplingConfig {
        greedy: true,
        max_new_tokens: want.len(),
        stop_strings: vec![],
        eos_ids: vec![u32::MAX],
        ..Default::default()
    };
    let got = generate(&model, &[prompt], &cfg, None).unwrap();
    assert_eq!(
        got[0].tokens, want,
        "{name}: greedy continuation differs from HF"
    );
}

#[test]
fn qwen3_matches_transformers() {
    check_family("qwen3");
}

#[test]
fn qwen2_matches_transformers() {
    check_family("qwen2");
}

#[test]
fn llama_matches_transformers() {
    check_family("llama");
}

#[test]
fn peft_adapter_gives_peft_logits() {
    let mut model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    model
        .load_lora(&fixture("qwen3_peft_adapter"))
        .expect("load PEFT adapter");
    let exp = expected("qwen3");
    let want = expected("qwen3_peft_adapter");
    let logits = logits_of(&model, &exp);
    let diff = max_abs_diff(&logits, &want["logits"]);
    assert!(diff < 1e-4, "adapter logits differ from PEFT by {diff}");
    // The adapter must actually change the output, or the comparison above proves nothing.
    assert!(max_abs_diff(&logits, &exp["logits"]) > 1e-3);

    // Merging B·A into the base weights gives the same function; unmerging restores the base.
    model.merge_lora().unwrap();
    assert!(max_abs_diff(&logits_of(&model, &exp), &want["logits"]) < 1e-4);
    model.unmerge_lora().unwrap();
    assert!(max_abs_diff(&logits_of(&model, &exp), &want["logits"]) < 1e-4);
}

#[test]
fn adapter_saved_by_llmctrl_loads_back_bit_identical() {
    let mut model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let cfg = LoraConfig {
        target_modules: vec!["q_proj".into(), "v_proj".into(), "up_proj".into()],
        ..Default::default()
    };
    model.add_lora(&cfg, 7).unwrap();
    // B starts at zero; give it values so the round trip carries information.
    for (name, var) in model.lora_tensors() {
        if name.contains("lora_B") {
            let r = Tensor::randn(0f32, 1.0, var.shape(), &Device::Cpu).unwrap();
            var.set(&r).unwrap();
        }
    }
    let dir = std::env::temp_dir().join(format!("llmctrl-lm-adapter-{}", std::process::id()));
    model.save_lora(&dir, Some("tests/fixtures/qwen3")).unwrap();
    let mut back = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    back.load_lora(&dir).unwrap();
    let a = model.lora_tensors();
    let b = back.lora_tensors();
    assert_eq!(a.len(), b.len());
    assert_eq!(a.len(), 2 * 3 * 2);
    for ((na, va), (nb, vb)) in a.iter().zip(&b) {
        assert_eq!(na, nb);
        let x: Vec<f32> = va.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = vb.flatten_all().unwrap().to_vec1().unwrap();
        assert!(
            x.iter().zip(&y).all(|(p, q)| p.to_bits() == q.to_bits()),
            "{na}"
        );
    }
    let text = std::fs::read_to_string(dir.join("adapter_config.json")).unwrap();
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(v["peft_type"], "LORA");
    assert_eq!(v["r"], 8);
    std::fs::remove_dir_all(&dir).ok();
}
