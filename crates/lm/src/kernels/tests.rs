//! Every ISA this CPU runs against the portable reference, on lengths that leave a scalar tail
//! (the 8-bit product: `q8::tests`; the matrix product: `matmul::tests`), and the portable
//! kernels against f64 arithmetic.

use super::panels::{pack_panels, PANEL};
use super::*;

fn close(a: &[f32], b: &[f32], what: &str) {
    assert_eq!(a.len(), b.len(), "{what}: lengths");
    for (i, (x, y)) in a.iter().zip(b).enumerate() {
        assert!(
            (x - y).abs() <= 1e-5 * (1.0 + y.abs()),
            "{what}[{i}]: {x} vs {y}"
        );
    }
}

fn data(n: usize, a: usize, m: usize, scale: f32) -> Vec<f32> {
    (0..n)
        .map(|i| ((i * a % m) as f32 - (m / 2) as f32) * scale)
        .collect()
}

#[test]
fn every_isa_matches_portable_on_the_row_kernels() {
    let p = Kernels::portable();
    for k in Kernels::available() {
        let isa = k.isa().name();
        for n in [1usize, 7, 8, 9, 100, 1027] {
            let g = data(n, 37, 101, 0.21);
            let u = data(n, 11, 17, 0.3);
            let y = data(n, 5, 13, 0.1);
            let what = |f: &str| format!("{isa} {f} n={n}");
            assert_eq!(k.max_f32(&g), p.max_f32(&g), "{}", what("max"));
            let (mut a, mut b) = (g.clone(), g.clone());
            let m = p.max_f32(&g);
            let (sa, sb) = (k.exp_sub_sum(&mut a, m), p.exp_sub_sum(&mut b, m));
            close(&a, &b, &what("exp_sub_sum"));
            close(&[sa], &[sb], &what("exp_sub_sum total"));
            close(&[k.dot_f32(&g, &u)], &[p.dot_f32(&g, &u)], &what("dot"));
            close(&[k.log_sum_exp(&g)], &[p.log_sum_exp(&g)], &what("lse"));
            let (mut a, mut b) = (vec![0f32; n], vec![0f32; n]);
            k.swiglu_row(&g, &u, &mut a);
            p.swiglu_row(&g, &u, &mut b);
            close(&a, &b, &what("swiglu"));
            let (mut ga, mut ua, mut gb, mut ub) =
                (vec![0f32; n], vec![0f32; n], vec![0f32; n], vec![0f32; n]);
            k.swiglu_bwd_row(&g, &u, &y, &mut ga, &mut ua);
            p.swiglu_bwd_row(&g, &u, &y, &mut gb, &mut ub);
            close(&ga, &gb, &what("swiglu dg"));
            close(&ua, &ub, &what("swiglu du"));
            // RMSNorm rows and gradients (through the dispatched dot product).
            let w = data(n, 3, 7, 0.2);
            let rows = 3;
            let (x3, g3) = (data(rows * n, 7, 23, 0.1), data(rows * n, 13, 19, 0.1));
            let (mut a, mut b) = (vec![0f32; rows * n], vec![0f32; rows * n]);
            k.rms_norm_rows(&x3, &w, 1e-6, &mut a);
            p.rms_norm_rows(&x3, &w, 1e-6, &mut b);
            close(&a, &b, &what("rms_norm"));
            k.rms_norm_dx_rows(&x3, &w, &g3, 1e-6, &mut a, false);
            p.rms_norm_dx_rows(&x3, &w, &g3, 1e-6, &mut b, false);
            close(&a, &b, &what("rms_norm dx"));
            close(
                &k.rms_norm_dw_rows(&x3, &g3, 1e-6, n),
                &p.rms_norm_dw_rows(&x3, &g3, 1e-6, n),
                &what("rms_norm dw"),
            );
        }
    }
}

/// The decode step's panel product against the definition, for row counts around the 4-row
/// tile and outputs that leave a partial panel.
#[test]
fn every_isa_computes_the_panel_product() {
    for k in Kernels::available() {
        for (rows, n, inp) in [(1, 16, 8), (3, 37, 24), (4, 32, 16), (9, 50, 40)] {
            let w = data(n * inp, 29, 31, 0.05);
            let x = data(rows * inp, 17, 23, 0.1);
            let panels = pack_panels(&w, n, inp);
            let mut y = vec![f32::NAN; rows * n];
            k.panel_product(&panels, inp, &x, rows, &mut y);
            let want: Vec<f32> = (0..rows * n)
                .map(|ro| {
                    let (r, o) = (ro / n, ro % n);
                    (0..inp)
                        .map(|i| x[r * inp + i] as f64 * w[o * inp + i] as f64)
                        .sum::<f64>() as f32
                })
                .collect();
            close(
                &y,
                &want,
                &format!("{} panels {rows}×{n}×{inp}", k.isa().name()),
            );
            assert_eq!(panels.len(), n.div_ceil(PANEL) * inp * PANEL);
        }
    }
}

