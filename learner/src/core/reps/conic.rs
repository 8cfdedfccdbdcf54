//! REPS as exponential-cone programs, solved by clarabel: the independent
//! reference for the Newton solver.
//!
//! clarabel's cone is `K_exp = {(x, y, z) : y exp(x/y) ≤ z, y > 0}`. Two
//! formulations of the same problem are available:
//!
//! **Dual** (the default): over `(η, θ, u, w_1..w_N)`,
//!
//! ```text
//! min ε η + θᵀφ̂ + u   s.t.  (R_i − θᵀφ_i − u, η, w_i) ∈ K_exp,  Σ q_i w_i ≤ η,  η ≥ η_min,
//! ```
//!
//! i.e. `η exp((δ_i − u)/η) ≤ w_i` and so `u ≥ η log Σ q_i exp(δ_i/η)`: at
//! the optimum the objective is `g(η, θ)` without an exponential of a return
//! ever being formed. η and θ are primal variables here, which interior-point
//! methods return to the full tolerance; the weights follow from eq. 3.8. The
//! floor `η_min` is the Newton solver's, so both solve the same problem when
//! the KL bound cannot be active.
//!
//! **Primal** (eqs. 3.4–3.7 over the samples, `t_i` the epigraph of each
//! relative-entropy term):
//!
//! ```text
//! max Σ p_i R_i   s.t.  (−t_i, p_i, q_i) ∈ K_exp  (t_i ≥ p_i log(p_i/q_i)),
//!                       Σ t_i ≤ ε,  Σ p_i φ_i = φ̂,  Σ p_i = 1.
//! ```
//!
//! Its multipliers are η (KL row) and θ (feature rows); they are only as
//! accurate as the duality gap, so this formulation reports the primal `p`
//! too ([`ConicSolution::primal_weights`]).
//!
//! Both work on the normalised, reduced problem the Newton solver uses.

use clarabel::algebra::CscMatrix;
use clarabel::solver::{
    DefaultSettings, DefaultSolver, IPSolver, SolverStatus, SupportedConeT,
    SupportedConeT::{ExponentialConeT, NonnegativeConeT, ZeroConeT},
};

use super::{
    DualSolver, Evaluations, Normalised, Prepared, RepsError, RepsProblem, RepsSolution, degenerate_solution,
    normalise,
};

/// Which conic program to solve.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ConicFormulation {
    /// The dual program (η and θ are primal variables).
    #[default]
    Dual,
    /// The primal program over the sample weights.
    Primal,
}

/// Settings of the conic reference solver.
#[derive(Clone, Debug, PartialEq)]
pub struct ConicSettings {
    /// Which program.
    pub formulation: ConicFormulation,
    /// Interior-point iteration limit.
    pub max_iterations: u32,
    /// Absolute and relative duality-gap tolerance.
    pub gap_tolerance: f64,
    /// Feasibility tolerance.
    pub feasibility_tolerance: f64,
    /// Lower bound of η on normalised returns (the Newton solver's default).
    pub eta_min: f64,
}

impl Default for ConicSettings {
    fn default() -> Self {
        Self {
            formulation: ConicFormulation::Dual,
            max_iterations: 200,
            gap_tolerance: 1e-12,
            feasibility_tolerance: 1e-12,
            eta_min: super::newton::NewtonSettings::default().eta_min,
        }
    }
}

/// A conic solution with the primal weights, for comparisons.
#[derive(Clone, Debug)]
pub struct ConicSolution {
    /// The solution (weights from `(η, θ)` via eq. 3.8 when the bound is
    /// active).
    pub solution: RepsSolution,
    /// The primal `p` of the primal formulation as the interior-point method
    /// returned it (clipped at 0 and renormalised); for the dual formulation,
    /// the solution's weights.
    pub primal_weights: Vec<f64>,
}

impl DualSolver for ConicSettings {
    fn solve(&self, problem: &RepsProblem) -> Result<RepsSolution, RepsError> {
        self.solve_with_primal(problem).map(|s| s.solution)
    }
}

/// A conic program in clarabel's form `min cᵀx s.t. b − Ax ∈ K`, built from
/// triplets with the rows in the order of the cones.
#[derive(Default)]
struct Program {
    rows: Vec<usize>,
    cols: Vec<usize>,
    vals: Vec<f64>,
    b: Vec<f64>,
    cones: Vec<SupportedConeT<f64>>,
}

impl Program {
    /// Appends a row `b − Σ v x_j` with entries `(j, v)`.
    fn row(&mut self, entries: impl IntoIterator<Item = (usize, f64)>, b: f64) {
        let r = self.b.len();
        for (j, v) in entries {
            if v != 0.0 {
                self.rows.push(r);
                self.cols.push(j);
                self.vals.push(v);
            }
        }
        self.b.push(b);
    }

    fn solve(
        self,
        cost: &[f64],
        settings: &ConicSettings,
    ) -> Result<clarabel::solver::DefaultSolution<f64>, RepsError> {
        let nv = cost.len();
        let a = CscMatrix::new_from_triplets(self.b.len(), nv, self.rows, self.cols, self.vals);
        let p = CscMatrix::zeros((nv, nv));
        let clarabel_settings = DefaultSettings {
            verbose: false,
            max_iter: settings.max_iterations,
            tol_gap_abs: settings.gap_tolerance,
            tol_gap_rel: settings.gap_tolerance,
            tol_feas: settings.feasibility_tolerance,
            ..DefaultSettings::default()
        };
        let mut solver = DefaultSolver::new(&p, cost, &a, &self.b, &self.cones, clarabel_settings)
            .map_err(|e| RepsError::Conic(format!("setup failed: {e}")))?;
        solver.solve();
        let sol = solver.solution;
        if !matches!(sol.status, SolverStatus::Solved | SolverStatus::AlmostSolved) {
            return Err(RepsError::Conic(format!("{:?}", sol.status)));
        }
        Ok(sol)
    }
}

