//! AVX2 + FMA twins of `portable`, same signatures. The crate is built for baseline x86-64,
//! and even with AVX2 enabled LLVM keeps `exp_f32` scalar (its saturating float→int cast and
//! the clamp defeat the vectoriser), which made the attention softmax a tenth of a training
//! step; and it does not keep the decode step's 4×16 accumulator tile in registers when left to
//! autovectorise (it spills lanes to the stack every iteration), where `f32::mul_add` is a
//! libm call.
//!
//! Every function here needs AVX2 and FMA: `Kernels` calls them only where `Isa::available`
//! found both.

use super::panels::{store_tile, transpose_tiles, PANEL, TILE_ROWS};
use super::portable::{self, exp_f32};
use super::q8::BLOCK;
use std::arch::x86_64::*;

#[inline]
#[target_feature(enable = "avx2,fma")]
fn load(a: &[f32; 8]) -> __m256 {
    // SAFETY: `a` is 8 initialised floats and the load is unaligned.
    unsafe { _mm256_loadu_ps(a.as_ptr()) }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn store(a: &mut [f32; 8], v: __m256) {
    // SAFETY: `a` is 8 writable floats and the store is unaligned.
    unsafe { _mm256_storeu_ps(a.as_mut_ptr(), v) }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn hsum(v: __m256) -> f32 {
    let s = _mm_add_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_add_ss(s, _mm_movehdup_ps(s)))
}

#[inline]
#[target_feature(enable = "avx2,fma")]
fn hmax(v: __m256) -> f32 {
    let s = _mm_max_ps(_mm256_castps256_ps128(v), _mm256_extractf128_ps::<1>(v));
    let s = _mm_max_ps(s, _mm_movehl_ps(s, s));
    _mm_cvtss_f32(_mm_max_ss(s, _mm_movehdup_ps(s)))
}

/// e^x for each lane, Cephes' `expf` (Moshier, Cephes Math Library, 1984): x = n·ln2 + r,
/// |r| ≤ ln2/2, e^r by a degree-6 polynomial, 2^n through the exponent bits; ≈1 ulp.
/// Lanes below −87.3 give (nearly) 0 rather than a denormal.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn exp(x: __m256) -> __m256 {
    let x = _mm256_min_ps(
        _mm256_max_ps(x, _mm256_set1_ps(-87.336_55)),
        _mm256_set1_ps(88.376_26),
    );
    let n = _mm256_floor_ps(_mm256_fmadd_ps(
        x,
        _mm256_set1_ps(std::f32::consts::LOG2_E),
        _mm256_set1_ps(0.5),
    ));
    // ln2 in two parts so that n·ln2 is exact in its high part.
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(0.693_359_4), x);
    let r = _mm256_fnmadd_ps(n, _mm256_set1_ps(-2.121_944_4e-4), r);
    let mut y = _mm256_set1_ps(1.987_569_1e-4);
    for c in [1.398_2e-3, 8.333_452e-3, 4.166_579_6e-2, 0.166_666_65, 0.5] {
        y = _mm256_fmadd_ps(y, r, _mm256_set1_ps(c));
    }
    let y = _mm256_fmadd_ps(
        y,
        _mm256_mul_ps(r, r),
        _mm256_add_ps(r, _mm256_set1_ps(1.0)),
    );
    let pow2n = _mm256_slli_epi32::<23>(_mm256_add_epi32(
        _mm256_cvtps_epi32(n),
        _mm256_set1_epi32(127),
    ));
    _mm256_mul_ps(y, _mm256_castsi256_ps(pow2n))
}

#[target_feature(enable = "avx2,fma")]
pub fn max_f32(xs: &[f32]) -> f32 {
    let (c, tail) = xs.as_chunks::<8>();
    let mut m = _mm256_set1_ps(f32::NEG_INFINITY);
    for x in c {
        m = _mm256_max_ps(m, load(x));
    }
    tail.iter().fold(hmax(m), |a, &b| a.max(b))
}

