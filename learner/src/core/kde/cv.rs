//! The bandwidth by cross-validation
//! ([`BandwidthRule::CrossValidated`](super::BandwidthRule::CrossValidated)): the
//! bandwidths are `h_j = c · h_S,j`, a multiple of the weighted Silverman rule
//! `h_S,j = σ_j (4 / ((d + 2) n_eff))^{1/(d+4)}` with `σ_j` the weighted
//! standard deviation of dimension `j` (floored at `1e-9 · max(1, |mean_j|)`)
//! and `n_eff = 1 / Σ w_i²` the effective sample size. The points are dealt
//! into `k` folds (default 5) by a permutation drawn from the passed stream;
//! the score of `c` is the weighted held-out log-likelihood
//!
//! ```text
//! Σ_f Σ_{i∈f} w_i log p_{−f}(s_i),
//! ```
//!
//! with `p_{−f}` the KDE of the points outside fold `f` (weights
//! renormalised), skipping a fold whose complement has zero weight. `c` is
//! searched on the grid `2^k`, `k = −6..=2` (1/64 to 4; the low end matters because
//! Silverman's rule over-smooths clustered contexts, which is what ActiveREPS
//! weights produce), and the best grid point is refined by 8 golden-section
//! steps on `log c` between its neighbours (a final bracket of 2 % of a
//! factor 4, 19 evaluations in all).
//!
//! Each evaluation takes an exponential per pair of points in different
//! folds (about 2.4 million at ActiveREPS' 400 contexts, most of an
//! ActiveREPS iteration), by the vectorised [`exp`](crate::core::exp)
//! in loops compiled for the processor's vector instructions, the same
//! bits on any: within 2 ulp of libm's per term, so a score differs from
//! libm's in its last bits and the chosen `c`, which depends only on which
//! of two scores is larger, changes only where two candidates tie to
//! rounding.

use curio_proto::Stream;
use faer::MatRef;

use super::{KdeError, ln};
use crate::core::exec::{Executor, map};
use crate::core::exp::{EXP_LOW, exp};
use crate::core::kernels::{LANES, vectorised};
use crate::core::linalg::log_sum_exp;
use crate::core::policy::LOG_TAU;

/// What the cross-validation found.
#[derive(Clone, Debug, PartialEq)]
pub struct KdeCv {
    /// The weighted Silverman bandwidths `h_S`.
    pub silverman: Vec<f64>,
    /// The chosen multiplier `c` (`h = c · h_S`).
    pub multiplier: f64,
    /// Weighted held-out log-likelihood at `c`.
    pub score: f64,
    /// Candidates evaluated.
    pub candidates: usize,
}

/// Weighted mean and standard deviation of every column.
fn weighted_moments(points: MatRef<'_, f64>, w: &[f64]) -> (Vec<f64>, Vec<f64>) {
    (0..points.ncols())
        .map(|j| {
            let m: f64 = (0..points.nrows()).map(|i| w[i] * points[(i, j)]).sum();
            let v: f64 = (0..points.nrows()).map(|i| w[i] * (points[(i, j)] - m).powi(2)).sum();
            (m, v.sqrt())
        })
        .unzip()
}

/// The weighted Silverman bandwidths (module docs).
#[must_use]
pub fn silverman_bandwidth(points: MatRef<'_, f64>, weights: &[f64]) -> Vec<f64> {
    let total: f64 = weights.iter().sum();
    let w: Vec<f64> = weights.iter().map(|x| x / total).collect();
    let d = points.ncols() as f64;
    let n_eff = 1.0 / w.iter().map(|x| x * x).sum::<f64>();
    let factor = libm::pow(4.0 / ((d + 2.0) * n_eff), 1.0 / (d + 4.0));
    let (mean, sd) = weighted_moments(points, &w);
    sd.iter().zip(&mean).map(|(s, m)| s.max(1e-9 * m.abs().max(1.0)) * factor).collect()
}

