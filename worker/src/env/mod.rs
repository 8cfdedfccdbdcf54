//! The environment interface and the built-in tasks.
//!
//! An [`Env`] is a pure function from `(context, action)` to an [`Outcome`]:
//! it holds only constants and tables precomputed at construction (DMP basis
//! matrices, a learned stroke shape), takes `&self`, and carries nothing from
//! one episode to the next. The same inputs give the same bits on every host
//! (see the crate docs on `libm`).
//!
//! | task id        | context                         | action                          |
//! |----------------|---------------------------------|---------------------------------|
//! | `toy`          | `s ∈ [−1,1]²`                   | `a ∈ R³`                        |
//! | `reaching`     | goal `(x, y) ∈ [0,3]×[−3,3]`    | 25 DMP forcing weights (rad)    |
//! | `reaching-1d`  | goal `y ∈ [−3,3]`, `x = 1.5`    | 25 DMP forcing weights (rad)    |
//! | `table-tennis` | ball launch velocity `(vx, vy)` | racket stroke end point (m), boxed |
//! | `table-tennis-arm` | ball launch velocity `(vx, vy)` | 9 DMP goals of a 7-joint arm on rails, boxed by its limits |
//!
//! Inputs are checked before anything is simulated: wrong lengths, NaN or
//! infinite numbers, contexts outside the context box and actions outside
//! declared action bounds are an [`EnvError`], never a panic.

pub mod reaching;
pub mod table_tennis;
pub mod table_tennis_arm;
pub mod toy;

use std::fmt;

use curio_proto::TaskSpec;

pub use reaching::Reaching;
pub use table_tennis::{TableTennis, TableTennisConfig};
pub use table_tennis_arm::TableTennisArm;
pub use toy::{Toy, ToyNonFinite};

/// The ids [`make_env`] knows, in the order they are listed to users.
pub const KNOWN_TASKS: [&str; 5] = ["toy", "reaching", "reaching-1d", "table-tennis", "table-tennis-arm"];

/// Most diagnostics an [`Outcome`] carries (kept inline, so a rollout does not
/// allocate).
pub const MAX_DIAGNOSTICS: usize = 6;

/// An episodic task: one rollout per `(context, action)` pair.
///
/// Object safe, so workers hold a `Box<dyn Env>` chosen by task id.
pub trait Env: Send + Sync + fmt::Debug {
    /// The task id, e.g. `"reaching"`; what workers announce to the learner.
    fn task_id(&self) -> &str;

    /// The box the contexts live in (its dimension is the context dimension).
    fn context_bounds(&self) -> &BoxBounds;

    /// Number of action entries.
    fn action_dim(&self) -> usize;

    /// The box actions must lie in, if the task has one (none by default).
    /// Samplers clip to it.
    fn action_bounds(&self) -> Option<&BoxBounds> {
        None
    }

    /// Names of the diagnostics every [`Outcome`] of this task carries, in
    /// order (fixed per task, so they can be columns of a table).
    fn diagnostic_names(&self) -> &'static [&'static str];

    /// Mean and standard deviation of the initial policy, one entry each per
    /// action dimension: where exploration starts before anything is
    /// learned (an experiment file may override both).
    fn initial_exploration(&self) -> (Vec<f64>, Vec<f64>);

    /// The task as data: what the learner needs to know of it without
    /// running it.
    fn spec(&self) -> TaskSpec {
        let (initial_mean, initial_std) = self.initial_exploration();
        TaskSpec {
            task_id: self.task_id().to_owned(),
            context_box: self.context_bounds().clone(),
            action_dim: u32::try_from(self.action_dim()).unwrap_or(u32::MAX),
            action_bounds: self.action_bounds().cloned(),
            initial_mean,
            initial_std,
            diagnostics: self.diagnostic_names().iter().map(|&d| d.to_owned()).collect(),
        }
    }

    /// Runs one episode.
    ///
    /// # Errors
    /// An [`EnvError`] if `context` or `action` has the wrong length, a
    /// non-finite entry, or lies outside its box.
    fn rollout(&self, context: &[f64], action: &[f64]) -> Result<Outcome, EnvError>;

    /// Runs several episodes, in order, one outcome per input. The default
    /// runs them one by one with [`rollout`](Self::rollout); an environment
    /// that gains from having several at once (an external program, which
    /// is sent the next episode before it answers the last) overrides it.
    /// An override may clip an input's action into the action bounds; the
    /// caller reports the action as it is after the call.
    fn rollout_batch(&self, episodes: &mut [EpisodeInput<'_>]) -> Vec<Result<Outcome, EnvError>> {
        episodes.iter().map(|e| self.rollout(e.context, e.action)).collect()
    }

    /// Context dimension.
    fn context_dim(&self) -> usize {
        self.context_bounds().dim()
    }
}