#[target_feature(enable = "avx2,fma")]
pub fn exp_sub_sum(xs: &mut [f32], m: f32) -> f32 {
    let (c, tail) = xs.as_chunks_mut::<8>();
    let mv = _mm256_set1_ps(m);
    let mut sum = _mm256_setzero_ps();
    for x in c.iter_mut() {
        let e = exp(_mm256_sub_ps(load(x), mv));
        store(x, e);
        sum = _mm256_add_ps(sum, e);
    }
    let mut s = hsum(sum);
    for x in tail {
        *x = exp_f32(*x - m);
        s += *x;
    }
    s
}

#[target_feature(enable = "avx2,fma")]
pub fn dot_f32(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (ca, ta) = a[..n].as_chunks::<8>();
    let (cb, tb) = b[..n].as_chunks::<8>();
    let (mut s0, mut s1) = (_mm256_setzero_ps(), _mm256_setzero_ps());
    let mut pairs = ca.chunks_exact(2).zip(cb.chunks_exact(2));
    for (x, y) in &mut pairs {
        s0 = _mm256_fmadd_ps(load(&x[0]), load(&y[0]), s0);
        s1 = _mm256_fmadd_ps(load(&x[1]), load(&y[1]), s1);
    }
    if ca.len() % 2 == 1 {
        let k = ca.len() - 1;
        s0 = _mm256_fmadd_ps(load(&ca[k]), load(&cb[k]), s0);
    }
    hsum(_mm256_add_ps(s0, s1)) + ta.iter().zip(tb).map(|(x, y)| x * y).sum::<f32>()
}

#[target_feature(enable = "avx2,fma")]
pub fn log_sum_exp(z: &[f32]) -> f32 {
    let max = max_f32(z);
    let (c, tail) = z.as_chunks::<8>();
    let mv = _mm256_set1_ps(max);
    let mut sum = _mm256_setzero_ps();
    for x in c {
        sum = _mm256_add_ps(sum, exp(_mm256_sub_ps(load(x), mv)));
    }
    let s = hsum(sum) + tail.iter().map(|&x| exp_f32(x - max)).sum::<f32>();
    max + s.ln()
}

/// σ(g) per lane, as 1 / (1 + e^(−g)).
#[inline]
#[target_feature(enable = "avx2,fma")]
fn sigmoid(g: __m256) -> __m256 {
    let one = _mm256_set1_ps(1.0);
    _mm256_div_ps(
        one,
        _mm256_add_ps(one, exp(_mm256_sub_ps(_mm256_setzero_ps(), g))),
    )
}

#[target_feature(enable = "avx2,fma")]
pub fn swiglu_row(g: &[f32], u: &[f32], out: &mut [f32]) {
    let n = g.len().min(u.len()).min(out.len());
    let (gc, gt) = g[..n].as_chunks::<8>();
    let (uc, ut) = u[..n].as_chunks::<8>();
    let (oc, ot) = out[..n].as_chunks_mut::<8>();
    for ((o, g), u) in oc.iter_mut().zip(gc).zip(uc) {
        let g = load(g);
        store(o, _mm256_mul_ps(_mm256_mul_ps(g, sigmoid(g)), load(u)));
    }
    for ((o, &g), &u) in ot.iter_mut().zip(gt).zip(ut) {
        *o = g * portable::sigmoid(g) * u;
    }
}

#[target_feature(enable = "avx2,fma")]
pub fn swiglu_bwd_row(g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
    let n = g
        .len()
        .min(u.len())
        .min(dy.len())
        .min(dg.len())
        .min(du.len());
    let (gc, _) = g[..n].as_chunks::<8>();
    let (uc, _) = u[..n].as_chunks::<8>();
    let (yc, _) = dy[..n].as_chunks::<8>();
    let (dgc, _) = dg[..n].as_chunks_mut::<8>();
    let (duc, _) = du[..n].as_chunks_mut::<8>();
    let one = _mm256_set1_ps(1.0);
    for ((((g, u), y), dgv), duv) in gc.iter().zip(uc).zip(yc).zip(dgc).zip(duc) {
        let (g, u, y) = (load(g), load(u), load(y));
        let sg = sigmoid(g);
        let silu = _mm256_mul_ps(g, sg);
        store(duv, _mm256_mul_ps(y, silu));
        // dg = dy·u·(σ + silu·(1 − σ))
        let t = _mm256_fmadd_ps(silu, _mm256_sub_ps(one, sg), sg);
        store(dgv, _mm256_mul_ps(_mm256_mul_ps(y, u), t));
    }
    for j in gc.len() * 8..n {
        let sg = portable::sigmoid(g[j]);
        let silu = g[j] * sg;
        du[j] = dy[j] * silu;
        dg[j] = dy[j] * u[j] * (sg + silu * (1.0 - sg));
    }
}

