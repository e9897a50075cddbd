//! What a command may write over, checked before any work and again just before the write.
//!
//! | the output path is | a file output | a directory output |
//! |---|---|---|
//! | missing | written | written |
//! | a regular file | replaced | refused |
//! | a directory | refused | replaced if empty, or if its manifest names this kind and every entry in it is one the manifest lists; another kind's only with `--force` |
//! | a symbolic link, device, FIFO or socket | refused | refused |
//! | one of the command's inputs, a directory holding one, or inside an input directory | refused | refused |
//! | inside a directory output of unshuffle's (one with a manifest) | refused | refused |
//!
//! Paths are compared after resolving (`..`, symbolic links of the directories above). A
//! directory output carries its manifest, [`MANIFEST`]: its kind and every file it holds, so
//! that nothing unshuffle did not write is ever removed with it.
//!
//! An [`Output`] holds the output's lock ([`OutputLock`]) from the check to the end of the
//! write; every temporary of the output is made under that lock and named after it, which is
//! what lets the next holder remove a crashed writer's temporaries without asking whose they
//! were (no process ids: safe across PID namespaces and hosts sharing a file system).

use super::lock::{Kind, OutputLock};
use super::manifest::{remove_listed, Manifest};
pub use super::manifest::{DirKind, MANIFEST};
use crate::error::{Error, Result};
use std::collections::BTreeSet;
use std::path::{Component, Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Target {
    File,
    Dir(DirKind),
}

/// An output claimed by this run: checked, locked, its earlier runs' temporaries swept.
#[derive(Debug)]
pub struct Output {
    path: PathBuf,
    target: Target,
    siblings: Vec<PathBuf>,
    inputs: Vec<PathBuf>,
    force: bool,
    lock: OutputLock,
}

impl Output {
    /// A file output (`--out plan.json`): `inputs` are the files and directories the command
    /// reads.
    pub fn file(path: &Path, inputs: &[&Path]) -> Result<Self> {
        Self::claim(path, Target::File, &[], inputs, false)
    }

    /// A file output with files written beside it under the same lock (a training run's
    /// checkpoint, best weights and loss curve), each checked by the file rules.
    pub fn files(path: &Path, siblings: &[&Path], inputs: &[&Path]) -> Result<Self> {
        Self::claim(path, Target::File, siblings, inputs, false)
    }

    /// A directory output of `kind`, written whole by [`Output::write_dir`]; `force` lets it
    /// replace another kind's.
    pub fn dir(path: &Path, kind: DirKind, inputs: &[&Path], force: bool) -> Result<Self> {
        Self::claim(path, Target::Dir(kind), &[], inputs, force)
    }

    fn claim(
        path: &Path,
        target: Target,
        siblings: &[&Path],
        inputs: &[&Path],
        force: bool,
    ) -> Result<Self> {
        // `set/` and `set/.` are `set`: a trailing slash would make the checks follow a link.
        let path: &Path = &path.components().collect::<PathBuf>();
        // Inputs that do not exist fail when read; they cannot be written over either.
        let inputs: Vec<PathBuf> = inputs
            .iter()
            .filter_map(|p| p.canonicalize().ok())
            .collect();
        let siblings: Vec<PathBuf> = siblings.iter().map(|p| p.to_path_buf()).collect();
        // Their temporaries are named after the output and swept beside it.
        assert!(
            siblings.iter().all(|s| s.parent() == path.parent()),
            "siblings of {} in another directory",
            path.display()
        );
        let check = |path: &Path, target| check(path, target, &inputs, force);
        check(path, target)?;
        for s in &siblings {
            check(s, Target::File)?;
        }
        let lock = OutputLock::beside(path)?;
        let out = Self {
            path: path.to_path_buf(),
            target,
            siblings,
            inputs,
            force,
            lock,
        };
        // Another run may have changed the path between the check and the lock.
        out.recheck(path)?;
        Ok(out)
    }

    fn recheck(&self, path: &Path) -> Result<()> {
        let target = if path == self.path {
            self.target
        } else {
            Target::File
        };
        check(path, target, &self.inputs, self.force)
    }

    /// Writes a file output's bytes (checked again first).
    pub fn write(&self, bytes: &[u8]) -> Result<()> {
        self.write_with(|p| super::write_atomic(p, bytes))
    }

    /// Writes a file output by `write(path)` (a library writer that takes a path and writes
    /// atomically, as `Weights::save`), after checking the path again.
    pub fn write_with(&self, write: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        assert_eq!(self.target, Target::File, "write of a directory output");
        self.recheck(&self.path)?;
        write(&self.path)
    }

    /// Writes `path`, the output or one of the siblings it was claimed with, through a
    /// temporary named after the output (so the lock's sweep knows it).
    pub fn write_beside(&self, path: &Path, bytes: &[u8]) -> Result<()> {
        assert!(
            path == self.path || self.siblings.iter().any(|s| s == path),
            "{} was not claimed with {}",
            path.display(),
            self.path.display()
        );
        self.recheck(path)?;
        super::write_atomic_as(path, self.lock.name(), bytes)
    }

    /// Writes a directory output whole: `fill` writes into a fresh temporary directory beside
    /// it, the manifest is added, and the directory takes the output's place (an old one is
    /// renamed aside first, then removed by its manifest's files). A kill leaves the old
    /// directory or the new one under the name, never a mix; between the two renames the old
    /// one lies aside as `.NAME.unshuffle-PID-N.old`, which the next lock of the output puts
    /// back. A failure at any step leaves the old directory in place and no temporary.
    pub fn write_dir(&self, fill: impl FnOnce(&Path) -> Result<()>) -> Result<()> {
        let Target::Dir(kind) = self.target else {
            panic!("write_dir of a file output");
        };
        let io = |path: &Path| {
            let path = path.to_path_buf();
            move |source| Error::Io { path, source }
        };
        let dir = &self.path;
        let (tmp, old) = (
            self.lock.temporary(Kind::Dir),
            self.lock.temporary(Kind::Old),
        );
        std::fs::create_dir(&tmp).map_err(io(&tmp))?;
        let give_up = |e: Error| {
            let _ = std::fs::remove_dir_all(&tmp);
            Err(e)
        };
        let filled = fill(&tmp).and_then(|()| {
            let mut files = Vec::new();
            list_files(&tmp, "", &mut files)?;
            files.sort();
            let text = serde_json::to_string_pretty(&Manifest { kind, files })
                .expect("a manifest serialises");
            super::write_atomic(&tmp.join(MANIFEST), text.as_bytes())
        });
        if let Err(e) = filled.and_then(|()| self.recheck(dir)) {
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
        if had_old && !remove_listed(&old) {
            eprintln!(
                "warning: {} held files unshuffle did not write when it was replaced; they \
                 are kept in {}",
                dir.display(),
                old.display()
            );
        }
        super::sync_dir(
            dir.parent()
                .filter(|p| !p.as_os_str().is_empty())
                .unwrap_or(Path::new(".")),
        );
        Ok(())
    }
}

/// The files under `dir` (regular files only; written by a fill, so nothing else is there),
/// relative to it with `prefix`.
fn list_files(dir: &Path, prefix: &str, out: &mut Vec<String>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(Error::io(dir))? {
        let entry = entry.map_err(Error::io(dir))?;
        let name = entry.file_name().to_string_lossy().to_string();
        let rel = format!("{prefix}{name}");
        let kind = entry.file_type().map_err(Error::io(&entry.path()))?;
        if kind.is_dir() {
            list_files(&entry.path(), &format!("{rel}/"), out)?;
        } else {
            out.push(rel);
        }
    }
    Ok(())
}

/// What is at `path`, in words, when it is neither a regular file nor a directory.
fn special(meta: &std::fs::Metadata) -> Option<&'static str> {
    let t = meta.file_type();
    #[cfg(unix)]
    {
        use std::os::unix::fs::FileTypeExt;
        if t.is_char_device() {
            return Some("a character device");
        }
        if t.is_block_device() {
            return Some("a block device");
        }
        if t.is_fifo() {
            return Some("a FIFO (named pipe)");
        }
        if t.is_socket() {
            return Some("a socket");
        }
    }
    if t.is_symlink() {
        return Some("a symbolic link");
    }
    (!t.is_file() && !t.is_dir()).then_some("not a regular file or directory")
}

/// `path` made absolute, component by component: each one that exists resolved (symbolic
/// links, so a `..` after it goes to the real parent), the others taken lexically (`..` drops
/// one that does not exist yet, as the OS will once it is made).
fn resolve(path: &Path) -> Result<PathBuf> {
    let abs = if path.is_absolute() {
        path.to_path_buf()
    } else {
        std::env::current_dir().map_err(Error::io(path))?.join(path)
    };
    let mut out = PathBuf::new();
    for c in abs.components() {
        match c {
            Component::Prefix(_) | Component::RootDir => out.push(c),
            Component::CurDir => {}
            Component::ParentDir => {
                out.pop();
            }
            Component::Normal(name) => {
                out.push(name);
                if let Ok(real) = out.canonicalize() {
                    out = real;
                }
            }
        }
    }
    Ok(out)
}

fn refuse(path: &Path, msg: String) -> Error {
    Error::Refused {
        path: path.to_path_buf(),
        msg,
    }
}

/// The rules of the module's table for `path` as `target`.
fn check(path: &Path, target: Target, inputs: &[PathBuf], force: bool) -> Result<()> {
    if path.file_name().is_none() {
        return Err(refuse(path, "is not a file or directory name".into()));
    }
    let real = resolve(path)?;
    for input in inputs {
        let msg = if *input == real {
            "is one of this command's inputs".to_string()
        } else if input.starts_with(&real) {
            format!("holds {}, one of this command's inputs", input.display())
        } else if input.is_dir() && real.starts_with(input) {
            format!(
                "lies inside {}, one of this command's inputs",
                input.display()
            )
        } else {
            continue;
        };
        return Err(refuse(path, format!("{msg}; write it elsewhere")));
    }
    // Inside another output, a write would change it behind its manifest's back (and the
    // next run over that output would refuse it).
    if let Some(owner) = real
        .ancestors()
        .skip(1)
        .find(|a| a.join(MANIFEST).is_file())
    {
        return Err(refuse(
            path,
            format!(
                "lies inside {}, a directory unshuffle wrote as one output; write it elsewhere",
                owner.display()
            ),
        ));
    }
    let meta = match std::fs::symlink_metadata(path) {
        Ok(m) => m,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(()),
        Err(e) => return Err(Error::io(path)(e)),
    };
    if let Some(what) = special(&meta) {
        let to = std::fs::read_link(path)
            .map(|t| format!(" (to {})", t.display()))
            .unwrap_or_default();
        return Err(refuse(
            path,
            format!("is {what}{to}; unshuffle writes only regular files and its own directories"),
        ));
    }
    match target {
        Target::File if meta.is_dir() => {
            Err(refuse(path, "is a directory; this output is a file".into()))
        }
        Target::File => Ok(()),
        Target::Dir(_) if !meta.is_dir() => Err(refuse(
            path,
            "is a file; this output is a directory and replaces only one unshuffle wrote".into(),
        )),
        Target::Dir(kind) => check_dir(path, kind, force),
    }
}

/// A directory may be replaced when empty, or when its manifest names `kind` (any kind with
/// `force`) and lists every entry in it.
fn check_dir(dir: &Path, kind: DirKind, force: bool) -> Result<()> {
    let first = std::fs::read_dir(dir)
        .map_err(Error::io(dir))?
        .next()
        .transpose()
        .map_err(Error::io(dir))?;
    let Some(first) = first else {
        return Ok(());
    };
    let manifest_path = dir.join(MANIFEST);
    let not_ours = |what: String| {
        refuse(
            dir,
            format!(
                "holds {what}, and unshuffle did not write this directory (no {MANIFEST}); \
                 write to a new or empty directory"
            ),
        )
    };
    let manifest: Manifest = match std::fs::read_to_string(&manifest_path) {
        Ok(text) => serde_json::from_str(&text).map_err(|e| Error::Format {
            path: manifest_path.clone(),
            msg: format!("not an unshuffle manifest: {e}"),
        })?,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            return Err(not_ours(format!(
                "`{}`",
                first.file_name().to_string_lossy()
            )))
        }
        Err(e) => return Err(Error::io(&manifest_path)(e)),
    };
    if manifest.kind != kind && !force {
        return Err(refuse(
            dir,
            format!(
                "holds unshuffle's `{}` output, not `{kind}`; --force replaces it",
                manifest.kind
            ),
        ));
    }
    let files: BTreeSet<&str> = manifest.files.iter().map(String::as_str).collect();
    let dirs: BTreeSet<&str> = manifest
        .files
        .iter()
        .flat_map(|f| f.match_indices('/').map(move |(i, _)| &f[..i]))
        .collect();
    let mut stack = vec![(dir.to_path_buf(), String::new())];
    while let Some((at, prefix)) = stack.pop() {
        for entry in std::fs::read_dir(&at).map_err(Error::io(&at))? {
            let entry = entry.map_err(Error::io(&at))?;
            let rel = format!("{prefix}{}", entry.file_name().to_string_lossy());
            let meta = std::fs::symlink_metadata(entry.path()).map_err(Error::io(&entry.path()))?;
            let foreign = |why: &str| {
                refuse(
                    dir,
                    format!(
                        "holds `{rel}`, {why} ({MANIFEST} lists what unshuffle wrote there); \
                         move it out or write elsewhere"
                    ),
                )
            };
            if meta.is_dir() {
                if !dirs.contains(rel.as_str()) {
                    return Err(foreign("a directory unshuffle did not write"));
                }
                stack.push((entry.path(), format!("{rel}/")));
            } else if !meta.is_file() {
                return Err(foreign("which is not a regular file"));
            } else if rel != MANIFEST && !files.contains(rel.as_str()) {
                return Err(foreign("a file unshuffle did not write"));
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    struct Scratch(PathBuf);
    impl Drop for Scratch {
        fn drop(&mut self) {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
    fn scratch(name: &str) -> Scratch {
        let root =
            std::env::temp_dir().join(format!("unshuffle-out-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&root);
        std::fs::create_dir_all(&root).unwrap();
        Scratch(root)
    }

    fn message<T: std::fmt::Debug>(r: Result<T>) -> String {
        r.unwrap_err().to_string()
    }

    #[test]
    fn a_directory_is_replaced_whole_with_its_manifest() {
        let s = scratch("whole");
        let dir = s.0.join("set");
        let out = Output::dir(&dir, DirKind::Tokens, &[], false).unwrap();
        out.write_dir(|t| {
            super::super::write_atomic(&t.join("a.npy"), b"1")?;
            super::super::write_atomic(&t.join("sub/b.npy"), b"1")
        })
        .unwrap();
        drop(out);
        let text = std::fs::read_to_string(dir.join(MANIFEST)).unwrap();
        assert!(
            text.contains("\"tokens\"") && text.contains("sub/b.npy"),
            "{text}"
        );
        // The second set has no b.npy: none of the first's stays beside it.
        let out = Output::dir(&dir, DirKind::Tokens, &[], false).unwrap();
        out.write_dir(|t| super::super::write_atomic(&t.join("a.npy"), b"2"))
            .unwrap();
        assert_eq!(std::fs::read(dir.join("a.npy")).unwrap(), b"2");
        assert!(!dir.join("sub").exists());
        // A failed fill leaves the old set and no temporary.
        let failed = out.write_dir(|_| Err(Error::InvalidConfig("stop".into())));
        assert!(failed.is_err());
        assert_eq!(std::fs::read(dir.join("a.npy")).unwrap(), b"2");
        drop(out);
        let names: Vec<String> = std::fs::read_dir(&s.0)
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().to_string())
            .collect();
        assert_eq!(names.len(), 2, "{names:?}"); // set and .set.lock
    }

    #[test]
    fn what_unshuffle_did_not_write_is_refused() {
        let s = scratch("foreign");
        let dir = s.0.join("set");
        let out = Output::dir(&dir, DirKind::Samples, &[], false).unwrap();
        out.write_dir(|t| super::super::write_atomic(&t.join("sub/x0.npy"), b"1"))
            .unwrap();
        drop(out);
        // (name, a directory?)
        for (name, is_dir) in [
            ("notes.txt", false),
            (".git", true),
            ("sub/mine.txt", false),
        ] {
            let p = dir.join(name);
            if is_dir {
                std::fs::create_dir(&p).unwrap();
            } else {
                std::fs::write(&p, "mine").unwrap();
            }
            let err = message(Output::dir(&dir, DirKind::Samples, &[], true));
            assert!(err.contains(&format!("`{name}`")), "{err}");
            // --force does not change that.
            assert!(p.exists());
            if p.is_dir() {
                std::fs::remove_dir(&p).unwrap();
            } else {
                std::fs::remove_file(&p).unwrap();
            }
        }
        // Another kind's output needs --force.
        let err = message(Output::dir(&dir, DirKind::Tokens, &[], false));
        assert!(
            err.contains("`samples`") && err.contains("--force"),
            "{err}"
        );
        assert!(Output::dir(&dir, DirKind::Tokens, &[], true).is_ok());
        // A directory without a manifest is not ours, unless empty.
        let plain = s.0.join("plain");
        std::fs::create_dir(&plain).unwrap();
        assert!(Output::dir(&plain, DirKind::Tokens, &[], false).is_ok());
        std::fs::write(plain.join("query.npy"), "x").unwrap();
        let err = message(Output::dir(&plain, DirKind::Tokens, &[], true));
        assert!(
            err.contains("`query.npy`") && err.contains(MANIFEST),
            "{err}"
        );
        // A file is not a directory output, nor a directory a file output.
        let err = message(Output::dir(
            &plain.join("query.npy"),
            DirKind::Tokens,
            &[],
            true,
        ));
        assert!(err.contains("is a file"), "{err}");
        let err = message(Output::file(&plain, &[]));
        assert!(err.contains("is a directory"), "{err}");
    }

    #[test]
    fn inputs_and_special_files_are_refused() {
        let s = scratch("inputs");
        let input = s.0.join("in");
        std::fs::create_dir_all(input.join("e")).unwrap();
        std::fs::write(input.join("e/episode.json"), "{}").unwrap();
        let json = input.join("e/episode.json");
        let err = message(Output::file(&json, &[&json]));
        assert!(err.contains("is one of this command's inputs"), "{err}");
        // The same file by another spelling.
        let other = s.0.join("in/e/../e/./episode.json");
        assert!(message(Output::file(&other, &[&json])).contains("inputs"));
        let err = message(Output::dir(&input, DirKind::EvalDump, &[&json], true));
        assert!(err.contains("holds"), "{err}");
        let err = message(Output::file(&input.join("e/new.png"), &[&input]));
        assert!(err.contains("lies inside"), "{err}");
        // Through a directory that does not exist yet, and `..` after a link.
        let fresh = s.0.join("fresh/../in/e/episode.json");
        assert!(message(Output::file(&fresh, &[&json])).contains("inputs"));
        #[cfg(unix)]
        {
            std::os::unix::fs::symlink(input.join("e"), s.0.join("to-e")).unwrap();
            let via = s.0.join("to-e/../e/episode.json");
            assert!(message(Output::file(&via, &[&json])).contains("inputs"));
        }
        // Beside an input is fine.
        assert!(Output::file(&s.0.join("room.png"), &[&input]).is_ok());
        #[cfg(unix)]
        {
            let link = s.0.join("link");
            std::os::unix::fs::symlink(&json, &link).unwrap();
            let err = message(Output::file(&link, &[]));
            assert!(err.contains("symbolic link"), "{err}");
            assert_eq!(std::fs::read(&json).unwrap(), b"{}");
            let err = message(Output::file(Path::new("/dev/null"), &[]));
            assert!(err.contains("character device"), "{err}");
        }
        // Nothing was made beside the refused paths (the checks come before the lock).
        assert!(!input.join("e/.episode.json.lock").exists());
    }
}
