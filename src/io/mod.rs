//! Files of SPEC.md section 9: `.npy` arrays (token sets are `crate::tokens`). Every error names the file and
//! what is wrong with it; every write goes to a temporary file that is renamed into place.

pub mod lock;
pub mod npy;
pub mod shard;

pub use lock::OutputLock;
pub use shard::Shard;

use crate::error::{Error, Result};
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};

/// Writes `bytes` to `path` through a temporary file of its own in the same directory
/// (`.NAME.PID.N.tmp`), flushed to disk and renamed into place, so a crash never leaves a
/// half-written file under the real name and two writers never share a temporary. The
/// temporary is removed when the write fails.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let io = |source| Error::Io {
        path: path.to_path_buf(),
        source,
    };
    let dir = path.parent().filter(|d| !d.as_os_str().is_empty());
    if let Some(dir) = dir {
        std::fs::create_dir_all(dir).map_err(io)?;
    }
    let name = path.file_name().ok_or_else(|| {
        io(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file name",
        ))
    })?;
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let tmp_name = format!(".{}.{}.{n}.tmp", name.to_string_lossy(), std::process::id());
    let tmp = dir.map_or_else(|| PathBuf::from(&tmp_name), |d| d.join(&tmp_name));
    let written = (|| {
        let mut f = std::fs::File::create_new(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    if let Err(e) = written {
        let _ = std::fs::remove_file(&tmp);
        return Err(io(e));
    }
    // The rename itself is durable once the directory is flushed (best effort: not every
    // file system lets a directory be opened for that).
    if let Some(d) = dir.and_then(|d| std::fs::File::open(d).ok()) {
        let _ = d.sync_all();
    }
    Ok(())
}

/// Checks that `dir`, if it exists, holds only `known` entries and writers' temporaries, so
/// that replacing it loses nothing of anyone's: an error naming the first other entry
/// (dot-files included). Outputs written whole call it before their work, then again in
/// `write_dir_atomic`.
pub fn check_replaceable(dir: &Path, known: impl Fn(&Path) -> bool) -> Result<()> {
    let io = |source| Error::Io {
        path: dir.to_path_buf(),
        source,
    };
    if !dir.exists() {
        return Ok(());
    }
    for entry in std::fs::read_dir(dir).map_err(io)? {
        let path = entry.map_err(io)?.path();
        let name = path.file_name().unwrap_or_default().to_string_lossy();
        // A lock of version 1's outputs, inside them.
        let ours = lock::temporary(&name).is_some() || name == ".unshuffle.lock";
        if !ours && !known(&path) {
            return Err(Error::Format {
                path: dir.to_path_buf(),
                msg: format!(
                    "holds `{name}`, which is not one of this output's files; write to an empty or new directory"
                ),
            });
        }
    }
    Ok(())
}

/// Writes a directory of files whole: `fill` writes into a fresh sibling `.NAME.PID.N.tmpdir`,
/// which then takes the place of `dir` (an old `dir` is renamed aside first, then removed). A
/// kill leaves the old directory or the new one under the name, never a mix (between the two
/// renames the old one lies aside as `.NAME.PID.N.old`, which the next lock in that parent puts
/// back). A failure at any step leaves the old directory in place and no temporary. An
/// existing `dir` holding other entries than `known` ones is refused (`check_replaceable`).
/// Lock such an output with `OutputLock::beside(dir)`, not inside it: the directory itself is
/// replaced.
pub fn write_dir_atomic(
    dir: &Path,
    known: impl Fn(&Path) -> bool,
    fill: impl FnOnce(&Path) -> Result<()>,
) -> Result<()> {
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |source| Error::Io { path, source }
    };
    check_replaceable(dir, known)?;
    let parent = dir
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    std::fs::create_dir_all(parent).map_err(io(parent))?;
    let name = dir
        .file_name()
        .map_or("out".into(), |n| n.to_string_lossy());
    let n = COUNTER.fetch_add(1, Ordering::Relaxed);
    let stem = format!(".{name}.{}.{n}", std::process::id());
    let (tmp, old) = (
        parent.join(format!("{stem}.tmpdir")),
        parent.join(format!("{stem}.old")),
    );
    std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
    let give_up = |e: Error| {
        let _ = std::fs::remove_dir_all(&tmp);
        Err(e)
    };
    if let Err(e) = fill(&tmp) {
        return give_up(e);
    }
    let had_old = dir.exists();
    if had_old {
        if let Err(e) = std::fs::rename(dir, &old) {
            return give_up(io(dir)(e));
        }
    }
    if let Err(e) = std::fs::rename(&tmp, dir) {
        if had_old {
            let _ = std::fs::rename(&old, dir);
        }
        return give_up(io(dir)(e));
    }
    if had_old {
        let _ = std::fs::remove_dir_all(&old);
    }
    Ok(())
}

/// A `known` test for `write_dir_atomic`: the entry's name is one of `names`.
pub fn one_of<'a>(names: &'a [&'a str]) -> impl Fn(&Path) -> bool + 'a {
    move |p| {
        p.file_name()
            .is_some_and(|n| names.iter().any(|k| n == std::ffi::OsStr::new(k)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_is_replaced_whole_and_a_foreign_one_refused() {
        let root = std::env::temp_dir().join(format!("unshuffle-dir-{}", std::process::id()));
        let dir = root.join("set");
        let files = ["a.npy", "b.npy"];
        write_dir_atomic(&dir, one_of(&files), |t| {
            write_atomic(&t.join("a.npy"), b"1")?;
            write_atomic(&t.join("b.npy"), b"1")
        })
        .unwrap();
        // The second set has no b.npy: none of the first's stays beside it.
        write_dir_atomic(&dir, one_of(&files), |t| {
            write_atomic(&t.join("a.npy"), b"2")
        })
        .unwrap();
        assert_eq!(std::fs::read(dir.join("a.npy")).unwrap(), b"2");
        assert!(!dir.join("b.npy").exists());
        // A failed fill leaves the old set and no temporary.
        let failed = write_dir_atomic(&dir, one_of(&files), |_| {
            Err(Error::InvalidConfig("stop".into()))
        });
        assert!(failed.is_err());
        assert_eq!(std::fs::read(dir.join("a.npy")).unwrap(), b"2");
        assert_eq!(std::fs::read_dir(&root).unwrap().count(), 1);
        // A directory of someone else's files is not replaced.
        std::fs::write(dir.join("notes.txt"), "mine").unwrap();
        let err = write_dir_atomic(&dir, one_of(&files), |_| Ok(())).unwrap_err();
        assert!(err.to_string().contains("notes.txt"), "{err}");
        assert!(dir.join("notes.txt").exists());
        // Nor one with dot-files that are not a writer's temporaries.
        std::fs::remove_file(dir.join("notes.txt")).unwrap();
        std::fs::create_dir(dir.join(".git")).unwrap();
        let err = write_dir_atomic(&dir, one_of(&files), |_| Ok(())).unwrap_err();
        assert!(err.to_string().contains(".git"), "{err}");
        std::fs::remove_dir(dir.join(".git")).unwrap();
        std::fs::write(dir.join(".a.npy.4194400.0.tmp"), "half").unwrap();
        write_dir_atomic(&dir, one_of(&files), |t| {
            write_atomic(&t.join("a.npy"), b"3")
        })
        .unwrap();
        std::fs::remove_dir_all(&root).unwrap();
    }
}
