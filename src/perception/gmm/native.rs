//! The native EM fit (the `cpu` backend in f32, the reference in f64): each scene's points by
//! axis in chunks of whole blocks, responsibilities chunk by chunk and component-major, the
//! loops over points in `perception::real`. A large scene's chunks run side by side; its sums
//! split at the same points whatever the thread count.

use super::{EmBatch, EmParams, Mixtures, Real, EMPTY_MASS};
use crate::perception::real::{max, Density, Points, BLOCK, LOWEST};
use rayon::prelude::*;

/// One component's parameters, as the kernel stores them.
#[derive(Clone, Copy, Debug)]
struct Component<R> {
    weight: R,
    density: Density<R>,
    /// c00, c10, c11, c20, c21, c22.
    cov: [R; 6],
    empty: bool,
}

impl<R: Real> Component<R> {
    /// Weight, mean and regularised covariance to the stored form (the kernel's rules).
    fn new(weight: R, mean: [R; 3], cov: [R; 6], reg: R, empty: bool) -> Self {
        let zero = R::of(0.0);
        let floor = reg.sqrt();
        let l00 = max(cov[0], reg).sqrt();
        let l10 = cov[1] / l00;
        let l20 = cov[3] / l00;
        let l11 = max(max(cov[2] - l10 * l10, zero).sqrt(), floor);
        let l21 = (cov[4] - l20 * l10) / l11;
        let l22 = max(max(cov[5] - l20 * l20 - l21 * l21, zero).sqrt(), floor);
        let one = R::of(1.0);
        let (p00, p11, p22) = (one / l00, one / l11, one / l22);
        let p10 = zero - l10 * p00 / l11;
        let p21 = zero - l21 * p11 / l22;
        let p20 = zero - (l20 * p00 + l21 * p10) / l22;
        let log_norm = if weight > zero {
            weight.ln()
                - l00.ln()
                - l11.ln()
                - l22.ln()
                - R::of(1.5 * (2.0 * std::f64::consts::PI).ln())
        } else {
            R::of(LOWEST)
        };
        Self {
            weight,
            density: Density {
                mean,
                prec: [p00, p10, p11, p20, p21, p22],
                log_norm,
            },
            cov,
            empty,
        }
    }

    /// An empty component: weight 0, covariance reg_covar I.
    fn empty(mean: [R; 3], reg: R) -> Self {
        let zero = R::of(0.0);
        Self::new(zero, mean, [reg, zero, reg, zero, zero, reg], reg, true)
    }

    fn mean(&self) -> [R; 3] {
        self.density.mean
    }
}

/// Points a task takes (whole blocks): a scene of more runs its chunks on several threads. The
/// sums split at the same points whatever the thread count, so no bit depends on it.
const CHUNK: usize = 256 * BLOCK;

/// One scene's centred points by axis, padded to whole blocks with copies of the last point.
struct Cloud<R> {
    axes: [Vec<R>; 3],
    /// Points before the padding.
    n: usize,
}

impl<R: Real> Cloud<R> {
    fn new(points: &[[f32; 3]], centre: [f64; 3]) -> Self {
        let padded = points.len().div_ceil(BLOCK) * BLOCK;
        let axes = std::array::from_fn(|a| {
            (0..padded)
                .map(|i| R::of(points[i.min(points.len() - 1)][a] as f64 - centre[a]))
                .collect()
        });
        Self {
            axes,
            n: points.len(),
        }
    }

    fn padded(&self) -> usize {
        self.axes[0].len()
    }

    /// The chunks' first points and lengths.
    fn chunks(&self) -> impl Iterator<Item = (usize, usize)> + '_ {
        (0..self.padded())
            .step_by(CHUNK)
            .map(|lo| (lo, CHUNK.min(self.padded() - lo)))
    }

    /// The chunk of `len` points from `lo`.
    fn chunk(&self, lo: usize, len: usize) -> Points<'_, R> {
        Points {
            axes: [0, 1, 2].map(|a| &self.axes[a][lo..lo + len]),
            valid: self.n.saturating_sub(lo).min(len),
        }
    }
}

