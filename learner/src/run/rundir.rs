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
use std::time::{Duration, Instant};

use super::{RunError, io_error};

/// The lock file's name in a run directory.
pub(crate) const LOCK: &str = "lock";

/// What a run writes into its directory. Any of them marks the directory
/// as holding a run; `--overwrite` removes them. The `.tmp` names are the
/// temporaries of the atomic writes.
pub(crate) const OUTPUTS: [&str; 10] = [
    "config.toml",
    super::journal::JOURNAL,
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

/// Why [`lock_with_pid`] did not take its lock.
#[derive(Debug)]
pub(crate) enum PidLockError {
    /// Another process holds it; its pid, if it wrote one in time.
    Held(Option<u32>),
    /// The file could not be opened, locked or written.
    Io(std::io::Error),
}

/// Opens `path` (creating it), takes an exclusive advisory lock on it
/// without waiting (`flock` through [`File::try_lock`]; the kernel drops it
/// when the process ends, however it ends) and writes this process's id
/// into it. The run directory's `lock` and the shared-memory transport's
/// run-id claim are both this.
///
/// # Errors
/// [`PidLockError::Held`] with the holder's pid (a holder writes it right
/// after it got the lock, so it is waited for up to a second), or
/// [`PidLockError::Io`].
pub(crate) fn lock_with_pid(path: &Path) -> Result<File, PidLockError> {
    let mut file = OpenOptions::new()
        .read(true)
        .write(true)
        .create(true)
        .truncate(false)
        .open(path)
        .map_err(PidLockError::Io)?;
    match file.try_lock() {
        Ok(()) => {}
        Err(TryLockError::WouldBlock) => {
            let give_up = Instant::now() + Duration::from_secs(1);
            let pid = loop {
                let mut text = String::new();
                let _ = file.rewind();
                let _ = file.read_to_string(&mut text);
                match text.trim().parse::<u32>() {
                    Ok(pid) => break Some(pid),
                    Err(_) if Instant::now() < give_up => std::thread::sleep(Duration::from_millis(10)),
                    Err(_) => break None,
                }
            };
            return Err(PidLockError::Held(pid));
        }
        Err(TryLockError::Error(e)) => return Err(PidLockError::Io(e)),
    }
    file.set_len(0).map_err(PidLockError::Io)?;
    writeln!(file, "{}", std::process::id()).map_err(PidLockError::Io)?;
    Ok(file)
}

/// Locks `dir` (which must exist) for this process.
///
/// # Errors
/// [`RunError::Locked`] if another process holds it, [`RunError::Io`] if
/// the lock file cannot be opened.
pub(crate) fn lock(dir: &Path) -> Result<RunLock, RunError> {
    let path = dir.join(LOCK);
    match lock_with_pid(&path) {
        Ok(file) => Ok(RunLock { _file: file }),
        Err(PidLockError::Held(pid)) => Err(RunError::Locked { dir: dir.display().to_string(), pid }),
        Err(PidLockError::Io(error)) => Err(RunError::Io { path, error }),
    }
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
