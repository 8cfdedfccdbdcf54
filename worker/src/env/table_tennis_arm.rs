//! `table-tennis-arm`: the table-tennis task played by a 7-joint arm on an
//! x–y rail base, whose racket pose follows from its joints (thesis §5.1).
//!
//! Everything about the ball (launch, flight with drag, table bounce, the
//! context box of launch velocities), the racket's rubber (restitution 0.8,
//! grip 0.2), the return's landing and the reward (eq.
//! 5.4, target `(0.9, 0)`, `c = 1.2` m) is the `table-tennis` task's: see
//! [`super::table_tennis`], whose frame this module shares (metres, origin at
//! the centre of the table surface, `x` towards the launcher, `z` up). What
//! differs is the racket.
//!
//! **Arm.** The kinematics of the 7-DoF Barrett WAM, from its user's manual
//! (Barrett Technology, *WAM Arm User's Manual*, document D1001, 2008:
//! Table 5, frame parameters in the standard Denavit–Hartenberg convention
//! of Spong, Hutchinson and Vidyasagar, and Table 6, joint limits):
//!
//! | joint | a (m)  | α     | d (m) | limits (rad)   |
//! |------:|-------:|------:|------:|----------------|
//! | 1     | 0      | −π/2  | 0     | [−2.6, 2.6]    |
//! | 2     | 0      | π/2   | 0     | [−2.0, 2.0]    |
//! | 3     | 0.045  | −π/2  | 0.55  | [−2.8, 2.8]    |
//! | 4     | −0.045 | π/2   | 0     | [−0.9, 3.1]    |
//! | 5     | 0      | −π/2  | 0.3   | [−4.76, 1.24]  |
//! | 6     | 0      | π/2   | 0     | [−1.6, 1.6]    |
//! | 7     | 0      | 0     | 0.06  | [−3.0, 3.0]    |
//!
//! Link `i` is `Rot_z(q_i) Trans_z(d_i) Trans_x(a_i) Rot_x(α_i)`. The base
//! frame (joints 1 and 2 meet at its origin) sits [`BASE_HEIGHT`] = 0.5 m
//! above the table surface, axes parallel to the table's, on a rail carriage
//! that moves it in `x ∈ [−2.4, −1.8]` and `y ∈ [−0.6, 0.6]` (behind the
//! robot's end of the table, which is at `x = −1.37`). The WAM is mounted
//! upright on a stand, as in a lab; the shoulder height puts the table's end
//! within the reach of a forehand.
//!
//! **Racket.** A disc the size of a typical blade ([`RACKET_RADIUS`] =
//! 0.075 m; the `table-tennis` task's is larger, 0.1 m, because its racket
//! has only three degrees of freedom to find the ball with), fixed to the
//! flange: its centre [`TOOL_OFFSET`] = 0.3 m along
//! the flange's `z` axis (handle and adaptor), its face normal the flange's
//! `x` axis. Position *and orientation* come from the forward kinematics of
//! the nine degrees of freedom (two rails, seven joints), so the direction
//! of a return depends on the action through the arm's posture, not on a
//! fixed normal.
//!
//! **Stroke.** One DMP per degree of freedom ([`crate::dmp`], thesis
//! constants, 10 basis functions, `dt = 0.01 s`, 1 s) imitated by ridge
//! regression (`λ = 10⁻⁶`) from [`demo_stroke`], a forehand built in joint
//! space: a minimum-jerk swing over `[0.35, 0.95]` s from [`DEMO_START`] to
//! [`DEMO_END`] (rails from `(−2.0, −0.05)` to `(−2.0, 0.05)`), with a
//! backswing before it (the joints drawn back by 15 % of the swing, the
//! carriage by 0.1 m in `x`). The two postures were found by a damped
//! least-squares inverse kinematics, so that the racket goes from
//! `(−1.83, −0.36, 0.08)` low behind to `(−1.23, 0.38, 0.46)` high in front
//! and, half-way, passes `(−1.5, 0, 0.2)` facing the ball, its normal
//! `(0.98, 0, 0.2)`: the middle of where the balls of the context box cross
//! the table's end. Along the swing the face turns from the right to the
//! left and opens upwards, as a forehand's does. Each joint stays within its
//! limits during the simulation (a joint that reaches a limit stops there,
//! like at a mechanical stop); the carriage within the rails.
//!
//! **Action.** The nine DMP goals `(rail x, rail y, q1 … q7)`: the stroke's
//! end posture, bounded by the rails and the joint limits. Changing the
//! rail goals moves the whole swing; changing a joint's goal bends the swing
//! and turns the face, so where, when and in which direction the ball is met
//! all depend on the action.
//!
//! **Hit.** As in `table-tennis`, with the racket's plane and velocity taken
//! from the poses at both ends of a step: the ball crosses the plane when its
//! signed distance to it changes sign within the step (the normal at each
//! end of the step), the crossing point and time by linear interpolation,
//! the normal there interpolated and renormalised, the racket velocity the
//! step's finite difference of the racket centre.

