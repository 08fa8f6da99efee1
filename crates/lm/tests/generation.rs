//! KV-cache sampling against the full forward pass, seeding, and the tiny model's tokenizer.

use candle_core::{Device, Tensor};
use llmctrl_lm::generation::{generate, generate_group, FinishReason, SamplingConfig};
use llmctrl_lm::tiny::{build_tiny, save_pretrained, TinySpec};
use llmctrl_lm::weights::{load_hf, load_hf_model};
use llmctrl_lm::{next_token_logprobs, Model};
use std::path::PathBuf;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

/// log p of each completion token by one full forward over prompt + completion.
fn full_forward_logprobs(model: &Model, prompt: &[u32], completion: &[u32]) -> Vec<f32> {
    let seq: Vec<u32> = prompt.iter().chain(completion).copied().collect();
    let ids = Tensor::from_slice(&seq, (1, seq.len()), &Device::Cpu).unwrap();
    let logits = model.forward(&ids, None).unwrap();
    let lp: Vec<f32> = next_token_logprobs(&logits, &ids)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    lp[prompt.len() - 1..].to_vec()
}

fn sampling(seed: u64) -> SamplingConfig {
    SamplingConfig {
        temperature: 1.0,
        min_p: 0.0,
        top_k: 0,
        top_p: 1.0,
        max_new_tokens: 20,
        stop_strings: vec![],
        eos_ids: vec![u32::MAX],
        seed,
        ..Default::default()
    }
}

#[test]
fn cached_logprobs_equal_full_forward() {
    for fam in ["qwen3", "llama", "qwen2"] {
        let model = load_hf_model(&fixture(fam), &Device::Cpu).unwrap();
        // Rows of different lengths decode together without padding.
        let prompts = vec![vec![4u32, 19, 60, 33, 7], vec![8u32, 1], vec![50u32; 9]];
        let out = generate(&model, &prompts, &sampling(5), None).unwrap();
        for (p, c) in prompts.iter().zip(&out) {
            assert_eq!(c.tokens.len(), 20);
            let want = full_forward_logprobs(&model, p, &c.tokens);
            for (a, b) in c.logprobs.iter().zip(&want) {
                assert!((a - b).abs() < 1e-4, "{fam}: cached {a} vs full {b}");
            }
        }
        // A group shares one prefilled prompt; each completion matches the full pass too.
        let group = generate_group(&model, &prompts[0], 4, &sampling(9), None).unwrap();
        for c in &group {
            let want = full_forward_logprobs(&model, &prompts[0], &c.tokens);
            for (a, b) in c.logprobs.iter().zip(&want) {
                assert!((a - b).abs() < 1e-4, "{fam} group: cached {a} vs full {b}");
            }
        }
        assert!(group.windows(2).any(|w| w[0].tokens != w[1].tokens));
    }
}

#[test]
fn sampling_is_seeded_and_filters_apply() {
    let model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let p = vec![3u32, 14, 15];
    let a = generate_group(&model, &p, 3, &sampling(1), None).unwrap();
    let b = generate_group(&model, &p, 3, &sampling(1), None).unwrap();
    assert_eq!(a, b);
    // top_k = 1 is greedy whatever the seed.
    let greedy = SamplingConfig {
        greedy: true,
        ..sampling(0)
    };
    let g = generate(&model, std::slice::from_ref(&p), &greedy, None).unwrap();
    let k1 = SamplingConfig {
        top_k: 1,
        ..sampling(123)
    };
    let s = generate(&model, std::slice::from_ref(&p), &k1, None).unwrap();
    assert_eq!(g[0].tokens, s[0].tokens);
    // EOS stops a row and is kept as its last token.
    let first = g[0].tokens[3];
    let eos = SamplingConfig {
        greedy: true,
        eos_ids: vec![first],
        ..sampling(0)
    };
    let e = generate(&model, &[p], &eos, None).unwrap();
    assert_eq!(e[0].finish, FinishReason::Eos);
    assert_eq!(*e[0].tokens.last().unwrap(), first);
    assert!(e[0].tokens.len() <= 4);
}

fn corpus() -> Vec<String> {
    (0..200)
        .map(|i| {
            format!(
                "State x = {:.3}, v = {:.3}. <REASONING>The position is {} and the velocity \
                 points {}.</REASONING><CONTROLS>{:.3}, {:.3}</CONTROLS>",
                (i as f64 * 0.37).sin(),
                (i as f64 * 0.11).cos(),
                if i % 2 == 0 { "positive" } else { "negative" },
                if i % 3 == 0 { "inward" } else { "outward" },
                (i as f64 * 0.7).sin() * 3.0,
                (i as f64 * 0.3).cos() * 3.0
            )
        })
        .collect()
}

