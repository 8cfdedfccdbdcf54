//! `toy`: a fast quadratic task with a non-linear optimum, for tests.
//!
//! Context `s ∈ [−1,1]²`, action `a ∈ R³` (unbounded),
//!
//! ```text
//! a*(s) = (sin(π s₁), cos(π s₂), ½ sin(π (s₁ + s₂)))
//! c(s)  = ½ + 9/2 · ((1 + s₁)/2)²          ∈ [0.5, 5]
//! r     = −c(s) ‖a − a*(s)‖²
//! ```
//!
//! The optimum is not linear in `s` (a linear-Gaussian policy cannot match it
//! everywhere, a local or mixture policy can), and the difficulty `c` grows
//! tenfold from `s₁ = −1` to `s₁ = 1`, so learning progress differs across
//! the context space, which is what ActiveREPS exploits. The best reward is 0.

use std::f64::consts::PI;

use super::{BoxBounds, Env, EnvError, Outcome, check_inputs};

const NAMES: &[&str] = &["distance", "difficulty"];

/// The `toy` task (see the module docs), or `toy-poly`, the same task with
/// polynomials in place of its sines and cosines ([`Toy::polynomial`]).
#[derive(Clone, Debug)]
pub struct Toy {
    context: BoxBounds,
    polynomial: bool,
}

impl Default for Toy {
    fn default() -> Self {
        Self::new()
    }
}

impl Toy {
    /// The task `toy`.
    #[must_use]
    pub fn new() -> Self {
        Self {
            context: BoxBounds::new(vec![-1.0; 2], vec![1.0; 2]).expect("constant bounds are valid"),
            polynomial: false,
        }
    }

    /// `toy-poly`: the toy with polynomials in place of its sines and
    /// cosines,
    ///
    /// ```text
    /// u     = (s₁ + s₂)/2
    /// a*(s) = (s₁(3 − s₁²)/2,  1 − 2 s₂²,  u(3 − u²)/4)
    /// ```
    ///
    /// and the same difficulty, reward and diagnostics. Its arithmetic is
    /// `+ − × ÷ √` only, which IEEE 754 rounds correctly on every platform
    /// and in every language: a port of it to another language that
    /// performs the same operations in the same order gives the same bits,
    /// which `toy`'s `sin` and `cos` do not promise (`libm` here, the C
    /// library in Python). The exec tests run its Python port
    /// (worker/python/examples/toy.py) through `--env-exec` and compare
    /// policy digests with this task.
    #[must_use]
    pub fn polynomial() -> Self {
        Self { polynomial: true, ..Self::new() }
    }

    /// The optimal action `a*(s)` of `toy`.
    #[must_use]
    pub fn optimal_action(s: &[f64; 2]) -> [f64; 3] {
        [libm::sin(PI * s[0]), libm::cos(PI * s[1]), 0.5 * libm::sin(PI * (s[0] + s[1]))]
    }

    /// The optimal action `a*(s)` of `toy-poly`.
    #[must_use]
    pub fn polynomial_optimal_action(s: &[f64; 2]) -> [f64; 3] {
        let u = 0.5 * (s[0] + s[1]);
        [s[0] * (3.0 - s[0] * s[0]) / 2.0, 1.0 - 2.0 * s[1] * s[1], u * (3.0 - u * u) / 4.0]
    }

    /// The difficulty `c(s)`.
    #[must_use]
    pub fn difficulty(s: &[f64; 2]) -> f64 {
        let u = 0.5 * (1.0 + s[0]);
        0.5 + 4.5 * u * u
    }
}

impl Env for Toy {
    fn task_id(&self) -> &str {
        if self.polynomial { "toy-poly" } else { "toy" }
    }

    fn context_bounds(&self) -> &BoxBounds {
        &self.context
    }

    fn action_dim(&self) -> usize {
        3
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        NAMES
    }

    /// Centred on zero, one unit wide: the optimal actions lie in `[-1, 1]³`.
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![0.0; 3], vec![1.0; 3])
    }

    /// The squared distance is summed in action order from 0, the order
    /// a port must follow for the same bits.
    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        check_inputs(self, context, action)?;
        let s = [context[0], context[1]];
        let best =
            if self.polynomial { Self::polynomial_optimal_action(&s) } else { Self::optimal_action(&s) };
        let mut sq = 0.0;
        for (b, a) in best.iter().zip(action) {
            sq += (a - b) * (a - b);
        }
        let c = Self::difficulty(&s);
        Ok(Outcome::new(-c * sq, NAMES, &[sq.sqrt(), c]))
    }
}