/// The cross-validation problem with the points reordered so that every
/// fold is a contiguous block: `fold_start[f]..fold_start[f + 1]`.
struct CvProblem {
    n: usize,
    fold_start: Vec<usize>,
    /// Weights in the fold order.
    w: Vec<f64>,
    /// `log w_k` (−∞ for 0) in the fold order.
    log_w: Vec<f64>,
    max_log_w: f64,
    /// Squared Silverman-scaled distances, `n × n` row-major, fold order.
    dist: Vec<f64>,
    /// Per point, the smallest distance to a point outside its fold.
    nearest: Vec<f64>,
    /// `log W_{−f}` per fold, `None` when the complement has no weight.
    log_train: Vec<Option<f64>>,
    log_norm_silverman: f64,
    dim: f64,
}

impl CvProblem {
    /// `log Σ_{k ∉ f} w_k exp(−½ D_ik / c²)` for point `i` of fold `f`.
    ///
    /// One pass with the shift `max log w − ½ min_k D_ik / c²`, an upper
    /// bound of every term, the terms by the vectorised [`exp`] (a term
    /// below `e^−708` counts as 0) and summed in [`LANES`] interleaved
    /// sums, the same bits at any vector width; only if that sum
    /// underflows (the nearest points have tiny weights) is the exact
    /// log-sum-exp taken.
    #[inline(always)]
    fn log_mixture(&self, i: usize, f: usize, inv_c2: f64, scratch: &mut Vec<f64>) -> f64 {
        let row = &self.dist[i * self.n..(i + 1) * self.n];
        let (lo, hi) = (self.fold_start[f], self.fold_start[f + 1]);
        let shift_d = self.nearest[i];
        let mut lanes = [0.0; LANES];
        for (dist, log_w) in [(&row[..lo], &self.log_w[..lo]), (&row[hi..], &self.log_w[hi..])] {
            let (dist, log_w) = (dist.chunks_exact(LANES), log_w.chunks_exact(LANES));
            let (dist_rest, log_w_rest) = (dist.remainder(), log_w.remainder());
            for (d, l) in dist.zip(log_w) {
                for ((acc, d), l) in lanes.iter_mut().zip(d).zip(l) {
                    *acc += term(*l - self.max_log_w - 0.5 * (d - shift_d) * inv_c2);
                }
            }
            for ((acc, d), l) in lanes.iter_mut().zip(dist_rest).zip(log_w_rest) {
                *acc += term(*l - self.max_log_w - 0.5 * (d - shift_d) * inv_c2);
            }
        }
        let sum = lanes.iter().sum::<f64>();
        if sum > 1e-280 {
            return libm::log(sum) + self.max_log_w - 0.5 * shift_d * inv_c2;
        }
        scratch.clear();
        scratch.extend((0..lo).chain(hi..self.n).map(|k| self.log_w[k] - 0.5 * row[k] * inv_c2));
        log_sum_exp(scratch)
    }

