//! What the denoiser is given beyond SPEC section 6's tokens (issue 32): the token slots
//! standardised, and for every query i and context j a comparison vector that a small MLP maps
//! to an additive bias per layer and head on the attention logits between i and j and to a
//! bias on the pointer score s_ij. The bias is a function of the tokens alone: it is computed
//! once per batch on the host and shared by every chain and step.

pub use super::config::{Affine, PairBias, MIN_STD, PAIR_FEATURES, PAIR_HIDDEN};
use super::net::Mlp;
use super::weights::Param;
use crate::backend::Device;
use crate::ops::elementwise::gelu_vec;
use crate::ops::Activation;
use crate::tokens::{gaussian_of, TokenBatch, ANCHOR, FEATURES, STATE, TOKEN};

/// Every slot's mean and 1/std over the real tokens of both sides; slots the mask zeroes stay
/// zero (shift 0, scale 1), and so do the state slots 0..10, which hold the chain's x_t: its
/// bridge noise (standard deviation up to 0.7) would be blown up in slots whose spread over the
/// data is small (the Cholesky factor's off-diagonal entries).
pub fn token_standardisation(b: &TokenBatch, keep: &[u8]) -> Affine {
    let real = |tokens: &[f32], mask: &[u8]| -> Vec<f32> {
        tokens
            .chunks_exact(TOKEN)
            .zip(mask)
            .filter(|(_, &m)| m != 0)
            .flat_map(|(t, _)| t.to_vec())
            .collect()
    };
    let rows = [
        real(&b.query, &b.query_mask),
        real(&b.context, &b.context_mask),
    ]
    .concat();
    let mut a = Affine::fit(&rows, TOKEN);
    for (s, &k) in keep.iter().enumerate() {
        if k == 0 || s < STATE {
            (a.shift[s], a.scale[s]) = (0.0, 1.0);
        }
    }
    a
}

/// Yaw-invariant extents of a component: ln of the standard deviation along the vertical and
/// along the two principal horizontal axes (largest first), from its state's covariance.
fn extents(state: &[f32]) -> [f64; 3] {
    let (_, c) = gaussian_of(state, [0.0; 3], 1.0);
    // The horizontal block is x, z (y is up).
    let (a, b, d) = (c[0][0], c[0][2], c[2][2]);
    let mid = 0.5 * (a + d);
    let half = (0.25 * (a - d).powi(2) + b * b).sqrt();
    [c[1][1], mid + half, mid - half].map(|v| 0.5 * v.max(1e-12).ln())
}

/// The comparison vector of query token `q` and context token `c` (24 slots each, positions in
/// token units of `s_p` metres), from their anchor states and features:
/// |d r|, |d g|, |d b|, ||d rgb||, |d| of the three [`extents`], |d ln count|, |d ln pi|, the
/// distance between the means and their height difference (metres), and the query's own ln
/// count and ln pi. The query compared with itself ([`compare_self`]) is the stay option's.
pub fn compare(q: &[f32], c: &[f32], s_p: f64) -> [f32; PAIR_FEATURES] {
    let d = |s: usize| (q[s] - c[s]) as f64;
    let rgb = [0, 1, 2].map(|k| d(FEATURES + k).abs());
    let (eq, ec) = (
        extents(&q[ANCHOR..ANCHOR + STATE]),
        extents(&c[ANCHOR..ANCHOR + STATE]),
    );
    let distance = (0..3).map(|k| d(ANCHOR + k).powi(2)).sum::<f64>().sqrt() * s_p;
    [
        rgb[0],
        rgb[1],
        rgb[2],
        rgb.iter().map(|v| v * v).sum::<f64>().sqrt(),
        (eq[0] - ec[0]).abs(),
        (eq[1] - ec[1]).abs(),
        (eq[2] - ec[2]).abs(),
        10.0 * d(FEATURES + 3).abs(),
        d(ANCHOR + STATE - 1).abs(),
        distance,
        d(ANCHOR + 1).abs() * s_p,
        10.0 * q[FEATURES + 3] as f64,
        q[ANCHOR + STATE - 1] as f64,
    ]
    .map(|v| v as f32)
}

