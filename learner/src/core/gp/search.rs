//! The hyperparameter search of the GP ([`GpParams::fit`]): leave-one-out
//! cross-validation on a grid, then a pattern search.
//!
//! Write `K_y = σ_f² (C + r I)` with `C` the unit-variance kernel matrix and `r = σ_n²/σ_f²`. For fixed `(ℓ, r)` the LOO
//! residuals `y_i − μ_i` do not depend on `σ_f²` and every `σ_i²` is
//! proportional to it, so the best `σ_f²` is closed form:
//! `σ_f² = (1/n) Σ_i α̃_i² / [(C + rI)⁻¹]_ii` with `α̃ = (C + rI)⁻¹ (y − m)`.
//! What remains is searched on a deterministic grid relative to the data
//! scale, `ℓ_j = c · sd_j` (the population standard deviation of input
//! dimension `j`, or 1 where it is 0) with
//! `c ∈ {10^(−1 + k/4) : k = 0..=8}` (0.1 to 10) and
//! `r ∈ {1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1, 10}` (63 candidates), then
//! optionally refined by a coordinate pattern search in `(log c_j, log r)`
//! from the best grid point: steps of `ln 10 / 8` in `c` and `ln 10 / 2` in
//! `r`, halved after a sweep without improvement, three halvings and 40
//! evaluations at most, `c ∈ [0.05, 20]`, `r ∈ [1e-6, 100]`. With
//! per-dimension length scales the grid uses one `c` for all dimensions and
//! the refinement moves each `c_j` on its own (per-dimension scales need the
//! refinement; without it they stay equal multiples of `sd_j`). `σ_f²` is floored at `1e-12` times
//! the target variance (or `max(m², 1)` when the targets are constant), so
//! that constant targets give a constant GP rather than a zero variance.
//! The grid's candidates do not depend on each other: they are tasks of an
//! [`Executor`] ([`GpParams::fit_with`]), the best picked in grid order
//! afterwards, so the fit is the same bits on any.

use faer::MatRef;

use super::{
    Gp, GpError, GpHyperparameters, check_data, factor_solve, inverse_diagonal, kernel_cholesky,
    pair_differences, sample_mean,
};
use crate::core::exec::{Executor, Sequential, map};
use crate::core::policy::LOG_TAU;

/// Whether the length scale is shared (as a multiple of each dimension's
/// standard deviation) or chosen per dimension.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LengthScales {
    /// One multiplier `c` for all dimensions: `ℓ_j = c · sd_j`.
    #[default]
    Shared,
    /// A multiplier per dimension (found by the refinement).
    PerDimension,
}

/// Settings of the LOO-CV hyperparameter search; see the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct GpParams {
    length_scales: LengthScales,
    refine: bool,
}

impl Default for GpParams {
    fn default() -> Self {
        Self::new()
    }
}

/// A GP with cross-validated hyperparameters.
#[derive(Clone, Debug, PartialEq)]
pub struct GpFit {
    /// The GP fitted with the chosen hyperparameters.
    pub gp: Gp,
    /// Its LOO log predictive probability (the search objective).
    pub loo_log_predictive: f64,
    /// Hyperparameter candidates evaluated.
    pub candidates: usize,
}

/// `log 10`.
const LN_10: f64 = std::f64::consts::LN_10;

/// Ratio grid `r = σ_n² / σ_f²` of the search.
const NOISE_RATIOS: [f64; 7] = [1e-6, 1e-4, 1e-3, 1e-2, 1e-1, 1.0, 10.0];

/// Range of the length-scale multipliers `c` in the refinement.
const C_BOUNDS: (f64, f64) = (0.05, 20.0);

/// Range of the noise ratio `r` in the refinement: no less than the grid's
/// smallest, which keeps `C + rI` well conditioned.
const R_BOUNDS: (f64, f64) = (1e-6, 100.0);

/// Evaluations the refinement may add to the grid's 63.
const MAX_REFINE_EVALUATIONS: usize = 40;

/// Scored candidate: log multipliers, log ratio, score, `σ_f²`.
#[derive(Clone, Debug)]
struct Candidate {
    log_c: Vec<f64>,
    log_r: f64,
    score: f64,
    signal_variance: f64,
}

struct Search {
    n: usize,
    diffs: Vec<Vec<f64>>,
    centred: Vec<f64>,
    scale: Vec<f64>,
    floor: f64,
    evaluations: usize,
}

