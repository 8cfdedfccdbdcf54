//! REPS as an exponential-cone program, solved by clarabel: the independent
//! reference for the Newton solver.
//!
//! The primal of eqs. 3.4–3.7 over the samples, with `t_i` the epigraph of
//! each relative-entropy term:
//!
//! ```text
//! max Σ p_i R_i   s.t.  t_i ≥ p_i log(p_i/q_i)  ⇔  (−t_i, p_i, q_i) ∈ K_exp,
//!                       Σ t_i ≤ ε,  Σ p_i φ_i = φ̂,  Σ p_i = 1,
//! ```
//!
//! where `K_exp = {(x, y, z) : y exp(x/y) ≤ z, y > 0}` is clarabel's cone.
//! The multiplier of the KL row is η and those of the feature rows are θ, so
//! the conic solution gives `(η, θ)` and `p` without ever forming an
//! exponential of a return. It works on the same normalised, reduced problem
//! as the Newton solver. Weights are reported from `(η, θ)` through eq. 3.8
//! in the log domain, like the Newton solver's, and the primal `p` is kept
//! in [`ConicSolution`] for comparison.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus,
    SupportedConeT::{ExponentialConeT, NonnegativeConeT, ZeroConeT},
};

use super::{
    DualSolver, Evaluations, Prepared, RepsError, RepsProblem, RepsSolution, degenerate_solution, normalise,
};

/// Settings of the conic reference solver.
#[derive(Clone, Debug, PartialEq)]
pub struct ConicSettings {
    /// Interior-point iteration limit.
    pub max_iterations: u32,
    /// Absolute and relative duality-gap tolerance.
    pub gap_tolerance: f64,
    /// Feasibility tolerance.
    pub feasibility_tolerance: f64,
}

impl Default for ConicSettings {
    fn default() -> Self {
        Self { max_iterations: 200, gap_tolerance: 1e-12, feasibility_tolerance: 1e-12 }
    }
}

/// The conic solution with the primal weights, for comparisons.
#[derive(Clone, Debug)]
pub struct ConicSolution {
    /// The solution (weights from `(η, θ)` via eq. 3.8).
    pub solution: RepsSolution,
    /// The primal `p` as the interior-point method returned it (clipped at 0
    /// and renormalised).
    pub primal_weights: Vec<f64>,
}

impl DualSolver for ConicSettings {
    fn solve(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError> {
        self.solve_with_primal(problem).map(|s| s.solution)
    }
}

impl ConicSettings {
    /// Solves and also returns the primal weights.
    ///
    /// # Errors
    /// [`RepsError::Conic`] when clarabel does not reach `Solved`, and the
    /// input errors of [`RepsProblem`].
    pub fn solve_with_primal(&self, problem: &RepsProblem) -> Result<ConicSolution, RepsError> {
        let norm = match normalise(problem)? {
            Prepared::Degenerate => {
                let solution = degenerate_solution(problem);
                return Ok(ConicSolution { primal_weights: solution.weights.clone(), solution });
            }
            Prepared::Proper(n) => n,
        };
        let n = problem.n_samples();
        let d = norm.dual.n_params() - 1;
        let returns = norm.dual.returns();
        let features = norm.dual.features();
        let target = norm.dual.target();
        let q = problem.base();
        // Variables x = [p (n), t (n)]; clarabel minimises qᵀx: use −R.
        let nv = 2 * n;
        let mut cost = vec![0.0; nv];
        for i in 0..n {
            cost[i] = -returns[i];
        }
        let (mut rows, mut cols, mut vals) = (Vec::new(), Vec::new(), Vec::new());
        let mut b = Vec::new();
        // Zero cone, rows 0..=d: Σ p = 1 and Φᵀ p = φ̂ (s = b − A x = 0).
        for i in 0..n {
            rows.push(0);
            cols.push(i);
            vals.push(1.0);
        }
        b.push(1.0);
        for j in 0..d {
            for i in 0..n {
                let f = features[(i, j)];
                if f != 0.0 {
                    rows.push(1 + j);
                    cols.push(i);
                    vals.push(f);
                }
            }
            b.push(target[j]);
        }
        // Nonnegative cone, row d+1: ε − Σ t ≥ 0.
        let kl_row = 1 + d;
        for i in 0..n {
            rows.push(kl_row);
            cols.push(n + i);
            vals.push(1.0);
        }
        b.push(problem.epsilon());
        // One exponential cone per sample: s = (−t_i, p_i, q_i).
        for i in 0..n {
            let r0 = kl_row + 1 + 3 * i;
            rows.extend([r0, r0 + 1]);
            cols.extend([n + i, i]);
            vals.extend([1.0, -1.0]);
            b.extend([0.0, 0.0, q[i]]);
        }
        let m = b.len();
        let a = CscMatrix::new_from_triplets(m, nv, rows, cols, vals);
        let p = CscMatrix::zeros((nv, nv));
        let mut cones = vec![ZeroConeT(1 + d), NonnegativeConeT(1)];
        cones.extend(std::iter::repeat_n(ExponentialConeT(), n));
        let settings = DefaultSettings {
            verbose: false,
            max_iter: self.max_iterations,
            tol_gap_abs: self.gap_tolerance,
            tol_gap_rel: self.gap_tolerance,
            tol_feas: self.feasibility_tolerance,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, &cost, &a, &b, &cones, settings)
            .map_err(|e| RepsError::Conic(format!("setup failed: {e}")))?;
        solver.solve();
        let sol = &solver.solution;
        if !matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return Err(RepsError::Conic(format!("{:?}", sol.status)));
        }
        let eta_n = sol.z[kl_row];
        let theta_n: Vec<f64> = sol.z[1..=d].to_vec();
        let mut primal: Vec<f64> = sol.x[..n].iter().map(|p| p.max(0.0)).collect();
        let total: f64 = primal.iter().sum();
        primal.iter_mut().for_each(|p| *p /= total);
        // The bound is active when its multiplier is clearly positive.
        let active = eta_n > 1e-7;
        let solution = if active {
            norm.finish(problem, eta_n, &theta_n, active, sol.iterations as usize, Evaluations::default())
        } else {
            // An inactive bound has no temperature to rebuild p from: report
            // the interior-point primal.
            let mut s =
                norm.finish(problem, 1.0, &theta_n, false, sol.iterations as usize, Evaluations::default());
            s.kl = problem.kl(&primal);
            s.feature_error = problem.feature_error(&primal);
            s.dual_value = primal.iter().zip(problem.returns()).map(|(p, r)| p * r).sum();
            s.weights = primal.clone();
            s
        };
        Ok(ConicSolution { solution, primal_weights: primal })
    }
}