/// The stay option's comparison: the query with itself (every difference zero, its own terms).
pub fn compare_self(q: &[f32], s_p: f64) -> [f32; PAIR_FEATURES] {
    compare(q, q, s_p)
}

/// Every episode's comparison vectors, unstandardised: `[E, Nq, Nc + 1, F]`, column Nc the
/// stay option's; padded queries and contexts give zeros. Tokens `[E, Nq, 24]`, `[E, Nc, 24]`.
pub fn comparisons(
    query: &[f32],
    context: &[f32],
    [e_n, nq, nc]: [usize; 3],
    masks: (&[u8], &[u8]),
    s_p: f64,
) -> Vec<f32> {
    let width = nc + 1;
    let mut out = vec![0.0f32; e_n * nq * width * PAIR_FEATURES];
    for e in 0..e_n {
        for i in (0..nq).filter(|&i| masks.0[e * nq + i] != 0) {
            let q = &query[(e * nq + i) * TOKEN..][..TOKEN];
            let row = &mut out[(e * nq + i) * width * PAIR_FEATURES..][..width * PAIR_FEATURES];
            for (j, f) in row.chunks_exact_mut(PAIR_FEATURES).enumerate() {
                if j == nc {
                    f.copy_from_slice(&compare_self(q, s_p));
                } else if masks.1[e * nc + j] != 0 {
                    f.copy_from_slice(&compare(q, &context[(e * nc + j) * TOKEN..][..TOKEN], s_p));
                }
            }
        }
    }
    out
}

/// A batch's comparison vectors (see [`comparisons`]).
pub fn batch_comparisons(b: &TokenBatch, s_p: f64) -> Vec<f32> {
    comparisons(
        &b.query,
        &b.context,
        [b.episodes, b.query_tokens, b.context_tokens],
        (&b.query_mask, &b.context_mask),
        s_p,
    )
}

/// The real pairs' comparison vectors of a batch (the rows [`Affine::fit`] standardises).
pub fn real_comparisons(b: &TokenBatch, s_p: f64) -> Vec<f32> {
    let (nq, nc) = (b.query_tokens, b.context_tokens);
    let all = batch_comparisons(b, s_p);
    all.chunks_exact(PAIR_FEATURES)
        .enumerate()
        .filter(|(r, _)| {
            let (e, i, j) = (r / (nq * (nc + 1)), r / (nc + 1) % nq, r % (nc + 1));
            b.query_mask[e * nq + i] != 0 && (j == nc || b.context_mask[e * nc + j] != 0)
        })
        .flat_map(|(_, f)| f.to_vec())
        .collect()
}

/// What the pair MLP gives: for each episode, query i and column j (context, then stay),
/// `layers * heads` attention biases and the pointer's bias.
pub struct PairOutputs {
    /// `[E * Nq * (Nc + 1), layers * heads + 1]`.
    pub raw: Vec<f32>,
    /// The MLP's pre-activation and hidden layer (training's backward pass).
    pub pre: Vec<f32>,
    pub hidden: Vec<f32>,
    /// The standardised inputs.
    pub inputs: Vec<f32>,
}

/// The pair MLP on standardised comparison vectors, with the native backend's linear layers
/// (a batch has `E Nq (Nc + 1)` rows, padding included: tens of thousands in training).
pub fn pair_mlp(mlp: &Mlp<&Param>, norm: &Affine, comparisons: &[f32]) -> PairOutputs {
    let mut inputs = comparisons.to_vec();
    norm.apply(&mut inputs);
    let dev = Device::cpu();
    let dense = |x: &[f32], w: &Param, b: &Param| -> Vec<f32> {
        let up = |p: &Param| dev.upload(&p.data, &p.shape).expect("parameter shapes");
        let x = dev
            .upload(x, &[x.len() / w.shape[1], w.shape[1]])
            .expect("row shapes");
        let y = dev
            .linear(&x, &up(w), Some(&up(b)), Activation::None)
            .expect("row shapes");
        dev.to_vec(&y).expect("host tensor")
    };
    let pre = dense(&inputs, mlp.hidden.weight, mlp.hidden.bias);
    let hidden = gelu_vec(&pre);
    let raw = dense(&hidden, mlp.out.weight, mlp.out.bias);
    PairOutputs {
        raw,
        pre,
        hidden,
        inputs,
    }
}

