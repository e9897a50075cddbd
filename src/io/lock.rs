//! A lock on an output: a second run writing an output another run is writing fails at once,
//! naming the run that holds it, instead of interleaving its files with the first's.
//!
//! The lock is the operating system's (`File::try_lock`, flock on Unix) on a file beside the
//! output, `.NAME.lock`: it is released when its process ends however it ends, so a killed
//! run's lock never needs taking over, and the file itself stays (deleting it would let two
//! runs lock two different files of one name).
//!
//! Every temporary of an output is made while its lock is held and is named after it
//! (`.NAME.unshuffle-PID-N.tmp`, `.tmpdir`, `.old`: [`temporary_name`]), so whoever holds the
//! lock next knows that no live run is writing them and removes them: no process id decides it
//! (a pid means nothing in another PID namespace or on another host sharing the file system).
//! A temporary of another output is never touched, nor a file that merely looks like one.

use super::manifest::{listed_files, remove_listed, MANIFEST};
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
        // The file is truncated to hold a pid: never through a link or a hard link, never
        // someone's file (a lock holds a pid or nothing).
        if let Ok(m) = std::fs::symlink_metadata(&path) {
            let text = std::fs::read(&path).unwrap_or_default();
            let pid_or_nothing = text.len() <= 24
                && text
                    .iter()
                    .all(|b| b.is_ascii_digit() || b.is_ascii_whitespace());
            let why = if m.is_symlink() {
                Some("a symbolic link")
            } else if !m.is_file() {
                Some("not a regular file")
            } else if links(&m) > 1 {
                Some("a hard link to another file")
            } else if !pid_or_nothing {
                Some("a file that holds more than a pid")
            } else {
                None
            };
            if let Some(why) = why {
                return Err(Error::Refused {
                    path: path.clone(),
                    msg: format!(
                        "is not an unshuffle lock ({why}); move it away to write {}",
                        out.display()
                    ),
                });
            }
        }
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

    /// A fresh path for a temporary of the output beside it ([`temporary_name`]).
    pub fn temporary(&self, kind: Kind) -> PathBuf {
        self.parent.join(temporary_name(&self.name, kind))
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

/// How many names a file has (1 where the platform does not say).
fn links(m: &std::fs::Metadata) -> u64 {
    #[cfg(unix)]
    {
        std::os::unix::fs::MetadataExt::nlink(m)
    }
    #[cfg(not(unix))]
    {
        let _ = m;
        1
    }
}

/// What a temporary is: a file being written, a directory being filled, or an old directory
/// set aside while a new one takes its name.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kind {
    File,
    Dir,
    Old,
}

impl Kind {
    const ALL: [Kind; 3] = [Kind::File, Kind::Dir, Kind::Old];

    fn suffix(self) -> &'static str {
        match self {
            Kind::File => ".tmp",
            Kind::Dir => ".tmpdir",
            Kind::Old => ".old",
        }
    }
}

const TAG: &str = ".unshuffle-";

/// A fresh name for a temporary of output `out`: `.OUT.unshuffle-PID-N.tmp` (`.tmpdir`,
/// `.old`), unique within this process by N and told apart from anyone's own files by the tag.
pub(crate) fn temporary_name(out: &str, kind: Kind) -> String {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    format!(".{out}{TAG}{}-{n}{}", std::process::id(), kind.suffix())
}

/// A temporary's output and kind, by its name ([`temporary_name`]'s form, nothing else).
pub(crate) fn temporary(name: &str) -> Option<(&str, Kind)> {
    let rest = name.strip_prefix('.')?;
    let (stem, kind) = Kind::ALL
        .iter()
        .find_map(|k| rest.strip_suffix(k.suffix()).map(|s| (s, *k)))?;
    let (target, id) = stem.rsplit_once(TAG)?;
    let (pid, n) = id.split_once('-')?;
    let digits = |s: &str| !s.is_empty() && s.bytes().all(|b| b.is_ascii_digit());
    (digits(pid) && digits(n) && !target.is_empty()).then_some((target, kind))
}

