//! Multi-head self-attention core with a key-padding mask (`shaders/attention.wgsl`).
//!
//! qkv `[batch, tokens, 3d]` is the output of PyTorch's `in_proj` (q | k | v), head h owning
//! columns `h*dh..(h+1)*dh` of each part; mask `[batch, tokens]` u32 (1 = real token).
//! out `[batch, tokens, d]` = per head softmax(q k^T / sqrt(dh) + B) v over the real keys. Padded
//! queries, and queries of a scene with no real key, get zeros (PyTorch gives NaN there).
//!
//! The additive bias B is optional (issue 32's pairwise bias): `[episodes, heads, tokens,
//! tokens]`, scene b reading episode `b / (batch / episodes)` (the chains of an episode share
//! it); entry (h, i, j) is added to head h's logit of query i and key j after the scale.

use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, device_rows, host};
use crate::error::shape_err;
use crate::error::Result;
use crate::gpu::{Access, Kernel};
use crate::ops::isa::Isa;
use crate::ops::math::exp_f32;
use crate::shaders;
use rayon::prelude::*;

static ATTENTION: Kernel = Kernel {
    shader: &shaders::ATTENTION,
    entry: "attention",
    bindings: &[Access::Read, Access::Read, Access::Read, Access::ReadWrite],
};

/// Invocations per workgroup in attention.wgsl.
const THREADS: usize = 64;

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    batch: u32,
    tokens: u32,
    d: u32,
    heads: u32,
    scale: f32,
    /// 1 when the bias binding holds a bias.
    biased: u32,
    /// Scenes per bias episode, the chunk's first scene among its first episode's, and the
    /// elements before that episode's bias in the binding.
    chains: u32,
    first: u32,
    skip: u32,
    _pad: [u32; 3],
}

/// The attention problem's dimensions.
#[derive(Clone, Copy, Debug)]
pub struct Dims {
    pub batch: usize,
    pub tokens: usize,
    pub d: usize,
    pub heads: usize,
}

impl Dims {
    fn head_dim(&self) -> usize {
        self.d / self.heads
    }
}

/// Scenes per episode of the bias (`bias [episodes, heads, n, n]`), checked against the
/// dimensions.
fn bias_chains(bias: &Tensor, dm: Dims) -> Result<usize> {
    let s = bias.shape();
    let n = dm.tokens;
    if s.len() != 4 || s[1..] != [dm.heads, n, n] || s[0] == 0 || !dm.batch.is_multiple_of(s[0]) {
        return Err(shape_err!(
            "attention",
            "bias {s:?} should be [episodes, {}, {n}, {n}] with episodes dividing {} scenes",
            dm.heads,
            dm.batch
        ));
    }
    Ok(dm.batch / s[0])
}

fn dims(qkv: &Tensor, mask: &Tensor<u32>, heads: usize) -> Result<Dims> {
    let s = qkv.shape();
    if s.len() != 3 || s[2] % 3 != 0 {
        return Err(shape_err!(
            "attention",
            "qkv {s:?} should be [batch, tokens, 3d]"
        ));
    }
    let dims = Dims {
        batch: s[0],
        tokens: s[1],
        d: s[2] / 3,
        heads,
    };
    if heads == 0 || !dims.d.is_multiple_of(heads) {
        return Err(shape_err!(
            "attention",
            "model width {} is not a multiple of {heads} heads",
            dims.d
        ));
    }
    if mask.shape() != [dims.batch, dims.tokens] {
        return Err(shape_err!(
            "attention",
            "mask {:?} should be [{}, {}]",
            mask.shape(),
            dims.batch,
            dims.tokens
        ));
    }
    Ok(dims)
}

