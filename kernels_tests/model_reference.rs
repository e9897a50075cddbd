//! The f64 composition the model tests hold the transformer to: the ops' references in
//! turn, one scene at a time, with the pair bias and standardised tokens when the config has
//! them; and the tiny configs and random batches they run on.

use crate::common::*;
use rand::{rngs::StdRng, Rng};
use unshuffle::bridge::Schedule;
use unshuffle::model::net::{Linear, Mlp, Norm, PointerHead, LN_EPS, POINTER_RESIDUAL};
use unshuffle::model::pairs::{self, Affine, PairBias, PAIR_FEATURES};
use unshuffle::model::transformer::step_embedding;
use unshuffle::model::weights::Param;
use unshuffle::model::{ModelConfig, Weights};
use unshuffle::ops::{attention, linear, norm};
use unshuffle::tokens::{TokenBatch, TOKEN};
use unshuffle::Activation;

pub fn tiny() -> ModelConfig {
    ModelConfig {
        d: 32,
        layers: 2,
        heads: 4,
        ..ModelConfig::small()
    }
}

/// Random affine standardisations (shifts N(0, 0.5), scales 0.5..2).
pub fn random_affine(rng: &mut StdRng, width: usize) -> Affine {
    Affine {
        shift: normal(rng, width, 0.5),
        scale: (0..width).map(|_| rng.random_range(0.5..2.0)).collect(),
    }
}

/// `config` with standardised tokens and the pair bias (random standardisations), and fresh
/// weights whose pair output layer is random too (it starts at zero, which would test nothing).
pub fn extended_weights(rng: &mut StdRng, config: ModelConfig) -> Weights {
    let config = ModelConfig {
        standardise: Some(random_affine(rng, TOKEN)),
        pair_bias: Some(PairBias {
            features: random_affine(rng, PAIR_FEATURES),
        }),
        ..config
    };
    let mut w = Weights::init(config, rng.random()).unwrap();
    for name in ["pair.2.weight", "pair.2.bias"] {
        let p = w.params.get_mut(name).unwrap();
        p.data = normal(rng, p.data.len(), 0.5);
    }
    w
}

/// A random token batch with ragged real-token counts (at least one real query per episode).
pub fn random_batch(rng: &mut StdRng, episodes: usize, nq: usize, nc: usize) -> TokenBatch {
    let mask = |rng: &mut StdRng, n: usize| -> Vec<u8> {
        let real = rng.random_range(1..=n);
        (0..n).map(|k| (k < real) as u8).collect()
    };
    TokenBatch {
        episodes,
        query_tokens: nq,
        context_tokens: nc,
        query: normal(rng, episodes * nq * TOKEN, 0.5),
        context: normal(rng, episodes * nc * TOKEN, 0.5),
        query_mask: (0..episodes).flat_map(|_| mask(rng, nq)).collect(),
        context_mask: (0..episodes).flat_map(|_| mask(rng, nc)).collect(),
        meta: None,
        points: None,
    }
}

/// The whole forward pass from the ops' f64 references (rounded to f32 between ops, as the
/// backends store them), one scene at a time (the x_t slots
/// of the query tokens as in the batch, chains = 1).
pub fn reference_forward(w: &Weights, b: &TokenBatch, t: usize) -> Vec<f64> {
    reference_forward_with_probs(w, b, t).0
}