#[test]
fn tiny_model_tokenizer_and_hf_layout() {
    let spec = TinySpec {
        vocab_size: 400,
        hidden_size: 32,
        intermediate_size: 64,
        num_hidden_layers: 2,
        num_attention_heads: 4,
        num_key_value_heads: 2,
        head_dim: 8,
        max_position_embeddings: 256,
    };
    let (model, tok) = build_tiny(&corpus(), &spec, 0, &Device::Cpu).unwrap();
    // Digits one per token, tags whole.
    let ids = tok.encode("<CONTROLS>12.345</CONTROLS>").unwrap();
    assert_eq!(ids.len(), 8, "{ids:?}");
    assert_eq!(ids[0], tok.token_id("<CONTROLS>").unwrap());
    assert_eq!(tok.decode(&ids).unwrap(), "<CONTROLS>12.345</CONTROLS>");
    // Any byte string round-trips (byte-level BPE).
    let s = "Ünïcode ω = −0.5 rad/s ✓";
    assert_eq!(tok.decode(&tok.encode(s).unwrap()).unwrap(), s);
    assert!(model.num_params() > 0);

    let dir = std::env::temp_dir().join(format!("llmctrl-lm-tiny-{}", std::process::id()));
    save_pretrained(&model, &tok, &dir).unwrap();
    let (back, tok2) = load_hf(&dir, &Device::Cpu).unwrap();
    assert_eq!(back.cfg, model.cfg);
    assert_eq!(tok2.eos_ids, tok.eos_ids);
    let x = Tensor::from_slice(&ids, (1, ids.len()), &Device::Cpu).unwrap();
    let d = (model.forward(&x, None).unwrap() - back.forward(&x, None).unwrap())
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert_eq!(d, 0.0);

    // A stop string ends generation once the decoded completion contains it.
    let stop = tok.encode("</CONTROLS>").unwrap();
    let cfg = SamplingConfig {
        greedy: true,
        max_new_tokens: 5,
        stop_strings: vec!["</CONTROLS>".into()],
        eos_ids: stop.clone(),
        ..Default::default()
    };
    let out = generate(&back, std::slice::from_ref(&ids), &cfg, Some(&tok2)).unwrap();
    assert!(out[0].tokens.len() <= 5);
    std::fs::remove_dir_all(&dir).ok();
}

/// Min-p keeps the tokens with p ≥ min_p · p_max and draws from them in proportion to p, on
/// the unsorted path (min-p only) and the sorted one (with top-p); frequencies within 5σ.
#[test]
fn min_p_sampling_draws_the_renormalised_distribution() {
    use rand::SeedableRng;
    let logits = [0.0f32, 2.0, -1.0, 1.5, 0.9, -3.0];
    let p: Vec<f64> = {
        let e: Vec<f64> = logits.iter().map(|&z| (z as f64).exp()).collect();
        let s: f64 = e.iter().sum();
        e.iter().map(|x| x / s).collect()
    };
    let pmax = p.iter().cloned().fold(0.0, f64::max);
    let min_p = 0.3;
    let kept: Vec<bool> = p.iter().map(|&x| x >= min_p * pmax).collect();
    let z: f64 = p
        .iter()
        .zip(&kept)
        .filter(|(_, &k)| k)
        .map(|(x, _)| x)
        .sum();
    for top_p in [1.0, 0.9999] {
        let cfg = SamplingConfig {
            min_p,
            top_p,
            temperature: 1.0,
            ..Default::default()
        };
        let mut rng = rand::rngs::StdRng::seed_from_u64(5);
        let n = 20_000;
        let mut counts = [0usize; 6];
        for _ in 0..n {
            let (tok, lp) = llmctrl_lm::generation::sample_token(&logits, &cfg, &mut rng).unwrap();
            assert!((lp as f64 - p[tok as usize].ln()).abs() < 1e-5);
            counts[tok as usize] += 1;
        }
        for i in 0..6 {
            if !kept[i] {
                assert_eq!(counts[i], 0, "top_p {top_p}: token {i} is below min-p");
                continue;
            }
            let q = p[i] / z;
            let sd = (n as f64 * q * (1.0 - q)).sqrt();
            let dev = (counts[i] as f64 - n as f64 * q).abs();
            assert!(
                dev < 5.0 * sd,
                "top_p {top_p}: token {i}: {} vs {}",
                counts[i],
                n as f64 * q
            );
        }
    }
}

/// Issue 12, defect 1: logits that are not finite (a model with NaN weights) made the sampler
/// index out of bounds. Each sampling path now returns an error instead.
#[test]
fn non_finite_logits_are_an_error_on_every_sampling_path() {
    use llmctrl_lm::generation::sample_token;
    use rand::SeedableRng;
    let mut rng = rand::rngs::StdRng::seed_from_u64(0);
    let configs = [
        SamplingConfig {
            greedy: true,
            ..sampling(0)
        },
        SamplingConfig {
            min_p: 0.1,
            ..sampling(0)
        },
        SamplingConfig {
            top_k: 3,
            top_p: 0.9,
            ..sampling(0)
        },
        sampling(0),
    ];
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut logits = vec![0.5f32, 1.0, -2.0, 0.1];
        logits[1] = bad;
        for cfg in &configs {
            let err = sample_token(&logits, cfg, &mut rng).unwrap_err();
            assert!(err.to_string().contains("not finite"), "{err}");
        }
    }
    assert!(sample_token(&[], &sampling(0), &mut rng).is_err());
}

#[test]
fn a_prompt_that_fills_the_context_is_refused() {
    let model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let max = model.cfg.max_position_embeddings;
    let err = generate(&model, &[vec![5u32; max]], &sampling(0), None).unwrap_err();
    assert!(err.to_string().contains("no room"), "{err}");
}

/// Issue 12, defect 7: generation that reaches the context limit used to fail and discard
/// everything it had generated. It now ends that row with `ContextLimit` and keeps its tokens.
#[test]
fn generation_stops_at_the_context_limit_with_what_it_has() {
    let model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let max = model.cfg.max_position_embeddings;
    let cfg = SamplingConfig {
        max_new_tokens: max + 50,
        ..sampling(3)
    };
    // Two rows of different lengths: each stops when its own sequence fills the context.
    let prompts = vec![vec![5u32; max - 10], vec![7u32; max - 4]];
    let out = generate(&model, &prompts, &cfg, None).unwrap();
    for (p, c) in prompts.iter().zip(&out) {
        assert_eq!(c.finish, FinishReason::ContextLimit);
        assert!(c.finish.truncated());
        // Prompt and completion fill the context exactly, so they still fit one pass.
        assert_eq!(p.len() + c.tokens.len(), max, "{}", c.tokens.len());
        assert_eq!(c.logprobs.len(), c.tokens.len());
    }
}
