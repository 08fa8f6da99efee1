//! The plain-Rust decoding step against a candle reference (`forward_decode` below, built from
//! the autograd ops of `Model::forward`): same logits and same cache contents over several
//! steps, for every family, biases and LoRA.

use candle_core::{Device, Tensor};
use llmctrl_lm::autograd::{frozen_matmul, rms_norm, RopeTable};
use llmctrl_lm::config::RopeParameters;
use llmctrl_lm::weights::load_path;
use llmctrl_lm::{Config, DecodeFormat, DecodeWeights, KvCache, LoraConfig, Model};
use std::path::Path;

/// One decoding step through candle: append `tokens[r]` to row r of `cache` and return the
/// logits (B, V).
fn forward_decode(model: &Model, tokens: &[u32], cache: &mut KvCache) -> Tensor {
    let b = tokens.len();
    assert_eq!(b, cache.rows.len(), "a token per cache row");
    let cfg = &model.cfg;
    let (nh, nkv, d) = (cfg.num_attention_heads, cfg.num_kv_heads(), cfg.head_dim());
    let eps = cfg.rms_norm_eps;
    let dev = &Device::Cpu;
    let positions: Vec<usize> = cache.rows.iter().map(|r| r.len).collect();
    let rope = RopeTable::new(&positions, d, cfg.rope_theta());
    let ids = Tensor::from_slice(tokens, b, dev).unwrap();
    // (B, 1, C)
    let embed = model.embed_tokens.t();
    let mut x = embed
        .index_select(&ids, 0)
        .unwrap()
        .reshape((b, 1, cfg.hidden_size))
        .unwrap();
    for (li, layer) in model.layers.iter().enumerate() {
        let a = &layer.self_attn;
        let hn = rms_norm(&x, &layer.input_layernorm.t(), eps).unwrap();
        let proj = |lin: &llmctrl_lm::linear::Linear, heads: usize| {
            lin.forward(&hn, None)
                .unwrap()
                .reshape((b, 1, heads, d))
                .unwrap()
        };
        let (q, k, v) = (
            proj(&a.q_proj, nh),
            proj(&a.k_proj, nkv),
            proj(&a.v_proj, nkv),
        );
        let (q, k) = match (&a.q_norm, &a.k_norm) {
            (Some(qn), Some(kn)) => (
                rms_norm(&q, &qn.t(), eps).unwrap(),
                rms_norm(&k, &kn.t(), eps).unwrap(),
            ),
            _ => (q, k),
        };
        let flat = |t: Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let q = flat(rope.apply(&q).unwrap());
        let k = flat(rope.apply(&k).unwrap());
        let o = attend_cached(&q, &k, &flat(v), li, cache, nh, nkv, d);
        let o = Tensor::from_vec(o, (b, 1, nh * d), dev).unwrap();
        x = (x + a.o_proj.forward(&o, None).unwrap()).unwrap();
        let hn = rms_norm(&x, &layer.post_attention_layernorm.t(), eps).unwrap();
        let g = layer.mlp.gate_proj.forward(&hn, None).unwrap();
        let u = layer.mlp.up_proj.forward(&hn, None).unwrap();
        let act = (g.silu().unwrap() * u).unwrap();
        x = (x + layer.mlp.down_proj.forward(&act, None).unwrap()).unwrap();
    }
    for r in cache.rows.iter_mut() {
        r.len += 1;
    }
    let x = rms_norm(&x, &model.norm.t(), eps).unwrap();
    let logits = match &model.lm_head {
        Some(lin) => lin.forward(&x, None).unwrap(),
        None => frozen_matmul(&x, &embed).unwrap(),
    };
    logits.squeeze(1).unwrap()
}

