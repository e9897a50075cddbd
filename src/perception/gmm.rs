//! Batched EM for full-covariance 3D Gaussian mixtures (SPEC section 4): `shaders/gmm.wgsl`
//! and its native twin, generic over f32 and f64 (the f64 run is the reference).
//!
//! scikit-learn's algorithm: responsibilities seeded one-hot from initial labels, an M-step,
//! then E-step / M-step pairs until the mean per-point log-likelihood changes by less than
//! `tol` or `max_iter` iterations ran; the parameters are those of the last M-step. Points are
//! centred per scene (f64 means) before fitting, covariances are two-pass centred, `reg_covar`
//! is added to their diagonals. A component whose responsibility mass falls under
//! [`EMPTY_MASS`] keeps weight 0 and covariance reg_covar I and is flagged; it stays empty.

pub use super::real::Real;
use crate::backend::Device;
use crate::error::{shape_err, Error, Result};
use crate::gpu::{Access, BufferRange, GpuContext, Kernel};
use crate::shaders;
use rayon::prelude::*;

/// Responsibility mass under which a component counts as empty.
pub const EMPTY_MASS: f64 = 1e-3;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EmParams {
    /// Added to covariance diagonals, squared input units (m^2 for clouds).
    pub reg_covar: f64,
    pub tol: f64,
    pub max_iter: usize,
}

impl EmParams {
    /// Each setting in its domain; an error names the one that is not.
    pub fn validate(&self) -> Result<()> {
        let msg = if !(self.reg_covar.is_finite() && self.reg_covar > 0.0) {
            format!("reg_covar {} must be finite and positive (a degenerate cluster has no other floor)", self.reg_covar)
        } else if !(self.tol.is_finite() && self.tol >= 0.0) {
            format!("tol {} must be finite and not negative", self.tol)
        } else if !(1..=100_000).contains(&self.max_iter) {
            format!("max_iter {}: 1 to 100000", self.max_iter)
        } else {
            return Ok(());
        };
        Err(Error::InvalidConfig(format!("EM: {msg}")))
    }
}

impl Default for EmParams {
    fn default() -> Self {
        Self {
            reg_covar: 1e-5,
            tol: 1e-3,
            max_iter: 100,
        }
    }
}

/// A batch of scenes: points sorted by scene, `offsets [B+1]` (scene s owns points
/// offsets[s]..offsets[s+1]), each point's initial component `labels` (within its scene, < k).
pub struct EmBatch<'a> {
    pub points: &'a [[f32; 3]],
    pub offsets: &'a [usize],
    pub labels: &'a [u32],
    /// K: components per scene (scene s uses 1 + its largest label; the rest are padding).
    pub k: usize,
}

/// Fitted mixtures, `[B, K, ..]`, in the input's units (centring undone).
#[derive(Clone, Debug, PartialEq)]
pub struct Mixtures {
    pub scenes: usize,
    pub k: usize,
    pub weights: Vec<f64>,
    pub means: Vec<[f64; 3]>,
    /// Row-major 3x3.
    pub covariances: Vec<[[f64; 3]; 3]>,
    /// Mean per-point log-likelihood under the final parameters.
    pub loglik: Vec<f64>,
    pub iterations: Vec<u32>,
    pub converged: Vec<bool>,
    /// Components that emptied (or never had a point), and the padding past a scene's own.
    pub empty: Vec<bool>,
    /// Responsibilities under the final parameters, `[P, K]`.
    pub resp: Vec<f32>,
    /// Mean log-likelihood after each E-step, per scene (native runs only; for tests).
    pub trace: Vec<Vec<f64>>,
}

/// The most scenes and components per scene one EM batch takes.
pub const MAX_SCENES: usize = 1 << 20;
pub const MAX_COMPONENTS: usize = 256;
/// The largest coordinate EM takes, metres.
pub const MAX_COORDINATE: f32 = 1e6;

/// The scene offsets `[B + 1]` of points whose scene ids `scene` `[P]` are sorted (B = 1 + the
/// largest id; a scene without points is empty), as [`EmBatch::offsets`] takes them; the error
/// names the first entry out of order.
pub fn scene_offsets(scene: &[u32]) -> std::result::Result<Vec<usize>, String> {
    if let Some(&s) = scene.iter().find(|&&s| s as usize >= MAX_SCENES) {
        return Err(format!("scene id {s}: at most {MAX_SCENES} scenes a batch"));
    }
    if let Some(i) = scene.windows(2).position(|w| w[0] > w[1]) {
        return Err(format!(
            "not sorted: entry {} is {} after {}",
            i + 1,
            scene[i + 1],
            scene[i]
        ));
    }
    let b = scene.last().map_or(0, |&s| s as usize + 1);
    let mut offsets = vec![0usize; b + 1];
    for &s in scene {
        offsets[s as usize + 1] += 1;
    }
    for s in 0..b {
        offsets[s + 1] += offsets[s];
    }
    Ok(offsets)
}