/// `f` of every chunk, in order, side by side.
fn over_chunks<R: Real, T: Send>(x: &Cloud<R>, f: impl Fn(usize, usize) -> T + Sync) -> Vec<T> {
    let chunks: Vec<(usize, usize)> = x.chunks().collect();
    chunks.par_iter().map(|&(lo, len)| f(lo, len)).collect()
}

/// Responsibilities of a [`Cloud`]'s points, chunk by chunk, each chunk component-major (so
/// that every sum reads a contiguous row); the padding's entries are 0.
struct Resp<R> {
    data: Vec<R>,
    k: usize,
}

impl<R: Real> Resp<R> {
    fn one_hot(x: &Cloud<R>, labels: &[u32], k: usize) -> Self {
        let mut data = vec![R::of(0.0); x.padded() * k];
        for (lo, len) in x.chunks() {
            for (i, &l) in labels[lo..].iter().take(len).enumerate() {
                data[lo * k + l as usize * len + i] = R::of(1.0);
            }
        }
        Self { data, k }
    }

    /// Chunk `[k, len]` from point `lo`.
    fn chunk(&self, lo: usize, len: usize) -> &[R] {
        &self.data[lo * self.k..][..len * self.k]
    }

    /// The responsibilities point-major, `[n, k]` (the output's layout), in f32.
    fn point_major(&self, x: &Cloud<R>, out: &mut [f32]) {
        for (lo, len) in x.chunks() {
            let rows = self.chunk(lo, len);
            for i in 0..len.min(x.n - lo) {
                for j in 0..self.k {
                    out[(lo + i) * self.k + j] = rows[j * len + i].f64() as f32;
                }
            }
        }
    }
}

struct SceneFit<R> {
    comps: Vec<Component<R>>,
    loglik: f64,
    iterations: u32,
    converged: bool,
    trace: Vec<f64>,
}

/// Responsibilities from the components, chunks side by side; returns the mean
/// log-likelihood per point.
fn e_step<R: Real>(x: &Cloud<R>, comps: &[Component<R>], resp: &mut Resp<R>) -> f64 {
    if x.n == 0 {
        return 0.0;
    }
    let zero = R::of(0.0);
    let (live, dead): (Vec<usize>, Vec<usize>) =
        (0..comps.len()).partition(|&j| comps[j].weight > zero);
    let live: Vec<(usize, Density<R>)> = live.into_iter().map(|j| (j, comps[j].density)).collect();
    let chunks: Vec<(usize, usize)> = x.chunks().collect();
    let sums: Vec<R> = resp
        .data
        .par_chunks_mut(CHUNK * comps.len())
        .zip(&chunks)
        .map(|(rows, &(lo, len))| {
            for &j in &dead {
                rows[j * len..][..len].fill(zero);
            }
            R::e_chunk(x.chunk(lo, len), &live, rows)
        })
        .collect();
    sums.iter().map(|s| s.f64()).sum::<f64>() / x.n as f64
}

/// Per component `js[i]`, the chunks' sums `f(chunk, its row, i)`, added in chunk order.
fn weighted_sums<R: Real, const S: usize>(
    x: &Cloud<R>,
    resp: &Resp<R>,
    js: &[usize],
    f: impl Fn(Points<R>, &[R], usize) -> [R; S] + Sync,
) -> Vec<[R; S]> {
    let per_chunk = over_chunks(x, |lo, len| {
        let rows = resp.chunk(lo, len);
        let f = &f;
        (js.iter().enumerate())
            .map(move |(i, &j)| f(x.chunk(lo, len), &rows[j * len..][..len], i))
            .collect::<Vec<_>>()
    });
    let mut total = vec![[R::of(0.0); S]; js.len()];
    for chunk in per_chunk {
        for (t, c) in total.iter_mut().zip(chunk) {
            for s in 0..S {
                t[s] += c[s];
            }
        }
    }
    total
}

