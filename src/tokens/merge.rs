//! Token sets of shards put together (`unshuffle merge`): the episodes one after another,
//! padded anew to the largest shard's token counts, so that the shards of one `perceive`
//! (`--shard I/N`) merge into the set the whole run writes, byte for byte.

use super::batch::{BatchMeta, TokenBatch, TokenDataset, PLACEMENT_POINTS};
use super::TOKEN;
use crate::error::{Error, Result};
use crate::io::shard::check_shards;
use std::path::{Path, PathBuf};

/// The token sets in `dirs` (shards of one `perceive`, in any order) as one, in the order of
/// their first episodes' ids (the order of `perceive`'s episodes, listed by name).
pub fn merge_dirs(dirs: &[PathBuf]) -> Result<TokenDataset> {
    let mut parts = dirs
        .iter()
        .map(|d| Ok((d.clone(), TokenDataset::read(d)?)))
        .collect::<Result<Vec<_>>>()?;
    let first = |p: &TokenDataset| {
        p.batch
            .meta
            .as_ref()
            .and_then(|m| m.episodes.first().map(|e| e.id.clone()))
    };
    parts.sort_by_key(|(_, p)| first(p));
    concat(&parts)
}

fn meta_of(dir: &Path, p: &TokenDataset) -> Result<BatchMeta> {
    p.batch.meta.clone().ok_or_else(|| Error::Format {
        path: dir.join("meta.json"),
        msg: "missing: a token data set needs its meta.json".into(),
    })
}

/// `parts` (each with the directory it was read from, for errors) as one set, in order. Their
/// meta must agree (version, position scale, perception settings, condition), no episode id
/// may appear twice, and shards of a run must be all of its shards, once each.
pub fn concat(parts: &[(PathBuf, TokenDataset)]) -> Result<TokenDataset> {
    let Some((first_dir, first)) = parts.first() else {
        return Err(Error::InvalidConfig("no token sets to merge".into()));
    };
    let meta0 = &meta_of(first_dir, first)?;
    let shards = parts
        .iter()
        .map(|(dir, p)| Ok((dir.join("meta.json"), meta_of(dir, p)?.shard)))
        .collect::<Result<Vec<_>>>()?;
    check_shards(&shards)?;
    let mut ids = std::collections::BTreeMap::new();
    for (dir, p) in parts {
        let meta = &meta_of(dir, p)?;
        let bad = |msg: String| Error::Format {
            path: dir.join("meta.json"),
            msg,
        };
        if meta.condition != meta0.condition {
            let show = |c: &Option<String>| c.clone().unwrap_or_else(|| "clean".into());
            return Err(bad(format!(
                "condition {}, but {} is of condition {}: sets of two conditions are trained \
                 on together with train --data A --data B",
                show(&meta.condition),
                first_dir.display(),
                show(&meta0.condition)
            )));
        }
        let same = (meta.version, meta.position_scale, &meta.perception)
            == (meta0.version, meta0.position_scale, &meta0.perception);
        if !same {
            return Err(bad(format!(
                "version, position scale or perception settings differ from {}'s",
                first_dir.display()
            )));
        }
        for m in &meta.episodes {
            if let Some(other) = ids.insert(m.id.clone(), dir.clone()) {
                return Err(bad(format!(
                    "episode {} is also in {}: shards must not overlap",
                    m.id,
                    other.display()
                )));
            }
        }
    }
    // The whole run's set, which records no shard.
    Ok(join(
        parts,
        BatchMeta {
            episodes: Vec::new(),
            shard: None,
            ..meta0.clone()
        },
    ))
}

/// Token sets trained on together (`train --data A --data B`: a mixture of conditions, say),
/// in order, an episode allowed in several. Version and position scale must agree; that the
/// perception settings make alike tokens is the caller's to hold (`Settings::same_tokens`),
/// and the mixture's meta records the first set's settings, no condition and no shard.
pub fn mix(parts: &[(PathBuf, TokenDataset)]) -> Result<TokenDataset> {
    let Some((first_dir, first)) = parts.first() else {
        return Err(Error::InvalidConfig("no token sets to train on".into()));
    };
    let meta0 = &meta_of(first_dir, first)?;
    for (dir, p) in parts {
        let meta = meta_of(dir, p)?;
        if (meta.version, meta.position_scale) != (meta0.version, meta0.position_scale) {
            return Err(Error::Format {
                path: dir.join("meta.json"),
                msg: format!(
                    "tokens version {} at {} m a unit, but {} is version {} at {} m: \
                     perceive them again with one build",
                    meta.version,
                    meta.position_scale,
                    first_dir.display(),
                    meta0.version,
                    meta0.position_scale
                ),
            });
        }
    }
    Ok(join(
        parts,
        BatchMeta {
            episodes: Vec::new(),
            shard: None,
            condition: None,
            ..meta0.clone()
        },
    ))
}

