//! Instruction-set kernels, one module per ISA with identical signatures (memchr's `arch/`
//! layout): `portable` is the reference every other one is tested against, [`Isa::detect`]
//! picks one once per process, and a [`Kernels`] value dispatches to it.
//!
//! - `portable`, `avx2`, `avx512`: the twins (softmax and cross-entropy reductions, SwiGLU,
//!   the decode step's panel product and cached attention, the 8-bit product);
//! - `rows`: row-parallel kernels built on them (RMSNorm and its gradients, SwiGLU over rows);
//! - `rope`: rotary tables; `panels` and `q8`: the decode step's weight layouts;
//! - `matmul`: the one checked entry to the matrix product (llmctrl's packed AVX-512 kernel
//!   where `Isa::detect` is AVX-512, else the `gemm` crate, which picks its own SIMD).
//!
//! `LLMCTRL_ISA=portable cargo test -p llmctrl-lm` runs the whole suite on the reference
//! kernels (CI runs it as `scripts/lm_tests_portable.sh`, on the workspace's test binaries).

#[cfg(target_arch = "x86_64")]
pub(crate) mod avx2;
#[cfg(target_arch = "x86_64")]
pub(crate) mod avx512;
pub(crate) mod matmul;
pub mod panels;
pub mod portable;
pub mod q8;
pub mod rope;
pub mod rows;

pub use portable::{exp_f32, sigmoid};
pub use rope::RopeTable;
pub use rows::{add_assign, for_rows};

use std::sync::OnceLock;

/// An instruction set a kernel is written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// Plain Rust, any CPU: the reference.
    Portable,
    /// AVX2 + FMA, 8 lanes of f32.
    Avx2,
    /// AVX-512F (with AVX2 + FMA, which every AVX-512 CPU has), 16 lanes of f32.
    Avx512,
}

impl Isa {
    /// The best ISA this CPU runs, detected once. `LLMCTRL_ISA=portable|avx2|avx512` lowers the
    /// choice (for comparisons and for testing the portable path on any machine); asking for an
    /// ISA the CPU lacks falls back to the best one it has.
    pub fn detect() -> Isa {
        static ISA: OnceLock<Isa> = OnceLock::new();
        *ISA.get_or_init(|| {
            let best = Isa::best_available();
            let Ok(asked) = std::env::var("LLMCTRL_ISA") else {
                return best;
            };
            match Isa::parse(&asked) {
                Some(wanted) if Isa::available().contains(&wanted) => wanted,
                Some(wanted) => {
                    eprintln!(
                        "LLMCTRL_ISA={asked}: this CPU has no {}; using {}",
                        wanted.name(),
                        best.name()
                    );
                    best
                }
                None => {
                    eprintln!(
                        "LLMCTRL_ISA={asked}: expected portable, avx2 or avx512; using {}",
                        best.name()
                    );
                    best
                }
            }
        })
    }

    /// Every ISA this CPU runs, portable first.
    pub fn available() -> Vec<Isa> {
        let mut out = vec![Isa::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                out.push(Isa::Avx2);
                // AVX-512 CPUs run the AVX2 kernels where no AVX-512 twin exists.
                if is_x86_feature_detected!("avx512f") {
                    out.push(Isa::Avx512);
                }
            }
        }
        out
    }

    fn best_available() -> Isa {
        *Isa::available().last().unwrap_or(&Isa::Portable)
    }

    /// `portable`, `avx2` or `avx512`.
    pub fn parse(s: &str) -> Option<Isa> {
        match s.trim().to_ascii_lowercase().as_str() {
            "portable" => Some(Isa::Portable),
            "avx2" => Some(Isa::Avx2),
            "avx512" => Some(Isa::Avx512),
            _ => None,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Isa::Portable => "portable",
            Isa::Avx2 => "avx2",
            Isa::Avx512 => "avx512",
        }
    }
}

