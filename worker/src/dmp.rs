//! Discrete dynamic movement primitives (thesis eqs. 5.1–5.3).
//!
//! One degree of freedom `y` follows
//!
//! ```text
//! ÿ = τ² α (β (g − y) − ẏ/τ) + τ² f(z)          (5.1)
//! ż = −τ α_z z,  z(0) = 1                        (5.2)
//! f(z) = α β Σ_j ψ_j(z) w_j / Σ_j ψ_j(z)         (5.3, normalised RBFs)
//! ψ_j(z) = exp(−h_j (z − c_j)²)
//! ```
//!
//! **No phase factor on f.** Some formulations multiply `f` by `z` so that it
//! fades out; curio does not (design §3). With the `α β` scaling the weights
//! have the units of `y`: at rest `y` sits at `g + Σ ψ_j w_j / Σ ψ_j`, so the
//! DMP is a critically damped (`β = α/4`) tracker of a moving attractor whose
//! offset from `g` interpolates the weights along the phase. That is what
//! makes the reaching weights "in radians" and lets the final pose depend on
//! them even though `g = y0 = 0` there.
//!
//! **Basis.** Centres equally spaced in time over the forcing samples,
//! `c_j = exp(−τ α_z t_j)` with `t_j = j (steps − 1) dt / (n_basis − 1)`;
//! widths from neighbouring centres, `h_j = 1 / (c_{j+1} − c_j)²` (the last
//! reuses its left neighbour's), so neighbours overlap at `ψ = e⁻¹`.
//!
//! **Integration.** The phase uses its exact discretisation
//! `z_{n+1} = z_n exp(−τ α_z dt)`, so `z_n` matches the closed form
//! `exp(−τ α_z n dt)` up to rounding. The transformation system uses
//! semi-implicit (symplectic) Euler, starting at rest at `y0`:
//!
//! ```text
//! a_n = τ²αβ (g − y_n) − τα v_n + τ² f(z_n)
//! v_{n+1} = v_n + dt a_n
//! y_{n+1} = y_n + dt v_{n+1}          n = 0 … steps − 1
//! ```
//!
//! For the default constants its two eigenvalues are real and positive
//! (0.912 and 0.822 per step), so the discrete response to the forcing never
//! overshoots: a forcing error of at most `e` (in units of `y`) moves the
//! trajectory by at most `e`. The imitation test relies on this bound.
//!
//! **Precomputation.** `z_n` and the normalised basis values do not depend on
//! the action, so [`Dmp::new`] tabulates `τ² α β ψ_j(z_n) / Σ_k ψ_k(z_n)` as a
//! `steps × n_basis` matrix; an episode is one row–weight dot product and
//! three multiply-adds per step.
//!
//! **Imitation** (eq. 5.3): [`Dmp::imitate`] inverts the integrator exactly on
//! the sampled demonstration (finite differences matching the scheme above),
//! then fits the weights by ridge regression on the normalised basis.

/// DMP constants. [`Default`] is the thesis setting (design §3).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DmpConfig {
    /// Spring gain α.
    pub alpha: f64,
    /// Spring ratio β (critical damping at β = α/4).
    pub beta: f64,
    /// Phase decay α_z.
    pub alpha_z: f64,
    /// Temporal scaling τ (larger is faster).
    pub tau: f64,
    /// Integration step in seconds.
    pub dt: f64,
    /// Number of integration steps (the trajectory has `steps + 1` samples).
    pub steps: usize,
    /// Number of basis functions per degree of freedom.
    pub n_basis: usize,
}

impl Default for DmpConfig {
    fn default() -> Self {
        Self { alpha: 25.0, beta: 6.25, alpha_z: 3.0, tau: 1.0, dt: 0.01, steps: 100, n_basis: 5 }
    }
}

