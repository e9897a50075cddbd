//! Predictions from what a method says: a pairing of the shuffled side's components with the
//! goal side's (the matching baselines), or the bridge sampler's chains (diffusion); and
//! [`infer`], the library's entry point from perceived tokens to plans, which needs nothing of
//! the simulator.

use super::align::align_pair;
use super::assign::assign_with_stay;
use super::{plan, OpennessAction, PlanParams, Prediction};
use crate::backend::Device;
use crate::bridge::{SampleOutput, SamplerConfig};
use crate::error::{Error, Result};
use crate::model::{sample_batch, Transformer};
use crate::tokens::{gaussian_of, TokenBatch, ANCHOR, FEATURES, STATE, TOKEN};
use serde::{Deserialize, Serialize};

/// Chains within this distance of their mean prediction agree (the confidence of a diffusion
/// prediction is the share that do).
const AGREE_RADIUS: f64 = 0.1;

/// The rows (in the side's `[E*N]` tokens) of episode `e`'s real (unpadded) tokens on one
/// side: 0 the goal side (context), 1 the shuffled side (query).
pub fn real_rows(batch: &TokenBatch, e: usize, side: usize) -> impl Iterator<Item = usize> + '_ {
    let (n, mask) = if side == 0 {
        (batch.context_tokens, &batch.context_mask)
    } else {
        (batch.query_tokens, &batch.query_mask)
    };
    (e * n..(e + 1) * n).filter(move |&r| mask[r] == 1)
}

/// The real tokens of episode `e` on one side (see [`real_rows`]).
pub fn side_tokens(batch: &TokenBatch, e: usize, side: usize) -> Vec<&[f32]> {
    let toks = if side == 0 {
        &batch.context
    } else {
        &batch.query
    };
    real_rows(batch, e, side)
        .map(|r| &toks[r * TOKEN..][..TOKEN])
        .collect()
}

/// A component as its token holds it (SPEC section 5's state and features read back).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Component {
    pub mean: [f64; 3],
    pub covariance: [[f64; 3]; 3],
    /// Mean colour, 0..1.
    pub rgb: [f64; 3],
    pub weight: f64,
    /// Its hard-assigned points (the token's ln count / 10, read back).
    pub points: usize,
}

/// Episode `e`'s real components on one side (0 goal, 1 shuffled), in token order.
pub fn components(batch: &TokenBatch, e: usize, side: usize) -> Vec<Component> {
    let meta = batch.meta.as_ref().expect("perceived tokens carry meta");
    let (centre, s_p) = (meta.episodes[e].centre, meta.position_scale);
    side_tokens(batch, e, side)
        .into_iter()
        .map(|tok| {
            let (mean, covariance) = gaussian_of(&tok[ANCHOR..ANCHOR + STATE], centre, s_p);
            Component {
                mean,
                covariance,
                rgb: std::array::from_fn(|c| tok[FEATURES + c] as f64),
                weight: (tok[ANCHOR + STATE - 1] as f64).exp(),
                points: (10.0 * tok[FEATURES + 3] as f64).exp().round() as usize,
            }
        })
        .collect()
}

fn token_gaussians(batch: &TokenBatch, e: usize, side: usize) -> Vec<([f64; 3], [[f64; 3]; 3])> {
    let meta = batch.meta.as_ref().expect("perceived tokens carry meta");
    let (centre, s_p) = (meta.episodes[e].centre, meta.position_scale);
    side_tokens(batch, e, side)
        .into_iter()
        .map(|tok| gaussian_of(&tok[ANCHOR..ANCHOR + STATE], centre, s_p))
        .collect()
}

/// Predictions from a pairing of queries with contexts (`None`: stay), as the matching
/// baselines make them: confidence 1, placement by alignment where the pair aligns.
pub fn paired(batch: &TokenBatch, e: usize, pairs: &[Option<usize>]) -> Vec<Prediction> {
    let (goal, now) = (token_gaussians(batch, e, 0), token_gaussians(batch, e, 1));
    now.iter()
        .zip(pairs)
        .enumerate()
        .map(|(i, (u, p))| {
            let (to, cov) = p.map_or(*u, |j| goal[j]);
            Prediction {
                from: u.0,
                to,
                to_covariance: cov,
                confidence: 1.0,
                agreement: 1.0,
                align: p.and_then(|j| align_pair(batch, e, i, j)),
            }
        })
        .collect()
}

/// Each prediction's goal taken to the goal side's component nearest its predicted mean, one
/// to one by Kuhn-Munkres on the distance (a stay at the distance to where the component is
/// now), with that partner's covariance and alignment; confidence and agreement kept. This is
/// how a decoder that regresses states (`regress`) gets the pointer decoder's use of what
/// perception found: a regressed mean a few centimetres off is a miss, its nearest partner
/// often a hit.
pub fn nearest_partners(batch: &TokenBatch, preds: &[Vec<Prediction>]) -> Vec<Vec<Prediction>> {
    let dist =
        |a: &[f64; 3], b: &[f64; 3]| (0..3).map(|k| (a[k] - b[k]).powi(2)).sum::<f64>().sqrt();
    preds
        .iter()
        .enumerate()
        .map(|(e, ps)| {
            let (goal, now) = (token_gaussians(batch, e, 0), token_gaussians(batch, e, 1));
            let cost: Vec<f64> = ps
                .iter()
                .flat_map(|p| goal.iter().map(move |g| dist(&p.to, &g.0)))
                .collect();
            let stay: Vec<f64> = ps
                .iter()
                .zip(&now)
                .map(|(p, u)| dist(&p.to, &u.0))
                .collect();
            let pairs = assign_with_stay(&cost, ps.len(), goal.len(), &stay);
            ps.iter()
                .zip(&now)
                .zip(pairs)
                .enumerate()
                .map(|(q, ((p, u), pair))| {
                    let (to, to_covariance) = pair.map_or(*u, |j| goal[j]);
                    Prediction {
                        to,
                        to_covariance,
                        align: pair.and_then(|j| align_pair(batch, e, q, j)),
                        ..*p
                    }
                })
                .collect()
        })
        .collect()
}

