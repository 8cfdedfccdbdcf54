//! `table-tennis`: return a launched ball with a racket that follows a
//! learned forehand (thesis §5.1, simplified physics).
//!
//! **Frame.** Metres and seconds; origin at the centre of the table surface,
//! `x` along the table towards the launcher (the opponent's half is `x > 0`,
//! the robot stands behind `x = −1.37`), `y` across, `z` up. The table is
//! 2.74 m × 1.525 m (regulation); the net is not simulated.
//!
//! **Ball.** A point mass launched from `(1.6, 0, 0.35)` (just behind the far
//! end) with velocity `(vx, vy, 0.8)`; the context is `(vx, vy) ∈
//! [−7, −5.5] × [−0.8, 0.8]` m/s. It feels gravity `g = 9.81` and quadratic
//! drag `a = −k ‖v‖ v` with `k = ρ C_d π r² / (2m) = 0.14 /m` (air 1.2 kg/m³,
//! `C_d = 0.5`, 40 mm, 2.7 g), integrated by the explicit midpoint rule at the
//! DMP's `dt = 0.01 s` (exact without drag). On the table it bounces with
//! normal restitution 0.88 (a regulation ball dropped from 30.5 cm returns to
//! about 23 cm) and keeps 0.9 of its horizontal velocity; spin is ignored.
//! With these numbers every context bounces once on the robot's half
//! (`x ∈ [−0.6, −0.18]`) and passes the table's end 0.54–0.71 s after the
//! launch, 0.15–0.23 m above it: fast balls arrive early and rising, slow ones
//! late and falling, and `vy` moves the ball up to ±0.4 m sideways, so where
//! and when to hit changes across the context box.
//!
//! **Racket.** A disc of radius 0.1 m (a little larger than a blade, which
//! keeps hitting learnable with a 3-D action) with the fixed normal
//! `(1, 0, 0.2)/‖·‖` (facing the ball, closed slightly upwards). Its centre
//! follows a 3-D Cartesian DMP (one [`crate::dmp`] per axis, thesis constants
//! with 10 basis functions) imitated by ridge regression (`λ = 10⁻⁶`) from
//! [`demo_stroke`], a forehand from `(−1.85, −0.4, 0)` to `(−1.25, 0.4, 0.4)`:
//! backswing and dip, then a minimum-jerk swing over `[0.35, 0.95]` s peaking
//! near 3 m/s. The imitation reproduces the demonstration within 3 mm. The
//! **action** is the DMP goal `g`, the stroke's end point, in the box
//! `[−1.65, −0.85] × [−0.2, 1.0] × [0.1, 0.7]`. By the hitting time the goal's
//! step response has settled, so changing `g` shifts the swing almost rigidly:
//! for each context there is a one-parameter family of hits (earlier or later
//! in the swing), about 4 % of the action box.
//!
//! **Hit.** When the ball crosses the racket plane during a step (linear
//! interpolation of both within the step) at most 0.1 m from the centre, the
//! ball's velocity relative to the racket is reflected: its normal part
//! reversed and scaled by 0.8, its in-plane part scaled by `1 − 0.2` (the
//! rubber's grip, which lets the swing's sideways speed steer the return).
//! Then the return flies until it comes down through the table plane (or for
//! at most 1.5 s); that point is the landing.
//!
//! **Reward** (eq. 5.4): `r = −min_t ‖ball − racket‖ + I_hit (c − ‖landing −
//! target‖)` with the target `(0.9, 0)` in the middle of the opponent's half
//! and `c = 1.2` m, just over the target's distance to the farthest corner of
//! that half (1.18 m), so that any return onto it scores more than a near
//! miss. The minimum runs over the steps before the hit (and the crossing
//! point). The best achievable reward varies across the context, from about
//! 1.0 for straight balls to about 0.5 for `vy = 0.8`, whose returns the
//! fixed racket cannot bring back to the centre line.

use super::{BoxBounds, Env, EnvError, Outcome, check_inputs};
use crate::dmp::{Dmp, DmpConfig, DmpState};

/// Half the table's length (m); the table spans `x ∈ [−1.37, 1.37]`.
pub const TABLE_HALF_LENGTH: f64 = 1.37;
/// Half the table's width (m); the table spans `y ∈ [−0.7625, 0.7625]`.
pub const TABLE_HALF_WIDTH: f64 = 0.7625;

