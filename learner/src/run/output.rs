//! The run directory's tables and summary.

use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Seek, Write};
use std::path::{Path, PathBuf};

use serde::Serialize;
use sha2::{Digest, Sha256};

use super::trial::{IterationReport, TrialState};
use super::{RunError, io_error};

/// The header of `metrics.csv`.
pub const METRICS_HEADER: &str =
    "trial,iteration,episodes,train_reward_mean,eval_reward_mean,eval_reward_std,eta,kl,samples,wall_s";

/// Writes `bytes` to `path` atomically: a temporary file beside it, fsync,
/// rename over `path`, fsync of the directory. A crash leaves either the old
/// or the new file, never a torn one.
///
/// # Errors
/// [`RunError::Io`].
pub(crate) fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RunError> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = path.with_extension("tmp");
    {
        let mut f = File::create(&tmp).map_err(io_error(&tmp))?;
        f.write_all(bytes).map_err(io_error(&tmp))?;
        f.sync_all().map_err(io_error(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(io_error(path))?;
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// `metrics.csv` and `contexts.csv`, appended to after every iteration.
#[derive(Debug)]
pub(crate) struct Outputs {
    metrics_path: PathBuf,
    contexts_path: PathBuf,
    metrics: BufWriter<File>,
    contexts: BufWriter<File>,
}

fn open_append(path: &Path, keep: Option<u64>) -> Result<File, RunError> {
    let mut f = OpenOptions::new()
        .create(true)
        .append(keep.is_some())
        .write(true)
        .truncate(keep.is_none())
        .open(path)
        .map_err(io_error(path))?;
    if let Some(len) = keep {
        // Drop rows written after the checkpoint (a crash between the tables
        // and the checkpoint): they are recomputed bit for bit.
        f.set_len(len).map_err(io_error(path))?;
        f.seek(std::io::SeekFrom::End(0)).map_err(io_error(path))?;
    }
    Ok(f)
}

impl Outputs {
    pub(crate) fn create(dir: &Path, context_dim: usize) -> Result<Self, RunError> {
        let metrics_path = dir.join("metrics.csv");
        let contexts_path = dir.join("contexts.csv");
        let mut out = Self {
            metrics: BufWriter::new(open_append(&metrics_path, None)?),
            contexts: BufWriter::new(open_append(&contexts_path, None)?),
            metrics_path,
            contexts_path,
        };
        writeln!(out.metrics, "{METRICS_HEADER}").map_err(io_error(&out.metrics_path))?;
        let columns: Vec<String> = (0..context_dim).map(|j| format!("context_{j}")).collect();
        writeln!(out.contexts, "trial,iteration,episode,{},reward", columns.join(","))
            .map_err(io_error(&out.contexts_path))?;
        Ok(out)
    }

    pub(crate) fn reopen(dir: &Path, metrics_len: u64, contexts_len: u64) -> Result<Self, RunError> {
        let metrics_path = dir.join("metrics.csv");
        let contexts_path = dir.join("contexts.csv");
        Ok(Self {
            metrics: BufWriter::new(open_append(&metrics_path, Some(metrics_len))?),
            contexts: BufWriter::new(open_append(&contexts_path, Some(contexts_len))?),
            metrics_path,
            contexts_path,
        })
    }

    pub(crate) fn record(
        &mut self,
        trial: u32,
        episodes: u64,
        r: &IterationReport,
        wall_s: f64,
    ) -> Result<(), RunError> {
        writeln!(
            self.metrics,
            "{trial},{},{episodes},{},{},{},{},{},{},{wall_s:.3}",
            r.iteration, r.train_reward_mean, r.eval_reward_mean, r.eval_reward_std, r.eta, r.kl, r.samples
        )
        .map_err(io_error(&self.metrics_path))?;
        for (episode, context, reward) in &r.contexts {
            let c: Vec<String> = context.iter().map(f64::to_string).collect();
            writeln!(self.contexts, "{trial},{},{episode},{},{reward}", r.iteration, c.join(","))
                .map_err(io_error(&self.contexts_path))?;
        }
        Ok(())
    }

    /// Flushes and fsyncs both tables; returns their lengths.
    pub(crate) fn sync(&mut self) -> Result<(u64, u64), RunError> {
        let mut lens = [0; 2];
        for (k, (w, p)) in
            [(&mut self.metrics, &self.metrics_path), (&mut self.contexts, &self.contexts_path)]
                .into_iter()
                .enumerate()
        {
            w.flush().map_err(io_error(p))?;
            w.get_ref().sync_data().map_err(io_error(p))?;
            lens[k] = w.get_ref().metadata().map_err(io_error(p))?.len();
        }
        Ok((lens[0], lens[1]))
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
    /// Per trial: SHA-256 of the final policies' exact parameters and of
    /// every training reward, in order.
    pub policy_digest: Vec<String>,
    /// Training episodes run.
    pub episodes: u64,
    /// Training episodes per second of wall time.
    pub episodes_per_s: f64,
    /// Wall time of the run, across resumes.
    pub wall_s: f64,
}

/// The digest of a trial: its final policies (their serialised bytes) and
/// the bits of every reward it trained on.
pub(crate) fn digest(t: &TrialState) -> String {
    let mut h = Sha256::new();
    for p in &t.last_eval_policies {
        let bytes =
            bincode::serde::encode_to_vec(p, bincode::config::standard()).expect("snapshots serialise");
        h.update((bytes.len() as u64).to_le_bytes());
        h.update(&bytes);
    }
    for r in &t.rewards {
        h.update(r.to_bits().to_le_bytes());
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

impl Summary {
    pub(crate) fn of(trials: &[TrialState], wall_s: f64) -> Self {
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
        }
    }

    /// As pretty JSON.
    #[must_use]
    pub fn to_json(&self) -> String {
        serde_json::to_string_pretty(self).expect("a summary always serialises")
    }
}