impl Search {
    /// LOO log predictive at `(c, r)` with the best `σ_f²`; `-inf` when the
    /// kernel matrix is not positive definite.
    fn score(&mut self, log_c: &[f64], log_r: f64) -> Candidate {
        self.evaluations += 1;
        self.score_uncounted(log_c, log_r)
    }

    /// [`score`](Self::score) without counting the evaluation.
    fn score_uncounted(&self, log_c: &[f64], log_r: f64) -> Candidate {
        let d = self.scale.len();
        let inv_l2: Vec<f64> = (0..d)
            .map(|j| {
                let l = self.scale[j] * libm::exp(log_c[if log_c.len() == 1 { 0 } else { j }]);
                1.0 / (l * l)
            })
            .collect();
        let r = libm::exp(log_r);
        let mut out =
            Candidate { log_c: log_c.to_vec(), log_r, score: f64::NEG_INFINITY, signal_variance: 0.0 };
        let Some(l) = kernel_cholesky(self.n, &self.diffs, &inv_l2, 1.0, r) else { return out };
        let mut alpha = self.centred.clone();
        factor_solve(&l, self.n, &mut alpha);
        let diag = inverse_diagonal(&l, self.n);
        let n = diag.len() as f64;
        let sf2 = (alpha.iter().zip(&diag).map(|(a, d)| a * a / d).sum::<f64>() / n).max(self.floor);
        // σ_i² = sf2 / d_i, e_i = α_i / d_i, so e_i²/σ_i² = α_i² / (sf2 d_i).
        let score: f64 = alpha
            .iter()
            .zip(&diag)
            .map(|(a, d)| 0.5 * libm::log(d / sf2) - a * a / (2.0 * sf2 * d) - 0.5 * LOG_TAU)
            .sum();
        if score.is_finite() {
            out.score = score;
            out.signal_variance = sf2;
        }
        out
    }
}

impl GpParams {
    /// Shared length scale with refinement.
    #[must_use]
    pub fn new() -> Self {
        Self { length_scales: LengthScales::Shared, refine: true }
    }

    /// Shared or per-dimension length scales.
    #[must_use]
    pub fn length_scales(mut self, mode: LengthScales) -> Self {
        self.length_scales = mode;
        self
    }

    /// Whether to refine the best grid point by pattern search.
    #[must_use]
    pub fn refine(mut self, refine: bool) -> Self {
        self.refine = refine;
        self
    }

    /// Chooses hyperparameters by LOO cross-validation (module docs) and
    /// fits the GP with them.
    ///
    /// # Errors
    /// Empty, mismatched or non-finite data; [`GpError::NotPositiveDefinite`]
    /// if no candidate gives a positive definite kernel matrix.
    pub fn fit(&self, inputs: MatRef<'_, f64>, targets: &[f64]) -> Result<GpFit, GpError> {
        self.fit_with(inputs, targets, &Sequential)
    }

    /// [`fit`](Self::fit) with the grid's candidates run as tasks of `exec`:
    /// the same bits whatever `exec` is.
    ///
    /// # Errors
    /// As [`fit`](Self::fit).
    pub fn fit_with(
        &self,
        inputs: MatRef<'_, f64>,
        targets: &[f64],
        exec: &dyn Executor,
    ) -> Result<GpFit, GpError> {
        check_data(inputs, targets)?;
        let (n, d) = (inputs.nrows(), inputs.ncols());
        let scale: Vec<f64> = (0..d)
            .map(|j| {
                let col: Vec<f64> = inputs.col(j).iter().copied().collect();
                let m = sample_mean(&col);
                let sd = (col.iter().map(|x| (x - m).powi(2)).sum::<f64>() / n as f64).sqrt();
                if sd > 0.0 { sd } else { 1.0 }
            })
            .collect();
        let mean = sample_mean(targets);
        let centred: Vec<f64> = targets.iter().map(|y| y - mean).collect();
        let var_y = centred.iter().map(|e| e * e).sum::<f64>() / n as f64;
        let floor = 1e-12 * if var_y > 0.0 { var_y } else { (mean * mean).max(1.0) };
        let mut search = Search {
            n,
            diffs: pair_differences(inputs),
            centred,
            scale: scale.clone(),
            floor,
            evaluations: 0,
        };

        // The grid, `c` outer and `r` inner: the first of equal scores in
        // that order wins.
        let ratios = NOISE_RATIOS.len();
        let grid = map(exec, 9 * ratios, &|at| {
            let log_c = (-1.0 + (at / ratios) as f64 / 4.0) * LN_10;
            search.score_uncounted(&[log_c], libm::log(NOISE_RATIOS[at % ratios]))
        });
        search.evaluations += grid.len();
        let mut best: Option<Candidate> = None;
        for cand in grid {
            if best.as_ref().is_none_or(|b| cand.score > b.score) {
                best = Some(cand);
            }
        }
        let mut best = best.filter(|b| b.score.is_finite()).ok_or(GpError::NotPositiveDefinite)?;
        if self.refine {
            if self.length_scales == LengthScales::PerDimension && d > 1 {
                best.log_c = vec![best.log_c[0]; d];
            }
            best = refine(&mut search, best);
        }
        let log_c = if best.log_c.len() == 1 { vec![best.log_c[0]; d] } else { best.log_c.clone() };
        let sf2 = best.signal_variance;
        let hyper = GpHyperparameters {
            length_scales: (0..d).map(|j| scale[j] * libm::exp(log_c[j])).collect(),
            signal_variance: sf2,
            noise_variance: sf2 * libm::exp(best.log_r),
        };
        let gp = Gp::fit(inputs, targets, &hyper)?;
        let loo_log_predictive = gp.loo().log_predictive;
        Ok(GpFit { gp, loo_log_predictive, candidates: search.evaluations })
    }
}