/// As `portable::panel_product`.
#[target_feature(enable = "avx2,fma")]
pub fn panel_product(panels: &[f32], k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
    let xt = transpose_tiles(x, rows, k);
    for (p, panel) in panels.chunks_exact(k * PANEL).enumerate() {
        // (in, 2, 8): one panel row is two registers.
        let panel = panel.as_chunks::<8>().0.as_chunks::<2>().0;
        for (t, xt) in xt.chunks_exact(k).enumerate() {
            let mut acc = [[_mm256_setzero_ps(); 2]; TILE_ROWS];
            for (w, xv) in panel.iter().zip(xt) {
                let (w0, w1) = (load(&w[0]), load(&w[1]));
                for r in 0..TILE_ROWS {
                    let b = _mm256_set1_ps(xv[r]);
                    acc[r][0] = _mm256_fmadd_ps(b, w0, acc[r][0]);
                    acc[r][1] = _mm256_fmadd_ps(b, w1, acc[r][1]);
                }
            }
            let mut out = [[0f32; PANEL]; TILE_ROWS];
            for (o, a) in out.iter_mut().zip(&acc) {
                let (lo, hi) = o.as_chunks_mut::<8>().0.split_at_mut(1);
                store(&mut lo[0], a[0]);
                store(&mut hi[0], a[1]);
            }
            store_tile(&out, t, rows, p * PANEL, y);
        }
    }
}

/// out (C registers) = Σ_t s[t] · v[t] for the values of kv head `g`, over the segments
/// (scores, values) in turn.
#[inline]
#[target_feature(enable = "avx2,fma")]
fn weighted_sum<const C: usize>(
    segs: [(&[f32], &[[f32; 8]]); 2],
    nkv: usize,
    g: usize,
    out: &mut [[f32; 8]],
) {
    // Two sets of accumulators for alternate keys: with one, each FMA waits for the
    // previous key's (latency 4, C chains), which leaves the FMA units half idle.
    let mut acc = [[_mm256_setzero_ps(); C]; 2];
    for (s, vv) in segs {
        let row = |t: usize| &vv[(t * nkv + g) * C..(t * nkv + g + 1) * C];
        for t in 0..s.len() / 2 {
            let (p0, p1) = (_mm256_set1_ps(s[2 * t]), _mm256_set1_ps(s[2 * t + 1]));
            let (v0, v1) = (row(2 * t), row(2 * t + 1));
            for i in 0..C {
                acc[0][i] = _mm256_fmadd_ps(p0, load(&v0[i]), acc[0][i]);
                acc[1][i] = _mm256_fmadd_ps(p1, load(&v1[i]), acc[1][i]);
            }
        }
        if s.len() % 2 == 1 {
            let t = s.len() - 1;
            let p = _mm256_set1_ps(s[t]);
            for (a, v) in acc[0].iter_mut().zip(row(t)) {
                *a = _mm256_fmadd_ps(p, load(v), *a);
            }
        }
    }
    for (i, o) in out.iter_mut().enumerate().take(C) {
        store(o, _mm256_add_ps(acc[0][i], acc[1][i]));
    }
}

