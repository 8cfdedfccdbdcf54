//! The run directory's lock and what marks a directory as holding a run.
//!
//! A learner holds an advisory lock on the file `lock` in its run directory
//! (`flock` through [`File::try_lock`]) from before it looks at the
//! directory until it exits, for `run` and `resume` alike, with its pid
//! written in the file. A second learner on the same directory fails at once
//! and names that pid. The lock is released by the kernel when the process
//! ends, however it ends; the file itself stays (it is not run output).

use std::fs::{File, OpenOptions, TryLockError};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};

use super::{RunError, io_error};

/// The lock file's name in a run directory.
pub(crate) const LOCK: &str = "lock";

/// What a run writes into its directory. Any of them marks the directory
/// as holding a run; `--overwrite` removes them. The `.tmp` names are the
/// temporaries of the atomic writes.
pub(crate) const OUTPUTS: [&str; 9] = [
    "config.toml",
    "metrics.csv",
    "contexts.csv",
    "summary.json",
    "checkpoint.bin",
    "plots",
    "config.tmp",
    "summary.tmp",
    "checkpoint.tmp",
];

/// The held lock on a run directory; released when dropped.
#[derive(Debug)]
pub(crate) struct RunLock {
    _file: File,
}

/// Locks `dir` (which must exist) for this process.
///
/// # Errors
/// [`RunError::Locked`] if another process holds it, [`RunError::Io`] if
/// the lock file cannot be opened.
pub(crate) fn lock(dir: &Path) -> Result<RunLock, RunError> {
    let path = dir.join(LOCK);
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(&path)
        .map_err(io_error(&path))?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let mut text = String::new();
            let _ = file.read_to_string(&mut text);
            return Err(RunError::Locked { dir: dir.display().to_string(), pid: text.trim().parse().ok() });
        }
        Err(TryLockError::Error(e)) => return Err(RunError::Io { path, error: e }),
    }
    file.set_len(0).map_err(io_error(&path))?;
    file.rewind().map_err(io_error(&path))?;
    writeln!(file, "{}", std::process::id()).map_err(io_error(&path))?;
    Ok(RunLock { _file: file })
}

/// The run outputs present in `dir`.
pub(crate) fn outputs_in(dir: &Path) -> Vec<&'static str> {
    OUTPUTS.into_iter().filter(|name| dir.join(name).symlink_metadata().is_ok()).collect()
}

/// Creates and locks `dir` for a new run. A directory that holds run
/// output is refused unless `overwrite`, which removes that output first;
/// an empty or unrelated directory is used as it is.
///
/// # Errors
/// [`RunError::Exists`], [`RunError::Locked`] or [`RunError::Io`].
pub(crate) fn claim_fresh(dir: &Path, overwrite: bool) -> Result<RunLock, RunError> {
    if dir.exists() && !dir.is_dir() {
        return Err(RunError::NotADirectory(dir.display().to_string()));
    }
    std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    let lock = lock(dir)?;
    // Checked under the lock: a run that finished just before it was taken
    // is seen.
    let found = outputs_in(dir);
    if !found.is_empty() {
        if !overwrite {
            return Err(RunError::Exists {
                dir: dir.display().to_string(),
                found: found.iter().map(|s| (*s).to_owned()).collect(),
            });
        }
        for name in found {
            let path: PathBuf = dir.join(name);
            let removed = if path.symlink_metadata().is_ok_and(|m| m.is_dir()) {
                std::fs::remove_dir_all(&path)
            } else {
                std::fs::remove_file(&path)
            };
            removed.map_err(io_error(&path))?;
        }
    }
    Ok(lock)
}

/// Locks the existing run directory `dir` for `resume`.
///
/// # Errors
/// [`RunError::NotARun`], [`RunError::Locked`] or [`RunError::Io`].
pub(crate) fn claim_existing(dir: &Path) -> Result<RunLock, RunError> {
    if !dir.join("config.toml").is_file() {
        return Err(RunError::NotARun(dir.display().to_string()));
    }
    lock(dir)
}