pub(crate) const NAMES: &[&str] = &["min_distance", "hit", "landing_x", "landing_y", "on_table", "hit_time"];

/// The constants of the task. [`Default`] is the `table-tennis` task; the
/// fields are public so tests and experiments can switch effects off.
#[derive(Clone, Debug, PartialEq)]
pub struct TableTennisConfig {
    /// Gravitational acceleration (m/s²).
    pub gravity: f64,
    /// Quadratic drag coefficient `k` (1/m): `a_drag = −k ‖v‖ v`.
    pub drag: f64,
    /// Normal restitution of a table bounce.
    pub table_restitution: f64,
    /// Factor on the horizontal velocity at a table bounce.
    pub table_tangential: f64,
    /// Normal restitution of the racket.
    pub racket_restitution: f64,
    /// Fraction of the ball's in-plane velocity relative to the racket that
    /// the rubber takes away at a hit.
    pub racket_grip: f64,
    /// Racket (disc) radius (m).
    pub racket_radius: f64,
    /// Racket normal (any length; normalised), facing the incoming ball.
    pub racket_normal: [f64; 3],
    /// Launch position of the ball (m).
    pub launch_position: [f64; 3],
    /// The fixed vertical launch velocity (m/s).
    pub launch_vz: f64,
    /// Context box: `(vx, vy)` launch velocity, lower corner (m/s).
    pub context_low: [f64; 2],
    /// Context box, upper corner (m/s).
    pub context_high: [f64; 2],
    /// Where the return should land, on the table plane (m).
    pub target: [f64; 2],
    /// The constant `c` of eq. 5.4 (m).
    pub hit_bonus: f64,
    /// Action box (stroke end point), lower corner (m).
    pub action_low: [f64; 3],
    /// Action box, upper corner (m).
    pub action_high: [f64; 3],
    /// The racket DMP's constants (also the simulation step `dt`).
    pub dmp: DmpConfig,
    /// Ridge regulariser of the stroke imitation.
    pub ridge: f64,
    /// How long the return is followed after the hit before giving up on a
    /// landing (s).
    pub return_time_limit: f64,
}

impl Default for TableTennisConfig {
    fn default() -> Self {
        Self {
            gravity: 9.81,
            drag: 0.14,
            table_restitution: 0.88,
            table_tangential: 0.9,
            racket_restitution: 0.8,
            racket_grip: 0.2,
            racket_radius: 0.1,
            racket_normal: [1.0, 0.0, 0.2],
            launch_position: [1.6, 0.0, 0.35],
            launch_vz: 0.8,
            context_low: [-7.0, -0.8],
            context_high: [-5.5, 0.8],
            target: [0.9, 0.0],
            hit_bonus: 1.2,
            action_low: [-1.65, -0.2, 0.1],
            action_high: [-0.85, 1.0, 0.7],
            dmp: DmpConfig { n_basis: 10, ..DmpConfig::default() },
            ridge: 1e-6,
            return_time_limit: 1.5,
        }
    }
}

/// The demonstration forehand, sampled at time `t` (s): a minimum-jerk swing
/// from [`DEMO_START`] to [`DEMO_END`] during `[0.3, 0.9]` s, with a
/// backswing (racket drawn back 0.15 m) and a dip (0.1 m) before it.
#[must_use]
pub fn demo_stroke(t: f64) -> [f64; 3] {
    let (t0, t1) = (0.35, 0.95);
    let x = ((t - t0) / (t1 - t0)).clamp(0.0, 1.0);
    let mj = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
    let bump = if t < 0.6 {
        let s = libm::sin(std::f64::consts::PI * t / 0.6);
        s * s
    } else {
        0.0
    };
    let mut p = [0.0; 3];
    for i in 0..3 {
        p[i] = DEMO_START[i] + (DEMO_END[i] - DEMO_START[i]) * mj;
    }
    p[0] -= 0.15 * bump;
    p[2] -= 0.1 * bump;
    p
}

/// Where the demonstration stroke starts (m).
pub const DEMO_START: [f64; 3] = [-1.85, -0.4, 0.0];
/// Where the demonstration stroke ends (m); the action box is centred here.
pub const DEMO_END: [f64; 3] = [-1.25, 0.4, 0.4];

/// Position and velocity of the ball.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Ball {
    /// Position (m).
    pub p: [f64; 3],
    /// Velocity (m/s).
    pub v: [f64; 3],
}

