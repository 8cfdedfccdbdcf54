//! Small dense linear algebra shared by the estimators, on the kernels of
//! [`kernels`](super::kernels): the Gram matrix and the Cholesky factor
//! are the same bits on any processor (each entry's sum in a fixed order
//! at any vector width), and the rest are plain loops in a fixed order.
//! No result of a run goes through a library's products or factorisations,
//! whose blocking and fused multiply-adds follow the processor (the
//! kernels fuse only where they say so, the same on every processor), so a seeded
//! run gives the same bits on every x86-64 machine, whatever its vector
//! instructions.

use faer::prelude::*;

use crate::core::kernels::{LANES, cholesky_in_place, gram_panel, vectorised};

/// Rows of `B` per panel of [`gram`]: a panel of 64 padded rows stays in
/// the first-level cache while every tile sums it.
const PANEL: usize = 64;

/// `BᵀB` for a tall `B` (`n × d`), as a new `d × d` matrix: entry `(a, b)`
/// is `Σ_k B_ka B_kb` summed in order of `k` (the lower triangle is
/// computed, the upper one mirrored from it).
pub(crate) fn gram(b: MatRef<'_, f64>) -> Mat<f64> {
    let (n, d) = (b.nrows(), b.ncols());
    let stride = d.next_multiple_of(LANES);
    let mut rows = vec![0.0; n * stride];
    for j in 0..d {
        for (k, x) in b.col(j).iter().enumerate() {
            rows[k * stride + j] = *x;
        }
    }
    gram_of_rows(&rows, stride, d)
}

/// [`gram`] of the matrix whose rows are the chunks of `rows`, each
/// `stride` long (a multiple of [`LANES`], zero past the first `d`).
pub(crate) fn gram_of_rows(rows: &[f64], stride: usize, d: usize) -> Mat<f64> {
    struct Kernel<'a> {
        rows: &'a [f64],
        stride: usize,
        d: usize,
        tiles: &'a mut [f64],
    }
    impl pulp::WithSimd for Kernel<'_> {
        type Output = ();
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) {
            let Self { rows, stride, d, tiles } = self;
            for panel in rows.chunks(PANEL * stride) {
                gram_panel(panel, stride, d, tiles, false);
            }
        }
    }
    let mut tiles = vec![0.0; stride * stride];
    if stride > 0 {
        vectorised(pulp::Arch::new(), Kernel { rows, stride, d, tiles: &mut tiles });
    }
    // The lower triangle's columns, then each mirrored into its row.
    let mut out = Mat::<f64>::zeros(d, d);
    for j in 0..d {
        out.col_as_slice_mut(j)[j..].copy_from_slice(&tiles[j * stride + j..j * stride + d]);
    }
    for j in 0..d {
        for i in 0..j {
            out[(i, j)] = out[(j, i)];
        }
    }
    out
}

/// An `n × d` matrix from its rows, each yielding its `d` values (a row
/// with fewer leaves the rest zero), written column by column through
/// slices rather than an index check per entry.
pub(crate) fn from_rows<R: IntoIterator<Item = f64>>(
    n: usize,
    d: usize,
    rows: impl IntoIterator<Item = R>,
) -> Mat<f64> {
    let mut m = Mat::<f64>::zeros(n, d);
    let mut cols: Vec<&mut [f64]> = m
        .col_iter_mut()
        .map(|c| c.try_as_col_major_mut().expect("an owned matrix has contiguous columns").as_slice_mut())
        .collect();
    for (i, row) in rows.into_iter().take(n).enumerate() {
        for (col, x) in cols.iter_mut().zip(row) {
            col[i] = x;
        }
    }
    drop(cols);
    m
}

