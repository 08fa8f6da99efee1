//! A packed AVX-512 single-precision matrix product, chosen at run time by `mm` on CPUs that
//! have AVX-512F. The `gemm` crate's AVX-512 kernels need a nightly compiler, so on stable it
//! runs 8-wide AVX2 kernels; this is Goto/BLIS blocking with one register-blocked kernel:
//!
//! - k is cut into blocks of `KC` and n into blocks of `NC`; each KC × NC block of B is
//!   packed once into panels of `NR` columns, [panel][p][NR], zero-padded, and shared by all
//!   threads while it is hot in L2;
//! - rows of C are cut into tasks of whole `MR`-row panels; a task packs its rows of A (only
//!   when A is not row-major: a row-major A is read in place) and sweeps the block's column
//!   panels;
//! - the micro-kernel keeps a 14 × 32 block of C in 28 zmm registers across the KC steps:
//!   per step two loads of B, fourteen broadcasts of A and 28 FMAs.

use super::View;
use rayon::prelude::*;
use std::arch::x86_64::*;

const MR: usize = 14;
const NR: usize = 32;
const KC: usize = 256;
/// Columns of B packed at a time: a KC × NC block (1 MiB) stays in L2 while every row
/// task sweeps it.
const NC: usize = 1024;

/// Whether this CPU runs the kernel (a cached check).
pub(crate) fn available() -> bool {
    is_x86_feature_detected!("avx512f")
}

/// Pack rows `i0..i0+rows` × depth `p0..p0+kc` of A into MR-row micro-panels [p][MR].
fn pack_a(a: View, i0: usize, rows: usize, p0: usize, kc: usize, out: &mut Vec<f32>) {
    let panels = rows.div_ceil(MR);
    // Every entry is written below (padding rows with 0), so the buffer is not cleared first.
    out.truncate(panels * MR * kc);
    out.resize(panels * MR * kc, 0.0);
    for ip in 0..panels {
        let base = ip * MR * kc;
        let r_here = (rows - ip * MR).min(MR);
        if r_here < MR {
            for p in 0..kc {
                out[base + p * MR + r_here..base + (p + 1) * MR].fill(0.0);
            }
        }
        let first = a.off + (i0 + ip * MR) * a.rs + p0 * a.cs;
        for p in 0..kc {
            let src = first + p * a.cs;
            let dst = &mut out[base + p * MR..base + p * MR + r_here];
            if a.rs == 1 && r_here == MR {
                // A constant length: moved in registers, not by a call to memmove.
                let d: &mut [f32; MR] = dst.try_into().expect("MR floats");
                d.copy_from_slice(&a.data[src..src + MR]);
            } else if a.rs == 1 {
                dst.copy_from_slice(&a.data[src..src + r_here]);
            } else {
                for (i, x) in dst.iter_mut().enumerate() {
                    *x = a.data[src + i * a.rs];
                }
            }
        }
    }
}

/// Pack depth `p0..p0+kc` × columns `j0..j0+n` of B into NR-column panels [panel][p][NR].
fn pack_b(b: View, p0: usize, kc: usize, j0: usize, n: usize, out: &mut Vec<f32>) {
    let panels = n.div_ceil(NR);
    // Every entry is written below (padding columns with 0), so the buffer is not cleared.
    out.truncate(panels * NR * kc);
    out.resize(panels * NR * kc, 0.0);
    let fill = |(jp, dst): (usize, &mut [f32])| {
        let c_here = (n - jp * NR).min(NR);
        if c_here < NR {
            for p in 0..kc {
                dst[p * NR + c_here..(p + 1) * NR].fill(0.0);
            }
        }
        let first = b.off + p0 * b.rs + (j0 + jp * NR) * b.cs;
        if b.cs == 1 && c_here == NR {
            for p in 0..kc {
                let src = first + p * b.rs;
                let d: &mut [f32; NR] = (&mut dst[p * NR..(p + 1) * NR])
                    .try_into()
                    .expect("NR floats");
                d.copy_from_slice(&b.data[src..src + NR]);
            }
        } else if b.cs == 1 {
            for p in 0..kc {
                let src = first + p * b.rs;
                dst[p * NR..p * NR + c_here].copy_from_slice(&b.data[src..src + c_here]);
            }
        } else {
            // Column by column, so the reads run along B's contiguous direction.
            for j in 0..c_here {
                let col = first + j * b.cs;
                for p in 0..kc {
                    dst[p * NR + j] = b.data[col + p * b.rs];
                }
            }
        }
    };
    if panels > 1 && panels * kc * NR >= 1 << 15 {
        out.par_chunks_mut(NR * kc).enumerate().for_each(fill);
    } else {
        out.chunks_mut(NR * kc).enumerate().for_each(fill);
    }
}