/// The attention bias of layer `l` `[E, heads, N, N]` (N = Nq + Nc, queries first) from the
/// MLP's outputs: entry (i, Nq + j) and (Nq + j, i) the bias of query i and context j, every
/// other entry 0.
pub fn attention_bias(raw: &[f32], [e_n, nq, nc]: [usize; 3], heads: usize, l: usize) -> Vec<f32> {
    let (n, width, outs) = (nq + nc, nc + 1, raw.len() / (e_n * nq * (nc + 1)).max(1));
    let mut bias = vec![0.0f32; e_n * heads * n * n];
    for e in 0..e_n {
        for h in 0..heads {
            let block = &mut bias[(e * heads + h) * n * n..][..n * n];
            for i in 0..nq {
                for j in 0..nc {
                    let v = raw[((e * nq + i) * width + j) * outs + l * heads + h];
                    block[i * n + nq + j] = v;
                    block[(nq + j) * n + i] = v;
                }
            }
        }
    }
    bias
}

/// The backward of [`attention_bias`] for layer `l`: adds the gradient of each query-context
/// pair's two entries of `d_bias` `[E, heads, N, N]` into `d_raw` (the MLP outputs' gradient).
pub fn attention_bias_backward(
    d_bias: &[f32],
    d_raw: &mut [f32],
    [e_n, nq, nc]: [usize; 3],
    heads: usize,
    l: usize,
) {
    let (n, width, outs) = (nq + nc, nc + 1, d_raw.len() / (e_n * nq * (nc + 1)).max(1));
    for e in 0..e_n {
        for h in 0..heads {
            let block = &d_bias[(e * heads + h) * n * n..][..n * n];
            for i in 0..nq {
                for j in 0..nc {
                    d_raw[((e * nq + i) * width + j) * outs + l * heads + h] +=
                        block[i * n + nq + j] + block[(nq + j) * n + i];
                }
            }
        }
    }
}

/// The pointer's bias `[E, Nq, Nc + 1]` (the last column: stay), the MLP's last output.
pub fn pointer_bias(raw: &[f32], outs: usize) -> Vec<f32> {
    raw.chunks_exact(outs).map(|r| r[outs - 1]).collect()
}

#[cfg(test)]
mod tests {
    use super::{compare, compare_self, token_standardisation, PAIR_FEATURES};
    use crate::tokens::{state, TokenBatch, ANCHOR, FEATURES, STATE, TOKEN};

    /// Fitted slots are those past the state (the chain's x_t is left as it is) that the token
    /// mask keeps; padded tokens do not count.
    #[test]
    fn standardisation_leaves_the_state_and_masked_slots_alone() {
        // Token k's slot s holds k + s / 10; the padded ones hold 100.
        let token = |k: usize| {
            (0..TOKEN)
                .map(|s| k as f32 + s as f32 / 10.0)
                .collect::<Vec<_>>()
        };
        let b = TokenBatch {
            episodes: 1,
            query_tokens: 2,
            context_tokens: 3,
            query: [token(0), vec![100.0; TOKEN]].concat(),
            context: [token(1), token(2), vec![100.0; TOKEN]].concat(),
            query_mask: vec![1, 0],
            context_mask: vec![1, 1, 0],
            meta: None,
            points: None,
        };
        let mut keep = vec![1u8; TOKEN];
        keep[21] = 0;
        let a = token_standardisation(&b, &keep);
        for s in (0..10).chain([21]) {
            assert_eq!((a.shift[s], a.scale[s]), (0.0, 1.0), "slot {s}");
        }
        // Slot 20 over the three real tokens: 0 + 2, 1 + 2, 2 + 2, mean 3, std sqrt(2/3).
        assert!((a.shift[20] - 3.0).abs() < 1e-6, "{}", a.shift[20]);
        assert!(
            (a.scale[20] as f64 - (1.5f64).sqrt()).abs() < 1e-5,
            "{}",
            a.scale[20]
        );
    }

