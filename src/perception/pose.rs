//! What both pose registrations (`perception::register`) share: rigid poses and their small
//! motions, each frame's sample of points with normals, where another frame saw a world
//! point, the Gauss-Newton step's settings and trust region, and the gauge (where the whole
//! room is, which no registration can know, taken from the recorded poses).

use super::linalg::eigen6;
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use glam::{DMat3, DVec3};
use rayon::prelude::*;

/// About this many points a frame is sampled to (a regular pixel grid).
pub(super) const POINTS_PER_FRAME: usize = 200;
/// A frame's direction of motion whose information is under this share of its best
/// direction's is left alone.
const DEGENERATE: f64 = 0.003;
/// The largest step a frame takes in one iteration: radians and metres.
const MAX_TURN: f64 = 2.0 * std::f64::consts::PI / 180.0;
const MAX_SHIFT: f64 = 0.05;
/// Huber's threshold, metres: residuals beyond it weigh less (what moved between stages).
pub(super) const HUBER: f64 = 0.01;
/// A point's weight: 1 / sigma^2 for sigma = 1 cm, shared by the `POINTS_PER_FRAME / 200`
/// points of a frame around it (neighbouring points' errors are not independent: a pose
/// error moves them alike), so that a frame counts as about 200 measurements against its
/// prior.
const SIGMA: f64 = 0.01;
pub(super) const WEIGHT: f64 = 200.0 / (POINTS_PER_FRAME as f64 * SIGMA * SIGMA);
/// The prior's standard deviations on a frame's correction: a recorded pose is trusted to
/// about this much (weak against a frame's points; it decides only what they leave free).
const PRIOR_POSITION: f64 = 0.05;
const PRIOR_ANGLE: f64 = 5.0 * std::f64::consts::PI / 180.0;