/// The ball's free flight and table bounce.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BallPhysics {
    gravity: f64,
    drag: f64,
    restitution: f64,
    tangential: f64,
}

impl BallPhysics {
    /// Physics with the given constants (see [`TableTennisConfig`]).
    #[must_use]
    pub fn new(gravity: f64, drag: f64, restitution: f64, tangential: f64) -> Self {
        Self { gravity, drag, restitution, tangential }
    }

    #[inline]
    fn accel(&self, v: &[f64; 3]) -> [f64; 3] {
        let k = self.drag * norm(v);
        [-k * v[0], -k * v[1], -self.gravity - k * v[2]]
    }

    /// Free flight over `h` seconds by the explicit midpoint rule, which is
    /// exact when the acceleration is constant (no drag).
    #[inline]
    #[must_use]
    pub fn fly(&self, b: &Ball, h: f64) -> Ball {
        let a0 = self.accel(&b.v);
        let vm = [b.v[0] + 0.5 * h * a0[0], b.v[1] + 0.5 * h * a0[1], b.v[2] + 0.5 * h * a0[2]];
        let am = self.accel(&vm);
        Ball {
            p: [b.p[0] + h * vm[0], b.p[1] + h * vm[1], b.p[2] + h * vm[2]],
            v: [b.v[0] + h * am[0], b.v[1] + h * am[1], b.v[2] + h * am[2]],
        }
    }

    /// Time within `[0, h]` at which a ball starting at height `b.p[2] ≥ 0`
    /// reaches `z = 0`, from the quadratic of the step's initial acceleration
    /// (exact without drag).
    fn time_to_plane(&self, b: &Ball, h: f64) -> f64 {
        let z0 = b.p[2].max(0.0);
        let vz = b.v[2];
        let az = self.accel(&b.v)[2];
        let disc = vz * vz - 2.0 * az * z0;
        let denom = -vz + disc.max(0.0).sqrt();
        let t = if denom > 0.0 { 2.0 * z0 / denom } else { 0.0 };
        if t.is_finite() { t.clamp(0.0, h) } else { 0.0 }
    }

    /// One step of `h` seconds including a bounce if the ball comes down on
    /// the table (`z = 0` inside the table's outline) during the step: the
    /// ball flies to the contact, its vertical velocity is reversed and scaled
    /// by the restitution, its horizontal velocity scaled by the tangential
    /// factor, and it flies on for the rest of the step. Returns the new
    /// state and whether it bounced.
    #[must_use]
    pub fn step(&self, b: &Ball, h: f64) -> (Ball, bool) {
        let next = self.fly(b, h);
        if !(b.p[2] >= 0.0 && next.p[2] < 0.0) {
            return (next, false);
        }
        let tc = self.time_to_plane(b, h);
        let mut c = self.fly(b, tc);
        if c.p[0].abs() > TABLE_HALF_LENGTH || c.p[1].abs() > TABLE_HALF_WIDTH {
            return (next, false);
        }
        c.p[2] = 0.0;
        c.v = [self.tangential * c.v[0], self.tangential * c.v[1], -self.restitution * c.v[2]];
        (self.fly(&c, h - tc), true)
    }
}