/// `toy-non-finite`, for tests of how a run copes with a task that returns
/// NaN or infinite numbers: [`Toy`], except that the reward is NaN where
/// `s₁ > 0.6` and the `distance` diagnostic is infinite where `s₂ < −0.8`
/// (a fifth and a tenth of the context box). Not listed in
/// [`KNOWN_TASKS`](super::KNOWN_TASKS); [`make_env`](super::make_env) knows
/// it so that the learner and its workers run the same task.
#[derive(Clone, Debug, Default)]
pub struct ToyNonFinite {
    toy: Toy,
}

impl ToyNonFinite {
    /// The task.
    #[must_use]
    pub fn new() -> Self {
        Self { toy: Toy::new() }
    }
}

impl Env for ToyNonFinite {
    fn task_id(&self) -> &str {
        "toy-non-finite"
    }

    fn context_bounds(&self) -> &BoxBounds {
        self.toy.context_bounds()
    }

    fn action_dim(&self) -> usize {
        3
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        NAMES
    }

    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        self.toy.initial_exploration()
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        let o = self.toy.rollout(context, action)?;
        let reward = if context[0] > 0.6 { f64::NAN } else { o.reward };
        let distance = if context[1] < -0.8 { f64::INFINITY } else { o.values()[0] };
        Ok(Outcome::new(reward, NAMES, &[distance, o.values()[1]]))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_non_finite_toy_is_the_toy_but_where_it_says() {
        let (toy, odd) = (Toy::new(), ToyNonFinite::new());
        let a = [0.1, 0.2, 0.3];
        let bits =
            |o: Outcome| (o.reward.to_bits(), o.values().iter().map(|v| v.to_bits()).collect::<Vec<_>>());
        assert_eq!(bits(odd.rollout(&[0.0, 0.0], &a).unwrap()), bits(toy.rollout(&[0.0, 0.0], &a).unwrap()));
        assert!(odd.rollout(&[0.7, 0.0], &a).unwrap().reward.is_nan());
        let o = odd.rollout(&[0.0, -0.9], &a).unwrap();
        assert!(o.reward.is_finite() && o.get("distance") == Some(f64::INFINITY));
        assert!(odd.rollout(&[0.0, 1.5], &a).is_err(), "inputs are checked as the toy's");
    }

    #[test]
    fn optimum_scores_zero_and_reward_follows_the_formula() {
        let env = Toy::new();
        let s = [0.5, -0.25];
        let best = Toy::optimal_action(&s);
        assert_eq!(env.rollout(&s, &best).unwrap().reward, 0.0);
        // By hand at s = (0.5, −0.25): a* = (1, cos(−π/4), ½ sin(π/4)),
        // c = 0.5 + 4.5 · 0.75² = 3.03125.
        let h = std::f64::consts::FRAC_1_SQRT_2;
        assert!(
            (best[0] - 1.0).abs() < 1e-15 && (best[1] - h).abs() < 1e-15 && (best[2] - 0.5 * h).abs() < 1e-15
        );
        let a = [best[0] + 0.1, best[1], best[2] - 0.2];
        let o = env.rollout(&s, &a).unwrap();
        assert!((o.reward + 3.03125 * 0.05).abs() < 1e-14, "{o:?}");
        assert_eq!(o.get("difficulty"), Some(3.03125));
        assert!((o.get("distance").unwrap() - 0.05f64.sqrt()).abs() < 1e-15);
    }

    #[test]
    fn the_polynomial_toy_scores_zero_at_its_optimum_and_follows_its_formula() {
        let env = Toy::polynomial();
        assert_eq!(env.task_id(), "toy-poly");
        let s = [0.5, -0.25];
        let best = Toy::polynomial_optimal_action(&s);
        assert_eq!(best, [0.6875, 0.875, 0.125 * (3.0 - 0.015625) / 4.0]);
        assert_eq!(env.rollout(&s, &best).unwrap().reward, 0.0);
        let o = env.rollout(&s, &[best[0] + 0.5, best[1], best[2]]).unwrap();
        assert_eq!(o.reward, -3.03125 * 0.25);
        assert_eq!(o.get("distance"), Some(0.5));
    }

    #[test]
    fn difficulty_varies_tenfold_across_the_context() {
        assert_eq!(Toy::difficulty(&[-1.0, 0.0]), 0.5);
        assert_eq!(Toy::difficulty(&[1.0, 0.0]), 5.0);
    }
}