/// Attention of one new query per row against that row's cache after appending the new key
/// and value, in f32 with libm's exp: q (B, H, D), k and v (B, Hkv, D) flattened; returns
/// (B, H·D).
#[allow(clippy::too_many_arguments)]
fn attend_cached(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    layer: usize,
    cache: &mut KvCache,
    nh: usize,
    nkv: usize,
    d: usize,
) -> Vec<f32> {
    let rep = nh / nkv;
    let scale = 1.0 / (d as f32).sqrt();
    for (r, row) in cache.rows.iter_mut().enumerate() {
        let (kc, vc) = &mut row.layers[layer];
        kc.extend_from_slice(&k[r * nkv * d..(r + 1) * nkv * d]);
        vc.extend_from_slice(&v[r * nkv * d..(r + 1) * nkv * d]);
    }
    let mut out = vec![0f32; cache.rows.len() * nh * d];
    for (idx, o) in out.chunks_mut(d).enumerate() {
        let (r, h) = (idx / nh, idx % nh);
        let g = h / rep;
        let (ks, vs) = cache.rows[r].segments(layer);
        // Position t of the row: the prefix's first, then its own.
        let at = |seg: [&[f32]; 2], t: usize| -> Vec<f32> {
            let joined: Vec<&[f32]> = seg.iter().flat_map(|s| s.chunks_exact(d)).collect();
            joined[t * nkv + g].to_vec()
        };
        let len = (ks[0].len() + ks[1].len()) / (nkv * d);
        let qh = &q[(r * nh + h) * d..(r * nh + h + 1) * d];
        let s: Vec<f32> = (0..len)
            .map(|t| qh.iter().zip(at(ks, t)).map(|(a, b)| a * b).sum::<f32>() * scale)
            .collect();
        let max = s.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
        let e: Vec<f32> = s.iter().map(|x| (x - max).exp()).collect();
        let sum: f32 = e.iter().sum();
        for (t, &p) in e.iter().enumerate() {
            for (oi, vi) in o.iter_mut().zip(at(vs, t)) {
                *oi += p / sum * vi;
            }
        }
    }
    out
}

fn config(model_type: &str, attention_bias: bool, tie: bool) -> Config {
    Config {
        model_type: model_type.into(),
        vocab_size: 101,
        hidden_size: 48,
        intermediate_size: 72,
        num_hidden_layers: 2,
        num_attention_heads: 6,
        num_key_value_heads: Some(2),
        head_dim: Some(12),
        rms_norm_eps: 1e-6,
        rope_theta: None,
        rope_parameters: Some(RopeParameters {
            rope_theta: 10_000.0,
            rope_type: Some("default".into()),
        }),
        rope_scaling: None,
        max_position_embeddings: 256,
        tie_word_embeddings: tie,
        attention_bias,
        hidden_act: "silu".into(),
        bos_token_id: None,
        eos_token_id: None,
        pad_token_id: None,
        architectures: vec![],
    }
}

/// Deterministic values in [−amp, amp].
fn pseudo_random(n: usize, seed: u64, amp: f32) -> Vec<f32> {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 40) as f32 / (1u64 << 24) as f32 * 2.0 - 1.0) * amp
        })
        .collect()
}

/// Give biases and norm weights non-trivial values (`Model::random` sets them to 0 and 1).
fn perturb(model: &Model) {
    for (i, (name, p)) in model.params().into_iter().enumerate() {
        let dims = p.var.dims().to_vec();
        let n: usize = dims.iter().product();
        let vals = if name.ends_with(".bias") {
            pseudo_random(n, i as u64, 0.5)
        } else if name.ends_with("norm.weight") {
            pseudo_random(n, i as u64, 0.3)
                .into_iter()
                .map(|x| 1.0 + x)
                .collect()
        } else {
            continue;
        };
        p.var
            .set(&Tensor::from_vec(vals, dims, &Device::Cpu).unwrap())
            .unwrap();
    }
}

