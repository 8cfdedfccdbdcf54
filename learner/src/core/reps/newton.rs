//! Damped Newton method for the REPS dual.
//!
//! Newton's method is affine invariant in θ, so correlated or badly scaled
//! feature columns (26 overlapping RBFs on a 2-D context) do not slow it the
//! way they slow first-order and quasi-Newton methods; with returns
//! normalised (see the parent module) neither do badly scaled rewards.
//!
//! Each iteration solves `H Δ = −∇g` by Cholesky, with a Levenberg jitter
//! when `H` is singular (collinear features), and backtracks along Δ until
//! the Armijo condition holds. η is kept in `[η_min, ∞)` by projection: when
//! the KL bound cannot be active (ε larger than any achievable divergence)
//! η reaches `η_min` with `∂g/∂η > 0`, and only θ is then optimised.
//! It stops when `|KL − ε| ≤ kl_tolerance` (or the bound is inactive) and
//! every feature constraint is met to `feature_tolerance`.
//!
//! **At η's floor.** With few samples and a loose bound (ε near log N) the
//! optimum lies at or just above `η_min`, where the dual is nearly the
//! linear program `max_i(R_i − θᵀφ_i) + θᵀφ̂` in θ: its kinks are about η
//! apart, Newton's quadratic model holds only that far from the iterate,
//! and from a θ far from the optimum (the one-dimensional steps at θ = 0
//! take η to the floor first) the joint iteration creeps for all of
//! `max_iterations`. When the joint method ends that way, or finds no
//! descent step, a continuation on η takes over from the start, with
//! `max_iterations` of its own: θ is fitted by Newton on θ alone at
//! η₀ = 1/√(2ε), then at η₀/4, η₀/16, … down to the floor, each stage warm
//! started from the last, whose θ is within a few Newton steps of the next
//! stage's (about 25 steps in all on 14 samples). It stops at the floor if the bound holds there (inactive), or, at the
//! first stage that violates the bound, solves `KL(η) = ε` on the bracket
//! of the last two stages by a safeguarded Newton iteration on η, whose
//! derivative along the path is the Schur complement of the θ block of the
//! Hessian. Problems the joint method solves never reach the continuation,
//! so their results are unchanged bit for bit.
//!
//! **From a start.** A learner solves one dual per iteration, each on
//! mostly the samples of the last, so [`DualSolver::solve_from`] starts the
//! joint method at the last solution (mapped into this problem's
//! normalised coordinates, see `Normalised::start`) instead of at θ = 0,
//! and skips the steps on η: on the README preset a dual then takes about
//! 4.5 Newton steps and 15 evaluations instead of 6.5 and 34. A start that
//! has not converged after `WARM_ITERATIONS` (30) steps, or finds no descent
//! step, gives way to the cold start, so a poor start costs time, never
//! the solution. The solution meets the same tolerances from any start;
//! only its last bits depend on it.

use super::dual::DualEvaluation;
use super::{
    DualSolver, DualStart, Normalised, Prepared, RepsDual, RepsError, RepsProblem, RepsSolution,
    degenerate_solution, normalise,
};
use crate::core::exec::{Executor, Sequential};
use crate::core::linalg::{cholesky_jittered, cholesky_solve};

/// Settings of the Newton solver.
#[derive(Clone, Debug, PartialEq)]
pub struct NewtonSettings {
    /// Maximum Newton iterations of the joint method, and again of the
    /// continuation on η that takes over when it fails (see the module
    /// docs); `iterations` in a solution counts both.
    pub max_iterations: usize,
    /// Tolerance on `|KL(p‖q) − ε|`.
    pub kl_tolerance: f64,
    /// Tolerance on `max_j |E_p[φ_j] − φ̂_j|`.
    pub feature_tolerance: f64,
    /// Lower bound of η on normalised returns (unit variance).
    pub eta_min: f64,
}

impl Default for NewtonSettings {
    fn default() -> Self {
        Self { max_iterations: 200, kl_tolerance: 1e-10, feature_tolerance: 1e-10, eta_min: 1e-3 }
    }
}