/// Calls the twin of `$f` for `$isa`: the AVX2 one for AVX2 and AVX-512 (the f32 row kernels
/// have no AVX-512 twin), else the portable one.
macro_rules! twin {
    ($isa:expr, $f:ident($($arg:expr),*)) => {
        match $isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Kernels` holds only an ISA this CPU runs (`Kernels::new`), and every
            // ISA past `Portable` includes AVX2 and FMA (`Isa::available`).
            Isa::Avx2 | Isa::Avx512 => unsafe { avx2::$f($($arg),*) },
            _ => portable::$f($($arg),*),
        }
    };
}

/// The kernels of one ISA that this CPU runs. Holding one is the proof that the ISA's
/// instructions exist, so each call dispatches on it without a further check.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Kernels {
    isa: Isa,
}

impl Kernels {
    /// The kernels of [`Isa::detect`] (cached: a load and a branch).
    #[inline]
    pub fn detected() -> Kernels {
        Kernels { isa: Isa::detect() }
    }

    /// The reference kernels.
    pub fn portable() -> Kernels {
        Kernels { isa: Isa::Portable }
    }

    /// The kernels of `isa`, or None where this CPU does not run it.
    pub fn new(isa: Isa) -> Option<Kernels> {
        Isa::available().contains(&isa).then_some(Kernels { isa })
    }

    /// The kernels of every ISA this CPU runs, portable first.
    pub fn available() -> Vec<Kernels> {
        Isa::available()
            .into_iter()
            .map(|isa| Kernels { isa })
            .collect()
    }

    pub fn isa(self) -> Isa {
        self.isa
    }

    /// max(xs), −∞ for an empty slice.
    #[inline]
    pub fn max_f32(self, xs: &[f32]) -> f32 {
        twin!(self.isa, max_f32(xs))
    }

    /// xs ← e^(xs − m) in place; returns the sum of the new values.
    #[inline]
    pub fn exp_sub_sum(self, xs: &mut [f32], m: f32) -> f32 {
        twin!(self.isa, exp_sub_sum(xs, m))
    }

    /// Σ aᵢ·bᵢ.
    #[inline]
    pub fn dot_f32(self, a: &[f32], b: &[f32]) -> f32 {
        twin!(self.isa, dot_f32(a, b))
    }

    /// log Σ e^zᵢ.
    #[inline]
    pub fn log_sum_exp(self, z: &[f32]) -> f32 {
        twin!(self.isa, log_sum_exp(z))
    }

    /// out ← silu(g) ∘ u.
    #[inline]
    pub fn swiglu_row(self, g: &[f32], u: &[f32], out: &mut [f32]) {
        twin!(self.isa, swiglu_row(g, u, out))
    }

    /// dg ← dy ∘ u ∘ σ(g)(1 + g(1 − σ(g))), du ← dy ∘ silu(g).
    #[inline]
    pub fn swiglu_bwd_row(self, g: &[f32], u: &[f32], dy: &[f32], dg: &mut [f32], du: &mut [f32]) {
        twin!(self.isa, swiglu_bwd_row(g, u, dy, dg, du))
    }

    /// y (rows, n) = x (rows, k) times n outputs held as [`panels`].
    pub fn panel_product(self, panels: &[f32], k: usize, x: &[f32], rows: usize, y: &mut [f32]) {
        twin!(self.isa, panel_product(panels, k, x, rows, y))
    }

    /// Attention of one decoded row against its cache (`portable::attend_row`).
    #[allow(clippy::too_many_arguments)]
    pub fn attend_row(
        self,
        q: &[f32],
        ks: [&[f32]; 2],
        vs: [&[f32]; 2],
        nkv: usize,
        d: usize,
        scores: &mut Vec<f32>,
        out: &mut [f32],
    ) {
        twin!(self.isa, attend_row(q, ks, vs, nkv, d, scores, out))
    }

    /// yt (n, rows) = W x for 8-bit W (`portable::q8_product`).
    pub fn q8_product(
        self,
        qs: &[i8],
        scales: &[f32],
        k: usize,
        x: &[f32],
        rows: usize,
        yt: &mut [f32],
    ) {
        match self.isa {
            #[cfg(target_arch = "x86_64")]
            // SAFETY: a `Kernels` holds only an ISA this CPU runs.
            Isa::Avx512 => unsafe { avx512::q8_product(qs, scales, k, x, rows, yt) },
            #[cfg(target_arch = "x86_64")]
            // SAFETY: as above; AVX2 includes FMA here (`Isa::available`).
            Isa::Avx2 => unsafe { avx2::q8_product(qs, scales, k, x, rows, yt) },
            _ => portable::q8_product(qs, scales, k, x, rows, yt),
        }
    }
}

#[cfg(test)]
mod tests;
