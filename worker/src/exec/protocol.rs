//! The exec protocol's messages: one JSON object per line, each with a
//! `"type"`, on the program's stdin (from the worker) and stdout (from the
//! program). worker/PROTOCOL.md is the reference; this module is its
//! implementation and its golden examples are the tests below.
//!
//! Every line from the program is at most [`MAX_LINE`] bytes and is checked
//! here before the worker acts on it: known types and fields only (an
//! unknown field is an error, not ignored), the right JSON types, dimensions
//! within the wire limits, finite bounds, names within the wire's name
//! limits. Whether a result fits the episode it answers (its id, its number
//! of diagnostics) is checked by the driver, which knows the episode.

use curio_proto::BoxBounds;
use curio_proto::codec::limits::{MAX_DIM, MAX_FACTS, MAX_NAME_LEN, MAX_TEXT_LEN};

use super::json::{self, Value};
use crate::env::MAX_DIAGNOSTICS;

/// The version of this protocol; a program's hello must say it. The worker
/// also passes it to the program in the environment variable
/// `CURIO_EXEC_PROTOCOL`.
pub const EXEC_PROTOCOL_VERSION: u64 = 1;

/// Longest line either side may write, newline included.
pub const MAX_LINE: usize = 1 << 20;

/// What the program says about itself, once, as its first line.
#[derive(Clone, Debug, PartialEq)]
pub struct ProgramHello {
    /// The task id, e.g. `"reaching"`.
    pub task: String,
    /// The box contexts live in (its dimension is the context dimension).
    pub context_box: BoxBounds,
    /// Number of action entries.
    pub action_dim: usize,
    /// The box actions must lie in, if any.
    pub action_bounds: Option<BoxBounds>,
    /// Whether the episodes run on a real robot (precious, one at a time).
    pub hardware: bool,
    /// Longest one episode may take, in milliseconds; 0 says nothing.
    pub episode_ms: u64,
    /// Names of the diagnostics every result carries, in order.
    pub diagnostics: Vec<String>,
    /// `(name, value)` facts such as the robot's name and firmware.
    pub facts: Vec<(String, String)>,
}

/// One line from the program.
#[derive(Clone, Debug, PartialEq)]
pub enum FromProgram {
    /// Its hello.
    Hello(ProgramHello),
    /// The outcome of episode `id`: its reward and diagnostics (possibly
    /// non-finite: the worker reports those as a non-finite outcome).
    Result {
        /// The id of the episode request it answers.
        id: u64,
        /// The episode's return.
        reward: f64,
        /// The diagnostics, in the hello's order.
        diagnostics: Vec<f64>,
    },
    /// Episode `id` failed; `reason` says why.
    Error {
        /// The id of the episode request it answers.
        id: u64,
        /// Why.
        reason: String,
    },
    /// The program needs a person before it can go on (e.g. "reset the
    /// ball"): the worker pauses until the operator answers.
    NeedsOperator {
        /// What the operator should do.
        reason: String,
    },
    /// The operator has done what the program asked for.
    OperatorDone,
}

/// One line to the program.
#[derive(Clone, Debug, PartialEq)]
pub enum ToProgram<'a> {
    /// Run one episode and answer with a result or an error of the same id.
    Episode {
        /// Increases by one per request over the program's life.
        id: u64,
        /// The run.
        run: &'a str,
        /// Trial within the run.
        trial: u32,
        /// Learner iteration.
        iteration: u32,
        /// Episode index within the trial's iteration.
        episode: u64,
        /// The context.
        context: &'a [f64],
        /// The action, within the declared bounds.
        action: &'a [f64],
    },
    /// The operator paused the worker: no episode follows until `Resume`.
    Pause {
        /// Why.
        reason: &'a str,
    },
    /// The pause is over.
    Resume,
    /// The worker is leaving: bring the robot to a safe state and exit.
    Stop {
        /// Why.
        reason: &'a str,
    },
}

impl ToProgram<'_> {
    /// The line, without its newline.
    #[must_use]
    pub fn encode(&self) -> String {
        let mut s = String::with_capacity(128);
        match self {
            ToProgram::Episode { id, run, trial, iteration, episode, context, action } => {
                s.push_str("{\"type\":\"episode\",\"id\":");
                s.push_str(&id.to_string());
                s.push_str(",\"run\":");
                json::write_str(&mut s, run);
                s.push_str(&format!(",\"trial\":{trial},\"iteration\":{iteration},\"episode\":{episode}"));
                s.push_str(",\"context\":");
                json::write_f64s(&mut s, context);
                s.push_str(",\"action\":");
                json::write_f64s(&mut s, action);
                s.push('}');
            }
            ToProgram::Pause { reason } => {
                s.push_str("{\"type\":\"pause\",\"reason\":");
                json::write_str(&mut s, reason);
                s.push('}');
            }
            ToProgram::Resume => s.push_str("{\"type\":\"resume\"}"),
            ToProgram::Stop { reason } => {
                s.push_str("{\"type\":\"stop\",\"reason\":");
                json::write_str(&mut s, reason);
                s.push('}');
            }
        }
        s
    }
}

