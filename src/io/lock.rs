//! A lock on an output: a second run writing an output another run is writing fails at once,
//! naming the run that holds it, instead of interleaving its files with the first's.
//!
//! The lock is the operating system's (`File::try_lock`, flock on Unix) on a file beside the
//! output, `.NAME.lock`: it is released when its process ends however it ends, so a killed
//! run's lock never needs taking over, and the file itself stays (deleting it would let two
//! runs lock two different files of one name).
//!
//! Every temporary of an output is made while its lock is held and is named after it
//! (`.NAME.PID.N.tmp`, `.tmpdir`, `.old`), so whoever holds the lock next knows that no live run
//! is writing them and removes them: no process id decides it (a pid means nothing in another
//! PID namespace or on another host sharing the file system). A temporary of another output
//! is never touched.

use crate::error::{Error, Result};
use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Held while a run writes its output; released on drop (or when the process ends).
#[derive(Debug)]
pub struct OutputLock {
    _file: std::fs::File,
    parent: PathBuf,
    name: String,
}

impl OutputLock {
    /// Locks the output `out` (a file, or a directory written whole) through `.NAME.lock` in
    /// its parent directory, which is created if missing; then removes what earlier writers of
    /// `out` left there (see [`sweep`]). Commands claim their outputs through
    /// [`super::Output`], which checks the path first.
    pub fn beside(out: &Path) -> Result<Self> {
        let (parent, name) = split(out)?;
        std::fs::create_dir_all(&parent).map_err(Error::io(&parent))?;
        let path = parent.join(format!(".{name}.lock"));
        let io = |source| Error::Io {
            path: path.clone(),
            source,
        };
        let mut file = std::fs::OpenOptions::new()
            .read(true)
            .write(true)
            .create(true)
            .truncate(false)
            .open(&path)
            .map_err(io)?;
        match file.try_lock() {
            Ok(()) => {}
            Err(std::fs::TryLockError::WouldBlock) => {
                let mut holder = String::new();
                let _ = file.read_to_string(&mut holder);
                return Err(Error::Busy {
                    path: out.to_path_buf(),
                    msg: format!(
                        "another unshuffle run (pid {}) is writing it (lock {}); wait for that run to end",
                        holder.trim(),
                        path.display()
                    ),
                });
            }
            Err(std::fs::TryLockError::Error(e)) => return Err(io(e)),
        }
        // The holder's pid, for the message a second run prints.
        let wrote = file
            .set_len(0)
            .and_then(|()| file.rewind())
            .and_then(|()| writeln!(file, "{}", std::process::id()));
        wrote.map_err(io)?;
        sweep(&parent, &name);
        Ok(Self {
            _file: file,
            parent,
            name,
        })
    }

    /// The locked output's name (its file or directory name).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// A fresh path for a temporary of the output, `.NAME.PID.N.KIND` beside it.
    pub fn temporary(&self, kind: &str) -> PathBuf {
        static COUNTER: AtomicU64 = AtomicU64::new(0);
        let n = COUNTER.fetch_add(1, Ordering::Relaxed);
        self.parent
            .join(format!(".{}.{}.{n}.{kind}", self.name, std::process::id()))
    }
}

/// The directory holding `out` ("." for a bare name) and `out`'s name, whatever trailing
/// slash or `.` component it was given with.
fn split(out: &Path) -> Result<(PathBuf, String)> {
    let name = out.file_name().ok_or_else(|| Error::Io {
        path: out.to_path_buf(),
        source: std::io::Error::new(std::io::ErrorKind::InvalidInput, "not a file name"),
    })?;
    let parent = out
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    Ok((parent.to_path_buf(), name.to_string_lossy().to_string()))
}

/// A writer's temporary, by its name: `.NAME.PID.N.tmp` (a file of `io::write_atomic`),
/// `.NAME.PID.N.tmpdir` or `.NAME.PID.N.old` (directories of `Output::write_dir`). Returns
/// NAME, the output it was made for, and the kind.
pub(crate) fn temporary(name: &str) -> Option<(&str, &'static str)> {
    let rest = name.strip_prefix('.')?;
    let (stem, kind) = [".tmp", ".tmpdir", ".old"]
        .iter()
        .find_map(|end| rest.strip_suffix(end).map(|s| (s, *end)))?;
    let mut parts = stem.rsplitn(3, '.');
    let (n, pid, target) = (parts.next()?, parts.next()?, parts.next()?);
    n.parse::<u64>().ok()?;
    pid.parse::<u32>().ok()?;
    Some((target, kind))
}

/// Removes the temporaries of output `out` in `dir`: the caller holds `out`'s lock, so the run
/// that made them has ended. An old directory set aside (`.OUT.PID.N.old`) while `out` is
/// missing is put back instead: its writer died between its two renames, and that is the last
/// whole copy. Best effort.
fn sweep(dir: &Path, out: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        match temporary(&name) {
            Some((target, kind)) if target == out => {
                let path = entry.path();
                if kind == ".old" && !dir.join(target).exists() {
                    let _ = std::fs::rename(&path, dir.join(target));
                } else if path.is_dir() {
                    let _ = std::fs::remove_dir_all(&path);
                } else {
                    let _ = std::fs::remove_file(&path);
                }
            }
            _ => {}
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_fails_and_the_outputs_own_temporaries_are_swept() {
        let root = std::env::temp_dir().join(format!("unshuffle-lock-{}", std::process::id()));
        let out = root.join("set");
        let first = OutputLock::beside(&out).unwrap();
        // Another handle on the file is another lock (as another process's would be).
        let err = OutputLock::beside(&root.join("set/"))
            .unwrap_err()
            .to_string();
        assert!(err.contains("another unshuffle run"), "{err}");
        assert!(err.contains(&std::process::id().to_string()), "{err}");
        drop(first);
        // The lock's own temporaries go whatever pid they name (this process's included: a
        // holder of the lock knows their writer has ended); an old set left aside between two
        // renames is put back; another output's temporaries stay, even of a pid that exists
        // nowhere (it may exist in another PID namespace).
        let own = root.join(format!(".set.{}.3.tmp", std::process::id()));
        let own_dir = root.join(".set.1.0.tmpdir");
        let other = root.join(".w.safetensors.4194400.3.tmp");
        let other_dir = root.join(".episodes.4194400.0.tmpdir");
        std::fs::write(&own, "half").unwrap();
        std::fs::create_dir_all(&own_dir).unwrap();
        std::fs::write(&other, "half").unwrap();
        std::fs::create_dir_all(&other_dir).unwrap();
        std::fs::create_dir_all(root.join(".set.4194400.1.old")).unwrap();
        std::fs::write(root.join(".set.4194400.1.old/a"), "whole").unwrap();
        let again = OutputLock::beside(&out).unwrap();
        assert!(!own.exists() && !own_dir.exists());
        assert!(other.exists() && other_dir.exists());
        assert_eq!(std::fs::read(root.join("set/a")).unwrap(), b"whole");
        drop(again);
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn temporaries_are_told_by_name() {
        assert_eq!(temporary(".a.npy.12.3.tmp"), Some(("a.npy", ".tmp")));
        assert_eq!(temporary(".set.7.0.old"), Some(("set", ".old")));
        assert_eq!(temporary(".set.12.7.0.tmpdir"), Some(("set.12", ".tmpdir")));
        assert_eq!(temporary(".git"), None);
        assert_eq!(temporary(".notes.tmp"), None);
    }
}
