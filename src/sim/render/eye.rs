//! A scene as seen from one camera position: what its rays share, taken once a frame, and
//! their traversal, one ray at a time through the hierarchy or a tile of rays at a time.
//!
//! A tile's rays start at one point and their directions span the cone of its four corner
//! rays (a direction is linear in the pixel's image coordinates), so a box wholly outside one
//! of that cone's four side planes is missed by all of them. A tile keeps the hierarchy's
//! leaves no side plane rules out, nearest first; each ray then tests those leaves' bounds and
//! primitives alone, and stops at the first leaf farther than its hit. Most of a room's pixels
//! see the shell past a few leaves or none, where one ray at a time climbs through three
//! nodes. The nearest hit is the same either way (the smallest distance among the primitives
//! whose bounds a ray enters); the one case that can differ is two primitives hit at exactly
//! the same distance, which the order of the tests decides.

use super::solids::{slab, STACK};
use super::{Hit, Scene, CEILING, FLOOR, WALL};

/// The scene as seen from one point: what every ray from there shares, taken once (a frame's
/// rays share their origin). Each figure is the same f64 operation a ray would do, so the
/// frames are the same to the bit: the shell's planes, each node's bounds and each
/// primitive's local frame, all less the origin.
pub(super) struct Eye<'a> {
    scene: &'a Scene,
    /// Whether the origin is inside the shell, and the shell's bounds less the origin.
    inside: bool,
    shell: [[f64; 3]; 2],
    nodes: Vec<[[f64; 3]; 2]>,
    /// The origin in each primitive's local frame.
    local: Vec<[f64; 3]>,
}

