//! `curio show`: pictures of what a run's policy does.
//!
//! From the run directory's checkpoint (the last finished iteration), or
//! from a replay of the run to an earlier iteration (runs are bit-identical
//! given their seed, so the replay has the policy the run had then), it
//! takes one trial's global policy and plays its deterministic action (the
//! policy's mean, within the action bounds) on the run's task:
//!
//! - `plots/reward_map.png`: the reward over the context box, evaluated on
//!   a grid (a heat map for 2-D contexts, a curve for 1-D ones), so one sees
//!   where the policy fails;
//! - `plots/paths.png` for the table-tennis tasks: the ball's and the
//!   racket's paths of a few episodes seen from above and from the side;
//! - `plots/demonstration.png` for `table-tennis-arm`: the forehand its
//!   DMPs were imitated from, joint by joint, with the DMPs' replay;
//! - `plots/poses.png` for reaching: the arm's final pose for a few goals.
//!
//! The episodes are the task's own simulation, run here in process: the
//! task must be built in. LocalREPS has no global policy (each episode's
//! policy is fitted at its context), so its runs are refused.

use std::path::{Path, PathBuf};

use curio_worker::env::reaching::{LINKS, Reaching};
use curio_worker::env::table_tennis::{Ball, TableTennis};
use curio_worker::env::table_tennis_arm::{self, TableTennisArm};
use curio_worker::env::{Env, make_env};
use curio_worker::sampling::Sampler;
use plotters::prelude::*;

use crate::experiment::{ExperimentFile, PolicyLearner};
use crate::plot::{PlotError, colour_bar, context_names, font_available, legend};

/// What to draw.
#[derive(Clone, Debug, PartialEq)]
pub struct ShowOptions {
    /// The trial whose policy is shown.
    pub trial: u32,
    /// Contexts of the episodes drawn in `paths.png` / `poses.png`; empty
    /// takes the centre of the context box and four points near its
    /// corners.
    pub contexts: Vec<Vec<f64>>,
    /// Grid points per context dimension of `reward_map.png`, at least 2.
    pub grid: usize,
    /// Show the policy after this iteration instead of the checkpoint's:
    /// the run is replayed from its seed to there in a scratch directory
    /// (runs are bit-identical, so this is the policy the run had then) and
    /// the pictures go to `plots/iteration-N/`.
    pub iteration: Option<u32>,
}

impl Default for ShowOptions {
    fn default() -> Self {
        Self { trial: 0, contexts: Vec::new(), grid: 41, iteration: None }
    }
}

/// Why `curio show` cannot draw a run.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum ShowError {
    /// The run directory has no usable checkpoint or configuration.
    #[error("{0}")]
    Run(#[from] crate::run::RunError),
    /// The run's task is not built in.
    #[error("the run's task {0:?} is not built in: `curio show` plays built-in tasks only")]
    Task(String),
    /// The run learns with LocalREPS.
    #[error(
        "the run learns with LocalREPS, whose policy is fitted anew at every context: there is no global policy to show"
    )]
    LocalReps,
    /// A bad option.
    #[error("{0}")]
    Option(String),
    /// The policy cannot be played.
    #[error("trial {trial}'s policy: {message}")]
    Policy {
        /// Trial.
        trial: u32,
        /// What is wrong.
        message: String,
    },
    /// Drawing failed.
    #[error(transparent)]
    Plot(#[from] PlotError),
}