/// Eight horizontal sums at once: lane j of the result is the sum of the lanes of a[j].
#[inline]
#[target_feature(enable = "avx2,fma")]
fn hsum8(a: &[__m256; 8]) -> __m256 {
    let t0 = _mm256_hadd_ps(a[0], a[1]);
    let t1 = _mm256_hadd_ps(a[2], a[3]);
    let t2 = _mm256_hadd_ps(a[4], a[5]);
    let t3 = _mm256_hadd_ps(a[6], a[7]);
    // Per 128-bit half: [s0, s1, s2, s3] of a[0..4] and of a[4..8].
    let u0 = _mm256_hadd_ps(t0, t1);
    let u1 = _mm256_hadd_ps(t2, t3);
    let lo = _mm256_permute2f128_ps::<0x20>(u0, u1);
    let hi = _mm256_permute2f128_ps::<0x31>(u0, u1);
    _mm256_add_ps(lo, hi)
}

/// As `portable::softmax_in_place`.
#[target_feature(enable = "avx2,fma")]
fn softmax_in_place(s: &mut [f32]) {
    let max = max_f32(s);
    let inv = 1.0 / exp_sub_sum(s, max);
    for x in s.iter_mut() {
        *x *= inv;
    }
}

/// As `portable::attend_row`. For D a multiple of 8, scores are computed eight keys at a
/// time (one combined horizontal sum instead of one per key), and each head's output stays in
/// registers across the keys; other head dims run the portable loop on this file's dot
/// product and softmax.
#[target_feature(enable = "avx2,fma")]
pub fn attend_row(
    q: &[f32],
    ks: [&[f32]; 2],
    vs: [&[f32]; 2],
    nkv: usize,
    d: usize,
    scores: &mut Vec<f32>,
    out: &mut [f32],
) {
    if !d.is_multiple_of(8) {
        // Closures inherit this function's target features.
        let dot = |a: &[f32], b: &[f32]| dot_f32(a, b);
        let softmax = |s: &mut [f32]| softmax_in_place(s);
        portable::attend_row_with(q, ks, vs, nkv, d, scores, out, dot, softmax);
        return;
    }
    let c = d / 8;
    let nh = q.len() / d;
    let rep = nh / nkv;
    let lens = [ks[0].len() / (nkv * d), ks[1].len() / (nkv * d)];
    let len = lens[0] + lens[1];
    let scale = 1.0 / (d as f32).sqrt();
    let sv = _mm256_set1_ps(scale);
    scores.resize(nh * len, 0.0);
    let qv = q.as_chunks::<8>().0;
    for h in 0..nh {
        let g = h / rep;
        let qh = &qv[h * c..(h + 1) * c];
        let (s0, s1) = scores[h * len..(h + 1) * len].split_at_mut(lens[0]);
        // Scores against the shared prefix's keys, then the row's own.
        for (seg, s) in [(ks[0], s0), (ks[1], s1)] {
            let kv = seg.as_chunks::<8>().0;
            let (blocks, tail) = s.as_chunks_mut::<8>();
            for (bi, sb) in blocks.iter_mut().enumerate() {
                let mut acc = [_mm256_setzero_ps(); 8];
                for (j, a) in acc.iter_mut().enumerate() {
                    let base = ((bi * 8 + j) * nkv + g) * c;
                    for (qc, kc) in qh.iter().zip(&kv[base..base + c]) {
                        *a = _mm256_fmadd_ps(load(qc), load(kc), *a);
                    }
                }
                store(sb, _mm256_mul_ps(hsum8(&acc), sv));
            }
            let t0 = blocks.len() * 8;
            for (j, x) in tail.iter_mut().enumerate() {
                let base = ((t0 + j) * nkv + g) * c;
                let mut a = _mm256_setzero_ps();
                for (qc, kc) in qh.iter().zip(&kv[base..base + c]) {
                    a = _mm256_fmadd_ps(load(qc), load(kc), a);
                }
                *x = hsum(a) * scale;
            }
        }
    }
    for s in scores.chunks_exact_mut(len) {
        softmax_in_place(s);
    }
    let ov = out.as_chunks_mut::<8>().0;
    let vv = [vs[0].as_chunks::<8>().0, vs[1].as_chunks::<8>().0];
    for h in 0..nh {
        let g = h / rep;
        let oh = &mut ov[h * c..(h + 1) * c];
        let (s0, s1) = scores[h * len..(h + 1) * len].split_at(lens[0]);
        let segs = [(s0, vv[0]), (s1, vv[1])];
        // The accumulators stay in registers only with a constant count.
        match c {
            1 => weighted_sum::<1>(segs, nkv, g, oh),
            2 => weighted_sum::<2>(segs, nkv, g, oh),
            4 => weighted_sum::<4>(segs, nkv, g, oh),
            8 => weighted_sum::<8>(segs, nkv, g, oh),
            16 => weighted_sum::<16>(segs, nkv, g, oh),
            _ => {
                oh.fill([0.0; 8]);
                for (s, vv) in segs {
                    for (t, &p) in s.iter().enumerate() {
                        let pv = _mm256_set1_ps(p);
                        let base = (t * nkv + g) * c;
                        for (o, v) in oh.iter_mut().zip(&vv[base..base + c]) {
                            let cur = load(o);
                            store(o, _mm256_fmadd_ps(pv, load(v), cur));
                        }
                    }
                }
            }
        }
    }
}