/// One episode for [`Env::rollout_batch`]: its key, context and action.
#[derive(Debug)]
pub struct EpisodeInput<'a> {
    /// The run it belongs to (empty when it is not known).
    pub run_id: &'a str,
    /// Trial within the run.
    pub trial: u32,
    /// Learner iteration.
    pub iteration: u32,
    /// Episode index within the trial's iteration.
    pub episode: u64,
    /// The context.
    pub context: &'a [f64],
    /// The action; an environment may clip it into its bounds.
    pub action: &'a mut [f64],
}

/// Builds the task with the given id.
///
/// # Errors
/// [`EnvError::UnknownTask`] (listing [`KNOWN_TASKS`]) for any other id
/// than those, `toy-non-finite`, a task for tests ([`ToyNonFinite`]), and
/// `toy-poly`, toy with polynomials for sines ([`Toy::polynomial`]).
pub fn make_env(task_id: &str) -> Result<Box<dyn Env>, EnvError> {
    match task_id {
        "toy" => Ok(Box::new(Toy::new())),
        "reaching" => Ok(Box::new(Reaching::planar())),
        "reaching-1d" => Ok(Box::new(Reaching::fixed_x())),
        "table-tennis" => Ok(Box::new(TableTennis::new())),
        "table-tennis-arm" => Ok(Box::new(TableTennisArm::new())),
        "toy-non-finite" => Ok(Box::new(ToyNonFinite::new())),
        "toy-poly" => Ok(Box::new(Toy::polynomial())),
        other => Err(EnvError::UnknownTask { given: other.to_owned() }),
    }
}

/// The [`TaskSpec`] of the built-in task with the given id.
///
/// # Errors
/// [`EnvError::UnknownTask`] as in [`make_env`].
pub fn task_spec(task_id: &str) -> Result<TaskSpec, EnvError> {
    make_env(task_id).map(|env| env.spec())
}

/// Why an episode could not be run.
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
#[non_exhaustive]
pub enum EnvError {
    /// No task has this id.
    #[error(
        "unknown task id `{given}`, use one of: toy, reaching, reaching-1d, table-tennis, table-tennis-arm"
    )]
    UnknownTask {
        /// The id asked for.
        given: String,
    },
    /// The context has the wrong number of entries.
    #[error("context has {got} entries, the task expects {expected}")]
    ContextDim {
        /// Task's context dimension.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The action has the wrong number of entries.
    #[error("action has {got} entries, the task expects {expected}")]
    ActionDim {
        /// Task's action dimension.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// An input entry is NaN or infinite.
    #[error("{input} entry {index} is {value}, pass finite numbers only")]
    NonFinite {
        /// `"context"` or `"action"`.
        input: &'static str,
        /// Position of the entry.
        index: usize,
        /// The offending value.
        value: f64,
    },
    /// An external program could not run the episode: it answered with an
    /// error, broke the protocol, crashed or hung (the text says which,
    /// with its last stderr lines), or the worker gave up on it.
    #[error("{0}")]
    Program(String),
    /// An input entry lies outside its box.
    #[error("{input} entry {index} is {value}, keep it within [{low}, {high}]")]
    OutOfBounds {
        /// `"context"` or `"action"`.
        input: &'static str,
        /// Position of the entry.
        index: usize,
        /// The offending value.
        value: f64,
        /// Lower bound of the entry.
        low: f64,
        /// Upper bound of the entry.
        high: f64,
    },
}

pub use curio_proto::bounds::{BoundsError, BoxBounds};

/// What an episode produced: the reward and a fixed, task-specific list of
/// named diagnostics (see [`Env::diagnostic_names`]).
#[derive(Clone, Copy, PartialEq)]
pub struct Outcome {
    /// The episode's return.
    pub reward: f64,
    names: &'static [&'static str],
    values: [f64; MAX_DIAGNOSTICS],
}

