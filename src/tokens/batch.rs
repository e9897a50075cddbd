//! Token batches and their files (SPEC.md section 9): a directory with `query.npy [B,Nq,24]` (its x_t
//! slots hold x_T), `context.npy [B,Nc,24]`, `query_mask.npy [B,Nq] u8`,
//! `context_mask.npy [B,Nc] u8` (1 = real token) and optionally `meta.json`.

use super::TOKEN;
use crate::error::{Error, Result};
use crate::io::{npy, DirKind, Output};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// "Set the openness of the openable part at `at` to `openness`" (plan.json's `openness`,
/// SPEC section 9); `at` is where the part was seen, world metres. Perception recognises these
/// beside the tokens; a plan executes them.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OpennessAction {
    pub at: [f64; 3],
    pub openness: f64,
}

/// `meta.json`: what turns token units back into metres.
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct BatchMeta {
    pub version: u32,
    /// s_p, metres per token unit.
    pub position_scale: f64,
    pub episodes: Vec<EpisodeMeta>,
    /// The perception settings the tokens were made with (`perception::pipeline::Record` as
    /// JSON; absent in token sets made before they were recorded).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<serde_json::Value>,
    /// Which shard of which run the set is (`perceive --shard`); absent in a whole run's set
    /// (and in a merged one, which is the whole run's).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<crate::io::ShardOf>,
    /// The condition the episodes were observed under (`perceive --condition`, as `eval`'s
    /// `--condition` writes it); absent when clean.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub condition: Option<String>,
}

impl BatchMeta {
    /// The version known, the scale positive, every centre and openness action finite.
    fn check(&self) -> std::result::Result<(), String> {
        if !(1..=super::TOKENS_VERSION).contains(&self.version) {
            return Err(format!(
                "version {}: this build reads token sets of versions 1 to {}",
                self.version,
                super::TOKENS_VERSION
            ));
        }
        let s = self.position_scale;
        if !(s.is_finite() && s > 0.0 && s <= 1000.0) {
            return Err(format!(
                "position_scale {s}: metres per token unit, more than 0 and at most 1000"
            ));
        }
        let far = |p: &[f64; 3]| !p.iter().all(|v| v.is_finite() && v.abs() <= 1e6);
        for (i, e) in self.episodes.iter().enumerate() {
            if far(&e.centre) {
                return Err(format!(
                    "episodes[{i}] ({}): centre {:?} (finite, within 1e6 m)",
                    e.id, e.centre
                ));
            }
            if let Some(a) = e
                .openness
                .iter()
                .find(|a| far(&a.at) || !(0.0..=1.0).contains(&a.openness))
            {
                return Err(format!(
                    "episodes[{i}] ({}): openness action at {:?} to {} (finite, openness 0 to 1)",
                    e.id, a.at, a.openness
                ));
            }
        }
        Ok(())
    }
}

#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpisodeMeta {
    pub id: String,
    /// The episode centre c, metres.
    pub centre: [f64; 3],
    /// The openness changes perception recognised (plan actions, no tokens).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub openness: Vec<OpennessAction>,
    /// The episode's fingerprint (`sim::frames::episode_fingerprint`: its episode.json and
    /// stored frames), which `eval --tokens` holds against the episode it evaluates (version 3
    /// on).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fingerprint: Option<String>,
}

/// A batch of B episodes' tokens, padded to Nq query and Nc context tokens.
#[derive(Clone, Debug, PartialEq)]
pub struct TokenBatch {
    pub episodes: usize,
    pub query_tokens: usize,
    pub context_tokens: usize,
    /// `[B, Nq, 24]`.
    pub query: Vec<f32>,
    /// `[B, Nc, 24]`.
    pub context: Vec<f32>,
    /// `[B, Nq]`, 1 = real.
    pub query_mask: Vec<u8>,
    /// `[B, Nc]`, 1 = real.
    pub context_mask: Vec<u8>,
    pub meta: Option<BatchMeta>,
    /// `[B, Nq + Nc, PLACEMENT_POINTS, 3]` (query tokens, then context): each component's
    /// points in world metres, evenly subsampled (repeated cyclically when fewer; zeros for
    /// padding), for placement by alignment. `points.npy`, optional.
    pub points: Option<Vec<f32>>,
}