/// Every episode's predictions from the sampler's output on `batch`. With the pointer decoder
/// the chain-averaged assignment probabilities of the last step give each move's partner,
/// one to one by Kuhn-Munkres on -ln p (a stay column per query), its confidence (that p)
/// and its agreement (the share of chains whose own argmax it is); with the regress decoder
/// the chains' mean state, confidence and agreement the share of chains that land near it.
pub fn predictions(batch: &TokenBatch, out: &SampleOutput) -> Vec<Vec<Prediction>> {
    let meta = batch.meta.as_ref().expect("perceived tokens carry meta");
    let (nq, nc, c) = (batch.query_tokens, batch.context_tokens, out.chains);
    (0..batch.episodes)
        .map(|e| {
            let (centre, s_p) = (meta.episodes[e].centre, meta.position_scale);
            let (goal, now) = (token_gaussians(batch, e, 0), token_gaussians(batch, e, 1));
            let real: Vec<usize> = (0..nq)
                .filter(|&i| batch.query_mask[e * nq + i] == 1)
                .collect();
            if let Some(p) = &out.assignment {
                // The pointer decoder: the chain-averaged assignment probabilities of the last
                // step give each move's partner, one to one by Kuhn-Munkres on -ln p (a stay
                // column per query), and its confidence.
                let prob = |i: usize, j: usize| p[(e * nq + i) * (nc + 1) + j].max(1e-12) as f64;
                let cost: Vec<f64> = real
                    .iter()
                    .flat_map(|&i| (0..goal.len()).map(move |j| -prob(i, j).ln()))
                    .collect();
                let stay: Vec<f64> = real.iter().map(|&i| -prob(i, nc).ln()).collect();
                let pairs = assign_with_stay(&cost, real.len(), goal.len(), &stay);
                return real
                    .iter()
                    .zip(&now)
                    .zip(pairs)
                    .enumerate()
                    .map(|(q, ((&i, u), pair))| {
                        let (to, cov) = pair.map_or(*u, |j| goal[j]);
                        let chosen = pair.unwrap_or(nc) as u32;
                        let agree = out.choices.as_ref().map_or(0, |ch| {
                            (0..c)
                                .filter(|&k| ch[(e * c + k) * nq + i] == chosen)
                                .count()
                        });
                        Prediction {
                            from: u.0,
                            to,
                            to_covariance: cov,
                            confidence: prob(i, pair.unwrap_or(nc)),
                            agreement: agree as f64 / c as f64,
                            align: pair.and_then(|j| align_pair(batch, e, q, j)),
                        }
                    })
                    .collect();
            }
            // The regress decoder: the chains' mean state, confidence the share of chains
            // that agree with it.
            real.iter()
                .zip(&now)
                .map(|(&i, u)| {
                    let (to, cov) =
                        gaussian_of(&out.mean[(e * nq + i) * STATE..][..STATE], centre, s_p);
                    let agree = (0..c)
                        .filter(|&ch| {
                            let x = &out.x0[((e * c + ch) * nq + i) * STATE..][..3];
                            let d2: f64 = (0..3)
                                .map(|a| (x[a] as f64 * s_p + centre[a] - to[a]).powi(2))
                                .sum();
                            d2.sqrt() <= AGREE_RADIUS
                        })
                        .count();
                    Prediction {
                        from: u.0,
                        to,
                        to_covariance: cov,
                        confidence: agree as f64 / c as f64,
                        agreement: agree as f64 / c as f64,
                        align: None,
                    }
                })
                .collect()
        })
        .collect()
}

/// What to do in one episode: the moves worth making, most confident first (the plan rule
/// of [`PlanParams`]), and the openness actions perception recognised.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct Plan {
    pub moves: Vec<Prediction>,
    pub openness: Vec<OpennessAction>,
}

/// Perceived tokens in, one plan per episode out: the bridge sampler with `model`, the
/// predictions, and the plan rule of `params`. The batch must carry its meta (episode centres
/// and openness actions), as `perceive` writes it.
pub fn infer(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    sampler: SamplerConfig,
    params: &PlanParams,
) -> Result<Vec<Plan>> {
    let meta = batch.meta.as_ref().ok_or_else(|| {
        Error::InvalidConfig("plans need the token set's meta.json (episode centres)".into())
    })?;
    params.validate()?;
    let out = sample_batch(dev, model, batch, sampler, 0, &mut |_| {})?;
    Ok(predictions(batch, &out)
        .iter()
        .zip(&meta.episodes)
        .map(|(p, m)| Plan {
            moves: plan(p, params),
            openness: m.openness.clone(),
        })
        .collect())
}