#[inline]
pub(crate) fn norm(v: &[f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

#[inline]
pub(crate) fn dot3(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

#[inline]
pub(crate) fn lerp3(a: &[f64; 3], b: &[f64; 3], f: f64) -> [f64; 3] {
    [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1]), a[2] + f * (b[2] - a[2])]
}

#[inline]
pub(crate) fn sub3(a: &[f64; 3], b: &[f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

impl BallPhysics {
    /// Where a return that leaves the racket at `hit` comes down through the
    /// table plane: it first flies the `rest` of the hit's step, then steps
    /// of `dt` for at most `limit` seconds; at the limit, where it is then.
    #[must_use]
    pub fn landing(&self, hit: &Hit, rest: f64, dt: f64, limit: f64) -> [f64; 2] {
        let mut b = self.fly(&Ball { p: hit.position, v: hit.velocity_out }, rest);
        let mut left = limit;
        loop {
            let next = self.fly(&b, dt);
            if b.p[2] >= 0.0 && next.p[2] < 0.0 {
                let c = self.fly(&b, self.time_to_plane(&b, dt));
                break [c.p[0], c.p[1]];
            }
            b = next;
            left -= dt;
            if left <= 0.0 {
                break [b.p[0], b.p[1]];
            }
        }
    }

    /// The rally of an episode whose closest approach was `min_distance`:
    /// no hit, or the hit (with the time left in its step) and where its
    /// return lands within `limit` seconds.
    #[must_use]
    pub(crate) fn rally(&self, min_distance: f64, hit: Option<(Hit, f64)>, dt: f64, limit: f64) -> Rally {
        let Some((hit, rest)) = hit else {
            return Rally { min_distance, hit: None, landing: None };
        };
        let landing = self.landing(&hit, rest, dt, limit);
        Rally { min_distance, hit: Some(hit), landing: Some(landing) }
    }
}

/// What happened in one episode, in more detail than the [`Outcome`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rally {
    /// Smallest ball–racket centre distance before the hit (m).
    pub min_distance: f64,
    /// The hit, if the ball met the racket disc.
    pub hit: Option<Hit>,
    /// Where the return came down on the table plane, if it did within the
    /// time limit; otherwise where it was at the limit.
    pub landing: Option<[f64; 2]>,
}

impl Rally {
    /// Eq. 5.4: `−min_distance + I_hit (c − ‖landing − target‖)` with `c =
    /// hit_bonus`.
    #[must_use]
    pub fn reward(&self, target: [f64; 2], hit_bonus: f64) -> f64 {
        match self.landing {
            Some(l) if self.hit.is_some() => {
                let (dx, dy) = (l[0] - target[0], l[1] - target[1]);
                -self.min_distance + hit_bonus - (dx * dx + dy * dy).sqrt()
            }
            _ => -self.min_distance,
        }
    }

    /// The episode's outcome with `reward` and the diagnostics
    /// `min_distance, hit, landing_x, landing_y, on_table, hit_time`.
    #[must_use]
    pub fn outcome(&self, reward: f64) -> Outcome {
        let landing = self.landing.unwrap_or([0.0, 0.0]);
        let on_table = self.hit.is_some()
            && (0.0..=TABLE_HALF_LENGTH).contains(&landing[0])
            && landing[1].abs() <= TABLE_HALF_WIDTH;
        let values = [
            self.min_distance,
            f64::from(u8::from(self.hit.is_some())),
            landing[0],
            landing[1],
            f64::from(u8::from(on_table)),
            self.hit.map_or(0.0, |h| h.time),
        ];
        Outcome::new(reward, NAMES, &values)
    }
}

/// The ball's velocity after it meets a racket moving at `vr` with unit
/// normal `n`: the normal part of the relative velocity reversed and scaled
/// by `restitution`, the in-plane part scaled by `1 − grip`.
#[inline]
#[must_use]
pub(crate) fn reflect(vb: &[f64; 3], vr: &[f64; 3], n: &[f64; 3], restitution: f64, grip: f64) -> [f64; 3] {
    let rel = sub3(vb, vr);
    let normal_speed = dot3(&rel, n);
    let keep = 1.0 - grip;
    let mut out = [0.0; 3];
    for i in 0..3 {
        let tangential = rel[i] - normal_speed * n[i];
        out[i] = vr[i] - restitution * normal_speed * n[i] + keep * tangential;
    }
    out
}

/// The moment the ball met the racket.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Hit {
    /// Time of the hit (s).
    pub time: f64,
    /// Ball position at the hit (m).
    pub position: [f64; 3],
    /// Ball velocity just before the hit (m/s).
    pub velocity_in: [f64; 3],
    /// Racket velocity at the hit (m/s).
    pub racket_velocity: [f64; 3],
    /// Ball velocity just after the hit (m/s).
    pub velocity_out: [f64; 3],
}

impl Hit {
    /// A hit a fraction `f` into step `step` of `dt`, with the time left in
    /// that step (what the return flies before [`BallPhysics::landing`]'s
    /// steps).
    pub(crate) fn in_step(
        step: usize,
        f: f64,
        dt: f64,
        position: [f64; 3],
        velocity_in: [f64; 3],
        racket_velocity: [f64; 3],
        velocity_out: [f64; 3],
    ) -> (Self, f64) {
        let time = (step as f64 + f) * dt;
        (Self { time, position, velocity_in, racket_velocity, velocity_out }, (1.0 - f) * dt)
    }
}

/// The `table-tennis` task. See the module docs.
#[derive(Clone, Debug)]
pub struct TableTennis {
    config: TableTennisConfig,
    physics: BallPhysics,
    normal: [f64; 3],
    dmp: Dmp,
    /// Learned forcing weights per axis, `3 × n_basis`.
    weights: Vec<f64>,
    start: [f64; 3],
    goal: [f64; 3],
    context: BoxBounds,
    action: BoxBounds,
}

impl Default for TableTennis {
    fn default() -> Self {
        Self::new()
    }
}

impl TableTennis {
    /// The `table-tennis` task with the default constants.
    #[must_use]
    pub fn new() -> Self {
        Self::with_config(TableTennisConfig::default()).expect("default table-tennis constants are valid")
    }

    /// The task with other constants; learns the stroke from
    /// [`demo_stroke`] with the configured DMP.
    ///
    /// # Errors
    /// If the DMP constants are invalid or the imitation fails.
    pub fn with_config(config: TableTennisConfig) -> Result<Self, crate::dmp::DmpError> {
        let dmp = Dmp::new(config.dmp)?;
        let steps = dmp.steps();
        let dt = config.dmp.dt;
        let samples: Vec<[f64; 3]> = (0..=steps).map(|n| demo_stroke(n as f64 * dt)).collect();
        let mut weights = Vec::with_capacity(3 * dmp.n_basis());
        let mut start = [0.0; 3];
        let mut goal = [0.0; 3];
        for axis in 0..3 {
            let demo: Vec<f64> = samples.iter().map(|p| p[axis]).collect();
            let fit = dmp.imitate(&demo, config.ridge)?;
            start[axis] = fit.start;
            goal[axis] = fit.goal;
            weights.extend_from_slice(&fit.weights);
        }
        let n = norm(&config.racket_normal);
        let normal = [config.racket_normal[0] / n, config.racket_normal[1] / n, config.racket_normal[2] / n];
        let action = BoxBounds::new(config.action_low.to_vec(), config.action_high.to_vec())
            .expect("finite action box");
        let context = BoxBounds::new(config.context_low.to_vec(), config.context_high.to_vec())
            .expect("finite context box");
        let physics =
            BallPhysics::new(config.gravity, config.drag, config.table_restitution, config.table_tangential);
        Ok(Self { config, physics, normal, dmp, weights, start, goal, context, action })
    }

    /// The constants.
    #[must_use]
    pub fn config(&self) -> &TableTennisConfig {
        &self.config
    }

    /// The ball physics.
    #[must_use]
    pub fn physics(&self) -> &BallPhysics {
        &self.physics
    }

    /// The racket DMP.
    #[must_use]
    pub fn dmp(&self) -> &Dmp {
        &self.dmp
    }

    /// The learned stroke's start (m) and end (the demonstration's goal).
    #[must_use]
    pub fn stroke_start(&self) -> [f64; 3] {
        self.start
    }

    /// The demonstration's end point (the goal that replays it).
    #[must_use]
    pub fn demo_goal(&self) -> [f64; 3] {
        self.goal
    }

    /// Racket positions `0 ..= steps` for a goal (for plots and tests).
    #[must_use]
    pub fn racket_trajectory(&self, goal: &[f64; 3]) -> Vec<[f64; 3]> {
        let nb = self.dmp.n_basis();
        let mut out = vec![self.start; self.dmp.steps() + 1];
        for axis in 0..3 {
            let traj =
                self.dmp.trajectory(self.start[axis], goal[axis], &self.weights[axis * nb..(axis + 1) * nb]);
            for (o, y) in out.iter_mut().zip(traj) {
                o[axis] = y;
            }
        }
        out
    }

    /// Simulates one episode without checking inputs (`context` = launch
    /// `(vx, vy)`, `goal` = stroke end point).
    #[must_use]
    pub fn simulate(&self, context: &[f64; 2], goal: &[f64; 3]) -> Rally {
        let cfg = &self.config;
        let dt = cfg.dmp.dt;
        let n = self.normal;
        let mut ball = Ball { p: cfg.launch_position, v: [context[0], context[1], cfg.launch_vz] };
        let mut racket = [
            DmpState { y: self.start[0], v: 0.0 },
            DmpState { y: self.start[1], v: 0.0 },
            DmpState { y: self.start[2], v: 0.0 },
        ];
        let pos = |r: &[DmpState; 3]| [r[0].y, r[1].y, r[2].y];
        let vel = |r: &[DmpState; 3]| [r[0].v, r[1].v, r[2].v];
        let mut min_distance = norm(&sub3(&ball.p, &pos(&racket)));
        let mut hit = None;
        for step in 0..self.dmp.steps() {
            let (r0, rv0) = (pos(&racket), vel(&racket));
            self.dmp.step_many(step, goal, &self.weights, &mut racket);
            let (r1, rv1) = (pos(&racket), vel(&racket));
            let (next, _) = self.physics.step(&ball, dt);
            let d0 = dot3(&sub3(&ball.p, &r0), &n);
            let d1 = dot3(&sub3(&next.p, &r1), &n);
            if d0 > 0.0 && d1 <= 0.0 {
                let f = d0 / (d0 - d1);
                let pb = lerp3(&ball.p, &next.p, f);
                let pr = lerp3(&r0, &r1, f);
                let gap = norm(&sub3(&pb, &pr));
                min_distance = min_distance.min(gap);
                if gap <= cfg.racket_radius {
                    let vb = lerp3(&ball.v, &next.v, f);
                    let vr = lerp3(&rv0, &rv1, f);
                    let out = reflect(&vb, &vr, &n, cfg.racket_restitution, cfg.racket_grip);
                    hit = Some(Hit::in_step(step, f, dt, pb, vb, vr, out));
                    break;
                }
            }
            ball = next;
            min_distance = min_distance.min(norm(&sub3(&ball.p, &r1)));
        }
        self.physics.rally(min_distance, hit, dt, cfg.return_time_limit)
    }

    /// Eq. 5.4 for a rally: `−min_distance + I_hit (c − ‖landing − target‖)`.
    #[must_use]
    pub fn reward(&self, rally: &Rally) -> f64 {
        rally.reward(self.config.target, self.config.hit_bonus)
    }
}

impl Env for TableTennis {
    fn task_id(&self) -> &str {
        "table-tennis"
    }

    fn context_bounds(&self) -> &BoxBounds {
        &self.context
    }

    fn action_dim(&self) -> usize {
        3
    }

    fn action_bounds(&self) -> Option<&BoxBounds> {
        Some(&self.action)
    }

    fn diagnostic_names(&self) -> &'static [&'static str] {
        NAMES
    }

    /// The demonstrated stroke's end point, spread over a quarter of the
    /// action box.
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>) {
        (vec![-1.25, 0.4, 0.4], vec![0.2, 0.3, 0.15])
    }

    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError> {
        check_inputs(self, context, action)?;
        let rally = self.simulate(&[context[0], context[1]], &[action[0], action[1], action[2]]);
        Ok(rally.outcome(self.reward(&rally)))
    }
}