    /// The score of `c = e^log_c`: the held-out points' log-mixtures in
    /// blocks of [`POINTS_PER_TASK`] as tasks of `exec`, each compiled for
    /// the instructions of `arch` (the same bits on any), then summed in
    /// order of the points, so the score is the same bits on any executor.
    fn score(&self, log_c: f64, arch: pulp::Arch, exec: &dyn Executor) -> f64 {
        struct Block<'a> {
            problem: &'a CvProblem,
            range: std::ops::Range<usize>,
            inv_c2: f64,
        }
        impl pulp::WithSimd for Block<'_> {
            type Output = Vec<f64>;
            #[inline(always)]
            fn with_simd<S: pulp::Simd>(self, _: S) -> Vec<f64> {
                self.problem.log_mixtures(self.range, self.inv_c2)
            }
        }
        let inv_c2 = libm::exp(-2.0 * log_c);
        let blocks = self.n.div_ceil(POINTS_PER_TASK);
        let parts = map(exec, blocks, &|b| {
            let range = b * POINTS_PER_TASK..((b + 1) * POINTS_PER_TASK).min(self.n);
            vectorised(arch, Block { problem: self, range, inv_c2 })
        });
        let log_mixture = parts.concat();
        let mut total = 0.0;
        let mut held = 0.0;
        for f in 0..self.fold_start.len() - 1 {
            let Some(log_train) = self.log_train[f] else { continue };
            for i in self.fold_start[f]..self.fold_start[f + 1] {
                if self.w[i] > 0.0 {
                    total += self.w[i] * (log_mixture[i] - log_train);
                    held += self.w[i];
                }
            }
        }
        total - held * (self.dim * log_c + self.log_norm_silverman)
    }

    /// [`log_mixture`](Self::log_mixture) of each point of `range` that
    /// enters the score (a positive weight, a fold whose complement has
    /// some), 0 for the others.
    #[inline(always)]
    fn log_mixtures(&self, range: std::ops::Range<usize>, inv_c2: f64) -> Vec<f64> {
        // A plain loop, not an iterator's closure: the closure is a function
        // of its own, called from the iterator's, and where the compiler
        // does not inline those into the caller it builds the closure, and
        // the kernel inlined into it, without the caller's vector
        // instructions (1.5× slower here).
        let mut scratch = Vec::new();
        let mut out = Vec::with_capacity(range.len());
        let mut f = self.fold_start.partition_point(|&s| s <= range.start) - 1;
        for i in range {
            while i >= self.fold_start[f + 1] {
                f += 1;
            }
            let value = if self.w[i] > 0.0 && self.log_train[f].is_some() {
                self.log_mixture(i, f, inv_c2, &mut scratch)
            } else {
                0.0
            };
            out.push(value);
        }
        out
    }
}

/// `e^x` by the vectorised [`exp`], 0 below its range (`x < −708`, where
/// `e^x < 4·10⁻³⁰⁸`; the caller's sums are above `10⁻²⁸⁰` or taken again
/// exactly). A select rather than a branch, so a loop over it vectorises.
#[inline(always)]
fn term(x: f64) -> f64 {
    let e = exp(x.max(EXP_LOW));
    if x < EXP_LOW { 0.0 } else { e }
}

/// The fold of every point: a Fisher–Yates permutation drawn from the
/// stream deals position `p` to fold `p mod k`.
fn fold_assignment(n: usize, folds: usize, stream: &mut Stream) -> Vec<usize> {
    let mut order: Vec<usize> = (0..n).collect();
    for p in (1..n).rev() {
        let q = stream.below(p as u64 + 1) as usize;
        order.swap(p, q);
    }
    let mut fold = vec![0; n];
    for (p, &i) in order.iter().enumerate() {
        fold[i] = p % folds;
    }
    fold
}

