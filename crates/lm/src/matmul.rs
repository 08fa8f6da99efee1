//! One safe entry to the `gemm` crate for the hand-written ops (attention, linear): strided
//! views whose extents are checked before the raw-pointer call.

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
    let par = if parallel && m * n * k >= 1 << 20 && threads > 1 {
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
