//! Training batches: episodes drawn at their steps, their tokens augmented, each query's state
//! drawn from its bridge, and the objective's targets (Algorithm 1's inner loop). Every draw
//! is Philox keyed by (seed, step).

use super::backprop::TrainBatch;
use super::config::TrainConfig;
use crate::backend::Device;
use crate::bridge::objective::q_sample;
use crate::bridge::{Schedule, STATE};
use crate::error::Result;
use crate::model::{pairs, ModelConfig, Weights};
use crate::rng::{key_of, normal, philox4x32_10};
use crate::tokens::{anchors, assemble, TokenDataset, ANCHOR, FEATURES, TOKEN};

pub(super) fn draw(key: [u32; 2], counter: [u32; 4]) -> u32 {
    philox4x32_10(counter, key)[0]
}

/// What a batch draws beyond its bridges, and the pairing loss's weight.
#[derive(Clone, Copy, Debug)]
pub(super) struct Draws {
    /// `TrainConfig::augment_sigma`, `augment_slots`, `wrong_share`.
    pub sigma: f64,
    pub slots: f64,
    pub wrong: f64,
    pub pairing: f64,
}

impl Draws {
    /// A training step's.
    pub fn of(cfg: &TrainConfig) -> Self {
        Self {
            sigma: cfg.augment_sigma,
            slots: cfg.augment_slots,
            wrong: cfg.wrong_share,
            pairing: cfg.pairing,
        }
    }

    /// Validation's and benchmarks': the tokens as they are, every bridge toward its partner.
    pub fn fixed(cfg: &TrainConfig) -> Self {
        Self {
            sigma: 0.0,
            slots: 0.0,
            wrong: 0.0,
            pairing: cfg.pairing,
        }
    }
}

/// Standard deviations of the slot augmentation at `augment_slots` 1, by token slot: the
/// log-Cholesky diagonal (each axis's extent; the row's off-diagonal entries scale with it)
/// 0.05, ln pi 0.1, each colour channel 0.02, ln count / 10 0.01 (10% of the count).
fn slot_sigma(slot: usize) -> f32 {
    match slot {
        3..=5 => 0.05,
        9 => 0.1,
        20..=22 => 0.02,
        23 => 0.01,
        _ => 0.0,
    }
}

/// Augments one token in place: its mean jittered by `sigma` (slots 0..3 of the state and of
/// the anchor), with `slots` > 0 each axis's extent, its weight, colour and count too. The
/// draws are keyed by (token `i`, slot, side `which`, `stream`).
fn augment(tok: &mut [f32], (i, which): (u32, u32), d: Draws, key: [u32; 2], stream: u32) {
    let z = |slot: usize| normal([i, slot as u32, which, 20 + stream], key);
    if d.sigma > 0.0 {
        for s in 0..3 {
            let v = d.sigma as f32 * z(s);
            tok[s] += v;
            tok[ANCHOR + s] += v;
        }
    }
    if d.slots > 0.0 {
        let k = d.slots as f32;
        // Scaling axis r by e^{z_r} scales row r of the Cholesky factor: its log diagonal
        // (slots 3..5) moves by z_r, its off-diagonal entries (L10 in 6; L20, L21 in 7, 8) by
        // the factor.
        let axis: [f32; 3] = std::array::from_fn(|r| k * slot_sigma(3 + r) * z(3 + r));
        for base in [0, ANCHOR] {
            for r in 0..3 {
                tok[base + 3 + r] += axis[r];
            }
            tok[base + 6] *= axis[1].exp();
            tok[base + 7] *= axis[2].exp();
            tok[base + 8] *= axis[2].exp();
            tok[base + 9] += k * slot_sigma(9) * z(9);
        }
        for (s, v) in tok.iter_mut().enumerate().skip(FEATURES) {
            *v += k * slot_sigma(s) * z(s);
        }
    }
}

