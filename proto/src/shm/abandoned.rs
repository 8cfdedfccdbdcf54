//! Shared-memory objects that a killed process left half-created.
//!
//! iceoryx2 0.10 creates a service's dynamic configuration as a POSIX
//! shared-memory object in three steps: create it empty, size it, fill it.
//! A process killed between the first two leaves an empty object behind,
//! tagged to its node. Whoever opens that object later waits for it to be
//! sized: every dead-node cleanup does (creating a node, opening a service
//! and dropping a node all clean up dead nodes), and so does opening the
//! service. A process that may open the object despite its write-only mode
//! (its owner as root) then waits for ever, silently, because that one path
//! of iceoryx2's wait loop never checks its timeout; any later run of the
//! same user on the host would hang at its start.
//!
//! A service's static configuration, a file that stays writable until its
//! creator has set the service up, is the other half: a creator killed
//! before that leaves it writable for ever, and every later open of the
//! service's name reports `HangsInCreation`, so that run id can never be
//! used again on the host.
//!
//! So before each of those calls, and every [`JANITOR_EVERY`] in a thread
//! of its own, [`Abandoned`] removes this user's empty iceoryx2 objects that
//! have been empty for [`GRACE`], and the static configurations that have
//! been writable for as long. Their creators are dead: each step follows
//! the one before by a few system calls. A waiting call then finds no
//! object, and iceoryx2 removes the corrupted service with its dead node.
//! What is younger than [`GRACE`] is waited for before the call (at most
//! [`GRACE`] and a little): it is finished by then or removed.

use std::os::unix::fs::MetadataExt;
use std::path::PathBuf;
use std::sync::Once;
use std::time::{Duration, Instant, SystemTime};

/// How long an object must have stayed unfinished to count as abandoned.
pub(super) const GRACE: Duration = Duration::from_secs(2);

/// How often the janitor thread sweeps.
const JANITOR_EVERY: Duration = Duration::from_millis(500);

/// Where Linux keeps POSIX shared-memory objects (`shm_open`).
const SHM_DIR: &str = "/dev/shm";

/// The mode iceoryx2 gives a static configuration while it is created
/// (a finished one is read-only).
const STATIC_IN_CREATION: u32 = 0o600;

/// One user's iceoryx2 objects: the shared-memory objects in [`SHM_DIR`] and
/// the static configurations in `statics` (iceoryx2's service directory)
/// owned by `uid` whose names start with `prefix` (iceoryx2's file prefix
/// for this user, see `user_config`).
#[derive(Clone, Debug)]
pub(super) struct Abandoned {
    dir: PathBuf,
    statics: PathBuf,
    prefix: String,
    uid: u32,
}

/// What one sweep saw: unfinished objects removed, and unfinished ones too
/// young to judge.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub(super) struct Sweep {
    pub(super) removed: usize,
    pub(super) young: usize,
}

impl Abandoned {
    /// The objects of user `uid` with iceoryx2 prefix `prefix` and service
    /// directory `statics`.
    pub(super) fn new(statics: PathBuf, prefix: &str, uid: u32) -> Self {
        Self { dir: PathBuf::from(SHM_DIR), statics, prefix: prefix.to_owned(), uid }
    }

    /// The same with `dir` instead of [`SHM_DIR`].
    #[cfg(test)]
    fn in_dirs(dir: &std::path::Path, statics: &std::path::Path, prefix: &str, uid: u32) -> Self {
        Self { dir: dir.to_owned(), statics: statics.to_owned(), prefix: prefix.to_owned(), uid }
    }

    /// Removes the empty shared-memory objects that have been empty for
    /// [`GRACE`] at `now` and the static configurations that have been in
    /// creation as long, and counts the younger ones. A directory that
    /// cannot be read (no `/dev/shm`) has none.
    pub(super) fn sweep(&self, now: SystemTime) -> Sweep {
        use std::os::unix::fs::PermissionsExt;
        let mut seen = self.sweep_dir(&self.dir, now, |meta| meta.len() == 0);
        let statics = self
            .sweep_dir(&self.statics, now, |meta| meta.permissions().mode() & 0o7777 == STATIC_IN_CREATION);
        seen.removed += statics.removed;
        seen.young += statics.young;
        seen
    }

    /// [`sweep`](Self::sweep) in `dir`, of the files `unfinished` accepts.
    fn sweep_dir(
        &self,
        dir: &std::path::Path,
        now: SystemTime,
        unfinished: impl Fn(&std::fs::Metadata) -> bool,
    ) -> Sweep {
        let mut seen = Sweep::default();
        let Ok(entries) = std::fs::read_dir(dir) else {
            return seen;
        };
        for entry in entries.flatten() {
            if !entry.file_name().to_str().is_some_and(|n| n.starts_with(&self.prefix)) {
                continue;
            }
            // Not followed if a link: only plain files of this user count.
            let Ok(meta) = entry.metadata() else {
                continue;
            };
            if !meta.file_type().is_file() || meta.uid() != self.uid || !unfinished(&meta) {
                continue;
            }
            let age = meta.modified().ok().and_then(|m| now.duration_since(m).ok()).unwrap_or_default();
            if age < GRACE {
                seen.young += 1;
            } else if std::fs::remove_file(entry.path()).is_ok() {
                seen.removed += 1;
            }
        }
        seen
    }