/// Points kept per component for placement.
pub const PLACEMENT_POINTS: usize = 128;

fn format(path: PathBuf, msg: String) -> Error {
    Error::Format { path, msg }
}

fn read_mask(path: &Path, b: usize, n: usize) -> Result<Vec<u8>> {
    let m = npy::read::<u8>(path, 2)?;
    if m.shape != [b, n] {
        return Err(format(
            path.into(),
            format!("shape {:?}, expected [{b}, {n}]", m.shape),
        ));
    }
    if let Some(i) = m.data.iter().position(|&v| v > 1) {
        return Err(format(
            path.into(),
            format!("element {i} is {}, masks hold 0 or 1", m.data[i]),
        ));
    }
    Ok(m.data)
}

impl TokenBatch {
    pub fn read(dir: &Path) -> Result<Self> {
        let q = npy::read_f32(&dir.join("query.npy"), 3)?;
        let c = npy::read_f32(&dir.join("context.npy"), 3)?;
        for (name, a) in [("query.npy", &q), ("context.npy", &c)] {
            if a.shape[2] != TOKEN {
                return Err(format(
                    dir.join(name),
                    format!("shape {:?}: tokens must have {TOKEN} slots", a.shape),
                ));
            }
        }
        let (b, nq, nc) = (q.shape[0], q.shape[1], c.shape[1]);
        if c.shape[0] != b {
            return Err(format(
                dir.join("context.npy"),
                format!("{} episodes, but query.npy has {b}", c.shape[0]),
            ));
        }
        let query_mask = read_mask(&dir.join("query_mask.npy"), b, nq)?;
        let context_mask = read_mask(&dir.join("context_mask.npy"), b, nc)?;
        let meta_path = dir.join("meta.json");
        let meta = if meta_path.exists() {
            let text = std::fs::read_to_string(&meta_path).map_err(Error::io(&meta_path))?;
            let meta: BatchMeta = serde_json::from_str(&text)
                .map_err(|e| format(meta_path.clone(), format!("invalid: {e}")))?;
            meta.check().map_err(|msg| format(meta_path.clone(), msg))?;
            if meta.episodes.len() != b {
                return Err(format(
                    meta_path,
                    format!(
                        "lists {} episodes, the tokens hold {b}",
                        meta.episodes.len()
                    ),
                ));
            }
            Some(meta)
        } else {
            None
        };
        let points_path = dir.join("points.npy");
        let points = if points_path.exists() {
            let p = npy::read_f32(&points_path, 4)?;
            let want = [b, nq + nc, PLACEMENT_POINTS, 3];
            if p.shape != want {
                return Err(format(
                    points_path,
                    format!("shape {:?}, expected {want:?}", p.shape),
                ));
            }
            if let Some(i) = p.data.iter().position(|v| !v.is_finite()) {
                return Err(format(points_path, format!("element {i} is not finite")));
            }
            Some(p.data)
        } else {
            None
        };
        Ok(Self {
            episodes: b,
            query_tokens: nq,
            context_tokens: nc,
            query: q.data,
            context: c.data,
            query_mask,
            context_mask,
            meta,
            points,
        })
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let (b, nq, nc) = (self.episodes, self.query_tokens, self.context_tokens);
        npy::write(&dir.join("query.npy"), &[b, nq, TOKEN], &self.query)?;
        npy::write(&dir.join("context.npy"), &[b, nc, TOKEN], &self.context)?;
        npy::write(&dir.join("query_mask.npy"), &[b, nq], &self.query_mask)?;
        npy::write(&dir.join("context_mask.npy"), &[b, nc], &self.context_mask)?;
        let points = dir.join("points.npy");
        match &self.points {
            Some(p) => npy::write(&points, &[b, nq + nc, PLACEMENT_POINTS, 3], p)?,
            // A stale one of an earlier set would be read back as this set's.
            None if points.exists() => std::fs::remove_file(&points).map_err(Error::io(&points))?,
            None => {}
        }
        if let Some(meta) = &self.meta {
            let text = serde_json::to_string_pretty(meta).expect("meta serialises");
            crate::io::write_atomic(&dir.join("meta.json"), text.as_bytes())?;
        }
        Ok(())
    }

