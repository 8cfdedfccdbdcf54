//! Kernels whose bits do not depend on the processor: every lane of their
//! loops is one entry of a result (or one sample), whose sums run in the
//! same order at any vector width, and a multiply is fused with an add
//! only where the code says so, by `f64::mul_add`. That is `a·b + c`
//! rounded once, the same value whether the processor's FMA instruction
//! computes it (AVX2, AVX-512, any 64-bit Arm) or the C library's `fma`
//! (a processor without one, or the kernels compiled for no vector
//! instructions). So AVX-512, AVX2 and plain x86-64 (or any other
//! processor) give the same bits, which a library's products, whose
//! blocking and fusing follow the processor and its caches, do not
//! promise. The mixture fit runs on them, and so do
//! [`linalg`](super::linalg)'s Gram matrix and Cholesky factor.

/// The lanes of the kernels' blocks of rows or dimensions: a vector of
/// eight; padded columns are a multiple of it long.
pub(crate) const LANES: usize = 8;

/// Output rows and columns per tile of [`gram_panel`]: 8 × 4, and 4 × 8 in
/// the last block of rows where eight rows would pass `dim`; either way
/// eight vectors of sums, as many as keep the fused multiply-adds busy.
const GRAM_ROWS: usize = 8;
const GRAM_COLS: usize = 4;

/// Adds the lower triangle (with the diagonal) of `B Bᵀ` to `tiles` (a
/// `stride × stride` column-major buffer, the entry `(a, b)`, `a ≥ b`, at
/// `b · stride + a`), `B` the `dim × m` matrix of the columns of `panel`
/// (each `stride` long, a multiple of [`GRAM_ROWS`], the rows past `dim`
/// zero). Tiles of [`GRAM_ROWS`] rows by [`GRAM_COLS`] columns (of
/// [`GRAM_COLS`] rows by [`GRAM_ROWS`] columns where eight rows would pass
/// the last multiple of four from `dim`) keep their sums in registers over
/// the panel's columns (between panels a tile's sums wait in `tiles`);
/// only the tiles that reach the lower triangle are computed, and what
/// they compute above it is not read. Every entry is its sum over the
/// columns in order, so neither the tiling nor the panels change its bits.
/// With `first` the sums start from zero, not from `tiles` (the first
/// panel of a Gram matrix, over whatever the buffer held): the same bits
/// as from zeroed tiles, without the zeroing.
#[inline(always)]
pub(crate) fn gram_panel(panel: &[f64], stride: usize, dim: usize, tiles: &mut [f64], first: bool) {
    let mut a0 = 0;
    while a0 < dim {
        let tall = a0 + GRAM_ROWS <= dim.next_multiple_of(GRAM_COLS);
        let height = if tall { GRAM_ROWS } else { GRAM_COLS };
        let mut b0 = 0;
        while b0 < (a0 + height).min(dim) {
            if tall {
                gram_tile::<GRAM_ROWS, GRAM_COLS>(panel, stride, a0, b0, tiles, first);
                b0 += GRAM_COLS;
            } else {
                // `b0` is a multiple of eight, and so is `stride`.
                gram_tile::<GRAM_COLS, GRAM_ROWS>(panel, stride, a0, b0, tiles, first);
                b0 += GRAM_ROWS;
            }
        }
        a0 += height;
    }
}

/// Adds the sums `Σ_p B_ap B_bp` over the columns `p` of `panel` in order
/// to the entries of rows `a0..a0 + R` and columns `b0..b0 + C` of
/// `tiles` (column-major, `stride` rows), or writes them there if `first`.
#[inline(always)]
fn gram_tile<const R: usize, const C: usize>(
    panel: &[f64],
    stride: usize,
    a0: usize,
    b0: usize,
    tiles: &mut [f64],
    first: bool,
) {
    let mut acc = [[0.0; R]; C];
    if !first {
        for (j, acc) in acc.iter_mut().enumerate() {
            acc.copy_from_slice(&tiles[(b0 + j) * stride + a0..][..R]);
        }
    }
    for col in panel.chunks_exact(stride) {
        let x: &[f64; R] = col[a0..a0 + R].try_into().expect("a tile's rows are in the column");
        let s: &[f64; C] = col[b0..b0 + C].try_into().expect("a tile's columns are in the column");
        for (acc, &s) in acc.iter_mut().zip(s) {
            for l in 0..R {
                acc[l] = x[l].mul_add(s, acc[l]);
            }
        }
    }
    for (j, acc) in acc.iter().enumerate() {
        tiles[(b0 + j) * stride + a0..][..R].copy_from_slice(acc);
    }
}

