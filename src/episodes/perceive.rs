//! Perceiving a directory of simulator episodes (what `perceive` writes): each episode's frames
//! from disk or rendered, which changed objects its frames show, and the token data set with
//! its labels, its episodes' fingerprints and its quality against the simulator's truth.

use super::condition::Condition;
use super::labels::label;
use super::quality::Quality;
use super::scene;
use crate::backend::Device;
use crate::error::{Error, Result};
use crate::io::{Shard, ShardOf};
use crate::perception::pipeline::{fit_mixtures, observe, token_set, Perceived, Record, Settings};
use crate::scene::frames::{Stage, StageFrames};
use crate::sim::episode::Episode;
use crate::sim::frames::{episode_fingerprint, stage_frames};
use crate::tokens::TokenDataset;
use std::path::{Path, PathBuf};

/// Everything `perceive` produces for a set of episodes.
pub struct Perception {
    pub episodes: Vec<Episode>,
    pub perceived: Vec<Perceived>,
    /// Per episode and changed object (`Episode::changed`): seen in both stages.
    pub seen: Vec<Vec<bool>>,
    /// Noise components (under the minimum size), both sides, all episodes.
    pub noise_components: usize,
    /// Components recognised as openables' parts, both sides, all episodes.
    pub openable_components: usize,
}

impl Perception {
    pub fn quality(&self) -> Quality {
        Quality::of(
            &self.episodes,
            &self.perceived,
            &self.seen,
            self.noise_components,
            self.openable_components,
        )
    }
}

/// Perceives the episodes in `dirs` (frames from disk or rendered with `depth_noise`) as
/// `condition` observes them (its depth noise and registration already in `s` and
/// `depth_noise`: `Condition::record`), fitting the mixtures of `batch` episodes at a time;
/// `tick` is called after each episode.
pub fn perceive(
    dev: &Device,
    dirs: &[PathBuf],
    s: &Settings,
    depth_noise: f64,
    condition: &Condition,
    batch: usize,
    tick: &mut dyn FnMut(),
) -> Result<Perception> {
    s.validate()?;
    if !(depth_noise.is_finite() && (0.0..=1.0).contains(&depth_noise)) || batch == 0 {
        return Err(Error::InvalidConfig(format!(
            "depth noise {depth_noise} (0 to 1 m) and batch {batch} (at least 1)"
        )));
    }
    let mut out = Perception {
        episodes: Vec::with_capacity(dirs.len()),
        perceived: Vec::with_capacity(dirs.len()),
        seen: Vec::with_capacity(dirs.len()),
        noise_components: 0,
        openable_components: 0,
    };
    // An episode as observed: its frames rendered (or read) under the condition.
    let load = |dir: &PathBuf| -> Result<(Episode, [StageFrames; 2])> {
        let mut e = Episode::read(dir)?;
        condition.observe(dir, &mut e)?;
        let [w, u] = [Stage::Walkthrough, Stage::Unshuffle]
            .map(|stage| stage_frames(dir, &e, stage, depth_noise));
        let (mut w, mut u) = (w?, u?);
        condition.photometric(&e, Stage::Walkthrough, &mut w);
        condition.photometric(&e, Stage::Unshuffle, &mut u);
        Ok((e, [w, u]))
    };
    let mut next = dirs.first().map(load);
    let mut observed = Vec::with_capacity(batch.min(dirs.len()));
    for i in 0..dirs.len() {
        let (e, [w, u]) = next.take().expect("loaded one ahead")?;
        // The next episode's frames are made while this one is perceived: the threads that
        // perception's serial parts leave idle render them.
        let (o, ahead) = rayon::join(
            || observe(dev, &scene(&e), [&w, &u], s),
            || dirs.get(i + 1).map(load),
        );
        next = ahead;
        let o = o?;
        let counts = [&w, &u].map(|f| f.pixel_counts(e.objects.len()));
        let changed: Vec<usize> = e.changed().collect();
        out.seen
            .push(e.seen_in_both(&changed, [&counts[0], &counts[1]]));
        out.noise_components += o.sides.iter().map(|s| s.noise_components).sum::<usize>();
        out.openable_components += o.sides.iter().map(|s| s.openable_components).sum::<usize>();
        observed.push(o);
        out.episodes.push(e);
        tick();
        if observed.len() == batch || i + 1 == dirs.len() {
            out.perceived.extend(fit_mixtures(dev, &observed, &s.em)?);
            observed.clear();
        }
    }
    Ok(out)
}

/// The episodes a `perceive` takes, and which shard of which selection they are.
pub struct Selection {
    pub dirs: Vec<PathBuf>,
    pub shard: Option<ShardOf>,
}

/// The episode directories of `dir` (in name order), the first `limit`, then shard `shard` of
/// those with its record; an empty selection is an error.
pub fn select_episodes(
    dir: &Path,
    limit: Option<usize>,
    shard: Option<Shard>,
) -> Result<Selection> {
    let mut dirs = Episode::list(dir)?;
    dirs.truncate(limit.unwrap_or(usize::MAX));
    let mut record = None;
    if let Some(s) = shard {
        record = Some(ShardOf::new(s, &dirs)?);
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
    Ok(Selection {
        dirs,
        shard: record,
    })
}

/// Perceives the selected episodes with `record`'s settings under `condition` (EM batches of
/// `batch` episodes; `tick` after each episode): the token data set, its meta recording the
/// settings (the condition's depth noise and registration in them), the condition and the
/// shard, and its quality.
pub fn perceive_set(
    dev: &Device,
    selection: &Selection,
    record: &Record,
    condition: &Condition,
    batch: usize,
    tick: &mut dyn FnMut(),
) -> Result<(TokenDataset, Quality)> {
    let dirs = &selection.dirs;
    let record = condition.record(record);
    let p = perceive(
        dev,
        dirs,
        &record.settings,
        record.depth_noise,
        condition,
        batch,
        tick,
    )?;
    let mut set = label(&p.perceived, token_set(&p.perceived, &record));
    if let Some(meta) = set.batch.meta.as_mut() {
        for (m, dir) in meta.episodes.iter_mut().zip(dirs) {
            m.fingerprint = Some(episode_fingerprint(dir)?);
        }
        meta.shard = selection.shard.clone();
        meta.condition = (*condition != Condition::default()).then(|| condition.to_string());
    }
    Ok((set, p.quality()))
}