use super::table_tennis::{
    Ball, BallPhysics, Hit, NAMES, Rally, TableTennisConfig, dot3, lerp3, norm, reflect, sub3,
};
use super::{BoxBounds, Env, EnvError, Outcome, check_inputs};
use crate::dmp::{Dmp, DmpConfig, DmpState};

/// Denavit–Hartenberg parameters `(a, α, d)` of the WAM's seven links (m,
/// rad), from the manual cited in the module docs.
pub const WAM_DH: [(f64, f64, f64); 7] = [
    (0.0, -std::f64::consts::FRAC_PI_2, 0.0),
    (0.0, std::f64::consts::FRAC_PI_2, 0.0),
    (0.045, -std::f64::consts::FRAC_PI_2, 0.55),
    (-0.045, std::f64::consts::FRAC_PI_2, 0.0),
    (0.0, -std::f64::consts::FRAC_PI_2, 0.3),
    (0.0, std::f64::consts::FRAC_PI_2, 0.0),
    (0.0, 0.0, 0.06),
];

/// Lower joint limits (rad).
pub const JOINT_LOW: [f64; 7] = [-2.6, -2.0, -2.8, -0.9, -4.76, -1.6, -3.0];
/// Upper joint limits (rad).
pub const JOINT_HIGH: [f64; 7] = [2.6, 2.0, 2.8, 3.1, 1.24, 1.6, 3.0];
/// Lower ends of the rails `(x, y)` (m).
pub const RAIL_LOW: [f64; 2] = [-2.4, -0.6];
/// Upper ends of the rails `(x, y)` (m).
pub const RAIL_HIGH: [f64; 2] = [-1.8, 0.6];
/// Height of the base frame above the table surface (m).
pub const BASE_HEIGHT: f64 = 0.5;
/// Distance of the racket's centre from the flange along its `z` axis (m).
pub const TOOL_OFFSET: f64 = 0.3;

/// Radius of the racket's face (m): a typical blade, about 15 cm across.
pub const RACKET_RADIUS: f64 = 0.075;

/// Degrees of freedom: two rails, then seven joints.
pub const DOF: usize = 9;

/// The demonstration's start posture `(rail x, rail y, q1 … q7)`.
pub const DEMO_START: [f64; DOF] =
    [-2.0, -0.05, -1.457_597, 1.236_645, 0.767_514, 2.501_426, -1.785_271, 0.803_179, -2.451_341];
/// The demonstration's end posture; the action box's demonstrated goal.
pub const DEMO_END: [f64; DOF] =
    [-2.0, 0.05, -0.352_159, 0.996_569, 0.853_087, 2.051_528, -0.500_140, -0.645_706, -2.536_948];

/// The racket's pose.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RacketPose {
    /// Centre (m).
    pub centre: [f64; 3],
    /// Unit face normal.
    pub normal: [f64; 3],
}

