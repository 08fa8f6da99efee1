//! The hand-written training pass (`Model::token_logprobs` + `Tape::backward`) against the
//! autograd path (`Model::forward_train` + `next_token_logprobs` + candle's backprop), which
//! `gradients.rs` checks against finite differences: same log-probabilities, same gradient for
//! every trainable variable, for the Qwen3, Qwen2 (biases) and Llama fixtures, full-parameter
//! and LoRA (every target module, with dropout), with rows of different lengths (padded for
//! autograd, packed for the pass), a temperature, and rows sharing a prompt (computed once
//! in the packed batch).

use candle_core::{Device, Tensor};
use llmctrl_lm::weights::load_hf_model;
use llmctrl_lm::{next_token_logprobs, LoraConfig, Model, PackedBatch};
use rand::SeedableRng;
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// Token rows of different lengths (equal ones with `equal`); with `shared` > 0 they all
/// start with the same `shared` tokens (a GRPO group's prompt).
fn rows(vocab: usize, shared: usize, equal: bool, long: bool) -> Vec<Vec<u32>> {
    let lens = match (equal, long) {
        (true, _) => [11usize; 3],
        (false, false) => [11, 7, 9],
        // Longer than one attention chunk, as SFT's 700-token demonstrations are.
        (false, true) => [700, 333, 517],
    };
    lens.iter()
        .enumerate()
        .map(|(r, &len)| {
            (0..len)
                .map(|j| {
                    let r = if j < shared { 0 } else { r };
                    ((r * 31 + j * 17 + 3) % vocab) as u32
                })
                .collect()
        })
        .collect()
}

fn max_abs(v: &[f32]) -> f32 {
    v.iter().fold(0f32, |m, x| m.max(x.abs()))
}

/// Compare both paths on `model` for the loss Σ wᵢ·logpᵢ over the next-token log-probs of
/// each row (from position `shared − 1` on when the rows share a prefix, else all but the
/// first two of row 1): autograd on the padded batch, the training pass on the packed one.
fn compare(model: &Model, temperature: f64, seed: Option<u64>, shared: usize, what: &str) {
    compare_rows(model, temperature, seed, shared, false, what)
}

fn compare_rows(
    model: &Model,
    temperature: f64,
    seed: Option<u64>,
    shared: usize,
    long: bool,
    what: &str,
) {
    let dev = Device::Cpu;
    // Dropout draws one number per input element, so both paths draw the same masks only
    // when the padded and the packed batch hold the same tokens: no padding, no sharing.
    assert!(seed.is_none() || shared == 0);
    let rows = rows(model.cfg.vocab_size, shared, seed.is_some(), long);
    let (b, t) = (rows.len(), rows.iter().map(|r| r.len()).max().unwrap());
    let mut ids = vec![0u32; b * t];
    let mut mask = vec![0u32; b * t];
    for (r, row) in rows.iter().enumerate() {
        ids[r * t..r * t + row.len()].copy_from_slice(row);
        mask[r * t..r * t + row.len()].fill(1);
    }
    // (row, position) pairs scored, the packed batch and its (row, target) list.
    let mut pairs = Vec::new();
    let mut packed = PackedBatch::new();
    let mut scored = Vec::new();
    let prompt_row = if shared > 0 {
        Some(packed.push(&rows[0][..shared]))
    } else {
        None
    };
    for (r, row) in rows.iter().enumerate() {
        let from = if shared > 0 {
            shared - 1
        } else if r == 1 {
            2
        } else {
            0
        };
        let start = match prompt_row {
            Some(p) => packed.push_continuation(p, &row[shared..]).unwrap(),
            None => packed.push(row),
        };
        for j in from..row.len() - 1 {
            pairs.push((r, j));
            let at = match prompt_row {
                Some(p) if j < shared => p + j,
                Some(_) => start + j - shared,
                None => start + j,
            };
            scored.push((at, row[j + 1]));
        }
    }
    let w: Vec<f32> = (0..pairs.len())
        .map(|i| ((i * 7 % 5) as f32 - 2.0) * 0.3 + 0.1)
        .collect();

    // Autograd path on the padded batch.
    let ids_t = Tensor::from_vec(ids.clone(), (b, t), &dev).unwrap();
    let mask_t = Tensor::from_vec(mask, (b, t), &dev).unwrap();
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
    let idx: Vec<u32> = pairs
        .iter()
        .map(|&(r, j)| (r * (t - 1) + j) as u32)
        .collect();
    let lp_sel = lp_all
        .index_select(&Tensor::from_vec(idx, pairs.len(), &dev).unwrap(), 0)
        .unwrap();
    let want: Vec<f32> = lp_sel.to_vec1().unwrap();
    let loss = (lp_sel * Tensor::from_vec(w.clone(), pairs.len(), &dev).unwrap())
        .unwrap()
        .sum_all()
        .unwrap();
    let reference = loss.backward().unwrap();

    // Hand-written pass on the packed batch.
    let mut rng = seed.map(rand::rngs::StdRng::seed_from_u64);
    let (got, tape) = model
        .token_logprobs(&packed, &scored, temperature, rng.as_mut(), true)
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
        compare(&model, 1.0, None, 0, fx);
        compare(&model, 0.7, None, 0, &format!("{fx} at temperature 0.7"));
        compare(&model, 1.0, None, 5, &format!("{fx} with a shared prompt"));
    }
}