/// The lower Cholesky factor of a symmetric positive definite matrix
/// (its lower triangle is read), or `None` if the matrix is not
/// (numerically) positive definite: a pivot that is not positive and
/// finite, or an entry of the factor that is not finite. The bits are the
/// textbook right-looking factorisation's (`cholesky_small` in the tests).
pub(crate) fn cholesky(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    struct Kernel<'a>(&'a mut [f64], usize, usize);
    impl pulp::WithSimd for Kernel<'_> {
        type Output = bool;
        #[inline(always)]
        fn with_simd<S: pulp::Simd>(self, _: S) -> bool {
            cholesky_in_place(self.0, self.1, self.2)
        }
    }
    let n = a.nrows();
    let stride = n.next_multiple_of(LANES);
    let mut l = vec![0.0; stride * n];
    for (j, col) in l.chunks_exact_mut(stride.max(1)).enumerate().take(n) {
        col[j..n].iter_mut().zip(a.col(j).iter().skip(j)).for_each(|(o, x)| *o = *x);
    }
    if !vectorised(pulp::Arch::new(), Kernel(&mut l, n, stride)) {
        return None;
    }
    let mut out = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        let col = &l[j * stride + j..j * stride + n];
        if col.iter().any(|x| !x.is_finite()) {
            return None;
        }
        out.col_as_slice_mut(j)[j..].copy_from_slice(col);
    }
    Some(out)
}

/// The lower Cholesky factor of a small symmetric positive definite matrix
/// by the textbook unblocked right-looking algorithm on contiguous columns
/// (reads the lower triangle only), or `None` if a pivot is not positive
/// and finite: the reference whose bits the mixture fit's padded
/// factorisation gives (see `cholesky_in_place` in the mixture kernels).
#[cfg(test)]
pub(crate) fn cholesky_small(a: &Mat<f64>) -> Option<Mat<f64>> {
    let n = a.nrows();
    let mut l = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        l.col_as_slice_mut(j)[j..].copy_from_slice(&a.col_as_slice(j)[j..]);
    }
    for j in 0..n {
        let col = l.col_as_slice_mut(j);
        let pivot = col[j];
        if !(pivot > 0.0 && pivot.is_finite()) {
            return None;
        }
        let d = pivot.sqrt();
        col[j] = d;
        col[j + 1..].iter_mut().for_each(|x| *x /= d);
        let (left, mut right) = l.as_mut().split_at_col_mut(j + 1);
        let src = left.col(j).try_as_col_major().expect("an owned matrix has contiguous columns").as_slice();
        for k in j + 1..n {
            let dst = right
                .as_mut()
                .col_mut(k - j - 1)
                .try_as_col_major_mut()
                .expect("an owned matrix has contiguous columns")
                .as_slice_mut();
            let factor = src[k];
            for (x, y) in dst[k..].iter_mut().zip(&src[k..]) {
                *x = (-factor).mul_add(*y, *x);
            }
        }
    }
    Some(l)
}

/// Cholesky factor of `a + jitter·I`, raising the jitter from
/// `rel · mean(diag a)` by factors of 10 until the factorisation succeeds.
/// Returns the factor and the jitter used (`0.0` when none was needed).
pub(crate) fn cholesky_jittered(a: MatRef<'_, f64>, rel: f64) -> Option<(Mat<f64>, f64)> {
    if let Some(l) = cholesky(a) {
        return Some((l, 0.0));
    }
    let n = a.nrows();
    let mean_diag = (0..n).map(|i| a[(i, i)].abs()).sum::<f64>() / n.max(1) as f64;
    let mut jitter = rel * mean_diag.max(f64::MIN_POSITIVE);
    for _ in 0..20 {
        let shifted = Mat::from_fn(n, n, |i, j| a[(i, j)] + if i == j { jitter } else { 0.0 });
        if let Some(l) = cholesky(shifted.as_ref()) {
            return Some((l, jitter));
        }
        jitter *= 10.0;
    }
    None
}

/// Solves `L Lᵀ x = b` for a lower Cholesky factor `L`.
pub(crate) fn cholesky_solve(l: MatRef<'_, f64>, b: &mut [f64]) {
    let n = l.nrows();
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= l[(i, k)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= l[(k, i)] * b[k];
        }
        b[i] = s / l[(i, i)];
    }
}