/// `reference_forward` and, with the pointer decoder, every query's assignment probabilities
/// `[E, Nq, Nc + 1]` (the last column: stay).
pub fn reference_forward_with_probs(w: &Weights, b: &TokenBatch, t: usize) -> (Vec<f64>, Vec<f64>) {
    let mut probs = Vec::new();
    let c = &w.config;
    let net = w.net();
    let (d, nq, nc) = (c.d, b.query_tokens, b.context_tokens);
    let n = nq + nc;
    let f32s = |v: &[f64]| v.iter().map(|&x| x as f32).collect::<Vec<f32>>();
    let lin = |x: &[f64], l: &Linear<&Param>, rows: usize, act| {
        let (out, inp) = (l.weight.shape[0], l.weight.shape[1]);
        linear::reference(
            &f32s(x),
            &l.weight.data,
            Some(&l.bias.data),
            [rows, out, inp],
            act,
        )
    };
    let norm = |x: &[f64], l: &Norm<&Param>| {
        // The backends' epsilon is the f32 nearest 1e-5 (PyTorch keeps 1e-5 in f64; the
        // difference, 2.5e-13, is far below the tolerance).
        norm::reference(&f32s(x), &l.weight.data, &l.bias.data, d, LN_EPS as f64)
    };
    let mlp = |x: &[f64], m: &Mlp<&Param>, rows: usize| {
        let h = lin(x, &m.hidden, rows, Activation::Gelu);
        lin(&h, &m.out, rows, Activation::None)
    };
    let steps = step_embedding(c.schedule.timesteps, d);
    let types = &net.types.data;
    let mut out = Vec::new();
    for e in 0..b.episodes {
        let tokens: Vec<f64> = b.query[e * nq * TOKEN..][..nq * TOKEN]
            .iter()
            .chain(&b.context[e * nc * TOKEN..][..nc * TOKEN])
            .map(|&v| v as f64)
            .collect();
        let mask: Vec<u32> = b.query_mask[e * nq..][..nq]
            .iter()
            .chain(&b.context_mask[e * nc..][..nc])
            .map(|&m| m as u32)
            .collect();
        // Standardised tokens (the backends fold this into the encoder's first layer).
        let tokens: Vec<f64> = match &c.standardise {
            None => tokens,
            Some(a) => tokens
                .iter()
                .enumerate()
                .map(|(k, &v)| (v - a.shift[k % TOKEN] as f64) * a.scale[k % TOKEN] as f64)
                .collect(),
        };
        // The pair MLP's outputs [Nq * (Nc + 1), L h + 1] in f64.
        let pair = net.pair.as_ref().map(|m| {
            let mut f = pairs::comparisons(
                &b.query[e * nq * TOKEN..][..nq * TOKEN],
                &b.context[e * nc * TOKEN..][..nc * TOKEN],
                [1, nq, nc],
                (
                    &b.query_mask[e * nq..][..nq],
                    &b.context_mask[e * nc..][..nc],
                ),
                c.position_scale,
            );
            c.pair_bias.as_ref().unwrap().features.apply(&mut f);
            let f: Vec<f64> = f.iter().map(|&v| v as f64).collect();
            mlp(&f, m, nq * (nc + 1))
        });
        let outs = c.layers * c.heads + 1;
        let mut x = mlp(&tokens, &net.encoder, n);
        for k in 0..n {
            for j in 0..d {
                x[k * d + j] += types[(k >= nq) as usize * d + j] as f64 + steps[t * d + j] as f64;
            }
        }
        for (l, layer) in net.layers.iter().enumerate() {
            // Head h's bias of query i and context j, both ways round; 0 elsewhere.
            let bias = pair.as_ref().map(|raw| {
                let mut bias = vec![0.0f32; c.heads * n * n];
                for h in 0..c.heads {
                    for i in 0..nq {
                        for j in 0..nc {
                            let v = raw[(i * (nc + 1) + j) * outs + l * c.heads + h] as f32;
                            bias[(h * n + i) * n + nq + j] = v;
                            bias[(h * n + nq + j) * n + i] = v;
                        }
                    }
                }
                bias
            });
            let a = norm(&x, &layer.norm1);
            let qkv = lin(&a, &layer.in_proj, n, Activation::None);
            let dims = attention::Dims {
                batch: 1,
                tokens: n,
                d,
                heads: c.heads,
            };
            let att = attention::reference(&f32s(&qkv), &mask, dims, bias.as_deref());
            let o = lin(&att, &layer.out_proj, n, Activation::None);
            x.iter_mut().zip(&o).for_each(|(x, o)| *x += o);
            let a = norm(&x, &layer.norm2);
            let f = lin(&a, &layer.linear1, n, Activation::Gelu);
            let f = lin(&f, &layer.linear2, n, Activation::None);
            x.iter_mut().zip(&f).for_each(|(x, f)| *x += f);
        }
        let x = norm(&x, &net.final_norm);
        let y = mlp(&x[..nq * d], &net.decoder, nq);
        let y = match &net.pointer {
            None => y,
            Some(head) => {
                let bias: Option<Vec<f64>> = pair
                    .as_ref()
                    .map(|raw| raw.chunks(outs).map(|r| r[outs - 1]).collect());
                let decoded = (&x[..], &y[..], bias.as_deref());
                pointer_reference(w, head, b, e, decoded, t, &mask, &mut probs)
            }
        };
        for k in 0..nq {
            let real = b.query_mask[e * nq + k] != 0;
            out.extend(
                y[k * 10..][..10]
                    .iter()
                    .map(|&v| if real { v } else { 0.0 }),
            );
        }
    }
    (out, probs)
}

