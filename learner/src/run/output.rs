//! The run directory's tables and summary.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Read, Seek, Write};
use std::path::{Path, PathBuf};

use curio_proto::PolicySnapshot;
use serde::Serialize;
use sha2::{Digest, Sha256};

use super::checkpoint::TableMark;
use super::trial::{IterationReport, TrialState};
use super::{RunError, io_error};

/// The header of `metrics.csv`. `wall_s` is the run's wall time at the end
/// of the row's iteration; `dual_iterations` and `dual_evaluations` the
/// work of the iteration's REPS duals ([`DualCount`](super::trial::DualCount)), so a slow iteration
/// can be told from the outputs.
pub const METRICS_HEADER: &str = "trial,iteration,episodes,train_reward_mean,eval_reward_mean,eval_reward_std,\
     eta,kl,samples,wall_s,dual_iterations,dual_evaluations";

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync,
/// rename over `path`, fsync of the directory. A crash leaves either the old
/// or the new file, never a torn one; a failure (a full disk, a failed
/// rename) leaves the old file and removes the temporary one.
///
/// # Errors
/// [`RunError::Io`].
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    let tmp = path.with_extension("tmp");
    let written = write_and_rename(&tmp, path, bytes);
    if written.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    written
}

fn write_and_rename(tmp: &Path, path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    {
        let mut f = File::create(tmp).map_err(io_error(tmp))?;
        f.write_all(bytes).map_err(io_error(tmp))?;
        f.sync_all().map_err(io_error(tmp))?;
    }
    std::fs::rename(tmp, path).map_err(io_error(path))?;
    if let Ok(d) = File::open(path.parent().unwrap_or(Path::new("."))) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// One table, appended to after every iteration; every byte written also
/// goes into a running SHA-256, so a checkpoint can record what the file
/// must start with.
#[derive(Debug)]
struct Table {
    path: PathBuf,
    file: BufWriter<File>,
    hash: Sha256,
}

impl Table {
    fn create(path: PathBuf) -> Result<Self, RunError> {
        let file = File::create(&path).map_err(io_error(&path))?;
        Ok(Self { file: BufWriter::new(file), path, hash: Sha256::new() })
    }

    /// Reopens a table a checkpoint recorded as `mark`, dropping rows
    /// written after it (a crash after the checkpoint: they are recomputed
    /// bit for bit); with how many lines were dropped. A table that is
    /// missing, shorter than `mark` or whose first `mark.len` bytes differ
    /// is refused: it is never padded or repaired.
    fn reopen(path: PathBuf, mark: &TableMark) -> Result<(Self, u64), RunError> {
        let mut f = OpenOptions::new().read(true).write(true).open(&path).map_err(|e| {
            if e.kind() == std::io::ErrorKind::NotFound {
                RunError::Table {
                    path: path.clone(),
                    problem: format!("is missing; the checkpoint expects {} bytes", mark.len),
                }
            } else {
                RunError::Io { path: path.clone(), error: e }
            }
        })?;
        let len = f.metadata().map_err(io_error(&path))?.len();
        if len < mark.len {
            return Err(RunError::Table {
                path,
                problem: format!("has {len} bytes; the checkpoint expects at least {}", mark.len),
            });
        }
        let mut hash = Sha256::new();
        let mut prefix = (&mut f).take(mark.len);
        let mut buf = vec![0; 1 << 16];
        loop {
            let n = prefix.read(&mut buf).map_err(io_error(&path))?;
            if n == 0 {
                break;
            }
            hash.update(&buf[..n]);
        }
        if hash.clone().finalize().as_slice() != mark.sha256 {
            return Err(RunError::Table {
                path,
                problem: format!("differs in its first {} bytes from what the run wrote", mark.len),
            });
        }
        // What follows the mark: its lines (a torn last one counts too).
        let mut dropped = 0;
        let mut torn = false;
        loop {
            let n = f.read(&mut buf).map_err(io_error(&path))?;
            if n == 0 {
                break;
            }
            dropped += buf[..n].iter().filter(|&&b| b == b'\n').count() as u64;
            torn = buf[n - 1] != b'\n';
        }
        if len > mark.len {
            f.set_len(mark.len).map_err(io_error(&path))?;
        }
        f.seek(std::io::SeekFrom::Start(mark.len)).map_err(io_error(&path))?;
        Ok((Self { file: BufWriter::new(f), path, hash }, dropped + u64::from(torn)))
    }

    fn write(&mut self, text: &str) -> Result<(), RunError> {
        self.hash.update(text.as_bytes());
        self.file.write_all(text.as_bytes()).map_err(io_error(&self.path))
    }

    fn flush(&mut self) -> Result<(), RunError> {
        self.file.flush().map_err(io_error(&self.path))
    }

    fn sync(&mut self) -> Result<TableMark, RunError> {
        self.flush()?;
        self.file.get_ref().sync_data().map_err(io_error(&self.path))?;
        let len = self.file.get_ref().metadata().map_err(io_error(&self.path))?.len();
        Ok(TableMark { len, sha256: self.hash.clone().finalize().into() })
    }
}

/// `metrics.csv` and `contexts.csv`, appended to after every iteration.
#[derive(Debug)]
pub(crate) struct Outputs {
    metrics: Table,
    contexts: Table,
}

impl Outputs {
    pub(crate) fn create(dir: &Path, context_dim: usize) -> Result<Self, RunError> {
        let mut out = Self {
            metrics: Table::create(dir.join("metrics.csv"))?,
            contexts: Table::create(dir.join("contexts.csv"))?,
        };
        out.metrics.write(&format!("{METRICS_HEADER}\n"))?;
        let columns: Vec<String> = (0..context_dim).map(|j| format!("context_{j}")).collect();
        out.contexts.write(&format!("trial,iteration,episode,{},reward\n", columns.join(",")))?;
        Ok(out)
    }

    /// Both tables as the checkpoint recorded them (see `Table::reopen`),
    /// with the rows of `metrics.csv` dropped from after it.
    pub(crate) fn reopen(
        dir: &Path,
        metrics: &TableMark,
        contexts: &TableMark,
    ) -> Result<(Self, u64), RunError> {
        let (metrics, dropped) = Table::reopen(dir.join("metrics.csv"), metrics)?;
        let (contexts, _) = Table::reopen(dir.join("contexts.csv"), contexts)?;
        Ok((Self { metrics, contexts }, dropped))
    }

    pub(crate) fn record(
        &mut self,
        trial: u32,
        episodes: u64,
        r: &IterationReport,
        wall_s: f64,
    ) -> Result<(), RunError> {
        self.metrics.write(&format!(
            "{trial},{},{episodes},{},{},{},{},{},{},{wall_s:.3},{},{}\n",
            r.iteration,
            r.train_reward_mean,
            r.eval_reward_mean,
            r.eval_reward_std,
            r.eta,
            r.kl,
            r.samples,
            r.dual.iterations,
            r.dual.evaluations
        ))?;
        let mut rows = String::new();
        for (episode, context, reward) in &r.contexts {
            let c: Vec<String> = context.iter().map(f64::to_string).collect();
            rows.push_str(&format!("{trial},{},{episode},{},{reward}\n", r.iteration, c.join(",")));
        }
        self.contexts.write(&rows)
    }

    /// Hands both tables' rows to the file system (readers see them; a
    /// checkpoint's [`sync`](Self::sync) makes them durable).
    pub(crate) fn flush(&mut self) -> Result<(), RunError> {
        self.metrics.flush()?;
        self.contexts.flush()
    }

    /// Flushes and fsyncs both tables; returns their marks.
    pub(crate) fn sync(&mut self) -> Result<(TableMark, TableMark), RunError> {
        Ok((self.metrics.sync()?, self.contexts.sync()?))
    }
}

/// `summary.json`.
#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct Summary {
    /// Final eval reward per trial.
    pub final_eval_reward: Vec<f64>,
    /// Their mean.
    pub final_eval_reward_mean: f64,
    /// Their standard deviation.
    pub final_eval_reward_std: f64,
    /// Per trial: SHA-256 of the canonical encoding of the final policies
    /// and of every training reward, in order (see `digest`).
    pub policy_digest: Vec<String>,
    /// Training episodes run.
    pub episodes: u64,
    /// Training episodes per second of wall time.
    pub episodes_per_s: f64,
    /// Wall time of the run, across resumes.
    pub wall_s: f64,
    /// Iterations done per trial.
    pub iterations: u32,
    /// Whether the run is complete (otherwise it stopped early and can be
    /// resumed; `summary.json` is written only for a complete run).
    #[serde(skip)]
    pub finished: bool,
    /// The plots written at the end (paths relative to the run directory);
    /// empty when the run is not complete or plotting failed.
    #[serde(skip)]
    pub plots: Vec<String>,
    /// With `--profile`: where the iterations spent their time.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub profile: Option<super::profile::RunProfile>,
}