impl EmBatch<'_> {
    pub fn scenes(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    /// Checks that every coordinate is finite and within `MAX_COORDINATE`.
    pub fn check_points(&self) -> Result<()> {
        if let Some(i) = self
            .points
            .iter()
            .position(|x| !x.iter().all(|v| v.is_finite() && v.abs() <= MAX_COORDINATE))
        {
            return Err(shape_err!(
                "em",
                "point {i} is {:?} (coordinates finite, within {MAX_COORDINATE} m: squares of \
                 larger ones overflow f32 covariances)",
                self.points[i]
            ));
        }
        Ok(())
    }

    /// Checks offsets, labels, coordinates and sizes against the limits (`fit` calls it).
    pub fn check(&self) -> Result<()> {
        let p = self.points.len();
        if self.offsets.first() != Some(&0)
            || self.offsets.last() != Some(&p)
            || self.offsets.windows(2).any(|w| w[0] > w[1])
        {
            return Err(shape_err!(
                "em",
                "scene offsets must rise from 0 to the {p} points"
            ));
        }
        if self.labels.len() != p {
            return Err(shape_err!(
                "em",
                "{} labels for {p} points",
                self.labels.len()
            ));
        }
        if let Some(i) = self.labels.iter().position(|&l| l as usize >= self.k) {
            return Err(shape_err!(
                "em",
                "label {} of point {i} is not below K = {}",
                self.labels[i],
                self.k
            ));
        }
        self.check_points()?;
        if self.k > MAX_COMPONENTS {
            return Err(shape_err!(
                "em",
                "K = {}: at most {MAX_COMPONENTS} components a scene",
                self.k
            ));
        }
        Ok(())
    }

    /// Components scene s uses: 1 + its largest label (0 for a scene without points).
    fn scene_k(&self, s: usize) -> usize {
        self.labels[self.offsets[s]..self.offsets[s + 1]]
            .iter()
            .max()
            .map_or(0, |&l| l as usize + 1)
    }

    /// Per-scene means in f64, for centring.
    fn centres(&self) -> Vec<[f64; 3]> {
        (0..self.scenes())
            .map(|s| {
                let pts = &self.points[self.offsets[s]..self.offsets[s + 1]];
                let n = pts.len().max(1) as f64;
                std::array::from_fn(|a| pts.iter().map(|x| x[a] as f64).sum::<f64>() / n)
            })
            .collect()
    }
}

/// Fits every scene of `batch` on `dev`.
pub fn fit(dev: &Device, batch: &EmBatch, p: &EmParams) -> Result<Mixtures> {
    batch.check()?;
    p.validate()?;
    match dev {
        Device::Cpu(_) => Ok(fit_native::<f32>(batch, p)),
        Device::Gpu(ctx) => fit_gpu(ctx, batch, p),
    }
}

/// One component's parameters, as the kernel stores them.
#[derive(Clone, Copy, Debug)]
struct Component<R> {
    weight: R,
    mean: [R; 3],
    /// Lower triangle of L^-1: p00, p10, p11, p20, p21, p22.
    prec: [R; 6],
    log_norm: R,
    /// c00, c10, c11, c20, c21, c22.
    cov: [R; 6],
    empty: bool,
}

fn max<R: Real>(a: R, b: R) -> R {
    if a > b {
        a
    } else {
        b
    }
}

impl<R: Real> Component<R> {
    #[inline(always)]
    fn log_density(&self, x: &[R; 3]) -> R {
        let d = [
            x[0] - self.mean[0],
            x[1] - self.mean[1],
            x[2] - self.mean[2],
        ];
        let q = &self.prec;
        let y0 = q[0] * d[0];
        let y1 = q[1] * d[0] + q[2] * d[1];
        let y2 = q[3] * d[0] + q[4] * d[1] + q[5] * d[2];
        self.log_norm - R::of(0.5) * (y0 * y0 + y1 * y1 + y2 * y2)
    }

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
            R::of(-3.0e38)
        };
        Self {
            weight,
            mean,
            prec: [p00, p10, p11, p20, p21, p22],
            log_norm,
            cov,
            empty,
        }
    }
}

struct SceneFit<R> {
    comps: Vec<Component<R>>,
    resp: Vec<R>,
    loglik: f64,
    iterations: u32,
    converged: bool,
    trace: Vec<f64>,
}

