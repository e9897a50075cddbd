//! Shards of a run (`--shard I/N`): episodes split by index into N contiguous ranges, shard I
//! (0-based) taking the I-th, so shards' outputs put one after another are the whole run's.

use crate::error::{Error, Result};
use crate::io::fingerprint::Fingerprint;
use std::ops::Range;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

impl Shard {
    /// The episodes of this shard among `n`: `[I n / N, (I + 1) n / N)` (sizes differ by at
    /// most one).
    pub fn range(&self, n: usize) -> Range<usize> {
        // In u128: I n overflows usize for shard counts near usize::MAX.
        let at = |i: usize| (i as u128 * n as u128 / self.count as u128) as usize;
        at(self.index)..at(self.index + 1)
    }
}

impl std::str::FromStr for Shard {
    type Err = Error;

    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::InvalidConfig(format!(
                "shard {s:?}: expected I/N with 0 <= I < N (e.g. 0/4 for the first of four)"
            ))
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if index >= count {
            return Err(bad());
        }
        Ok(Self { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// What an output of `--shard I/N` records of it, so that `merge` can tell a missing, repeated
/// or foreign shard: which shard of how many, and of which episode set (the run's whole
/// selection, before the shard is taken).
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct ShardOf {
    pub index: usize,
    pub count: usize,
    /// [`episode_set`]'s fingerprint of the whole selection.
    pub episode_set: String,
    pub episodes_in_set: usize,
}

impl ShardOf {
    pub fn new(shard: Shard, all: &[PathBuf]) -> Result<Self> {
        Ok(Self {
            index: shard.index,
            count: shard.count,
            episode_set: episode_set(all)?,
            episodes_in_set: all.len(),
        })
    }

    fn shard(&self) -> Shard {
        Shard {
            index: self.index,
            count: self.count,
        }
    }
}

/// The most shards a recorded run may have (a count beyond it is a damaged file).
const MAX_SHARDS: usize = 1 << 20;

/// The fingerprint of a set of episode directories: each one's name and episode.json, in
/// order (the frames are not read: a set of stored frames would be read whole per shard).
pub fn episode_set(dirs: &[PathBuf]) -> Result<String> {
    let mut set = Fingerprint::default();
    for dir in dirs {
        let name = dir.file_name().unwrap_or_default().to_string_lossy();
        set = set.bytes(name.as_bytes()).file(&dir.join("episode.json"))?;
    }
    Ok(set.hex())
}

/// Holds the outputs about to be merged (each with the file that records its shard, for
/// errors) to the shards of one run, each once and none missing: a part recording a shard of
/// another episode set or count, a shard given twice, or one absent is refused by name. Parts
/// without records (whole runs, or outputs made before shards were recorded) merge as before,
/// but not beside recorded shards.
pub fn check_shards(parts: &[(PathBuf, Option<ShardOf>)]) -> Result<()> {
    let Some((first_path, first)) = parts.iter().find_map(|(p, s)| s.as_ref().map(|s| (p, s)))
    else {
        return Ok(());
    };
    let bad = |path: &Path, msg: String| Error::Format {
        path: path.to_path_buf(),
        msg,
    };
    // A count read from a file is held to a bound before anything is sized or counted by it.
    if let Some((path, s)) = parts.iter().find_map(|(p, s)| {
        s.as_ref()
            .filter(|s| s.count == 0 || s.count > MAX_SHARDS)
            .map(|s| (p, s))
    }) {
        return Err(bad(
            path,
            format!("shard count {}: 1 to {MAX_SHARDS}", s.count),
        ));
    }
    let mut seen: Vec<Option<&Path>> = vec![None; first.count];
    for (path, shard) in parts {
        let Some(s) = shard else {
            return Err(bad(
                path,
                format!(
                    "records no shard, while {} is shard {} of a run: merge the shards of one run",
                    first_path.display(),
                    first.shard()
                ),
            ));
        };
        if (s.count, &s.episode_set, s.episodes_in_set)
            != (first.count, &first.episode_set, first.episodes_in_set)
        {
            return Err(bad(
                path,
                format!(
                    "shard {} of {} episodes (set {}), but {} is shard {} of {} episodes (set {}): \
                     shards of another run do not merge",
                    s.shard(),
                    s.episodes_in_set,
                    s.episode_set,
                    first_path.display(),
                    first.shard(),
                    first.episodes_in_set,
                    first.episode_set
                ),
            ));
        }
        if s.index >= s.count {
            return Err(bad(
                path,
                format!("shard {}/{}: index past the count", s.index, s.count),
            ));
        }
        if let Some(other) = seen[s.index].replace(path) {
            return Err(bad(
                path,
                format!(
                    "shard {} is also {}: give each shard once",
                    s.shard(),
                    other.display()
                ),
            ));
        }
    }
    // A shard of no episodes (more shards than episodes) cannot be made, so is not missing.
    let missing: Vec<String> = (0..first.count)
        .map(|index| Shard {
            index,
            count: first.count,
        })
        .filter(|s| seen[s.index].is_none() && !s.range(first.episodes_in_set).is_empty())
        .map(|s| {
            let r = s.range(first.episodes_in_set);
            format!("{s} (episodes {} to {} of the set)", r.start, r.end - 1)
        })
        .collect();
    if !missing.is_empty() {
        return Err(Error::InvalidConfig(format!(
            "shard{} {} of the run of {} missing: merge every shard (or make the missing ones)",
            if missing.len() > 1 { "s" } else { "" },
            missing.join(", "),
            first_path.display()
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_cover_every_episode_once_in_order() {
        for n in [0, 1, 5, 7, 100] {
            for count in 1..=9 {
                let ranges: Vec<_> = (0..count)
                    .map(|index| Shard { index, count }.range(n))
                    .collect();
                assert_eq!(ranges[0].start, 0);
                assert_eq!(ranges[count - 1].end, n);
                for w in ranges.windows(2) {
                    assert_eq!(w[0].end, w[1].start);
                    assert!(w[0].len().abs_diff(w[1].len()) <= 1);
                }
            }
        }
        assert_eq!(
            "2/4".parse::<Shard>().unwrap(),
            Shard { index: 2, count: 4 }
        );
        let huge = Shard {
            index: usize::MAX - 1,
            count: usize::MAX,
        };
        assert_eq!(huge.range(2), 1..2);
        for bad in ["4/4", "1", "a/2", "1/0", "-1/3"] {
            assert!(bad.parse::<Shard>().is_err(), "{bad}");
        }
    }

    #[test]
    fn shards_of_another_set_or_none_at_all_are_told() {
        let of = |index, count, set: &str, n| {
            Some(ShardOf {
                index,
                count,
                episode_set: set.into(),
                episodes_in_set: n,
            })
        };
        let part = |name: &str, s| (PathBuf::from(name), s);
        let err =
            |parts: &[(PathBuf, Option<ShardOf>)]| check_shards(parts).unwrap_err().to_string();
        // The same count and size, another set of episodes.
        let e = err(&[
            part("a", of(0, 2, "aaaa", 4)),
            part("b", of(1, 2, "bbbb", 4)),
        ]);
        assert!(e.starts_with("b:") && e.contains("another run"), "{e}");
        assert!(check_shards(&[
            part("a", of(0, 2, "aaaa", 4)),
            part("b", of(1, 2, "aaaa", 4))
        ])
        .is_ok());
        // Of 2 episodes in 4 shards, shards 0 and 2 are empty and never made: not missing.
        assert!(check_shards(&[part("a", of(1, 4, "s", 2)), part("b", of(3, 4, "s", 2))]).is_ok());
        let e = err(&[part("a", of(1, 4, "s", 2))]);
        assert!(e.contains("3/4 (episodes 1 to 1"), "{e}");
        // Whole runs merge as before.
        assert!(check_shards(&[part("a", None), part("b", None)]).is_ok());
        // A damaged count is refused before anything is sized by it.
        let e = err(&[part("a", of(0, usize::MAX, "s", 2))]);
        assert!(e.contains("shard count"), "{e}");
    }
}