/// As `portable::q8_product`, 8 lanes: a block of 32 weights is four registers, multiplied into
/// tiles of up to 4 rows (16 accumulators would not leave registers for the weights).
///
/// # Safety
/// The CPU must have AVX2 and FMA.
#[target_feature(enable = "avx2,fma")]
pub unsafe fn q8_product(
    qs: &[i8],
    scales: &[f32],
    k: usize,
    x: &[f32],
    rows: usize,
    yt: &mut [f32],
) {
    let blocks = k / BLOCK;
    assert!(qs.len() >= yt.len() / rows.max(1) * k && x.len() >= rows * k);
    let mut r0 = 0;
    while r0 < rows {
        let tile = (rows - r0).min(4);
        // SAFETY: the caller guarantees AVX2 and FMA; the slices were checked above.
        unsafe {
            match tile {
                4 => tile_rows::<4>(qs, scales, k, blocks, x, r0, rows, yt),
                3 => tile_rows::<3>(qs, scales, k, blocks, x, r0, rows, yt),
                2 => tile_rows::<2>(qs, scales, k, blocks, x, r0, rows, yt),
                _ => tile_rows::<1>(qs, scales, k, blocks, x, r0, rows, yt),
            }
        }
        r0 += tile;
    }
}

#[inline]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn tile_rows<const R: usize>(
    qs: &[i8],
    scales: &[f32],
    k: usize,
    blocks: usize,
    x: &[f32],
    r0: usize,
    rows: usize,
    yt: &mut [f32],
) {
    let n = yt.len() / rows;
    let xp = x.as_ptr();
    for o in 0..n {
        let wq = qs.as_ptr().add(o * k);
        let ws = &scales[o * blocks..(o + 1) * blocks];
        let mut acc = [[_mm256_setzero_ps(); 2]; R];
        for (b, &s) in ws.iter().enumerate() {
            let s = _mm256_set1_ps(s);
            let p = wq.add(b * BLOCK);
            // SAFETY (here and below): o < n and b < blocks keep p + 32 inside `qs`, and
            // r0 + r < rows keeps the x reads inside (rows, k).
            let w: [__m256; 4] = std::array::from_fn(|j| {
                let q = _mm_loadl_epi64(p.add(8 * j) as *const __m128i);
                _mm256_mul_ps(_mm256_cvtepi32_ps(_mm256_cvtepi8_epi32(q)), s)
            });
            for (r, a) in acc.iter_mut().enumerate() {
                let xr = xp.add((r0 + r) * k + b * BLOCK);
                a[0] = _mm256_fmadd_ps(w[0], _mm256_loadu_ps(xr), a[0]);
                a[1] = _mm256_fmadd_ps(w[1], _mm256_loadu_ps(xr.add(8)), a[1]);
                a[0] = _mm256_fmadd_ps(w[2], _mm256_loadu_ps(xr.add(16)), a[0]);
                a[1] = _mm256_fmadd_ps(w[3], _mm256_loadu_ps(xr.add(24)), a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            yt[o * rows + r0 + r] = hsum(_mm256_add_ps(a[0], a[1]));
        }
    }
}
