//! Small dense linear algebra on faer shared by the estimators.
//!
//! Everything runs with [`Par::Seq`]: a fixed reduction order is part of the
//! determinism contract (the same inputs give the same bits on any machine
//! with the same build, whatever the number of cores).

use faer::prelude::*;
use faer::{Accum, Par, Side};

/// `BᵀB` for a tall `B` (`n × d`), as a new `d × d` matrix. Only the lower
/// triangle is computed; the upper one is mirrored from it.
pub(crate) fn gram(b: MatRef<'_, f64>) -> Mat<f64> {
    use faer::linalg::matmul::triangular::{BlockStructure, matmul as tri_matmul};
    let d = b.ncols();
    let mut out = Mat::<f64>::zeros(d, d);
    tri_matmul(
        &mut out,
        BlockStructure::TriangularLower,
        Accum::Replace,
        b.transpose(),
        BlockStructure::Rectangular,
        b,
        BlockStructure::Rectangular,
        1.0,
        Par::Seq,
    );
    for j in 0..d {
        for i in 0..j {
            out[(i, j)] = out[(j, i)];
        }
    }
    out
}

/// The lower Cholesky factor of a symmetric positive definite matrix, or
/// `None` if the matrix is not (numerically) positive definite.
pub(crate) fn cholesky(a: MatRef<'_, f64>) -> Option<Mat<f64>> {
    let llt = a.llt(Side::Lower).ok()?;
    let l = llt.L();
    let l = Mat::from_fn(a.nrows(), a.nrows(), |i, j| if j <= i { l[(i, j)] } else { 0.0 });
    if l.col_iter().any(|c| c.iter().any(|x| !x.is_finite())) {
        return None;
    }
    Some(l)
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
                *x -= factor * y;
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

/// A matrix as a row-major `Vec`.
pub(crate) fn to_row_major(m: MatRef<'_, f64>) -> Vec<f64> {
    let mut out = Vec::with_capacity(m.nrows() * m.ncols());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            out.push(m[(i, j)]);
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

    #[test]
    fn the_small_cholesky_agrees_with_faer_and_refuses_what_it_refuses() {
        let n = 27;
        let b =
            Mat::from_fn(n, n, |i, j| ((i * 7 + j * 13) % 11) as f64 - 5.0 + if i == j { 3.0 } else { 0.0 });
        let a = &b * b.transpose() + Mat::<f64>::identity(n, n);
        let (l, reference) = (cholesky_small(&a).unwrap(), cholesky(a.as_ref()).unwrap());
        let scale = (0..n).map(|i| a[(i, i)]).fold(0.0, f64::max).sqrt();
        for i in 0..n {
            for j in 0..n {
                assert!((l[(i, j)] - reference[(i, j)]).abs() <= 1e-12 * scale, "({i}, {j})");
            }
        }
        assert!(cholesky_small(&faer::mat![[1.0, 2.0], [2.0, 1.0]]).is_none());
        assert!(cholesky_small(&faer::mat![[f64::NAN, 0.0], [0.0, 1.0]]).is_none());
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
    fn log_sum_exp_is_stable() {
        assert!((log_sum_exp(&[1000.0, 1000.0]) - (1000.0 + f64::ln(2.0))).abs() < 1e-12);
        assert_eq!(log_sum_exp(&[]), f64::NEG_INFINITY);
    }
}
