//! 8-bit weights for decoding: each row of a (n, k) matrix is cut into blocks of 32 inputs, and
//! a block is 32 signed bytes times one f32 scale (GGUF's Q8_0 block, with an f32 instead of an
//! f16 scale). Decoding one token per row reads every weight once per step, so at batch sizes a
//! server sees the step is bound by memory bandwidth: a quarter of the bytes of f32 is close to
//! four times the tokens per second. The activations stay f32; a product dequantises each block
//! in registers and multiplies it into every row of x.

use super::Kernels;

/// Inputs per block.
pub const BLOCK: usize = 32;

/// A (n, k) matrix in 8-bit blocks. `k` is padded with zero weights to a multiple of
/// [`BLOCK`]; a product's x has that padded width (`k_padded`).
#[derive(Debug, Clone)]
pub struct Q8Matrix {
    /// (n, k_padded) row-major.
    pub qs: Vec<i8>,
    /// (n, k_padded / 32) row-major: the weight is `qs · scale`.
    pub scales: Vec<f32>,
    pub n: usize,
    pub k: usize,
    pub k_padded: usize,
}

impl Q8Matrix {
    /// Quantises a row-major (n, k) f32 matrix: each block's scale is its largest magnitude over
    /// 127 and each weight is rounded to the nearest multiple of it, so a weight is off by at
    /// most half a scale.
    pub fn quantize(w: &[f32], n: usize, k: usize) -> Q8Matrix {
        assert_eq!(w.len(), n * k, "a ({n}, {k}) matrix has {} values", n * k);
        let k_padded = k.div_ceil(BLOCK) * BLOCK;
        let blocks = k_padded / BLOCK;
        let mut qs = vec![0i8; n * k_padded];
        let mut scales = vec![0f32; n * blocks];
        for (o, row) in w.chunks_exact(k.max(1)).take(n).enumerate() {
            for b in 0..blocks {
                let lo = b * BLOCK;
                let hi = (lo + BLOCK).min(k);
                let block = &row[lo..hi];
                let amax = block.iter().fold(0f32, |m, &v| m.max(v.abs()));
                if amax == 0.0 || !amax.is_finite() {
                    continue;
                }
                let scale = amax / 127.0;
                scales[o * blocks + b] = scale;
                let inv = 1.0 / scale;
                for (q, &v) in qs[o * k_padded + lo..].iter_mut().zip(block) {
                    *q = (v * inv).round().clamp(-127.0, 127.0) as i8;
                }
            }
        }
        Q8Matrix {
            qs,
            scales,
            n,
            k,
            k_padded,
        }
    }

    /// The weights as f32, (n, k) row-major: what a product multiplies by.
    pub fn dequantize(&self) -> Vec<f32> {
        let blocks = self.k_padded / BLOCK;
        let mut out = Vec::with_capacity(self.n * self.k);
        for o in 0..self.n {
            for i in 0..self.k {
                let s = self.scales[o * blocks + i / BLOCK];
                out.push(self.qs[o * self.k_padded + i] as f32 * s);
            }
        }
        out
    }

    /// Bytes held: a byte per weight and four per block.
    pub fn bytes(&self) -> usize {
        self.qs.len() + 4 * self.scales.len()
    }

    /// yt (o1 − o0, rows) = the outputs o0..o1 of x (rows, k_padded) times Wᵀ, output-major:
    /// yt[(o − o0)·rows + r] = Σ_i W[o, i]·x[r, i].
    pub fn product(
        &self,
        kernels: Kernels,
        outputs: std::ops::Range<usize>,
        x: &[f32],
        rows: usize,
        yt: &mut [f32],
    ) {
        let kp = self.k_padded;
        let blocks = kp / BLOCK;
        assert!(outputs.end <= self.n, "outputs {outputs:?} of {}", self.n);
        assert!(
            x.len() >= rows * kp,
            "x holds {} values for ({rows}, {kp})",
            x.len()
        );
        assert!(yt.len() >= outputs.len() * rows);
        let qs = &self.qs[outputs.start * kp..outputs.end * kp];
        let scales = &self.scales[outputs.start * blocks..outputs.end * blocks];
        let x = &x[..rows * kp];
        let yt = &mut yt[..outputs.len() * rows];
        kernels.q8_product(qs, scales, kp, x, rows, yt);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{RngExt, SeedableRng};

    fn random(n: usize, seed: u64) -> Vec<f32> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
    }

    #[test]
    fn quantisation_is_off_by_at_most_half_a_scale() {
        let (n, k) = (7, 70); // k not a multiple of 32: the last block is padded
        let w = random(n * k, 1);
        let q = Q8Matrix::quantize(&w, n, k);
        assert_eq!(q.k_padded, 96);
        let back = q.dequantize();
        let blocks = q.k_padded / BLOCK;
        for o in 0..n {
            for i in 0..k {
                let s = q.scales[o * blocks + i / BLOCK];
                let err = (back[o * k + i] - w[o * k + i]).abs();
                assert!(
                    err <= 0.5 * s * (1.0 + 1e-5),
                    "w[{o},{i}] off by {err}, scale {s}"
                );
            }
            // the largest magnitude of a block is exact: ±127 · scale
            let row = &w[o * k..o * k + 32];
            let amax = row.iter().fold(0f32, |m, v| m.max(v.abs()));
            assert!((q.scales[o * blocks] * 127.0 - amax).abs() <= 1e-6 * amax);
        }
        // padding weights are zero
        assert!(q.qs[70..96].iter().all(|&v| v == 0));
    }

    #[test]
    fn zero_and_non_finite_blocks_quantise_to_zero() {
        let mut w = vec![0f32; 64];
        w[40] = f32::NAN;
        let q = Q8Matrix::quantize(&w, 1, 64);
        assert!(q.qs.iter().all(|&v| v == 0));
        assert_eq!(q.scales, vec![0.0, 0.0]);
    }

    /// Every ISA the CPU has computes the product of the dequantised matrix, to f32 rounding,
    /// for every tile size the kernels special-case and for an output range inside the matrix.
    #[test]
    fn every_isa_computes_the_product_of_the_dequantised_weights() {
        let (n, k) = (37, 96);
        let q = Q8Matrix::quantize(&random(n * k, 2), n, k);
        let w = q.dequantize();
        for rows in [1, 2, 3, 5, 8, 9, 17] {
            let x = random(rows * k, 3 + rows as u64);
            for kernels in Kernels::available() {
                for outputs in [0..n, 5..23] {
                    let mut yt = vec![f32::NAN; outputs.len() * rows];
                    q.product(kernels, outputs.clone(), &x, rows, &mut yt);
                    for (j, o) in outputs.clone().enumerate() {
                        for r in 0..rows {
                            let exact: f64 = (0..k)
                                .map(|i| w[o * k + i] as f64 * x[r * k + i] as f64)
                                .sum();
                            let mag: f64 = (0..k)
                                .map(|i| (w[o * k + i] as f64 * x[r * k + i] as f64).abs())
                                .sum();
                            let got = yt[j * rows + r] as f64;
                            assert!(
                                (got - exact).abs() <= 1e-5 * mag + 1e-6,
                                "{}: rows {rows}, output {o}, row {r}: {got} vs {exact}",
                                kernels.isa().name()
                            );
                        }
                    }
                }
            }
        }
    }
}