    /// Episodes `range` as a batch of their own.
    pub fn slice(&self, range: std::ops::Range<usize>) -> Self {
        self.select(&range.collect::<Vec<_>>())
    }

    /// The batch without the trailing query and context columns that no episode uses (masked
    /// in all), one of each kept; `None` when nothing is left out. The sampler's work follows
    /// the columns, so a set padded to thousands of tokens would cost that much.
    pub fn trimmed(&self) -> Option<Self> {
        let used = |mask: &[u8], n: usize| {
            let last = mask
                .chunks(n.max(1))
                .filter_map(|m| m.iter().rposition(|&v| v != 0))
                .max();
            last.map_or(1, |i| i + 1).min(n)
        };
        let (nq, nc) = (self.query_tokens, self.context_tokens);
        let (kq, kc) = (used(&self.query_mask, nq), used(&self.context_mask, nc));
        if (kq, kc) == (nq, nc) {
            return None;
        }
        // Each episode's first `keep` of `n` rows of `per` values.
        fn cut<T: Copy>(data: &[T], n: usize, keep: usize, per: usize) -> Vec<T> {
            if n * per == 0 {
                return Vec::new();
            }
            data.chunks(n * per)
                .flat_map(|e| &e[..keep * per])
                .copied()
                .collect()
        }
        let pp = PLACEMENT_POINTS * 3;
        Some(Self {
            episodes: self.episodes,
            query_tokens: kq,
            context_tokens: kc,
            query: cut(&self.query, nq, kq, TOKEN),
            context: cut(&self.context, nc, kc, TOKEN),
            query_mask: cut(&self.query_mask, nq, kq, 1),
            context_mask: cut(&self.context_mask, nc, kc, 1),
            meta: self.meta.clone(),
            points: self.points.as_ref().map(|p| {
                p.chunks((nq + nc) * pp)
                    .flat_map(|e| {
                        let (q, c) = e.split_at(nq * pp);
                        q[..kq * pp].iter().chain(&c[..kc * pp])
                    })
                    .copied()
                    .collect()
            }),
        })
    }

    /// Episodes `picked` (indices, in that order) as a batch of their own.
    pub fn select(&self, picked: &[usize]) -> Self {
        let (nq, nc) = (self.query_tokens, self.context_tokens);
        let rows = |data: &[f32], n: usize| -> Vec<f32> {
            picked
                .iter()
                .flat_map(|&e| &data[e * n * TOKEN..][..n * TOKEN])
                .copied()
                .collect()
        };
        let masks = |data: &[u8], n: usize| -> Vec<u8> {
            picked
                .iter()
                .flat_map(|&e| &data[e * n..][..n])
                .copied()
                .collect()
        };
        Self {
            episodes: picked.len(),
            query_tokens: nq,
            context_tokens: nc,
            query: rows(&self.query, nq),
            context: rows(&self.context, nc),
            query_mask: masks(&self.query_mask, nq),
            context_mask: masks(&self.context_mask, nc),
            // Some of a shard's episodes are no longer that shard.
            meta: self.meta.as_ref().map(|m| BatchMeta {
                episodes: picked.iter().map(|&e| m.episodes[e].clone()).collect(),
                shard: None,
                ..m.clone()
            }),
            points: self.points.as_ref().map(|p| {
                let n = (nq + nc) * PLACEMENT_POINTS * 3;
                picked
                    .iter()
                    .flat_map(|&e| &p[e * n..][..n])
                    .copied()
                    .collect()
            }),
        }
    }