/// `log det(L Lᵀ)` from the lower Cholesky factor.
pub(crate) fn cholesky_log_det(l: MatRef<'_, f64>) -> f64 {
    2.0 * (0..l.nrows()).map(|i| libm::log(l[(i, i)])).sum::<f64>()
}

/// The inverse of a lower-triangular matrix (lower-triangular too).
pub(crate) fn lower_inverse(l: MatRef<'_, f64>) -> Mat<f64> {
    let n = l.nrows();
    let mut inv = Mat::<f64>::zeros(n, n);
    for j in 0..n {
        inv[(j, j)] = 1.0 / l[(j, j)];
        for i in j + 1..n {
            let mut s = 0.0;
            for k in j..i {
                s -= l[(i, k)] * inv[(k, j)];
            }
            inv[(i, j)] = s / l[(i, i)];
        }
    }
    inv
}

/// The eigenvalues of a symmetric matrix in ascending order and its
/// eigenvectors (a column each, in the same order), by cyclic Jacobi
/// rotations in a fixed order of the pairs, until the off-diagonal part
/// is below `10⁻¹⁵` of the whole (at most 64 sweeps); `None` if an entry
/// is not finite or the rotations do not converge.
pub(crate) fn symmetric_eigen(a: MatRef<'_, f64>) -> Option<(Vec<f64>, Mat<f64>)> {
    let n = a.nrows();
    if a.col_iter().any(|c| c.iter().any(|x| !x.is_finite())) {
        return None;
    }
    let mut m = Mat::from_fn(n, n, |i, j| if i >= j { a[(i, j)] } else { a[(j, i)] });
    let mut v = Mat::<f64>::identity(n, n);
    let norm =
        (0..n).flat_map(|j| (0..n).map(move |i| (i, j))).map(|(i, j)| m[(i, j)] * m[(i, j)]).sum::<f64>();
    let off = |m: &Mat<f64>| -> f64 {
        (0..n)
            .flat_map(|j| (0..n).filter(move |&i| i != j).map(move |i| (i, j)))
            .map(|(i, j)| m[(i, j)] * m[(i, j)])
            .sum()
    };
    for _ in 0..64 {
        if off(&m) <= 1e-30 * norm {
            break;
        }
        for p in 0..n {
            for q in p + 1..n {
                let apq = m[(p, q)];
                if apq == 0.0 {
                    continue;
                }
                // The rotation that zeroes (p, q) (Golub and Van Loan,
                // Matrix Computations, sym.schur2).
                let tau = (m[(q, q)] - m[(p, p)]) / (2.0 * apq);
                let t = tau.signum() / (tau.abs() + (1.0 + tau * tau).sqrt());
                let c = 1.0 / (1.0 + t * t).sqrt();
                let s = t * c;
                for k in 0..n {
                    let (kp, kq) = (m[(k, p)], m[(k, q)]);
                    m[(k, p)] = c * kp - s * kq;
                    m[(k, q)] = s * kp + c * kq;
                }
                for k in 0..n {
                    let (pk, qk) = (m[(p, k)], m[(q, k)]);
                    m[(p, k)] = c * pk - s * qk;
                    m[(q, k)] = s * pk + c * qk;
                }
                for k in 0..n {
                    let (kp, kq) = (v[(k, p)], v[(k, q)]);
                    v[(k, p)] = c * kp - s * kq;
                    v[(k, q)] = s * kp + c * kq;
                }
            }
        }
    }
    if off(&m) > 1e-30 * norm {
        return None;
    }
    let mut order: Vec<usize> = (0..n).collect();
    order.sort_by(|&i, &j| m[(i, i)].total_cmp(&m[(j, j)]).then(i.cmp(&j)));
    let values = order.iter().map(|&k| m[(k, k)]).collect();
    let vectors = Mat::from_fn(n, n, |i, j| v[(i, order[j])]);
    Some((values, vectors))
}

