//! Oriented boxes in AI2-THOR's world frame (SPEC section 9: metres, y up, x right, z forward,
//! left-handed; yaw in degrees about +y, clockwise seen from above) and the RoomR challenge's
//! approximate 3D IoU (SPEC section 8), implemented once for shuffling and scoring.

use glam::DVec3;
use serde::{Deserialize, Serialize};

/// A yaw-only oriented box: its centre, yaw and size (x, y, z extents before the yaw).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OrientedBox {
    pub center: [f64; 3],
    pub yaw: f64,
    pub size: [f64; 3],
}

/// `v` turned by `yaw` degrees about +y: +yaw turns +z towards +x (clockwise seen from above,
/// AI2-THOR's sense).
pub fn turn(yaw: f64, v: [f64; 3]) -> [f64; 3] {
    let (s, c) = yaw.to_radians().sin_cos();
    [v[0] * c + v[2] * s, v[1], -v[0] * s + v[2] * c]
}

/// `v` turned back by `yaw` degrees: the inverse of [`turn`].
pub fn turn_back(yaw: f64, v: [f64; 3]) -> [f64; 3] {
    let (s, c) = yaw.to_radians().sin_cos();
    [v[0] * c - v[2] * s, v[1], v[0] * s + v[2] * c]
}

impl OrientedBox {
    /// A local offset (x, y, z) rotated by the yaw into the world frame.
    pub fn rotate(&self, v: [f64; 3]) -> [f64; 3] {
        turn(self.yaw, v)
    }

    /// World point `p` in the box's frame: from its centre, along its sides.
    pub fn local(&self, p: [f64; 3]) -> [f64; 3] {
        turn_back(self.yaw, std::array::from_fn(|a| p[a] - self.center[a]))
    }

    /// The 8 corners; corner i has local signs (bit 0: x, bit 1: y, bit 2: z; 0 = minus), so
    /// corner 0 is (-x, -y, -z) and corners 1, 2 and 4 end its three edges.
    pub fn corners(&self) -> [[f64; 3]; 8] {
        std::array::from_fn(|i| {
            let half = |bit: usize, axis: usize| if i >> bit & 1 == 1 { 0.5 } else { -0.5 } * self.size[axis];
            let r = self.rotate([half(0, 0), half(1, 1), half(2, 2)]);
            [
                self.center[0] + r[0],
                self.center[1] + r[1],
                self.center[2] + r[2],
            ]
        })
    }

    /// Distance from point `p` to the box (0 inside).
    pub fn distance(&self, p: [f64; 3]) -> f64 {
        let local = self.local(p);
        (0..3)
            .map(|a| (local[a].abs() - 0.5 * self.size[a]).max(0.0).powi(2))
            .sum::<f64>()
            .sqrt()
    }

    pub fn volume(&self) -> f64 {
        self.size.iter().product()
    }

    /// Bottom and top heights.
    pub fn y_range(&self) -> (f64, f64) {
        (
            self.center[1] - 0.5 * self.size[1],
            self.center[1] + 0.5 * self.size[1],
        )
    }

    /// The footprint's corners on the floor plane (x, z), counter-clockwise order irrelevant.
    pub fn footprint(&self) -> [[f64; 2]; 4] {
        let c = self.corners();
        [
            [c[0][0], c[0][2]],
            [c[1][0], c[1][2]],
            [c[5][0], c[5][2]],
            [c[4][0], c[4][2]],
        ]
    }

    /// Whether the two boxes' volumes overlap by more than `margin` (separating-axis test on
    /// the floor plane plus the vertical intervals).
    pub fn intersects(&self, other: &OrientedBox, margin: f64) -> bool {
        let (a0, a1) = self.y_range();
        let (b0, b1) = other.y_range();
        if a1 <= b0 + margin || b1 <= a0 + margin {
            return false;
        }
        rectangles_overlap(&self.footprint(), &other.footprint(), margin)
    }
}

/// Separating-axis test of two convex quadrilaterals, shrunk by `margin`.
fn rectangles_overlap(a: &[[f64; 2]; 4], b: &[[f64; 2]; 4], margin: f64) -> bool {
    for poly in [a, b] {
        for i in 0..4 {
            let (p, q) = (poly[i], poly[(i + 1) % 4]);
            let len = ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2))
                .sqrt()
                .max(1e-12);
            let axis = [-(q[1] - p[1]) / len, (q[0] - p[0]) / len];
            let project = |r: &[[f64; 2]; 4]| {
                r.iter()
                    .fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| {
                        let d = v[0] * axis[0] + v[1] * axis[1];
                        (lo.min(d), hi.max(d))
                    })
            };
            let ((a0, a1), (b0, b1)) = (project(a), project(b));
            if a1 <= b0 + margin || b1 <= a0 + margin {
                return false;
            }
        }
    }
    true
}