/// `parts` one after another under `meta` (its episodes appended), padded to the largest
/// part's token counts.
fn join(parts: &[(PathBuf, TokenDataset)], meta: BatchMeta) -> TokenDataset {
    let nq = parts
        .iter()
        .map(|(_, p)| p.batch.query_tokens)
        .max()
        .unwrap_or(1);
    let nc = parts
        .iter()
        .map(|(_, p)| p.batch.context_tokens)
        .max()
        .unwrap_or(1);
    let b: usize = parts.iter().map(|(_, p)| p.batch.episodes).sum();
    let with_points = parts.iter().any(|(_, p)| p.batch.points.is_some());
    let per_token = PLACEMENT_POINTS * 3;
    let mut out = TokenDataset {
        batch: TokenBatch {
            episodes: b,
            query_tokens: nq,
            context_tokens: nc,
            query: Vec::with_capacity(b * nq * TOKEN),
            context: Vec::with_capacity(b * nc * TOKEN),
            query_mask: Vec::with_capacity(b * nq),
            context_mask: Vec::with_capacity(b * nc),
            meta: Some(BatchMeta {
                episodes: Vec::with_capacity(b),
                ..meta
            }),
            points: with_points.then(|| Vec::with_capacity(b * (nq + nc) * per_token)),
        },
        target: Vec::with_capacity(b * nq * 10),
        pair: Vec::with_capacity(b * nq),
    };
    for (_, p) in parts {
        let o = &mut out;
        let (pq, pc) = (p.batch.query_tokens, p.batch.context_tokens);
        for e in 0..p.batch.episodes {
            let pad = |v: &mut Vec<f32>, rows: &[f32], n: usize, width: usize| {
                v.extend_from_slice(rows);
                v.resize(v.len() + (n - rows.len() / width) * width, 0.0);
            };
            pad(
                &mut o.batch.query,
                &p.batch.query[e * pq * TOKEN..][..pq * TOKEN],
                nq,
                TOKEN,
            );
            pad(
                &mut o.batch.context,
                &p.batch.context[e * pc * TOKEN..][..pc * TOKEN],
                nc,
                TOKEN,
            );
            let masks = |v: &mut Vec<u8>, rows: &[u8], n: usize| {
                v.extend_from_slice(rows);
                v.resize(v.len() + n - rows.len(), 0);
            };
            masks(
                &mut o.batch.query_mask,
                &p.batch.query_mask[e * pq..][..pq],
                nq,
            );
            masks(
                &mut o.batch.context_mask,
                &p.batch.context_mask[e * pc..][..pc],
                nc,
            );
            pad(&mut o.target, &p.target[e * pq * 10..][..pq * 10], nq, 10);
            o.pair.extend_from_slice(&p.pair[e * pq..][..pq]);
            o.pair.resize(o.pair.len() + nq - pq, -1);
            if let Some(points) = o.batch.points.as_mut() {
                // Query tokens' points, then the context's, each side padded with zeros (a
                // shard without points has zeros for every token).
                let n = (pq + pc) * per_token;
                match &p.batch.points {
                    Some(src) => {
                        let src = &src[e * n..][..n];
                        pad(points, &src[..pq * per_token], nq, per_token);
                        pad(points, &src[pq * per_token..], nc, per_token);
                    }
                    None => points.resize(points.len() + (nq + nc) * per_token, 0.0),
                }
            }
        }
        let episodes = p.batch.meta.as_ref().map_or(&[][..], |m| &m.episodes[..]);
        let meta_out = o.batch.meta.as_mut().expect("set above");
        meta_out.episodes.extend(episodes.iter().cloned());
    }
    out
}