    /// The shuffled-side states x_T `[B, Nq, 10]`: the x_t slots of the query tokens.
    pub fn x_big_t(&self) -> Vec<f32> {
        self.query
            .chunks(TOKEN)
            .flat_map(|t| t[..10].to_vec())
            .collect()
    }

    /// The position scale s_p of `meta.json`, else SPEC's default of 2 m.
    pub fn position_scale(&self) -> f64 {
        self.meta.as_ref().map_or(2.0, |m| m.position_scale)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Trailing columns no episode uses are cut, one kept where all are masked, and a side of
    /// no tokens at all is left as it is.
    #[test]
    fn trimming_cuts_unused_trailing_columns() {
        let batch = |nq: usize, nc: usize, qm: Vec<u8>, cm: Vec<u8>| TokenBatch {
            episodes: 2,
            query_tokens: nq,
            context_tokens: nc,
            query: (0..2 * nq * TOKEN).map(|i| i as f32).collect(),
            context: (0..2 * nc * TOKEN).map(|i| -(i as f32)).collect(),
            query_mask: qm,
            context_mask: cm,
            meta: None,
            points: Some(vec![1.0; 2 * (nq + nc) * PLACEMENT_POINTS * 3]),
        };
        let b = batch(3, 4, vec![1, 0, 0, 1, 1, 0], vec![1, 0, 0, 0, 0, 0, 0, 0]);
        let t = b.trimmed().unwrap();
        assert_eq!((t.query_tokens, t.context_tokens), (2, 1));
        assert_eq!(t.query_mask, [1, 0, 1, 1]);
        assert_eq!(
            &t.query[TOKEN * 2..TOKEN * 3],
            &b.query[TOKEN * 3..TOKEN * 4]
        );
        assert_eq!(t.points.unwrap().len(), 2 * 3 * PLACEMENT_POINTS * 3);
        assert!(batch(3, 1, vec![1, 1, 1, 0, 0, 1], vec![1, 1])
            .trimmed()
            .is_none());
        let none = batch(0, 2, vec![], vec![1, 0, 0, 0]).trimmed().unwrap();
        assert_eq!((none.query_tokens, none.context_tokens), (0, 1));
    }

    #[test]
    fn token_batches_round_trip_and_bad_masks_are_named() {
        let dir = std::env::temp_dir().join(format!("unshuffle-tokens-{}", std::process::id()));
        let batch = TokenBatch {
            episodes: 2,
            query_tokens: 3,
            context_tokens: 4,
            query: (0..2 * 3 * TOKEN).map(|i| i as f32 * 0.01).collect(),
            context: (0..2 * 4 * TOKEN).map(|i| i as f32 * -0.01).collect(),
            query_mask: vec![1, 1, 0, 1, 0, 0],
            context_mask: vec![1, 1, 1, 0, 1, 1, 0, 0],
            meta: Some(BatchMeta {
                version: 1,
                position_scale: 2.0,
                episodes: vec![
                    EpisodeMeta {
                        id: "a".into(),
                        centre: [0.0, 1.0, 2.0],
                        openness: vec![],
                        fingerprint: None,
                    },
                    EpisodeMeta {
                        id: "b".into(),
                        centre: [1.0, 1.0, 1.0],
                        openness: vec![],
                        fingerprint: Some("0123456789abcdef".into()),
                    },
                ],
                perception: None,
                shard: None,
                condition: None,
            }),
            points: Some(
                (0..2 * 7 * PLACEMENT_POINTS * 3)
                    .map(|i| i as f32)
                    .collect(),
            ),
        };
        batch.write(&dir).unwrap();
        assert_eq!(TokenBatch::read(&dir).unwrap(), batch);
        assert_eq!(batch.x_big_t().len(), 2 * 3 * 10);
        // A set without points written over one with them leaves no stale points.npy.
        let bare = TokenBatch {
            points: None,
            ..batch.clone()
        };
        bare.write(&dir).unwrap();
        assert_eq!(TokenBatch::read(&dir).unwrap(), bare);
        // A data set's partners: real context tokens of their episode, or -1 (stay).
        let set = TokenDataset {
            batch: batch.clone(),
            target: vec![0.5; 2 * 3 * 10],
            pair: vec![2, -1, -1, 1, -1, -1],
        };
        let set_dir = dir.with_extension("set");
        set.write(&set_dir).unwrap();
        assert_eq!(TokenDataset::read(&set_dir).unwrap(), set);
        // Episode 1's context token 2 is padding.
        npy::write(
            &set_dir.join("pair.npy"),
            &[2, 3],
            &[2i32, -1, -1, 2, -1, -1],
        )
        .unwrap();
        let err = TokenDataset::read(&set_dir).unwrap_err().to_string();
        assert!(err.contains("pair.npy") && err.contains("padding"), "{err}");
        std::fs::remove_dir_all(&set_dir).unwrap();
        npy::write(&dir.join("query_mask.npy"), &[2, 3], &[1u8, 2, 0, 1, 0, 0]).unwrap();
        let err = TokenBatch::read(&dir).unwrap_err().to_string();
        assert!(
            err.contains("query_mask.npy") && err.contains("0 or 1"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}

/// A token data set (SPEC section 9): a token batch with `meta.json`, plus `target.npy
/// [B,Nq,10]` (the paired x_0 of every query token) and `pair.npy [B,Nq] i32` (index of the
/// partner context token, -1 = itself).
#[derive(Clone, Debug, PartialEq)]
pub struct TokenDataset {
    pub batch: TokenBatch,
    pub target: Vec<f32>,
    pub pair: Vec<i32>,
}

impl TokenDataset {
    pub fn read(dir: &Path) -> Result<Self> {
        let batch = TokenBatch::read(dir)?;
        if batch.meta.is_none() {
            return Err(format(
                dir.join("meta.json"),
                "missing: a token data set needs its meta.json".into(),
            ));
        }
        let (b, nq, nc) = (batch.episodes, batch.query_tokens, batch.context_tokens);
        let target = npy::read_f32(&dir.join("target.npy"), 3)?;
        if target.shape != [b, nq, 10] {
            return Err(format(
                dir.join("target.npy"),
                format!("shape {:?}, expected [{b}, {nq}, 10]", target.shape),
            ));
        }
        let pair = npy::read::<i32>(&dir.join("pair.npy"), 2)?;
        if pair.shape != [b, nq] {
            return Err(format(
                dir.join("pair.npy"),
                format!("shape {:?}, expected [{b}, {nq}]", pair.shape),
            ));
        }
        if let Some(i) = pair.data.iter().position(|&p| p < -1 || p >= nc as i32) {
            return Err(format(
                dir.join("pair.npy"),
                format!("element {i} is {}, outside -1..{nc}", pair.data[i]),
            ));
        }
        // A partner is a real context token of the same episode (the pairing loss reads it).
        let padded = |i: usize| {
            let p = pair.data[i];
            p >= 0 && batch.context_mask[(i / nq.max(1)) * nc + p as usize] == 0
        };
        if let Some(i) = (0..pair.data.len()).find(|&i| padded(i)) {
            return Err(format(
                dir.join("pair.npy"),
                format!(
                    "element {i} names context token {}, which context_mask.npy marks as padding",
                    pair.data[i]
                ),
            ));
        }
        Ok(Self {
            batch,
            target: target.data,
            pair: pair.data,
        })
    }

    /// Writes the set as the directory `dir`, claimed now ([`Output::dir`], no inputs).
    pub fn write(&self, dir: &Path) -> Result<()> {
        self.write_to(&Output::dir(dir, DirKind::Tokens, &[], false)?)
    }

    /// Writes the set as the directory output `out`, whole or not at all.
    pub fn write_to(&self, out: &Output) -> Result<()> {
        let (b, nq) = (self.batch.episodes, self.batch.query_tokens);
        out.write_dir(|tmp| {
            self.batch.write(tmp)?;
            npy::write(&tmp.join("target.npy"), &[b, nq, 10], &self.target)?;
            npy::write(&tmp.join("pair.npy"), &[b, nq], &self.pair)
        })
    }
}