/// The cross-validation problem of `points` with weights `w` in `folds`
/// folds dealt by `stream`, and the Silverman bandwidths it scales by.
fn cv_problem(
    points: MatRef<'_, f64>,
    w: &[f64],
    folds: usize,
    stream: &mut Stream,
    arch: pulp::Arch,
    exec: &dyn Executor,
) -> Result<(CvProblem, Vec<f64>), KdeError> {
    let (n, d) = (points.nrows(), points.ncols());
    if folds < 2 || n < folds {
        return Err(KdeError::TooFewForCv { points: n, folds });
    }
    let silverman = silverman_bandwidth(points, w);
    let fold = fold_assignment(n, folds, stream);
    // The problem stores the points fold by fold.
    let mut sorted = Vec::with_capacity(n);
    let mut fold_start = vec![0];
    for f in 0..folds {
        sorted.extend((0..n).filter(|&i| fold[i] == f));
        fold_start.push(sorted.len());
    }
    // The points in the fold order, a dimension's values side by side.
    let by_dim: Vec<f64> = (0..d).flat_map(|j| sorted.iter().map(move |&i| points[(i, j)])).collect();
    let mut dist = vec![0.0; n * n];
    let mut nearest = vec![0.0; n];
    // Rows in blocks, a task of `exec` each: every row in full, so that a
    // row's entries are written side by side (`((x_a − x_b)/h)²` is
    // `((x_b − x_a)/h)²` to the bit, so the matrix is symmetric as before).
    let fold_start_ref = &fold_start[..];
    let (by_dim_ref, silverman_ref) = (&by_dim[..], &silverman[..]);
    let tasks: Vec<Box<dyn FnOnce() + Send + '_>> = dist
        .chunks_mut(ROWS_PER_TASK * n)
        .zip(nearest.chunks_mut(ROWS_PER_TASK))
        .enumerate()
        .map(|(t, (rows, nearest))| {
            Box::new(move || {
                let first = t * ROWS_PER_TASK;
                vectorised(
                    arch,
                    DistanceRows {
                        by_dim: by_dim_ref,
                        h: silverman_ref,
                        fold_start: fold_start_ref,
                        first,
                        rows,
                        nearest,
                    },
                );
            }) as Box<dyn FnOnce() + Send + '_>
        })
        .collect();
    exec.run(tasks);
    let ws: Vec<f64> = sorted.iter().map(|&i| w[i]).collect();
    let log_train = (0..folds)
        .map(|f| {
            let t: f64 = (0..fold_start[f]).chain(fold_start[f + 1]..n).map(|k| ws[k]).sum();
            (t > 0.0).then(|| libm::log(t))
        })
        .collect();
    let log_w: Vec<f64> = ws.iter().map(|x| ln(*x)).collect();
    let problem = CvProblem {
        n,
        max_log_w: log_w.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        fold_start,
        w: ws,
        log_w,
        dist,
        nearest,
        log_train,
        log_norm_silverman: silverman.iter().map(|h| libm::log(*h)).sum::<f64>() + 0.5 * d as f64 * LOG_TAU,
        dim: d as f64,
    };
    Ok((problem, silverman))
}

/// Held-out points per task of a score: about 20 000 exponentials each at
/// 400 points in 5 folds.
const POINTS_PER_TASK: usize = 64;

/// Rows of the distances per task of [`cv_problem`].
const ROWS_PER_TASK: usize = 64;

/// Rows `first..` of the squared Silverman-scaled distances (`rows`, `n`
/// entries each) and each row's smallest distance to a point outside its
/// fold (`nearest`): `D_ab = Σ_j ((x_aj − x_bj) / h_j)²` summed in order of
/// `j`, the points `by_dim` (a dimension's `n` values side by side).
struct DistanceRows<'a> {
    by_dim: &'a [f64],
    h: &'a [f64],
    fold_start: &'a [usize],
    first: usize,
    rows: &'a mut [f64],
    nearest: &'a mut [f64],
}

impl pulp::WithSimd for DistanceRows<'_> {
    type Output = ();
    #[inline(always)]
    fn with_simd<S: pulp::Simd>(self, _: S) {
        let Self { by_dim, h, fold_start, first, rows, nearest } = self;
        // At least one dimension and two points (`check_points`, the folds).
        let n = by_dim.len() / h.len();
        for (r, (row, near)) in rows.chunks_exact_mut(n).zip(nearest.iter_mut()).enumerate() {
            let a = first + r;
            // From zero: `0 + t²` is `t²` to the bit.
            row.fill(0.0);
            for (values, &h) in by_dim.chunks_exact(n).zip(h) {
                let x = values[a];
                for (q, &y) in row.iter_mut().zip(values) {
                    let t = (x - y) / h;
                    *q += t * t;
                }
            }
            let f = fold_start.partition_point(|&s| s <= a) - 1;
            let (lo, hi) = (fold_start[f], fold_start[f + 1]);
            *near = row[..lo].iter().chain(&row[hi..]).copied().fold(f64::INFINITY, f64::min);
        }
    }
}