#[cfg(test)]
#[allow(clippy::needless_range_loop, reason = "index loops mirror the vector and matrix formulas")]
mod tests {
    use proptest::prelude::*;

    use super::*;

    const G: f64 = 9.81;

    fn no_drag() -> BallPhysics {
        BallPhysics::new(G, 0.0, 0.88, 0.9)
    }

    #[test]
    fn flight_without_drag_is_the_analytic_parabola() {
        // The midpoint rule is exact for constant acceleration, so after n
        // steps only rounding separates it from p0 + v0 t − ½ g t² ẑ.
        let ph = no_drag();
        let p0 = [1.6, 0.0, 1.0];
        let v0 = [-6.0, 0.5, 2.0];
        let mut b = Ball { p: p0, v: v0 };
        for n in 1..=60 {
            b = ph.step(&b, 0.01).0;
            let t = n as f64 * 0.01;
            let want = [p0[0] + v0[0] * t, p0[1] + v0[1] * t, p0[2] + v0[2] * t - 0.5 * G * t * t];
            for i in 0..3 {
                assert!((b.p[i] - want[i]).abs() < 1e-12, "step {n} axis {i}: {} vs {}", b.p[i], want[i]);
            }
            assert!((b.v[2] - (v0[2] - G * t)).abs() < 1e-12);
        }
    }

