//! Autograd against central finite differences, for the custom kernels and for whole-model
//! losses (full-parameter and LoRA), plus the check that every trainable variable receives a
//! non-zero gradient and that frozen weights receive none.

use candle_core::{DType, Device, Tensor, Var};
use llmctrl_lm::autograd::{self, AttnMask, RopeTable};
use llmctrl_lm::weights::load_hf_model;
use llmctrl_lm::{causal_lm_loss, LoraConfig, Model};
use std::path::PathBuf;
use std::sync::Arc;

fn fixture(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/fixtures")
        .join(name)
}

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f32>().unwrap() as f64
}

/// Compare d loss / d var at `n` entries against (L(θ+h) − L(θ−h)) / 2h.
fn check_fd(var: &Var, loss: &dyn Fn() -> Tensor, n: usize, h: f32, tol: f64, what: &str) {
    let l = loss();
    let grads = l.backward().unwrap();
    let g: Vec<f32> = grads
        .get(var.as_tensor())
        .unwrap_or_else(|| panic!("{what}: no gradient"))
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let base: Vec<f32> = var.flatten_all().unwrap().to_vec1().unwrap();
    let shape = var.shape().clone();
    let step = (base.len() / n).max(1);
    let mut checked = 0;
    for i in (0..base.len()).step_by(step).take(n) {
        let mut p = base.clone();
        p[i] += h;
        var.set(&Tensor::from_vec(p.clone(), &shape, &Device::Cpu).unwrap())
            .unwrap();
        let lp = scalar(&loss());
        p[i] -= 2.0 * h;
        var.set(&Tensor::from_vec(p, &shape, &Device::Cpu).unwrap())
            .unwrap();
        let lm = scalar(&loss());
        var.set(&Tensor::from_vec(base.clone(), &shape, &Device::Cpu).unwrap())
            .unwrap();
        let fd = (lp - lm) / (2.0 * h as f64);
        let err = (fd - g[i] as f64).abs();
        assert!(
            err <= tol * (1.0 + fd.abs()),
            "{what}[{i}]: autograd {} vs finite difference {fd}",
            g[i]
        );
        checked += 1;
    }
    assert!(checked > 0);
}

fn randn(shape: &[usize], seed: u64) -> Tensor {
    // A fixed pseudo-random tensor (LCG), so the tests do not depend on candle's RNG.
    let n: usize = shape.iter().product();
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let v: Vec<f32> = (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 33) as f32 / (1u64 << 31) as f32) * 2.0 - 1.0
        })
        .collect();
    Tensor::from_vec(v, shape, &Device::Cpu).unwrap()
}