    /// A token of a component: its anchor state (centre 0, s_p 2), colour and ln count / 10.
    fn token(mean: [f64; 3], cov: [[f64; 3]; 3], rgb: [f32; 3], count: f64, pi: f64) -> Vec<f32> {
        let mut t = vec![0.0f32; TOKEN];
        t[ANCHOR..ANCHOR + STATE].copy_from_slice(&state(pi, mean, &cov, [0.0; 3], 2.0));
        t[FEATURES..FEATURES + 3].copy_from_slice(&rgb);
        t[FEATURES + 3] = (count.ln() / 10.0) as f32;
        t
    }

    /// `cov` and `mean` turned by `yaw` radians about the vertical, then moved by `shift`.
    fn turned(
        mean: [f64; 3],
        cov: [[f64; 3]; 3],
        yaw: f64,
        shift: [f64; 3],
    ) -> ([f64; 3], [[f64; 3]; 3]) {
        let (s, c) = yaw.sin_cos();
        let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
        let m = std::array::from_fn(|i| (0..3).map(|k| r[i][k] * mean[k]).sum::<f64>() + shift[i]);
        let rc = std::array::from_fn(|i| {
            std::array::from_fn(|j| {
                (0..3)
                    .flat_map(|a| (0..3).map(move |b| (a, b)))
                    .map(|(a, b)| r[i][a] * cov[a][b] * r[j][b])
                    .sum::<f64>()
            })
        });
        (m, rc)
    }

    /// The comparison is what its name says: the same when both components turn about the
    /// vertical or move together (extents are yaw-invariant, only differences and the
    /// vertical count), its first 11 numbers the same with the two swapped, zero for the stay
    /// option but for the query's own ln count and ln pi.
    #[test]
    fn comparisons_are_invariant_to_a_common_turn_and_shift_and_symmetric() {
        let (qm, qc) = (
            [0.4, 0.8, -0.3],
            [
                [0.02, 0.004, 0.006],
                [0.004, 0.01, 0.001],
                [0.006, 0.001, 0.005],
            ],
        );
        let (cm, cc) = (
            [1.5, 0.7, 0.9],
            [
                [0.004, 0.0, -0.001],
                [0.0, 0.03, 0.002],
                [-0.001, 0.002, 0.012],
            ],
        );
        let (qrgb, crgb) = ([0.6, 0.2, 0.1], [0.5, 0.25, 0.3]);
        let at = |yaw: f64, shift: [f64; 3]| {
            let (a, ac) = turned(qm, qc, yaw, shift);
            let (b, bc) = turned(cm, cc, yaw, shift);
            (
                token(a, ac, qrgb, 400.0, 0.3),
                token(b, bc, crgb, 90.0, 0.1),
            )
        };
        let (q, c) = at(0.0, [0.0; 3]);
        let base = compare(&q, &c, 2.0);
        assert!(base.iter().all(|v| v.is_finite()) && base[4..7].iter().any(|&v| v > 0.1));
        for (yaw, shift) in [
            (0.7, [0.0; 3]),
            (2.9, [0.3, 0.0, -1.2]),
            (-1.3, [0.0, 0.25, 0.0]),
        ] {
            let (q, c) = at(yaw, shift);
            let f = compare(&q, &c, 2.0);
            for k in 0..PAIR_FEATURES {
                // f32 tokens: states are rounded to 1e-7 relative; extents come from their
                // Cholesky factors, distances from positions of up to 2 m.
                assert!(
                    (f[k] - base[k]).abs() < 2e-5,
                    "feature {k}: {} vs {} (yaw {yaw})",
                    f[k],
                    base[k]
                );
            }
        }
        let swapped = compare(&c, &q, 2.0);
        assert_eq!(&swapped[..11], &base[..11]);
        let own = compare_self(&q, 2.0);
        assert!(own[..11].iter().all(|&v| v == 0.0), "{own:?}");
        assert_eq!(&own[11..], &base[11..]);
        assert!(
            (base[11] - (400.0f64).ln() as f32).abs() < 1e-5
                && (base[12] - (0.3f64).ln() as f32).abs() < 1e-6
        );
        // Height difference and distance in metres, from the means.
        assert!((base[10] - 0.1).abs() < 1e-5, "{}", base[10]);
        let d = ((1.1f64).powi(2) + 0.01 + 1.44).sqrt() as f32;
        assert!((base[9] - d).abs() < 1e-5, "{} vs {d}", base[9]);
    }
}
