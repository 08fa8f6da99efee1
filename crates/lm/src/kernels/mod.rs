//! Instruction-set kernels, one module per ISA with identical signatures (memchr's `arch/`
//! layout): `portable` is the reference every other one is tested against, and [`Isa::detect`]
//! picks one once per process.
//!
//! Today this layer holds the kernels of 8-bit decode weights ([`q8`]); the f32 kernels of
//! `ops` and `decode` still carry their own AVX2 checks (issue 13 moves them here).

#[cfg(target_arch = "x86_64")]
pub mod avx2;
#[cfg(target_arch = "x86_64")]
pub mod avx512;
pub mod portable;
pub mod q8;

use std::sync::OnceLock;

/// An instruction set a kernel is written for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Isa {
    /// Plain Rust, any CPU: the reference.
    Portable,
    /// AVX2 + FMA, 8 lanes of f32.
    Avx2,
    /// AVX-512F, 16 lanes of f32.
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
            }
            if is_x86_feature_detected!("avx512f") {
                out.push(Isa::Avx512);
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
