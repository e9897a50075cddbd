//! The depth / rgb / object-id renderer (SPEC section 3): rays from a pinhole camera against
//! the room's boxes and upright cylinders through a bounding-volume hierarchy, all cores.
//! Depth is z-depth in metres (distance along the optical axis, as AI2-THOR's depth frames);
//! ids are 0 for the room and its furniture, k for `objects[k-1]`: the pickupables first, then
//! the openables' moving parts (an episode's `objects` order).
//!
//! Camera frame: x right, y up, looking along +z. A camera pose is a position, a yaw (about +y,
//! clockwise from above, as objects) and a horizon (degrees, positive looks down, as
//! AI2-THOR's); camera-to-world is R = yaw_rotation * pitch_rotation.

use super::catalog::Shape;
use super::episode::Episode;
use super::room::{Room, WALL_HEIGHT};
use crate::scene::camera::{CameraPose, Intrinsics};
use crate::scene::frames::Stage;
use crate::scene::geometry::OrientedBox;
use rayon::prelude::*;

/// The scene of an episode's `stage`: its pickupables' poses and openables' openness.
pub fn stage_scene(e: &Episode, stage: Stage) -> Scene {
    let room = e.goal_room();
    let poses: Vec<OrientedBox> = e
        .objects
        .iter()
        .filter(|o| o.pickupable)
        .map(|o| match stage {
            Stage::Walkthrough => o.goal.oriented_box(),
            Stage::Unshuffle => o.start.oriented_box(),
        })
        .collect();
    Scene::new(&room, &poses, &e.openness(stage))
}

/// One solid of the scene, with its local frame precomputed.
#[derive(Clone, Debug)]
struct Primitive {
    shape: Shape,
    center: [f64; 3],
    /// sin and cos of the yaw.
    sin: f64,
    cos: f64,
    half: [f64; 3],
    colour: [f32; 3],
    id: u32,
    /// Axis-aligned bounds (min, max).
    lo: [f64; 3],
    hi: [f64; 3],
}