/// One batch: episodes `episodes` at steps `ts`, noise and augmentation from `stream` (the
/// training step, or a fixed value for validation).
#[allow(clippy::too_many_arguments)] // the batch's inputs and its random stream
pub(super) fn batch(
    w: &Weights,
    schedule: &Schedule,
    data: &TokenDataset,
    episodes: &[usize],
    ts: &[usize],
    key: [u32; 2],
    stream: u32,
    draws: Draws,
) -> (TrainBatch, f64) {
    let b = &data.batch;
    let (nq, nc) = (b.query_tokens, b.context_tokens);
    let take = |v: &[f32], per: usize| -> Vec<f32> {
        episodes
            .iter()
            .flat_map(|&e| v[e * per..][..per].to_vec())
            .collect()
    };
    let mut query = take(&b.query, nq * TOKEN);
    let mut context = take(&b.context, nc * TOKEN);
    let x0 = take(&data.target, nq * STATE);
    for (which, tokens) in [(0u32, &mut query), (1, &mut context)] {
        for (i, tok) in tokens.chunks_mut(TOKEN).enumerate() {
            augment(tok, (i as u32, which), draws, key, stream);
        }
    }
    let partner: Vec<i32> = episodes
        .iter()
        .flat_map(|&e| data.pair[e * nq..][..nq].to_vec())
        .collect();
    // With the slots augmented the bridge ends at the partner as augmented (x_0 is the
    // partner's state: the context token's, or its own x_T for staying), so a copy of the
    // partner's anchor is still the exact answer. (The means' jitter alone keeps the stored x_0,
    // as it always has.)
    let x0 = if draws.slots > 0.0 {
        (0..x0.len() / STATE)
            .flat_map(|r| {
                let (s, own) = (r / nq, &query[r * TOKEN..][..STATE]);
                match usize::try_from(partner[r]) {
                    Ok(j) if j < nc => context[(s * nc + j) * TOKEN..][..STATE].to_vec(),
                    _ => own.to_vec(),
                }
            })
            .collect()
    } else {
        x0
    };
    let x_big_t: Vec<f32> = query
        .chunks(TOKEN)
        .flat_map(|t| t[..STATE].to_vec())
        .collect();
    let mut x_t = Vec::with_capacity(x_big_t.len());
    let mut target = Vec::with_capacity(x_big_t.len());
    for (s, &t) in ts.iter().enumerate() {
        let range = s * nq * STATE..(s + 1) * nq * STATE;
        let mut eps: Vec<f32> = range
            .clone()
            .map(|i| normal([i as u32, stream, 7, 0], key))
            .collect();
        if draws.wrong > 0.0 && 2 * t >= schedule.timesteps() {
            let real = |e: usize, j: usize| b.context_mask[episodes[e] * nc + j] != 0;
            for i in 0..nq {
                let r = s * nq + i;
                let u = draw(key, [r as u32, stream, 11, 5]) as f64 / 4294967296.0;
                if b.query_mask[episodes[s] * nq + i] == 0 || u >= draws.wrong {
                    continue;
                }
                // A wrong end: a real context token that is not the partner, or staying.
                let mut ends: Vec<Option<usize>> =
                    (0..nc).filter(|&j| real(s, j)).map(Some).collect();
                ends.push(None);
                let own = usize::try_from(partner[r]).ok();
                ends.retain(|&j| j != own);
                let Some(&end) =
                    ends.get(draw(key, [r as u32, stream, 12, 5]) as usize % ends.len().max(1))
                else {
                    continue;
                };
                let wrong = match end {
                    Some(j) => &context[(s * nc + j) * TOKEN..][..STATE],
                    None => &x_big_t[r * STATE..][..STATE],
                };
                let shift = ((1.0 - schedule.m(t)) / schedule.var(t).sqrt()) as f32;
                let e = &mut eps[i * STATE..][..STATE];
                for (k, v) in e.iter_mut().enumerate() {
                    *v += shift * (wrong[k] - x0[r * STATE + k]);
                }
            }
        }
        x_t.extend(q_sample(
            schedule,
            t,
            &x0[range.clone()],
            &x_big_t[range.clone()],
            &eps,
        ));
        target.extend(w.config.objective.target(
            schedule,
            t,
            &x0[range.clone()],
            &x_big_t[range],
            &eps,
        ));
    }
    let mask: Vec<u32> = episodes
        .iter()
        .flat_map(|&e| {
            b.query_mask[e * nq..][..nq]
                .iter()
                .chain(&b.context_mask[e * nc..][..nc])
                .map(|&m| m as u32)
                .collect::<Vec<_>>()
        })
        .collect();
    // The loss of predicting zero on the same tokens.
    let (mut zero, mut count) = (0.0f64, 0usize);
    for (r, chunk) in target.chunks(STATE).enumerate() {
        if mask[(r / nq) * (nq + nc) + r % nq] != 0 {
            zero += chunk.iter().map(|&v| (v as f64).powi(2)).sum::<f64>();
            count += STATE;
        }
    }
    let tokens = assemble_on_host(&w.config, &x_t, &query, &context, [episodes.len(), nq, nc]);
    let anchors = anchors(
        &w.config.token_mask,
        &query,
        &context,
        [episodes.len(), nq, nc],
    );
    // The pair bias's comparison vectors, of the tokens as augmented.
    let pairs = match &w.config.pair_bias {
        None => Vec::new(),
        Some(_) => {
            let take_mask = |m: &[u8], per: usize| -> Vec<u8> {
                episodes
                    .iter()
                    .flat_map(|&e| m[e * per..][..per].to_vec())
                    .collect()
            };
            let s_p = b
                .meta
                .as_ref()
                .map_or(w.config.position_scale, |m| m.position_scale);
            pairs::comparisons(
                &query,
                &context,
                [episodes.len(), nq, nc],
                (
                    &take_mask(&b.query_mask, nq),
                    &take_mask(&b.context_mask, nc),
                ),
                s_p,
            )
        }
    };
    let tb = TrainBatch {
        scenes: episodes.len(),
        queries: nq,
        contexts: nc,
        tokens,
        mask,
        t: ts.to_vec(),
        target,
        x_t,
        anchors,
        partner,
        pairing: draws.pairing as f32,
        pairs,
    };
    (tb, zero / count.max(1) as f64)
}