/// Points whose log-densities are computed together (one vectorisable loop per component).
const BLOCK: usize = 8;

fn e_step<R: Real>(x: &[[R; 3]], comps: &[Component<R>], resp: &mut [R]) -> R {
    let k = comps.len();
    let zero = R::of(0.0);
    if k == 0 {
        // No components: `check` then admits no points either.
        return zero;
    }
    let live: Vec<usize> = (0..k).filter(|&j| comps[j].weight > zero).collect();
    let mut ld = vec![[zero; BLOCK]; live.len()];
    let mut total = zero;
    for (xb, rb) in x.chunks(BLOCK).zip(resp.chunks_mut(BLOCK * k)) {
        // The block's coordinates by axis (the last point repeats past the end), then each
        // live component's log-densities of all of them, in one loop LLVM vectorises.
        let xs: [[R; BLOCK]; 3] =
            std::array::from_fn(|a| std::array::from_fn(|p| xb[p.min(xb.len() - 1)][a]));
        for (l, &j) in ld.iter_mut().zip(&live) {
            for (p, v) in l.iter_mut().enumerate() {
                *v = comps[j].log_density(&[xs[0][p], xs[1][p], xs[2][p]]);
            }
        }
        for (p, row) in rb.chunks_exact_mut(k).enumerate() {
            row.fill(zero);
            let mut best = R::of(-3.0e38);
            for l in &ld {
                best = max(best, l[p]);
            }
            let mut sum = zero;
            for l in &ld {
                sum += (l[p] - best).exp_or_zero();
            }
            let lse = best + sum.ln();
            for (l, &j) in ld.iter().zip(&live) {
                row[j] = (l[p] - lse).exp_or_zero();
            }
            total += lse;
        }
    }
    total / R::of(x.len().max(1) as f64)
}

fn m_step<R: Real>(x: &[[R; 3]], resp: &[R], comps: &mut [Component<R>], reg: R) {
    let k = comps.len();
    let zero = R::of(0.0);
    for (j, c) in comps.iter_mut().enumerate() {
        let (mut mass, mut s) = (zero, [zero; 3]);
        for (i, xi) in x.iter().enumerate() {
            let r = resp[i * k + j];
            mass += r;
            for a in 0..3 {
                s[a] += r * xi[a];
            }
        }
        let empty = c.empty || mass.f64() < EMPTY_MASS;
        if empty {
            *c = Component::new(zero, c.mean, [reg, zero, reg, zero, zero, reg], reg, true);
            continue;
        }
        let mean = s.map(|v| v / mass);
        let mut cov = [zero; 6];
        for (i, xi) in x.iter().enumerate() {
            let r = resp[i * k + j];
            let d = [xi[0] - mean[0], xi[1] - mean[1], xi[2] - mean[2]];
            let terms = [
                d[0] * d[0],
                d[1] * d[0],
                d[1] * d[1],
                d[2] * d[0],
                d[2] * d[1],
                d[2] * d[2],
            ];
            for (acc, t) in cov.iter_mut().zip(terms) {
                *acc += r * t;
            }
        }
        let mut cov = cov.map(|v| v / mass);
        cov[0] += reg;
        cov[2] += reg;
        cov[5] += reg;
        *c = Component::new(mass / R::of(x.len() as f64), mean, cov, reg, false);
    }
}

fn em_scene<R: Real>(
    x: &[[R; 3]],
    labels: &[u32],
    k: usize,
    ks: usize,
    p: &EmParams,
) -> SceneFit<R> {
    let reg = R::of(p.reg_covar);
    let zero = R::of(0.0);
    let mut comps = vec![Component::new(zero, [zero; 3], [zero; 6], reg, false); k];
    let mut resp = vec![zero; x.len() * k];
    for (i, &l) in labels.iter().enumerate() {
        resp[i * k + l as usize] = R::of(1.0);
    }
    // Padding past the scene's own components is empty from the start.
    for c in comps.iter_mut().skip(ks) {
        c.empty = true;
    }
    m_step(x, &resp, &mut comps, reg);
    let (mut trace, mut converged) = (Vec::new(), false);
    while trace.len() < p.max_iter {
        let ll = e_step(x, &comps, &mut resp).f64();
        m_step(x, &resp, &mut comps, reg);
        let change = trace.last().map(|&prev: &f64| (ll - prev).abs());
        trace.push(ll);
        if change.is_some_and(|c| c < p.tol) {
            converged = true;
            break;
        }
    }
    let loglik = e_step(x, &comps, &mut resp).f64();
    SceneFit {
        comps,
        resp,
        loglik,
        iterations: trace.len() as u32,
        converged,
        trace,
    }
}

