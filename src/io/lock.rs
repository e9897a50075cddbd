//! A lock on an output: a second run writing into a directory another run is writing fails at
//! once, naming the run that holds it, instead of interleaving its files with the first's.

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};

/// Held while a run writes its output; released (the lock file removed) on drop.
#[derive(Debug)]
pub struct OutputLock {
    path: PathBuf,
}

/// The lock file's name inside an output directory.
pub const LOCK_FILE: &str = ".unshuffle.lock";

impl OutputLock {
    /// Locks the output directory `dir` (created if missing) through `dir/.unshuffle.lock`.
    pub fn directory(dir: &Path) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|source| Error::Io {
            path: dir.to_path_buf(),
            source,
        })?;
        let lock = Self::at(dir.join(LOCK_FILE), dir)?;
        sweep(dir);
        Ok(lock)
    }

    /// Locks the outputs written beside `file` (a training run's weights, optimiser state and
    /// log) through `file.lock`.
    pub fn beside(file: &Path) -> Result<Self> {
        let mut name = file.as_os_str().to_owned();
        name.push(".lock");
        if let Some(dir) = file.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| Error::Io {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let lock = Self::at(PathBuf::from(name), file)?;
        sweep(
            file.parent()
                .filter(|d| !d.as_os_str().is_empty())
                .unwrap_or(Path::new(".")),
        );
        Ok(lock)
    }

    fn at(path: PathBuf, what: &Path) -> Result<Self> {
        // Two tries: the second after removing a lock whose run is gone (killed).
        for _ in 0..2 {
            match std::fs::File::create_new(&path) {
                Ok(mut f) => {
                    let _ = writeln!(f, "{}", std::process::id());
                    return Ok(Self { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let holder = std::fs::read_to_string(&path).unwrap_or_default();
                    match holder.trim().parse::<u32>() {
                        Ok(pid) if !alive(pid) => {
                            let _ = std::fs::remove_file(&path);
                        }
                        _ => {
                            return Err(Error::Busy {
                                path: what.to_path_buf(),
                                msg: format!(
                                    "another unshuffle run (pid {}) is writing it (lock {}); wait for that run, or remove the lock if it is gone",
                                    holder.trim(),
                                    path.display()
                                ),
                            })
                        }
                    }
                }
                Err(source) => return Err(Error::Io { path, source }),
            }
        }
        Err(Error::Busy {
            path: what.to_path_buf(),
            msg: format!("could not take the lock {}", path.display()),
        })
    }
}

impl Drop for OutputLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

/// Removes what writers that no longer run left in `dir`: their temporaries
/// (`.NAME.PID.N.tmp` files, `.NAME.PID.N.tmpdir` and `.old` directories; see
/// `io::write_atomic` and `io::write_dir_atomic`). Best effort.
fn sweep(dir: &Path) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let name = entry.file_name().to_string_lossy().to_string();
        let Some(rest) = name.strip_prefix('.') else {
            continue;
        };
        let Some(stem) = [".tmp", ".tmpdir", ".old"]
            .iter()
            .find_map(|end| rest.strip_suffix(end))
        else {
            continue;
        };
        // stem = NAME.PID.N
        let mut parts = stem.rsplitn(3, '.');
        let (Some(n), Some(pid), Some(_)) = (parts.next(), parts.next(), parts.next()) else {
            continue;
        };
        if n.parse::<u64>().is_err() {
            continue;
        }
        if let Ok(pid) = pid.parse::<u32>() {
            if !alive(pid) {
                let path = entry.path();
                let _ = if path.is_dir() {
                    std::fs::remove_dir_all(&path)
                } else {
                    std::fs::remove_file(&path)
                };
            }
        }
    }
}

/// Whether process `pid` exists (on Linux, by /proc; elsewhere every holder counts as alive).
fn alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") {
        Path::new(&format!("/proc/{pid}")).exists()
    } else {
        true
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_second_lock_fails_and_a_dead_holders_lock_is_taken_over() {
        let dir = std::env::temp_dir().join(format!("unshuffle-lock-{}", std::process::id()));
        let first = OutputLock::directory(&dir).unwrap();
        let err = OutputLock::directory(&dir).unwrap_err().to_string();
        assert!(err.contains("another unshuffle run"), "{err}");
        assert!(err.contains(&std::process::id().to_string()), "{err}");
        drop(first);
        // A lock left by a process that no longer exists (pid beyond Linux's pid_max), with
        // the temporaries it left: taken over, and they are removed; a live one's stay.
        std::fs::write(dir.join(LOCK_FILE), "4194400\n").unwrap();
        let dead = dir.join(".w.safetensors.4194400.3.tmp");
        let live = dir.join(format!(".w.safetensors.{}.3.tmp", std::process::id()));
        std::fs::write(&dead, "half").unwrap();
        std::fs::write(&live, "half").unwrap();
        std::fs::create_dir_all(dir.join(".tokens.4194400.0.tmpdir")).unwrap();
        let again = OutputLock::directory(&dir).unwrap();
        assert!(!dead.exists() && !dir.join(".tokens.4194400.0.tmpdir").exists());
        assert!(live.exists());
        std::fs::remove_file(&live).unwrap();
        drop(again);
        assert!(!dir.join(LOCK_FILE).exists());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