/// Draws the pictures of the module docs into `DIR/plots/` and returns
/// their paths.
///
/// # Errors
/// [`ShowError`].
pub fn show(dir: &Path, options: &ShowOptions) -> Result<Vec<PathBuf>, ShowError> {
    if options.grid < 2 {
        return Err(ShowError::Option(format!("--grid is {}, use at least 2", options.grid)));
    }
    let (config, trials) = crate::run::checkpoint::latest(dir)?;
    let file = ExperimentFile::from_toml(&config)
        .map_err(|e| ShowError::Option(format!("{}: the checkpoint's experiment: {e}", dir.display())))?;
    let reached = trials.iter().map(|t| t.next_iteration).min().unwrap_or(0);
    match options.iteration {
        Some(n) if n == 0 || n > reached => Err(ShowError::Option(format!(
            "--iteration {n}: the run has finished iterations 1 to {reached}; choose one of them (`curio resume` \
             it to go further)"
        ))),
        Some(n) if n < reached => {
            if make_env(&file.task.id).is_err() {
                return Err(ShowError::Task(file.task.id.clone()));
            }
            // Replay trials 0 ..= trial for n iterations: the same seed gives
            // the same policies, whatever else the run did since.
            let scratch = dir.join("plots").join(format!(".replay-{n}"));
            let _ = std::fs::remove_dir_all(&scratch);
            let mut replay = file.clone();
            replay.iterations = n;
            replay.trials = replay.trials.min(options.trial + 1);
            let threads = std::thread::available_parallelism().map_or(1, std::num::NonZero::get);
            let run_options = crate::run::RunOptions { threads, ..crate::run::RunOptions::default() };
            let replayed = crate::run::start(&replay, &scratch, run_options)
                .map_err(ShowError::Run)
                .and_then(|_| crate::run::checkpoint::latest(&scratch).map_err(ShowError::Run));
            let _ = std::fs::remove_dir_all(&scratch);
            let (_, trials) = replayed?;
            let out = dir.join("plots").join(format!("iteration-{n}"));
            draw_all(&file, &trials, options, &out)
        }
        _ => draw_all(&file, &trials, options, &dir.join("plots")),
    }
}

/// The pictures of `trials`' policy `options.trial` into `plots`.
fn draw_all(
    file: &ExperimentFile,
    trials: &[crate::run::trial::TrialState],
    options: &ShowOptions,
    plots: &Path,
) -> Result<Vec<PathBuf>, ShowError> {
    let env = make_env(&file.task.id).map_err(|_| ShowError::Task(file.task.id.clone()))?;
    let exp = file.resolve().map_err(|e| ShowError::Option(format!("the checkpoint's experiment: {e}")))?;
    if matches!(exp.learner, PolicyLearner::LocalReps(_)) {
        return Err(ShowError::LocalReps);
    }
    let state = trials.iter().find(|t| t.trial == options.trial).ok_or_else(|| {
        ShowError::Option(format!(
            "the run has no trial {}; it has trials 0 to {}",
            options.trial,
            trials.len() - 1
        ))
    })?;
    let policy_error = |message: String| ShowError::Policy { trial: options.trial, message };
    let snapshot = state.policy.snapshot().map_err(|e| policy_error(e.to_string()))?;
    let mut sampler =
        Sampler::new(snapshot, env.context_dim(), env.action_dim(), env.action_bounds().cloned())
            .map_err(|e| policy_error(e.to_string()))?;
    let mut act = |c: &[f64]| sampler.mean(c).map_err(|e| policy_error(e.to_string()));
    let bounds = env.context_bounds();
    let contexts = if options.contexts.is_empty() {
        let at = |f: &[f64]| -> Vec<f64> {
            (0..bounds.dim())
                .map(|d| bounds.low()[d] + f[d % f.len()] * (bounds.high()[d] - bounds.low()[d]))
                .collect()
        };
        let mut cs = vec![at(&[0.5])];
        if bounds.dim() == 1 {
            cs.extend([at(&[0.1]), at(&[0.3]), at(&[0.7]), at(&[0.9])]);
        } else {
            cs.extend([at(&[0.1, 0.1]), at(&[0.1, 0.9]), at(&[0.9, 0.1]), at(&[0.9, 0.9])]);
        }
        cs
    } else {
        for c in &options.contexts {
            if c.len() != bounds.dim() || !bounds.contains(c) {
                return Err(ShowError::Option(format!(
                    "--context {c:?} is not a point of the task's context box {:?} × {:?}",
                    bounds.low(),
                    bounds.high()
                )));
            }
        }
        options.contexts.clone()
    };
    std::fs::create_dir_all(plots)
        .map_err(|e| PlotError::Draw { path: plots.to_owned(), message: e.to_string() })?;
    let title = format!("{}, trial {}, after iteration {}", file.name, options.trial, state.next_iteration);
    let mut written = Vec::new();

    // The reward over the context box.
    let n = options.grid;
    let grid: Vec<Vec<f64>> = if bounds.dim() == 1 {
        (0..n).map(|i| vec![lerp(bounds.low()[0], bounds.high()[0], i, n)]).collect()
    } else {
        (0..n * n)
            .map(|k| {
                let (i, j) = (k % n, k / n);
                let mut c: Vec<f64> =
                    (0..bounds.dim()).map(|d| 0.5 * (bounds.low()[d] + bounds.high()[d])).collect();
                c[0] = lerp(bounds.low()[0], bounds.high()[0], i, n);
                c[1] = lerp(bounds.low()[1], bounds.high()[1], j, n);
                c
            })
            .collect()
    };
    let mut rewards = Vec::with_capacity(grid.len());
    for c in &grid {
        let a = act(c)?;
        rewards.push(env.rollout(c, &a).map(|o| o.reward).unwrap_or(f64::NAN));
    }
    let map = plots.join("reward_map.png");
    draw_reward_map(&map, &title, env.as_ref(), &grid, &rewards, n)?;
    written.push(map);

    // What the episodes look like.
    let mut actions = Vec::with_capacity(contexts.len());
    for c in &contexts {
        actions.push(act(c)?);
    }
    match file.task.id.as_str() {
        "table-tennis" | "table-tennis-arm" => {
            let episodes: Vec<Paths> =
                contexts.iter().zip(&actions).map(|(c, a)| table_tennis_paths(&file.task.id, c, a)).collect();
            let path = plots.join("paths.png");
            draw_paths(&path, &title, &episodes)?;
            written.push(path);
            if file.task.id == "table-tennis-arm" {
                let path = plots.join("demonstration.png");
                draw_arm_demonstration(&path)?;
                written.push(path);
            }
        }
        "reaching" | "reaching-1d" => {
            let reaching = if file.task.id == "reaching" { Reaching::planar() } else { Reaching::fixed_x() };
            let poses: Vec<(Vec<f64>, [f64; LINKS])> = contexts
                .iter()
                .zip(&actions)
                .map(|(c, a)| {
                    let goal = if c.len() == 1 {
                        vec![curio_worker::env::reaching::FIXED_GOAL_X, c[0]]
                    } else {
                        c.clone()
                    };
                    (goal, reaching.final_angles(a))
                })
                .collect();
            let path = plots.join("poses.png");
            draw_poses(&path, &title, &poses)?;
            written.push(path);
        }
        _ => {}
    }
    Ok(written)
}

