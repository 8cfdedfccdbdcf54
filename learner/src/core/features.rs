//! Context features for the REPS constraint and the policy mean.
//!
//! The maps themselves ([`FeatureMap`]: linear with bias, moment matching
//! `(s, s²)` with bias, RBF grid with bias) live in `curio-proto`, because the
//! worker evaluates the same map for the mean of a linear-Gaussian policy;
//! this module turns a batch of contexts into the `N × d` matrix the solvers
//! and regressions take.

use faer::{Mat, MatRef};

pub use curio_proto::features::{FeatureError, FeatureMap};

/// `Φ` with row `i` equal to `φ(s_i)` for the contexts in the rows of
/// `contexts` (`N × d_s`).
///
/// # Errors
/// [`FeatureError`] if the map does not fit the context dimension.
pub fn feature_matrix(map: &FeatureMap, contexts: MatRef<'_, f64>) -> Result<Mat<f64>, FeatureError> {
    let (n, ds) = (contexts.nrows(), contexts.ncols());
    map.validate(ds)?;
    let nf = map.n_features(ds);
    let mut phi = Mat::zeros(n, nf);
    let mut s = vec![0.0; ds];
    let mut row = vec![0.0; nf];
    for i in 0..n {
        for (j, x) in s.iter_mut().enumerate() {
            *x = contexts[(i, j)];
        }
        map.eval_into(&s, &mut row)?;
        for (j, v) in row.iter().enumerate() {
            phi[(i, j)] = *v;
        }
    }
    Ok(phi)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rows_are_feature_vectors() {
        let contexts = faer::mat![[1.0, 2.0], [-1.0, 0.5]];
        let phi = feature_matrix(&FeatureMap::Quadratic, contexts.as_ref()).unwrap();
        assert_eq!(phi.ncols(), 5);
        assert_eq!(
            (phi[(1, 0)], phi[(1, 1)], phi[(1, 2)], phi[(1, 3)], phi[(1, 4)]),
            (1.0, -1.0, 0.5, 1.0, 0.25)
        );
        let rbf = FeatureMap::rbf_grid(&[0.0], &[1.0], &[3], 1.0).unwrap();
        assert!(feature_matrix(&rbf, contexts.as_ref()).is_err());
    }
}