#[test]
fn rms_norm_gradients() {
    let x = Var::from_tensor(&randn(&[3, 5, 16], 1)).unwrap();
    let w = Var::from_tensor(&(randn(&[16], 2) + 1.0).unwrap()).unwrap();
    let r = randn(&[3, 5, 16], 3);
    let loss = || {
        (autograd::rms_norm(&x, &w, 1e-6).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_fd(&x, &loss, 12, 1e-2, 2e-3, "rms_norm dx");
    check_fd(&w, &loss, 8, 1e-2, 2e-3, "rms_norm dw");
}

#[test]
fn rope_gradients() {
    let x = Var::from_tensor(&randn(&[2, 4, 3, 8], 4)).unwrap();
    let positions: Vec<usize> = vec![0, 1, 2, 3, 7, 8, 9, 10];
    let table = RopeTable::new(&positions, 8, 10_000.0);
    let r = randn(&[2, 4, 3, 8], 5);
    let loss = || (table.apply(&x).unwrap() * &r).unwrap().sum_all().unwrap();
    check_fd(&x, &loss, 16, 1e-2, 2e-3, "rope dx");
}

#[test]
fn masked_softmax_gradients_and_mask() {
    // (B=2, Hkv=1, rows = 2 groups × T=4, Tk=4) with the last key of batch 1 padded.
    let x = Var::from_tensor(&randn(&[2, 1, 8, 4], 6)).unwrap();
    let mask = AttnMask {
        q_len: 4,
        q_offset: 0,
        rows_per_batch: 8,
        key_mask: Some(Arc::new(vec![1, 1, 1, 1, 1, 1, 1, 0])),
    };
    let y = autograd::masked_softmax(&x, 0.7, mask.clone()).unwrap();
    let yv: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
    for row in 0..16 {
        let (b, q) = (row / 8, row % 4);
        let r = &yv[row * 4..row * 4 + 4];
        let s: f32 = r.iter().sum();
        assert!((s - 1.0).abs() < 1e-5, "row {row} sums to {s}");
        for (j, &p) in r.iter().enumerate() {
            if j > q || (b == 1 && j == 3) {
                assert_eq!(p, 0.0, "row {row} attends to masked key {j}");
            }
        }
    }
    let r = randn(&[2, 1, 8, 4], 7);
    let loss = || {
        (autograd::masked_softmax(&x, 0.7, mask.clone()).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_fd(&x, &loss, 20, 1e-2, 2e-3, "softmax dx");
}

#[test]
fn cross_entropy_gradients() {
    let z = Var::from_tensor(&randn(&[5, 11], 8)).unwrap();
    let targets = [3u32, 0, 10, 4, 4];
    let weights = [1.0f32, 0.0, 2.0, 0.5, 1.0];
    let loss = || {
        autograd::cross_entropy_rows(&z, &targets, &weights)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_fd(&z, &loss, 20, 1e-2, 2e-3, "cross-entropy dz");
    // Against the composed definition: w·(logsumexp(z) − z_t).
    let lse = z.log_sum_exp(1).unwrap();
    let zt = z
        .gather(
            &Tensor::new(&targets, &Device::Cpu)
                .unwrap()
                .unsqueeze(1)
                .unwrap(),
            1,
        )
        .unwrap()
        .squeeze(1)
        .unwrap();
    let want = ((lse - zt).unwrap() * Tensor::new(&weights, &Device::Cpu).unwrap()).unwrap();
    let got = autograd::cross_entropy_rows(&z, &targets, &weights).unwrap();
    let d = (got - want).unwrap().abs().unwrap().max(0).unwrap();
    assert!(d.to_scalar::<f32>().unwrap() < 1e-5);
}

fn batch() -> (Tensor, Tensor, Tensor) {
    let ids = Tensor::new(
        &[[5u32, 17, 42, 8, 77, 3], [9, 31, 2, 56, 70, 0]],
        &Device::Cpu,
    )
    .unwrap();
    let mask = Tensor::new(&[[1u32, 1, 1, 1, 1, 1], [1, 1, 1, 1, 1, 0]], &Device::Cpu).unwrap();
    let loss_mask =
        Tensor::new(&[[0u32, 0, 1, 1, 1, 1], [0, 0, 0, 1, 1, 0]], &Device::Cpu).unwrap();
    (ids, mask, loss_mask)
}

fn lm_loss(model: &Model) -> Tensor {
    let (ids, mask, lmask) = batch();
    let logits = model.forward(&ids, Some(&mask)).unwrap();
    causal_lm_loss(&logits, &ids, &lmask).unwrap().0
}

#[test]
fn full_parameter_training_gradients() {
    let mut model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    model.set_all_trainable(true);
    let vars = model.trainable_vars();
    assert_eq!(model.num_trainable_params(), model.num_params());
    let grads = lm_loss(&model).backward().unwrap();
    for (name, v) in &vars {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        let n = g
            .abs()
            .unwrap()
            .sum_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(n > 0.0, "{name}: zero gradient");
    }
    let find = |n: &str| vars.iter().find(|(k, _)| k == n).unwrap().1.clone();
    for name in [
        "model.layers.0.mlp.up_proj.weight",
        "model.layers.1.self_attn.k_norm.weight",
        "model.embed_tokens.weight",
    ] {
        let v = find(name);
        check_fd(&v, &|| lm_loss(&model), 10, 5e-3, 5e-3, name);
    }
}

#[test]
fn lora_gradients_and_frozen_base() {
    let mut model = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let cfg = LoraConfig {
        dropout: 0.0,
        ..Default::default()
    };
    model.add_lora(&cfg, 3).unwrap();
    let vars = model.trainable_vars();
    // Default targets q_proj and v_proj on 2 layers: 4 adapters of A and B.
    assert_eq!(vars.len(), 8);
    let expected: usize = 2 * (8 * 32 + 32 * 8 + 8 * 32 + 16 * 8);
    assert_eq!(model.num_trainable_params(), expected);
    for (name, v) in &vars {
        if name.contains("lora_B") {
            v.set(&(randn(v.dims(), 11) * 0.5).unwrap()).unwrap();
        }
    }
    let grads = lm_loss(&model).backward().unwrap();
    for (name, v) in &vars {
        let g = grads
            .get(v.as_tensor())
            .unwrap_or_else(|| panic!("{name}: no gradient"));
        assert!(
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0,
            "{name}"
        );
    }
    for (name, p) in model.params() {
        assert!(
            grads.get(p.var.as_tensor()).is_none(),
            "frozen {name} got a gradient"
        );
    }
    let find = |n: &str| vars.iter().find(|(k, _)| k == n).unwrap().1.clone();
    let a = find("base_model.model.model.layers.0.self_attn.q_proj.lora_A.weight");
    let b = find("base_model.model.model.layers.1.self_attn.v_proj.lora_B.weight");
    check_fd(&a, &|| lm_loss(&model), 10, 5e-3, 5e-3, "lora A");
    check_fd(&b, &|| lm_loss(&model), 10, 5e-3, 5e-3, "lora B");
}

#[test]
fn random_model_has_the_checkpoint_layout() {
    let cfg = load_hf_model(&fixture("llama"), &Device::Cpu).unwrap().cfg;
    let m = Model::random(cfg.clone(), 1, &Device::Cpu).unwrap();
    let names: std::collections::BTreeSet<String> = m.state_dict().into_keys().collect();
    let want: std::collections::BTreeSet<String> = Model::tensor_shapes(&cfg)
        .unwrap()
        .into_iter()
        .map(|(n, _)| n)
        .collect();
    assert_eq!(names, want);
    let ids = Tensor::new(&[[1u32, 2, 3]], &Device::Cpu).unwrap();
    let l = m.forward(&ids, None).unwrap();
    assert_eq!(l.dims(), &[1, 3, cfg.vocab_size]);
    assert_eq!(l.dtype(), DType::F32);
}

#[test]
fn adamw_step_moves_only_the_copy_and_lowers_the_loss() {
    let base = load_hf_model(&fixture("qwen3"), &Device::Cpu).unwrap();
    let before = lm_loss(&base).to_scalar::<f32>().unwrap();
    let mut m = base.deep_clone().unwrap();
    m.set_all_trainable(true);
    let vars: Vec<Var> = m.trainable_vars().into_iter().map(|(_, v)| v).collect();
    let mut opt = llmctrl_lm::AdamW::new(
        vars,
        llmctrl_lm::AdamWConfig {
            lr: 1e-2,
            ..Default::default()
        },
    )
    .unwrap();
    for _ in 0..5 {
        let g = lm_loss(&m).backward().unwrap();
        opt.step(&g).unwrap();
    }
    let after = lm_loss(&m).to_scalar::<f32>().unwrap();
    assert!(after < before, "loss {before} → {after}");
    assert_eq!(lm_loss(&base).to_scalar::<f32>().unwrap(), before);
}

/// softmax(scale·q kᵀ) v with the causal and key masks, by the definition, for (B, T, H, D)
/// queries and (B, T, Hkv, D) keys and values.
fn attention_by_definition(
    q: &[f32],
    k: &[f32],
    v: &[f32],
    (b, t, h, hkv, d): (usize, usize, usize, usize, usize),
    scale: f32,
    mask: &[u8],
) -> Vec<f32> {
    let mut out = vec![0f32; b * t * h * d];
    for bb in 0..b {
        for hh in 0..h {
            let g = hh / (h / hkv);
            for i in 0..t {
                let qi = &q[((bb * t + i) * h + hh) * d..][..d];
                let keys: Vec<usize> = (0..=i).filter(|&j| mask[bb * t + j] != 0).collect();
                let s: Vec<f32> = keys
                    .iter()
                    .map(|&j| {
                        let kj = &k[((bb * t + j) * hkv + g) * d..][..d];
                        scale * qi.iter().zip(kj).map(|(a, c)| a * c).sum::<f32>()
                    })
                    .collect();
                let max = s.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
                let e: Vec<f32> = s.iter().map(|x| (x - max).exp()).collect();
                let z: f32 = e.iter().sum();
                let o = &mut out[((bb * t + i) * h + hh) * d..][..d];
                for (&j, &w) in keys.iter().zip(&e) {
                    let vj = &v[((bb * t + j) * hkv + g) * d..][..d];
                    for (oo, &x) in o.iter_mut().zip(vj) {
                        *oo += w / z * x;
                    }
                }
            }
        }
    }
    out
}

#[test]
fn fused_attention_matches_definition_and_finite_differences() {
    use llmctrl_lm::attention::causal_attention;
    // T = 70 crosses a 64-row chunk; 4 query heads share 2 kv heads; batch row 1 is padded.
    let (b, t, h, hkv, d) = (2, 70, 4, 2, 8);
    let mut flags = vec![1u8; b * t];
    for f in flags[b * t - 9..].iter_mut() {
        *f = 0;
    }
    let mask = Arc::new(flags);
    let q = Var::from_tensor(&randn(&[b, t, h, d], 11)).unwrap();
    let k = Var::from_tensor(&randn(&[b, t, hkv, d], 12)).unwrap();
    let v = Var::from_tensor(&randn(&[b, t, hkv, d], 13)).unwrap();
    let scale = 0.6;
    let flat = |x: &Var| -> Vec<f32> { x.flatten_all().unwrap().to_vec1().unwrap() };
    let o = causal_attention(&q, &k, &v, scale, Some(mask.clone())).unwrap();
    assert_eq!(o.dims(), &[b, t, h * d]);
    let want = attention_by_definition(
        &flat(&q),
        &flat(&k),
        &flat(&v),
        (b, t, h, hkv, d),
        scale as f32,
        &mask,
    );
    let got: Vec<f32> = o.flatten_all().unwrap().to_vec1().unwrap();
    for (i, (a, w)) in got.iter().zip(&want).enumerate() {
        assert!((a - w).abs() < 1e-5, "o[{i}] = {a}, by definition {w}");
    }
    let r = randn(&[b, t, h * d], 14);
    let loss = || {
        (causal_attention(&q, &k, &v, scale, Some(mask.clone())).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_fd(&q, &loss, 25, 1e-2, 2e-3, "attention dq");
    check_fd(&k, &loss, 25, 1e-2, 2e-3, "attention dk");
    check_fd(&v, &loss, 25, 1e-2, 2e-3, "attention dv");
}

#[test]
fn swiglu_matches_definition_and_finite_differences() {
    let g = Var::from_tensor(&(randn(&[3, 5, 16], 21) * 4.0).unwrap()).unwrap();
    let u = Var::from_tensor(&randn(&[3, 5, 16], 22)).unwrap();
    let y: Vec<f32> = autograd::swiglu(&g, &u)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1()
        .unwrap();
    let gv: Vec<f32> = g.flatten_all().unwrap().to_vec1().unwrap();
    let uv: Vec<f32> = u.flatten_all().unwrap().to_vec1().unwrap();
    for i in 0..y.len() {
        let (a, b) = (gv[i] as f64, uv[i] as f64);
        let want = a / (1.0 + (-a).exp()) * b;
        assert!(
            (y[i] as f64 - want).abs() < 1e-5,
            "y[{i}] = {}, want {want}",
            y[i]
        );
    }
    let r = randn(&[3, 5, 16], 23);
    let loss = || {
        (autograd::swiglu(&g, &u).unwrap() * &r)
            .unwrap()
            .sum_all()
            .unwrap()
    };
    check_fd(&g, &loss, 30, 1e-2, 2e-3, "swiglu dg");
    check_fd(&u, &loss, 30, 1e-2, 2e-3, "swiglu du");
}