/// C[mr × nr] (row stride `rs`) = acc·C + alpha · A · Bp over `kc` steps. A is a packed
/// micro-panel ([p][MR]) when `PACKED`, else `mr` rows of a row-major matrix at row stride
/// `a_rs`.
///
/// # Safety
/// The CPU must support AVX-512F; A holds kc·MR packed floats, or `mr` rows of kc floats at
/// stride `a_rs`; `bp` holds kc·NR floats; `c` is valid for reads and writes of `mr` rows of
/// `nr` floats at row stride `rs`.
#[target_feature(enable = "avx512f")]
#[allow(clippy::too_many_arguments)]
unsafe fn micro_kernel<const PACKED: bool>(
    kc: usize,
    ap: *const f32,
    a_rs: usize,
    bp: *const f32,
    c: *mut f32,
    rs: usize,
    alpha: f32,
    accumulate: bool,
    mr: usize,
    nr: usize,
) {
    let mut acc = [[_mm512_setzero_ps(); 2]; MR];
    if PACKED || mr == MR {
        for p in 0..kc {
            let b0 = _mm512_loadu_ps(bp.add(p * NR));
            let b1 = _mm512_loadu_ps(bp.add(p * NR + 16));
            for (i, row) in acc.iter_mut().enumerate() {
                let a = if PACKED {
                    *ap.add(p * MR + i)
                } else {
                    *ap.add(i * a_rs + p)
                };
                let ai = _mm512_set1_ps(a);
                row[0] = _mm512_fmadd_ps(ai, b0, row[0]);
                row[1] = _mm512_fmadd_ps(ai, b1, row[1]);
            }
        }
    } else {
        // A row-major edge block: only `mr` rows exist.
        for p in 0..kc {
            let b0 = _mm512_loadu_ps(bp.add(p * NR));
            let b1 = _mm512_loadu_ps(bp.add(p * NR + 16));
            for (i, row) in acc.iter_mut().enumerate().take(mr) {
                let ai = _mm512_set1_ps(*ap.add(i * a_rs + p));
                row[0] = _mm512_fmadd_ps(ai, b0, row[0]);
                row[1] = _mm512_fmadd_ps(ai, b1, row[1]);
            }
        }
    }
    let al = _mm512_set1_ps(alpha);
    let m0: __mmask16 = if nr >= 16 { 0xFFFF } else { (1u16 << nr) - 1 };
    let m1: __mmask16 = if nr >= 32 {
        0xFFFF
    } else if nr > 16 {
        (1u16 << (nr - 16)) - 1
    } else {
        0
    };
    for (i, row) in acc.iter().enumerate().take(mr) {
        let cr = c.add(i * rs);
        let mut x0 = _mm512_mul_ps(row[0], al);
        let mut x1 = _mm512_mul_ps(row[1], al);
        if accumulate {
            x0 = _mm512_add_ps(x0, _mm512_maskz_loadu_ps(m0, cr));
            x1 = _mm512_add_ps(x1, _mm512_maskz_loadu_ps(m1, cr.add(16)));
        }
        _mm512_mask_storeu_ps(cr, m0, x0);
        _mm512_mask_storeu_ps(cr.add(16), m1, x1);
    }
}

/// A raw pointer that may cross to the rayon workers: each task writes disjoint rows.
#[derive(Clone, Copy)]
struct Dst(*mut f32);
// SAFETY: tasks write disjoint row ranges of the destination (see `gemm`).
unsafe impl Send for Dst {}
unsafe impl Sync for Dst {}

