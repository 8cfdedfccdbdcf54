//! `reaching` and `reaching-1d`: a planar 5-link arm reaches for a goal
//! (thesis §5.2).
//!
//! - Links of length 1, base at `(0, 0)`, all joint angles start at 0 (the
//!   arm stretched along `+x`, end effector at `(5, 0)`). Joint `k` is
//!   relative to link `k − 1`, so link `k` points at `θ_1 + … + θ_k`.
//! - One DMP per joint ([`crate::dmp`], `α = 25, β = 6.25, α_z = 3, τ = 1,
//!   dt = 0.01`, 100 steps, 5 basis functions) with `g = y0 = 0`. The action
//!   is the 25 forcing weights in radians, joint-major (`a[5k..5k+5]` drives
//!   joint `k`); there are no action bounds.
//! - Context: the goal, `[0,3]×[−3,3]` for `reaching`; for `reaching-1d` the
//!   goal's `y ∈ [−3,3]` with `x = 1.5` fixed.
//! - Reward at the last step (eq. 5.5): `r = −h aᵀa − ‖ee − goal‖²`,
//!   `h = 10⁻³`.
//!
//! Only the final pose enters the reward, so a rollout integrates the five
//! DMPs and runs the kinematics once.

use super::{BoxBounds, Env, EnvError, Outcome, check_inputs};
use crate::dmp::{Dmp, DmpConfig, DmpState};

/// Number of links (and joints).
pub const LINKS: usize = 5;
/// Action penalty `h` of eq. 5.5.
pub const ACTION_PENALTY: f64 = 1e-3;
/// The goal's `x` in `reaching-1d`.
pub const FIXED_GOAL_X: f64 = 1.5;

const NAMES: &[&str] = &["ee_x", "ee_y", "distance"];

/// The reaching task (2-D or 1-D context). See the module docs.
#[derive(Clone, Debug)]
pub struct Reaching {
    dmp: Dmp,
    context: BoxBounds,
    fixed_x: bool,
}

/// End-effector position of a planar chain of unit links with relative joint
/// angles `angles`, base at the origin.
#[must_use]
pub fn forward_kinematics(angles: &[f64]) -> [f64; 2] {
    let (mut x, mut y, mut theta) = (0.0, 0.0, 0.0);
    for &q in angles {
        theta += q;
        let (s, c) = libm::sincos(theta);
        x += c;
        y += s;
    }
    [x, y]
}

impl Reaching {
    fn with_context(context: BoxBounds, fixed_x: bool) -> Self {
        let dmp = Dmp::new(DmpConfig::default()).expect("default DMP constants are valid");
        Self { dmp, context, fixed_x }
    }

    /// `reaching`: goal `(x, y) ∈ [0,3]×[−3,3]`.
    #[must_use]
    pub fn planar() -> Self {
        Self::with_context(BoxBounds::new(vec![0.0, -3.0], vec![3.0, 3.0]).expect("valid"), false)
    }

    /// `reaching-1d`: goal `(1.5, y)`, `y ∈ [−3,3]`.
    #[must_use]
    pub fn fixed_x() -> Self {
        Self::with_context(BoxBounds::new(vec![-3.0], vec![3.0]).expect("valid"), true)
    }

    /// The joint DMP (shared by all joints).
    #[must_use]
    pub fn dmp(&self) -> &Dmp {
        &self.dmp
    }

    /// The goal a context stands for.
    fn goal(&self, context: &[f64]) -> [f64; 2] {
        if self.fixed_x { [FIXED_GOAL_X, context[0]] } else { [context[0], context[1]] }
    }

    /// Final joint angles for forcing weights `action` (length 25).
    ///
    /// # Panics
    /// If `action` is shorter than 25.
    #[must_use]
    pub fn final_angles(&self, action: &[f64]) -> [f64; LINKS] {
        let mut states = [DmpState { y: 0.0, v: 0.0 }; LINKS];
        self.dmp.final_states_into(&[0.0; LINKS], &[0.0; LINKS], action, &mut states);
        states.map(|s| s.y)
    }
}

impl Env for Reaching {
    fn task_id(&self) -> &str {
        if self.fixed_x { "reaching-1d" } else { "reaching" }
    }

    fn context_bounds(&self) -> &BoxBounds {
        &self.context
    }

    fn action_dim(&self) -> usize {
        LINKS * self.dmp.n_basis()
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        NAMES
    }

    /// Forcing weights around zero (the stretched arm), 0.3 rad wide.
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        let n = self.action_dim();
        (vec![0.0; n], vec![0.3; n])
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        check_inputs(self, context, action)?;
        let goal = self.goal(context);
        let ee = forward_kinematics(&self.final_angles(action));
        let (dx, dy) = (ee[0] - goal[0], ee[1] - goal[1]);
        let dist_sq = dx * dx + dy * dy;
        let penalty: f64 = action.iter().map(|a| a * a).sum();
        let reward = -ACTION_PENALTY * penalty - dist_sq;
        Ok(Outcome::new(reward, NAMES, &[ee[0], ee[1], dist_sq.sqrt()]))
    }
}

#[cfg(test)]
mod tests {
    use std::f64::consts::{FRAC_PI_2, PI};