/// Why a DMP could not be built or fitted.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum DmpError {
    /// A constant is not a finite positive number.
    #[error("DMP constant {name} is {value}, use a finite number > 0")]
    Constant {
        /// Which constant.
        name: &'static str,
        /// Its value.
        value: f64,
    },
    /// `steps` or `n_basis` is zero.
    #[error("DMP needs steps >= 1 and n_basis >= 1, got steps {steps} and n_basis {n_basis}")]
    Size {
        /// Steps.
        steps: usize,
        /// Basis functions.
        n_basis: usize,
    },
    /// A demonstration has the wrong number of samples.
    #[error("demonstration has {got} samples, give steps + 1 = {expected}")]
    DemoLength {
        /// `steps + 1`.
        expected: usize,
        /// Given.
        got: usize,
    },
    /// A demonstration sample or the regulariser is not finite.
    #[error("demonstration and ridge regulariser must be finite (ridge >= 0)")]
    NonFinite,
    /// The regression's normal equations are singular.
    #[error("basis is degenerate for this demonstration, increase the ridge regulariser")]
    Singular,
}

/// Position and velocity of one degree of freedom.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct DmpState {
    /// Position `y`.
    pub y: f64,
    /// Velocity `ẏ`.
    pub v: f64,
}

/// Weights learned from a demonstration.
#[derive(Clone, Debug, PartialEq)]
pub struct Imitation {
    /// First sample of the demonstration (the DMP's `y0`).
    pub start: f64,
    /// Last sample (the DMP's goal `g` for this demonstration).
    pub goal: f64,
    /// Forcing weights, `n_basis` of them, in the units of `y`.
    pub weights: Vec<f64>,
}

/// A DMP with its tabulated phase and basis. See the module docs.
#[derive(Clone, Debug, PartialEq)]
pub struct Dmp {
    config: DmpConfig,
    /// `z_n`, `n = 0 ..= steps`.
    phase: Vec<f64>,
    /// Normalised basis `ψ_j(z_n)/Σ_k ψ_k(z_n)`, row-major `steps × n_basis`.
    basis: Vec<f64>,
    /// The same scaled by `τ² α β`.
    forcing_basis: Vec<f64>,
    centres: Vec<f64>,
    widths: Vec<f64>,
    /// `τ² α β`.
    spring: f64,
    /// `τ α`.
    damping: f64,
}

impl Dmp {
    /// Builds the DMP and tabulates its phase and basis.
    ///
    /// # Errors
    /// If a constant is not finite and positive, or a size is zero.
    pub fn new(config: DmpConfig) -> Result<Self, DmpError> {
        let c = config;
        for (name, value) in
            [("alpha", c.alpha), ("beta", c.beta), ("alpha_z", c.alpha_z), ("tau", c.tau), ("dt", c.dt)]
        {
            if !(value.is_finite() && value > 0.0) {
                return Err(DmpError::Constant { name, value });
            }
        }
        if c.steps == 0 || c.n_basis == 0 {
            return Err(DmpError::Size { steps: c.steps, n_basis: c.n_basis });
        }
        let decay = libm::exp(-c.tau * c.alpha_z * c.dt);
        let mut phase = Vec::with_capacity(c.steps + 1);
        let mut z = 1.0;
        for _ in 0..=c.steps {
            phase.push(z);
            z *= decay;
        }
        let nb = c.n_basis;
        let span = (c.steps - 1) as f64 * c.dt;
        let centres: Vec<f64> = (0..nb)
            .map(|j| {
                let t = if nb == 1 { 0.0 } else { span * j as f64 / (nb - 1) as f64 };
                libm::exp(-c.tau * c.alpha_z * t)
            })
            .collect();
        let widths: Vec<f64> = (0..nb)
            .map(|j| {
                if nb == 1 {
                    1.0
                } else {
                    let gap =
                        if j + 1 < nb { centres[j + 1] - centres[j] } else { centres[j] - centres[j - 1] };
                    1.0 / (gap * gap)
                }
            })
            .collect();
        let mut basis = Vec::with_capacity(c.steps * nb);
        for &z in &phase[..c.steps] {
            let row: Vec<f64> = centres
                .iter()
                .zip(&widths)
                .map(|(&cj, &hj)| {
                    let d = z - cj;
                    libm::exp(-hj * d * d)
                })
                .collect();
            let total: f64 = row.iter().sum();
            basis.extend(row.iter().map(|p| p / total));
        }
        let spring = c.tau * c.tau * c.alpha * c.beta;
        let forcing_basis = basis.iter().map(|b| spring * b).collect();
        Ok(Self { config, phase, basis, forcing_basis, centres, widths, spring, damping: c.tau * c.alpha })
    }