/// The racket's pose for a configuration `(rail x, rail y, q1 … q7)`.
#[must_use]
pub fn forward_kinematics(x: &[f64; DOF]) -> RacketPose {
    // Rotation (row-major) and translation of the flange in the table frame.
    let mut r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let mut p = [x[0], x[1], BASE_HEIGHT];
    for (i, &(a, alpha, d)) in WAM_DH.iter().enumerate() {
        let (st, ct) = (libm::sin(x[2 + i]), libm::cos(x[2 + i]));
        let (sa, ca) = (libm::sin(alpha), libm::cos(alpha));
        // Link transform A = [[ct, −st ca, st sa, a ct], [st, ct ca, −ct sa, a st], [0, sa, ca, d]].
        let link = [[ct, -st * ca, st * sa], [st, ct * ca, -ct * sa], [0.0, sa, ca]];
        let offset = [a * ct, a * st, d];
        for k in 0..3 {
            p[k] += r[k][0] * offset[0] + r[k][1] * offset[1] + r[k][2] * offset[2];
        }
        let mut next = [[0.0; 3]; 3];
        for (row, out) in r.iter().zip(next.iter_mut()) {
            for (c, o) in out.iter_mut().enumerate() {
                *o = row[0] * link[0][c] + row[1] * link[1][c] + row[2] * link[2][c];
            }
        }
        r = next;
    }
    let centre = [p[0] + TOOL_OFFSET * r[0][2], p[1] + TOOL_OFFSET * r[1][2], p[2] + TOOL_OFFSET * r[2][2]];
    RacketPose { centre, normal: [r[0][0], r[1][0], r[2][0]] }
}

/// The demonstration at time `t` (s): `(rail x, rail y, q1 … q7)`.
#[must_use]
pub fn demo_stroke(t: f64) -> [f64; DOF] {
    let (t0, t1) = (0.35, 0.95);
    let x = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
    let mj = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
    let bump = if t < 0.6 {
        let s = libm::sin(std::f64::consts::PI * t / 0.6);
        s * s
    } else {
        0.0
    };
    let mut q = [0.0; DOF];
    for i in 0..DOF {
        q[i] = DEMO_START[i] + (DEMO_END[i] - DEMO_START[i]) * mj;
        if i >= 2 {
            q[i] -= 0.15 * (DEMO_END[i] - DEMO_START[i]) * bump;
        }
    }
    q[0] -= 0.1 * bump;
    q
}

/// The `table-tennis-arm` task. See the module docs.
#[derive(Clone, Debug)]
pub struct TableTennisArm {
    table: TableTennisConfig,
    physics: BallPhysics,
    dmp: Dmp,
    /// Learned forcing weights, `DOF × n_basis`.
    weights: Vec<f64>,
    start: [f64; DOF],
    goal: [f64; DOF],
    low: [f64; DOF],
    high: [f64; DOF],
    context: BoxBounds,
    action: BoxBounds,
}

impl Default for TableTennisArm {
    fn default() -> Self {
        Self::new()
    }
}

impl TableTennisArm {
    /// The task with the `table-tennis` ball and reward constants.
    #[must_use]
    pub fn new() -> Self {
        let table = TableTennisConfig::default();
        let dmp = Dmp::new(DmpConfig { n_basis: 10, ..DmpConfig::default() }).expect("valid DMP constants");
        let samples: Vec<[f64; DOF]> =
            (0..=dmp.steps()).map(|n| demo_stroke(n as f64 * table.dmp.dt)).collect();
        let mut weights = Vec::with_capacity(DOF * dmp.n_basis());
        let mut start = [0.0; DOF];
        let mut goal = [0.0; DOF];
        for dof in 0..DOF {
            let demo: Vec<f64> = samples.iter().map(|q| q[dof]).collect();
            let fit = dmp.imitate(&demo, table.ridge).expect("the demonstration is imitable");
            start[dof] = fit.start;
            goal[dof] = fit.goal;
            weights.extend_from_slice(&fit.weights);
        }
        let mut low = [0.0; DOF];
        let mut high = [0.0; DOF];
        low[..2].copy_from_slice(&RAIL_LOW);
        high[..2].copy_from_slice(&RAIL_HIGH);
        low[2..].copy_from_slice(&JOINT_LOW);
        high[2..].copy_from_slice(&JOINT_HIGH);
        let action = BoxBounds::new(low.to_vec(), high.to_vec()).expect("finite limits");
        let context =
            BoxBounds::new(table.context_low.to_vec(), table.context_high.to_vec()).expect("finite box");
        let physics =
            BallPhysics::new(table.gravity, table.drag, table.table_restitution, table.table_tangential);
        Self { table, physics, dmp, weights, start, goal, low, high, context, action }
    }