/// The fields of one object, taken one by one; what is left at the end is
/// unknown.
struct Fields(Vec<(String, Value)>);

impl Fields {
    fn take(&mut self, key: &str) -> Option<Value> {
        let i = self.0.iter().position(|(k, _)| k == key)?;
        Some(self.0.swap_remove(i).1)
    }

    fn need(&mut self, key: &str) -> Result<Value, String> {
        self.take(key).ok_or_else(|| format!("field \"{key}\" is missing"))
    }

    fn finish(self, what: &str) -> Result<(), String> {
        match self.0.first() {
            None => Ok(()),
            Some((k, _)) => Err(format!("unknown field \"{k}\" in {what}")),
        }
    }
}

fn uint(key: &str, v: Value) -> Result<u64, String> {
    match v {
        Value::Num { int: Some(n), .. } => Ok(n),
        _ => Err(format!("\"{key}\" must be a non-negative integer")),
    }
}

fn number(key: &str, v: Value) -> Result<f64, String> {
    match v {
        Value::Num { value, .. } => Ok(value),
        _ => Err(format!("\"{key}\" must be a number")),
    }
}

fn boolean(key: &str, v: Value) -> Result<bool, String> {
    match v {
        Value::Bool(b) => Ok(b),
        _ => Err(format!("\"{key}\" must be true or false")),
    }
}

fn string(key: &str, v: Value, max: usize) -> Result<String, String> {
    match v {
        Value::Str(s) if s.len() <= max => Ok(s),
        Value::Str(s) => Err(format!("\"{key}\" is {} bytes long, keep it within {max}", s.len())),
        _ => Err(format!("\"{key}\" must be a string")),
    }
}

fn name(key: &str, v: Value) -> Result<String, String> {
    let s = string(key, v, MAX_NAME_LEN)?;
    if s.is_empty() {
        return Err(format!("\"{key}\" must not be empty"));
    }
    Ok(s)
}

fn numbers(key: &str, v: Value, max: usize) -> Result<Vec<f64>, String> {
    let Value::Arr(items) = v else { return Err(format!("\"{key}\" must be an array of numbers")) };
    if items.len() > max {
        return Err(format!("\"{key}\" has {} entries, at most {max} are allowed", items.len()));
    }
    items.into_iter().map(|x| number(key, x)).collect()
}

fn bounds(key: &str, v: Value, dim: Option<usize>) -> Result<BoxBounds, String> {
    let Value::Obj(members) = v else {
        return Err(format!("\"{key}\" must be an object {{\"low\": [...], \"high\": [...]}}"));
    };
    let mut f = Fields(members);
    let low = numbers("low", f.need("low").map_err(|e| format!("{key}: {e}"))?, MAX_DIM)?;
    let high = numbers("high", f.need("high").map_err(|e| format!("{key}: {e}"))?, MAX_DIM)?;
    f.finish(key)?;
    if low.is_empty() {
        return Err(format!("\"{key}\" must have at least one dimension"));
    }
    if let Some(d) = dim
        && low.len() != d
    {
        return Err(format!("\"{key}\" has {} dimensions, the action has {d}", low.len()));
    }
    BoxBounds::new(low, high).map_err(|e| format!("\"{key}\": {e}"))
}