fn lerp(low: f64, high: f64, i: usize, n: usize) -> f64 {
    low + (high - low) * i as f64 / (n - 1) as f64
}

/// The ball's and the racket's positions at every step of an episode, and
/// whether it was hit.
struct Paths {
    label: String,
    ball: Vec<[f64; 3]>,
    racket: Vec<[f64; 3]>,
}

/// The paths of one table-tennis episode: the racket until the hit (or the
/// end of the stroke), the ball until the hit and then along its return.
fn table_tennis_paths(task: &str, context: &[f64], action: &[f64]) -> Paths {
    let (racket, rally, physics, config) = if task == "table-tennis-arm" {
        let arm = TableTennisArm::new();
        let mut goal = [0.0; table_tennis_arm::DOF];
        goal.copy_from_slice(action);
        let racket: Vec<[f64; 3]> =
            arm.trajectory(&goal).iter().map(|q| table_tennis_arm::forward_kinematics(q).centre).collect();
        let tt = TableTennis::new();
        (racket, arm.simulate(&[context[0], context[1]], &goal), *tt.physics(), tt.config().clone())
    } else {
        let tt = TableTennis::new();
        let goal = [action[0], action[1], action[2]];
        let racket = tt.racket_trajectory(&goal);
        (racket, tt.simulate(&[context[0], context[1]], &goal), *tt.physics(), tt.config().clone())
    };
    let dt = config.dmp.dt;
    let hit_step = rally.hit.map(|h| (h.time / dt).ceil() as usize);
    let mut ball = Ball { p: config.launch_position, v: [context[0], context[1], config.launch_vz] };
    let mut path = vec![ball.p];
    let steps = hit_step.unwrap_or(racket.len() - 1);
    for _ in 0..steps {
        ball = physics.step(&ball, dt).0;
        path.push(ball.p);
    }
    if let Some(h) = rally.hit {
        path.pop();
        path.push(h.position);
        let mut b = Ball { p: h.position, v: h.velocity_out };
        for _ in 0..(config.return_time_limit / dt) as usize {
            let next = physics.fly(&b, dt);
            if next.p[2] < 0.0 {
                break;
            }
            b = next;
            path.push(b.p);
        }
        if let Some(l) = rally.landing {
            path.push([l[0], l[1], 0.0]);
        }
    }
    let racket = racket[..=steps.min(racket.len() - 1)].to_vec();
    let label = format!(
        "({:.2}, {:.2}): {}",
        context[0],
        context[1],
        match (rally.hit, rally.landing) {
            (Some(_), Some(l)) => format!("hit, lands at ({:.2}, {:.2})", l[0], l[1]),
            (Some(_), None) => "hit".to_owned(),
            _ => format!("missed by {:.2} m", rally.min_distance),
        }
    );
    Paths { label, ball: path, racket }
}