    /// The demonstration's end posture as the DMPs learned it (the goal that
    /// replays the demonstration).
    #[must_use]
    pub fn demo_goal(&self) -> [f64; DOF] {
        self.goal
    }

    /// Postures `0 ..= steps` for a goal, within the limits (for plots and
    /// tests).
    #[must_use]
    pub fn trajectory(&self, goal: &[f64; DOF]) -> Vec<[f64; DOF]> {
        let mut state = self.start.map(|y| DmpState { y, v: 0.0 });
        let mut out = Vec::with_capacity(self.dmp.steps() + 1);
        out.push(self.start);
        for step in 0..self.dmp.steps() {
            out.push(self.advance(step, goal, &mut state));
        }
        out
    }

    /// One DMP step of every degree of freedom, stopped at the limits.
    fn advance(&self, step: usize, goal: &[f64; DOF], state: &mut [DmpState; DOF]) -> [f64; DOF] {
        self.dmp.step_many(step, goal, &self.weights, state);
        let mut q = [0.0; DOF];
        for i in 0..DOF {
            if state[i].y < self.low[i] || state[i].y > self.high[i] {
                state[i] = DmpState { y: state[i].y.clamp(self.low[i], self.high[i]), v: 0.0 };
            }
            q[i] = state[i].y;
        }
        q
    }

    /// Simulates one episode without checking inputs (`context` = launch
    /// `(vx, vy)`, `goal` = the nine DMP goals).
    #[must_use]
    pub fn simulate(&self, context: &[f64; 2], goal: &[f64; DOF]) -> Rally {
        let cfg = &self.table;
        let dt = cfg.dmp.dt;
        let mut ball = Ball { p: cfg.launch_position, v: [context[0], context[1], cfg.launch_vz] };
        let mut state = self.start.map(|y| DmpState { y, v: 0.0 });
        let mut pose = forward_kinematics(&self.start);
        let mut min_distance = norm(&sub3(&ball.p, &pose.centre));
        let mut hit = None;
        for step in 0..self.dmp.steps() {
            let next_pose = forward_kinematics(&self.advance(step, goal, &mut state));
            let (next, _) = self.physics.step(&ball, dt);
            let d0 = dot3(&sub3(&ball.p, &pose.centre), &pose.normal);
            let d1 = dot3(&sub3(&next.p, &next_pose.centre), &next_pose.normal);
            if d0 > 0.0 && d1 <= 0.0 {
                let f = d0 / (d0 - d1);
                let pb = lerp3(&ball.p, &next.p, f);
                let pr = lerp3(&pose.centre, &next_pose.centre, f);
                let gap = norm(&sub3(&pb, &pr));
                min_distance = min_distance.min(gap);
                let m = lerp3(&pose.normal, &next_pose.normal, f);
                let len = norm(&m);
                if gap <= RACKET_RADIUS && len > 0.0 {
                    let n = [m[0] / len, m[1] / len, m[2] / len];
                    let vb = lerp3(&ball.v, &next.v, f);
                    let d = sub3(&next_pose.centre, &pose.centre);
                    let vr = [d[0] / dt, d[1] / dt, d[2] / dt];
                    let out = reflect(&vb, &vr, &n, cfg.racket_restitution, cfg.racket_grip);
                    hit = Some(Hit::in_step(step, f, dt, pb, vb, vr, out));
                    break;
                }
            }
            ball = next;
            pose = next_pose;
            min_distance = min_distance.min(norm(&sub3(&ball.p, &pose.centre)));
        }
        self.physics.rally(min_distance, hit, dt, cfg.return_time_limit)
    }

