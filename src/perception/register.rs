//! Camera pose refinement before fusion (`--register`): every frame of both stages aligned
//! with every frame that sees the same surfaces, so that noisy recorded poses do not turn the
//! whole room into change. Differencing compares each point with what the other stage's
//! frames saw at its place; a frame whose pose is 1 degree off moves its surfaces 5 cm at
//! 3 m, wider than the margins, and a room of such frames differs everywhere.
//!
//! The method is a joint point-to-plane alignment (a small bundle adjustment): each frame is
//! sampled on a pixel grid with normals; each pair of frames that overlap gives constraints
//! (a point of one frame projected into the other lands on a surface point there, and should
//! lie on its tangent plane); Gauss-Newton solves for all frames' small motions at once
//! (6 unknowns a frame, one dense system), with Huber weights against what moved between the
//! stages and a weak prior that keeps each pose near what was recorded. Pairs are associated
//! anew each iteration with a shrinking outlier threshold, and at the end all frames are
//! moved as one body to where the recorded poses are on average (the constraints fix poses
//! relative to each other only). Registering each frame alone against a model fused from
//! the others (KinectFusion's tracking; commit caa6499) measured worse at every pose and
//! depth noise (README, "Camera pose registration"): a frame moved alone corrects only what
//! its neighbours agree on, where the joint system moves all frames at once. The partner's surface is taken at the pixel of the projection, at full
//! resolution: snapping to its sample grid instead left 0.2 degrees of bias, and on 20 test
//! episodes that took clean-pose Success from 85% to 35%.
//!
//! Cost: host f64, 200 points a frame, 6 partners a frame, 7 iterations; the normal equations
//! (768 unknowns for 2 x 64 frames) are solved densely (`perception::linalg`: the pairs span
//! the whole walk, so the factor fills in whatever the order). `unshuffle bench register`
//! times it and measures the poses against the truth; on 2 cores (AMD EPYC, AVX2) it takes
//! 0.21-0.28 s an episode at 224 x 224. 800 points and 12 partners cost 1.0-1.4 s and were no
//! more accurate; leaving alone only directions under 0.3% of a frame's best (1% before)
//! halved what remains at 2 cm / 2 degrees.
//!
//! Measured on three validation rooms (`bench register`, the poses moved as one body onto
//! the truth, which registration cannot know and differencing does not need): 1 cm / 1 degree
//! of noise (1.24 degrees and 15.3 mm off on average) is brought to 0.03 degrees and 1.9 mm,
//! 2 cm / 2 degrees (2.49 degrees, 30.7 mm) to 0.05 degrees and 4.4 mm; clean poses move by
//! 0.01 degrees and 0.6 mm.

use super::linalg::{eigen6, solve};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use glam::{DMat3, DVec3};
use rayon::prelude::*;

/// Outlier thresholds of the Gauss-Newton iterations, metres: the first catches offsets of
/// a decimetre, the last fits to millimetres.
const THRESHOLDS: [f64; 7] = [0.2, 0.1, 0.05, 0.03, 0.02, 0.01, 0.01];
/// About this many points a frame is sampled to (a regular pixel grid).
const POINTS_PER_FRAME: usize = 200;
/// A frame is paired with at most this many others, those that see most of what it sees.
const PARTNERS: usize = 6;
/// ... and only with those that see at least this share of its points.
const MIN_OVERLAP: f64 = 0.2;
/// A frame's direction of motion whose information is under this share of its best
/// direction's is left alone.
const DEGENERATE: f64 = 0.003;
/// The largest step a frame takes in one iteration: radians and metres.
const MAX_TURN: f64 = 2.0 * std::f64::consts::PI / 180.0;
const MAX_SHIFT: f64 = 0.05;
/// Huber's threshold, metres: residuals beyond it weigh less (what moved between stages).
const HUBER: f64 = 0.01;
/// A point's weight: 1 / sigma^2 for sigma = 1 cm, shared by the `POINTS_PER_FRAME / 200`
/// points of a frame around it (neighbouring points' errors are not independent: a pose
/// error moves them alike), so that a frame counts as about 200 measurements against its
/// prior.
const SIGMA: f64 = 0.01;
const WEIGHT: f64 = 200.0 / (POINTS_PER_FRAME as f64 * SIGMA * SIGMA);
/// The prior's standard deviations on a frame's correction: a recorded pose is trusted to
/// about this much (weak against a frame's points; it decides only what they leave free).
const PRIOR_POSITION: f64 = 0.05;
const PRIOR_ANGLE: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// The rotation by the vector `w` (axis times angle, radians): Rodrigues' formula.
/// Written out rather than glam's `from_axis_angle`, whose (k k^T)(1 - cos) rounds otherwise.
fn exp_rotation(w: DVec3) -> DMat3 {
    let theta = w.length();
    if theta < 1e-12 {
        return DMat3::IDENTITY;
    }
    let k = w * (1.0 / theta);
    let (s, c) = theta.sin_cos();
    from_rows(std::array::from_fn(|r| {
        std::array::from_fn(|col| {
            let skew = [[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]][r][col];
            let id = if r == col { 1.0 } else { 0.0 };
            id * c + s * skew + (1.0 - c) * k[r] * k[col]
        })
    }))
}