/// The wrapped difference of two yaws in degrees, in [0, 180]: how far an object turned.
pub fn angle_between_yaws(a: f64, b: f64) -> f64 {
    let half = ((a - b).to_radians() * 0.5).cos().abs().min(1.0);
    2.0 * half.acos().to_degrees()
}

/// allenact's `angle_between_rotations` for two yaw-only rotations, in "degrees" as that code
/// computes them: (180 / (2 pi)) * |rotvec of the relative rotation|, which is half the
/// wrapped yaw difference. The challenge's scoring uses this value, so we do.
pub fn challenge_rotation_difference(a: f64, b: f64) -> f64 {
    0.5 * angle_between_yaws(a, b)
}

/// Points per axis of the IoU's sampling grid.
const GRID: usize = 13;
/// Tolerance of "inside the goal box", metres, in goal's orthonormal frame (rearrange/utils.py).
const INSIDE_TOLERANCE: f64 = 1e-3;

/// The Rearrangement Challenge's approximate, asymmetric 3D IoU (rearrange/utils.py): sample a
/// 13^3 grid at linspace(1/26, 25/26, 13) inside `cur`, count the fraction inside `goal` (in
/// goal's corner-0 orthonormal frame: every coordinate > -1 mm and <= the edge length + 1 mm),
/// I = vol(cur) fraction, IoU = I / (vol(goal) + vol(cur) - I). Centres within 1 cm and a
/// rotation difference (allenact's, see `challenge_rotation_difference`) under 10 count as
/// IoU 1.
pub fn iou_box_3d(goal: &OrientedBox, cur: &OrientedBox) -> f64 {
    let dist = DVec3::from(goal.center).distance(cur.center.into());
    if dist < 0.01
        && challenge_rotation_difference(goal.yaw, cur.yaw) < 10.0
        && goal.size == cur.size
    {
        return 1.0;
    }
    let (g, c) = (
        goal.corners().map(DVec3::from),
        cur.corners().map(DVec3::from),
    );
    // Goal's edges from corner 0: unit directions and lengths.
    let g_axes: [(DVec3, f64); 3] = [g[1], g[2], g[4]].map(|p| {
        let e = p - g[0];
        let len = e.length();
        (if len > 0.0 { e / len } else { DVec3::ZERO }, len)
    });
    let c_axes = [c[1] - c[0], c[2] - c[0], c[4] - c[0]];
    let at = |i: usize| (2 * i + 1) as f64 / (2 * GRID) as f64;
    let mut inside = 0usize;
    for i in 0..GRID {
        for j in 0..GRID {
            for k in 0..GRID {
                let p = c[0] + c_axes[0] * at(i) + c_axes[1] * at(j) + c_axes[2] * at(k);
                let rel = p - g[0];
                let within = g_axes.iter().all(|&(unit, len)| {
                    let u = rel.dot(unit);
                    u > -INSIDE_TOLERANCE && u <= len + INSIDE_TOLERANCE
                });
                inside += within as usize;
            }
        }
    }
    let fraction = inside as f64 / (GRID * GRID * GRID) as f64;
    let intersection = cur.volume() * fraction;
    intersection / (goal.volume() + cur.volume() - intersection)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cube(x: f64) -> OrientedBox {
        OrientedBox {
            center: [x, 0.5, 0.0],
            yaw: 0.0,
            size: [1.0; 3],
        }
    }

    #[test]
    fn iou_matches_hand_computed_cases() {
        assert_eq!(iou_box_3d(&cube(0.0), &cube(0.0)), 1.0);
        // 7 of 13 grid columns inside: I = 7/13, IoU = 7/19.
        assert!((iou_box_3d(&cube(0.0), &cube(0.5)) - 0.368421).abs() < 1e-6);
        // 10 of 13: IoU = 10/16.
        assert!((iou_box_3d(&cube(0.0), &cube(0.25)) - 0.625).abs() < 1e-9);
        assert_eq!(iou_box_3d(&cube(0.0), &cube(2.0)), 0.0);
        // A cube turned by 90 degrees in place is the same volume: grid points all inside.
        let turned = OrientedBox {
            yaw: 90.0,
            ..cube(0.0)
        };
        // (2 cm off centre: no shortcut; every grid point still lands inside the goal box.)
        assert_eq!(
            iou_box_3d(
                &cube(0.0),
                &OrientedBox {
                    center: [0.02, 0.5, 0.0],
                    ..turned
                }
            ),
            1.0
        );
    }

    /// The challenge's tolerance is 1 mm in metres, not a share of each edge (which would be
    /// 0.06 mm for a 6 cm cube): a shift that puts a grid column of cur 0.9 mm past goal's face
    /// keeps that column inside, 1.2 mm past does not.
    #[test]
    fn the_inside_tolerance_is_a_millimetre() {
        let edge = 0.06;
        let cube = |x: f64| OrientedBox {
            center: [x, 0.03, 0.0],
            yaw: 0.0,
            size: [edge; 3],
        };
        // Column k of cur's grid lies (2k + 1) / 26 of an edge from cur's corner 0, so with
        // cur shifted by s it is s + (2k + 1) / 26 edge from goal's corner 0.
        let shift = |k: f64, past: f64| edge + past - (2.0 * k + 1.0) / 26.0 * edge;
        let iou = |columns: f64| {
            let i = columns / 13.0 * edge.powi(3);
            i / (2.0 * edge.powi(3) - i)
        };
        // Columns 0..=9 inside; the shift (17 mm) is past the 1 cm shortcut.
        let s1 = shift(9.0, 0.9e-3);
        assert!(s1 > 0.01);
        assert!((iou_box_3d(&cube(0.0), &cube(s1)) - iou(10.0)).abs() < 1e-12);
        let s2 = shift(9.0, 1.2e-3);
        assert!((iou_box_3d(&cube(0.0), &cube(s2)) - iou(9.0)).abs() < 1e-12);
    }

    /// allenact's rotation difference is half the yaw difference: 15 degrees of yaw with the
    /// centres 5 mm apart counts as IoU 1 (7.5 < 10), 25 degrees does not.
    #[test]
    fn a_fifteen_degree_turn_within_a_centimetre_is_iou_one() {
        let goal = OrientedBox {
            center: [0.0, 0.05, 0.0],
            yaw: 0.0,
            size: [0.3, 0.1, 0.05],
        };
        let turned = |yaw: f64| OrientedBox {
            center: [0.005, 0.05, 0.0],
            yaw,
            ..goal
        };
        assert!((challenge_rotation_difference(0.0, 15.0) - 7.5).abs() < 1e-9);
        assert_eq!(iou_box_3d(&goal, &turned(15.0)), 1.0);
        assert_eq!(iou_box_3d(&goal, &turned(-15.0)), 1.0);
        assert!(iou_box_3d(&goal, &turned(25.0)) < 1.0);
        // The turned box loses grid points at its ends, so without the shortcut it is < 1.
        assert!(
            iou_box_3d(
                &goal,
                &OrientedBox {
                    center: [0.02, 0.05, 0.0],
                    ..turned(15.0)
                }
            ) < 1.0
        );
    }

    #[test]
    fn yaw_angles_wrap() {
        assert!((angle_between_yaws(10.0, 350.0) - 20.0).abs() < 1e-9);
        assert!((angle_between_yaws(0.0, 180.0) - 180.0).abs() < 1e-9);
        assert!((angle_between_yaws(-90.0, 90.0) - 180.0).abs() < 1e-9);
    }

    #[test]
    fn turning_back_undoes_a_turn_and_local_frames_put_corners_at_half_sizes() {
        let v = [0.3, -1.2, 2.5];
        for yaw in [0.0, 17.0, -90.0, 245.5] {
            let back = turn_back(yaw, turn(yaw, v));
            assert!(
                (0..3).all(|a| (back[a] - v[a]).abs() < 1e-12),
                "{yaw}: {back:?}"
            );
        }
        let b = OrientedBox {
            center: [1.0, 0.4, -2.0],
            yaw: 33.0,
            size: [0.4, 0.2, 0.6],
        };
        for (i, c) in b.corners().iter().enumerate() {
            let l = b.local(*c);
            for a in 0..3 {
                let sign = if i >> a & 1 == 1 { 0.5 } else { -0.5 };
                assert!((l[a] - sign * b.size[a]).abs() < 1e-12, "corner {i}: {l:?}");
            }
        }
    }

    #[test]
    fn corners_follow_the_yaw_convention() {
        // +90 degrees turns local +z (forward) to world +x: clockwise seen from above.
        let b = OrientedBox {
            center: [0.0; 3],
            yaw: 90.0,
            size: [0.0, 0.0, 2.0],
        };
        let r = b.rotate([0.0, 0.0, 1.0]);
        assert!((r[0] - 1.0).abs() < 1e-12 && r[2].abs() < 1e-12);
        let c = cube(0.0).corners();
        assert_eq!(c[0], [-0.5, 0.0, -0.5]);
        assert_eq!(c[7], [0.5, 1.0, 0.5]);
    }

    #[test]
    fn intersection_test() {
        let a = cube(0.0);
        assert!(a.intersects(&cube(0.9), 1e-6));
        assert!(!a.intersects(&cube(1.0), 1e-6));
        let rotated = OrientedBox {
            center: [1.15, 0.5, 0.0],
            yaw: 45.0,
            size: [1.0; 3],
        };
        assert!(a.intersects(&rotated, 1e-6)); // its corner reaches x = 1.15 - 0.707
        let above = OrientedBox {
            center: [0.0, 1.5, 0.0],
            ..cube(0.0)
        };
        assert!(!a.intersects(&above, 1e-6));
    }
}
