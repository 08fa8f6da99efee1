//! Row kernels built on the ISA twins: RMSNorm and its gradients, SwiGLU over rows, and the
//! row-parallel loop they share. The autograd ops (`autograd`), the training pass and the
//! decode step all run these.

use super::Kernels;
use rayon::prelude::*;

/// Parallelise over rows only when there is enough work to pay for the rayon dispatch.
const PAR_MIN_ELEMS: usize = 1 << 14;

/// f(r, row r of `out`) for every row of length `row_len`, on the pool when large.
pub fn for_rows<F>(out: &mut [f32], row_len: usize, f: F)
where
    F: Fn(usize, &mut [f32]) + Sync + Send,
{
    if out.len() >= PAR_MIN_ELEMS {
        out.par_chunks_mut(row_len)
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    } else {
        out.chunks_mut(row_len)
            .enumerate()
            .for_each(|(r, o)| f(r, o));
    }
}

/// dst += src elementwise, on the pool when large.
pub fn add_assign(dst: &mut [f32], src: &[f32]) {
    if dst.len() >= PAR_MIN_ELEMS {
        dst.par_chunks_mut(4096)
            .zip(src.par_chunks(4096))
            .for_each(|(d, s)| d.iter_mut().zip(s).for_each(|(d, s)| *d += s));
    } else {
        dst.iter_mut().zip(src).for_each(|(d, s)| *d += s);
    }
}

impl Kernels {
    /// 1/sqrt(mean(x²) + eps), the RMSNorm factor of one row.
    #[inline]
    pub fn rms_factor(self, x: &[f32], eps: f32) -> f32 {
        1.0 / (self.dot_f32(x, x) / x.len() as f32 + eps).sqrt()
    }

    /// Rows of `out` (the length of `w` each) ← x / sqrt(mean(x²) + eps) ∘ w.
    pub fn rms_norm_rows(self, x: &[f32], w: &[f32], eps: f32, out: &mut [f32]) {
        let c = w.len();
        for_rows(out, c, |r, o| {
            let xr = &x[r * c..(r + 1) * c];
            let inv = self.rms_factor(xr, eps);
            for i in 0..c {
                o[i] = xr[i] * inv * w[i];
            }
        });
    }

    /// dL/dx of RMSNorm for upstream `g`, row by row: r·(g∘w − n·mean(g∘w∘n)), n = x·r. Added
    /// into `out` when `accumulate` (a residual branch), else written.
    pub fn rms_norm_dx_rows(
        self,
        x: &[f32],
        w: &[f32],
        g: &[f32],
        eps: f32,
        out: &mut [f32],
        accumulate: bool,
    ) {
        let c = w.len();
        for_rows(out, c, |r, o| {
            let xr = &x[r * c..(r + 1) * c];
            let gr = &g[r * c..(r + 1) * c];
            let inv = self.rms_factor(xr, eps);
            let mut lanes = [0f32; 8];
            for i in 0..c {
                lanes[i % 8] += gr[i] * w[i] * xr[i];
            }
            let mean = lanes.iter().sum::<f32>() * inv / c as f32;
            if accumulate {
                for i in 0..c {
                    o[i] += inv * (gr[i] * w[i] - xr[i] * inv * mean);
                }
            } else {
                for i in 0..c {
                    o[i] = inv * (gr[i] * w[i] - xr[i] * inv * mean);
                }
            }
        });
    }

    /// dL/dw of RMSNorm: Σ over rows of g ∘ x · r, for rows of length `c`.
    pub fn rms_norm_dw_rows(self, x: &[f32], g: &[f32], eps: f32, c: usize) -> Vec<f32> {
        let rows = x.len() / c.max(1);
        let partial = |range: std::ops::Range<usize>| {
            let mut acc = vec![0f32; c];
            for r in range {
                let xr = &x[r * c..(r + 1) * c];
                let gr = &g[r * c..(r + 1) * c];
                let inv = self.rms_factor(xr, eps);
                for i in 0..c {
                    acc[i] += gr[i] * xr[i] * inv;
                }
            }
            acc
        };
        let chunk = 64usize;
        let n_chunks = rows.div_ceil(chunk);
        (0..n_chunks)
            .into_par_iter()
            .map(|k| partial(k * chunk..((k + 1) * chunk).min(rows)))
            .reduce(
                || vec![0f32; c],
                |mut a, b| {
                    a.iter_mut().zip(b).for_each(|(x, y)| *x += y);
                    a
                },
            )
    }

    /// out ← silu(g) ∘ u for rows of length `row`.
    pub fn swiglu_rows(self, g: &[f32], u: &[f32], row: usize, out: &mut [f32]) {
        for_rows(out, row, |r, o| {
            let span = r * row..(r + 1) * row;
            self.swiglu_row(&g[span.clone()], &u[span], o);
        });
    }

    /// dg ← dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du ← dy ∘ silu(g), for rows of length `row`.
    pub fn swiglu_bwd_rows(
        self,
        g: &[f32],
        u: &[f32],
        dy: &[f32],
        row: usize,
        dg: &mut [f32],
        du: &mut [f32],
    ) {
        let kernel = |(r, (dgr, dur)): (usize, (&mut [f32], &mut [f32]))| {
            let span = r * row..(r + 1) * row;
            self.swiglu_bwd_row(&g[span.clone()], &u[span.clone()], &dy[span], dgr, dur);
        };
        if g.len() >= PAR_MIN_ELEMS {
            dg.par_chunks_mut(row)
                .zip(du.par_chunks_mut(row))
                .enumerate()
                .for_each(kernel);
        } else {
            dg.chunks_mut(row)
                .zip(du.chunks_mut(row))
                .enumerate()
                .for_each(kernel);
        }
    }
}