impl Outcome {
    /// An outcome with `values[i]` named `names[i]`.
    ///
    /// # Panics
    /// If the lengths differ or exceed [`MAX_DIAGNOSTICS`]; tasks call this
    /// with constant lists, so that is a bug in the task.
    #[must_use]
    pub fn new(reward: f64, names: &'static [&'static str], values: &[f64]) -> Self {
        assert!(names.len() == values.len() && values.len() <= MAX_DIAGNOSTICS, "diagnostics mismatch");
        let mut v = [0.0; MAX_DIAGNOSTICS];
        v[..values.len()].copy_from_slice(values);
        Self { reward, names, values: v }
    }

    /// The diagnostic values, in the order of [`names`](Self::names).
    #[must_use]
    pub fn values(&self) -> &[f64] {
        &self.values[..self.names.len()]
    }

    /// The diagnostic names.
    #[must_use]
    pub fn names(&self) -> &'static [&'static str] {
        self.names
    }

    /// `(name, value)` pairs.
    pub fn diagnostics(&self) -> impl Iterator<Item = (&'static str, f64)> + '_ {
        self.names.iter().copied().zip(self.values().iter().copied())
    }

    /// The diagnostic called `name`, if the task reports one.
    #[must_use]
    pub fn get(&self, name: &str) -> Option<f64> {
        self.diagnostics().find(|(n, _)| *n == name).map(|(_, v)| v)
    }
}

impl fmt::Debug for Outcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let mut s = f.debug_struct("Outcome");
        s.field("reward", &self.reward);
        for (n, v) in self.diagnostics() {
            s.field(n, &v);
        }
        s.finish()
    }
}

fn check_vector(
    input: &'static str,
    x: &[f64],
    expected: usize,
    bounds: Option<&BoxBounds>,
) -> Result<(), EnvError> {
    if x.len() != expected {
        return Err(match input {
            "context" => EnvError::ContextDim { expected, got: x.len() },
            _ => EnvError::ActionDim { expected, got: x.len() },
        });
    }
    for (index, &value) in x.iter().enumerate() {
        if !value.is_finite() {
            return Err(EnvError::NonFinite { input, index, value });
        }
    }
    if let Some(b) = bounds {
        for (index, ((&value, &low), &high)) in x.iter().zip(b.low()).zip(b.high()).enumerate() {
            if !(low <= value && value <= high) {
                return Err(EnvError::OutOfBounds { input, index, value, low, high });
            }
        }
    }
    Ok(())
}