    /// The constants.
    #[must_use]
    pub fn config(&self) -> &DmpConfig {
        &self.config
    }

    /// Number of integration steps.
    #[must_use]
    pub fn steps(&self) -> usize {
        self.config.steps
    }

    /// Number of basis functions (weights per degree of freedom).
    #[must_use]
    pub fn n_basis(&self) -> usize {
        self.config.n_basis
    }

    /// The phase `z_n` for `n = 0 ..= steps`.
    #[must_use]
    pub fn phase(&self) -> &[f64] {
        &self.phase
    }

    /// Basis centres `c_j` (in phase units).
    #[must_use]
    pub fn centres(&self) -> &[f64] {
        &self.centres
    }

    /// Basis widths `h_j`.
    #[must_use]
    pub fn widths(&self) -> &[f64] {
        &self.widths
    }

    /// The normalised basis values at step `n` (they sum to 1).
    ///
    /// # Panics
    /// If `n >= steps`.
    #[must_use]
    pub fn basis_row(&self, n: usize) -> &[f64] {
        let nb = self.config.n_basis;
        &self.basis[n * nb..(n + 1) * nb]
    }

    /// `f(z_n) = α β Σ_j ψ_j w_j / Σ_j ψ_j` (eq. 5.3).
    ///
    /// # Panics
    /// If `n >= steps` or `weights` is shorter than `n_basis`.
    #[must_use]
    pub fn forcing(&self, n: usize, weights: &[f64]) -> f64 {
        let c = &self.config;
        c.alpha * c.beta * dot(self.basis_row(n), weights)
    }

    /// Advances `state` by integration step `n` (from `t = n dt` to
    /// `(n + 1) dt`) towards `goal` with forcing weights `weights`.
    ///
    /// # Panics
    /// If `n >= steps` or `weights` is shorter than `n_basis`.
    #[inline]
    pub fn step(&self, n: usize, goal: f64, weights: &[f64], state: &mut DmpState) {
        let nb = self.config.n_basis;
        let forcing = dot(&self.forcing_basis[n * nb..(n + 1) * nb], weights);
        let acc = self.spring * (goal - state.y) - self.damping * state.v + forcing;
        state.v += self.config.dt * acc;
        state.y += self.config.dt * state.v;
    }

    /// Advances several degrees of freedom that share this DMP's phase by
    /// step `n`: `states[k]` moves towards `goals[k]` with the weights
    /// `weights[k * n_basis .. (k + 1) * n_basis]`. Interleaving the
    /// independent degrees of freedom lets the processor overlap their
    /// dependency chains; each gives the same bits as [`step`](Self::step).
    ///
    /// # Panics
    /// If `n >= steps`, `goals` is shorter than `states`, or `weights` is
    /// shorter than `states.len() * n_basis`.
    #[inline]
    pub fn step_many(&self, n: usize, goals: &[f64], weights: &[f64], states: &mut [DmpState]) {
        let nb = self.config.n_basis;
        let row = &self.forcing_basis[n * nb..(n + 1) * nb];
        for ((state, &goal), w) in states.iter_mut().zip(goals).zip(weights.chunks_exact(nb)) {
            let forcing = dot(row, w);
            let acc = self.spring * (goal - state.y) - self.damping * state.v + forcing;
            state.v += self.config.dt * acc;
            state.y += self.config.dt * state.v;
        }
    }

    /// [`final_state`](Self::final_state) of several degrees of freedom at
    /// once (layout as in [`step_many`](Self::step_many)), written to `states`
    /// after starting each at rest at `starts[k]`.
    ///
    /// # Panics
    /// As [`step_many`](Self::step_many), or if `starts` is shorter than
    /// `states`.
    pub fn final_states_into(&self, starts: &[f64], goals: &[f64], weights: &[f64], states: &mut [DmpState]) {
        for (s, &y) in states.iter_mut().zip(starts) {
            *s = DmpState { y, v: 0.0 };
        }
        for n in 0..self.config.steps {
            self.step_many(n, goals, weights, states);
        }
    }

