//! One safe entry to the matrix product for the hand-written ops (attention, linear): strided
//! views whose extents are checked before the raw-pointer call. Where [`Isa::detect`] is
//! AVX-512 the packed kernel of `avx512` runs; elsewhere the `gemm` crate (which picks AVX2/FMA
//! or plain code by itself). `LLMCTRL_ISA=avx2` or `portable` therefore turns the AVX-512
//! product off along with the other AVX-512 kernels; `LLMCTRL_NO_AVX512=1` turns off only
//! this one (kept for the comparisons of docs/benchmarks.md).
//!
//! These are two implementations rather than ISA twins: the `gemm` crate is one whole product
//! with its own dispatch, so `Gemm` names which library runs a product.

use super::Isa;

#[cfg(target_arch = "x86_64")]
mod avx512;

/// A strided view into a slice: element (i, j) is `data[off + i·rs + j·cs]`.
#[derive(Clone, Copy)]
pub(crate) struct View<'a> {
    data: &'a [f32],
    off: usize,
    rs: usize,
    cs: usize,
}

impl<'a> View<'a> {
    pub(crate) fn new(data: &'a [f32], off: usize, rs: usize, cs: usize) -> Self {
        View { data, off, rs, cs }
    }

    /// Panics unless every element of a rows × cols view lies inside the slice; this is what
    /// makes the raw-pointer `gemm` call below sound.
    fn check(&self, rows: usize, cols: usize) {
        if rows > 0 && cols > 0 {
            let last = self.off + (rows - 1) * self.rs + (cols - 1) * self.cs;
            assert!(last < self.data.len(), "matmul: view out of bounds");
        }
    }
}

/// Which implementation computes a product.
#[derive(Clone, Copy, Debug, PartialEq)]
pub(crate) enum Gemm {
    /// The packed AVX-512 kernel of `avx512` (only where the CPU has AVX-512F).
    Avx512,
    /// The `gemm` crate (AVX2/FMA or portable).
    Crate,
}

/// The product for [`Isa::detect`] (checked once).
fn detected_gemm() -> Gemm {
    use std::sync::OnceLock;
    static GEMM: OnceLock<Gemm> = OnceLock::new();
    *GEMM.get_or_init(|| {
        if Isa::detect() == Isa::Avx512 && std::env::var_os("LLMCTRL_NO_AVX512").is_none() {
            Gemm::Avx512
        } else {
            Gemm::Crate
        }
    })
}

/// dst[m × n] (row stride `dst_rs`, from `dst_off`) = acc·dst + alpha · lhs[m × k] · rhs[k × n].
/// `parallel` lets a large product use the rayon pool; callers already inside a parallel loop
/// pass false.
#[allow(clippy::too_many_arguments)]
pub(crate) fn mm(
    dst: &mut [f32],
    dst_off: usize,
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    parallel: bool,
) {
    mm_with(
        detected_gemm(),
        dst,
        dst_off,
        dst_rs,
        accumulate,
        lhs,
        rhs,
        m,
        n,
        k,
        alpha,
        parallel,
    )
}

/// `mm` on a chosen implementation (an unavailable AVX-512 falls back to the `gemm` crate).
#[allow(clippy::too_many_arguments)]
pub(crate) fn mm_with(
    kernel: Gemm,
    dst: &mut [f32],
    dst_off: usize,
    dst_rs: usize,
    accumulate: bool,
    lhs: View,
    rhs: View,
    m: usize,
    n: usize,
    k: usize,
    alpha: f32,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for i in 0..m {
                dst[dst_off + i * dst_rs..dst_off + i * dst_rs + n].fill(0.0);
            }
        }
        return;
    }
    lhs.check(m, k);
    rhs.check(k, n);
    assert!(
        dst_off + (m - 1) * dst_rs + n <= dst.len(),
        "matmul: dst out of bounds"
    );
    let threads = rayon::current_num_threads();
    // Below ~a million multiply-adds the thread hand-off costs more than it saves.
    let use_pool = parallel && m * n * k >= 1 << 20 && threads > 1;
    #[cfg(target_arch = "x86_64")]
    if kernel == Gemm::Avx512 && avx512::available() {
        let t = if use_pool { threads } else { 1 };
        avx512::gemm(
            dst, dst_off, dst_rs, accumulate, lhs, rhs, m, n, k, alpha, t,
        );
        return;
    }
    let _ = kernel;
    let par = if use_pool {
        gemm::Parallelism::Rayon(threads)
    } else {
        gemm::Parallelism::None
    };
    // SAFETY: all three views were bounds-checked above for exactly the extents gemm reads or
    // writes, `dst` is borrowed mutably and does not alias `lhs`/`rhs` (distinct slices).
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr().add(dst_off),
            1,
            dst_rs as isize,
            accumulate,
            lhs.data.as_ptr().add(lhs.off),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr().add(rhs.off),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0,
            alpha,
            false,
            false,
            false,
            par,
        );
    }
}