/// The matrix with these rows (glam's are columns).
fn from_rows(rows: [[f64; 3]; 3]) -> DMat3 {
    DMat3::from_cols_array_2d(&rows).transpose()
}

/// The axis-angle vector of a rotation near the identity (exact for angles under 180 deg).
fn log_rotation(m: &DMat3) -> DVec3 {
    let at = |r: usize, c: usize| m.col(c)[r];
    let v = DVec3::new(
        at(2, 1) - at(1, 2),
        at(0, 2) - at(2, 0),
        at(1, 0) - at(0, 1),
    );
    let s = 0.5 * v.length();
    let c = 0.5 * (at(0, 0) + at(1, 1) + at(2, 2) - 1.0);
    let theta = s.atan2(c);
    if s < 1e-12 {
        return DVec3::ZERO;
    }
    v * (0.5 * theta / s)
}

/// A camera-to-world pose: world = r * camera + t (t is the camera's centre).
#[derive(Clone, Copy, Debug, PartialEq)]
struct Pose {
    r: DMat3,
    t: DVec3,
}

impl Pose {
    fn from_matrix(m: &[[f32; 4]; 4]) -> Self {
        Self {
            r: from_rows(std::array::from_fn(|i| {
                std::array::from_fn(|j| m[i][j] as f64)
            })),
            t: DVec3::from_array(std::array::from_fn(|i| m[i][3] as f64)),
        }
    }

    fn matrix(&self) -> [[f32; 4]; 4] {
        let mut m = [[0.0f32; 4]; 4];
        for i in 0..3 {
            for j in 0..3 {
                m[i][j] = self.r.col(j)[i] as f32;
            }
            m[i][3] = self.t[i] as f32;
        }
        m[3][3] = 1.0;
        m
    }

    fn apply(&self, p: DVec3) -> DVec3 {
        self.r * p + self.t
    }
}

/// A frame: its depth image, and a sample of it on a pixel grid (every `stride` pixels):
/// per grid cell the point and normal (camera frame, normals facing the camera), `None`
/// where the depth is missing or at an edge.
struct FramePoints<'a> {
    depth: &'a [f32],
    width: usize,
    height: usize,
    /// Per column and per row, the camera-frame x and y of a pixel centre's ray at unit depth.
    rays: [Vec<f64>; 2],
    cells: Vec<Option<(DVec3, DVec3)>>,
}

/// Neighbours this many pixels away give a point's normal.
const NORMAL_SPAN: usize = 2;

impl FramePoints<'_> {
    fn points(&self) -> impl Iterator<Item = &(DVec3, DVec3)> {
        self.cells.iter().flatten()
    }

    fn point(&self, u: usize, v: usize) -> Option<DVec3> {
        let d = self.depth[v * self.width + u] as f64;
        (d.is_finite() && d > 0.0).then(|| DVec3::new(self.rays[0][u] * d, self.rays[1][v] * d, d))
    }

    /// Pixel (u, v)'s point and normal, from its neighbours `NORMAL_SPAN` away; none at a
    /// depth edge (a neighbour more than 5% nearer or farther) or the image's border.
    fn surface(&self, u: usize, v: usize) -> Option<(DVec3, DVec3)> {
        let s = NORMAL_SPAN;
        if u < s || v < s || u + s >= self.width || v + s >= self.height {
            return None;
        }
        let p = self.point(u, v)?;
        let r = self.point(u + s, v)?;
        let l = self.point(u - s, v)?;
        let d = self.point(u, v + s)?;
        let t = self.point(u, v - s)?;
        if [r, l, d, t].iter().any(|q| (q.z - p.z).abs() > 0.05 * p.z) {
            return None;
        }
        let n = (r - l).cross(t - d);
        let len = n.length();
        (len > 1e-12).then(|| (p, n * (if n.dot(p) > 0.0 { -1.0 } else { 1.0 } / len)))
    }

    /// The surface at the pixel holding image position (u, v) (pixel centres at + 0.5).
    fn at(&self, u: f64, v: f64) -> Option<(DVec3, DVec3)> {
        if u < 0.0 || v < 0.0 || u >= self.width as f64 || v >= self.height as f64 {
            return None;
        }
        self.surface(u as usize, v as usize)
    }
}