/// The model's output `[E, 1, Nq, 10]` with x_t = x_T, and its assignment probabilities.
/// The pointer decoder of SPEC section 6 in f64 for one episode, x_t = x_T (the query tokens'
/// first 10 slots), all token slots kept.
#[allow(clippy::too_many_arguments)] // the decoder's inputs, as the model has them
fn pointer_reference(
    w: &Weights,
    head: &PointerHead<&Param>,
    b: &TokenBatch,
    e: usize,
    (h, dec, bias): (&[f64], &[f64], Option<&[f64]>),
    t: usize,
    mask: &[u32],
    probs: &mut Vec<f64>,
) -> Vec<f64> {
    let c = &w.config;
    let (d, nq, nc) = (c.d, b.query_tokens, b.context_tokens);
    let dense = |x: &[f64], l: &Linear<&Param>, out: usize| -> Vec<f64> {
        (0..out)
            .map(|o| {
                l.bias.data[o] as f64
                    + (0..d)
                        .map(|k| l.weight.data[o * d + k] as f64 * x[k])
                        .sum::<f64>()
            })
            .collect()
    };
    let schedule = Schedule::new(c.schedule).unwrap();
    let [alpha, beta, gamma] = c.objective.output_coefficients(&schedule, t);
    let token = |k: usize| -> &[f32] {
        if k < nq {
            &b.query[(e * nq + k) * TOKEN..][..TOKEN]
        } else {
            &b.context[(e * nc + k - nq) * TOKEN..][..TOKEN]
        }
    };
    let mut out = vec![0.0; nq * 10];
    for i in 0..nq {
        let hq = &h[i * d..][..d];
        let q = dense(hq, &head.query, d);
        let pb = |j: usize| bias.map_or(0.0, |v| v[i * (nc + 1) + j]);
        let stay = dense(hq, &head.stay, 1)[0] + pb(nc);
        let mut scores: Vec<Option<f64>> = (0..nc)
            .map(|j| {
                (mask[nq + j] != 0).then(|| {
                    let k = dense(&h[(nq + j) * d..][..d], &head.key, d);
                    q.iter().zip(&k).map(|(a, b)| a * b).sum::<f64>() / (d as f64).sqrt() + pb(j)
                })
            })
            .collect();
        scores.push(Some(stay));
        let max = scores
            .iter()
            .flatten()
            .cloned()
            .fold(f64::NEG_INFINITY, f64::max);
        let ex: Vec<f64> = scores
            .iter()
            .map(|s| s.map_or(0.0, |v| (v - max).exp()))
            .collect();
        let total: f64 = ex.iter().sum();
        probs.extend(ex.iter().map(|v| v / total));
        for s in 0..10 {
            let mut x0 = ex[nc] / total * token(i)[10 + s] as f64
                + POINTER_RESIDUAL as f64 * dec[i * 10 + s];
            for j in 0..nc {
                x0 += ex[j] / total * token(nq + j)[10 + s] as f64;
            }
            let xt = token(i)[s] as f64;
            out[i * 10 + s] = alpha * xt + beta * xt + gamma * x0;
        }
    }
    out
}