impl ConicSettings {
    /// Solves and also returns the primal weights.
    ///
    /// # Errors
    /// [`RepsError::Conic`] when clarabel does not reach `Solved` or
    /// `AlmostSolved`, and the input errors of [`RepsProblem`].
    pub fn solve_with_primal(&self, problem: &RepsProblem) -> Result<ConicSolution, RepsError> {
        let norm = match normalise(problem, &crate::core::exec::Sequential)? {
            Prepared::Degenerate => {
                let solution = degenerate_solution(problem);
                return Ok(ConicSolution { primal_weights: solution.weights.clone(), solution });
            }
            Prepared::Proper(n) => n,
        };
        match self.formulation {
            ConicFormulation::Dual => {
                let solution = self.solve_dual(problem, &norm)?;
                Ok(ConicSolution { primal_weights: solution.weights.clone(), solution })
            }
            ConicFormulation::Primal => self.solve_primal(problem, &norm),
        }
    }

    fn solve_dual(&self, problem: &RepsProblem, norm: &Normalised) -> Result<RepsSolution, RepsError> {
        let n = problem.n_samples();
        let d = norm.dual.n_params() - 1;
        let (returns, features, target, q) =
            (norm.dual.returns(), norm.dual.features(), norm.dual.target(), problem.base());
        // x = [η, θ (d), u, w (n)].
        let (ie, iu, iw) = (0, 1 + d, 2 + d);
        let mut cost = vec![0.0; 2 + d + n];
        cost[ie] = problem.epsilon();
        cost[1..=d].copy_from_slice(target);
        cost[iu] = 1.0;
        let mut prog = Program::default();
        // η − Σ q_i w_i ≥ 0 and η − η_min ≥ 0.
        prog.row(std::iter::once((ie, -1.0)).chain((0..n).map(|i| (iw + i, q[i]))), 0.0);
        prog.row([(ie, -1.0)], -self.eta_min);
        prog.cones.push(NonnegativeConeT(2));
        for i in 0..n {
            // s = (R_i − φ_iᵀθ − u, η, w_i).
            prog.row((0..d).map(|k| (1 + k, features[(i, k)])).chain([(iu, 1.0)]), returns[i]);
            prog.row([(ie, -1.0)], 0.0);
            prog.row([(iw + i, -1.0)], 0.0);
            prog.cones.push(ExponentialConeT());
        }
        let sol = prog.solve(&cost, self)?;
        let eta_n = sol.x[ie].max(self.eta_min);
        let active = eta_n > self.eta_min * (1.0 + 1e-6);
        Ok(norm.finish(
            problem,
            eta_n,
            &sol.x[1..=d],
            active,
            sol.iterations as usize,
            Evaluations::default(),
        ))
    }

    fn solve_primal(&self, problem: &RepsProblem, norm: &Normalised) -> Result<ConicSolution, RepsError> {
        let n = problem.n_samples();
        let d = norm.dual.n_params() - 1;
        let (returns, features, target, q) =
            (norm.dual.returns(), norm.dual.features(), norm.dual.target(), problem.base());
        // x = [p (n), t (n)]; clarabel minimises, so the cost is −R.
        let mut cost = vec![0.0; 2 * n];
        for i in 0..n {
            cost[i] = -returns[i];
        }
        let mut prog = Program::default();
        // Zero cone: Σ p = 1 and Φᵀ p = φ̂.
        prog.row((0..n).map(|i| (i, 1.0)), 1.0);
        for j in 0..d {
            prog.row((0..n).map(|i| (i, features[(i, j)])), target[j]);
        }
        prog.cones.push(ZeroConeT(1 + d));
        // ε − Σ t ≥ 0.
        let kl_row = 1 + d;
        prog.row((0..n).map(|i| (n + i, 1.0)), problem.epsilon());
        prog.cones.push(NonnegativeConeT(1));
        for i in 0..n {
            // s = (−t_i, p_i, q_i).
            prog.row([(n + i, 1.0)], 0.0);
            prog.row([(i, -1.0)], 0.0);
            prog.row([], q[i]);
            prog.cones.push(ExponentialConeT());
        }
        let sol = prog.solve(&cost, self)?;
        let eta_n = sol.z[kl_row];
        let theta_n: Vec<f64> = sol.z[1..=d].to_vec();
        let mut primal: Vec<f64> = sol.x[..n].iter().map(|p| p.max(0.0)).collect();
        let total: f64 = primal.iter().sum();
        primal.iter_mut().for_each(|p| *p /= total);
        let active = eta_n > 1e-7;
        let iterations = sol.iterations as usize;
        let solution = if active {
            norm.finish(problem, eta_n, &theta_n, true, iterations, Evaluations::default())
        } else {
            // An inactive bound has no temperature to rebuild p from: report
            // the interior-point primal.
            let mut s = norm.finish(problem, 1.0, &theta_n, false, iterations, Evaluations::default());
            s.kl = problem.kl(&primal);
            s.feature_error = problem.feature_error(&primal);
            s.dual_value = primal.iter().zip(problem.returns()).map(|(p, r)| p * r).sum();
            s.weights = primal.clone();
            s
        };
        Ok(ConicSolution { solution, primal_weights: primal })
    }
}