    /// Sweeps until no unfinished object is too young to judge, or [`GRACE`]
    /// and half a second have passed; returns how many objects it removed.
    pub(super) fn settle(&self) -> usize {
        let give_up = Instant::now() + GRACE + Duration::from_millis(500);
        let mut removed = 0;
        loop {
            let seen = self.sweep(SystemTime::now());
            removed += seen.removed;
            if seen.young == 0 || Instant::now() >= give_up {
                return removed;
            }
            std::thread::sleep(Duration::from_millis(10));
        }
    }

    /// Starts, once per process, a thread that sweeps every
    /// [`JANITOR_EVERY`]: a cleanup that began before an object was
    /// abandoned is then released too.
    pub(super) fn start_janitor(&self) {
        static STARTED: Once = Once::new();
        STARTED.call_once(|| {
            let this = self.clone();
            // Without the thread only that rare case is left to the sweeps
            // before each call.
            let _ = std::thread::Builder::new().name("curio-shm-janitor".into()).spawn(move || {
                loop {
                    std::thread::sleep(JANITOR_EVERY);
                    this.sweep(SystemTime::now());
                }
            });
        });
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(tag: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("curio-abandoned-{tag}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    fn uid() -> u32 {
        std::fs::metadata("/proc/self").unwrap().uid()
    }

    #[test]
    fn only_this_users_empty_objects_of_the_prefix_past_the_grace_are_removed() {
        let dir = scratch("sweep");
        let write = |name: &str, bytes: &[u8]| std::fs::write(dir.join(name), bytes).unwrap();
        write("iox2_7_a.dynamic", b"");
        write("iox2_7_b.dynamic", b"sized");
        write("iox2_70_c.dynamic", b"");
        write("other_d", b"");
        std::fs::create_dir(dir.join("iox2_7_dir")).unwrap();
        let sweeper = Abandoned::in_dirs(&dir, &dir.join("none"), "iox2_7_", uid());
        let names = || {
            let mut v: Vec<String> = std::fs::read_dir(&dir)
                .unwrap()
                .map(|e| e.unwrap().file_name().into_string().unwrap())
                .collect();
            v.sort();
            v
        };
        // Just made: too young to judge.
        assert_eq!(sweeper.sweep(SystemTime::now()), Sweep { removed: 0, young: 1 });
        let later = SystemTime::now() + GRACE;
        assert_eq!(sweeper.sweep(later), Sweep { removed: 1, young: 0 });
        assert_eq!(names(), ["iox2_70_c.dynamic", "iox2_7_b.dynamic", "iox2_7_dir", "other_d"]);
        // Another user's objects are left alone.
        let stranger = Abandoned::in_dirs(&dir, &dir.join("none"), "iox2_70_", uid() + 1);
        assert_eq!(stranger.sweep(later), Sweep::default());
        assert_eq!(names().len(), 4);
        // No directory, nothing to sweep.
        let nowhere = Abandoned::in_dirs(&dir.join("missing"), &dir.join("none"), "iox2_", uid());
        assert_eq!(nowhere.sweep(later), Sweep::default());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn only_static_configurations_left_in_creation_past_the_grace_are_removed() {
        use std::os::unix::fs::PermissionsExt;
        let root = scratch("statics");
        let (shm, statics) = (root.join("shm"), root.join("services"));
        std::fs::create_dir_all(&shm).unwrap();
        std::fs::create_dir_all(&statics).unwrap();
        let write = |name: &str, mode: u32| {
            let path = statics.join(name);
            std::fs::write(&path, b"config").unwrap();
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(mode)).unwrap();
        };
        write("iox2_7_made.service", 0o400);
        write("iox2_7_making.service", 0o600);
        write("iox2_7_odd.service", 0o644);
        write("iox2_70_other.service", 0o600);
        let sweeper = Abandoned::in_dirs(&shm, &statics, "iox2_7_", uid());
        assert_eq!(sweeper.sweep(SystemTime::now()), Sweep { removed: 0, young: 1 });
        assert_eq!(sweeper.sweep(SystemTime::now() + GRACE), Sweep { removed: 1, young: 0 });
        let mut left: Vec<String> = std::fs::read_dir(&statics)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        left.sort();
        assert_eq!(left, ["iox2_70_other.service", "iox2_7_made.service", "iox2_7_odd.service"]);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn settle_waits_for_a_young_empty_object_to_be_sized_or_abandoned() {
        let dir = scratch("settle");
        let sweeper = Abandoned::in_dirs(&dir, &dir.join("none"), "iox2_7_", uid());
        // Sized by its (live) creator a moment later: settle returns then.
        let path = dir.join("iox2_7_live.dynamic");
        std::fs::write(&path, b"").unwrap();
        let sizer = std::thread::spawn({
            let path = path.clone();
            move || {
                std::thread::sleep(Duration::from_millis(200));
                std::fs::write(&path, b"sized").unwrap();
            }
        });
        let start = Instant::now();
        assert_eq!(sweeper.settle(), 0);
        let waited = start.elapsed();
        sizer.join().unwrap();
        assert!(waited >= Duration::from_millis(150) && waited < GRACE, "waited {waited:?}");
        assert!(path.exists());
        // Never sized: removed once past the grace.
        let dead = dir.join("iox2_7_dead.dynamic");
        std::fs::write(&dead, b"").unwrap();
        // Ages are judged by the file's time, which a coarse clock gives.
        let made = std::fs::metadata(&dead).unwrap().modified().unwrap();
        assert_eq!(sweeper.settle(), 1);
        let age = SystemTime::now().duration_since(made).unwrap();
        assert!(age >= GRACE, "removed at the age of {age:?}");
        assert!(!dead.exists() && path.exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