/// The reciprocal of each component, signed infinity for (near) zero.
fn reciprocal(d: [f64; 3]) -> [f64; 3] {
    d.map(|v| {
        if v.abs() > 1e-300 {
            1.0 / v
        } else {
            f64::INFINITY.copysign(v)
        }
    })
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// How far inside-out a box may lie of a tile's side plane and still be kept, as a share of
/// the plane normal's length times the box corner's distance: directions are computed to
/// about 1e-16, so 1e-9 keeps every box a ray of the tile can enter.
const CULL_SLACK: f64 = 1e-9;

impl<'a> Eye<'a> {
    pub(super) fn new(scene: &'a Scene, o: [f64; 3]) -> Self {
        let less = |v: &[f64; 3]| std::array::from_fn(|a| v[a] - o[a]);
        Self {
            scene,
            inside: (0..3).all(|a| o[a] >= 0.0 && o[a] <= scene.shell_hi[a]),
            shell: [less(&[0.0; 3]), less(&scene.shell_hi)],
            nodes: scene
                .nodes
                .iter()
                .map(|n| [less(&n.lo), less(&n.hi)])
                .collect(),
            local: scene.prims.iter().map(|p| p.local_origin(o)).collect(),
        }
    }

    /// The shell's hit along `d` (from inside it, the ray leaves through the nearest of the
    /// planes it heads for), and its distance: it bounds the search of the hierarchy.
    fn shell(&self, d: [f64; 3], inv_d: [f64; 3]) -> (Option<Hit>, f64) {
        let mut t_max = f64::INFINITY;
        if !self.inside {
            return (None, t_max);
        }
        let mut axis = 0;
        for a in 0..3 {
            let bound = self.shell[usize::from(d[a] > 0.0)][a];
            let t = bound * inv_d[a];
            if t < t_max {
                t_max = t;
                axis = a;
            }
        }
        if !t_max.is_finite() {
            return (None, t_max);
        }
        let mut normal = [0.0; 3];
        normal[axis] = -d[axis].signum();
        let colour = match (axis, d[1] < 0.0) {
            (1, true) => FLOOR,
            (1, false) => CEILING,
            _ => WALL,
        };
        let hit = Hit {
            t: t_max,
            normal,
            colour,
            id: 0,
        };
        (Some(hit), t_max)
    }

    /// Tests the primitives of leaf `node` along `d`, nearer than `t_max`: a nearer hit
    /// replaces `best` and `t_max`.
    fn leaf(&self, node: usize, d: [f64; 3], best: &mut Option<Hit>, t_max: &mut f64) {
        let node = &self.scene.nodes[node];
        let range = node.start..node.start + node.count;
        for (p, lo) in self.scene.prims[range.clone()]
            .iter()
            .zip(&self.local[range])
        {
            if let Some((t, normal)) = p.hit(*lo, d, *t_max) {
                *t_max = t;
                *best = Some(Hit {
                    t,
                    normal,
                    colour: p.colour,
                    id: p.id,
                });
            }
        }
    }

    /// The nearest hit along `d` through the hierarchy, with the traversal's stack given: a
    /// renderer keeps one a thread rather than zero 1 KiB a ray.
    pub(super) fn trace(&self, stack: &mut [(usize, f64); STACK], d: [f64; 3]) -> Option<Hit> {
        let nodes = &self.scene.nodes;
        let inv_d = reciprocal(d);
        let (mut best, mut t_max) = self.shell(d, inv_d);
        if nodes.is_empty() {
            return best;
        }
        // Front to back: the nearer child is visited first, so most far boxes are culled by
        // the hit found there.
        let mut top = 0;
        if let Some(t) = slab(&self.nodes[0], inv_d, t_max) {
            stack[0] = (0, t);
            top = 1;
        }
        while top > 0 {
            top -= 1;
            let (index, entry) = stack[top];
            if entry > t_max {
                continue;
            }
            let node = &nodes[index];
            if node.count > 0 {
                self.leaf(index, d, &mut best, &mut t_max);
                continue;
            }
            let tl = slab(&self.nodes[node.start], inv_d, t_max);
            let tr = slab(&self.nodes[node.right], inv_d, t_max);
            let mut push = |i: usize, t: f64| {
                stack[top] = (i, t);
                top += 1;
            };
            match (tl, tr) {
                (Some(a), Some(b)) if a <= b => {
                    push(node.right, b);
                    push(node.start, a);
                }
                (Some(a), Some(b)) => {
                    push(node.start, a);
                    push(node.right, b);
                }
                (Some(a), None) => push(node.start, a),
                (None, Some(b)) => push(node.right, b),
                (None, None) => {}
            }
        }
        best
    }

    /// The leaves a tile of rays may reach, into `out` as (distance from the origin to the
    /// leaf's bounds, node), nearest first: those no side plane of the cone of `corners` (the
    /// tile's corner rays, in order around it) rules out.
    pub(super) fn leaves(&self, corners: [[f64; 3]; 4], out: &mut Vec<(f64, usize)>) {
        out.clear();
        if self.scene.nodes.is_empty() {
            return;
        }
        let centre: [f64; 3] = std::array::from_fn(|a| corners.iter().map(|c| c[a]).sum());
        // Each side's normal, turned toward the cone's inside. A tile one pixel wide has
        // parallel corners and a zero normal, which rules nothing out.
        let planes: [[f64; 3]; 4] = std::array::from_fn(|i| {
            let n = cross(corners[i], corners[(i + 1) % 4]);
            if dot(n, centre) < 0.0 {
                n.map(|v| -v)
            } else {
                n
            }
        });
        let outside = |b: &[[f64; 3]; 2]| {
            planes.iter().any(|n| {
                // The box's corner farthest along n.
                let far: [f64; 3] = std::array::from_fn(|a| b[usize::from(n[a] > 0.0)][a]);
                dot(*n, far) < -CULL_SLACK * dot(*n, *n).sqrt() * dot(far, far).sqrt()
            })
        };
        let mut stack = [0usize; STACK];
        let mut top = 1;
        while top > 0 {
            top -= 1;
            let index = stack[top];
            let bounds = &self.nodes[index];
            if outside(bounds) {
                continue;
            }
            let node = &self.scene.nodes[index];
            if node.count > 0 {
                // The nearest point of the box to the origin (0 when the origin is inside).
                let near: [f64; 3] =
                    std::array::from_fn(|a| bounds[0][a].max(bounds[1][a].min(0.0)));
                out.push((dot(near, near).sqrt(), index));
            } else {
                stack[top] = node.start;
                stack[top + 1] = node.right;
                top += 2;
            }
        }
        out.sort_by(|a, b| a.0.total_cmp(&b.0));
    }

    /// The nearest hit along `d` of a ray of the tile whose `leaves` are given: each leaf's
    /// bounds, then its primitives, until the leaves lie beyond the hit.
    pub(super) fn trace_leaves(&self, leaves: &[(f64, usize)], d: [f64; 3]) -> Option<Hit> {
        let inv_d = reciprocal(d);
        let (mut best, mut t_max) = self.shell(d, inv_d);
        // t is in units of d's length (unit z in the camera frame, at least 1): a leaf nearer
        // than t_max along the ray is nearer than t_max |d| from the origin.
        let reach = |t: f64| t * dot(d, d).sqrt() * (1.0 + CULL_SLACK);
        let mut limit = reach(t_max);
        for &(distance, node) in leaves {
            if distance > limit {
                break;
            }
            if slab(&self.nodes[node], inv_d, t_max).is_some() {
                let before = t_max;
                self.leaf(node, d, &mut best, &mut t_max);
                if t_max < before {
                    limit = reach(t_max);
                }
            }
        }
        best
    }
}