    #[test]
    fn drag_slows_the_ball_and_the_step_is_second_order() {
        let ph = BallPhysics::new(G, 0.14, 0.88, 0.9);
        let start = Ball { p: [1.6, 0.0, 2.0], v: [-6.0, 0.5, 2.0] };
        let run = |h: f64, n: usize| (0..n).fold(start, |b, _| ph.fly(&b, h));
        let coarse = run(0.01, 40);
        let fine = run(0.0001, 4000);
        // Global error of a second-order method ~ C h²: with h = 0.01 and
        // |C| of order ‖a‖‖∂a/∂v‖ ≈ 10 over 0.4 s, well under 1e-4 m.
        for i in 0..3 {
            assert!((coarse.p[i] - fine.p[i]).abs() < 1e-4, "axis {i}: {} vs {}", coarse.p[i], fine.p[i]);
        }
        // Drag costs horizontal speed: 6 m/s loses about k v² t ≈ 2 m/s.
        assert!(fine.v[0] > -4.6 && fine.v[0] < -4.0, "{:?}", fine.v);
    }

    #[test]
    fn table_bounce_obeys_the_restitution() {
        // Dropped from h = 0.3 m with horizontal speed: contact at
        // t_c = √(2h/g) with v_z = −g t_c; after the bounce the vertical speed
        // is 0.88 g t_c upwards and the horizontal speed 0.9 of what it was.
        let ph = no_drag();
        let h = 0.3;
        let vxy = [-2.0, 0.4];
        let mut b = Ball { p: [0.0, 0.0, h], v: [vxy[0], vxy[1], 0.0] };
        let tc = (2.0 * h / G).sqrt();
        let mut t = 0.0;
        let mut bounces = 0;
        while t < tc + 0.05 {
            let (next, bounced) = ph.step(&b, 0.01);
            b = next;
            t += 0.01;
            if bounced {
                bounces += 1;
                let after = t - tc;
                let vz_up = 0.88 * G * tc;
                assert!((b.v[2] - (vz_up - G * after)).abs() < 1e-9, "{:?}", b.v);
                assert!((b.p[2] - (vz_up * after - 0.5 * G * after * after)).abs() < 1e-9, "{:?}", b.p);
                assert!((b.v[0] - 0.9 * vxy[0]).abs() < 1e-12 && (b.v[1] - 0.9 * vxy[1]).abs() < 1e-12);
                let x_contact = vxy[0] * tc;
                assert!((b.p[0] - (x_contact + 0.9 * vxy[0] * after)).abs() < 1e-9);
            }
        }
        assert_eq!(bounces, 1);
        // Off the table there is no bounce: the ball falls through z = 0.
        let mut b = Ball { p: [-1.5, 0.0, 0.1], v: [0.0, 0.0, 0.0] };
        for _ in 0..30 {
            let (next, bounced) = ph.step(&b, 0.01);
            assert!(!bounced);
            b = next;
        }
        assert!(b.p[2] < -0.2);
    }