/// Frame `f` and its sample every `stride` pixels, about `POINTS_PER_FRAME` points.
fn frame_points<'a>(frames: &'a StageFrames, f: usize, intr: &Intrinsics) -> FramePoints<'a> {
    let (w, h) = (frames.width, frames.height);
    let stride = (((w * h) as f64 / POINTS_PER_FRAME as f64).sqrt() as usize).max(1);
    let mut fp = FramePoints {
        depth: &frames.depth[f * w * h..(f + 1) * w * h],
        width: w,
        height: h,
        rays: [
            (0..w)
                .map(|u| (u as f64 + 0.5 - intr.cx) / intr.fx)
                .collect(),
            (0..h)
                .map(|v| -(v as f64 + 0.5 - intr.cy) / intr.fy)
                .collect(),
        ],
        cells: Vec::new(),
    };
    let (columns, rows) = (w / stride, h / stride);
    fp.cells = (0..rows * columns)
        .map(|i| {
            fp.surface(
                stride / 2 + stride * (i % columns),
                stride / 2 + stride * (i / columns),
            )
        })
        .collect();
    fp
}

/// Where frame `b` (pose `pb`) saw the world point `x`: its surface point and normal
/// there, world frame, if `x` projects into its image onto a surface.
fn seen(x: DVec3, fb: &FramePoints<'_>, pb: &Pose, intr: &Intrinsics) -> Option<(DVec3, DVec3)> {
    let c = pb.r.transpose() * (x - pb.t);
    if c.z < 0.1 {
        return None;
    }
    let u = c.x / c.z * intr.fx + intr.cx;
    let v = intr.cy - c.y / c.z * intr.fy;
    let (q, n) = fb.at(u, v)?;
    Some((pb.apply(q), pb.r * n))
}