/// `out_l = Σ_p w_p x_{p, l}` for every entry `l` of `out` (a multiple of
/// [`LANES`] long) over the rows `x_p` that `rows` yields (each at least
/// as long as `out`), each sum in order of `p`; a block of up to four
/// vectors of `out` is summed in registers over all rows, then the next.
#[inline(always)]
pub(crate) fn weighted_rows<'a>(rows: impl Iterator<Item = &'a [f64]> + Clone, w: &[f64], out: &mut [f64]) {
    for (d0, block) in (0..out.len()).step_by(4 * LANES).zip(out.chunks_mut(4 * LANES)) {
        match block.len() / LANES {
            4 => weighted_block::<{ 4 * LANES }>(rows.clone(), w, d0, block),
            3 => weighted_block::<{ 3 * LANES }>(rows.clone(), w, d0, block),
            2 => weighted_block::<{ 2 * LANES }>(rows.clone(), w, d0, block),
            _ => weighted_block::<LANES>(rows.clone(), w, d0, block),
        }
    }
}

/// One block of [`weighted_rows`]: entries `d0..d0 + W`.
#[inline(always)]
fn weighted_block<'a, const W: usize>(
    rows: impl Iterator<Item = &'a [f64]>,
    w: &[f64],
    d0: usize,
    out: &mut [f64],
) {
    let mut acc = [0.0; W];
    for (x, &wp) in rows.zip(w) {
        let x = &x[d0..d0 + W];
        for l in 0..W {
            acc[l] = wp.mul_add(x[l], acc[l]);
        }
    }
    out.copy_from_slice(&acc);
}

/// `Σ x_i` in [`LANES`] sums side by side (sum `l` over the entries
/// `i ≡ l mod LANES` in order), added in a fixed tree: a sum that
/// vectorises, with the same bits at any vector width.
#[inline(always)]
pub(crate) fn lane_sum(x: &[f64]) -> f64 {
    let mut acc = [0.0; LANES];
    let mut blocks = x.chunks_exact(LANES);
    for block in &mut blocks {
        for (a, v) in acc.iter_mut().zip(block) {
            *a += v;
        }
    }
    for (a, v) in acc.iter_mut().zip(blocks.remainder()) {
        *a += v;
    }
    ((acc[0] + acc[1]) + (acc[2] + acc[3])) + ((acc[4] + acc[5]) + (acc[6] + acc[7]))
}

/// Runs `kernel` compiled for `arch`, the widest vector instructions the
/// processor has (AVX-512, AVX2 or none, checked at run time by
/// `pulp::Arch::new`; the kernel's body must be inlined
/// into its `with_simd`). Every lane of the kernels' loops is one sample or
/// one entry of a result, whose sums run in the same order at any width,
/// and a multiply is fused with an add only by `f64::mul_add` (rounded
/// once on every processor), so the bits do not depend on the
/// instructions chosen (pinned by
/// `the_fit_gives_the_same_bits_with_any_vector_instructions`).
#[inline(always)]
pub(crate) fn vectorised<K: pulp::WithSimd>(arch: pulp::Arch, kernel: K) -> K::Output {
    arch.dispatch(kernel)
}