pub(super) fn cross_validate(
    points: MatRef<'_, f64>,
    w: &[f64],
    folds: usize,
    stream: &mut Stream,
    exec: &dyn Executor,
) -> Result<KdeCv, KdeError> {
    let arch = pulp::Arch::new();
    let (problem, silverman) = cv_problem(points, w, folds, stream, arch, exec)?;
    let ln2 = std::f64::consts::LN_2;
    let grid: Vec<f64> = (-6..=2).map(|k| f64::from(k) * ln2).collect();
    let scores: Vec<f64> = grid.iter().map(|&g| problem.score(g, arch, exec)).collect();
    let mut candidates = grid.len();
    let mut best = 0;
    for (k, s) in scores.iter().enumerate() {
        if *s > scores[best] {
            best = k;
        }
    }
    // Golden section between the neighbours of the best grid point.
    let (mut a, mut b) = (grid[best.saturating_sub(1)], grid[(best + 1).min(grid.len() - 1)]);
    let (mut best_x, mut best_s) = (grid[best], scores[best]);
    let ratio = 0.5 * (5f64.sqrt() - 1.0);
    let mut x1 = b - ratio * (b - a);
    let mut x2 = a + ratio * (b - a);
    let (mut s1, mut s2) = (problem.score(x1, arch, exec), problem.score(x2, arch, exec));
    candidates += 2;
    for _ in 0..GOLDEN_STEPS {
        if s1 >= s2 {
            b = x2;
            x2 = x1;
            s2 = s1;
            x1 = b - ratio * (b - a);
            s1 = problem.score(x1, arch, exec);
        } else {
            a = x1;
            x1 = x2;
            s1 = s2;
            x2 = a + ratio * (b - a);
            s2 = problem.score(x2, arch, exec);
        }
        candidates += 1;
    }
    for (x, s) in [(x1, s1), (x2, s2)] {
        if s > best_s {
            best_x = x;
            best_s = s;
        }
    }
    Ok(KdeCv { silverman, multiplier: libm::exp(best_x), score: best_s, candidates })
}

/// Golden-section steps of the bandwidth refinement.
const GOLDEN_STEPS: usize = 8;

#[cfg(test)]
mod tests {
    use faer::Mat;

    use super::super::tests::stream;
    use super::super::{BandwidthRule, Kde};
    use super::*;
    use crate::core::exec::Sequential;

    /// For N(0, 1) samples Silverman's rule is close to optimal, so the
    /// cross-validated bandwidth lands within a factor of 2 of it.
    #[test]
    fn cv_bandwidth_is_near_silverman_for_normal_data() {
        let mut s = stream(2);
        let pts = Mat::from_fn(400, 1, |_, _| s.standard_normal());
        let w = vec![1.0; 400];
        let fit = Kde::fit(pts.as_ref(), &w, &BandwidthRule::cross_validated(), &mut stream(3)).unwrap();
        let cv = fit.cv.unwrap();
        let h = fit.kde.bandwidth()[0];
        let silverman =
            1.06 * pts.col(0).iter().map(|x| x * x).sum::<f64>().sqrt() / 20.0 * 400f64.powf(-0.2);
        assert!((cv.silverman[0] / silverman - 1.0).abs() < 0.02, "{} vs {silverman}", cv.silverman[0]);
        assert!(h > 0.5 * silverman && h < 2.0 * silverman, "h = {h}, Silverman {silverman}");
        assert_eq!(cv.candidates, 9 + 2 + GOLDEN_STEPS);
        // Same stream → same folds → same bandwidth.
        let again = Kde::fit(pts.as_ref(), &w, &BandwidthRule::cross_validated(), &mut stream(3)).unwrap();
        assert_eq!(again.kde.bandwidth(), fit.kde.bandwidth());
    }