/// Parses and checks one line from the program (without its newline).
///
/// # Errors
/// A message saying what is wrong, for the log and the failed episode.
pub fn parse_line(line: &str) -> Result<FromProgram, String> {
    let Value::Obj(members) = json::parse(line)? else {
        return Err("a line must be a JSON object".into());
    };
    let mut f = Fields(members);
    let kind = match f.need("type")? {
        Value::Str(s) => s,
        _ => return Err("\"type\" must be a string".into()),
    };
    let msg = match kind.as_str() {
        "hello" => {
            let protocol = uint("protocol", f.need("protocol")?)?;
            if protocol != EXEC_PROTOCOL_VERSION {
                return Err(format!(
                    "the program speaks exec protocol {protocol}, this worker speaks {EXEC_PROTOCOL_VERSION}"
                ));
            }
            let task = name("task", f.need("task")?)?;
            let context_box = bounds("context_box", f.need("context_box")?, None)?;
            let action_dim = uint("action_dim", f.need("action_dim")?)?;
            if action_dim == 0 || action_dim > MAX_DIM as u64 {
                return Err(format!("\"action_dim\" is {action_dim}, use 1 to {MAX_DIM}"));
            }
            let action_dim = action_dim as usize;
            let action_bounds = match f.take("action_bounds") {
                None | Some(Value::Null) => None,
                Some(v) => Some(bounds("action_bounds", v, Some(action_dim))?),
            };
            let hardware = f.take("hardware").map_or(Ok(false), |v| boolean("hardware", v))?;
            let episode_ms = f.take("episode_ms").map_or(Ok(0), |v| uint("episode_ms", v))?;
            let diagnostics = match f.take("diagnostics") {
                None => Vec::new(),
                Some(Value::Arr(items)) => {
                    if items.len() > MAX_DIAGNOSTICS {
                        return Err(format!(
                            "{} diagnostics declared, at most {MAX_DIAGNOSTICS} are allowed",
                            items.len()
                        ));
                    }
                    let names =
                        items.into_iter().map(|v| name("diagnostics", v)).collect::<Result<Vec<_>, _>>()?;
                    for (i, n) in names.iter().enumerate() {
                        if names[..i].contains(n) {
                            return Err(format!("diagnostic \"{n}\" is declared twice"));
                        }
                    }
                    names
                }
                Some(_) => return Err("\"diagnostics\" must be an array of names".into()),
            };
            let facts = match f.take("facts") {
                None => Vec::new(),
                Some(Value::Obj(members)) => {
                    if members.len() > MAX_FACTS {
                        return Err(format!(
                            "{} facts given, at most {MAX_FACTS} are allowed",
                            members.len()
                        ));
                    }
                    let mut facts = Vec::with_capacity(members.len());
                    for (k, v) in members {
                        if k.is_empty() || k.len() > MAX_NAME_LEN {
                            return Err(format!("a fact's name must be 1 to {MAX_NAME_LEN} bytes long"));
                        }
                        let v = string(&k, v, MAX_NAME_LEN)?;
                        facts.push((k, v));
                    }
                    facts
                }
                Some(_) => return Err("\"facts\" must be an object of strings".into()),
            };
            f.finish("hello")?;
            FromProgram::Hello(ProgramHello {
                task,
                context_box,
                action_dim,
                action_bounds,
                hardware,
                episode_ms,
                diagnostics,
                facts,
            })
        }
        "result" => {
            let id = uint("id", f.need("id")?)?;
            let reward = number("reward", f.need("reward")?)?;
            let diagnostics = match f.take("diagnostics") {
                None => Vec::new(),
                Some(v) => numbers("diagnostics", v, MAX_DIAGNOSTICS)?,
            };
            f.finish("result")?;
            FromProgram::Result { id, reward, diagnostics }
        }
        "error" => {
            let id = uint("id", f.need("id")?)?;
            let reason = string("reason", f.need("reason")?, MAX_TEXT_LEN)?;
            f.finish("error")?;
            FromProgram::Error { id, reason }
        }
        "needs_operator" => {
            let reason = name("reason", f.need("reason")?)?;
            f.finish("needs_operator")?;
            FromProgram::NeedsOperator { reason }
        }
        "operator_done" => {
            f.finish("operator_done")?;
            FromProgram::OperatorDone
        }
        other => {
            let mut shown = other.to_owned();
            shown.truncate(64);
            return Err(format!(
                "unknown message type \"{shown}\", use hello, result, error, needs_operator or operator_done"
            ));
        }
    };
    Ok(msg)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The golden example of worker/PROTOCOL.md's session, line by line.
    #[test]
    fn golden_lines_from_the_program_parse_to_their_messages() {
        let hello = r#"{"type":"hello","protocol":1,"task":"reaching","context_box":{"low":[0.0,-3.0],"high":[3.0,3.0]},"action_dim":2,"action_bounds":{"low":[-1.0,-1.0],"high":[1.0,1.0]},"hardware":true,"episode_ms":4000,"diagnostics":["distance"],"facts":{"robot":"arm-7","firmware":"2.1"}}"#;
        assert_eq!(
            parse_line(hello).unwrap(),
            FromProgram::Hello(ProgramHello {
                task: "reaching".into(),
                context_box: BoxBounds::new(vec![0.0, -3.0], vec![3.0, 3.0]).unwrap(),
                action_dim: 2,
                action_bounds: Some(BoxBounds::new(vec![-1.0; 2], vec![1.0; 2]).unwrap()),
                hardware: true,
                episode_ms: 4000,
                diagnostics: vec!["distance".into()],
                facts: vec![("robot".into(), "arm-7".into()), ("firmware".into(), "2.1".into())],
            })
        );
        let minimal = r#"{"type":"hello","protocol":1,"task":"toy","context_box":{"low":[-1,-1],"high":[1,1]},"action_dim":3}"#;
        let FromProgram::Hello(h) = parse_line(minimal).unwrap() else { panic!() };
        assert_eq!((h.hardware, h.episode_ms, h.action_bounds, h.diagnostics.len()), (false, 0, None, 0));
        assert_eq!(
            parse_line(r#"{"type":"result","id":7,"reward":-0.25,"diagnostics":[0.5]}"#).unwrap(),
            FromProgram::Result { id: 7, reward: -0.25, diagnostics: vec![0.5] }
        );
        assert_eq!(
            parse_line(r#"{"type":"result","id":8,"reward":-1.5}"#).unwrap(),
            FromProgram::Result { id: 8, reward: -1.5, diagnostics: vec![] }
        );
        let FromProgram::Result { reward, .. } =
            parse_line(r#"{"type":"result","id":9,"reward":NaN}"#).unwrap()
        else {
            panic!()
        };
        assert!(reward.is_nan(), "NaN is a result the worker reports as non-finite");
        assert_eq!(
            parse_line(r#"{"type":"error","id":9,"reason":"the gripper slipped"}"#).unwrap(),
            FromProgram::Error { id: 9, reason: "the gripper slipped".into() }
        );
        assert_eq!(
            parse_line(r#"{"type":"needs_operator","reason":"reset the ball"}"#).unwrap(),
            FromProgram::NeedsOperator { reason: "reset the ball".into() }
        );
        assert_eq!(parse_line(r#" {"type":"operator_done"} "#).unwrap(), FromProgram::OperatorDone);
    }

    #[test]
    fn golden_lines_to_the_program() {
        let ep = ToProgram::Episode {
            id: 1,
            run: "r-1",
            trial: 0,
            iteration: 2,
            episode: 5,
            context: &[1.5, -0.0],
            action: &[0.1, 1e308, 5e-324],
        };
        assert_eq!(
            ep.encode(),
            r#"{"type":"episode","id":1,"run":"r-1","trial":0,"iteration":2,"episode":5,"context":[1.5,-0.0],"action":[0.1,1e308,5e-324]}"#
        );
        assert_eq!(
            ToProgram::Pause { reason: "paused by the operator" }.encode(),
            r#"{"type":"pause","reason":"paused by the operator"}"#
        );
        assert_eq!(ToProgram::Resume.encode(), r#"{"type":"resume"}"#);
        assert_eq!(
            ToProgram::Stop { reason: "the run has finished" }.encode(),
            r#"{"type":"stop","reason":"the run has finished"}"#
        );
    }

    #[test]
    fn lines_that_break_the_rules_are_refused_with_the_reason() {
        let cases = [
            ("garbage", "at byte"),
            ("[1,2]", "JSON object"),
            (r#"{"id":1}"#, "\"type\" is missing"),
            (r#"{"type":"results","id":1}"#, "unknown message type"),
            (r#"{"type":"result","id":1,"reward":0.5,"extra":1}"#, "unknown field \"extra\""),
            (r#"{"type":"result","id":-1,"reward":0.5}"#, "non-negative integer"),
            (r#"{"type":"result","id":1,"reward":"0.5"}"#, "must be a number"),
            (r#"{"type":"result","id":1}"#, "\"reward\" is missing"),
            (r#"{"type":"result","id":1,"reward":1,"diagnostics":[1,2,3,4,5,6,7]}"#, "at most 6"),
            (r#"{"type":"needs_operator","reason":""}"#, "must not be empty"),
            (
                r#"{"type":"hello","protocol":2,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":1}"#,
                "protocol 2",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[NaN]},"action_dim":1}"#,
                "context_box",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[1],"high":[0]},"action_dim":1}"#,
                "context_box",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[],"high":[]},"action_dim":1}"#,
                "at least one",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":0}"#,
                "action_dim",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":2,"action_bounds":{"low":[0],"high":[1]}}"#,
                "the action has 2",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":1,"diagnostics":["a","a"]}"#,
                "twice",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"","context_box":{"low":[0],"high":[1]},"action_dim":1}"#,
                "must not be empty",
            ),
            (
                r#"{"type":"hello","protocol":1,"task":"t","context_box":{"low":[0],"high":[1]},"action_dim":1,"facts":{"robot":3}}"#,
                "must be a string",
            ),
        ];
        for (line, needle) in cases {
            let e = parse_line(line).unwrap_err();
            assert!(e.contains(needle), "{line}: {e}");
            assert!(!e.ends_with('.'), "{e}");
        }
    }
}
