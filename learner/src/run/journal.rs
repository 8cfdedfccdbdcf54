//! The episode journal: `RUN_DIR/episodes.jsonl`, every result a hardware
//! worker sent, and how a resumed run takes episodes from it.
//!
//! An episode a robot has run cost physical work; it must be neither lost
//! nor run again by accident. So the pool driver appends every result it
//! accepts from a worker whose hello said `hardware: true` to the journal
//! and fsyncs it before the round's results are taken ([`Writer`]), and a
//! resumed run ([`Index`]) fills the episodes of its rounds that the
//! journal holds instead of leasing them again. Given its journal, a
//! hardware run is as reproducible as a simulated one: the filled results
//! are the bits the robot sent.
//!
//! # Format
//!
//! One JSON object per line ([`Entry`], fields in this order), readable with
//! `pandas.read_json(path, lines=True)`:
//!
//! ```json
//! {"trial":0,"iteration":3,"round":"train","episode":5,"context":[0.25,-0.5],
//!  "policy_digest":"9f…","action":[0.1,0.2,0.3],"reward":-1.5,"failure_kind":null,
//!  "failure":null,"diagnostics":[0.01],"worker":"arm-1","host":"lab-3",
//!  "wall_time":1765818000.25}
//! ```
//!
//! (one line in the file). Numbers are written in their shortest form that
//! reads back to the same bits, so a value read from the journal is the
//! value the robot sent, bit for bit. `round` is `"train"` or `"eval"`;
//! `reward` is `null` for a failed episode, which has `failure_kind`
//! (`"sampling"`, `"environment"` or `"non_finite"`) and the `failure`
//! text; `policy_digest` is SHA-256 of the canonical encoding of the policy
//! snapshot the episode was run with; `wall_time` is when the learner
//! accepted the result, in seconds since the Unix epoch.
//!
//! # Decisions
//!
//! **What an entry must match.** A resumed round takes an episode from the
//! journal only when its key (trial, iteration, round, episode) is there
//! and its context (bit for bit) and its policy's digest are the entry's:
//! then the entry is the result this episode would get. An entry that does
//! not match (the journal belongs to another run, or was edited) is not
//! used and is logged as a warning, and the episode runs again. So is a
//! line that does not parse, and a second entry of a key (the first
//! counts).
//!
//! **A torn last line.** A learner killed while appending leaves a last line
//! without its newline: it is cut off when the journal is read again (with
//! a log line), and its episode runs again. Appending after it would glue
//! the next entry to the fragment.
//!
//! **Only hardware results.** A simulator's episode is cheap to run again
//! and gives the same bits whichever worker runs it, so only results from
//! hardware workers are journaled; a resumed run runs the others again.

#![allow(clippy::disallowed_methods)] // the wall clock, for the entries' time only

use std::collections::HashMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

use curio_proto::{EpisodeFailure, EpisodeOutcome, EpisodeResult, EpisodeSpec, PolicySnapshot};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

/// The journal's name in a run directory.
pub const JOURNAL: &str = "episodes.jsonl";

/// Which of an iteration's two rounds an episode belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum RoundKind {
    /// The training episodes the policy is updated from.
    Train,
    /// The evaluation of the policy mean.
    Eval,
}

impl std::fmt::Display for RoundKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Self::Train => "train",
            Self::Eval => "eval",
        })
    }
}

/// One line of the journal (module docs, "Format").
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Entry {
    /// The trial.
    pub trial: u32,
    /// The iteration.
    pub iteration: u32,
    /// The round.
    pub round: RoundKind,
    /// The episode index within the trial's round.
    pub episode: u64,
    /// The context the episode ran at.
    pub context: Vec<f64>,
    /// SHA-256 (hex) of the canonical encoding of the episode's policy.
    pub policy_digest: String,
    /// The action the worker ran (empty for some failures).
    pub action: Vec<f64>,
    /// The reward, or `None` for a failed episode.
    pub reward: Option<f64>,
    /// `"sampling"`, `"environment"` or `"non_finite"` for a failed
    /// episode.
    pub failure_kind: Option<String>,
    /// Why the episode failed.
    pub failure: Option<String>,
    /// The task's diagnostics, in its declared order (empty for a failure).
    pub diagnostics: Vec<f64>,
    /// The name of the worker that ran it.
    pub worker: String,
    /// The host that worker announced.
    pub host: String,
    /// When the learner accepted the result, in seconds since the Unix
    /// epoch.
    pub wall_time: f64,
}

/// An entry's key: (trial, iteration, round, episode).
pub type Key = (u32, u32, RoundKind, u64);