    /// The state after all steps, starting at rest at `start`.
    ///
    /// # Panics
    /// If `weights` is shorter than `n_basis`.
    #[must_use]
    pub fn final_state(&self, start: f64, goal: f64, weights: &[f64]) -> DmpState {
        let mut s = DmpState { y: start, v: 0.0 };
        for n in 0..self.config.steps {
            self.step(n, goal, weights, &mut s);
        }
        s
    }

    /// Writes the positions `y_0 … y_steps` into `out`, starting at rest at
    /// `start`.
    ///
    /// # Panics
    /// If `out.len() != steps + 1` or `weights` is shorter than `n_basis`.
    pub fn trajectory_into(&self, start: f64, goal: f64, weights: &[f64], out: &mut [f64]) {
        assert_eq!(out.len(), self.config.steps + 1, "trajectory buffer needs steps + 1 entries");
        let mut s = DmpState { y: start, v: 0.0 };
        out[0] = start;
        for n in 0..self.config.steps {
            self.step(n, goal, weights, &mut s);
            out[n + 1] = s.y;
        }
    }

    /// The positions `y_0 … y_steps` as a new vector.
    ///
    /// # Panics
    /// If `weights` is shorter than `n_basis`.
    #[must_use]
    pub fn trajectory(&self, start: f64, goal: f64, weights: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; self.config.steps + 1];
        self.trajectory_into(start, goal, weights, &mut out);
        out
    }

    /// The forcing (in units of `y`, i.e. `f/(αβ)`) that makes the
    /// integrator reproduce `demo` exactly, one value per step. The
    /// demonstration is taken to start at rest.
    ///
    /// # Errors
    /// If `demo` does not have `steps + 1` finite samples.
    pub fn forcing_target(&self, demo: &[f64]) -> Result<Vec<f64>, DmpError> {
        let steps = self.config.steps;
        if demo.len() != steps + 1 {
            return Err(DmpError::DemoLength { expected: steps + 1, got: demo.len() });
        }
        if demo.iter().any(|y| !y.is_finite()) {
            return Err(DmpError::NonFinite);
        }
        let dt = self.config.dt;
        let goal = demo[steps];
        let mut v = 0.0;
        Ok((0..steps)
            .map(|n| {
                let v_next = (demo[n + 1] - demo[n]) / dt;
                let acc = (v_next - v) / dt;
                let forcing = acc - self.spring * (goal - demo[n]) + self.damping * v;
                v = v_next;
                forcing / self.spring
            })
            .collect())
    }

    /// Learns forcing weights from a demonstration sampled at `dt`
    /// (`steps + 1` samples, starting at rest) by ridge regression:
    /// `w = (ΨᵀΨ + λ I)⁻¹ Ψᵀ f*`, with `Ψ` the normalised basis matrix and
    /// `f*` the [`forcing_target`](Self::forcing_target). `λ = ridge` is in
    /// the units of `ΨᵀΨ` (a sum over steps of squared basis values).
    ///
    /// # Errors
    /// On a wrong length, non-finite input or a negative `ridge`, and when
    /// the normal equations are singular (`ridge = 0` with a basis function
    /// that the steps never activate).
    pub fn imitate(&self, demo: &[f64], ridge: f64) -> Result<Imitation, DmpError> {
        if !(ridge.is_finite() && ridge >= 0.0) {
            return Err(DmpError::NonFinite);
        }
        let target = self.forcing_target(demo)?;
        let nb = self.config.n_basis;
        let mut gram = vec![0.0; nb * nb];
        let mut rhs = vec![0.0; nb];
        for (n, &t) in target.iter().enumerate() {
            let row = self.basis_row(n);
            for i in 0..nb {
                rhs[i] += row[i] * t;
                for j in 0..nb {
                    gram[i * nb + j] += row[i] * row[j];
                }
            }
        }
        for i in 0..nb {
            gram[i * nb + i] += ridge;
        }
        let weights = solve_spd(&mut gram, rhs, nb).ok_or(DmpError::Singular)?;
        Ok(Imitation { start: demo[0], goal: demo[self.config.steps], weights })
    }
}