    use proptest::prelude::*;

    use super::*;

    fn close(a: [f64; 2], b: [f64; 2]) -> bool {
        (a[0] - b[0]).abs() < 1e-12 && (a[1] - b[1]).abs() < 1e-12
    }

    #[test]
    fn kinematics_matches_closed_form_poses() {
        assert_eq!(forward_kinematics(&[0.0; 5]), [5.0, 0.0]);
        assert!(close(forward_kinematics(&[FRAC_PI_2, 0.0, 0.0, 0.0, 0.0]), [0.0, 5.0]));
        // Elbow at the second joint: one link along x, four along y.
        assert!(close(forward_kinematics(&[0.0, FRAC_PI_2, 0.0, 0.0, 0.0]), [1.0, 4.0]));
        // Folded back at the third joint: two links out, three back.
        assert!(close(forward_kinematics(&[0.0, 0.0, PI, 0.0, 0.0]), [-1.0, 0.0]));
        // A square: four right angles bring links 1–4 home, link 5 along x.
        assert!(close(forward_kinematics(&[0.0, FRAC_PI_2, FRAC_PI_2, FRAC_PI_2, FRAC_PI_2]), [1.0, 0.0]));
        // Each link at π/3 more than the last: sum of (cos kπ/3, sin kπ/3), k = 1..5.
        let h = 3f64.sqrt() / 2.0;
        assert!(close(
            forward_kinematics(&[PI / 3.0; 5]),
            [0.5 - 0.5 - 1.0 - 0.5 + 0.5, h + h + 0.0 - h - h]
        ));
    }

    #[test]
    fn zero_action_keeps_the_arm_stretched() {
        let env = Reaching::planar();
        let o = env.rollout(&[3.0, 0.0], &[0.0; 25]).unwrap();
        // ee = (5, 0), goal (3, 0): r = −4.
        assert_eq!(o.reward, -4.0);
        assert_eq!((o.get("ee_x"), o.get("ee_y"), o.get("distance")), (Some(5.0), Some(0.0), Some(2.0)));
    }

    #[test]
    fn reward_matches_eq_5_5_on_hand_computed_cases() {
        let env = Reaching::planar();
        let dmp = env.dmp();
        // Joint 1 gets all weights 0.3, the rest 0: only the first angle moves.
        let mut a = [0.0; 25];
        a[..5].fill(0.3);
        let q1 = dmp.final_state(0.0, 0.0, &[0.3; 5]).y;
        let ee = [5.0 * libm::cos(q1), 5.0 * libm::sin(q1)];
        let goal = [2.0, 1.0];
        let (dx, dy) = (ee[0] - 2.0, ee[1] - 1.0);
        let expected = -1e-3 * 5.0 * 0.09 - (dx * dx + dy * dy);
        let o = env.rollout(&goal, &a).unwrap();
        assert!((o.reward - expected).abs() < 1e-12, "{} vs {expected}", o.reward);
        // After 1 s the attractor offset is ≈ 0.3 (time constant 0.08 s).
        assert!((q1 - 0.3).abs() < 0.01, "q1 = {q1}");
        // reaching-1d puts the goal at (1.5, y).
        let o = Reaching::fixed_x().rollout(&[-1.0], &[0.0; 25]).unwrap();
        assert_eq!(o.reward, -(3.5f64 * 3.5 + 1.0));
    }

    #[test]
    fn final_angles_agree_with_full_trajectories() {
        let env = Reaching::planar();
        let a: Vec<f64> = (0..25).map(|i| libm::sin(i as f64)).collect();
        let q = env.final_angles(&a);
        for (k, &qk) in q.iter().enumerate() {
            let traj = env.dmp().trajectory(0.0, 0.0, &a[5 * k..5 * k + 5]);
            assert_eq!(qk, traj[100]);
        }
    }

    proptest! {
        #[test]
        fn kinematics_stays_within_reach(q in proptest::collection::vec(-10.0f64..10.0, 5)) {
            let ee = forward_kinematics(&q);
            prop_assert!((ee[0] * ee[0] + ee[1] * ee[1]).sqrt() <= 5.0 + 1e-12);
            // Rotating the base rotates the end effector.
            let mut r = q.clone();
            r[0] += FRAC_PI_2;
            let ee2 = forward_kinematics(&r);
            prop_assert!((ee2[0] + ee[1]).abs() < 1e-9 && (ee2[1] - ee[0]).abs() < 1e-9);
        }

        #[test]
        fn rollouts_are_finite_and_bounded_by_the_formula(
            gx in 0.0f64..=3.0, gy in -3.0f64..=3.0,
            a in proptest::collection::vec(-20.0f64..20.0, 25),
        ) {
            let o = Reaching::planar().rollout(&[gx, gy], &a).unwrap();
            prop_assert!(o.reward.is_finite());
            // ‖ee − goal‖ ≤ 5 + ‖goal‖ ≤ 5 + √18.
            let reach = 5.0 + 18f64.sqrt();
            let worst = 1e-3 * a.iter().map(|x| x * x).sum::<f64>() + reach * reach;
            prop_assert!(o.reward <= 0.0 && o.reward >= -worst);
        }
    }
}