const COLOURS: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
];

fn draw_err(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> PlotError + '_ {
    move |e| PlotError::Draw { path: path.to_owned(), message: e.to_string() }
}

/// Ball (solid) and racket (dashed-looking, thinner) paths from above (x–y)
/// and from the side (x–z), with the table's outline.
fn draw_paths(path: &Path, title: &str, episodes: &[Paths]) -> Result<(), PlotError> {
    let err = draw_err(path);
    let labels = font_available();
    let root = BitMapBackend::new(path, (1200, 900)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = if labels { root.titled(title, ("sans-serif", 22)).map_err(|e| err(&e))? } else { root };
    let (top, side) = root.split_vertically(560);
    let (hl, hw) = (
        curio_worker::env::table_tennis::TABLE_HALF_LENGTH,
        curio_worker::env::table_tennis::TABLE_HALF_WIDTH,
    );
    for (area, vertical, y_range, y_desc) in [
        (&top, 1usize, -1.0..1.0, "y (m), seen from above"),
        (&side, 2, -0.1..0.9, "z (m), seen from the side"),
    ] {
        let mut chart = ChartBuilder::on(area)
            .margin(15)
            .x_label_area_size(if labels { 35 } else { 5 })
            .y_label_area_size(if labels { 55 } else { 5 })
            .build_cartesian_2d(-2.4..1.8, y_range)
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        if labels {
            mesh.x_desc("x (m)").y_desc(y_desc);
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| err(&e))?;
        let table: Vec<(f64, f64)> = if vertical == 1 {
            vec![(-hl, -hw), (hl, -hw), (hl, hw), (-hl, hw), (-hl, -hw)]
        } else {
            vec![(-hl, 0.0), (hl, 0.0)]
        };
        chart
            .draw_series(std::iter::once(PathElement::new(table, BLACK.stroke_width(2))))
            .map_err(|e| err(&e))?;
        for (k, ep) in episodes.iter().enumerate() {
            let colour = COLOURS[k % COLOURS.len()];
            let ball: Vec<(f64, f64)> = ep.ball.iter().map(|p| (p[0], p[vertical])).collect();
            let racket: Vec<(f64, f64)> = ep.racket.iter().map(|p| (p[0], p[vertical])).collect();
            let series =
                chart.draw_series(LineSeries::new(ball, colour.stroke_width(2))).map_err(|e| err(&e))?;
            if labels && vertical == 1 {
                series.label(ep.label.clone()).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            }
            chart
                .draw_series(racket.iter().step_by(2).map(|&p| Circle::new(p, 2, colour.mix(0.6).filled())))
                .map_err(|e| err(&e))?;
        }
        if labels && vertical == 1 {
            legend(&mut chart, SeriesLabelPosition::UpperRight, 14).map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The `table-tennis-arm` demonstration: each degree of freedom over time
/// (lines) and the DMPs' replay of it with the demonstrated goal (dots),
/// the rails in metres and the joints in radians.
fn draw_arm_demonstration(path: &Path) -> Result<(), PlotError> {
    let err = draw_err(path);
    let labels = font_available();
    let arm = TableTennisArm::new();
    let replay = arm.trajectory(&arm.demo_goal());
    let dt = 0.01;
    let demo: Vec<[f64; table_tennis_arm::DOF]> =
        (0..replay.len()).map(|n| table_tennis_arm::demo_stroke(n as f64 * dt)).collect();
    let root = BitMapBackend::new(path, (1200, 700)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let root = if labels {
        root.titled(
            "table-tennis-arm: the demonstrated forehand (lines) and its DMP replay (dots)",
            ("sans-serif", 20),
        )
        .map_err(|e| err(&e))?
    } else {
        root
    };
    let (rails, joints) = root.split_horizontally(400);
    let names = ["rail x", "rail y", "q1", "q2", "q3", "q4", "q5", "q6", "q7"];
    let t_end = (replay.len() - 1) as f64 * dt;
    for (area, dofs, y_range, y_desc) in
        [(&rails, 0..2, -2.3..0.2, "rail position (m)"), (&joints, 2..9, -3.0..3.0, "joint angle (rad)")]
    {
        let mut chart = ChartBuilder::on(area)
            .margin(15)
            .x_label_area_size(if labels { 35 } else { 5 })
            .y_label_area_size(if labels { 55 } else { 5 })
            .build_cartesian_2d(0.0..t_end, y_range)
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        if labels {
            mesh.x_desc("time (s)").y_desc(y_desc);
        } else {
            mesh.disable_x_axis().disable_y_axis();
        }
        mesh.draw().map_err(|e| err(&e))?;
        for (k, dof) in dofs.enumerate() {
            let colour = Palette99::pick(k).to_rgba();
            let line: Vec<(f64, f64)> =
                demo.iter().enumerate().map(|(n, q)| (n as f64 * dt, q[dof])).collect();
            let series =
                chart.draw_series(LineSeries::new(line, colour.stroke_width(2))).map_err(|e| err(&e))?;
            if labels {
                series.label(names[dof]).legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
                });
            }
            chart
                .draw_series(
                    replay
                        .iter()
                        .enumerate()
                        .step_by(4)
                        .map(|(n, q)| Circle::new((n as f64 * dt, q[dof]), 2, colour.filled())),
                )
                .map_err(|e| err(&e))?;
        }
        if labels {
            legend(&mut chart, SeriesLabelPosition::LowerRight, 14).map_err(|e| err(&e))?;
        }
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The arm's final poses (links as lines from the base) with their goals.
fn draw_poses(path: &Path, title: &str, poses: &[(Vec<f64>, [f64; LINKS])]) -> Result<(), PlotError> {
    let err = draw_err(path);
    let labels = font_available();
    let root = BitMapBackend::new(path, (800, 800)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut builder = ChartBuilder::on(&root);
    builder.margin(20).x_label_area_size(if labels { 35 } else { 5 }).y_label_area_size(if labels {
        45
    } else {
        5
    });
    if labels {
        builder.caption(title, ("sans-serif", 20));
    }
    let mut chart = builder.build_cartesian_2d(-1.0..5.2, -3.6..3.6).map_err(|e| err(&e))?;
    let mut mesh = chart.configure_mesh();
    if labels {
        mesh.x_desc("x").y_desc("y");
    } else {
        mesh.disable_x_axis().disable_y_axis();
    }
    mesh.draw().map_err(|e| err(&e))?;
    for (k, (goal, angles)) in poses.iter().enumerate() {
        let colour = COLOURS[k % COLOURS.len()];
        let mut joints = vec![(0.0, 0.0)];
        let (mut x, mut y, mut theta) = (0.0, 0.0, 0.0);
        for q in angles {
            theta += q;
            x += libm::cos(theta);
            y += libm::sin(theta);
            joints.push((x, y));
        }
        chart.draw_series(LineSeries::new(joints.clone(), colour.stroke_width(3))).map_err(|e| err(&e))?;
        chart.draw_series(joints.iter().map(|&p| Circle::new(p, 3, colour.filled()))).map_err(|e| err(&e))?;
        chart
            .draw_series(std::iter::once(Cross::new((goal[0], goal[1]), 8, colour.stroke_width(2))))
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// The reward at every grid context: a heat map (blue low, yellow high)
/// with a colour bar for 2-D contexts, a curve for 1-D ones.
fn draw_reward_map(
    path: &Path,
    title: &str,
    env: &dyn Env,
    grid: &[Vec<f64>],
    rewards: &[f64],
    n: usize,
) -> Result<(), PlotError> {
    let err = draw_err(path);
    let labels = font_available();
    let names = context_names(env.task_id(), env.context_dim());
    let finite: Vec<f64> = rewards.iter().copied().filter(|r| r.is_finite()).collect();
    if finite.is_empty() {
        return Err(PlotError::Draw {
            path: path.to_owned(),
            message: "no episode gave a finite reward".into(),
        });
    }
    let (lo, hi) = finite.iter().fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), &r| (a.min(r), b.max(r)));
    let span = if hi > lo { hi - lo } else { 1.0 };
    let b = env.context_bounds();
    let root = BitMapBackend::new(path, (900, 760)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let (main, bar) = root.split_horizontally(780);
    let mut builder = ChartBuilder::on(&main);
    builder.margin(20).x_label_area_size(if labels { 40 } else { 5 }).y_label_area_size(if labels {
        60
    } else {
        5
    });
    if labels {
        builder.caption(format!("reward of the policy's mean action: {title}"), ("sans-serif", 16));
    }
    if env.context_dim() == 1 {
        let mut chart = builder
            .build_cartesian_2d(b.low()[0]..b.high()[0], (lo - 0.05 * span)..(hi + 0.05 * span))
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        if labels {
            mesh.x_desc(names[0].as_str()).y_desc("reward");
        }
        mesh.draw().map_err(|e| err(&e))?;
        let pts: Vec<(f64, f64)> =
            grid.iter().zip(rewards).filter(|(_, r)| r.is_finite()).map(|(c, &r)| (c[0], r)).collect();
        chart.draw_series(LineSeries::new(pts, COLOURS[0].stroke_width(2))).map_err(|e| err(&e))?;
    } else {
        let (dx, dy) =
            ((b.high()[0] - b.low()[0]) / (n - 1) as f64, (b.high()[1] - b.low()[1]) / (n - 1) as f64);
        let mut chart = builder
            .build_cartesian_2d(
                (b.low()[0] - 0.5 * dx)..(b.high()[0] + 0.5 * dx),
                (b.low()[1] - 0.5 * dy)..(b.high()[1] + 0.5 * dy),
            )
            .map_err(|e| err(&e))?;
        let mut mesh = chart.configure_mesh();
        if labels {
            mesh.x_desc(names[0].as_str()).y_desc(names[1].as_str());
        }
        mesh.disable_mesh().draw().map_err(|e| err(&e))?;
        chart
            .draw_series(grid.iter().zip(rewards).map(|(c, &r)| {
                let colour = if r.is_finite() { viridis((r - lo) / span) } else { RGBColor(200, 200, 200) };
                Rectangle::new(
                    [(c[0] - 0.5 * dx, c[1] - 0.5 * dy), (c[0] + 0.5 * dx, c[1] + 0.5 * dy)],
                    colour.filled(),
                )
            }))
            .map_err(|e| err(&e))?;
    }
    // The colour bar (or, for a curve, the reward range) on the right.
    // Ticks a rounding error away from 0 are 0.
    let tick = |v: &f64| crate::plot::tick_label(&if v.abs() < 1e-9 * span { 0.0 } else { *v });
    colour_bar(&bar, lo..(lo + span), "reward", &tick, &viridis).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    Ok(())
}

/// A viridis-like colour for `t ∈ [0, 1]` (dark blue to yellow).
fn viridis(t: f64) -> RGBColor {
    let t = t.clamp(0.0, 1.0);
    let stops = [
        (68.0, 1.0, 84.0),
        (59.0, 82.0, 139.0),
        (33.0, 145.0, 140.0),
        (94.0, 201.0, 98.0),
        (253.0, 231.0, 37.0),
    ];
    let x = t * (stops.len() - 1) as f64;
    let i = (x.floor() as usize).min(stops.len() - 2);
    let f = x - i as f64;
    let (a, b) = (stops[i], stops[i + 1]);
    RGBColor((a.0 + f * (b.0 - a.0)) as u8, (a.1 + f * (b.1 - a.1)) as u8, (a.2 + f * (b.2 - a.2)) as u8)
}
