//! Batched EM for full-covariance 3D Gaussian mixtures (SPEC section 4): `shaders/gmm.wgsl`
//! and its native twin, generic over f32 and f64 (the f64 run is the reference).
//!
//! scikit-learn's algorithm: responsibilities seeded one-hot from initial labels, an M-step,
//! then E-step / M-step pairs until the mean per-point log-likelihood changes by less than
//! `tol` or `max_iter` iterations ran; the parameters are those of the last M-step. Points are
//! centred per scene (f64 means) before fitting, covariances are two-pass centred, `reg_covar`
//! is added to their diagonals. A component whose responsibility mass falls under
//! [`EMPTY_MASS`] keeps weight 0 and covariance reg_covar I and is flagged; it stays empty.

mod native;

pub use super::real::Real;
use crate::backend::Device;
use crate::error::{shape_err, Error, Result};
use crate::gpu::{Access, BufferRange, GpuContext, Kernel};
use crate::shaders;
pub use native::fit_native;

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
