//! The reference kernels: plain Rust, any CPU. Every other ISA's twin has the same signature
//! and is tested against these.

use super::q8::BLOCK;

/// yt (n, rows) = W x for 8-bit W (n, k) in blocks of 32 (`qs`, `scales`) and x (rows, k):
/// yt[o·rows + r] = Σ_b scale[o, b] · Σ_{i in b} qs[o, i]·x[r, i].
pub fn q8_product(qs: &[i8], scales: &[f32], k: usize, x: &[f32], rows: usize, yt: &mut [f32]) {
    let blocks = k / BLOCK;
    for (o, (wq, ws)) in qs
        .chunks_exact(k)
        .zip(scales.chunks_exact(blocks))
        .enumerate()
    {
        for r in 0..rows {
            let xr = &x[r * k..(r + 1) * k];
            let mut acc = 0f32;
            for (b, &s) in ws.iter().enumerate() {
                let lo = b * BLOCK;
                let mut part = 0f32;
                for (&q, &xv) in wq[lo..lo + BLOCK].iter().zip(&xr[lo..lo + BLOCK]) {
                    part += q as f32 * xv;
                }
                acc += s * part;
            }
            yt[o * rows + r] = acc;
        }
    }
}