/// The transformer's input tokens `[B, Nq + Nc, 24]` (x_t in the query tokens' first slots,
/// the token mask applied): the assembly kernel on the native backend.
pub fn assemble_on_host(
    config: &ModelConfig,
    x_t: &[f32],
    query: &[f32],
    context: &[f32],
    [b, nq, nc]: [usize; 3],
) -> Vec<f32> {
    let dev = Device::cpu();
    let up = |v: &[f32], shape: &[usize]| dev.upload(v, shape).expect("batch shapes");
    let tokens = assemble(
        &dev,
        &up(x_t, &[b, 1, nq, STATE]),
        &up(query, &[b, nq, TOKEN]),
        &up(context, &[b, nc, TOKEN]),
        config.slot_bits(),
    )
    .expect("batch shapes");
    dev.to_vec(&tokens).expect("host tensor")
}

/// The key and the fixed steps of validation-style batches: episode e is always drawn at the
/// same t, with the same noise, whatever the training step.
pub(super) fn fixed_draws(
    cfg: &TrainConfig,
    schedule: &Schedule,
    episodes: &[usize],
) -> ([u32; 2], Vec<usize>) {
    let key = key_of(cfg.seed ^ 0x005e_ed0f_7a11);
    let ts = episodes
        .iter()
        .map(|&e| draw(key, [e as u32, 0, 0, 9]) as usize % schedule.timesteps())
        .collect();
    (key, ts)
}