/// The frames each frame is paired with: those that see the same surfaces (within 0.3 m) for
/// at least `MIN_OVERLAP` of its points (every fourth tested), the `PARTNERS` best. Pairs are
/// kept once, from the lower index.
fn partners(points: &[FramePoints<'_>], poses: &[Pose], intr: &Intrinsics) -> Vec<Vec<usize>> {
    (0..points.len())
        .into_par_iter()
        .map(|a| {
            let sample: Vec<DVec3> = points[a]
                .points()
                .step_by(4)
                .map(|(p, _)| poses[a].apply(*p))
                .collect();
            let mut share: Vec<(usize, f64)> = (a + 1..points.len())
                .map(|b| {
                    let hits = sample
                        .iter()
                        .filter(|&&x| {
                            seen(x, &points[b], &poses[b], intr)
                                .is_some_and(|(q, _)| (x - q).length() < 0.3)
                        })
                        .count();
                    (b, hits as f64 / sample.len().max(1) as f64)
                })
                .filter(|&(_, s)| s >= MIN_OVERLAP)
                .collect();
            share.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
            share.truncate(PARTNERS);
            share.into_iter().map(|(b, _)| b).collect()
        })
        .collect()
}

/// The normal equations of one pair (a, b): [a's 6 unknowns, b's 6] (12 x 12, and the
/// gradient), from a's points against b's surfaces and b's against a's.
fn pair_system(
    (a, b): (usize, usize),
    points: &[FramePoints<'_>],
    poses: &[Pose],
    intr: &Intrinsics,
    threshold: f64,
) -> ([[f64; 12]; 12], [f64; 12]) {
    let mut h = [[0.0f64; 12]; 12];
    let mut g = [0.0f64; 12];
    for (from, to, sign) in [(a, b, 1.0), (b, a, -1.0)] {
        let (pf, pt) = (&poses[from], &poses[to]);
        for (p, n_own) in points[from].points() {
            let x = pf.apply(*p);
            let Some((q, n)) = seen(x, &points[to], pt, intr) else {
                continue;
            };
            // The same surface, seen from both: normals within 30 degrees.
            let r = n.dot(x - q);
            if r.abs() > threshold || n.dot(pf.r * *n_own) < 0.87 {
                continue;
            }
            let weight = if r.abs() <= HUBER {
                1.0
            } else {
                HUBER / r.abs()
            } * WEIGHT;
            let (ja, jb) = ((x - pf.t).cross(n), (q - pt.t).cross(n));
            // r grows with `from`'s motion, shrinks with `to`'s; `sign` puts them in (a, b).
            let j_from = [ja.x, ja.y, ja.z, n.x, n.y, n.z];
            let j_to = [-jb.x, -jb.y, -jb.z, -n.x, -n.y, -n.z];
            let (ja, jb) = if sign > 0.0 {
                (j_from, j_to)
            } else {
                (j_to, j_from)
            };
            let j: [f64; 12] = std::array::from_fn(|i| if i < 6 { ja[i] } else { jb[i - 6] });
            // The whole square, not the lower triangle: rows of 12 vectorise.
            for i in 0..12 {
                let wj = weight * j[i];
                g[i] += wj * r;
                for k in 0..12 {
                    h[i][k] += wj * j[k];
                }
            }
        }
    }
    (h, g)
}

/// One Gauss-Newton step of every frame at once: each moves by exp(w) (x - c) + c + v about
/// its camera centre c, (w, v) solving the pairs' normal equations plus the prior on its
/// correction from the recorded pose.
fn step(
    pairs: &[(usize, usize)],
    points: &[FramePoints<'_>],
    poses: &[Pose],
    recorded: &[Pose],
    intr: &Intrinsics,
    threshold: f64,
) -> Vec<Pose> {
    let n = 6 * poses.len();
    let systems: Vec<_> = pairs
        .par_iter()
        .map(|&pair| pair_system(pair, points, poses, intr, threshold))
        .collect();
    let mut h = vec![0.0f64; n * n];
    let mut g = vec![0.0f64; n];
    for (&(a, b), (ph, pg)) in pairs.iter().zip(&systems) {
        let at = |i: usize| if i < 6 { 6 * a + i } else { 6 * b + i - 6 };
        for i in 0..12 {
            g[at(i)] -= pg[i];
            for k in 0..12 {
                h[at(i) * n + at(k)] += ph[i][k];
            }
        }
    }
    // Each frame's own information from the data, before the prior: its update is kept only
    // along the directions it constrains (a frame facing one wall cannot say how far along
    // it it stands, and an outlier or two would decide it).
    let constrained: Vec<Vec<[f64; 6]>> = (0..poses.len())
        .map(|f| {
            let block: [[f64; 6]; 6] =
                std::array::from_fn(|i| std::array::from_fn(|k| h[(6 * f + i) * n + 6 * f + k]));
            let (values, vectors) = eigen6(&block);
            let top = values.iter().cloned().fold(0.0, f64::max);
            (0..6)
                .filter(|&i| values[i] > DEGENERATE * top)
                .map(|i| vectors[i])
                .collect()
        })
        .collect();
    let (pa, pv) = (PRIOR_ANGLE.powi(-2), PRIOR_POSITION.powi(-2));
    for (f, (pose, rec)) in poses.iter().zip(recorded).enumerate() {
        let w0 = log_rotation(&(pose.r * rec.r.transpose()));
        let v0 = pose.t - rec.t;
        for i in 0..3 {
            h[(6 * f + i) * n + 6 * f + i] += pa;
            g[6 * f + i] -= pa * w0[i];
            h[(6 * f + 3 + i) * n + 6 * f + 3 + i] += pv;
            g[6 * f + 3 + i] -= pv * v0[i];
        }
    }
    if solve(&mut h, &mut g).is_none() {
        return poses.to_vec();
    }
    poses
        .iter()
        .enumerate()
        .map(|(f, p)| {
            // A trust region: a frame seen along few directions may still be asked to move
            // far along the others; it moves at most so far an iteration.
            let clamp = |v: DVec3, max: f64| v * (max / v.length().max(1e-30)).min(1.0);
            let mut d = [0.0f64; 6];
            for e in &constrained[f] {
                let along: f64 = (0..6).map(|i| e[i] * g[6 * f + i]).sum();
                for i in 0..6 {
                    d[i] += along * e[i];
                }
            }
            let w = clamp(DVec3::new(d[0], d[1], d[2]), MAX_TURN);
            let v = clamp(DVec3::new(d[3], d[4], d[5]), MAX_SHIFT);
            Pose {
                r: exp_rotation(w) * p.r,
                t: p.t + v,
            }
        })
        .collect()
}

/// `poses` moved as one rigid body to where the recorded ones are on average: the pairs fix
/// the frames' poses relative to each other, not where the room is, and zero-mean noise
/// leaves the recorded poses' mean at the truth. The motion is the mean of the frames'
/// corrections (recorded pose times registered inverse), taken about the mean camera centre.
fn regauge(poses: &[Pose], recorded: &[Pose]) -> Vec<Pose> {
    let n = poses.len().max(1) as f64;
    let centre = poses.iter().fold(DVec3::ZERO, |s, p| s + p.t) * (1.0 / n);
    let (mut w, mut v) = (DVec3::ZERO, DVec3::ZERO);
    for (p, r) in poses.iter().zip(recorded) {
        let turn = r.r * p.r.transpose();
        w += log_rotation(&turn);
        v += (r.t - centre) - turn * (p.t - centre);
    }
    let (turn, shift) = (exp_rotation(w * (1.0 / n)), v * (1.0 / n));
    poses
        .iter()
        .map(|p| Pose {
            r: turn * p.r,
            t: turn * (p.t - centre) + centre + shift,
        })
        .collect()
}

/// Every frame's pose after the Gauss-Newton iterations (one a threshold).
fn refine(points: &[FramePoints<'_>], recorded: &[Pose], intr: &Intrinsics) -> Vec<Pose> {
    let pairs: Vec<(usize, usize)> = partners(points, recorded, intr)
        .into_iter()
        .enumerate()
        .flat_map(|(a, bs)| bs.into_iter().map(move |b| (a, b)))
        .collect();
    let mut poses = recorded.to_vec();
    for threshold in THRESHOLDS {
        poses = step(&pairs, points, &poses, recorded, intr, threshold);
    }
    regauge(&poses, recorded)
}

/// Refined camera-to-world poses of both stages' frames (`stages[s].poses`' order).
pub fn register(stages: [&StageFrames; 2], intr: &Intrinsics) -> [Vec<[[f32; 4]; 4]>; 2] {
    let frames: Vec<(usize, usize)> = (0..2)
        .flat_map(|s| (0..stages[s].frames).map(move |f| (s, f)))
        .collect();
    let points: Vec<FramePoints> = frames
        .par_iter()
        .map(|&(s, f)| frame_points(stages[s], f, intr))
        .collect();
    let recorded: Vec<Pose> = frames
        .iter()
        .map(|&(s, f)| Pose::from_matrix(&stages[s].poses[f]))
        .collect();
    let poses = refine(&points, &recorded, intr);
    let mut out = [Vec::new(), Vec::new()];
    for (&(s, _), pose) in frames.iter().zip(&poses) {
        out[s].push(pose.matrix());
    }
    out
}

/// `poses` (camera to world) moved as one rigid body to where `reference` is on average: what
/// registration cannot know (where the whole room is) taken from the reference, so that the
/// remaining errors against it are those of the poses relative to each other.
pub fn common_motion_removed(
    poses: &[[[f32; 4]; 4]],
    reference: &[[[f32; 4]; 4]],
) -> Vec<[[f32; 4]; 4]> {
    let of = |m: &[[[f32; 4]; 4]]| m.iter().map(Pose::from_matrix).collect::<Vec<_>>();
    regauge(&of(poses), &of(reference))
        .iter()
        .map(Pose::matrix)
        .collect()
}

/// Rotation angle (degrees) and centre distance (metres) between two camera-to-world poses:
/// the angle of A B^T from its trace and skew part (atan2, exact near zero).
pub fn pose_error(a: &[[f32; 4]; 4], b: &[[f32; 4]; 4]) -> (f64, f64) {
    let r = |m: &[[f32; 4]; 4], i: usize, j: usize| m[i][j] as f64;
    let ab = |i: usize, j: usize| (0..3).map(|k| r(a, i, k) * r(b, j, k)).sum::<f64>();
    let skew = [
        ab(2, 1) - ab(1, 2),
        ab(0, 2) - ab(2, 0),
        ab(1, 0) - ab(0, 1),
    ];
    let s = 0.5 * skew.iter().map(|v| v * v).sum::<f64>().sqrt();
    let c = 0.5 * (ab(0, 0) + ab(1, 1) + ab(2, 2) - 1.0);
    let d = (0..3)
        .map(|i| (r(a, i, 3) - r(b, i, 3)).powi(2))
        .sum::<f64>();
    (s.atan2(c).to_degrees(), d.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rotations_round_trip() {
        for w in [[0.01, -0.02, 0.03], [0.0, 0.0, 0.0], [0.5, 0.1, -0.3]] {
            let back = log_rotation(&exp_rotation(DVec3::from_array(w)));
            assert!(
                (0..3).all(|i| (back[i] - w[i]).abs() < 1e-12),
                "{w:?} -> {back:?}"
            );
        }
    }
}
