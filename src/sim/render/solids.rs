//! The renderer's solids: boxes and upright cylinders in their local frames, hit exactly,
//! and the bounding-volume hierarchy over them.

use crate::scene::geometry::OrientedBox;
use crate::sim::catalog::Shape;

/// One solid of the scene, with its local frame precomputed.
#[derive(Clone, Debug)]
pub(super) struct Primitive {
    pub(super) shape: Shape,
    pub(super) center: [f64; 3],
    /// sin and cos of the yaw.
    pub(super) sin: f64,
    pub(super) cos: f64,
    pub(super) half: [f64; 3],
    pub(super) colour: [f32; 3],
    pub(super) id: u32,
    /// Axis-aligned bounds (min, max).
    pub(super) lo: [f64; 3],
    pub(super) hi: [f64; 3],
}

impl Primitive {
    pub(super) fn new(shape: Shape, b: OrientedBox, colour: [f32; 3], id: u32) -> Self {
        let mut lo = [f64::INFINITY; 3];
        let mut hi = [f64::NEG_INFINITY; 3];
        for p in b.corners() {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let (sin, cos) = b.yaw.to_radians().sin_cos();
        Self {
            shape,
            center: b.center,
            sin,
            cos,
            half: b.size.map(|v| v / 2.0),
            colour,
            id,
            lo,
            hi,
        }
    }

    /// World vector v in the local frame: rotated by -yaw.
    fn to_local(&self, v: [f64; 3]) -> [f64; 3] {
        let (s, c) = (self.sin, self.cos);
        [v[0] * c - v[2] * s, v[1], v[0] * s + v[2] * c]
    }

    /// A ray origin o in the local frame: translated, then rotated by -yaw.
    pub(super) fn local_origin(&self, o: [f64; 3]) -> [f64; 3] {
        self.to_local([
            o[0] - self.center[0],
            o[1] - self.center[1],
            o[2] - self.center[2],
        ])
    }

    /// The nearest hit distance along the ray (origin `lo` in the local frame, world
    /// direction d) below `t_max`, and the world normal there.
    #[inline]
    pub(super) fn hit(&self, lo: [f64; 3], d: [f64; 3], t_max: f64) -> Option<(f64, [f64; 3])> {
        let (s, c) = (self.sin, self.cos);
        let ld = self.to_local(d);
        let half = self.half;
        let (t, n) = match self.shape {
            Shape::Box => {
                let (mut t0, mut t1, mut axis, mut sign) = (1e-9, t_max, 0, 0.0);
                for a in 0..3 {
                    if ld[a].abs() < 1e-15 {
                        if lo[a].abs() > half[a] {
                            return None;
                        }
                        continue;
                    }
                    let (mut ta, mut tb) = ((-half[a] - lo[a]) / ld[a], (half[a] - lo[a]) / ld[a]);
                    let mut sg = -1.0;
                    if ta > tb {
                        std::mem::swap(&mut ta, &mut tb);
                        sg = 1.0;
                    }
                    if ta > t0 {
                        t0 = ta;
                        axis = a;
                        sign = sg;
                    }
                    t1 = t1.min(tb);
                    if t0 > t1 {
                        return None;
                    }
                }
                if sign == 0.0 {
                    return None; // origin inside the box
                }
                let mut n = [0.0; 3];
                n[axis] = sign;
                (t0, n)
            }
            Shape::Cylinder => {
                let r = half[0];
                let mut best: Option<(f64, [f64; 3])> = None;
                // The side: (x + t dx)^2 + (z + t dz)^2 = r^2.
                let a = ld[0] * ld[0] + ld[2] * ld[2];
                if a > 1e-15 {
                    let b = lo[0] * ld[0] + lo[2] * ld[2];
                    let cc = lo[0] * lo[0] + lo[2] * lo[2] - r * r;
                    let disc = b * b - a * cc;
                    if disc >= 0.0 {
                        let t = (-b - disc.sqrt()) / a;
                        let y = lo[1] + t * ld[1];
                        if t > 1e-9 && t < t_max && y.abs() <= half[1] {
                            let (x, z) = (lo[0] + t * ld[0], lo[2] + t * ld[2]);
                            best = Some((t, [x / r, 0.0, z / r]));
                        }
                    }
                }
                // The caps.
                if ld[1].abs() > 1e-15 {
                    for (cap, ny) in [(half[1], 1.0), (-half[1], -1.0)] {
                        let t = (cap - lo[1]) / ld[1];
                        let (x, z) = (lo[0] + t * ld[0], lo[2] + t * ld[2]);
                        if t > 1e-9
                            && t < t_max
                            && x * x + z * z <= r * r
                            && best.is_none_or(|(bt, _)| t < bt)
                        {
                            best = Some((t, [0.0, ny, 0.0]));
                        }
                    }
                }
                best?
            }
        };
        if t >= t_max {
            return None;
        }
        // Back to the world frame: rotate by +yaw.
        Some((t, [n[0] * c + n[2] * s, n[1], -n[0] * s + n[2] * c]))
    }
}

/// A bounding-volume hierarchy node: a leaf holds primitives `start..start + count`.
#[derive(Clone, Debug)]
pub(super) struct Node {
    pub(super) lo: [f64; 3],
    pub(super) hi: [f64; 3],
    /// Leaf: first primitive; inner: index of the left child.
    pub(super) start: usize,
    /// Primitives of a leaf; 0 for inner nodes.
    pub(super) count: usize,
    /// Inner: index of the right child.
    pub(super) right: usize,
}

/// Largest leaf the hierarchy keeps, and the cost of visiting a node relative to testing one
/// primitive (surface-area heuristic).
const LEAF: usize = 4;
/// The traversal's stack: deep enough for the hierarchy `build` makes (it halves below 40).
pub(super) const STACK: usize = 64;
const TRAVERSAL_COST: f64 = 1.0;

fn half_area(lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    let e = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
}

/// Builds the subtree over `prims` (placed from `offset`) and returns its node index. Splits
/// where the surface-area heuristic is cheapest, over the primitives sorted by centre along
/// each axis: a room's furniture is many small boxes (drawer trays, doors) beside a few large
/// ones, which a median split handles poorly.
pub(super) fn build(
    prims: &mut [Primitive],
    offset: usize,
    depth: usize,
    nodes: &mut Vec<Node>,
) -> usize {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in prims.iter() {
        for a in 0..3 {
            lo[a] = lo[a].min(p.lo[a]);
            hi[a] = hi[a].max(p.hi[a]);
        }
    }
    let index = nodes.len();
    nodes.push(Node {
        lo,
        hi,
        start: offset,
        count: prims.len(),
        right: 0,
    });
    let n = prims.len();
    if n <= 2 {
        return index;
    }
    let centre = |p: &Primitive, axis: usize| p.lo[axis] + p.hi[axis];
    // The cheapest (cost, axis, split) over the three axes.
    let mut best: Option<(f64, usize, usize)> = None;
    let mut right_area = vec![0.0; n];
    for axis in 0..3 {
        prims.sort_by(|p, q| centre(p, axis).total_cmp(&centre(q, axis)));
        let (mut rlo, mut rhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for i in (1..n).rev() {
            for a in 0..3 {
                rlo[a] = rlo[a].min(prims[i].lo[a]);
                rhi[a] = rhi[a].max(prims[i].hi[a]);
            }
            right_area[i] = half_area(&rlo, &rhi);
        }
        let (mut llo, mut lhi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for i in 1..n {
            for a in 0..3 {
                llo[a] = llo[a].min(prims[i - 1].lo[a]);
                lhi[a] = lhi[a].max(prims[i - 1].hi[a]);
            }
            let cost = half_area(&llo, &lhi) * i as f64 + right_area[i] * (n - i) as f64;
            if best.is_none_or(|(c, _, _)| cost < c) {
                best = Some((cost, axis, i));
            }
        }
    }
    let area = half_area(&lo, &hi).max(1e-12);
    let Some((cost, axis, mid)) = best else {
        return index;
    };
    if n <= LEAF && TRAVERSAL_COST + cost / area >= n as f64 {
        return index;
    }
    // Deep down (the traversal stack holds `STACK`), halve instead.
    let mid = if depth >= 40 { n / 2 } else { mid };
    prims.sort_by(|p, q| centre(p, axis).total_cmp(&centre(q, axis)));
    let (left, right) = prims.split_at_mut(mid);
    let l = build(left, offset, depth + 1, nodes);
    let r = build(right, offset + mid, depth + 1, nodes);
    nodes[index].start = l;
    nodes[index].right = r;
    nodes[index].count = 0;
    index
}

/// The ray's entry distance into the axis-aligned box `[lo, hi]` (less the ray's origin), if
/// it enters before `t_max`.
pub(super) fn slab(bounds: &[[f64; 3]; 2], inv_d: [f64; 3], t_max: f64) -> Option<f64> {
    let [lo, hi] = bounds;
    let (mut t0, mut t1) = (0.0f64, t_max);
    for a in 0..3 {
        let (mut ta, mut tb) = (lo[a] * inv_d[a], hi[a] * inv_d[a]);
        if ta > tb {
            std::mem::swap(&mut ta, &mut tb);
        }
        t0 = t0.max(ta);
        t1 = t1.min(tb);
        if t0 > t1 {
            return None;
        }
    }
    Some(t0)
}