/// The first `cfg.batch` episodes at fixed steps and noise, without augmentation, as one
/// training batch (benchmarks).
pub fn fixed_batch(w: &Weights, data: &TokenDataset, cfg: &TrainConfig) -> Result<TrainBatch> {
    let schedule = Schedule::new(w.config.schedule)?;
    let episodes: Vec<usize> = (0..cfg.batch.min(data.batch.episodes)).collect();
    let (key, ts) = fixed_draws(cfg, &schedule, &episodes);
    Ok(batch(
        w,
        &schedule,
        data,
        &episodes,
        &ts,
        key,
        0,
        Draws::fixed(cfg),
    )
    .0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Decoder, ModelConfig};
    use crate::train::fixture::synthetic_dataset;

    fn setup() -> (Weights, Schedule, TokenDataset) {
        let config = ModelConfig {
            decoder: Decoder::Pointer,
            ..ModelConfig::small()
        };
        let w = Weights::init(config, 3).unwrap();
        let schedule = Schedule::new(w.config.schedule).unwrap();
        (w, schedule, synthetic_dataset(5, 12, 6))
    }

    /// With every query drawn toward a wrong end at the upper half of the steps, each real
    /// query's x_t lies on the bridge from a wrong end (another real context token or itself,
    /// never its partner) with the batch's noise, and its target is still its partner's
    /// (grad objective: x_t - x0). Below half the steps every bridge goes to the partner.
    #[test]
    fn wrong_end_bridges_keep_the_partner_as_target() {
        let (w, schedule, data) = setup();
        let (nq, nc) = (data.batch.query_tokens, data.batch.context_tokens);
        let episodes: Vec<usize> = (0..12).collect();
        let cfg = TrainConfig {
            wrong_share: 1.0,
            ..TrainConfig::default()
        };
        let key = key_of(9);
        for (t, wrong) in [(800, true), (300, false)] {
            let ts = vec![t; 12];
            let draws = Draws {
                sigma: 0.0,
                ..Draws::of(&cfg)
            };
            let (b, _) = batch(&w, &schedule, &data, &episodes, &ts, key, 4, draws);
            let (m, s) = (schedule.m(t) as f32, schedule.var(t).sqrt() as f32);
            let mut moved = 0;
            for r in 0..12 * nq {
                let (e, i) = (r / nq, r % nq);
                if data.batch.query_mask[e * nq + i] == 0 {
                    continue;
                }
                let xt = &b.x_t[r * STATE..][..STATE];
                let x0 = &data.target[r * STATE..][..STATE];
                let x_big = &data.batch.query[r * TOKEN..][..STATE];
                let eps: Vec<f32> = (0..STATE)
                    .map(|k| normal([((e * nq * STATE) + i * STATE + k) as u32, 4, 7, 0], key))
                    .collect();
                let on_bridge = |end: &[f32]| {
                    (0..STATE).all(|k| {
                        let want = (1.0 - m) * end[k] + m * x_big[k] + s * eps[k];
                        (xt[k] - want).abs() < 1e-4
                    })
                };
                for k in 0..STATE {
                    let target = b.target[r * STATE + k];
                    assert!((target - (xt[k] - x0[k])).abs() < 1e-4, "row {r}: target");
                }
                if !wrong {
                    assert!(on_bridge(x0), "row {r}: t = {t} goes to its partner");
                    continue;
                }
                let partner = data.pair[e * nq + i];
                let ends: Vec<(i32, &[f32])> = (0..nc)
                    .filter(|&j| data.batch.context_mask[e * nc + j] != 0)
                    .map(|j| {
                        (
                            j as i32,
                            &data.batch.context[(e * nc + j) * TOKEN..][..STATE],
                        )
                    })
                    .chain([(-1, x_big)])
                    .collect();
                let hit: Vec<i32> = ends
                    .iter()
                    .filter(|(_, a)| on_bridge(a))
                    .map(|e| e.0)
                    .collect();
                assert!(!hit.is_empty(), "row {r}: x_t on no end's bridge");
                assert!(
                    hit.iter().any(|&j| j != partner),
                    "row {r}: went to its partner {partner}"
                );
                moved += 1;
            }
            assert_eq!(moved > 0, wrong);
        }
    }

    /// Slot augmentation moves each token's extents, weight, colour and count, the state and
    /// anchor copies alike, and leaves the means to `sigma` (0 here); the bridges end at the
    /// partners as augmented.
    #[test]
    fn slot_augmentation_moves_every_slot_but_the_means() {
        let (w, schedule, data) = setup();
        let episodes: Vec<usize> = (0..12).collect();
        let ts = vec![500; 12];
        let key = key_of(1);
        let plain = Draws {
            sigma: 0.0,
            slots: 0.0,
            wrong: 0.0,
            pairing: 0.0,
        };
        let run = |d: Draws| batch(&w, &schedule, &data, &episodes, &ts, key, 2, d).0;
        let (a, b) = (
            run(plain),
            run(Draws {
                slots: 1.0,
                ..plain
            }),
        );
        let nq = data.batch.query_tokens;
        let n = nq + data.batch.context_tokens;
        let (mut changed, mut nonzero) = ([false; TOKEN], [false; TOKEN]);
        for (k, (ta, tb)) in a
            .anchors
            .chunks(TOKEN)
            .zip(b.anchors.chunks(TOKEN))
            .enumerate()
        {
            if a.mask[k] == 0 {
                continue;
            }
            for s in 0..TOKEN {
                changed[s] |= ta[s] != tb[s];
                nonzero[s] |= ta[s] != 0.0;
            }
            assert_eq!(&ta[..3], &tb[..3], "token {k}: a mean moved");
            assert_eq!(&ta[ANCHOR..ANCHOR + 3], &tb[ANCHOR..ANCHOR + 3]);
            if k % n < nq {
                // A query's x_T slots are its own state: moved with its anchor.
                assert_eq!(&tb[3..STATE], &tb[ANCHOR + 3..ANCHOR + STATE], "token {k}");
            }
        }
        // (Off-diagonal entries that are 0, as the fixture's, stay 0: they scale.)
        for s in (3..STATE).chain(ANCHOR + 3..TOKEN).filter(|&s| nonzero[s]) {
            assert!(changed[s], "slot {s} never augmented");
        }
        assert!(changed[3] && changed[ANCHOR + 9] && changed[FEATURES + 3]);
        // The bridge ends at the partner as augmented (grad objective: target = x_t - x_0).
        for r in 0..12 * nq {
            let (s, i) = (r / nq, r % nq);
            if b.mask[s * n + i] == 0 {
                continue;
            }
            let end = match usize::try_from(data.pair[s * nq + i]) {
                Ok(j) => &b.anchors[(s * n + nq + j) * TOKEN + ANCHOR..][..STATE],
                Err(_) => &b.anchors[(s * n + i) * TOKEN + ANCHOR..][..STATE],
            };
            for (k, e) in end.iter().enumerate() {
                let want = b.x_t[r * STATE + k] - e;
                assert!(
                    (b.target[r * STATE + k] - want).abs() < 1e-4,
                    "row {r} slot {k}"
                );
            }
        }
    }
}