    #[test]
    fn imitated_stroke_reproduces_the_demonstration() {
        // Bound from the DMP's no-overshoot property: reproduction error is
        // at most the forcing-fit residual; 10 basis functions leave < 3 mm.
        let env = TableTennis::new();
        let traj = env.racket_trajectory(&env.demo_goal());
        let err = traj
            .iter()
            .enumerate()
            .flat_map(|(n, p)| {
                let d = demo_stroke(n as f64 * 0.01);
                (0..3).map(move |i| (p[i] - d[i]).abs())
            })
            .fold(0.0, f64::max);
        assert!(err < 3e-3, "err {err}");
        assert_eq!(env.stroke_start(), DEMO_START);
    }

    const CENTRE: [f64; 2] = [-6.25, 0.0];
    const GOOD: [f64; 3] = [-1.15, 0.4, 0.4];
    const BAD: [f64; 3] = [-1.65, -0.2, 0.1];

    #[test]
    fn a_hand_chosen_stroke_hits_and_returns_onto_the_table() {
        let env = TableTennis::new();
        let o = env.rollout(&CENTRE, &GOOD).unwrap();
        assert_eq!(o.get("hit"), Some(1.0), "{o:?}");
        assert_eq!(o.get("on_table"), Some(1.0), "{o:?}");
        let (lx, ly) = (o.get("landing_x").unwrap(), o.get("landing_y").unwrap());
        assert!(lx > 0.5 && lx < 1.2 && ly.abs() < 0.4, "{o:?}");
        // Eq. 5.4 with I_hit = 1, from the reported diagnostics.
        let miss_by = ((lx - 0.9) * (lx - 0.9) + ly * ly).sqrt();
        let want = -o.get("min_distance").unwrap() + 1.2 - miss_by;
        assert!((o.reward - want).abs() < 1e-12, "{} vs {want}", o.reward);
        assert!(o.get("min_distance").unwrap() <= 0.1);
        let t = o.get("hit_time").unwrap();
        assert!(t > 0.5 && t < 0.8, "hit at {t}");
    }