/// The Cholesky factor `L` of the symmetric matrix whose lower triangle is
/// in `l` (`dim × dim` column-major, columns `stride` long, a multiple of
/// [`LANES`]), in place of it (what is above the diagonal is left as it
/// was); `false` if a pivot is not positive and finite.
///
/// Column by column, left to right: column `k` is `a_{·k} − Σ_{p<k} l_kp
/// l_{·p}`, the terms subtracted in order of `p`, its diagonal the square
/// root of that pivot and the rest divided by it. Each entry sees the
/// operations of the textbook right-looking factorisation (which subtracts
/// every column's update from the columns to its right as it goes) in the
/// same order, so the two give the same bits (pinned by
/// `the_padded_cholesky_factor_is_the_right_looking_one_bit_for_bit`), but
/// a column's sums stay in registers, blocks of up to four vectors of rows
/// from the one that holds the diagonal. Columns are made two at a time:
/// the second's sums run beside the first's, and take their last term, the
/// first column's, once it is done.
#[inline(always)]
pub(crate) fn cholesky_in_place(l: &mut [f64], dim: usize, stride: usize) -> bool {
    let mut k = 0;
    while k < dim {
        let pair = k + 1 < dim;
        let mut pivots = Pivots::default();
        let first = k - k % LANES;
        for r0 in (first..dim).step_by(4 * LANES) {
            let done = match ((stride - r0).min(4 * LANES) / LANES, pair) {
                (4, true) => cholesky_columns::<{ 4 * LANES }, true>(l, stride, dim, k, r0, &mut pivots),
                (3, true) => cholesky_columns::<{ 3 * LANES }, true>(l, stride, dim, k, r0, &mut pivots),
                (2, true) => cholesky_columns::<{ 2 * LANES }, true>(l, stride, dim, k, r0, &mut pivots),
                (_, true) => cholesky_columns::<LANES, true>(l, stride, dim, k, r0, &mut pivots),
                (4, false) => cholesky_columns::<{ 4 * LANES }, false>(l, stride, dim, k, r0, &mut pivots),
                (3, false) => cholesky_columns::<{ 3 * LANES }, false>(l, stride, dim, k, r0, &mut pivots),
                (2, false) => cholesky_columns::<{ 2 * LANES }, false>(l, stride, dim, k, r0, &mut pivots),
                (_, false) => cholesky_columns::<LANES, false>(l, stride, dim, k, r0, &mut pivots),
            };
            if !done {
                return false;
            }
        }
        k += 1 + usize::from(pair);
    }
    true
}

/// `first −= f · v` lane by lane, and `second −= g · v` if `PAIR`: one term
/// of two sums that run side by side.
#[inline(always)]
pub(crate) fn subtract_scaled<const W: usize, const PAIR: bool>(
    first: &mut [f64; W],
    second: &mut [f64; W],
    f: f64,
    g: f64,
    v: &[f64],
) {
    let v = &v[..W];
    for r in 0..W {
        first[r] = (-f).mul_add(v[r], first[r]);
    }
    if PAIR {
        for r in 0..W {
            second[r] = (-g).mul_add(v[r], second[r]);
        }
    }
}

/// Rows `r0..r0 + W` of column `j` of `l` (columns `stride` long).
#[inline(always)]
fn rows_of<const W: usize>(l: &[f64], stride: usize, j: usize, r0: usize) -> [f64; W] {
    l[j * stride + r0..][..W].try_into().expect("a block of rows is in the column")
}

/// What the first block of rows of a pair of columns leaves for the
/// others: both diagonals and the second column's last factor `l_{k+1,k}`.
#[derive(Default)]
struct Pivots {
    first: f64,
    second: f64,
    across: f64,
}