/// A matrix as a row-major `Vec`.
pub(crate) fn to_row_major(m: MatRef<'_, f64>) -> Vec<f64> {
    let cols = m.ncols();
    let mut out = vec![0.0; m.nrows() * cols];
    for (j, col) in m.col_iter().enumerate() {
        for (o, x) in out.iter_mut().skip(j).step_by(cols.max(1)).zip(col.iter()) {
            *o = *x;
        }
    }
    out
}

/// `log Σ exp(a_i)` with the max shift; `-inf` for an empty slice or all `-inf`.
pub(crate) fn log_sum_exp(a: &[f64]) -> f64 {
    let m = a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + libm::log(a.iter().map(|x| libm::exp(x - m)).sum::<f64>())
}

#[cfg(test)]
mod tests {
    use super::*;

    use proptest::prelude::*;

    /// An `n × d` matrix of entries of mixed scales from `case`.
    fn tall(n: usize, d: usize, case: u64) -> Mat<f64> {
        let mut s = curio_proto::StreamKey::new(case, 0, 0, curio_proto::Purpose::TEST, 0).stream();
        Mat::from_fn(n, d, |_, j| {
            s.standard_normal() * (1.0 + j as f64 * 0.7) + if j % 3 == 0 { 2.0 } else { 0.0 }
        })
    }