impl DualSolver for NewtonSettings {
    fn solve(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError> {
        self.solve_with(problem, &Sequential)
    }

    /// Each evaluation's sample blocks run as tasks of `exec` (see
    /// [`RepsDual::evaluate_with`]): the same bits as [`solve`](Self::solve).
    fn solve_with(&self, problem: &RepsProblem, exec: &dyn Executor) -> Result<RepsSolution, RepsError> {
        self.solve_from(problem, None, exec)
    }

    /// The joint method starts at `start` (see [`Normalised::start`]) when
    /// there is one, without the one-dimensional steps on η; if it has not
    /// converged after [`WARM_ITERATIONS`] steps, or finds no descent step,
    /// everything starts again as without `start` (the steps taken count).
    fn solve_from(
        &self,
        problem: &RepsProblem,
        start: Option<&DualStart>,
        exec: &dyn Executor,
    ) -> Result<RepsSolution, RepsError> {
        let norm = match normalise(problem, exec)? {
            Prepared::Degenerate => return Ok(degenerate_solution(problem)),
            Prepared::Proper(n) => n,
        };
        let start = start.and_then(|s| norm.start(s, self.eta_min));
        let (x, active, iterations) = self.minimise(&norm, start, exec)?;
        Ok(norm.finish(problem, x[0], &x[1..], active, iterations, norm.dual.evaluations()))
    }
}

/// Newton steps a warm start may take before the solver starts again
/// cold: from the last iteration's solution the README preset's dual
/// takes about five.
const WARM_ITERATIONS: usize = 30;

/// The factor by which the continuation lowers η per stage.
const CONTINUATION_FACTOR: f64 = 4.0;

/// Stages the continuation may raise η by before it gives up: no η makes
/// the divergence of the feature-matching weights as small as ε.
const MAX_RAISES: usize = 40;

/// Why the joint Newton method stopped without a solution.
struct Stall {
    iterations: usize,
}

/// An iterate of the continuation: `x = (η, θ)` with θ minimising the dual
/// at that η, and its evaluation (order 1).
struct Stage {
    x: Vec<f64>,
    eval: DualEvaluation,
}

impl Stage {
    /// `ε − KL`, the derivative of the dual along the path θ(η).
    fn gap(&self) -> f64 {
        self.eval.gradient[0]
    }
}

impl NewtonSettings {
    /// Solves by the continuation on η alone, as if the joint Newton
    /// method had failed at once (for tests of that path).
    #[cfg(test)]
    pub(crate) fn solve_by_continuation(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError> {
        let norm = match normalise(problem, &Sequential)? {
            Prepared::Degenerate => return Ok(degenerate_solution(problem)),
            Prepared::Proper(n) => n,
        };
        let (x, active, iterations) = self.continuation(&norm.dual, 0, &Sequential)?;
        Ok(norm.finish(problem, x[0], &x[1..], active, iterations, norm.dual.evaluations()))
    }

    /// Minimises the normalised dual, from `start` if there is one;
    /// returns `(x, bound active, iterations)`.
    fn minimise(
        &self,
        norm: &Normalised,
        start: Option<Vec<f64>>,
        exec: &dyn Executor,
    ) -> Result<(Vec<f64>, bool, usize), RepsError> {
        let dual = &norm.dual;
        let warm = match start {
            Some(x) => match self.joint(dual, Some(x), exec) {
                Ok(solved) => return Ok(solved),
                Err(Stall { iterations }) => iterations,
            },
            None => 0,
        };
        match self.joint(dual, None, exec) {
            Ok((x, active, iterations)) => Ok((x, active, warm + iterations)),
            Err(Stall { iterations }) => self.continuation(dual, warm + iterations, exec),
        }
    }

    /// `Some(bound active)` when `(x, eval)` meets the tolerances.
    fn converged(&self, x: &[f64], eval: &DualEvaluation) -> Option<bool> {
        let at_floor = x[0] <= self.eta_min * (1.0 + 1e-9);
        let kl_gap = eval.gradient[0];
        let feature_error = eval.gradient[1..].iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let inactive = at_floor && kl_gap > 0.0;
        let kl_ok = kl_gap.abs() <= self.kl_tolerance || inactive;
        (kl_ok && feature_error <= self.feature_tolerance).then_some(!inactive)
    }

    /// The error for an iterate that does not meet the tolerances.
    fn not_converged(&self, x: &[f64], eval: &DualEvaluation, iterations: usize) -> RepsError {
        let inactive = x[0] <= self.eta_min * (1.0 + 1e-9) && eval.gradient[0] > 0.0;
        RepsError::NotConverged {
            iterations,
            kl_error: if inactive { 0.0 } else { eval.gradient[0].abs() },
            feature_error: eval.gradient[1..].iter().fold(0.0f64, |m, g| m.max(g.abs())),
        }
    }

    /// Damped Newton on `(η, θ)` jointly, from `start` (at most
    /// [`WARM_ITERATIONS`] steps) or from the cold start below.
    fn joint(
        &self,
        dual: &RepsDual,
        start: Option<Vec<f64>>,
        exec: &dyn Executor,
    ) -> Result<(Vec<f64>, bool, usize), Stall> {
        let cold = start.is_none();
        let (mut x, limit) = match start {
            Some(x) => (x, WARM_ITERATIONS.min(self.max_iterations)),
            None => (self.cold_start(dual), self.max_iterations),
        };
        let mut eval = dual.evaluate_with(&x, 1, exec);
        if cold {
            self.eta_steps(dual, &mut x, &mut eval, exec);
        }
        let mut iterations = 0;
        loop {
            let at_floor = x[0] <= self.eta_min * (1.0 + 1e-9);
            let kl_gap = eval.gradient[0]; // ε − KL
            let feature_error = eval.gradient[1..].iter().fold(0.0f64, |m, g| m.max(g.abs()));
            let inactive = at_floor && kl_gap > 0.0;
            let kl_ok = kl_gap.abs() <= self.kl_tolerance || inactive;
            if kl_ok && feature_error <= self.feature_tolerance {
                return Ok((x, !inactive, iterations));
            }
            if iterations == limit {
                return Err(Stall { iterations });
            }
            iterations += 1;
            let first = usize::from(inactive);
            let Some((trial, trial_eval)) = self.step(dual, &x, &mut eval, first, exec) else {
                return Err(Stall { iterations });
            };
            x = trial;
            eval = match trial_eval {
                Some(e) => e,
                None => dual.evaluate_with(&x, 1, exec),
            };
        }
    }

    /// The cold start: θ = 0 and the η at which a Gaussian-return
    /// approximation reaches KL = ε (Var δ = 1 on normalised returns):
    /// η₀ = 1/√(2ε).
    fn cold_start(&self, dual: &RepsDual) -> Vec<f64> {
        let mut x = vec![0.0; dual.n_params()];
        x[0] = (1.0 / (2.0 * dual.epsilon()).sqrt()).max(self.eta_min);
        x
    }

    /// From the cold start, a few one-dimensional Newton steps on η at
    /// θ = 0 before the joint ones.
    fn eta_steps(&self, dual: &RepsDual, x: &mut Vec<f64>, eval: &mut DualEvaluation, exec: &dyn Executor) {
        // O(N) each, no Hessian: they bring the KL near ε before the full
        // steps start; each step is kept within a factor of 10 of the
        // current η.
        for _ in 0..6 {
            let gap = eval.gradient[0];
            if gap.abs() <= 1e-2 * dual.epsilon() {
                break;
            }
            let curvature = dual.eta_curvature(eval);
            if !(curvature > 0.0) {
                break;
            }
            let eta = (x[0] - gap / curvature).clamp(0.1 * x[0], 10.0 * x[0]).max(self.eta_min);
            let mut trial = x.clone();
            trial[0] = eta;
            let trial_eval = dual.evaluate_with(&trial, 1, exec);
            if trial_eval.value > eval.value {
                break;
            }
            *x = trial;
            *eval = trial_eval;
        }
    }

    /// Continuation on η: θ minimises the dual at each of a falling
    /// sequence of η (Newton on θ alone, warm started from the last stage),
    /// until η reaches its floor with the bound met, or the stage at which
    /// the KL bound is first violated brackets the optimal η; a safeguarded
    /// Newton iteration on `ε − KL(η)` along the path then finds it.
    ///
    /// Along the path, `h(η) = min_θ g(η, θ)` is convex with
    /// `h′(η) = ε − KL` and `h″(η)` the Schur complement of the θ block of
    /// the Hessian, so `KL(η)` falls as η grows and the bracket is sound.
    fn continuation(
        &self,
        dual: &RepsDual,
        mut iterations: usize,
        exec: &dyn Executor,
    ) -> Result<(Vec<f64>, bool, usize), RepsError> {
        let limit = iterations + self.max_iterations;
        let mut x = vec![0.0; dual.n_params()];
        x[0] = (1.0 / (2.0 * dual.epsilon()).sqrt()).max(self.eta_min);
        let mut stage = self.fit_theta(dual, x, &mut iterations, limit, exec)?;
        if let Some(active) = self.converged(&stage.x, &stage.eval) {
            return Ok((stage.x, active, iterations));
        }
        // `lo` violates the bound (KL > ε), `hi` meets it (KL ≤ ε).
        let (mut lo, mut hi);
        if stage.gap() < 0.0 {
            let mut raises = 0;
            loop {
                raises += 1;
                if raises > MAX_RAISES {
                    return Err(self.not_converged(&stage.x, &stage.eval, iterations));
                }
                let mut x = stage.x.clone();
                x[0] *= CONTINUATION_FACTOR;
                let next = self.fit_theta(dual, x, &mut iterations, limit, exec)?;
                if let Some(active) = self.converged(&next.x, &next.eval) {
                    return Ok((next.x, active, iterations));
                }
                if next.gap() >= 0.0 {
                    (lo, hi) = (stage, next);
                    break;
                }
                stage = next;
            }
        } else {
            loop {
                let mut x = stage.x.clone();
                x[0] = (x[0] / CONTINUATION_FACTOR).max(self.eta_min);
                let next = self.fit_theta(dual, x, &mut iterations, limit, exec)?;
                if let Some(active) = self.converged(&next.x, &next.eval) {
                    return Ok((next.x, active, iterations));
                }
                if next.gap() < 0.0 {
                    (lo, hi) = (next, stage);
                    break;
                }
                if next.x[0] <= self.eta_min {
                    // At the floor with the bound met, θ fitted: converged
                    // above, so this is not reached.
                    return Err(self.not_converged(&next.x, &next.eval, iterations));
                }
                stage = next;
            }
        }
        // Safeguarded Newton on ε − KL(η) in [lo.η, hi.η]: the Newton point
        // when it falls inside the bracket and the gap halves, else the
        // geometric midpoint.
        let mut last_gap = f64::INFINITY;
        loop {
            let near = if lo.gap().abs() < hi.gap().abs() { &lo } else { &hi };
            let (a, b) = (lo.x[0], hi.x[0]);
            let curvature = self.path_curvature(dual, near, exec);
            let newton = near.x[0] - near.gap() / curvature;
            let eta = if curvature > 0.0 && newton > a && newton < b && near.gap().abs() <= 0.5 * last_gap {
                newton
            } else {
                (a * b).sqrt()
            };
            if !(eta > a && eta < b) {
                return Err(self.not_converged(&near.x, &near.eval, iterations));
            }
            last_gap = near.gap().abs();
            let mut x = near.x.clone();
            x[0] = eta;
            let next = self.fit_theta(dual, x, &mut iterations, limit, exec)?;
            if let Some(active) = self.converged(&next.x, &next.eval) {
                return Ok((next.x, active, iterations));
            }
            if next.gap() < 0.0 {
                lo = next;
            } else {
                hi = next;
            }
        }
    }

    /// `h″(η) = g_ηη − g_ηθ g_θθ⁻¹ g_θη` at a stage: the derivative of
    /// `ε − KL` along the path θ(η).
    fn path_curvature(&self, dual: &RepsDual, stage: &Stage, exec: &dyn Executor) -> f64 {
        let mut eval = stage.eval.clone();
        dual.fill_hessian_with(&mut eval, exec);
        let h = &eval.hessian;
        let d = dual.n_params() - 1;
        if d == 0 {
            return h[(0, 0)];
        }
        let block = faer::Mat::from_fn(d, d, |i, j| h[(1 + i, 1 + j)]);
        let Some((l, _)) = cholesky_jittered(block.as_ref(), 1e-12) else { return f64::NAN };
        let mut v: Vec<f64> = (0..d).map(|i| h[(1 + i, 0)]).collect();
        cholesky_solve(l.as_ref(), &mut v);
        h[(0, 0)] - (0..d).map(|i| h[(0, 1 + i)] * v[i]).sum::<f64>()
    }

    /// Newton on θ alone at the η of `x`, from the θ of `x`, until the
    /// features are met; `iterations` counts its steps, at most up to
    /// `limit`.
    fn fit_theta(
        &self,
        dual: &RepsDual,
        mut x: Vec<f64>,
        iterations: &mut usize,
        limit: usize,
        exec: &dyn Executor,
    ) -> Result<Stage, RepsError> {
        let mut eval = dual.evaluate_with(&x, 1, exec);
        loop {
            let feature_error = eval.gradient[1..].iter().fold(0.0f64, |m, g| m.max(g.abs()));
            if feature_error <= self.feature_tolerance {
                return Ok(Stage { x, eval });
            }
            if *iterations >= limit {
                return Err(self.not_converged(&x, &eval, *iterations));
            }
            *iterations += 1;
            let Some((trial, trial_eval)) = self.step(dual, &x, &mut eval, 1, exec) else {
                return Err(self.not_converged(&x, &eval, *iterations));
            };
            x = trial;
            eval = match trial_eval {
                Some(e) => e,
                None => dual.evaluate_with(&x, 1, exec),
            };
        }
    }

    /// One damped Newton step from `x` over the coordinates `first..` (θ
    /// alone for `first = 1`), η kept at or above its floor; the accepted
    /// point and, when it was the full step, its evaluation of order 1.
    fn step(
        &self,
        dual: &RepsDual,
        x: &[f64],
        eval: &mut DualEvaluation,
        first: usize,
        exec: &dyn Executor,
    ) -> Option<(Vec<f64>, Option<DualEvaluation>)> {
        dual.fill_hessian_with(eval, exec);
        let n_params = dual.n_params();
        let m = n_params - first;
        let max_diag = (first..n_params).map(|i| eval.hessian[(i, i)]).fold(0.0f64, f64::max);
        // η may shrink by at most a factor of 10 per iteration, so that θ
        // can follow it (a continuation on the temperature), and never
        // below η_min.
        let eta_floor = (0.1 * x[0]).max(self.eta_min);
        let gradient_norm = eval.gradient[first..].iter().fold(0.0f64, |m, g| m.max(g.abs()));
        let mut damping = 0.0;
        let mut accepted = None;
        for _ in 0..12 {
            let h = faer::Mat::from_fn(m, m, |i, j| {
                eval.hessian[(i + first, j + first)] + if i == j { damping } else { 0.0 }
            });
            let Some((l, _)) = cholesky_jittered(h.as_ref(), 1e-12) else { break };
            let mut step: Vec<f64> = eval.gradient[first..].iter().map(|g| -g).collect();
            cholesky_solve(l.as_ref(), &mut step);
            let mut direction = vec![0.0; n_params];
            direction[first..].copy_from_slice(&step);
            let take = |alpha: f64| -> Vec<f64> {
                let mut t: Vec<f64> = x.iter().zip(&direction).map(|(x, d)| x + alpha * d).collect();
                if t[0] <= eta_floor * (1.0 + 1e-9) {
                    t[0] = eta_floor;
                }
                t
            };
            // The Newton decrement λ² = −∇gᵀΔ predicts the decrease; once
            // it is below what the objective can resolve, the iterate is
            // in the region of quadratic convergence: take the full step.
            let decrement: f64 = -eval.gradient[first..].iter().zip(&step).map(|(g, s)| g * s).sum::<f64>();
            if damping == 0.0 && decrement <= 1e-13 * (1.0 + eval.value.abs()) {
                accepted = Some((take(1.0), None));
                break;
            }
            // Backtracking with the Armijo condition on the projected step.
            // The full step is usually accepted, so it is evaluated with
            // its gradient at once.
            let mut alpha = 1.0;
            for attempt in 0..30 {
                let trial = take(alpha);
                let change: f64 =
                    eval.gradient.iter().zip(trial.iter().zip(x)).map(|(g, (t, x))| g * (t - x)).sum();
                if change < 0.0 {
                    let trial_eval = dual.evaluate_with(&trial, if attempt == 0 { 1 } else { 0 }, exec);
                    if trial_eval.value <= eval.value + 1e-4 * change {
                        accepted = Some((trial, (attempt == 0).then_some(trial_eval)));
                        break;
                    }
                }
                alpha *= 0.5;
            }
            if accepted.is_some() {
                break;
            }
            // No acceptable step along the Newton direction: damp it
            // towards steepest descent (Levenberg–Marquardt) and retry.
            // Start where the step length is about 100 and shrink it by
            // 100 per retry (the Hessian can vanish when p collapses onto
            // one sample at a small η, so it cannot set the scale).
            damping =
                if damping == 0.0 { (1e-8 * max_diag).max(1e-2 * gradient_norm) } else { 100.0 * damping };
        }
        accepted
    }
}
