//! AVX-512F twins of `portable`, same signatures. Only the 8-bit product has one: the f32 row
//! kernels of an AVX-512 CPU are the AVX2 ones (the packed AVX-512 matrix product is
//! `matmul::avx512`).

use super::q8::BLOCK;
use std::arch::x86_64::*;

/// As `portable::q8_product`. Rows are taken in tiles of up to 8: a block of 32 weights is
/// widened to f32 once (two registers) and multiplied into every row of the tile, with two
/// accumulators per row so consecutive FMAs do not wait on each other.
///
/// # Safety
/// The CPU must have AVX-512F.
#[target_feature(enable = "avx512f")]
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
        let tile = (rows - r0).min(8);
        // SAFETY: the caller guarantees AVX-512F; the slices were checked above.
        unsafe {
            match tile {
                8 => tile_rows::<8>(qs, scales, k, blocks, x, r0, rows, yt),
                7 => tile_rows::<7>(qs, scales, k, blocks, x, r0, rows, yt),
                6 => tile_rows::<6>(qs, scales, k, blocks, x, r0, rows, yt),
                5 => tile_rows::<5>(qs, scales, k, blocks, x, r0, rows, yt),
                4 => tile_rows::<4>(qs, scales, k, blocks, x, r0, rows, yt),
                3 => tile_rows::<3>(qs, scales, k, blocks, x, r0, rows, yt),
                2 => tile_rows::<2>(qs, scales, k, blocks, x, r0, rows, yt),
                _ => tile_rows::<1>(qs, scales, k, blocks, x, r0, rows, yt),
            }
        }
        r0 += tile;
    }
}

/// Rows r0..r0+R of x against every output row of `qs`.
#[inline]
#[target_feature(enable = "avx512f")]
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
        let mut acc = [[_mm512_setzero_ps(); 2]; R];
        for (b, &s) in ws.iter().enumerate() {
            let s = _mm512_set1_ps(s);
            let p = wq.add(b * BLOCK);
            // SAFETY (here and below): o < n and b < blocks keep p + 32 inside `qs`, and
            // r0 + r < rows keeps the x reads inside (rows, k).
            let w0 = widen16(p);
            let w1 = widen16(p.add(16));
            let (w0, w1) = (_mm512_mul_ps(w0, s), _mm512_mul_ps(w1, s));
            for (r, a) in acc.iter_mut().enumerate() {
                let xr = xp.add((r0 + r) * k + b * BLOCK);
                a[0] = _mm512_fmadd_ps(w0, _mm512_loadu_ps(xr), a[0]);
                a[1] = _mm512_fmadd_ps(w1, _mm512_loadu_ps(xr.add(16)), a[1]);
            }
        }
        for (r, a) in acc.iter().enumerate() {
            yt[o * rows + r0 + r] = _mm512_reduce_add_ps(_mm512_add_ps(a[0], a[1]));
        }
    }
}

/// 16 signed bytes at `p`, widened to 16 f32.
#[inline]
#[target_feature(enable = "avx512f")]
unsafe fn widen16(p: *const i8) -> __m512 {
    _mm512_cvtepi32_ps(_mm512_cvtepi8_epi32(_mm_loadu_si128(p as *const __m128i)))
}
