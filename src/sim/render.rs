//! The depth / rgb / object-id renderer (SPEC section 3): rays from a pinhole camera against
//! the room's boxes and upright cylinders through a bounding-volume hierarchy, all cores.
//! Depth is z-depth in metres (distance along the optical axis, as AI2-THOR's depth frames);
//! ids are 0 for the room and its furniture, k for `objects[k-1]`: the pickupables first, then
//! the openables' moving parts (an episode's `objects` order).
//!
//! Camera frame: x right, y up, looking along +z. A camera pose is a position, a yaw (about +y,
//! clockwise from above, as objects) and a horizon (degrees, positive looks down, as
//! AI2-THOR's); camera-to-world is R = yaw_rotation * pitch_rotation.

mod eye;
mod solids;

use super::catalog::Shape;
use super::episode::Episode;
use super::room::{Room, WALL_HEIGHT};
use crate::scene::camera::{CameraPose, Intrinsics};
use crate::scene::frames::Stage;
use crate::scene::geometry::OrientedBox;
use eye::Eye;
use rayon::prelude::*;
use solids::{build, Node, Primitive, STACK};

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
    render_with(scene, intr, cam, Traversal::Tiles)
}

/// How rays find their hits: the frames are the same either way (`eye`'s module note says
/// when they could differ); `bench render` times both.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Traversal {
    /// Each ray through the hierarchy from its root (the renderer before tiles).
    OneRay,
    /// A tile of `TILE` x `TILE` rays keeps the leaves its cone can reach, and each ray tests
    /// those alone.
    Tiles,
}

/// The side of a tile of rays, pixels.
pub const TILE: usize = 8;

/// `render` by the given traversal.
pub fn render_with(scene: &Scene, intr: &Intrinsics, cam: &CameraPose, how: Traversal) -> Frame {
    let n = intr.width as usize * intr.height as usize;
    let mut f = Frame {
        depth: vec![0.0; n],
        rgb: vec![0; n * 3],
        ids: vec![0; n],
    };
    render_into(scene, intr, cam, how, &mut f.depth, &mut f.rgb, &mut f.ids);
    f
}

/// `render` into a frame's slices of a stage's buffers (`[H, W]`, `[H, W, 3]`, `[H, W]`): a
/// stage is rendered without a frame allocated and copied a view. Pixels that see nothing get
/// depth 0, black and id 0. Bands of `TILE` rows run side by side.
pub fn render_into(
    scene: &Scene,
    intr: &Intrinsics,
    cam: &CameraPose,
    how: Traversal,
    depth: &mut [f32],
    rgb: &mut [u8],
    ids: &mut [u32],
) {
    let (w, h) = (intr.width as usize, intr.height as usize);
    assert!(
        depth.len() == w * h && rgb.len() == w * h * 3 && ids.len() == w * h,
        "a frame's buffers are [H, W], [H, W, 3] and [H, W]"
    );
    if w == 0 || h == 0 {
        return;
    }
    let rotation = cam.rotation();
    let eye = Eye::new(scene, cam.position);
    let columns: Vec<f64> = (0..w)
        .map(|u| (u as f64 + 0.5 - intr.cx) / intr.fx)
        .collect();
    let rows: Vec<f64> = (0..h)
        .map(|v| -(v as f64 + 0.5 - intr.cy) / intr.fy)
        .collect();
    let ray = |u: usize, v: usize| rotation.apply([columns[u], rows[v], 1.0]);
    depth
        .par_chunks_mut(w * TILE)
        .zip(rgb.par_chunks_mut(w * 3 * TILE))
        .zip(ids.par_chunks_mut(w * TILE))
        .enumerate()
        .for_each_init(
            || ([(0, 0.0); STACK], Vec::new()),
            |(stack, leaves), (band, ((depth, rgb), ids))| {
                let v0 = band * TILE;
                let v1 = v0 + ids.len() / w - 1;
                for u0 in (0..w).step_by(TILE) {
                    let u1 = (u0 + TILE).min(w) - 1;
                    if how == Traversal::Tiles {
                        eye.leaves([ray(u0, v0), ray(u1, v0), ray(u1, v1), ray(u0, v1)], leaves);
                    }
                    for v in v0..=v1 {
                        // A tile's row traced, then shaded: the traversal's branches never
                        // stall on the shading's divisions, which run side by side.
                        let mut rays = [([0.0; 3], None); TILE];
                        for (u, r) in (u0..=u1).zip(&mut rays) {
                            let d = ray(u, v);
                            let hit = match how {
                                Traversal::OneRay => eye.trace(stack, d),
                                Traversal::Tiles => eye.trace_leaves(leaves, d),
                            };
                            *r = (d, hit);
                        }
                        for (u, (d, hit)) in (u0..=u1).zip(&rays) {
                            let i = (v - v0) * w + u;
                            let rgb = &mut rgb[i * 3..i * 3 + 3];
                            shade(*d, hit.as_ref(), &mut depth[i], rgb, &mut ids[i]);
                        }
                    }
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
    for (out, c) in rgb.iter_mut().zip(hit.colour) {
        *out = (c * shade * 255.0).clamp(0.0, 255.0) as u8;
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

    /// Tiles see what one ray at a time sees, to the bit: frames whose sides are not
    /// multiples of the tile, from the trajectory and from outside the room.
    #[test]
    fn tiles_see_what_one_ray_at_a_time_sees() {
        for (layout, (w, h)) in [(0, (61, 43)), (3, (8, 1)), (7, (1, 30))] {
            let intr = Intrinsics::with_fov(w, h, 90.0);
            let e = Episode::generate(Split::Val, layout, 0, false, intr);
            let scene = stage_scene(&e, Stage::Unshuffle);
            let mut cams = trajectory(&e.goal_room(), 64);
            cams.push(CameraPose {
                position: [-1.0, 1.5, -1.0],
                yaw: 45.0,
                horizon: 10.0,
            });
            for cam in cams.iter().step_by(5) {
                let a = render_with(&scene, &intr, cam, Traversal::OneRay);
                let b = render_with(&scene, &intr, cam, Traversal::Tiles);
                assert_eq!(a, b, "layout {layout}, {w}x{h}, camera {cam:?}");
            }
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