    /// `BᵀB` summed entry by entry in order of the rows, as [`gram`]
    /// promises.
    fn gram_in_order(b: &Mat<f64>) -> Mat<f64> {
        Mat::from_fn(b.ncols(), b.ncols(), |i, j| {
            let mut s = 0.0;
            for k in 0..b.nrows() {
                s = b[(k, i.max(j))].mul_add(b[(k, i.min(j))], s);
            }
            s
        })
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(48))]

        /// The Gram matrix and the Cholesky factor are the plain
        /// algorithms' bits (a sum in order of the rows; the textbook
        /// right-looking factorisation), at every size around the kernels'
        /// blocks, and agree with faer's product and factorisation to
        /// rounding.
        #[test]
        fn the_gram_and_the_factor_are_the_plain_algorithms_bits(
            n in 1usize..150, d in 1usize..36, case in 0u64..1_000_000,
        ) {
            let b = tall(n.max(d + 1), d, case);
            let g = gram(b.as_ref());
            let plain = gram_in_order(&b);
            let product = b.transpose() * &b;
            let scale = (0..d).map(|i| product[(i, i)]).fold(0.0, f64::max);
            for i in 0..d {
                for j in 0..d {
                    prop_assert_eq!(g[(i, j)].to_bits(), plain[(i, j)].to_bits(), "gram ({}, {})", i, j);
                    prop_assert!((g[(i, j)] - product[(i, j)]).abs() <= 1e-12 * scale);
                }
            }
            let a = &g + Mat::<f64>::identity(d, d);
            let l = cholesky(a.as_ref()).unwrap();
            let textbook = cholesky_small(&a).unwrap();
            let reference = a.llt(faer::Side::Lower).unwrap();
            let reference = reference.L();
            let root = (0..d).map(|i| a[(i, i)]).fold(0.0, f64::max).sqrt();
            for i in 0..d {
                for j in 0..d {
                    prop_assert_eq!(l[(i, j)].to_bits(), textbook[(i, j)].to_bits(), "factor ({}, {})", i, j);
                    let r = if j <= i { reference[(i, j)] } else { 0.0 };
                    prop_assert!((l[(i, j)] - r).abs() <= 1e-10 * root, "({}, {}): {} against {}", i, j, l[(i, j)], r);
                }
            }
        }
    }

    #[test]
    fn the_factor_refuses_what_is_not_positive_definite() {
        for a in [
            faer::mat![[1.0, 2.0], [2.0, 1.0]],
            faer::mat![[f64::NAN, 0.0], [0.0, 1.0]],
            faer::mat![[1.0, 0.0], [f64::INFINITY, 1.0]],
            faer::mat![[0.0, 0.0], [0.0, 1.0]],
        ] {
            assert!(cholesky(a.as_ref()).is_none(), "{a:?}");
            assert!(cholesky_small(&a).is_none(), "{a:?}");
        }
        assert_eq!(cholesky(Mat::<f64>::zeros(0, 0).as_ref()).map(|l| l.nrows()), Some(0));
    }

    #[test]
    fn cholesky_solve_inverse_and_log_det() {
        let a = faer::mat![[4.0, 2.0, 0.6], [2.0, 5.0, 1.0], [0.6, 1.0, 3.0]];
        let l = cholesky(a.as_ref()).unwrap();
        let mut x = vec![1.0, -2.0, 0.5];
        cholesky_solve(l.as_ref(), &mut x);
        for i in 0..3 {
            let ax: f64 = (0..3).map(|j| a[(i, j)] * x[j]).sum();
            assert!((ax - [1.0, -2.0, 0.5][i]).abs() < 1e-13);
        }
        // det by cofactor expansion.
        let det = 4.0 * (5.0 * 3.0 - 1.0) - 2.0 * (2.0 * 3.0 - 0.6) + 0.6 * (2.0 * 1.0 - 5.0 * 0.6);
        assert!((cholesky_log_det(l.as_ref()) - f64::ln(det)).abs() < 1e-13);
        let li = lower_inverse(l.as_ref());
        let prod = &li * &l;
        for i in 0..3 {
            for j in 0..3 {
                assert!((prod[(i, j)] - f64::from(u8::from(i == j))).abs() < 1e-14);
            }
        }
        assert!(cholesky(faer::mat![[1.0, 2.0], [2.0, 1.0]].as_ref()).is_none());
        let (_, jitter) = cholesky_jittered(faer::mat![[1.0, 1.0], [1.0, 1.0]].as_ref(), 1e-12).unwrap();
        assert!(jitter > 0.0 && jitter < 1e-6);
    }

    #[test]
    fn the_jacobi_eigendecomposition_agrees_with_faer_and_rebuilds_the_matrix() {
        for (n, case) in [(1, 1u64), (2, 2), (5, 3), (13, 4), (27, 5)] {
            let b = tall(n + 3, n, case);
            // Collinear columns, as the degenerate features that need it.
            let mut b = b;
            if n > 2 {
                for k in 0..b.nrows() {
                    b[(k, n - 1)] = b[(k, 0)] - 2.0 * b[(k, 1)];
                }
            }
            let a = gram(b.as_ref());
            let (values, vectors) = symmetric_eigen(a.as_ref()).unwrap();
            let reference = a.self_adjoint_eigen(faer::Side::Lower).unwrap();
            let scale = values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            for k in 0..n {
                assert!((values[k] - reference.S()[k]).abs() <= 1e-12 * scale, "n = {n}, value {k}");
                if k > 0 {
                    assert!(values[k - 1] <= values[k]);
                }
            }
            for i in 0..n {
                for j in 0..n {
                    let rebuilt: f64 = (0..n).map(|k| vectors[(i, k)] * values[k] * vectors[(j, k)]).sum();
                    assert!((rebuilt - a[(i, j)]).abs() <= 1e-12 * scale, "n = {n}, ({i}, {j})");
                    let dot: f64 = (0..n).map(|k| vectors[(k, i)] * vectors[(k, j)]).sum();
                    assert!((dot - f64::from(u8::from(i == j))).abs() <= 1e-12, "n = {n}, ({i}, {j})");
                }
            }
        }
        assert!(symmetric_eigen(faer::mat![[f64::NAN, 0.0], [0.0, 1.0]].as_ref()).is_none());
    }

    #[test]
    fn log_sum_exp_is_stable() {
        assert!((log_sum_exp(&[1000.0, 1000.0]) - (1000.0 + f64::ln(2.0))).abs() < 1e-12);
        assert_eq!(log_sum_exp(&[]), f64::NEG_INFINITY);
    }
}