    #[test]
    fn a_bad_stroke_misses_and_scores_minus_the_distance() {
        let env = TableTennis::new();
        let o = env.rollout(&CENTRE, &BAD).unwrap();
        assert_eq!(o.get("hit"), Some(0.0), "{o:?}");
        let d = o.get("min_distance").unwrap();
        assert!(d > 0.1, "{o:?}");
        assert_eq!(o.reward, -d);
        // The distance is the true minimum over the swing: no racket sample
        // is closer to the ball at the same time.
        let rally = env.simulate(&CENTRE, &BAD);
        let racket = env.racket_trajectory(&BAD);
        let mut ball = Ball { p: env.config().launch_position, v: [CENTRE[0], CENTRE[1], 0.8] };
        for r in &racket {
            assert!(norm(&sub3(&ball.p, r)) >= rally.min_distance - 1e-12);
            ball = env.physics().step(&ball, 0.01).0;
        }
    }

    #[test]
    fn the_hit_reflects_the_relative_velocity() {
        let env = TableTennis::new();
        let hit = env.simulate(&CENTRE, &GOOD).hit.unwrap();
        let n = env.normal;
        let rel_in = sub3(&hit.velocity_in, &hit.racket_velocity);
        let rel_out = sub3(&hit.velocity_out, &hit.racket_velocity);
        let (vn_in, vn_out) = (dot3(&rel_in, &n), dot3(&rel_out, &n));
        assert!(vn_in < 0.0);
        assert!((vn_out + 0.8 * vn_in).abs() < 1e-12, "{vn_out} vs {}", -0.8 * vn_in);
        for i in 0..3 {
            let (t_in, t_out) = (rel_in[i] - vn_in * n[i], rel_out[i] - vn_out * n[i]);
            assert!((t_out - 0.8 * t_in).abs() < 1e-12);
        }
    }

    #[test]
    fn hits_exist_everywhere_and_the_best_reward_varies_with_the_context() {
        let env = TableTennis::new();
        let (lo, hi) =
            (env.action_bounds().unwrap().low().to_vec(), env.action_bounds().unwrap().high().to_vec());
        let m = 11;
        let mut best = Vec::new();
        for ctx in [[-7.0, -0.8], [-7.0, 0.8], [-5.5, -0.8], [-5.5, 0.8], CENTRE] {
            let (mut hits, mut top) = (0, f64::NEG_INFINITY);
            for i in 0..m {
                for j in 0..m {
                    for k in 0..m {
                        let f = |d: usize, u: usize| lo[d] + (hi[d] - lo[d]) * u as f64 / (m - 1) as f64;
                        let o = env.rollout(&ctx, &[f(0, i), f(1, j), f(2, k)]).unwrap();
                        hits += usize::from(o.get("hit") == Some(1.0));
                        top = top.max(o.reward);
                    }
                }
            }
            assert!(hits * 100 >= m * m * m, "{ctx:?}: {hits} hits");
            best.push(top);
        }
        let spread = best.iter().copied().fold(f64::NEG_INFINITY, f64::max)
            - best.iter().copied().fold(f64::INFINITY, f64::min);
        assert!(spread > 0.2, "best rewards {best:?}");
        assert!(best.iter().all(|&b| b > 0.0), "best rewards {best:?}");
    }

    proptest! {
        #[test]
        fn rollouts_are_finite_and_consistent(
            vx in -7.0f64..=-5.5, vy in -0.8f64..=0.8,
            gx in -1.65f64..=-0.85, gy in -0.2f64..=1.0, gz in 0.1f64..=0.7,
        ) {
            let env = TableTennis::new();
            let o = env.rollout(&[vx, vy], &[gx, gy, gz]).unwrap();
            prop_assert!(o.reward.is_finite() && o.values().iter().all(|v| v.is_finite()));
            let d = o.get("min_distance").unwrap();
            prop_assert!(d >= 0.0);
            prop_assert!(o.reward <= 1.2);
            if o.get("hit") == Some(1.0) {
                prop_assert!(d <= 0.1);
            } else {
                prop_assert_eq!(o.reward, -d);
                prop_assert_eq!(o.get("on_table"), Some(0.0));
            }
        }
    }
}