/// Coordinate pattern search in `(log c_1.., log r)` (module docs).
fn refine(search: &mut Search, start: Candidate) -> Candidate {
    let c_range = (libm::log(C_BOUNDS.0), libm::log(C_BOUNDS.1));
    let r_range = (libm::log(R_BOUNDS.0), libm::log(R_BOUNDS.1));
    let budget = search.evaluations + MAX_REFINE_EVALUATIONS;
    let mut best = start;
    let n_c = best.log_c.len();
    let mut step_c = LN_10 / 8.0;
    let mut step_r = LN_10 / 2.0;
    let mut halvings = 0;
    while halvings <= 3 && search.evaluations < budget {
        let mut improved = false;
        for coord in 0..=n_c {
            for sign in [1.0, -1.0] {
                let mut log_c = best.log_c.clone();
                let mut log_r = best.log_r;
                if coord < n_c {
                    log_c[coord] = (log_c[coord] + sign * step_c).clamp(c_range.0, c_range.1);
                } else {
                    log_r = (log_r + sign * step_r).clamp(r_range.0, r_range.1);
                }
                if (log_c == best.log_c && log_r == best.log_r) || search.evaluations >= budget {
                    continue;
                }
                let cand = search.score(&log_c, log_r);
                if cand.score > best.score {
                    best = cand;
                    improved = true;
                    break;
                }
            }
        }
        if !improved {
            step_c *= 0.5;
            step_r *= 0.5;
            halvings += 1;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use faer::Mat;

    use super::super::tests::{data_2d, stream};
    use super::*;

    #[test]
    fn cv_picks_a_length_scale_that_follows_the_function() {
        // 30 inputs on [0, 3]; sin(x) varies slowly, sin(6x) quickly.
        let mut s = stream(3);
        let xs: Vec<f64> = (0..30).map(|_| s.uniform_in(0.0, 3.0)).collect();
        let x = Mat::from_fn(30, 1, |i, _| xs[i]);
        let fit = |f: &dyn Fn(f64) -> f64| {
            let y: Vec<f64> = xs.iter().map(|&v| f(v)).collect();
            GpParams::new().fit(x.as_ref(), &y).unwrap()
        };
        let slow = fit(&|v| libm::sin(v));
        let fast = fit(&|v| libm::sin(6.0 * v));
        let (l_slow, l_fast) =
            (slow.gp.hyperparameters().length_scales[0], fast.gp.hyperparameters().length_scales[0]);
        // A sine of angular frequency ω is well modelled with ℓ ≈ 1/ω to 2/ω.
        assert!((0.1..0.5).contains(&l_fast), "fast length scale {l_fast}");
        assert!(l_slow > 3.0 * l_fast, "slow {l_slow} vs fast {l_fast}");
        // And it interpolates: max error on a fine grid inside the data.
        let lo = xs.iter().copied().fold(f64::INFINITY, f64::min);
        let hi = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        for k in 0..=100 {
            let v = lo + (hi - lo) * f64::from(k) / 100.0;
            let e = (slow.gp.predict_mean(&[v]).unwrap() - libm::sin(v)).abs();
            assert!(e < 1e-2, "slow error {e} at {v}");
        }
        assert!((slow.loo_log_predictive - slow.gp.loo().log_predictive).abs() < 1e-9);
    }

    #[test]
    fn search_beats_every_grid_point_and_per_dimension_scales_separate() {
        // y depends on x₀ only: the per-dimension length scale of x₁ grows.
        let mut s = stream(4);
        let x = Mat::from_fn(40, 2, |_, _| s.uniform_in(-1.0, 1.0));
        let y: Vec<f64> = (0..40).map(|i| libm::sin(3.0 * x[(i, 0)])).collect();
        let shared = GpParams::new().fit(x.as_ref(), &y).unwrap();
        let per = GpParams::new().length_scales(LengthScales::PerDimension).fit(x.as_ref(), &y).unwrap();
        assert!(per.loo_log_predictive >= shared.loo_log_predictive - 1e-9);
        let l = &per.gp.hyperparameters().length_scales;
        assert!(l[1] > 3.0 * l[0], "{l:?}");
        let coarse = GpParams::new().refine(false).fit(x.as_ref(), &y).unwrap();
        assert_eq!(coarse.candidates, 63);
        assert!(shared.loo_log_predictive >= coarse.loo_log_predictive);
    }

    #[test]
    fn constant_targets_give_a_constant_gp() {
        let (x, _) = data_2d(20, 5);
        let y = vec![-2.5; 20];
        let fit = GpParams::new().fit(x.as_ref(), &y).unwrap();
        for q in [[0.5, 0.5], [2.0, -2.0], [10.0, 10.0]] {
            assert!((fit.gp.predict_mean(&q).unwrap() + 2.5).abs() < 1e-12);
        }
        // One point works too.
        let one = GpParams::new().fit(faer::mat![[1.0, 2.0]].as_ref(), &[4.0]).unwrap();
        assert_eq!(one.gp.predict_mean(&[0.0, 0.0]).unwrap(), 4.0);
    }

    fn gp_digest(fit: &GpFit, h: &mut u64) {
        let hyper = fit.gp.hyperparameters();
        let values = hyper.length_scales.iter().chain([
            &hyper.signal_variance,
            &hyper.noise_variance,
            &fit.loo_log_predictive,
        ]);
        for x in values.copied().chain([fit.candidates as f64]) {
            for b in x.to_bits().to_le_bytes() {
                *h = (*h ^ u64::from(b)).wrapping_mul(0x0100_0000_01b3);
            }
        }
    }

    fn gp_cases() -> Vec<(Mat<f64>, Vec<f64>, GpParams)> {
        let mut s = stream(31);
        let a = Mat::from_fn(40, 2, |_, _| s.uniform_in(-1.0, 1.0));
        let ya: Vec<f64> = (0..40).map(|i| libm::sin(3.0 * a[(i, 0)]) + 0.1 * s.standard_normal()).collect();
        let b = Mat::from_fn(25, 1, |i, _| i as f64 * 0.1);
        let yb = vec![2.5; 25];
        let c = Mat::from_fn(60, 3, |_, _| s.standard_normal());
        let yc: Vec<f64> = (0..60).map(|i| c[(i, 0)] * c[(i, 1)] - c[(i, 2)]).collect();
        // Every input the same: the kernel does not depend on the length
        // scale, and every `c` of the grid ties with the first.
        let d = Mat::from_fn(20, 1, |_, _| 0.5);
        let yd: Vec<f64> = (0..20).map(|_| s.standard_normal()).collect();
        vec![
            (d, yd, GpParams::new().refine(false)),
            (a, ya, GpParams::new()),
            (b, yb, GpParams::new().refine(false)),
            (c, yc, GpParams::new().length_scales(LengthScales::PerDimension)),
        ]
    }

    /// The grid's candidates as tasks change no bit: the fits are the ones
    /// recorded before they were (the same digest), on any executor.
    #[test]
    fn the_gp_fits_bits_are_the_recorded_ones_on_any_executor() {
        let threads = [crate::run::threads::Threads::new(2), crate::run::threads::Threads::new(3)];
        let mut h = 0xcbf2_9ce4_8422_2325_u64;
        for (case, (x, y, params)) in gp_cases().into_iter().enumerate() {
            let mut first = 0xcbf2_9ce4_8422_2325_u64;
            gp_digest(&params.fit(x.as_ref(), &y).unwrap(), &mut first);
            for exec in &threads {
                let mut other = 0xcbf2_9ce4_8422_2325_u64;
                gp_digest(&params.fit_with(x.as_ref(), &y, exec).unwrap(), &mut other);
                assert_eq!(other, first, "case {case} on {} threads", exec.width());
            }
            gp_digest(&params.fit(x.as_ref(), &y).unwrap(), &mut h);
        }
        assert_eq!(h, 0x0fbd_d26b_7852_5c18, "digest {h:#x}: the GP fit rounds or picks differently");
    }
}