    /// Eq. 5.4 for a rally, with the `table-tennis` target and bonus.
    #[must_use]
    pub fn reward(&self, rally: &Rally) -> f64 {
        rally.reward(self.table.target, self.table.hit_bonus)
    }
}

impl Env for TableTennisArm {
    fn task_id(&self) -> &str {
        "table-tennis-arm"
    }

    fn context_bounds(&self) -> &BoxBounds {
        &self.context
    }

    fn action_dim(&self) -> usize {
        DOF
    }

    fn action_bounds(&self) -> Option<&BoxBounds> {
        Some(&self.action)
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        NAMES
    }

    /// The demonstrated end posture, with 0.1 m on the rails (the racket's
    /// radius) and 0.05 rad on the joints (about 5 cm at the racket).
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        let mut std = vec![0.05; DOF];
        std[0] = 0.1;
        std[1] = 0.1;
        (self.goal.to_vec(), std)
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        check_inputs(self, context, action)?;
        let mut goal = [0.0; DOF];
        goal.copy_from_slice(action);
        let rally = self.simulate(&[context[0], context[1]], &goal);
        Ok(rally.outcome(self.reward(&rally)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: &[f64; 3], b: &[f64; 3], tol: f64) -> bool {
        (0..3).all(|i| (a[i] - b[i]).abs() <= tol)
    }

    #[test]
    fn the_zero_posture_points_straight_up() {
        // At q = 0 the WAM stands upright: joint 3's offset a = 0.045 m is
        // taken back by joint 4's −0.045 m, so the flange is 0.55 + 0.3 +
        // 0.06 m above the base and the racket 0.3 m further up; the flange's
        // x axis is the base's.
        let mut x = [0.0; DOF];
        x[0] = -2.0;
        x[1] = 0.25;
        let pose = forward_kinematics(&x);
        assert!(
            close(&pose.centre, &[-2.0, 0.25, BASE_HEIGHT + 0.55 + 0.3 + 0.06 + TOOL_OFFSET], 1e-12),
            "{pose:?}"
        );
        assert!(close(&pose.normal, &[1.0, 0.0, 0.0], 1e-12), "{pose:?}");
    }

    #[test]
    fn hand_computed_poses() {
        use std::f64::consts::FRAC_PI_2;
        // Joint 1 by +90° turns the whole upright arm about z: the face
        // normal goes from +x to +y, the centre stays on the axis.
        let mut x = [0.0; DOF];
        x[0] = -2.0;
        x[2] = FRAC_PI_2;
        let pose = forward_kinematics(&x);
        assert!(close(&pose.normal, &[0.0, 1.0, 0.0], 1e-12), "{pose:?}");
        assert!(close(&pose.centre, &[-2.0, 0.0, BASE_HEIGHT + 1.21], 1e-12), "{pose:?}");
        // Shoulder pitch (joint 2) by +90°: in the manual's frames joint 2
        // turns about the base's −y axis (frame 1's z), so +90° tips the
        // upright arm forward: all of it above the shoulder, 1.21 m, now
        // points along +x at the base's height, and the face normal down.
        let mut x = [0.0; DOF];
        x[3] = FRAC_PI_2;
        let pose = forward_kinematics(&x);
        assert!(close(&pose.centre, &[1.21, 0.0, BASE_HEIGHT], 1e-12), "{pose:?}");
        assert!(close(&pose.normal, &[0.0, 0.0, -1.0], 1e-12), "{pose:?}");
        // Elbow (joint 4) by +90° with everything else at 0: the forearm,
        // wrist and racket (0.3 + 0.06 + 0.3 m) turn to +x about the elbow,
        // which sits 0.045 m in +x and 0.55 m up; the forearm's start is
        // taken back by a = −0.045 along the elbow frame's x (now up).
        let mut x = [0.0; DOF];
        x[5] = FRAC_PI_2;
        let pose = forward_kinematics(&x);
        assert!(close(&pose.centre, &[0.045 + 0.66, 0.0, BASE_HEIGHT + 0.55 + 0.045], 1e-12), "{pose:?}");
        assert!(close(&pose.normal, &[0.0, 0.0, -1.0], 1e-12), "{pose:?}");
    }

    #[test]
    fn the_demonstration_passes_the_hitting_point_facing_the_ball() {
        let mid: Vec<f64> = (0..DOF).map(|i| 0.5 * (DEMO_START[i] + DEMO_END[i])).collect();
        let pose = forward_kinematics(&mid.try_into().unwrap());
        assert!(close(&pose.centre, &[-1.5, 0.0, 0.2], 0.01), "{pose:?}");
        assert!(close(&pose.normal, &[0.98, 0.0, 0.2], 0.01), "{pose:?}");
        for q in [DEMO_START, DEMO_END] {
            for i in 0..7 {
                assert!((JOINT_LOW[i]..=JOINT_HIGH[i]).contains(&q[2 + i]), "joint {i}");
            }
        }
    }

    #[test]
    fn the_imitation_replays_the_demonstration() {
        let arm = TableTennisArm::new();
        let traj = arm.trajectory(&arm.demo_goal());
        for (n, q) in traj.iter().enumerate() {
            let demo = demo_stroke(n as f64 * 0.01);
            let (a, b) = (forward_kinematics(q).centre, forward_kinematics(&demo).centre);
            assert!(close(&a, &b, 0.005), "step {n}: {a:?} vs {b:?}");
        }
    }

    #[test]
    fn a_hand_chosen_hit_returns_the_ball_onto_the_table() {
        // A straight ball at the middle of the box, met by the demonstrated
        // stroke with the carriage 0.1 m further forward.
        let arm = TableTennisArm::new();
        let mut goal = arm.demo_goal();
        goal[0] += 0.1;
        let rally = arm.simulate(&[-6.25, 0.0], &goal);
        let hit = rally.hit.expect("the ball is hit");
        assert!(hit.velocity_out[0] > 0.0, "the return flies towards the opponent: {hit:?}");
        let landing = rally.landing.unwrap();
        assert!(landing[0] > 0.0, "it lands on the opponent's side: {landing:?}");
        assert!(arm.reward(&rally) > 0.0);
    }

    #[test]
    fn the_face_decides_where_the_return_goes() {
        // Turning the wrist (q7) at the end of the stroke changes the face,
        // hence the return's direction, with the same contact.
        let arm = TableTennisArm::new();
        let mut goal = arm.demo_goal();
        goal[0] += 0.1;
        let base = arm.simulate(&[-6.25, 0.0], &goal);
        goal[8] += 0.3;
        let turned = arm.simulate(&[-6.25, 0.0], &goal);
        let (a, b) = (base.hit.unwrap().velocity_out, turned.hit.unwrap().velocity_out);
        assert!((a[1] - b[1]).abs() > 0.1, "{a:?} vs {b:?}");
    }

    #[test]
    fn joints_stop_at_their_limits() {
        let arm = TableTennisArm::new();
        let mut goal = arm.demo_goal();
        goal[5] = JOINT_HIGH[3];
        for q in arm.trajectory(&goal) {
            for i in 0..DOF {
                assert!((arm.low[i]..=arm.high[i]).contains(&q[i]), "dof {i}: {}", q[i]);
            }
        }
    }

    #[test]
    fn initial_exploration_hits_some_balls() {
        // With the initial policy a few per cent of episodes must hit, or
        // there is nothing for the learner to start from.
        use curio_proto::{Purpose, StreamKey};
        let arm = TableTennisArm::new();
        let (mean, std) = arm.initial_exploration();
        let mut hits = 0;
        for e in 0..400 {
            let mut s = StreamKey::new(7, 0, 0, Purpose::TEST, e).stream();
            let c = [s.uniform_in(-7.0, -5.5), s.uniform_in(-0.8, 0.8)];
            let mut g = [0.0; DOF];
            for i in 0..DOF {
                g[i] = (mean[i] + std[i] * s.standard_normal()).clamp(arm.low[i], arm.high[i]);
            }
            hits += usize::from(arm.simulate(&c, &g).hit.is_some());
        }
        assert!(hits >= 20, "{hits} of 400 initial episodes hit");
    }
}