/// y (rows, out) = x (rows, inp) · Wᵀ for W (out, inp); element (i, o) of Wᵀ is W[o, i].
pub(crate) fn linear_fwd(x: &[f32], w: &[f32], rows: usize, inp: usize, out: usize, y: &mut [f32]) {
    let (xv, wt) = (View::new(x, 0, inp, 1), View::new(w, 0, 1, inp));
    mm(y, 0, out, false, xv, wt, rows, out, inp, 1.0, true);
}

/// dx (rows, inp) (+)= g (rows, out) · W (out, inp).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_dx(
    g: &[f32],
    w: &[f32],
    rows: usize,
    out: usize,
    inp: usize,
    dx: &mut [f32],
    accumulate: bool,
) {
    let (gv, wv) = (View::new(g, 0, out, 1), View::new(w, 0, inp, 1));
    mm(dx, 0, inp, accumulate, gv, wv, rows, inp, out, 1.0, true);
}

/// dW (out, inp) (+)= gᵀ (out, rows) · x (rows, inp).
#[allow(clippy::too_many_arguments)]
pub(crate) fn linear_dw(
    g: &[f32],
    x: &[f32],
    rows: usize,
    out: usize,
    inp: usize,
    dw: &mut [f32],
    accumulate: bool,
) {
    let (gt, xv) = (View::new(g, 0, 1, out), View::new(x, 0, inp, 1));
    mm(dw, 0, inp, accumulate, gt, xv, out, inp, rows, 1.0, true);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fixed pseudo-random matrix in [−1, 1).
    fn data(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
        (0..n)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 7;
                s ^= s << 17;
                (s >> 40) as f32 / (1u64 << 23) as f32 - 1.0
            })
            .collect()
    }

    /// Both kernels against the definition Σ_p lhs[i,p]·rhs[p,j] in f64, over shapes that
    /// cross each blocking edge of the AVX-512 kernel (MR = 14, NR = 32, KC = 256), each
    /// operand row-major or transposed, a row stride wider than n, accumulation and a scale,
    /// on one thread and on the pool.
    #[test]
    fn kernels_match_the_definition() {
        let shapes = [
            (1, 1, 1),
            (13, 31, 7),
            (14, 32, 256),
            (15, 33, 257),
            (64, 70, 32),
            (29, 100, 600),
            (200, 65, 130),
            // Few row panels and a column count whose split rounds to fewer chunks than
            // asked for (3 row tasks × 8 column panels): the shapes of a 31–40-token
            // sequence through the built-in model's 256-wide layers.
            (31, 256, 256),
            (40, 256, 768),
            (71, 768, 256),
        ];
        for &(m, n, k) in &shapes {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                for accumulate in [false, true] {
                    let a = data(m * k, 1);
                    let b = data(k * n, 2);
                    let lhs = if ta {
                        View::new(&a, 0, 1, m)
                    } else {
                        View::new(&a, 0, k, 1)
                    };
                    let rhs = if tb {
                        View::new(&b, 0, 1, k)
                    } else {
                        View::new(&b, 0, n, 1)
                    };
                    let at = |i: usize, p: usize| if ta { a[p * m + i] } else { a[i * k + p] };
                    let bt = |p: usize, j: usize| if tb { b[j * k + p] } else { b[p * n + j] };
                    let rs = n + 3;
                    let init = data(m * rs + 5, 3);
                    for kernel in [Gemm::Avx512, Gemm::Crate] {
                        for parallel in [false, true] {
                            let mut dst = init.clone();
                            mm_with(
                                kernel, &mut dst, 5, rs, accumulate, lhs, rhs, m, n, k, 0.5,
                                parallel,
                            );
                            for i in 0..m {
                                for j in 0..rs.min(dst.len() - 5 - i * rs) {
                                    let got = dst[5 + i * rs + j] as f64;
                                    if j >= n {
                                        // The gap between rows is untouched.
                                        assert_eq!(got, init[5 + i * rs + j] as f64);
                                        continue;
                                    }
                                    let mut want: f64 =
                                        (0..k).map(|p| at(i, p) as f64 * bt(p, j) as f64).sum();
                                    want *= 0.5;
                                    if accumulate {
                                        want += init[5 + i * rs + j] as f64;
                                    }
                                    assert!(
                                        (got - want).abs() <= 1e-5 * (1.0 + k as f64).sqrt(),
                                        "{kernel:?} {m}×{n}×{k} ta={ta} tb={tb} \
                                         acc={accumulate}: [{i},{j}] {got} vs {want}"
                                    );
                                }
                            }
                        }
                    }
                }
            }
        }
    }

    /// GFLOP/s of both kernels on the products of a training step (linear forward, dL/dx and
    /// dL/dW, for the peer model's and SmolLM2's shapes) and of the attention blocks:
    /// `cargo test --release -p llmctrl-lm --lib kernel_speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn kernel_speed() {
        // (name, rows N, in, out)
        for &(name, rows, inp, out) in &[
            ("peer qkv", 3800, 128, 256),
            ("peer up", 3800, 128, 512),
            ("peer down", 3800, 512, 128),
            ("smol qkv", 512, 576, 960),
            ("smol up", 512, 576, 1536),
            ("smol down", 512, 1536, 576),
            ("smol head", 512, 576, 49152),
        ] {
            let x = data(rows * inp, 1);
            let w = data(out * inp, 2);
            let g = data(rows * out, 3);
            let mut y = vec![0f32; rows * out];
            let mut dx = vec![0f32; rows * inp];
            let mut dw = vec![0f32; out * inp];
            // Best of five alternating rounds: the machines here are noisy.
            let flops = 2.0 * (rows * inp * out) as f64;
            let reps = (1e9 / flops).ceil() as usize;
            let mut best = [[0f64; 3]; 2];
            for _ in 0..5 {
                for (ki, kernel) in [Gemm::Avx512, Gemm::Crate].into_iter().enumerate() {
                    let time = |f: &mut dyn FnMut()| {
                        let t = std::time::Instant::now();
                        for _ in 0..reps {
                            f();
                        }
                        flops * reps as f64 / t.elapsed().as_secs_f64() / 1e9
                    };
                    let r = [
                        time(&mut || {
                            let (xv, wv) = (View::new(&x, 0, inp, 1), View::new(&w, 0, 1, inp));
                            mm_with(
                                kernel, &mut y, 0, out, false, xv, wv, rows, out, inp, 1.0, true,
                            )
                        }),
                        time(&mut || {
                            let (gv, wv) = (View::new(&g, 0, out, 1), View::new(&w, 0, inp, 1));
                            mm_with(
                                kernel, &mut dx, 0, inp, false, gv, wv, rows, inp, out, 1.0, true,
                            )
                        }),
                        time(&mut || {
                            let (gv, xv) = (View::new(&g, 0, 1, out), View::new(&x, 0, inp, 1));
                            mm_with(
                                kernel, &mut dw, 0, inp, true, gv, xv, out, inp, rows, 1.0, true,
                            )
                        }),
                    ];
                    for (b, r) in best[ki].iter_mut().zip(r) {
                        *b = b.max(r);
                    }
                }
            }
            for (ki, kernel) in [Gemm::Avx512, Gemm::Crate].into_iter().enumerate() {
                let [f, x, w] = best[ki];
                println!("{name:10} {kernel:?}: fwd {f:.0}, dx {x:.0}, dW {w:.0} GFLOP/s");
            }
        }
    }
}