pub(crate) fn run(
    dev: &Device,
    qkv: &Tensor,
    mask: &Tensor<u32>,
    heads: usize,
    bias: Option<&Tensor>,
) -> Result<Tensor> {
    let dm = dims(qkv, mask, heads)?;
    let chains = bias.map(|b| bias_chains(b, dm)).transpose()?.unwrap_or(1);
    let Dims {
        batch,
        tokens: n,
        d,
        ..
    } = dm;
    let out_shape = vec![batch, n, d];
    match dev {
        Device::Cpu(cpu) => {
            let (q, m) = (host("attention", qkv)?, host("attention", mask)?);
            let bias = bias.map(|b| host("attention", b)).transpose()?;
            let per = heads * n * n;
            let mut out = cpu.alloc::<f32>(batch * n * d);
            if n * d > 0 {
                out.par_chunks_mut(n * d).enumerate().for_each_init(
                    Scratch::default,
                    |scratch, (b, o)| {
                        let (q, m) = (&q[b * n * 3 * d..][..n * 3 * d], &m[b * n..][..n]);
                        let bias = bias.map(|a| &a[b / chains * per..][..per]);
                        native_scene(dm, q, m, bias, o, scratch)
                    },
                );
            }
            Ok(cpu.tensor(out_shape, out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu(ctx, &out_shape);
            // Chunk over scenes: each binding holds whole scenes.
            let (qkv2, mask2, out2) = (
                qkv.reshape(&[batch, n * 3 * d]).expect("same length"),
                mask.reshape(&[batch, n]).expect("same length"),
                out.reshape(&[batch, n * d]).expect("same length"),
            );
            let row_bytes = [(n * 3 * d * 4) as u64, (n * 4) as u64, (n * d * 4) as u64];
            // Without a bias the binding holds one unread element.
            let none = Device::output_gpu::<f32>(ctx, &[1]);
            let per = (heads * n * n) as u64 * 4;
            let align = ctx.storage_alignment().max(4);
            // A chunk's bias binding must fit too: its episodes' blocks and the alignment slack.
            let max_scenes = match bias {
                Some(_) => ((ctx.max_binding() / per).saturating_sub(1).max(1) as usize) * chains,
                None => usize::MAX,
            };
            for chunk in ctx.row_chunks(batch, &row_bytes, max_scenes) {
                // The chunk's episodes' bias, bound from the aligned offset at or before the
                // first, which the kernel skips.
                let episodes = chunk.start / chains..(chunk.end - 1) / chains + 1;
                let (bias_buffer, skip) = match bias {
                    Some(b) => {
                        let whole = device_range("attention", b)?;
                        let start = whole.offset + episodes.start as u64 * per;
                        let offset = start / align * align;
                        let end = whole.offset + episodes.end as u64 * per;
                        let range = crate::gpu::BufferRange {
                            offset,
                            size: end - offset,
                            buffer: whole.buffer,
                        };
                        (range, ((start - offset) / 4) as u32)
                    }
                    None => (device_range("attention", &none)?, 0),
                };
                if bias_buffer.size > ctx.max_binding() {
                    return Err(shape_err!(
                        "attention",
                        "{} episodes' bias exceed one storage binding; sample in smaller batches",
                        episodes.len()
                    ));
                }
                let params = Params {
                    batch: chunk.len() as u32,
                    tokens: n as u32,
                    d: d as u32,
                    heads: heads as u32,
                    scale: 1.0 / (dm.head_dim() as f32).sqrt(),
                    biased: bias.is_some() as u32,
                    chains: chains as u32,
                    first: (chunk.start - episodes.start * chains) as u32,
                    skip,
                    _pad: [0; 3],
                };
                let buffers = [
                    device_rows("attention", &qkv2, chunk.clone())?,
                    device_rows("attention", &mask2, chunk.clone())?,
                    bias_buffer.clone(),
                    device_rows("attention", &out2, chunk.clone())?,
                ];
                let invocations = (chunk.len() * heads * n) as u32;
                let groups = ctx.grid(invocations.div_ceil(THREADS as u32));
                ctx.dispatch(&ATTENTION, &params, &buffers, groups);
            }
            Ok(out)
        }
    }
}

/// Per-thread scratch of the native attention: one head's keys transposed, one query's scores.
#[derive(Default)]
struct Scratch {
    keys: Vec<usize>,
    kt: Vec<f32>,
    p: Vec<f32>,
}

/// One scene's inputs on the native backend: qkv `[n, 3d]`, mask `[n]`, its bias `[heads, n,
/// n]` if any.
#[derive(Clone, Copy)]
struct SceneIn<'a> {
    qkv: &'a [f32],
    mask: &'a [u32],
    bias: Option<&'a [f32]>,
}

/// One scene on the native backend into out `[n, d]`, compiled for the widest vector unit (the
/// loops vectorise over keys and over head channels; the operations and their order are the
/// same in every build).
fn native_scene(
    dm: Dims,
    qkv: &[f32],
    mask: &[u32],
    bias: Option<&[f32]>,
    out: &mut [f32],
    scratch: &mut Scratch,
) {
    let input = SceneIn { qkv, mask, bias };
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(dm: Dims, input: SceneIn, out: &mut [f32], s: &mut Scratch) {
            scene_body(dm, input, out, s)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(dm: Dims, input: SceneIn, out: &mut [f32], s: &mut Scratch) {
            scene_body(dm, input, out, s)
        }
        // SAFETY: each variant runs only where its features were detected.
        match Isa::detect() {
            Isa::Avx512 => return unsafe { avx512(dm, input, out, scratch) },
            Isa::Avx2 => return unsafe { avx2(dm, input, out, scratch) },
            Isa::Portable => {}
        }
    }
    scene_body(dm, input, out, scratch)
}

/// Keys (and head channels) a register block of the native attention holds.
const LANES: usize = 16;
/// Queries that go through the score and output loops together (independent accumulator
/// chains).
const QUERIES: usize = 4;

// The group loops index the queries' accumulators, scores and rows by one index.
#[allow(clippy::needless_range_loop)]
#[inline(always)]
fn scene_body(dm: Dims, input: SceneIn, out: &mut [f32], s: &mut Scratch) {
    let SceneIn { qkv, mask, bias } = input;
    let (n, d, dh) = (dm.tokens, dm.d, dm.head_dim());
    let scale = 1.0 / (dh as f32).sqrt();
    out.fill(0.0);
    s.keys.clear();
    s.keys.extend((0..n).filter(|&j| mask[j] != 0));
    let nk = s.keys.len();
    if nk == 0 {
        return;
    }
    // Keys padded to whole blocks; the padding's scores are never read.
    let padded = nk.div_ceil(LANES) * LANES;
    s.kt.clear();
    s.kt.resize(dh * padded, 0.0);
    s.p.resize(QUERIES * padded, 0.0);
    let at = |token: usize, part: usize, h: usize| &qkv[token * 3 * d + part * d + h * dh..][..dh];
    for h in 0..dm.heads {
        // kt[c][j] = k_j[c] of this head.
        for (j, &key) in s.keys.iter().enumerate() {
            for (c, &v) in at(key, 1, h).iter().enumerate() {
                s.kt[c * padded + j] = v;
            }
        }
        // The real queries, QUERIES at a time (the last group repeats its first query).
        for group in s.keys.chunks(QUERIES) {
            let qi: [usize; QUERIES] = std::array::from_fn(|g| group[g.min(group.len() - 1)]);
            let q: [&[f32]; QUERIES] = std::array::from_fn(|g| at(qi[g], 0, h));
            // Scores, a block of 16 keys at a time, summed over channels in order.
            for b in 0..padded / LANES {
                let mut acc = [[0.0f32; LANES]; QUERIES];
                for (c, kc) in s.kt.chunks_exact(padded).enumerate() {
                    let kc = &kc[b * LANES..][..LANES];
                    for g in 0..QUERIES {
                        let qc = q[g][c];
                        for l in 0..LANES {
                            acc[g][l] = qc.mul_add(kc[l], acc[g][l]);
                        }
                    }
                }
                for (g, a) in acc.iter().enumerate() {
                    s.p[g * padded + b * LANES..][..LANES].copy_from_slice(a);
                }
            }
            // Softmax weights p_j / sum over the real keys.
            for (g, p) in s.p.chunks_exact_mut(padded).enumerate() {
                let p = &mut p[..nk];
                match bias {
                    None => p.iter_mut().for_each(|pj| *pj *= scale),
                    Some(b) => {
                        let row = &b[(h * n + qi[g]) * n..][..n];
                        for (pj, &key) in p.iter_mut().zip(&s.keys) {
                            *pj = pj.mul_add(scale, row[key]);
                        }
                    }
                }
                let mut max = f32::NEG_INFINITY;
                for pj in p.iter() {
                    max = if *pj > max { *pj } else { max };
                }
                for pj in p.iter_mut() {
                    *pj = exp_f32(*pj - max);
                }
                let sum: f32 = p.iter().sum();
                for pj in p.iter_mut() {
                    *pj /= sum;
                }
            }
            // o = sum_j w_j v_j, in key order, 16 channels at a time, then the channels past
            // the last whole block (out starts at zero).
            let whole = dh - dh % LANES;
            for c0 in (0..whole).step_by(LANES) {
                let mut acc = [[0.0f32; LANES]; QUERIES];
                for (j, &key) in s.keys.iter().enumerate() {
                    let v = &at(key, 2, h)[c0..][..LANES];
                    for g in 0..QUERIES {
                        let w = s.p[g * padded + j];
                        for l in 0..LANES {
                            acc[g][l] = w.mul_add(v[l], acc[g][l]);
                        }
                    }
                }
                for (g, a) in acc.iter().enumerate().take(group.len()) {
                    out[qi[g] * d + h * dh + c0..][..LANES].copy_from_slice(a);
                }
            }
            for (g, &i) in qi.iter().enumerate().take(group.len()) {
                for (j, &key) in s.keys.iter().enumerate() {
                    let w = s.p[g * padded + j];
                    let v = &at(key, 2, h)[whole..];
                    let o = &mut out[i * d + h * dh + whole..][..dh - whole];
                    for (oc, &vc) in o.iter_mut().zip(v) {
                        *oc += w * vc;
                    }
                }
            }
        }
    }
}

/// f64 reference of the whole batch; `bias` `[batch, heads, n, n]`, one block a scene.
pub fn reference(qkv: &[f32], mask: &[u32], dm: Dims, bias: Option<&[f32]>) -> Vec<f64> {
    let Dims {
        batch,
        tokens: n,
        d,
        heads,
    } = dm;
    let dh = dm.head_dim();
    let scale = 1.0 / (dh as f64).sqrt();
    let at = |b: usize, i: usize, c: usize| qkv[(b * n + i) * 3 * d + c] as f64;
    let mut out = vec![0.0; batch * n * d];
    for b in 0..batch {
        let keys: Vec<usize> = (0..n).filter(|&j| mask[b * n + j] != 0).collect();
        for i in (0..n).filter(|&i| mask[b * n + i] != 0) {
            for h in 0..heads {
                let s: Vec<f64> = keys
                    .iter()
                    .map(|&j| {
                        (0..dh)
                            .map(|c| at(b, i, h * dh + c) * at(b, j, d + h * dh + c))
                            .sum::<f64>()
                            * scale
                            + bias.map_or(0.0, |a| a[((b * heads + h) * n + i) * n + j] as f64)
                    })
                    .collect();
                let max = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = s.iter().map(|v| (v - max).exp()).collect();
                let sum: f64 = e.iter().sum();
                for c in 0..dh {
                    out[(b * n + i) * d + h * dh + c] = keys
                        .iter()
                        .zip(&e)
                        .map(|(&j, &w)| w / sum * at(b, j, 2 * d + h * dh + c))
                        .sum();
                }
            }
        }
    }
    out
}

/// Backward of [`Device::attention`] on host data: dqkv `[batch, tokens, 3d]` from dout
/// `[batch, tokens, d]`, and with a bias `[batch, heads, n, n]` (one block a scene) its
/// gradient, dS of the same shape. Per scene and head, with P recomputed: dV = P^T dO,
/// dS = P (dP - rowsum(dP P)) with dP = dO V^T, dq = dS k scale, dk = dS^T q scale. Padded
/// queries (zero outputs) pass no gradient; padded keys get none. A scene a task, compiled
/// for the widest vector unit: scores and dP run across 16 keys at a time (keys and values
/// transposed once a head), the three gradient updates across a head's channels.
pub fn backward(
    qkv: &[f32],
    mask: &[u32],
    dout: &[f32],
    dm: Dims,
    bias: Option<&[f32]>,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let (n, d, per) = (dm.tokens, dm.d, dm.heads * dm.tokens * dm.tokens);
    if let Some(b) = bias {
        assert_eq!(
            b.len(),
            dm.batch * per,
            "attention backward: one bias block a scene"
        );
    }
    let mut dqkv = vec![0.0f32; qkv.len()];
    let mut dbias = bias.map(|b| vec![0.0f32; b.len()]);
    if n * d == 0 {
        return (dqkv, dbias);
    }
    let scene = |b: usize, g: &mut [f32], db: &mut [f32], scratch: &mut BackScratch| {
        let input = SceneIn {
            qkv: &qkv[b * n * 3 * d..][..n * 3 * d],
            mask: &mask[b * n..][..n],
            bias: bias.map(|a| &a[b * per..][..per]),
        };
        backward_scene(dm, input, &dout[b * n * d..][..n * d], (g, db), scratch)
    };
    let grads = dqkv.par_chunks_mut(n * 3 * d).enumerate();
    match dbias.as_mut() {
        Some(db) => grads
            .zip(db.par_chunks_mut(per))
            .for_each_init(BackScratch::default, |scratch, ((b, g), db)| {
                scene(b, g, db, scratch)
            }),
        None => grads.for_each_init(BackScratch::default, |scratch, (b, g)| {
            scene(b, g, &mut [], scratch)
        }),
    }
    (dqkv, dbias)
}

/// Per-thread scratch of the native attention backward: one head's keys and values
/// transposed (`[dh, padded]`), its keys by rows, the key gradients, one query's scores and
/// dP, its query gradient.
#[derive(Default)]
struct BackScratch {
    keys: Vec<usize>,
    kt: Vec<f32>,
    vt: Vec<f32>,
    k: Vec<f32>,
    dk: Vec<f32>,
    dv: Vec<f32>,
    p: Vec<f32>,
    dp: Vec<f32>,
    dq: Vec<f32>,
}

/// One scene's gradients: dqkv `[n, 3d]` and, with a bias, dS `[heads, n, n]` (else empty).
type SceneGrads<'a> = (&'a mut [f32], &'a mut [f32]);

fn backward_scene(dm: Dims, input: SceneIn, o: &[f32], g: SceneGrads, s: &mut BackScratch) {
    #[cfg(target_arch = "x86_64")]
    {
        #[target_feature(enable = "avx512f")]
        fn avx512(dm: Dims, input: SceneIn, o: &[f32], g: SceneGrads, s: &mut BackScratch) {
            backward_body(dm, input, o, g, s)
        }
        #[target_feature(enable = "avx2,fma")]
        fn avx2(dm: Dims, input: SceneIn, o: &[f32], g: SceneGrads, s: &mut BackScratch) {
            backward_body(dm, input, o, g, s)
        }
        // SAFETY: each variant runs only where its features were detected.
        match Isa::detect() {
            Isa::Avx512 => return unsafe { avx512(dm, input, o, g, s) },
            Isa::Avx2 => return unsafe { avx2(dm, input, o, g, s) },
            Isa::Portable => {}
        }
    }
    backward_body(dm, input, o, g, s)
}

#[inline(always)]
fn backward_body(dm: Dims, input: SceneIn, o: &[f32], (g, db): SceneGrads, s: &mut BackScratch) {
    let SceneIn {
        qkv: q,
        mask: m,
        bias,
    } = input;
    let (n, d, dh) = (dm.tokens, dm.d, dm.head_dim());
    let scale = 1.0 / (dh as f32).sqrt();
    s.keys.clear();
    s.keys.extend((0..n).filter(|&j| m[j] != 0));
    let nk = s.keys.len();
    if nk == 0 {
        return;
    }
    let padded = nk.div_ceil(LANES) * LANES;
    for v in [&mut s.kt, &mut s.vt] {
        v.clear();
        v.resize(dh * padded, 0.0);
    }
    for v in [&mut s.k, &mut s.dk, &mut s.dv] {
        v.clear();
        v.resize(nk * dh, 0.0);
    }
    s.p.resize(padded, 0.0);
    s.dp.resize(padded, 0.0);
    s.dq.resize(dh, 0.0);
    let at = |token: usize, part: usize, h: usize| &q[token * 3 * d + part * d + h * dh..][..dh];
    for h in 0..dm.heads {
        for (j, &key) in s.keys.iter().enumerate() {
            let (k, v) = (at(key, 1, h), at(key, 2, h));
            s.k[j * dh..][..dh].copy_from_slice(k);
            for c in 0..dh {
                s.kt[c * padded + j] = k[c];
                s.vt[c * padded + j] = v[c];
            }
        }
        s.dk.fill(0.0);
        s.dv.fill(0.0);
        for &i in &s.keys {
            let (qi, doi) = (at(i, 0, h), &o[i * d + h * dh..][..dh]);
            // Scores and dP for every key, summed over the channels in order.
            s.p.fill(0.0);
            s.dp.fill(0.0);
            for c in 0..dh {
                let (a, b) = (qi[c], doi[c]);
                let (kc, vc) = (&s.kt[c * padded..][..padded], &s.vt[c * padded..][..padded]);
                for (((p, dp), &k), &v) in s.p.iter_mut().zip(s.dp.iter_mut()).zip(kc).zip(vc) {
                    *p = a.mul_add(k, *p);
                    *dp = b.mul_add(v, *dp);
                }
            }
            let p = &mut s.p[..nk];
            match bias {
                None => p.iter_mut().for_each(|pj| *pj *= scale),
                Some(b) => {
                    let row = &b[(h * n + i) * n..][..n];
                    for (pj, &key) in p.iter_mut().zip(&s.keys) {
                        *pj = pj.mul_add(scale, row[key]);
                    }
                }
            }
            let mut max = f32::NEG_INFINITY;
            for pj in p.iter() {
                max = if *pj > max { *pj } else { max };
            }
            for pj in p.iter_mut() {
                *pj = exp_f32(*pj - max);
            }
            let total: f32 = p.iter().sum();
            for pj in p.iter_mut() {
                *pj /= total;
            }
            let rowsum: f32 = p.iter().zip(&s.dp[..nk]).map(|(a, b)| a * b).sum();
            if bias.is_some() {
                let row = &mut db[(h * n + i) * n..][..n];
                for ((&pj, &dpj), &key) in p.iter().zip(&s.dp).zip(&s.keys) {
                    row[key] = pj * (dpj - rowsum);
                }
            }
            // dq_i = sum_j ds_j k_j; dk_j += ds_j q_i; dv_j += p_j dO_i.
            let dq = &mut s.dq[..dh];
            dq.fill(0.0);
            let rows = s.k.chunks_exact(dh).zip(s.dk.chunks_exact_mut(dh));
            for (((&pj, &dpj), (k, dk)), dv) in
                p.iter().zip(&s.dp).zip(rows).zip(s.dv.chunks_exact_mut(dh))
            {
                let ds = pj * (dpj - rowsum) * scale;
                for c in 0..dh {
                    dq[c] = ds.mul_add(k[c], dq[c]);
                    dk[c] = ds.mul_add(qi[c], dk[c]);
                    dv[c] = pj.mul_add(doi[c], dv[c]);
                }
            }
            g[i * 3 * d + h * dh..][..dh].copy_from_slice(&s.dq);
        }
        for (j, &key) in s.keys.iter().enumerate() {
            g[key * 3 * d + d + h * dh..][..dh].copy_from_slice(&s.dk[j * dh..][..dh]);
            g[key * 3 * d + 2 * d + h * dh..][..dh].copy_from_slice(&s.dv[j * dh..][..dh]);
        }
    }
}