/// The input checks every built-in task runs first: lengths, finiteness, the
/// context box and (when declared) the action box.
///
/// # Errors
/// The first problem found, context before action.
pub fn check_inputs(env: &dyn Env, context: &[f64], action: &[f64]) -> Result<(), EnvError> {
    check_vector("context", context, env.context_dim(), Some(env.context_bounds()))?;
    check_vector("action", action, env.action_dim(), env.action_bounds())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_built_in_spec_is_valid_and_describes_its_env() {
        for id in KNOWN_TASKS {
            let env = make_env(id).unwrap();
            let spec = task_spec(id).unwrap();
            spec.validate().unwrap_or_else(|e| panic!("{id}: {e}"));
            assert_eq!(spec.task_id, id);
            assert_eq!(spec.context_box, *env.context_bounds(), "{id}");
            assert_eq!(spec.action_dim(), env.action_dim(), "{id}");
            assert_eq!(spec.action_bounds.as_ref(), env.action_bounds(), "{id}");
            assert_eq!(spec.diagnostics, env.diagnostic_names(), "{id}");
            // A rollout at the initial mean is a valid episode.
            let mid: Vec<f64> = env
                .context_bounds()
                .low()
                .iter()
                .zip(env.context_bounds().high())
                .map(|(l, h)| 0.5 * (l + h))
                .collect();
            env.rollout(&mid, &spec.initial_mean).unwrap_or_else(|e| panic!("{id}: {e}"));
        }
        assert!(matches!(task_spec("pong"), Err(EnvError::UnknownTask { .. })));
    }

    #[test]
    fn initial_exploration_keeps_the_values_runs_were_recorded_with() {
        // The learner's initial policies before tasks declared them; the
        // golden digests of every preset depend on these values.
        let spec = |id| task_spec(id).unwrap();
        assert_eq!((spec("toy").initial_mean, spec("toy").initial_std), (vec![0.0; 3], vec![1.0; 3]));
        for id in ["reaching", "reaching-1d"] {
            assert_eq!((spec(id).initial_mean, spec(id).initial_std), (vec![0.0; 25], vec![0.3; 25]));
        }
        let tt = spec("table-tennis");
        assert_eq!((tt.initial_mean, tt.initial_std), (vec![-1.25, 0.4, 0.4], vec![0.2, 0.3, 0.15]));
    }

    #[test]
    fn make_env_knows_every_listed_id_and_lists_them_on_error() {
        for id in KNOWN_TASKS {
            let env = make_env(id).unwrap();
            assert_eq!(env.task_id(), id);
            assert!(env.context_dim() > 0 && env.action_dim() > 0);
            assert!(env.diagnostic_names().len() <= MAX_DIAGNOSTICS);
        }
        let e = make_env("pong").unwrap_err();
        assert_eq!(e, EnvError::UnknownTask { given: "pong".into() });
        let msg = e.to_string();
        for id in KNOWN_TASKS {
            assert!(msg.contains(id), "{msg}");
        }
        assert!(!msg.ends_with('.'));
    }

    #[test]
    fn every_task_rejects_bad_inputs_with_typed_errors() {
        for id in KNOWN_TASKS {
            let env = make_env(id).unwrap();
            let (cd, ad) = (env.context_dim(), env.action_dim());
            let ctx: Vec<f64> = env.context_bounds().low().to_vec();
            let act: Vec<f64> = match env.action_bounds() {
                Some(b) => b.low().to_vec(),
                None => vec![0.0; ad],
            };
            env.rollout(&ctx, &act).unwrap();
            assert_eq!(
                env.rollout(&ctx[..cd - 1], &act),
                Err(EnvError::ContextDim { expected: cd, got: cd - 1 })
            );
            assert_eq!(env.rollout(&ctx, &[0.0; 40]), Err(EnvError::ActionDim { expected: ad, got: 40 }));
            let mut bad = ctx.clone();
            bad[cd - 1] = f64::NAN;
            assert!(matches!(
                env.rollout(&bad, &act),
                Err(EnvError::NonFinite { input: "context", index, .. }) if index == cd - 1
            ));
            let mut bad = act.clone();
            bad[0] = f64::INFINITY;
            assert!(matches!(
                env.rollout(&ctx, &bad),
                Err(EnvError::NonFinite { input: "action", index: 0, .. })
            ));
            let mut out = ctx.clone();
            out[0] = env.context_bounds().high()[0] + 1.0;
            assert!(matches!(
                env.rollout(&out, &act),
                Err(EnvError::OutOfBounds { input: "context", index: 0, .. })
            ));
            if let Some(b) = env.action_bounds() {
                let mut out = act.clone();
                out[0] = b.low()[0] - 1e-9;
                assert!(matches!(
                    env.rollout(&ctx, &out),
                    Err(EnvError::OutOfBounds { input: "action", .. })
                ));
            }
        }
    }

    #[test]
    fn rollouts_carry_no_state_between_episodes() {
        for id in KNOWN_TASKS {
            let env = make_env(id).unwrap();
            let b = env.context_bounds();
            let mid: Vec<f64> = b.low().iter().zip(b.high()).map(|(l, h)| 0.5 * (l + h)).collect();
            let act = |t: f64| -> Vec<f64> {
                match env.action_bounds() {
                    Some(a) => a.low().iter().zip(a.high()).map(|(l, h)| l + t * (h - l)).collect(),
                    None => (0..env.action_dim()).map(|i| t * libm::sin(i as f64)).collect(),
                }
            };
            let bits =
                |o: Outcome| (o.reward.to_bits(), o.values().iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            let first = bits(env.rollout(&mid, &act(0.4)).unwrap());
            let other = bits(env.rollout(b.high(), &act(0.9)).unwrap());
            assert_ne!(first, other, "{id}: different inputs, different outcome");
            assert_eq!(first, bits(env.rollout(&mid, &act(0.4)).unwrap()), "{id}");
            assert_eq!(first, bits(make_env(id).unwrap().rollout(&mid, &act(0.4)).unwrap()), "{id}");
        }
    }

    #[test]
    fn bounds_validate_contain_and_clip() {
        assert!(BoxBounds::new(vec![0.0], vec![1.0, 2.0]).is_err());
        assert!(BoxBounds::new(vec![1.0], vec![0.0]).is_err());
        assert!(BoxBounds::new(vec![f64::NAN], vec![0.0]).is_err());
        let b = BoxBounds::new(vec![-1.0, 0.0], vec![1.0, 2.0]).unwrap();
        assert!(b.contains(&[1.0, 0.0]));
        assert!(!b.contains(&[1.5, 0.0]));
        assert!(!b.contains(&[0.0]));
        let mut x = [-3.0, 2.5];
        b.clip(&mut x);
        assert_eq!(x, [-1.0, 2.0]);
        let mut x = [0.25, 1.0];
        b.clip(&mut x);
        assert_eq!(x, [0.25, 1.0]);
    }

    #[test]
    fn outcome_names_its_values() {
        const NAMES: &[&str] = &["a", "b"];
        let o = Outcome::new(-1.5, NAMES, &[3.0, 4.0]);
        assert_eq!(o.get("b"), Some(4.0));
        assert_eq!(o.get("c"), None);
        assert_eq!(o.values(), &[3.0, 4.0]);
        assert_eq!(format!("{o:?}"), "Outcome { reward: -1.5, a: 3.0, b: 4.0 }");
    }
}
