//! A directory of episodes perceived into a token data set (what `perceive` writes), the
//! episodes chosen by `--limit` and `--shard`.

use super::pipeline::{perceive, tokens, Perceived, Record};
use super::quality::Quality;
use crate::backend::Device;
use crate::error::{Error, Result};
use crate::io::Shard;
use crate::sim::episode::Episode;
use crate::tokens::TokenDataset;
use std::path::{Path, PathBuf};

/// The episode directories of `dir` (in name order), the first `limit`, then shard `shard` of
/// those; an empty selection is an error.
pub fn select_episodes(
    dir: &Path,
    limit: Option<usize>,
    shard: Option<Shard>,
) -> Result<Vec<PathBuf>> {
    let mut dirs = Episode::list(dir)?;
    dirs.truncate(limit.unwrap_or(usize::MAX));
    if let Some(s) = shard {
        dirs = dirs[s.range(dirs.len())].to_vec();
    }
    if dirs.is_empty() {
        return Err(Error::InvalidConfig(format!(
            "no episodes to perceive in {}{}{}",
            dir.display(),
            limit.map_or(String::new(), |n| format!(" (--limit {n})")),
            shard.map_or(String::new(), |s| format!(" (shard {s})")),
        )));
    }
    Ok(dirs)
}

/// Perceives `dirs` with `record`'s settings (EM batches of `batch` episodes; `tick` after
/// each episode): the token data set, its meta recording the settings, and its quality.
pub fn perceive_set(
    dev: &Device,
    dirs: &[PathBuf],
    record: &Record,
    batch: usize,
    tick: &mut dyn FnMut(),
) -> Result<(TokenDataset, Quality)> {
    let p = perceive(dev, dirs, &record.settings, record.depth_noise, batch, tick)?;
    let mut set = token_set(&p.perceived, record);
    if let Some(meta) = set.batch.meta.as_mut() {
        for (m, dir) in meta.episodes.iter_mut().zip(dirs) {
            m.fingerprint = Some(crate::sim::frames::episode_fingerprint(dir)?);
        }
    }
    Ok((set, p.quality()))
}

/// The token data set of `perceived`, its meta recording the perception settings.
pub fn token_set(perceived: &[Perceived], record: &Record) -> TokenDataset {
    let mut set = tokens(perceived);
    if let Some(meta) = set.batch.meta.as_mut() {
        meta.perception = Some(record.to_json());
    }
    set
}
