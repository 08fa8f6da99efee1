//! The f32 weight layout of the decode step: W (out, in) repacked as ⌈out/16⌉ panels, each
//! (in, 16) row-major and zero-padded past `out`, so a product streams one panel contiguously
//! while a tile of 4 rows of x accumulates its 16 outputs in registers
//! (`portable::panel_product` and its twins).

/// Output features per weight panel: two AVX2 registers.
pub const PANEL: usize = 16;
/// Rows of x per register tile: 4 rows × 2 registers = 8 independent FMA chains, enough to hide
/// the FMA latency with room left in the 16 AVX2 registers for the panel row and broadcasts.
pub const TILE_ROWS: usize = 4;

/// W (out, in) row-major as ⌈out/16⌉ panels (in, 16), zero-padded past `out`.
pub fn pack_panels(w: &[f32], out_f: usize, in_f: usize) -> Vec<f32> {
    let mut panels = vec![0f32; out_f.div_ceil(PANEL) * in_f * PANEL];
    for (o, row) in w.chunks_exact(in_f).enumerate() {
        let base = (o / PANEL) * in_f * PANEL + o % PANEL;
        for (i, &v) in row.iter().enumerate() {
            panels[base + i * PANEL] = v;
        }
    }
    panels
}

/// x (rows, in) transposed in tiles of 4 rows, (tile, in, 4), rows past `rows` zero: a kernel
/// then reads the 4 values it broadcasts from one place, without bounds checks.
#[inline]
pub(super) fn transpose_tiles(x: &[f32], rows: usize, k: usize) -> Vec<[f32; TILE_ROWS]> {
    let mut xt = vec![[0f32; TILE_ROWS]; rows.div_ceil(TILE_ROWS) * k];
    for (r, xr) in x.chunks_exact(k).take(rows).enumerate() {
        let tile = &mut xt[(r / TILE_ROWS) * k..(r / TILE_ROWS + 1) * k];
        for (t, &v) in tile.iter_mut().zip(xr) {
            t[r % TILE_ROWS] = v;
        }
    }
    xt
}

/// Write the 16 outputs n0.. of a tile's rows (those below `rows`) into y (rows, n).
#[inline]
pub(super) fn store_tile(
    acc: &[[f32; PANEL]; TILE_ROWS],
    tile: usize,
    rows: usize,
    n0: usize,
    y: &mut [f32],
) {
    let n = y.len() / rows;
    let width = PANEL.min(n - n0);
    for (r, a) in acc.iter().enumerate() {
        let row = tile * TILE_ROWS + r;
        if row < rows {
            y[row * n + n0..row * n + n0 + width].copy_from_slice(&a[..width]);
        }
    }
}