/// Removes the temporaries of output `out` in `dir`: the caller holds `out`'s lock, so the run
/// that made them has ended. An old directory set aside while `out` is missing is put back
/// instead: its writer died between its two renames, and that is the last whole copy. Best
/// effort.
fn sweep(dir: &Path, out: &str) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let Some((target, kind)) = temporary(&name).filter(|(t, _)| *t == out) else {
            continue;
        };
        let path = entry.path();
        // Only what a writer makes: a plain file, or a plain directory (never a link, which
        // would lead the removal elsewhere); an old directory only with its manifest.
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        let missing = std::fs::symlink_metadata(dir.join(target)).is_err();
        let output = meta.is_dir() && listed_files(&path.join(MANIFEST)).is_some();
        match kind {
            Kind::Old if output && missing => {
                let _ = std::fs::rename(&path, dir.join(target));
            }
            Kind::Old if output => {
                remove_listed(&path);
            }
            Kind::Dir if meta.is_dir() => {
                let _ = std::fs::remove_dir_all(&path);
            }
            Kind::File if meta.is_file() => {
                let _ = std::fs::remove_file(&path);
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
        let own = root.join(format!(".set.unshuffle-{}-3.tmp", std::process::id()));
        let own_dir = root.join(".set.unshuffle-1-0.tmpdir");
        let other = root.join(".w.safetensors.unshuffle-4194400-3.tmp");
        let other_dir = root.join(".episodes.unshuffle-4194400-0.tmpdir");
        // Someone's own backup that looks like a temporary of the old naming.
        let backup = root.join(".set.2024.12.old");
        std::fs::write(&own, "half").unwrap();
        std::fs::create_dir_all(&own_dir).unwrap();
        std::fs::write(&other, "half").unwrap();
        std::fs::create_dir_all(&other_dir).unwrap();
        std::fs::create_dir_all(&backup).unwrap();
        std::fs::create_dir_all(root.join(".set.unshuffle-4194400-1.old")).unwrap();
        std::fs::write(root.join(".set.unshuffle-4194400-1.old/a"), "whole").unwrap();
        std::fs::write(
            root.join(".set.unshuffle-4194400-1.old").join(MANIFEST),
            r#"{"kind":"tokens","files":["a"]}"#,
        )
        .unwrap();
        let again = OutputLock::beside(&out).unwrap();
        assert!(!own.exists() && !own_dir.exists());
        assert!(other.exists() && other_dir.exists() && backup.exists());
        assert_eq!(std::fs::read(root.join("set/a")).unwrap(), b"whole");
        drop(again);
        // A lock file that is a link, or someone's file, is refused, not truncated.
        #[cfg(unix)]
        {
            let mine = root.join("mine.txt");
            std::fs::write(&mine, "keep").unwrap();
            std::os::unix::fs::symlink(&mine, root.join(".linked.lock")).unwrap();
            let err = OutputLock::beside(&root.join("linked"))
                .unwrap_err()
                .to_string();
            assert!(err.contains("symbolic link"), "{err}");
            assert_eq!(std::fs::read(&mine).unwrap(), b"keep");
        }
        std::fs::remove_dir_all(&root).unwrap();
    }

    /// Planted lookalikes (found by a hostile probe): a `.old` that is a link to someone's
    /// output, a `.old` whose manifest lists a file through a linked directory, a lock that is a
    /// hard link. Nothing outside the output's own temporaries is removed or rewritten.
    #[cfg(unix)]
    #[test]
    fn planted_links_lead_no_sweep_and_no_lock_elsewhere() {
        use std::os::unix::fs::symlink;
        let root = std::env::temp_dir().join(format!("unshuffle-planted-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        let victim = root.join("victim");
        std::fs::create_dir_all(&victim).unwrap();
        std::fs::write(victim.join("secret.txt"), "precious").unwrap();
        let manifest = r#"{"kind":"episodes","files":["secret.txt","sub/secret.txt"]}"#;
        std::fs::write(victim.join(MANIFEST), manifest).unwrap();
        // The output exists (so a .old would be removed) and is missing (so one would be put
        // back): neither happens through a link.
        for present in [true, false] {
            let out = root.join(format!("set{present}"));
            if present {
                std::fs::create_dir_all(&out).unwrap();
            }
            symlink(
                &victim,
                root.join(format!(".set{present}.unshuffle-7-0.old")),
            )
            .unwrap();
            drop(OutputLock::beside(&out).unwrap());
            assert_eq!(
                std::fs::read(victim.join("secret.txt")).unwrap(),
                b"precious"
            );
            assert_eq!(out.exists(), present);
        }
        // A real .old whose listed file lies behind a linked directory.
        let old = root.join(".g.unshuffle-3-1.old");
        std::fs::create_dir_all(&old).unwrap();
        symlink(&victim, old.join("sub")).unwrap();
        std::fs::write(old.join(MANIFEST), manifest).unwrap();
        std::fs::create_dir_all(root.join("g")).unwrap();
        drop(OutputLock::beside(&root.join("g")).unwrap());
        assert_eq!(
            std::fs::read(victim.join("secret.txt")).unwrap(),
            b"precious"
        );
        // A lock file that is a hard link to someone's file, or holds more than a pid.
        let mine = root.join("mine.txt");
        std::fs::write(&mine, "my api key 1234").unwrap();
        std::fs::hard_link(&mine, root.join(".h.lock")).unwrap();
        let err = OutputLock::beside(&root.join("h")).unwrap_err().to_string();
        assert!(err.contains("hard link"), "{err}");
        std::fs::write(root.join(".k.lock"), "notes").unwrap();
        let err = OutputLock::beside(&root.join("k")).unwrap_err().to_string();
        assert!(err.contains("more than a pid"), "{err}");
        assert_eq!(std::fs::read(&mine).unwrap(), b"my api key 1234");
        std::fs::remove_dir_all(&root).unwrap();
    }

    #[test]
    fn temporaries_are_told_by_name() {
        let made = temporary_name("a.npy", Kind::File);
        assert_eq!(temporary(&made), Some(("a.npy", Kind::File)));
        assert_eq!(
            temporary(".set.unshuffle-7-0.old"),
            Some(("set", Kind::Old))
        );
        assert_eq!(
            temporary(".set.12.unshuffle-7-0.tmpdir"),
            Some(("set.12", Kind::Dir))
        );
        for not in [
            ".git",
            ".notes.tmp",
            ".set.2024.12.old",
            ".set.unshuffle-x-0.tmp",
            ".unshuffle-1-2.tmp",
        ] {
            assert_eq!(temporary(not), None, "{not}");
        }
    }
}