impl Primitive {
    fn new(shape: Shape, b: OrientedBox, colour: [f32; 3], id: u32) -> Self {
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
    fn local_origin(&self, o: [f64; 3]) -> [f64; 3] {
        self.to_local([
            o[0] - self.center[0],
            o[1] - self.center[1],
            o[2] - self.center[2],
        ])
    }

    /// The nearest hit distance along the ray (origin `lo` in the local frame, world
    /// direction d) below `t_max`, and the world normal there.
    fn hit(&self, lo: [f64; 3], d: [f64; 3], t_max: f64) -> Option<(f64, [f64; 3])> {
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
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    /// Leaf: first primitive; inner: index of the left child.
    start: usize,
    /// Primitives of a leaf; 0 for inner nodes.
    count: usize,
    /// Inner: index of the right child.
    right: usize,
}

/// The scene of one stage: the room's shell (floor, walls, ceiling: the inside of one
/// axis-aligned box, hit analytically), its interior walls and furniture, and the objects in
/// given poses, the last three in a bounding-volume hierarchy. Keeping the shell out of the
/// hierarchy matters: its boxes span the whole room and would make every node's bounds do so.
pub struct Scene {
    shell_hi: [f64; 3],
    prims: Vec<Primitive>,
    nodes: Vec<Node>,
}

const FLOOR: [f32; 3] = [0.6, 0.5, 0.4];
const CEILING: [f32; 3] = [0.95, 0.95, 0.95];
const WALL: [f32; 3] = [0.85, 0.83, 0.78];

/// Largest leaf the hierarchy keeps, and the cost of visiting a node relative to testing one
/// primitive (surface-area heuristic).
const LEAF: usize = 4;
/// The traversal's stack: deep enough for the hierarchy `build` makes (it halves below 40).
const STACK: usize = 64;
const TRAVERSAL_COST: f64 = 1.0;

fn half_area(lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    let e = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
    e[0] * e[1] + e[1] * e[2] + e[2] * e[0]
}

/// Builds the subtree over `prims` (placed from `offset`) and returns its node index. Splits
/// where the surface-area heuristic is cheapest, over the primitives sorted by centre along
/// each axis: a room's furniture is many small boxes (drawer trays, doors) beside a few large
/// ones, which a median split handles poorly.
fn build(prims: &mut [Primitive], offset: usize, depth: usize, nodes: &mut Vec<Node>) -> usize {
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
fn slab(bounds: &[[f64; 3]; 2], inv_d: [f64; 3], t_max: f64) -> Option<f64> {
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

/// What one ray sees.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    pub t: f64,
    pub normal: [f64; 3],
    pub colour: [f32; 3],
    pub id: u32,
}

impl Scene {
    /// The room's floor, walls and ceiling, its receptacles' parts, pickupable k (id k + 1) at
    /// `poses[k]`, and openable j (id poses.len() + j + 1) at `openness[j]`.
    pub fn new(room: &Room, poses: &[OrientedBox], openness: &[f64]) -> Self {
        assert_eq!(
            room.objects.len(),
            poses.len(),
            "a pose for every pickupable"
        );
        let mut prims: Vec<Primitive> = room
            .walls
            .iter()
            .map(|w| Primitive::new(Shape::Box, *w, WALL, 0))
            .collect();
        for r in &room.receptacles {
            prims.extend(
                r.parts
                    .iter()
                    .map(|p| Primitive::new(Shape::Box, *p, r.colour, 0)),
            );
        }
        for (k, (o, pose)) in room.objects.iter().zip(poses).enumerate() {
            prims.push(Primitive::new(o.shape, *pose, o.colour, k as u32 + 1));
        }
        for (j, o) in room.openables.iter().enumerate() {
            let id = (poses.len() + j) as u32 + 1;
            let open = openness.get(j).copied().unwrap_or(0.0);
            prims.extend(
                o.part
                    .parts_at(open)
                    .map(|p| Primitive::new(Shape::Box, p, o.colour, id)),
            );
        }
        let mut nodes = Vec::new();
        if !prims.is_empty() {
            build(&mut prims, 0, 0, &mut nodes);
        }
        Self {
            shell_hi: [room.size[0], WALL_HEIGHT, room.size[1]],
            prims,
            nodes,
        }
    }

    /// The nearest hit of the ray from `o` along `d`.
    pub fn trace(&self, o: [f64; 3], d: [f64; 3]) -> Option<Hit> {
        Eye::new(self, o).trace(&mut [(0, 0.0); STACK], d)
    }
}

/// The scene as seen from one point: what every ray from there shares, taken once (a frame's
/// rays share their origin). Each figure is the same f64 operation a ray would do, so the
/// frames are the same to the bit: the shell's planes, each node's bounds and each
/// primitive's local frame, all less the origin.
struct Eye<'a> {
    scene: &'a Scene,
    /// Whether the origin is inside the shell, and the shell's bounds less the origin.
    inside: bool,
    shell: [[f64; 3]; 2],
    nodes: Vec<[[f64; 3]; 2]>,
    /// The origin in each primitive's local frame.
    local: Vec<[f64; 3]>,
}

impl<'a> Eye<'a> {
    fn new(scene: &'a Scene, o: [f64; 3]) -> Self {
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

    /// The nearest hit along `d`, with the traversal's stack given: a renderer keeps one a
    /// thread rather than zero 1 KiB a ray (13% of the rendering's time).
    fn trace(&self, stack: &mut [(usize, f64); STACK], d: [f64; 3]) -> Option<Hit> {
        let scene = self.scene;
        let inv_d = d.map(|v| {
            if v.abs() > 1e-300 {
                1.0 / v
            } else {
                f64::INFINITY.copysign(v)
            }
        });
        // The shell first: from inside it, the ray leaves through the nearest of the planes
        // it heads for. Its distance bounds the search of the hierarchy.
        let mut best: Option<Hit> = None;
        let mut t_max = f64::INFINITY;
        if self.inside {
            let mut axis = 0;
            for a in 0..3 {
                let bound = self.shell[usize::from(d[a] > 0.0)][a];
                let t = bound * inv_d[a];
                if t < t_max {
                    t_max = t;
                    axis = a;
                }
            }
            if t_max.is_finite() {
                let mut normal = [0.0; 3];
                normal[axis] = -d[axis].signum();
                let colour = match (axis, d[1] < 0.0) {
                    (1, true) => FLOOR,
                    (1, false) => CEILING,
                    _ => WALL,
                };
                best = Some(Hit {
                    t: t_max,
                    normal,
                    colour,
                    id: 0,
                });
            }
        }
        if scene.nodes.is_empty() {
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
            let node = &scene.nodes[index];
            if node.count > 0 {
                let range = node.start..node.start + node.count;
                for (p, lo) in scene.prims[range.clone()].iter().zip(&self.local[range]) {
                    if let Some((t, normal)) = p.hit(*lo, d, t_max) {
                        t_max = t;
                        best = Some(Hit {
                            t,
                            normal,
                            colour: p.colour,
                            id: p.id,
                        });
                    }
                }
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
}

/// One rendered frame, row-major `[H, W]` (rgb `[H, W, 3]`).
#[derive(Clone, Debug, PartialEq)]
pub struct Frame {
    pub depth: Vec<f32>,
    pub rgb: Vec<u8>,
    pub ids: Vec<u32>,
}

impl Frame {
    /// The rgb image as PNG.
    pub fn save_rgb_png(&self, width: usize, path: &std::path::Path) -> crate::error::Result<()> {
        let height = self.ids.len() / width.max(1);
        let mut c = crate::raster::Canvas::new(width, height, [0, 0, 0]);
        for (i, px) in self.rgb.chunks(3).enumerate() {
            c.set(
                (i % width) as i64,
                (i / width) as i64,
                [px[0], px[1], px[2]],
            );
        }
        c.save_png(path)
    }
}

/// Fixed light direction (from above, slightly to the side); surfaces also get a headlight
/// term so walls facing away from the light stay readable.
const LIGHT: [f64; 3] = [0.27, 0.92, 0.28];

/// Renders what the camera sees. Pixel (u, v) looks along ((u + 1/2 - cx)/fx, -(v + 1/2 -
/// cy)/fy, 1) in the camera frame; its depth is the hit's distance along the optical axis.
pub fn render(scene: &Scene, intr: &Intrinsics, cam: &CameraPose) -> Frame {
    let n = intr.width as usize * intr.height as usize;
    let mut f = Frame {
        depth: vec![0.0; n],
        rgb: vec![0; n * 3],
        ids: vec![0; n],
    };
    render_into(scene, intr, cam, &mut f.depth, &mut f.rgb, &mut f.ids);
    f
}

/// `render` into a frame's slices of a stage's buffers (`[H, W]`, `[H, W, 3]`, `[H, W]`): a
/// stage is rendered without a frame allocated and copied a view. Pixels that see nothing get
/// depth 0, black and id 0.
pub fn render_into(
    scene: &Scene,
    intr: &Intrinsics,
    cam: &CameraPose,
    depth: &mut [f32],
    rgb: &mut [u8],
    ids: &mut [u32],
) {
    let (w, h) = (intr.width as usize, intr.height as usize);
    assert!(
        depth.len() == w * h && rgb.len() == w * h * 3 && ids.len() == w * h,
        "a frame's buffers are [H, W], [H, W, 3] and [H, W]"
    );
    let rotation = cam.rotation();
    let eye = Eye::new(scene, cam.position);
    let columns: Vec<f64> = (0..w)
        .map(|u| (u as f64 + 0.5 - intr.cx) / intr.fx)
        .collect();
    depth
        .par_chunks_mut(w)
        .zip(rgb.par_chunks_mut(w * 3))
        .zip(ids.par_chunks_mut(w))
        .enumerate()
        .for_each_init(
            || {
                (
                    [(0, 0.0); STACK],
                    Vec::with_capacity(w),
                    Vec::with_capacity(w),
                )
            },
            |(stack, dirs, hits), (v, ((drow, crow), irow))| {
                // A row in three passes: its rays' directions, their hits, their shading. The
                // traversal's branches then never stall on the shading's divisions, which
                // run side by side for the whole row.
                let y = -(v as f64 + 0.5 - intr.cy) / intr.fy;
                dirs.clear();
                dirs.extend(columns.iter().map(|&x| rotation.apply([x, y, 1.0])));
                hits.clear();
                hits.extend(dirs.iter().map(|&d| eye.trace(stack, d)));
                for (u, (d, hit)) in dirs.iter().zip(hits.iter()).enumerate() {
                    shade(
                        *d,
                        hit.as_ref(),
                        &mut drow[u],
                        &mut crow[u * 3..u * 3 + 3],
                        &mut irow[u],
                    );
                }
            },
        );
}

/// A pixel from its ray's direction `d` (unit z in the camera frame, so a hit's t is its
/// z-depth) and hit: depth, shaded colour and id; 0, black and 0 where it saw nothing.
fn shade(d: [f64; 3], hit: Option<&Hit>, depth: &mut f32, rgb: &mut [u8], id: &mut u32) {
    let Some(hit) = hit else {
        *depth = 0.0;
        *id = 0;
        rgb.fill(0);
        return;
    };
    *depth = hit.t as f32;
    *id = hit.id;
    let len = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
    let n = hit.normal;
    let lambert = (n[0] * LIGHT[0] + n[1] * LIGHT[1] + n[2] * LIGHT[2]).max(0.0);
    let head = ((n[0] * d[0] + n[1] * d[1] + n[2] * d[2]) / len).abs();
    let shade = (0.25 + 0.45 * lambert + 0.3 * head) as f32;
    for c in 0..3 {
        rgb[c] = (hit.colour[c] * shade * 255.0).clamp(0.0, 255.0) as u8;
    }
}

#[cfg(test)]
mod tests {
    use super::super::episode::{Episode, Split};
    use super::super::explore::trajectory;
    use super::*;
    use crate::scene::camera::Intrinsics;

    /// Whether world point p lies within `tol` of the surface of solid (shape, b).
    fn on_surface(shape: Shape, b: &OrientedBox, p: [f64; 3], tol: f64) -> bool {
        let l = b.local(p);
        let half = [b.size[0] / 2.0, b.size[1] / 2.0, b.size[2] / 2.0];
        match shape {
            Shape::Box => {
                let inside_grown = (0..3).all(|a| l[a].abs() <= half[a] + tol);
                let inside_shrunk = (0..3).all(|a| l[a].abs() < half[a] - tol);
                inside_grown && !inside_shrunk
            }
            Shape::Cylinder => {
                let rad = (l[0] * l[0] + l[2] * l[2]).sqrt();
                let grown = rad <= half[0] + tol && l[1].abs() <= half[1] + tol;
                let shrunk = rad < half[0] - tol && l[1].abs() < half[1] - tol;
                grown && !shrunk
            }
        }
    }

    /// Every pixel with an id back-projects onto that id's solid: a pickupable, or one of an
    /// openable's moving parts where that openness puts them; with every openable closed, half
    /// open and fully open (the parts really move: depth and ids change between them).
    #[test]
    fn depth_pixels_back_project_onto_the_object_their_id_names() {
        // A kitchen: counters with drawers and doors, a fridge, a microwave.
        let e = Episode::generate(Split::Val, 0, 0, false, Intrinsics::with_fov(96, 96, 90.0));
        let room = e.goal_room();
        assert!(
            room.openables.len() >= 6,
            "{} openables",
            room.openables.len()
        );
        let poses: Vec<OrientedBox> = room.objects.iter().map(|o| o.pose).collect();
        let n = poses.len();
        let intr = e.intrinsics;
        let cams = trajectory(&room, 64);
        let mut frames_at = Vec::new();
        for open in [0.0, 0.5, 1.0] {
            let openness = vec![open; room.openables.len()];
            let scene = Scene::new(&room, &poses, &openness);
            let (mut checked, mut seen, mut openable_pixels) =
                (0usize, std::collections::BTreeSet::new(), 0usize);
            let mut frames = Vec::new();
            for cam in &cams {
                let f = render(&scene, &intr, cam);
                assert_eq!(
                    f,
                    render(&scene, &intr, cam),
                    "rendering is not deterministic"
                );
                for v in 0..intr.height as usize {
                    for u in 0..intr.width as usize {
                        let i = v * intr.width as usize + u;
                        let id = f.ids[i] as usize;
                        if id == 0 {
                            continue;
                        }
                        let dc = [
                            (u as f64 + 0.5 - intr.cx) / intr.fx,
                            -(v as f64 + 0.5 - intr.cy) / intr.fy,
                            1.0,
                        ];
                        let d = cam.to_world(dc);
                        let z = f.depth[i] as f64;
                        let p: [f64; 3] = std::array::from_fn(|a| cam.position[a] + z * d[a]);
                        // f32 depth at ~3 m is good to 0.2 um; 2 mm is the geometry's slack.
                        let on = if id <= n {
                            let o = &room.objects[id - 1];
                            on_surface(o.shape, &o.pose, p, 2e-3)
                        } else {
                            openable_pixels += 1;
                            room.openables[id - n - 1]
                                .part
                                .parts_at(open)
                                .any(|b| on_surface(Shape::Box, &b, p, 2e-3))
                        };
                        assert!(
                            on,
                            "open {open}: pixel ({u},{v}) of id {id} lands off it at {p:?}"
                        );
                        checked += 1;
                        seen.insert(id);
                    }
                }
                frames.push(f);
            }
            assert!(
                checked > 100 && seen.len() >= 3 && openable_pixels > 100,
                "open {open}: only {checked} object pixels ({openable_pixels} of openables) of {} objects seen",
                seen.len()
            );
            frames_at.push(frames);
        }
        for k in 1..3 {
            let changed = frames_at[0]
                .iter()
                .zip(&frames_at[k])
                .map(|(a, b)| a.depth.iter().zip(&b.depth).filter(|(x, y)| x != y).count())
                .sum::<usize>();
            assert!(changed > 500, "opening changed only {changed} depth pixels");
        }
    }

    #[test]
    fn camera_matrix_matches_its_rotation() {
        let cam = CameraPose {
            position: [1.0, 1.576, 2.0],
            yaw: 90.0,
            horizon: 30.0,
        };
        let m = cam.matrix();
        // Looking along world +x (yaw 90), tilted 30 degrees down.
        assert!((m[0][2] - 30f32.to_radians().cos()).abs() < 1e-6);
        assert!((m[1][2] + 30f32.to_radians().sin()).abs() < 1e-6);
        assert_eq!(m[1][3], 1.576);
    }
}