fn m_step<R: Real>(x: &Cloud<R>, resp: &Resp<R>, comps: &mut [Component<R>], reg: R) {
    let active: Vec<usize> = (0..comps.len()).filter(|&j| !comps[j].empty).collect();
    let first = weighted_sums(x, resp, &active, |c, r, _| R::mass_sums(c, r));
    let mut kept = Vec::new();
    for (&j, s) in active.iter().zip(first) {
        let mass = s[0];
        if mass.f64() < EMPTY_MASS {
            comps[j] = Component::empty(comps[j].mean(), reg);
        } else {
            kept.push((j, mass, [s[1] / mass, s[2] / mass, s[3] / mass]));
        }
    }
    let js: Vec<usize> = kept.iter().map(|k| k.0).collect();
    let second = weighted_sums(x, resp, &js, |c, r, i| R::scatter_sums(c, r, kept[i].2));
    for (&(j, mass, mean), s) in kept.iter().zip(second) {
        let mut cov = s.map(|v| v / mass);
        cov[0] += reg;
        cov[2] += reg;
        cov[5] += reg;
        let weight = mass / R::of(x.n as f64);
        comps[j] = Component::new(weight, mean, cov, reg, false);
    }
}

fn em_scene<R: Real>(
    x: &Cloud<R>,
    labels: &[u32],
    k: usize,
    ks: usize,
    p: &EmParams,
) -> (SceneFit<R>, Resp<R>) {
    let reg = R::of(p.reg_covar);
    let zero = R::of(0.0);
    let mut comps = vec![Component::new(zero, [zero; 3], [zero; 6], reg, false); k];
    // Padding past the scene's own components is empty from the start.
    for c in comps.iter_mut().skip(ks) {
        *c = Component::empty([zero; 3], reg);
    }
    let mut resp = Resp::one_hot(x, labels, k);
    m_step(x, &resp, &mut comps, reg);
    let (mut trace, mut converged) = (Vec::new(), false);
    while trace.len() < p.max_iter {
        let ll = e_step(x, &comps, &mut resp);
        m_step(x, &resp, &mut comps, reg);
        let change = trace.last().map(|&prev: &f64| (ll - prev).abs());
        trace.push(ll);
        if change.is_some_and(|c| c < p.tol) {
            converged = true;
            break;
        }
    }
    let loglik = e_step(x, &comps, &mut resp);
    let fit = SceneFit {
        comps,
        loglik,
        iterations: trace.len() as u32,
        converged,
        trace,
    };
    (fit, resp)
}

/// The native fit in arithmetic `R` (f32 is the `cpu` backend, f64 the reference).
pub fn fit_native<R: Real>(batch: &EmBatch, p: &EmParams) -> Mixtures {
    let centres = batch.centres();
    let mut out = Mixtures::empty(batch.scenes(), batch.k);
    // Each scene writes its responsibilities into its rows of the output, and its working
    // memory goes back to the allocator for the next scene.
    out.resp = vec![0.0; batch.points.len() * batch.k];
    let mut rows = Vec::with_capacity(batch.scenes());
    let mut rest = &mut out.resp[..];
    for s in 0..batch.scenes() {
        let (mine, after) = rest.split_at_mut((batch.offsets[s + 1] - batch.offsets[s]) * batch.k);
        rows.push(mine);
        rest = after;
    }
    let fits: Vec<SceneFit<R>> = rows
        .into_par_iter()
        .enumerate()
        .map(|(s, rows)| {
            let (lo, hi) = (batch.offsets[s], batch.offsets[s + 1]);
            let x = Cloud::new(&batch.points[lo..hi], centres[s]);
            let (fit, resp) = em_scene(&x, &batch.labels[lo..hi], batch.k, batch.scene_k(s), p);
            resp.point_major(&x, rows);
            fit
        })
        .collect();
    for (s, fit) in fits.into_iter().enumerate() {
        for (j, c) in fit.comps.iter().enumerate() {
            out.set(
                s,
                j,
                c.weight.f64(),
                c.mean().map(R::f64),
                c.cov.map(R::f64),
                c.empty,
                centres[s],
            );
        }
        out.loglik[s] = fit.loglik;
        out.iterations[s] = fit.iterations;
        out.converged[s] = fit.converged;
        out.trace[s] = fit.trace;
    }
    out
}