/// Rows `r0..r0 + W` of column `k` of [`cholesky_in_place`], and of column
/// `k + 1` if `PAIR` (the columns to their left are the factor's already,
/// theirs still the matrix's; the rows above a column's diagonal are read
/// but give only rows that are not written); the block with the diagonals
/// (the first) checks the pivots and leaves their square roots, by which
/// the rows below them are divided.
#[inline(always)]
fn cholesky_columns<const W: usize, const PAIR: bool>(
    l: &mut [f64],
    stride: usize,
    dim: usize,
    k: usize,
    r0: usize,
    pivots: &mut Pivots,
) -> bool {
    let mut first = rows_of::<W>(l, stride, k, r0);
    let mut second = if PAIR { rows_of::<W>(l, stride, k + 1, r0) } else { [0.0; W] };
    for p in 0..k {
        let g = if PAIR { l[p * stride + k + 1] } else { 0.0 };
        subtract_scaled::<W, PAIR>(&mut first, &mut second, l[p * stride + k], g, &l[p * stride + r0..][..W]);
    }
    if r0 <= k {
        let pivot = first[k - r0];
        if !(pivot > 0.0 && pivot.is_finite()) {
            return false;
        }
        pivots.first = pivot.sqrt();
        l[k * stride + k] = pivots.first;
    }
    // Divided as a whole block (elementwise: the same bits), the rows
    // below the diagonal kept.
    for x in &mut first {
        *x /= pivots.first;
    }
    let to = dim.min(r0 + W);
    let from = (k + 1).max(r0);
    if from < to {
        l[k * stride + from..k * stride + to].copy_from_slice(&first[from - r0..to - r0]);
    }
    if PAIR {
        // The first block holds row `k + 1` (a block of one vector that
        // starts at or before `k` ends before `k + 1` only at `dim`).
        if r0 <= k + 1 {
            pivots.across = first[k + 1 - r0];
        }
        for r in 0..W {
            second[r] = (-pivots.across).mul_add(first[r], second[r]);
        }
        if r0 <= k + 1 {
            let pivot = second[k + 1 - r0];
            if !(pivot > 0.0 && pivot.is_finite()) {
                return false;
            }
            pivots.second = pivot.sqrt();
            l[(k + 1) * stride + k + 1] = pivots.second;
        }
        for x in &mut second {
            *x /= pivots.second;
        }
        let from = (k + 2).max(r0);
        if from < to {
            l[(k + 1) * stride + from..(k + 1) * stride + to].copy_from_slice(&second[from - r0..to - r0]);
        }
    }
    true
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Gram tiles, the factor of `I + Gram` and a weighted sum of
    /// `rows` (`n` rows of `d` values, `stride` long) run on `arch`.
    fn all_three(arch: pulp::Arch, rows: &[f64], stride: usize, d: usize) -> Vec<u64> {
        struct Kernel<'a>(&'a [f64], usize, usize, &'a mut Vec<f64>);
        impl pulp::WithSimd for Kernel<'_> {
            type Output = ();
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) {
                let Self(rows, stride, d, out) = self;
                let mut tiles = vec![0.0; stride * stride];
                for panel in rows.chunks(64 * stride) {
                    gram_panel(panel, stride, d, &mut tiles, false);
                }
                let mut l = tiles.clone();
                (0..d).for_each(|j| l[j * stride + j] += 1.0);
                assert!(cholesky_in_place(&mut l, d, stride));
                let w: Vec<f64> = (0..rows.len() / stride).map(|p| 1.0 / (1.0 + p as f64)).collect();
                let mut sums = vec![0.0; stride];
                weighted_rows(rows.chunks_exact(stride), &w, &mut sums);
                out.extend(tiles.iter().chain(&l).chain(&sums));
            }
        }
        let mut out = Vec::new();
        vectorised(arch, Kernel(rows, stride, d, &mut out));
        out.iter().map(|x| x.to_bits()).collect()
    }

    /// The kernels that `linalg`, the dual and the fit share give the same
    /// bits with AVX-512, AVX2 and no vector instructions, at sizes around
    /// their blocks.
    #[test]
    fn the_kernels_give_the_same_bits_with_any_vector_instructions() {
        let mut s = curio_proto::StreamKey::new(5, 0, 0, curio_proto::Purpose::TEST, 0).stream();
        for (n, d) in [(1usize, 1usize), (7, 3), (65, 9), (130, 27), (200, 33)] {
            let stride = d.next_multiple_of(LANES);
            let mut rows = vec![0.0; n * stride];
            for row in rows.chunks_exact_mut(stride) {
                row[..d].iter_mut().for_each(|x| *x = s.standard_normal());
            }
            let scalar = all_three(pulp::Arch::Scalar, &rows, stride, d);
            if let Some(v3) = pulp::x86::V3::try_new() {
                assert_eq!(all_three(pulp::Arch::V3(v3), &rows, stride, d), scalar, "AVX2, n = {n}, d = {d}");
            }
            if let Some(v4) = pulp::x86::V4::try_new() {
                assert_eq!(
                    all_three(pulp::Arch::V4(v4), &rows, stride, d),
                    scalar,
                    "AVX-512, n = {n}, d = {d}"
                );
            }
            assert_eq!(
                all_three(pulp::Arch::new(), &rows, stride, d),
                scalar,
                "the widest, n = {n}, d = {d}"
            );
        }
    }
}
