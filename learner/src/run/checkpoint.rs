//! Checkpoints: everything needed to continue a run bit for bit.

use std::path::Path;

use serde::{Deserialize, Serialize};

use super::trial::TrialState;
use super::{RunError, io_error, output::write_atomic};

/// Format version of `checkpoint.bin`.
pub(crate) const VERSION: u32 = 1;

/// Largest checkpoint read back (a training set of a million samples fits).
const MAX_BYTES: usize = 1 << 30;

/// A checkpoint as stored.
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct Checkpoint {
    pub version: u32,
    pub trials: Vec<TrialState>,
    /// Length of `metrics.csv` when the checkpoint was taken.
    pub metrics_len: u64,
    /// Length of `contexts.csv`.
    pub contexts_len: u64,
    /// Wall time so far.
    pub elapsed_s: f64,
}

/// Why a checkpoint cannot be used.
#[derive(Debug, thiserror::Error)]
#[non_exhaustive]
pub enum CheckpointError {
    /// There is none.
    #[error(
        "{0} has no checkpoint.bin: the run never finished an iteration; start it again with `curio run --out {0} --overwrite`"
    )]
    Missing(String),
    /// It does not decode.
    #[error("checkpoint.bin in {dir} is unreadable ({reason}); it was written by another version or damaged")]
    Corrupt {
        /// Directory.
        dir: String,
        /// Decoder message.
        reason: String,
    },
    /// Another format version.
    #[error("checkpoint.bin has format {found}, this curio reads {expected}")]
    Version {
        /// Found.
        found: u32,
        /// Expected.
        expected: u32,
    },
}

pub(crate) fn write(dir: &Path, ck: &Checkpoint) -> Result<(), RunError> {
    let bytes =
        bincode::serde::encode_to_vec(ck, bincode::config::standard()).expect("checkpoints serialise");
    write_atomic(&dir.join("checkpoint.bin"), &bytes)
}

pub(crate) fn read(dir: &Path) -> Result<Checkpoint, RunError> {
    let path = dir.join("checkpoint.bin");
    if !path.exists() {
        return Err(CheckpointError::Missing(dir.display().to_string()).into());
    }
    let bytes = std::fs::read(&path).map_err(io_error(&path))?;
    if bytes.len() > MAX_BYTES {
        return Err(CheckpointError::Corrupt {
            dir: dir.display().to_string(),
            reason: "larger than 1 GiB".into(),
        }
        .into());
    }
    let config = bincode::config::standard().with_limit::<MAX_BYTES>();
    let (ck, _): (Checkpoint, usize) = bincode::serde::decode_from_slice(&bytes, config)
        .map_err(|e| CheckpointError::Corrupt { dir: dir.display().to_string(), reason: e.to_string() })?;
    if ck.version != VERSION {
        return Err(CheckpointError::Version { found: ck.version, expected: VERSION }.into());
    }
    Ok(ck)
}