/// Prefill prompts of different lengths, then decode `steps` tokens on both paths.
fn assert_step_matches(model: &Model, what: &str, steps: usize) {
    let v = model.cfg.vocab_size as u32;
    let prompt_lens = [5usize, 1, 12, 3, 9, 2];
    let mut reference = KvCache::default();
    for (i, &n) in prompt_lens.iter().enumerate() {
        let p: Vec<u32> = (0..n as u32)
            .map(|t| (t * 7 + i as u32 * 13 + 1) % v)
            .collect();
        reference.rows.push(model.prefill(&p).unwrap().0);
    }
    let mut fast = reference.clone();
    let weights = DecodeWeights::new(model).unwrap();
    let mut tokens: Vec<u32> = (0..prompt_lens.len() as u32)
        .map(|r| (r * 31 + 5) % v)
        .collect();
    for step in 0..steps {
        let want: Vec<f32> = forward_decode(model, &tokens, &mut reference)
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let got = weights.step(&tokens, &mut fast).unwrap();
        assert_eq!(got.len(), want.len());
        let err = got
            .iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(err < 1e-4, "{what}, step {step}: max |Δlogit| = {err}");
        for (r, (a, b)) in fast.rows.iter().zip(&reference.rows).enumerate() {
            assert_eq!(a.len, b.len, "{what}: row {r} length");
            for (l, ((ka, va), (kb, vb))) in a.layers.iter().zip(&b.layers).enumerate() {
                let err = ka
                    .iter()
                    .chain(va)
                    .zip(kb.iter().chain(vb))
                    .map(|(x, y)| (x - y).abs())
                    .fold(0f32, f32::max);
                assert!(
                    err < 1e-5,
                    "{what}: row {r} layer {l} cache differs by {err}"
                );
            }
        }
        // Next tokens: the reference argmax of each row, so the rows keep diverging.
        tokens = want
            .chunks(v as usize)
            .map(|row| {
                (0..row.len())
                    .max_by(|&a, &b| row[a].total_cmp(&row[b]))
                    .unwrap() as u32
            })
            .collect();
        // Rows leave the batch as they would on EOS.
        if step == 2 {
            fast.retain(&[true, false, true, true, true, true]);
            reference.retain(&[true, false, true, true, true, true]);
            tokens.remove(1);
        }
    }
}

#[test]
fn step_matches_forward_decode_qwen3() {
    let path = Path::new("/work/shared/peer-bench/assets/model");
    if path.exists() {
        let (model, _) = load_path(path, &Device::Cpu).unwrap();
        assert_step_matches(&model, "peer-bench qwen3", 6);
    } else {
        eprintln!(
            "skipping the peer-bench checkpoint: {} is absent",
            path.display()
        );
    }
    let model = Model::random(config("qwen3", false, true), 1, &Device::Cpu).unwrap();
    perturb(&model);
    assert_step_matches(&model, "random qwen3", 6);
}

#[test]
fn step_matches_forward_decode_with_biases() {
    for (family, bias, tie) in [("llama", true, false), ("qwen2", false, false)] {
        let model = Model::random(config(family, bias, tie), 2, &Device::Cpu).unwrap();
        perturb(&model);
        assert_step_matches(&model, family, 6);
    }
}

#[test]
fn step_matches_forward_decode_with_unmerged_lora() {
    let mut model = Model::random(config("qwen3", false, false), 3, &Device::Cpu).unwrap();
    perturb(&model);
    let lora = LoraConfig {
        r: 4,
        alpha: 8.0,
        dropout: 0.0,
        target_modules: [
            "q_proj",
            "k_proj",
            "v_proj",
            "o_proj",
            "gate_proj",
            "up_proj",
            "down_proj",
        ]
        .map(String::from)
        .to_vec(),
    };
    model.add_lora(&lora, 4).unwrap();
    let mut n_b = 0;
    for (i, (name, var)) in model.trainable_vars().into_iter().enumerate() {
        if name.contains("lora_B") {
            let dims = var.dims().to_vec();
            let n = dims.iter().product();
            var.set(
                &Tensor::from_vec(pseudo_random(n, 100 + i as u64, 0.3), dims, &Device::Cpu)
                    .unwrap(),
            )
            .unwrap();
            n_b += 1;
        }
    }
    assert_eq!(n_b, 2 * 7);
    // The adapters must move the logits, or the test would not see a missing delta.
    let base = DecodeWeights::new(&model).unwrap();
    let mut cache = KvCache::default();
    cache.rows.push(model.prefill(&[1, 2, 3]).unwrap().0);
    let with = base.step(&[4], &mut cache.clone()).unwrap();
    let merged_off = {
        let mut m = model.clone();
        for (_, lin) in m.linears_mut() {
            lin.lora = None;
        }
        DecodeWeights::new(&m)
            .unwrap()
            .step(&[4], &mut cache)
            .unwrap()
    };
    let moved = with
        .iter()
        .zip(&merged_off)
        .map(|(a, b)| (a - b).abs())
        .fold(0f32, f32::max);
    assert!(moved > 1e-3, "LoRA changed the logits by only {moved}");
    assert_step_matches(&model, "qwen3 + unmerged LoRA", 6);
}