/// SHA-256 (hex) of a snapshot's canonical encoding.
#[must_use]
pub fn policy_digest(policy: &PolicySnapshot) -> String {
    Sha256::digest(policy.canonical_bytes()).iter().map(|b| format!("{b:02x}")).collect()
}

fn bits(v: &[f64]) -> Vec<u64> {
    v.iter().map(|x| x.to_bits()).collect()
}

impl Entry {
    /// The entry of `result`, the result of `spec` run with `policy` in a
    /// round of `round`, from worker `worker` on `host`.
    #[must_use]
    pub fn new(
        round: RoundKind,
        spec: &EpisodeSpec,
        policy: &PolicySnapshot,
        result: &EpisodeResult,
        worker: &str,
        host: &str,
    ) -> Self {
        let (reward, diagnostics, failure_kind, failure) = match &result.outcome {
            Ok(o) => (Some(o.reward), o.diagnostics.clone(), None, None),
            Err(e) => {
                let (kind, text) = match e {
                    EpisodeFailure::Sampling(s) => ("sampling", s.clone()),
                    EpisodeFailure::Environment(s) => ("environment", s.clone()),
                    EpisodeFailure::NonFinite(s) => ("non_finite", s.clone()),
                    other => ("other", other.to_string()),
                };
                (None, Vec::new(), Some(kind.to_owned()), Some(text))
            }
        };
        let wall_time = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0.0, |d| d.as_secs_f64());
        Self {
            trial: result.trial,
            iteration: result.iteration,
            round,
            episode: result.episode,
            context: spec.context.clone(),
            policy_digest: policy_digest(policy),
            action: result.action.clone(),
            reward,
            failure_kind,
            failure,
            diagnostics,
            worker: worker.to_owned(),
            host: host.to_owned(),
            wall_time,
        }
    }

    /// Its key.
    #[must_use]
    pub fn key(&self) -> Key {
        (self.trial, self.iteration, self.round, self.episode)
    }

    /// The result it records, or why it records none.
    ///
    /// # Errors
    /// A text saying what is wrong with the entry.
    pub fn result(&self) -> Result<EpisodeResult, String> {
        let outcome = match (self.reward, self.failure_kind.as_deref(), &self.failure) {
            (Some(reward), None, None) if reward.is_finite() => {
                Ok(EpisodeOutcome { reward, diagnostics: self.diagnostics.clone() })
            }
            (None, Some(kind), Some(text)) => Err(match kind {
                "sampling" => EpisodeFailure::Sampling(text.clone()),
                "environment" => EpisodeFailure::Environment(text.clone()),
                "non_finite" => EpisodeFailure::NonFinite(text.clone()),
                other => return Err(format!("its failure_kind {other:?} is not one the learner records")),
            }),
            _ => {
                return Err(
                    "it needs either a finite reward or a failure_kind and a failure, not both".into()
                );
            }
        };
        if self.action.iter().chain(&self.diagnostics).any(|x| !x.is_finite()) {
            return Err("its action or diagnostics hold a number that is not finite".into());
        }
        Ok(EpisodeResult {
            trial: self.trial,
            iteration: self.iteration,
            episode: self.episode,
            action: self.action.clone(),
            outcome,
        })
    }

    /// Why this entry is not the result of `spec` run with `policy`, if it
    /// is not.
    fn mismatch(&self, spec: &EpisodeSpec, policy: Option<&PolicySnapshot>) -> Option<String> {
        if bits(&self.context) != bits(&spec.context) {
            return Some(format!(
                "its context {:?} is not the episode's {:?} (bit for bit)",
                self.context, spec.context
            ));
        }
        let digest = policy.map(policy_digest);
        if digest.as_deref() != Some(self.policy_digest.as_str()) {
            return Some(format!(
                "its policy_digest {} is not the digest of the episode's policy ({})",
                self.policy_digest,
                digest.as_deref().unwrap_or("none")
            ));
        }
        None
    }
}

/// Appends entries to a run's journal, creating it on the first.
#[derive(Debug)]
pub struct Writer {
    path: PathBuf,
    file: Option<File>,
}

impl Writer {
    /// A writer of `dir`'s journal; nothing is created before the first
    /// entry.
    #[must_use]
    pub fn new(dir: &Path) -> Self {
        Self { path: dir.join(JOURNAL), file: None }
    }