impl Dst {
    /// The pointer `off` floats on (a method, so closures capture the whole `Dst`).
    fn at(self, off: usize) -> *mut f32 {
        self.0.wrapping_add(off)
    }
}

/// dst[m × n] (row stride `dst_rs`, from `dst_off`) = acc·dst + alpha · lhs · rhs, as `mm`,
/// on up to `threads` rayon threads. The caller has bounds-checked the three views and
/// checked `available()`.
#[allow(clippy::too_many_arguments)]
pub(crate) fn gemm(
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
    threads: usize,
) {
    let m_panels = m.div_ceil(MR);
    // Enough tasks for the threads to finish together (work stealing evens out the rest):
    // row tasks of at most 8 panels, and when there are few rows, column splits too.
    let target = 8 * threads;
    let per_task = if threads > 1 {
        m_panels.div_ceil(target).clamp(1, 8)
    } else {
        m_panels.min(8)
    };
    let m_tasks = m_panels.div_ceil(per_task);
    let n_split = if threads > 1 {
        target.div_ceil(m_tasks).max(1)
    } else {
        1
    };
    let direct = lhs.cs == 1;
    let c = Dst(dst[dst_off..].as_mut_ptr());
    let mut bp = Vec::new();
    for (p0, j0) in (0..k)
        .step_by(KC)
        .flat_map(|p0| (0..n).step_by(NC).map(move |j0| (p0, j0)))
    {
        let kc = KC.min(k - p0);
        let nc = NC.min(n - j0);
        let acc = accumulate || p0 > 0;
        pack_b(rhs, p0, kc, j0, nc, &mut bp);
        let bp = &bp;
        let nc_panels = nc.div_ceil(NR);
        let per_split = nc_panels.div_ceil(n_split.min(nc_panels));
        // The column chunks actually made: rounding `per_split` up can leave fewer than
        // `n_split` (8 panels in splits of 2 are 4 chunks, not 6). Tasks are indexed by this
        // count; indexing them by the requested split skipped whole row tasks.
        let chunks = nc_panels.div_ceil(per_split);
        let tasks = m_tasks * chunks;
        let task = |t: usize, ap: &mut Vec<f32>| {
            let (ti, tj) = (t / chunks, t % chunks);
            let i0 = ti * per_task * MR;
            let rows = (per_task * MR).min(m - i0);
            let panels = (tj * per_split)..((tj + 1) * per_split).min(nc_panels);
            if panels.is_empty() {
                return;
            }
            if !direct {
                pack_a(lhs, i0, rows, p0, kc, ap);
            }
            // B's micro-panel (KC × NR, 32 KiB) stays in L1 while the task's A panels
            // stream past it from L2.
            for jp in panels {
                let nr = (nc - jp * NR).min(NR);
                for ip in 0..rows.div_ceil(MR) {
                    let mr = (rows - ip * MR).min(MR);
                    // SAFETY: AVX-512F was checked by the caller; the packed panels hold
                    // kc·MR and kc·NR floats; a direct A row i0 + ip·MR + i < m holds kc
                    // floats from p0 inside the checked view; the block (rows
                    // i0 + ip·MR .. + mr, columns j0 + jp·NR .. + nr) lies inside the
                    // checked dst, and tasks own disjoint rows.
                    unsafe {
                        let b = bp.as_ptr().add(jp * NR * kc);
                        let cp = c.at((i0 + ip * MR) * dst_rs + j0 + jp * NR);
                        if direct {
                            let a = lhs
                                .data
                                .as_ptr()
                                .add(lhs.off + (i0 + ip * MR) * lhs.rs + p0);
                            micro_kernel::<false>(kc, a, lhs.rs, b, cp, dst_rs, alpha, acc, mr, nr);
                        } else {
                            let a = ap.as_ptr().add(ip * MR * kc);
                            micro_kernel::<true>(kc, a, 0, b, cp, dst_rs, alpha, acc, mr, nr);
                        }
                    }
                }
            }
        };
        if threads > 1 && tasks > 1 {
            (0..tasks)
                .into_par_iter()
                .for_each_init(Vec::new, |ap, t| task(t, ap));
        } else {
            let mut ap = Vec::new();
            (0..tasks).for_each(|t| task(t, &mut ap));
        }
    }
}