/// A random model at the built-in `tiny` shapes (hidden 256, 4 heads of 64 over 2 kv heads,
/// vocabulary 1024): large enough that the products run on the thread pool and the AVX-512
/// kernel's task split, and head_dim 64 runs the AVX2 attention kernel where the CPU has it.
fn tiny_shaped_model() -> Model {
    let mut cfg = config("qwen3", false, true);
    cfg.vocab_size = 1024;
    cfg.hidden_size = 256;
    cfg.intermediate_size = 768;
    cfg.num_attention_heads = 4;
    cfg.num_key_value_heads = Some(2);
    cfg.head_dim = Some(64);
    let m = Model::random(cfg, 5, &Device::Cpu).unwrap();
    perturb(&m);
    m
}

fn last_logits(model: &Model, seq: &[u32], pos: usize) -> Vec<f32> {
    let ids = Tensor::from_vec(seq.to_vec(), (1, seq.len()), &Device::Cpu).unwrap();
    model
        .forward(&ids, None)
        .unwrap()
        .squeeze(0)
        .unwrap()
        .get(pos)
        .unwrap()
        .to_vec1()
        .unwrap()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    a.iter()
        .zip(b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max)
}

/// Causality of the full forward: the logits of position i do not depend on the tokens after
/// it, so a sequence cut after i gives the same logits there as the whole one. (An AVX-512
/// task split that skipped row blocks of 31–40-row products broke this and nothing else saw.)
#[test]
fn the_full_forward_is_causal_at_every_length() {
    let model = tiny_shaped_model();
    let v = model.cfg.vocab_size as u32;
    let seq: Vec<u32> = (0..900u32).map(|t| (t * 13 + 7) % v).collect();
    let whole = {
        let ids = Tensor::from_vec(seq.clone(), (1, seq.len()), &Device::Cpu).unwrap();
        model.forward(&ids, None).unwrap().squeeze(0).unwrap()
    };
    for n in [
        1usize, 8, 14, 15, 31, 32, 33, 40, 64, 70, 71, 100, 129, 255, 257, 300, 513, 700, 899,
    ] {
        let cut = last_logits(&model, &seq[..n], n - 1);
        let full: Vec<f32> = whole.get(n - 1).unwrap().to_vec1().unwrap();
        let err = max_diff(&cut, &full);
        assert!(err < 1e-4, "position {}: max |Δlogit| = {err}", n - 1);
    }
}

/// Prefill then decode against the full causal forward over the whole sequence: the logits of
/// each decoded position must be those the model gives that position with no cache at all.
#[test]
fn decode_matches_the_full_forward_at_tiny_shapes() {
    let model = tiny_shaped_model();
    let v = model.cfg.vocab_size as u32;
    for plen in [1u32, 20, 33, 70] {
        let prompt: Vec<u32> = (0..plen).map(|t| (t * 13 + 7) % v).collect();
        let (row, first) = model.prefill(&prompt).unwrap();
        let mut cache = KvCache::default();
        cache.rows.push(row);
        let weights = DecodeWeights::new(&model).unwrap();
        let mut seq = prompt.clone();
        let mut logits = first;
        for step in 0..12 {
            let full = last_logits(&model, &seq, seq.len() - 1);
            let err = max_diff(&full, &logits);
            assert!(
                err < 1e-3,
                "prompt {plen}, position {}: max |Δlogit| = {err}",
                seq.len() - 1
            );
            let next = (step as u32 * 11 + 3) % v;
            seq.push(next);
            logits = weights.step(&[next], &mut cache).unwrap();
        }
    }
}