/// The cached attention of one row against the portable one: head dims of one and two AVX2
/// registers and one that is no multiple of 8, a prefix segment and the row's own, lengths
/// shorter and longer than the eight-key blocks of the AVX2 score kernel.
#[test]
fn every_isa_matches_portable_on_cached_attention() {
    let p = Kernels::portable();
    let (nh, nkv) = (4, 2);
    for k in Kernels::available() {
        for d in [8usize, 16, 12] {
            for (prefix, own) in [(0, 1), (0, 5), (11, 3), (19, 9)] {
                let q = data(nh * d, 7, 29, 0.1);
                let kp = data(prefix * nkv * d, 11, 31, 0.1);
                let ko = data(own * nkv * d, 13, 37, 0.1);
                let vp = data(prefix * nkv * d, 17, 41, 0.1);
                let vo = data(own * nkv * d, 19, 43, 0.1);
                let (ks, vs) = ([&kp[..], &ko[..]], [&vp[..], &vo[..]]);
                let (mut a, mut b) = (vec![0f32; nh * d], vec![0f32; nh * d]);
                let (mut sa, mut sb) = (Vec::new(), Vec::new());
                k.attend_row(&q, ks, vs, nkv, d, &mut sa, &mut a);
                p.attend_row(&q, ks, vs, nkv, d, &mut sb, &mut b);
                let what = format!("{} attention d={d} {prefix}+{own}", k.isa().name());
                close(&a, &b, &what);
            }
        }
    }
}

/// The portable reductions against f64 arithmetic, on a length that leaves a scalar tail.
#[test]
fn reductions_match_f64() {
    let p = Kernels::portable();
    let xs = data(1003, 37, 101, 0.13);
    let ys = data(1003, 11, 17, 0.2);
    let max = xs.iter().cloned().fold(f32::NEG_INFINITY, f32::max);
    assert_eq!(p.max_f32(&xs), max);
    let want: f64 = xs.iter().map(|&x| ((x - max) as f64).exp()).sum();
    let mut e = xs.clone();
    let got = p.exp_sub_sum(&mut e, max) as f64;
    assert!((got - want).abs() < 1e-5 * want, "{got} vs {want}");
    assert!((e[7] as f64 - ((xs[7] - max) as f64).exp()).abs() < 1e-6);
    let lse = max as f64 + want.ln();
    assert!((p.log_sum_exp(&xs) as f64 - lse).abs() < 1e-5 * lse.abs().max(1.0));
    let dot: f64 = xs.iter().zip(&ys).map(|(&a, &b)| a as f64 * b as f64).sum();
    assert!((p.dot_f32(&xs, &ys) as f64 - dot).abs() < 1e-4 * dot.abs().max(1.0));
}

#[test]
fn exp_matches_f64_exp_to_float_precision() {
    let mut worst = 0f64;
    let mut x = -87.0f32;
    while x < 88.0 {
        let want = (x as f64).exp();
        let rel = ((exp_f32(x) as f64 - want) / want).abs();
        worst = worst.max(rel);
        x += 0.0137;
    }
    assert!(worst < 3e-7, "worst relative error {worst}");
    assert_eq!(exp_f32(0.0), 1.0);
    assert_eq!(exp_f32(-100.0), 0.0);
    assert_eq!(exp_f32(f32::NEG_INFINITY), 0.0);
}

/// `LLMCTRL_ISA` names and the order of `available`.
#[test]
fn isa_names_parse_and_portable_comes_first() {
    for isa in [Isa::Portable, Isa::Avx2, Isa::Avx512] {
        assert_eq!(Isa::parse(isa.name()), Some(isa));
    }
    assert_eq!(Isa::parse(" AVX2 "), Some(Isa::Avx2));
    assert_eq!(Isa::parse("sse"), None);
    assert_eq!(Isa::available()[0], Isa::Portable);
    assert!(Isa::available().contains(&Isa::detect()));
    assert_eq!(Kernels::new(Isa::Portable), Some(Kernels::portable()));
}