/// The digest of a trial: SHA-256 of
///
/// - the number of final policies (`u64` little-endian), then per policy
///   the length of its canonical encoding (`u64` little-endian) and the
///   encoding itself ([`PolicySnapshot::canonical_bytes`], a fixed layout
///   documented in `curio_proto::policy`, independent of any codec);
/// - the number of training rewards (`u64` little-endian), then the IEEE
///   bits of each (`u64` little-endian), in iteration and episode order.
pub(crate) fn digest(t: &TrialState) -> String {
    digest_of(&t.last_eval_policies, &t.rewards)
}

fn digest_of(policies: &[PolicySnapshot], rewards: &[f64]) -> String {
    let mut h = Sha256::new();
    h.update((policies.len() as u64).to_le_bytes());
    for p in policies {
        let bytes = p.canonical_bytes();
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    h.update((rewards.len() as u64).to_le_bytes());
    for r in rewards {
        h.update(r.to_bits().to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl Summary {
    pub(crate) fn of(trials: &[TrialState], wall_s: f64, finished: bool) -> Self {
        let finals: Vec<f64> = trials.iter().map(|t| t.last_eval_reward).collect();
        let (mean, std) = crate::core::stats::mean_std(&finals);
        let episodes = trials.iter().map(|t| t.episodes).sum();
        Self {
            final_eval_reward: finals,
            final_eval_reward_mean: mean,
            final_eval_reward_std: std,
            policy_digest: trials.iter().map(digest).collect(),
            episodes,
            episodes_per_s: if wall_s > 0.0 { episodes as f64 / wall_s } else { 0.0 },
            wall_s,
            iterations: trials.iter().map(|t| t.next_iteration).min().unwrap_or(0),
            finished,
            plots: Vec::new(),
            profile: None,
        }
    }

    /// As pretty JSON.
    #[must_use]
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a summary always serialises")
    }
}

#[cfg(test)]
mod tests {
    use curio_proto::GaussianSnapshot;

    use super::*;

    /// The digest is SHA-256 of the documented byte string: here one
    /// Gaussian `N(1, 2²)` and the rewards 0.5 and −1.0, whose bytes
    /// (counts, the 33-byte canonical encoding, reward bits) are
    /// `01000000000000002100000000000000030100000000000000000000000000f03f`
    /// `010000000000000000000000000000400200000000000000000000000000e03f`
    /// `000000000000f0bf`, hashed with `xxd -r -p | sha256sum`.
    #[test]
    fn the_digest_hashes_the_canonical_encoding_and_the_rewards() {
        let policies = [PolicySnapshot::Gaussian(GaussianSnapshot { mean: vec![1.0], chol: vec![2.0] })];
        assert_eq!(
            digest_of(&policies, &[0.5, -1.0]),
            "9f65a6ec1742444fdaa1da8f5c35146fb0a20a324c3a855f34273416637b8d86"
        );
        assert_ne!(digest_of(&policies, &[0.5]), digest_of(&policies, &[0.5, -1.0]));
        assert_ne!(digest_of(&[], &[0.5]), digest_of(&policies, &[0.5]));
    }

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("curio-output-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn a_failed_atomic_write_keeps_the_old_file_and_leaves_no_temporary() {
        // A full disk: the temporary file is /dev/full, whose writes fail
        // with ENOSPC (as root too).
        let dir = scratch("enospc");
        let path = dir.join("checkpoint.bin");
        std::fs::write(&path, b"old").unwrap();
        std::os::unix::fs::symlink("/dev/full", dir.join("checkpoint.tmp")).unwrap();
        let err = write_atomic(&path, b"new").unwrap_err().to_string();
        assert!(err.contains("checkpoint.tmp") && err.contains("No space left"), "{err}");
        assert!(dir.join("checkpoint.tmp").symlink_metadata().is_err(), "checkpoint.tmp was left behind");
        assert_eq!(std::fs::read(&path).unwrap(), b"old");
        let _ = std::fs::remove_dir_all(&dir);
        // A failed rename: the target is a directory that is not empty.
        let dir = scratch("rename");
        let path = dir.join("summary.json");
        std::fs::create_dir_all(path.join("in-the-way")).unwrap();
        assert!(write_atomic(&path, b"{}").is_err());
        assert!(!dir.join("summary.tmp").exists(), "summary.tmp was left behind");
        assert!(path.join("in-the-way").is_dir());
        // And a write that works leaves only the file.
        write_atomic(&dir.join("config.toml"), b"x").unwrap();
        assert!(!dir.join("config.tmp").exists());
        let _ = std::fs::remove_dir_all(&dir);
    }
}
