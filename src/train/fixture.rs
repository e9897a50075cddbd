//! A synthetic token data set for exercising training: random Gaussian-mixture scenes with
//! known pairings and displacements. A test fixture, not the product's training data (that
//! comes from perception on the simulated rooms).

use crate::rng::{key_of, normal, philox4x32_10, uniform01};
use crate::tokens::{
    BatchMeta, EpisodeMeta, TokenBatch, TokenDataset, ANCHOR, FEATURES, POSITION_SCALE, STATE,
    TOKEN,
};

/// `episodes` scenes of 3..=`max_objects` objects each. Every object has a goal-side component
/// (context token) and a shuffled-side one (query token) with the same colour and size; 1 to 5
/// of them are moved to a random place, the rest stay within 1 cm. Queries are shuffled, so a
/// query's partner is found only by its features and its neighbourhood.
pub fn synthetic_dataset(seed: u64, episodes: usize, max_objects: usize) -> TokenDataset {
    let key = key_of(seed);
    let (nq, nc) = (max_objects, max_objects);
    let mut batch = TokenBatch {
        episodes,
        query_tokens: nq,
        context_tokens: nc,
        query: vec![0.0; episodes * nq * TOKEN],
        context: vec![0.0; episodes * nc * TOKEN],
        query_mask: vec![0; episodes * nq],
        context_mask: vec![0; episodes * nc],
        meta: Some(BatchMeta {
            version: 1,
            position_scale: POSITION_SCALE,
            episodes: (0..episodes)
                .map(|e| EpisodeMeta {
                    id: format!("synthetic-{e}"),
                    centre: [0.0; 3],
                    openness: vec![],
                    fingerprint: None,
                })
                .collect(),
            perception: None,
            shard: None,
            condition: None,
        }),
        points: None,
    };
    let mut target = vec![0.0f32; episodes * nq * 10];
    let mut pair = vec![-1i32; episodes * nq];
    for e in 0..episodes {
        let mut draw = {
            let mut i = 0u32;
            move || {
                i += 1;
                uniform01(philox4x32_10([i, e as u32, 0, 5], key)[0])
            }
        };
        let gauss = |i: u32, j: u32| normal([i, e as u32, j, 6], key);
        let k = 3 + (draw() * (max_objects - 2) as f32) as usize % (max_objects - 2);
        let moved = 1 + (draw() * 5.0) as usize % k.min(5);
        // A random permutation of the query slots.
        let mut order: Vec<usize> = (0..k).collect();
        for i in (1..k).rev() {
            order.swap(i, (draw() * (i + 1) as f32) as usize % (i + 1));
        }
        for (j, &qi) in order.iter().enumerate() {
            let mean = [draw() * 2.0 - 1.0, draw() * 0.6 - 0.3, draw() * 2.0 - 1.0];
            let log_l = [
                (0.03 + 0.1 * draw()).ln(),
                (0.03 + 0.1 * draw()).ln(),
                (0.03 + 0.1 * draw()).ln(),
            ];
            let log_pi = (1.0 / k as f32).ln();
            let features = [draw(), draw(), draw(), (50.0 + 400.0 * draw()).ln() / 10.0];
            let state = |m: [f32; 3]| -> [f32; 10] {
                [
                    m[0], m[1], m[2], log_l[0], log_l[1], log_l[2], 0.0, 0.0, 0.0, log_pi,
                ]
            };
            let goal = state(mean);
            let shuffled = if j < moved {
                state([draw() * 2.0 - 1.0, draw() * 0.6 - 0.3, draw() * 2.0 - 1.0])
            } else {
                let jitter = |d: u32| 0.005 * gauss(j as u32, d);
                state([
                    mean[0] + jitter(0),
                    mean[1] + jitter(1),
                    mean[2] + jitter(2),
                ])
            };
            let c = &mut batch.context[(e * nc + j) * TOKEN..][..TOKEN];
            c[..STATE].copy_from_slice(&goal);
            c[ANCHOR..FEATURES].copy_from_slice(&goal);
            c[FEATURES..].copy_from_slice(&features);
            batch.context_mask[e * nc + j] = 1;
            let q = &mut batch.query[(e * nq + qi) * TOKEN..][..TOKEN];
            q[..STATE].copy_from_slice(&shuffled);
            q[ANCHOR..FEATURES].copy_from_slice(&shuffled);
            q[FEATURES..].copy_from_slice(&features);
            batch.query_mask[e * nq + qi] = 1;
            target[(e * nq + qi) * 10..][..10].copy_from_slice(&goal);
            pair[e * nq + qi] = j as i32;
        }
    }
    TokenDataset {
        batch,
        target,
        pair,
    }
}