/// The native fit in arithmetic `R` (f32 is the `cpu` backend, f64 the reference).
pub fn fit_native<R: Real>(batch: &EmBatch, p: &EmParams) -> Mixtures {
    let centres = batch.centres();
    let fits: Vec<SceneFit<R>> = (0..batch.scenes())
        .into_par_iter()
        .map(|s| {
            let (lo, hi) = (batch.offsets[s], batch.offsets[s + 1]);
            let x: Vec<[R; 3]> = batch.points[lo..hi]
                .iter()
                .map(|v| std::array::from_fn(|a| R::of(v[a] as f64 - centres[s][a])))
                .collect();
            em_scene(&x, &batch.labels[lo..hi], batch.k, batch.scene_k(s), p)
        })
        .collect();
    let mut out = Mixtures::empty(batch.scenes(), batch.k);
    for (s, fit) in fits.into_iter().enumerate() {
        for (j, c) in fit.comps.iter().enumerate() {
            out.set(
                s,
                j,
                c.weight.f64(),
                c.mean.map(R::f64),
                c.cov.map(R::f64),
                c.empty,
                centres[s],
            );
        }
        out.loglik[s] = fit.loglik;
        out.iterations[s] = fit.iterations;
        out.converged[s] = fit.converged;
        out.trace[s] = fit.trace;
        out.resp.extend(fit.resp.iter().map(|r| r.f64() as f32));
    }
    out
}

impl Mixtures {
    fn empty(scenes: usize, k: usize) -> Self {
        Self {
            scenes,
            k,
            weights: vec![0.0; scenes * k],
            means: vec![[0.0; 3]; scenes * k],
            covariances: vec![[[0.0; 3]; 3]; scenes * k],
            loglik: vec![0.0; scenes],
            iterations: vec![0; scenes],
            converged: vec![false; scenes],
            empty: vec![true; scenes * k],
            resp: Vec::new(),
            trace: vec![Vec::new(); scenes],
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn set(
        &mut self,
        s: usize,
        j: usize,
        w: f64,
        mean: [f64; 3],
        c: [f64; 6],
        empty: bool,
        centre: [f64; 3],
    ) {
        let i = s * self.k + j;
        self.weights[i] = w;
        self.means[i] = std::array::from_fn(|a| mean[a] + centre[a]);
        self.covariances[i] = [[c[0], c[1], c[3]], [c[1], c[2], c[4]], [c[3], c[4], c[5]]];
        self.empty[i] = empty;
    }

    /// The component each point is most likely under (its hard assignment).
    pub fn hard_labels(&self) -> Vec<u32> {
        self.resp
            .chunks(self.k.max(1))
            .map(|r| {
                r.iter()
                    .enumerate()
                    .fold(
                        (0, f32::NEG_INFINITY),
                        |b, (j, &v)| if v > b.1 { (j, v) } else { b },
                    )
                    .0 as u32
            })
            .collect()
    }
}

static ESTEP: Kernel = Kernel {
    shader: &shaders::GMM,
    entry: "estep",
    bindings: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::ReadWrite,
        Access::ReadWrite,
    ],
};
static LOGLIK: Kernel = Kernel {
    entry: "loglik",
    ..ESTEP
};
static MSTEP: Kernel = Kernel {
    entry: "mstep",
    ..ESTEP
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    scenes: u32,
    k: u32,
    points: u32,
    final_pass: u32,
    reg_covar: f32,
    tol: f32,
    max_iter: u32,
    _pad: u32,
}

/// One component as `shaders/gmm.wgsl` stores it: five vec4 (its header comment), where
/// Sigma = L L^T, P = L^-1 and log_norm = ln weight - ln det L - 1.5 ln(2 pi).
#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct GpuComponent {
    weight: f32,
    mean: [f32; 3],
    /// p00, p10, p11, p20, p21, p22.
    precision: [f32; 6],
    log_norm: f32,
    /// Nonzero once the component emptied.
    empty: f32,
    /// c00, c10, c11, c20, c21, c22.
    covariance: [f32; 6],
    _pad: [f32; 2],
}

const _: () = assert!(std::mem::size_of::<GpuComponent>() == 5 * 16);

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct SceneState {
    phase: u32,
    iterations: u32,
    converged: u32,
    k: u32,
    ll: f32,
    prev: f32,
    final_ll: f32,
    _pad: f32,
}

/// Iterations recorded between two looks at the scenes' phases.
const ITERATIONS_PER_CHECK: usize = 8;