#[test]
fn long_rows_match_autograd() {
    let mut model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    model.set_all_trainable(true);
    compare_rows(&model, 1.0, None, 0, true, "qwen3, long rows");
    compare_rows(
        &model,
        1.0,
        None,
        40,
        true,
        "qwen3, long rows, shared prompt",
    );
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
        compare(&model, 1.0, Some(11), 0, &format!("{fx} LoRA"));
        compare(&model, 1.0, None, 4, &format!("{fx} LoRA, shared prompt"));
    }
}

#[test]
fn bad_rows_targets_and_temperature_are_errors() {
    let model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let v = model.cfg.vocab_size as u32;
    let mut packed = PackedBatch::new();
    let p = packed.push(&[1, 2, 3]);
    assert!(packed.push_continuation(p + 1, &[4]).is_err());
    packed.push_continuation(p, &[4, 5]).unwrap();
    assert!(model
        .token_logprobs(&packed, &[(0, 2)], 1.0, None, false)
        .is_ok());
    assert!(model
        .token_logprobs(&packed, &[(5, 2)], 1.0, None, false)
        .is_err());
    assert!(model
        .token_logprobs(&packed, &[(0, v)], 1.0, None, false)
        .is_err());
    assert!(model
        .token_logprobs(&packed, &[(0, 2)], 0.0, None, false)
        .is_err());
    assert!(model
        .token_logprobs(&PackedBatch::new(), &[], 1.0, None, false)
        .is_err());
}

/// The built-in model's own shapes (hidden 256, 4 heads of 64, 2 KV heads, 1024 tokens) with
/// SFT-length rows behind a shared prompt: the kernels split their work by shape, and a fault
/// of that kind (the AVX-512 row blocks) hid at shapes the fixtures do not reach.
#[test]
fn long_rows_at_the_built_in_models_shapes_match_autograd() {
    let spec = llmctrl_lm::TinySpec::default();
    let cfg = llmctrl_lm::tiny_config(&spec, spec.vocab_size, 0, Some(1));
    let mut model = Model::random(cfg, 3, &Device::Cpu).unwrap();
    model.set_all_trainable(true);
    compare_rows(&model, 1.0, None, 0, true, "tiny shapes, long rows");
    compare_rows(
        &model,
        1.0,
        None,
        250,
        true,
        "tiny shapes, long rows, shared prompt",
    );
}