    /// The score the search maximises is the weighted held-out
    /// log-likelihood, here recomputed fold by fold through `Kde::new` and
    /// `log_density` on the same folds.
    #[test]
    fn cv_score_is_the_held_out_log_likelihood() {
        let mut s = stream(9);
        let pts =
            Mat::from_fn(60, 2, |_, j| if j == 0 { s.uniform_in(0.0, 3.0) } else { s.standard_normal() });
        let w: Vec<f64> = (0..60).map(|i| if i % 7 == 0 { 0.0 } else { s.uniform() }).collect();
        let total: f64 = w.iter().sum();
        let fit =
            Kde::fit(pts.as_ref(), &w, &BandwidthRule::CrossValidated { folds: 4 }, &mut stream(10)).unwrap();
        let cv = fit.cv.unwrap();
        let fold = fold_assignment(60, 4, &mut stream(10));
        let mut naive = 0.0;
        for f in 0..4 {
            let train: Vec<usize> = (0..60).filter(|&i| fold[i] != f).collect();
            let tp = Mat::from_fn(train.len(), 2, |r, j| pts[(train[r], j)]);
            let tw: Vec<f64> = train.iter().map(|&i| w[i]).collect();
            let kde = Kde::new(tp.as_ref(), &tw, fit.kde.bandwidth()).unwrap();
            for i in (0..60).filter(|&i| fold[i] == f && w[i] > 0.0) {
                naive += w[i] / total * kde.log_density(&[pts[(i, 0)], pts[(i, 1)]]).unwrap();
            }
        }
        assert!((naive - cv.score).abs() < 1e-10 * naive.abs(), "{naive} vs {}", cv.score);
    }

    /// The score is the same bits with any vector instructions, and
    /// within rounding of the held-out log-likelihood summed by libm's
    /// `exp` one term at a time: on clustered points, some of weight 0,
    /// at multipliers from 1/256 (where most terms underflow, and for
    /// points whose neighbours have tiny weights the whole sum does) to 8.
    #[test]
    fn the_score_is_the_same_bits_on_any_instructions_and_the_plain_sum_to_rounding() {
        let mut s = stream(21);
        let pts = Mat::from_fn(150, 2, |i, j| {
            let centre = if i % 3 == 0 { 4.0 * j as f64 } else { 0.0 };
            centre + 0.05 * s.standard_normal()
        });
        let w: Vec<f64> = (0..150)
            .map(|i| {
                if i % 11 == 0 {
                    0.0
                } else if i % 3 == 0 {
                    1e-300
                } else {
                    s.uniform()
                }
            })
            .collect();
        let (problem, _) =
            cv_problem(pts.as_ref(), &w, 5, &mut stream(22), pulp::Arch::new(), &Sequential).unwrap();
        let plain = |log_c: f64| {
            let inv_c2 = libm::exp(-2.0 * log_c);
            let (mut total, mut held) = (0.0, 0.0);
            for f in 0..problem.fold_start.len() - 1 {
                let Some(log_train) = problem.log_train[f] else { continue };
                let (lo, hi) = (problem.fold_start[f], problem.fold_start[f + 1]);
                for i in (lo..hi).filter(|&i| problem.w[i] > 0.0) {
                    let row = &problem.dist[i * problem.n..(i + 1) * problem.n];
                    let terms: Vec<f64> = (0..lo)
                        .chain(hi..problem.n)
                        .map(|k| problem.log_w[k] - 0.5 * row[k] * inv_c2)
                        .collect();
                    total += problem.w[i] * (log_sum_exp(&terms) - log_train);
                    held += problem.w[i];
                }
            }
            total - held * (problem.dim * log_c + problem.log_norm_silverman)
        };
        for k in -8..=3 {
            let log_c = f64::from(k) * std::f64::consts::LN_2;
            let scalar = problem.score(log_c, pulp::Arch::Scalar, &Sequential);
            if let Some(v3) = pulp::x86::V3::try_new() {
                let avx2 = problem.score(log_c, pulp::Arch::V3(v3), &Sequential);
                assert_eq!(avx2.to_bits(), scalar.to_bits(), "AVX2, c = 2^{k}");
            }
            if let Some(v4) = pulp::x86::V4::try_new() {
                let avx512 = problem.score(log_c, pulp::Arch::V4(v4), &Sequential);
                assert_eq!(avx512.to_bits(), scalar.to_bits(), "AVX-512, c = 2^{k}");
            }
            for threads in [2, 3] {
                let pool = crate::run::threads::Threads::new(threads);
                let got = problem.score(log_c, pulp::Arch::new(), &pool);
                assert_eq!(got.to_bits(), scalar.to_bits(), "{threads} threads, c = 2^{k}");
            }
            let reference = plain(log_c);
            assert!(
                (scalar - reference).abs() <= 1e-12 * reference.abs(),
                "c = 2^{k}: {scalar} against {reference}"
            );
        }
    }