    /// The journal's path.
    #[must_use]
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Appends `entries`, one line each, and fsyncs the file: when this
    /// returns `Ok`, they survive a crash of the learner or the host.
    ///
    /// # Errors
    /// The I/O error.
    pub fn append(&mut self, entries: &[Entry]) -> std::io::Result<()> {
        if entries.is_empty() {
            return Ok(());
        }
        let mut text = Vec::new();
        for e in entries {
            serde_json::to_writer(&mut text, e).map_err(std::io::Error::other)?;
            text.push(b'\n');
        }
        let file = match &mut self.file {
            Some(f) => f,
            None => self.file.insert(OpenOptions::new().create(true).append(true).open(&self.path)?),
        };
        file.write_all(&text)?;
        file.sync_data()
    }
}

/// The entries of a journal, by key, for a resumed run to fill its rounds
/// from (module docs).
#[derive(Debug, Default)]
pub struct Index {
    entries: HashMap<Key, (usize, Entry)>,
}

/// How a round's episodes split between the journal and the workers.
#[derive(Debug, Default)]
pub struct Filled {
    /// The results taken from the journal.
    pub results: Vec<EpisodeResult>,
    /// Positions in the batch of the episodes that still have to run.
    pub to_run: Vec<usize>,
}

impl Index {
    /// Reads `dir`'s journal, if it has one. A torn last line (no newline)
    /// is cut off the file; lines that do not parse and repeated keys are
    /// skipped; each is logged.
    ///
    /// # Errors
    /// The I/O error, with the path.
    pub fn read(dir: &Path) -> Result<Self, (PathBuf, std::io::Error)> {
        let path = dir.join(JOURNAL);
        let fail = |e| (path.clone(), e);
        let bytes = match std::fs::read(&path) {
            Ok(b) => b,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(Self::default()),
            Err(e) => return Err(fail(e)),
        };
        let complete = bytes.iter().rposition(|&b| b == b'\n').map_or(0, |i| i + 1);
        if complete < bytes.len() {
            tracing::warn!(
                "{}: its last line was cut off (the learner was stopped while writing it); it is removed and \
                 its episode runs again",
                path.display()
            );
            let file = OpenOptions::new().write(true).open(&path).map_err(fail)?;
            file.set_len(complete as u64).map_err(fail)?;
            file.sync_all().map_err(fail)?;
        }
        let mut entries = HashMap::new();
        for (n, line) in bytes[..complete].split(|&b| b == b'\n').enumerate() {
            let line_no = n + 1;
            if line.iter().all(u8::is_ascii_whitespace) {
                continue;
            }
            match serde_json::from_slice::<Entry>(line) {
                Ok(entry) => match entries.get(&entry.key()) {
                    Some((first, _)) => tracing::warn!(
                        "{} line {line_no}: trial {} iteration {} {} episode {} is journaled already on line \
                         {first}; the first entry counts",
                        path.display(),
                        entry.trial,
                        entry.iteration,
                        entry.round,
                        entry.episode
                    ),
                    None => {
                        entries.insert(entry.key(), (line_no, entry));
                    }
                },
                Err(e) => tracing::warn!(
                    "{} line {line_no} is not a journal entry ({e}); it is not used",
                    path.display()
                ),
            }
        }
        Ok(Self { entries })
    }

    /// Entries read.
    #[must_use]
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether no entry was read.
    #[must_use]
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// Splits the episodes of a round of `round` into those the journal
    /// holds a matching entry of (module docs), taken with their results,
    /// and those to run; an entry of the round that does not match is
    /// logged as a warning and not used.
    #[must_use]
    pub fn fill(
        &self,
        round: RoundKind,
        episodes: &[EpisodeSpec],
        policies: &[PolicySnapshot],
        action_dim: usize,
    ) -> Filled {
        let mut out = Filled::default();
        for (pos, spec) in episodes.iter().enumerate() {
            let key = (spec.trial, spec.iteration, round, spec.episode);
            let Some((line, entry)) = self.entries.get(&key) else {
                out.to_run.push(pos);
                continue;
            };
            let verdict = match entry.mismatch(spec, policies.get(spec.policy as usize)) {
                Some(why) => Err(why),
                None => entry.result().and_then(|r| {
                    if r.action.len() == action_dim || (r.outcome.is_err() && r.action.is_empty()) {
                        Ok(r)
                    } else {
                        Err(format!(
                            "its action has {} entries, the task's action dimension is {action_dim}",
                            r.action.len()
                        ))
                    }
                }),
            };
            match verdict {
                Ok(result) => out.results.push(result),
                Err(why) => {
                    tracing::warn!(
                        "{JOURNAL} line {line}: the entry of trial {} iteration {} {round} episode {} does not \
                         belong to this run: {why}; it is not used and the episode runs again",
                        spec.trial,
                        spec.iteration,
                        spec.episode
                    );
                    out.to_run.push(pos);
                }
            }
        }
        out
    }
}

#[cfg(test)]
mod tests;