fn fit_gpu(ctx: &GpuContext, batch: &EmBatch, p: &EmParams) -> Result<Mixtures> {
    let (b, k, n) = (batch.scenes(), batch.k, batch.points.len());
    let centres = batch.centres();
    let mut points = Vec::with_capacity(n * 4);
    let mut scene_of = Vec::with_capacity(n);
    for s in 0..b {
        for x in &batch.points[batch.offsets[s]..batch.offsets[s + 1]] {
            points.extend((0..3).map(|a| (x[a] as f64 - centres[s][a]) as f32));
            points.push(0.0);
            scene_of.push(s as u32);
        }
    }
    let mut resp = vec![0f32; n * k];
    for (i, &l) in batch.labels.iter().enumerate() {
        resp[i * k + l as usize] = 1.0;
    }
    let offsets: Vec<u32> = batch.offsets.iter().map(|&o| o as u32).collect();
    let states: Vec<SceneState> = (0..b)
        .map(|s| SceneState {
            phase: 0,
            iterations: 0,
            converged: 0,
            k: batch.scene_k(s) as u32,
            ll: 0.0,
            prev: 0.0,
            final_ll: 0.0,
            _pad: 0.0,
        })
        .collect();
    let comps = vec![<GpuComponent as bytemuck::Zeroable>::zeroed(); b * k];
    for (what, bytes) in [
        ("points", n * 16),
        ("responsibilities", n * k * 4),
        ("components", b * k * std::mem::size_of::<GpuComponent>()),
    ] {
        if bytes as u64 > ctx.max_binding() {
            return Err(shape_err!(
                "em",
                "the batch's {what} take {bytes} bytes, over the adapter's binding limit of {}; split the batch",
                ctx.max_binding()
            ));
        }
    }
    let upload = |bytes: &[u8]| {
        let buf = ctx.upload(bytes);
        let range = BufferRange::whole(buf.buffer(), bytes.len() as u64);
        (buf, range)
    };
    let bufs = [
        upload(bytemuck::cast_slice(&points)),
        upload(bytemuck::cast_slice(&scene_of)),
        upload(bytemuck::cast_slice(&offsets)),
        upload(bytemuck::cast_slice(&comps)),
        upload(bytemuck::cast_slice(&resp)),
        upload(bytemuck::cast_slice(&vec![0f32; n])),
        upload(bytemuck::cast_slice(&states)),
    ];
    let ranges: Vec<BufferRange> = bufs.iter().map(|(_, r)| r.clone()).collect();
    let params = |final_pass: u32| Params {
        scenes: b as u32,
        k: k as u32,
        points: n as u32,
        final_pass,
        reg_covar: p.reg_covar as f32,
        tol: p.tol as f32,
        max_iter: p.max_iter as u32,
        _pad: 0,
    };
    let point_groups = ctx.grid((n as u32).div_ceil(256));
    let scene_groups = ctx.grid(b as u32);
    let comp_groups = ctx.grid((b * k) as u32);
    ctx.dispatch(&MSTEP, &params(0), &ranges, comp_groups);
    let read_states =
        || -> Result<Vec<SceneState>> { Ok(bytemuck::pod_collect_to_vec(&ctx.read(&ranges[6])?)) };
    let mut done = 0;
    while done <= p.max_iter {
        for _ in 0..ITERATIONS_PER_CHECK {
            ctx.dispatch(&ESTEP, &params(0), &ranges, point_groups);
            ctx.dispatch(&LOGLIK, &params(0), &ranges, scene_groups);
            ctx.dispatch(&MSTEP, &params(0), &ranges, comp_groups);
        }
        done += ITERATIONS_PER_CHECK;
        if read_states()?.iter().all(|s| s.phase != 0) {
            break;
        }
    }
    ctx.dispatch(&ESTEP, &params(1), &ranges, point_groups);
    ctx.dispatch(&LOGLIK, &params(1), &ranges, scene_groups);
    let states = read_states()?;
    let comps: Vec<GpuComponent> = bytemuck::pod_collect_to_vec(&ctx.read(&ranges[3])?);
    let mut out = Mixtures::empty(b, k);
    out.resp = bytemuck::pod_collect_to_vec(&ctx.read(&ranges[4])?);
    for s in 0..b {
        for j in 0..k {
            let c = &comps[s * k + j];
            let empty = c.empty != 0.0 || j >= states[s].k as usize;
            let (mean, cov) = (c.mean.map(f64::from), c.covariance.map(f64::from));
            out.set(s, j, c.weight as f64, mean, cov, empty, centres[s]);
        }
        out.loglik[s] = states[s].final_ll as f64;
        out.iterations[s] = states[s].iterations;
        out.converged[s] = states[s].converged != 0;
    }
    Ok(out)
}
