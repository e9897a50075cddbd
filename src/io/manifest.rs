//! The manifest of a directory output, `.unshuffle-output.json`: the output's kind and every
//! file in it, written last into the output's temporary directory. It is what tells a
//! directory unshuffle wrote from anyone else's, and what may be removed with it.

use serde::{Deserialize, Serialize};
use std::path::{Component, Path, PathBuf};

/// The manifest of a directory output: its kind and its files.
pub const MANIFEST: &str = ".unshuffle-output.json";

/// The kinds of directory output, as their manifests name them.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DirKind {
    /// `gen`: episode directories.
    Episodes,
    /// `perceive`, `merge --out`: a token data set.
    Tokens,
    /// `sample`: the sampler's arrays.
    Samples,
    /// `fit-gmm`: the mixtures' arrays.
    Mixtures,
    /// `eval --dump`: per-episode results and rows.json.
    EvalDump,
}

impl std::fmt::Display for DirKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = serde_json::to_value(self).expect("a kind serialises");
        f.write_str(text.as_str().unwrap_or("?"))
    }
}

#[derive(Serialize, Deserialize)]
pub(crate) struct Manifest {
    pub kind: DirKind,
    /// Every file of the directory but the manifest, relative, `/`-separated, sorted.
    pub files: Vec<String>,
}

/// The files a manifest lists (relative paths), or `None` when it cannot be read.
pub(crate) fn listed_files(manifest: &Path) -> Option<Vec<String>> {
    let text = std::fs::read_to_string(manifest).ok()?;
    let m: Manifest = serde_json::from_str(&text).ok()?;
    // Only plain relative paths: a manifest is a file anyone can edit.
    let plain = |f: &String| {
        Path::new(f)
            .components()
            .all(|c| matches!(c, Component::Normal(_)))
    };
    Some(m.files.into_iter().filter(plain).collect())
}

/// Whether `rel` (plain components) leads from `dir` to a regular file through real
/// directories only: a link on the way would take a removal out of `dir`.
fn plain_file(dir: &Path, rel: &str) -> bool {
    let mut at = dir.to_path_buf();
    let parts: Vec<_> = Path::new(rel).components().collect();
    for (i, c) in parts.iter().enumerate() {
        at.push(c);
        let Ok(m) = std::fs::symlink_metadata(&at) else {
            return false;
        };
        let last = i + 1 == parts.len();
        if (last && !m.is_file()) || (!last && !m.is_dir()) {
            return false;
        }
    }
    true
}

/// Removes a directory output set aside (`.old`): the files its manifest lists, then the
/// directories they leave empty. Whatever else is in it (put there after it was checked)
/// stays, and so does the directory then. Returns whether it is gone.
pub fn remove_listed(dir: &Path) -> bool {
    let manifest = dir.join(MANIFEST);
    let files = listed_files(&manifest).unwrap_or_default();
    let mut dirs = std::collections::BTreeSet::new();
    if !std::fs::symlink_metadata(dir).is_ok_and(|m| m.is_dir()) {
        return false;
    }
    for f in files.iter().filter(|f| plain_file(dir, f)) {
        let p = dir.join(f);
        let _ = std::fs::remove_file(&p);
        dirs.extend(
            p.ancestors()
                .skip(1)
                .take_while(|a| *a != dir)
                .map(PathBuf::from),
        );
    }
    let _ = std::fs::remove_file(&manifest);
    // Deepest first: a parent is never shorter than its child.
    let mut dirs: Vec<PathBuf> = dirs.into_iter().collect();
    dirs.sort_by_key(|d| std::cmp::Reverse(d.as_os_str().len()));
    for d in dirs {
        let _ = std::fs::remove_dir(&d);
    }
    std::fs::remove_dir(dir).is_ok()
}