    /// Two well-separated narrow clusters: Silverman's rule over-smooths
    /// (it sees one wide blob) and CV picks a much smaller bandwidth.
    #[test]
    fn cv_bandwidth_shrinks_for_clustered_data() {
        let mut s = stream(4);
        let pts =
            Mat::from_fn(200, 1, |i, _| if i % 2 == 0 { -5.0 } else { 5.0 } + 0.1 * s.standard_normal());
        let w: Vec<f64> = (0..200).map(|_| 0.5 + s.uniform()).collect();
        let fit =
            Kde::fit(pts.as_ref(), &w, &BandwidthRule::CrossValidated { folds: 5 }, &mut stream(5)).unwrap();
        let cv = fit.cv.unwrap();
        assert!(cv.multiplier < 0.1, "multiplier {}", cv.multiplier);
        // Below the within-cluster spread of 0.1 (Silverman's rule within
        // one cluster of 100 points would give 0.042).
        let h = fit.kde.bandwidth()[0];
        assert!(h > 0.02 && h < 0.08, "h = {h}");
    }

    /// The distances' rows, in tasks and compiled for the processor's
    /// vector instructions, are the bits of the plain pairwise loop (each
    /// pair once, `Σ_j ((x_ij − x_kj)/h_j)²` in order of `j`), and so is
    /// each row's nearest point outside its fold, on any executor.
    #[test]
    fn the_distance_rows_are_the_pairwise_loops_bits() {
        for (case, &(n, d, folds)) in [(7usize, 1usize, 2usize), (130, 2, 5), (301, 3, 4)].iter().enumerate()
        {
            let mut s = stream(40 + case as u64);
            let pts =
                Mat::from_fn(
                    n,
                    d,
                    |i, j| if i % 9 == 4 { 0.5 } else { s.standard_normal() * (1.0 + j as f64) },
                );
            let w: Vec<f64> = (0..n).map(|_| s.uniform()).collect();
            let fold = fold_assignment(n, folds, &mut stream(50 + case as u64));
            let h = silverman_bandwidth(pts.as_ref(), &w);
            let mut sorted = Vec::new();
            let mut fold_start = vec![0];
            for f in 0..folds {
                sorted.extend((0..n).filter(|&i| fold[i] == f));
                fold_start.push(sorted.len());
            }
            let mut dist = vec![0.0; n * n];
            for a in 0..n {
                for b in 0..a {
                    let (i, k) = (sorted[a], sorted[b]);
                    let q: f64 = (0..d).map(|j| ((pts[(i, j)] - pts[(k, j)]) / h[j]).powi(2)).sum();
                    dist[a * n + b] = q;
                    dist[b * n + a] = q;
                }
            }
            let nearest: Vec<f64> = (0..n)
                .map(|a| {
                    let f = fold_start.partition_point(|&s| s <= a) - 1;
                    let (lo, hi) = (fold_start[f], fold_start[f + 1]);
                    (0..lo).chain(hi..n).map(|b| dist[a * n + b]).fold(f64::INFINITY, f64::min)
                })
                .collect();
            let bits = |v: &[f64]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let threads = crate::run::threads::Threads::new(2);
            let execs: [&dyn Executor; 2] = [&Sequential, &threads];
            for arch in [pulp::Arch::Scalar, pulp::Arch::new()] {
                for exec in execs {
                    let (problem, _) =
                        cv_problem(pts.as_ref(), &w, folds, &mut stream(50 + case as u64), arch, exec)
                            .unwrap();
                    assert_eq!(bits(&problem.dist), bits(&dist), "case {case}: distances");
                    assert_eq!(bits(&problem.nearest), bits(&nearest), "case {case}: nearest");
                }
            }
        }
    }
}
