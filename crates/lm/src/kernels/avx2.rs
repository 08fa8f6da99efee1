//! AVX2 + FMA twins of `portable`.

use super::q8::BLOCK;
use std::arch::x86_64::*;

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

#[inline]
#[target_feature(enable = "avx2,fma")]
fn hsum(v: __m256) -> f32 {
    let lo = _mm256_castps256_ps128(v);
    let hi = _mm256_extractf128_ps(v, 1);
    let s = _mm_add_ps(lo, hi);
    let s = _mm_add_ps(s, _mm_movehl_ps(s, s));
    let s = _mm_add_ss(s, _mm_shuffle_ps(s, s, 1));
    _mm_cvtss_f32(s)
}
