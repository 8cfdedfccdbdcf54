//! Checkpoints: everything needed to continue a run bit for bit.
//!
//! `checkpoint.bin` is the magic `CURIO-CK`, the format [`VERSION`] (u32
//! LE), a bincode payload and the SHA-256 of everything before it. A file
//! whose digest does not match (a flipped byte, a truncation, appended
//! bytes) or whose payload does not fill it exactly is refused, naming the
//! file. Besides the trials' states, the payload holds the experiment file
//! the run continues (so `resume` can refuse an edited `config.toml`) and
//! the length and SHA-256 of both tables when it was taken (so `resume`
//! can refuse a truncated or edited table instead of extending it).

use std::path::Path;

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::trial::TrialState;
use super::{RunError, io_error, output::write_atomic};

/// Format version of `checkpoint.bin`. Format 3: `metrics.csv` gained the
/// dual columns, so a run of format 2 is finished by the curio that
/// started it. Format 4: a trial carries its policy dual's last solution,
/// where the next dual starts; a run of format 3 solved every dual from
/// the cold start, so it too is finished by the curio that started it.
pub(crate) const VERSION: u32 = 4;

/// The first bytes of `checkpoint.bin` (format 2 on).
const MAGIC: &[u8; 8] = b"CURIO-CK";

/// Largest checkpoint read back (a training set of a million samples fits).
const MAX_BYTES: usize = 1 << 30;

/// Length and SHA-256 of the first `len` bytes of a table.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub(crate) struct TableMark {
    /// Bytes.
    pub len: u64,
    /// SHA-256 of those bytes.
    pub sha256: [u8; 32],
}

/// A checkpoint as stored.
#[derive(Debug, Serialize, Deserialize)]
pub(crate) struct Checkpoint {
    /// The experiment file the run continues, as TOML with every default
    /// written out (what `config.toml` must hold).
    pub config: String,
    pub trials: Vec<TrialState>,
    /// `metrics.csv` when the checkpoint was taken.
    pub metrics: TableMark,
    /// `contexts.csv`.
    pub contexts: TableMark,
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
    /// It is damaged.
    #[error(
        "{path} is damaged ({reason}); restore it from a copy or start the run again with `curio run --overwrite`"
    )]
    Corrupt {
        /// The file.
        path: String,
        /// What is wrong.
        reason: String,
    },
    /// Another format version.
    #[error(
        "{path} has format {found}, this curio reads format {expected}; continue the run with the curio that started it, or start it again with `curio run --overwrite`"
    )]
    Version {
        /// The file.
        path: String,
        /// Found.
        found: u32,
        /// Expected.
        expected: u32,
    },
}

/// The bytes of `checkpoint.bin` for `ck`.
pub(crate) fn encode(ck: &Checkpoint) -> Vec<u8> {
    let payload =
        bincode::serde::encode_to_vec(ck, bincode::config::standard()).expect("checkpoints serialise");
    let mut bytes = Vec::with_capacity(MAGIC.len() + 4 + payload.len() + 32);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&VERSION.to_le_bytes());
    bytes.extend_from_slice(&payload);
    let digest = Sha256::digest(&bytes);
    bytes.extend_from_slice(&digest);
    bytes
}

/// Reads back what [`encode`] wrote; `path` names the file in errors.
pub(crate) fn decode(bytes: &[u8], path: &Path) -> Result<Checkpoint, CheckpointError> {
    let corrupt = |reason: &str| CheckpointError::Corrupt {
        path: path.display().to_string(),
        reason: reason.to_owned(),
    };
    if bytes.len() > MAX_BYTES {
        return Err(corrupt("larger than 1 GiB"));
    }
    if !bytes.starts_with(MAGIC) {
        // Format 1 had no magic: it began with its version as a bincode
        // varint, a single byte.
        if bytes.first() == Some(&1) {
            return Err(CheckpointError::Version {
                path: path.display().to_string(),
                found: 1,
                expected: VERSION,
            });
        }
        return Err(corrupt("not a curio checkpoint"));
    }
    let header = MAGIC.len() + 4;
    if bytes.len() < header + 32 {
        return Err(corrupt("truncated"));
    }
    let (body, digest) = bytes.split_at(bytes.len() - 32);
    if Sha256::digest(body).as_slice() != digest {
        return Err(corrupt("checksum mismatch: bytes were changed, cut off or appended"));
    }
    let version = u32::from_le_bytes(body[MAGIC.len()..header].try_into().expect("four bytes"));
    if version != VERSION {
        return Err(CheckpointError::Version {
            path: path.display().to_string(),
            found: version,
            expected: VERSION,
        });
    }
    let config = bincode::config::standard().with_limit::<MAX_BYTES>();
    let (ck, used): (Checkpoint, usize) =
        bincode::serde::decode_from_slice(&body[header..], config).map_err(|e| corrupt(&e.to_string()))?;
    if used != body.len() - header {
        return Err(corrupt("trailing bytes after the checkpoint"));
    }
    Ok(ck)
}

pub(crate) fn write(dir: &Path, ck: &Checkpoint) -> Result<(), RunError> {
    write_atomic(&dir.join("checkpoint.bin"), &encode(ck))
}

pub(crate) fn read(dir: &Path) -> Result<Checkpoint, RunError> {
    let path = dir.join("checkpoint.bin");
    if !path.exists() {
        return Err(CheckpointError::Missing(dir.display().to_string()).into());
    }
    let bytes = std::fs::read(&path).map_err(io_error(&path))?;
    Ok(decode(&bytes, &path)?)
}

/// What a run's checkpoint holds for looking at its policies: the
/// experiment file it runs and each trial's state.
///
/// # Errors
/// [`RunError`] if `dir` has no readable, intact checkpoint.
pub fn latest(dir: &Path) -> Result<(String, Vec<TrialState>), RunError> {
    let ck = read(dir)?;
    Ok((ck.config, ck.trials))
}