/// The rotation by the vector `w` (axis times angle, radians): Rodrigues' formula.
/// Written out rather than glam's `from_axis_angle`, whose (k k^T)(1 - cos) rounds otherwise.
pub(super) fn exp_rotation(w: DVec3) -> DMat3 {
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
pub(super) fn log_rotation(m: &DMat3) -> DVec3 {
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
pub(super) struct Pose {
    pub(super) r: DMat3,
    pub(super) t: DVec3,
}

impl Pose {
    pub(super) fn from_matrix(m: &[[f32; 4]; 4]) -> Self {
        Self {
            r: from_rows(std::array::from_fn(|i| {
                std::array::from_fn(|j| m[i][j] as f64)
            })),
            t: DVec3::from_array(std::array::from_fn(|i| m[i][3] as f64)),
        }
    }

    pub(super) fn matrix(&self) -> [[f32; 4]; 4] {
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

    pub(super) fn apply(&self, p: DVec3) -> DVec3 {
        self.r * p + self.t
    }
}

/// A frame: its depth image, and a sample of it on a pixel grid (every `stride` pixels):
/// per grid cell the point and normal (camera frame, normals facing the camera), `None`
/// where the depth is missing or at an edge.
pub(super) struct FramePoints<'a> {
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
    pub(super) fn points(&self) -> impl Iterator<Item = &(DVec3, DVec3)> {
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
pub(super) fn frame_points<'a>(
    frames: &'a StageFrames,
    f: usize,
    intr: &Intrinsics,
) -> FramePoints<'a> {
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
pub(super) fn seen(
    x: DVec3,
    fb: &FramePoints<'_>,
    pb: &Pose,
    intr: &Intrinsics,
) -> Option<(DVec3, DVec3)> {
    let c = pb.r.transpose() * (x - pb.t);
    if c.z < 0.1 {
        return None;
    }
    let u = c.x / c.z * intr.fx + intr.cx;
    let v = intr.cy - c.y / c.z * intr.fy;
    let (q, n) = fb.at(u, v)?;
    Some((pb.apply(q), pb.r * n))
}

/// Per frame, the others that see the same surfaces (within 0.3 m) for at least `min_share`
/// of its points (every fourth tested), the `most` best, best first; with `later_only`, only
/// those of higher index (each pair once).
pub(super) fn overlapping(
    points: &[FramePoints<'_>],
    poses: &[Pose],
    intr: &Intrinsics,
    min_share: f64,
    most: usize,
    later_only: bool,
) -> Vec<Vec<usize>> {
    (0..points.len())
        .into_par_iter()
        .map(|a| {
            let sample: Vec<DVec3> = points[a]
                .points()
                .step_by(4)
                .map(|(p, _)| poses[a].apply(*p))
                .collect();
            let first = if later_only { a + 1 } else { 0 };
            let mut share: Vec<(usize, f64)> = (first..points.len())
                .filter(|&b| b != a)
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
                .filter(|&(_, s)| s >= min_share)
                .collect();
            share.sort_by(|x, y| y.1.total_cmp(&x.1).then(x.0.cmp(&y.0)));
            share.truncate(most);
            share.into_iter().map(|(b, _)| b).collect()
        })
        .collect()
}

/// The directions of a frame's motion its own data constrain: the eigenvectors of its 6 x 6
/// information (before the prior) whose value is at least `DEGENERATE` of the largest. A
/// frame facing one wall cannot say how far along it it stands, and an outlier or two would
/// decide it; its update is kept only along these.
pub(super) fn constrained(information: &[[f64; 6]; 6]) -> Vec<[f64; 6]> {
    let (values, vectors) = eigen6(information);
    let top = values.iter().cloned().fold(0.0, f64::max);
    (0..6)
        .filter(|&i| values[i] > DEGENERATE * top)
        .map(|i| vectors[i])
        .collect()
}

/// The prior on a frame's correction from its recorded pose, in its unknowns (turn, then
/// shift): the diagonal information and the gradient's negative at `pose`.
pub(super) fn prior(pose: &Pose, recorded: &Pose) -> ([f64; 6], [f64; 6]) {
    let w0 = log_rotation(&(pose.r * recorded.r.transpose()));
    let v0 = pose.t - recorded.t;
    let (pa, pv) = (PRIOR_ANGLE.powi(-2), PRIOR_POSITION.powi(-2));
    (
        [pa, pa, pa, pv, pv, pv],
        std::array::from_fn(|i| if i < 3 { -pa * w0[i] } else { -pv * v0[i - 3] }),
    )
}

/// `pose` moved by the step `d` (turn about its camera centre, then shift) kept along the
/// `constrained` directions alone and, as a trust region, at most `MAX_TURN` and `MAX_SHIFT`:
/// a frame seen along few directions may still be asked to move far along the others.
pub(super) fn moved(pose: &Pose, d: &[f64; 6], constrained: &[[f64; 6]]) -> Pose {
    let clamp = |v: DVec3, max: f64| v * (max / v.length().max(1e-30)).min(1.0);
    let mut kept = [0.0f64; 6];
    for e in constrained {
        let along: f64 = (0..6).map(|i| e[i] * d[i]).sum();
        for i in 0..6 {
            kept[i] += along * e[i];
        }
    }
    let w = clamp(DVec3::new(kept[0], kept[1], kept[2]), MAX_TURN);
    let v = clamp(DVec3::new(kept[3], kept[4], kept[5]), MAX_SHIFT);
    Pose {
        r: exp_rotation(w) * pose.r,
        t: pose.t + v,
    }
}

/// `poses` moved as one rigid body to where the recorded ones are on average: registration fixes
/// the frames' poses relative to each other, not where the room is, and zero-mean noise
/// leaves the recorded poses' mean at the truth. The motion is the mean of the frames'
/// corrections (recorded pose times registered inverse), taken about the mean camera centre.
pub(super) fn regauge(poses: &[Pose], recorded: &[Pose]) -> Vec<Pose> {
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