/// Prefilled rows of different lengths for the step tests below.
fn prefilled(model: &Model, rows: usize) -> KvCache {
    let v = model.cfg.vocab_size as u32;
    let mut cache = KvCache::default();
    for i in 0..rows as u32 {
        let p: Vec<u32> = (0..3 + 5 * i).map(|t| (t * 7 + i * 13 + 1) % v).collect();
        cache.rows.push(model.prefill(&p).unwrap().0);
    }
    cache
}

/// Splitting each product's outputs across threads (what large models do) computes the same
/// bits as splitting the rows: whole panels per thread, each output summed in the same order.
#[test]
fn splitting_the_outputs_changes_no_bit() {
    let model = tiny_shaped_model();
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(3)
        .build()
        .unwrap();
    pool.install(|| {
        for rows in [1usize, 2, 5] {
            let mut by_rows = DecodeWeights::new(&model).unwrap();
            by_rows.set_split_outputs(false);
            let mut by_outputs = DecodeWeights::new(&model).unwrap();
            by_outputs.set_split_outputs(true);
            let mut a = prefilled(&model, rows);
            let mut b = a.clone();
            let mut tokens: Vec<u32> = (0..rows as u32).map(|r| r * 31 + 5).collect();
            for step in 0..4 {
                let la = by_rows.step(&tokens, &mut a).unwrap();
                let lb = by_outputs.step(&tokens, &mut b).unwrap();
                assert!(
                    la.iter().zip(&lb).all(|(x, y)| x.to_bits() == y.to_bits()),
                    "{rows} rows, step {step}: the two splits differ"
                );
                for (ra, rb) in a.rows.iter().zip(&b.rows) {
                    assert_eq!(ra.layers, rb.layers);
                }
                tokens = tokens.iter().map(|t| (t * 17 + step + 1) % 1024).collect();
            }
        }
    });
}

/// 8-bit weights: a quarter of the bytes, and logits close to the f32 step's. Each weight is
/// off by at most half its block's scale (amax/254), so a logit moves by a small fraction of
/// its spread; the greedy token agrees on these random rows.
#[test]
fn q8_weights_track_the_f32_step() {
    let model = tiny_shaped_model();
    let f32w = DecodeWeights::new(&model).unwrap();
    let q8w = DecodeWeights::with_format(&model, DecodeFormat::Q8).unwrap();
    let ratio = q8w.weight_bytes() as f64 / f32w.weight_bytes() as f64;
    assert!(
        ratio < 0.3,
        "8-bit weights hold {ratio:.3} of the f32 bytes"
    );
    let mut a = prefilled(&model, 4);
    let mut b = a.clone();
    let mut tokens = vec![5u32, 77, 300, 1000];
    let v = model.cfg.vocab_size;
    for step in 0..5 {
        let lf = f32w.step(&tokens, &mut a).unwrap();
        let lq = q8w.step(&tokens, &mut b).unwrap();
        for (r, (rf, rq)) in lf.chunks(v).zip(lq.chunks(v)).enumerate() {
            let spread = rf.iter().fold(0f32, |m, x| m.max(x.abs()));
            let err = max_diff(rf, rq);
            assert!(
                err < 0.02 * spread,
                "step {step}, row {r}: max |Δlogit| {err} against a spread of {spread}"
            );
        }
        // follow the f32 argmax on both, so the caches see the same tokens
        tokens = lf
            .chunks(v)
            .map(|row| (0..v).max_by(|&i, &j| row[i].total_cmp(&row[j])).unwrap() as u32)
            .collect();
    }
}