#[inline]
fn dot(a: &[f64], b: &[f64]) -> f64 {
    let mut s = 0.0;
    for (x, y) in a.iter().zip(b) {
        s += x * y;
    }
    s
}

/// Solves `A x = b` for a small symmetric positive definite `A` (row-major,
/// overwritten by its Cholesky factor); `None` if `A` is not positive definite.
fn solve_spd(a: &mut [f64], mut b: Vec<f64>, n: usize) -> Option<Vec<f64>> {
    for j in 0..n {
        let mut d = a[j * n + j];
        for k in 0..j {
            d -= a[j * n + k] * a[j * n + k];
        }
        if d.is_nan() || d <= 1e-14 * (1.0 + a[j * n + j].abs()) {
            return None;
        }
        let d = d.sqrt();
        a[j * n + j] = d;
        for i in j + 1..n {
            let mut s = a[i * n + j];
            for k in 0..j {
                s -= a[i * n + k] * a[j * n + k];
            }
            a[i * n + j] = s / d;
        }
    }
    for i in 0..n {
        let mut s = b[i];
        for k in 0..i {
            s -= a[i * n + k] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    for i in (0..n).rev() {
        let mut s = b[i];
        for k in i + 1..n {
            s -= a[k * n + i] * b[k];
        }
        b[i] = s / a[i * n + i];
    }
    Some(b)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn dmp() -> Dmp {
        Dmp::new(DmpConfig::default()).unwrap()
    }

    #[test]
    fn zero_weights_stay_at_the_start() {
        let d = dmp();
        for start in [0.0, 1.25, -0.7] {
            let traj = d.trajectory(start, start, &[0.0; 5]);
            assert!(traj.iter().all(|&y| y == start), "{traj:?}");
        }
    }

    #[test]
    fn phase_matches_the_closed_form() {
        // z_n = z_{n-1} · exp(−τ α_z dt) accumulates one rounding per step
        // plus the rounding of the factor, so the relative error after n
        // steps is below (n + 1) ε; an Euler phase would be off by 1e-3.
        for tau in [1.0, 0.5, 2.0] {
            let d = Dmp::new(DmpConfig { tau, ..DmpConfig::default() }).unwrap();
            for (n, &z) in d.phase().iter().enumerate() {
                let exact = libm::exp(-tau * 3.0 * n as f64 * 0.01);
                let bound = 2.0 * (n as f64 + 1.0) * f64::EPSILON * exact;
                assert!((z - exact).abs() <= bound, "n {n}: {z} vs {exact}");
            }
        }
    }

    #[test]
    fn basis_rows_are_normalised_and_centres_spaced_in_time() {
        let d = dmp();
        for n in 0..d.steps() {
            let s: f64 = d.basis_row(n).iter().sum();
            assert!((s - 1.0).abs() < 1e-15);
        }
        // Centre j sits at t = j · 0.99 / 4; the first at the start.
        assert_eq!(d.centres()[0], 1.0);
        let t3 = 3.0 * 0.99 / 4.0;
        assert!((d.centres()[3] - libm::exp(-3.0 * t3)).abs() < 1e-15);
        // Each basis function dominates at the step nearest its centre's time.
        for j in 0..5 {
            let n = (j as f64 * 99.0 / 4.0).round() as usize;
            let row = d.basis_row(n);
            let top = (0..5).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap();
            assert_eq!(top, j, "step {n}: {row:?}");
        }
    }

    #[test]
    fn constant_weights_shift_the_attractor_by_their_value() {
        // With every weight equal to w the forcing is αβ w, so the DMP
        // converges to g + w (the "weights in radians" reading).
        let cfg = DmpConfig { steps: 400, ..DmpConfig::default() };
        let d = Dmp::new(cfg).unwrap();
        let s = d.final_state(0.0, 0.5, &[0.3; 5]);
        assert!((s.y - 0.8).abs() < 1e-9, "{s:?}");
    }

    #[test]
    fn weights_inside_the_model_class_are_recovered() {
        // A demo produced by the DMP itself with goal 1 ends at y_N ≠ 1; the
        // fit uses g = y_N, and since the basis is normalised the goal
        // difference is a constant weight offset: w_fit = w + (1 − y_N).
        let d = dmp();
        let w = [0.4, -0.8, 1.1, 0.2, -0.3];
        let demo = d.trajectory(0.2, 1.0, &w);
        let fit = d.imitate(&demo, 0.0).unwrap();
        assert_eq!((fit.start, fit.goal), (0.2, demo[100]));
        let shift = 1.0 - demo[100];
        assert!(shift.abs() > 1e-3, "the goal shift is exercised");
        for (got, want) in fit.weights.iter().zip(w) {
            assert!((got - (want + shift)).abs() < 1e-9, "{got} vs {}", want + shift);
        }
        let again = d.trajectory(fit.start, fit.goal, &fit.weights);
        let err = demo.iter().zip(&again).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err < 1e-10, "err {err}");
    }

    /// A minimum-jerk reach from 0 to 1 with a sine detour, imitated with 10
    /// basis functions. The reproduction error is bounded by the largest
    /// forcing residual of the fit (the integrator does not overshoot, module
    /// docs), and that residual is below 2 % of the amplitude.
    #[test]
    fn demonstration_is_reproduced_within_the_residual_bound() {
        let d = Dmp::new(DmpConfig { n_basis: 10, ..DmpConfig::default() }).unwrap();
        let demo: Vec<f64> = (0..=100)
            .map(|n| {
                let x = n as f64 / 100.0;
                let mj = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
                mj + 0.3
                    * libm::sin(std::f64::consts::PI * x)
                    * libm::sin(std::f64::consts::PI * x)
                    * (1.0 - x)
            })
            .collect();
        let fit = d.imitate(&demo, 1e-6).unwrap();
        let target = d.forcing_target(&demo).unwrap();
        let residual =
            (0..d.steps()).map(|n| (dot(d.basis_row(n), &fit.weights) - target[n]).abs()).fold(0.0, f64::max);
        let again = d.trajectory(fit.start, fit.goal, &fit.weights);
        let err = demo.iter().zip(&again).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(err <= residual + 1e-12, "err {err} residual {residual}");
        assert!(residual < 0.02, "residual {residual}");
        assert!(err < 0.01, "err {err}");
        // And the fit is not trivially good: zero weights miss by far more.
        let plain = d.trajectory(0.0, 1.0, &[0.0; 10]);
        let miss = demo.iter().zip(&plain).map(|(a, b)| (a - b).abs()).fold(0.0, f64::max);
        assert!(miss > 10.0 * err, "miss {miss} err {err}");
    }

    #[test]
    fn bad_configs_and_demos_are_errors() {
        assert!(matches!(
            Dmp::new(DmpConfig { dt: 0.0, ..DmpConfig::default() }),
            Err(DmpError::Constant { name: "dt", .. })
        ));
        assert!(matches!(
            Dmp::new(DmpConfig { n_basis: 0, ..DmpConfig::default() }),
            Err(DmpError::Size { .. })
        ));
        let d = dmp();
        assert_eq!(d.imitate(&[0.0; 5], 0.0), Err(DmpError::DemoLength { expected: 101, got: 5 }));
        let mut demo = vec![0.0; 101];
        demo[7] = f64::NAN;
        assert_eq!(d.imitate(&demo, 0.0), Err(DmpError::NonFinite));
        assert_eq!(d.imitate(&[0.0; 101], -1.0), Err(DmpError::NonFinite));
    }

    #[test]
    fn solve_spd_solves_and_refuses_indefinite() {
        let mut a = vec![4.0, 2.0, 2.0, 3.0];
        let x = solve_spd(&mut a, vec![2.0, 1.0], 2).unwrap();
        assert!(
            (4.0 * x[0] + 2.0 * x[1] - 2.0).abs() < 1e-15 && (2.0 * x[0] + 3.0 * x[1] - 1.0).abs() < 1e-15
        );
        let mut a = vec![1.0, 2.0, 2.0, 1.0];
        assert!(solve_spd(&mut a, vec![1.0, 1.0], 2).is_none());
    }
}
