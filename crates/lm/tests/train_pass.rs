//! The hand-written training pass (`Model::token_logprobs` + `Tape::backward`) against the
//! autograd path (`Model::forward_train` + `next_token_logprobs` + candle's backprop), which
//! `gradients.rs` checks against finite differences: same log-probabilities, same gradient for
//! every trainable variable, for the Qwen3, Qwen2 (biases) and Llama fixtures, full-parameter
//! and LoRA (every target module, with dropout), with padding and a temperature.

use candle_core::{Device, Tensor};
use llmctrl_lm::weights::load_hf_model;
use llmctrl_lm::{next_token_logprobs, LoraConfig, Model, TokenBatch};
use rand::SeedableRng;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

const B: usize = 2;
const T: usize = 11;
/// Row 1 holds 7 real tokens, then padding.
const LEN1: usize = 7;

fn batch(vocab: usize) -> (Vec<u32>, Vec<u8>) {
    let mut ids = Vec::new();
    let mut mask = Vec::new();
    for r in 0..B {
        for j in 0..T {
            let real = r == 0 || j < LEN1;
            ids.push(if real {
                ((r * 31 + j * 17 + 3) % vocab) as u32
            } else {
                0
            });
            mask.push(real as u8);
        }
    }
    (ids, mask)
}

/// Scored positions (their next token is real) and a weight for each.
fn positions() -> (Vec<usize>, Vec<f32>) {
    let mut pos: Vec<usize> = (0..T - 1).collect();
    pos.extend((2..LEN1 - 1).map(|j| T + j));
    let w = (0..pos.len())
        .map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.3 + 0.1)
        .collect();
    (pos, w)
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

/// Compare both paths on `model` for the loss Σ wᵢ·logpᵢ.
fn compare(model: &Model, temperature: f64, seed: Option<u64>, what: &str) {
    let dev = Device::Cpu;
    let (ids, mask) = batch(model.cfg.vocab_size);
    let (pos, w) = positions();

    // Autograd path.
    let ids_t = Tensor::from_vec(ids.clone(), (B, T), &dev).unwrap();
    let mask_t = Tensor::from_vec(mask.iter().map(|&m| m as u32).collect(), (B, T), &dev).unwrap();
    let logits = match seed {
        Some(s) => model
            .forward_train(
                &ids_t,
                Some(&mask_t),
                &mut rand::rngs::StdRng::seed_from_u64(s),
            )
            .unwrap(),
        None => model.forward(&ids_t, Some(&mask_t)).unwrap(),
    };
    let logits = (logits / temperature).unwrap();
    let lp_all = next_token_logprobs(&logits, &ids_t)
        .unwrap()
        .flatten_all()
        .unwrap();
    let idx: Vec<u32> = pos
        .iter()
        .map(|&p| ((p / T) * (T - 1) + p % T) as u32)
        .collect();
    let lp_sel = lp_all
        .index_select(&Tensor::from_vec(idx, pos.len(), &dev).unwrap(), 0)
        .unwrap();
    let want: Vec<f32> = lp_sel.to_vec1().unwrap();
    let loss = (lp_sel * Tensor::from_vec(w.clone(), pos.len(), &dev).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let reference = loss.backward().unwrap();

    // Hand-written pass.
    let tb = TokenBatch {
        ids: &ids,
        batch: B,
        seq: T,
        attention_mask: Some(&mask),
    };
    let mut rng = seed.map(rand::rngs::StdRng::seed_from_u64);
    let (got, tape) = model
        .token_logprobs(&tb, &pos, temperature, rng.as_mut(), true)
        .unwrap();
    for (i, (a, b)) in got.iter().zip(&want).enumerate() {
        assert!(
            (a - b).abs() < 1e-5,
            "{what}: logp[{i}] {a} vs autograd {b}"
        );
    }
    let grads = tape.unwrap().backward(&w).unwrap();
    let vars = model.trainable_vars();
    assert!(!vars.is_empty());
    for (name, var) in &vars {
        let g = grads
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: no gradient for {name}"));
        let r = reference
            .get(var.as_tensor())
            .unwrap_or_else(|| panic!("{what}: autograd has no gradient for {name}"));
        let g: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
        let r: Vec<f32> = r.flatten_all().unwrap().to_vec1().unwrap();
        let scale = max_abs(&r);
        assert!(scale > 0.0, "{what}: zero gradient for {name}");
        let err = g
            .iter()
            .zip(&r)
            .fold(0f32, |m, (a, b)| m.max((a - b).abs()));
        assert!(
            err <= 1e-4 * scale + 1e-7,
            "{what}: {name}: max error {err} against max |grad| {scale}"
        );
    }
    // Frozen weights get no gradient.
    for (name, p) in model.params() {
        if !p.trainable {
            assert!(
                grads.get(p.var.as_tensor()).is_none(),
                "{what}: frozen {name} got a gradient"
            );
        }
    }
}

#[test]
fn full_parameter_pass_matches_autograd() {
    for fx in ["qwen3", "qwen2", "llama"] {
        let mut model = load_hf_model(&fixture(fx), &Device::Cpu).unwrap();
        model.set_all_trainable(true);
        compare(&model, 1.0, None, fx);
        compare(&model, 0.7, None, &format!("{fx} at temperature 0.7"));
    }
}

#[test]
fn lora_pass_with_dropout_matches_autograd() {
    for fx in ["qwen3", "llama"] {
        let mut model = load_hf_model(&fixture(fx), &Device::Cpu).unwrap();
        let cfg = LoraConfig {
            r: 4,
            alpha: 8.0,
            dropout: 0.2,
            target_modules: [
                "q_proj",
                "k_proj",
                "v_proj",
                "o_proj",
                "gate_proj",
                "up_proj",
                "down_proj",
            ]
            .iter()
            .map(|s| s.to_string())
            .collect(),
        };
        model.add_lora(&cfg, 3).unwrap();
        // B starts at zero, which would leave A without gradient: give B values.
        for (i, (_, lin)) in model.linears().into_iter().enumerate() {
            if let Some(l) = &lin.lora {
                let n = l.b.elem_count();
                let v: Vec<f32> = (0..n)
                    .map(|j| (((i * 13 + j * 7) % 11) as f32 - 5.0) * 0.01)
                    .collect();
                l.b.set(&Tensor::from_vec(v, l.b.shape(), &Device::Cpu).unwrap())
                    .unwrap();
            }
        }
        compare(&model, 1.0, Some(11), &format!("{fx} LoRA"));
        compare(&model, 1.0, None, &format!("{fx} LoRA without dropout"));
    }
}

#[test]
fn bad_positions_and_temperature_are_errors() {
    let model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let (ids, mask) = batch(model.cfg.vocab_size);
    let tb = TokenBatch {
        ids: &ids,
        batch: B,
        seq: T,
        attention_mask: Some(&mask),
    };
    // The last position of a row has no next token.
    assert!(model
        .token_logprobs(&tb, &[T - 1], 1.0, None, false)
        .is_err());
    assert!(model
        .token_logprobs(&tb, &[B * T], 1.0, None, false)
        .is_err());
    assert!(model.token_logprobs(&tb, &[0], 0.0, None, false).is_err());
    let short = TokenBatch {
        ids: &ids[..5],
        batch: B,
        seq: T,
        attention_mask: None,
    };
    assert!(model
        .token_logprobs(&short, &[0], 1.0, None, false)
        .is_err());
}
