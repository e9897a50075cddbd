//! The camera: pinhole intrinsics and a pose in the world (SPEC section 3's conventions:
//! camera frame x right, y up, looking along +z; yaw about +y, clockwise from above; horizon
//! in degrees, positive looks down).

use serde::{Deserialize, Serialize};

/// Pinhole intrinsics in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Intrinsics {
    pub width: u32,
    pub height: u32,
    pub fx: f64,
    pub fy: f64,
    pub cx: f64,
    pub cy: f64,
}

/// The largest frame side read or rendered, pixels: a stage's 64 frames at 1024 x 1024 take
/// 0.7 GB (depth, rgb, ids); RoomR's are 224 x 224.
pub const MAX_RESOLUTION: u32 = 1024;

impl Intrinsics {
    /// Checks the intrinsics: 1 to `MAX_RESOLUTION` pixels a side, fx and fy finite and
    /// positive, cx and cy finite (the message names what is wrong).
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=MAX_RESOLUTION).contains(&self.width)
            || !(1..=MAX_RESOLUTION).contains(&self.height)
        {
            return Err(format!(
                "intrinsics: {} x {} pixels (each side 1 to {MAX_RESOLUTION})",
                self.width, self.height
            ));
        }
        if ![self.fx, self.fy].iter().all(|f| f.is_finite() && *f > 0.0)
            || ![self.cx, self.cy].iter().all(|c| c.is_finite())
        {
            return Err(format!(
                "intrinsics: fx {}, fy {} must be finite and positive, cx {}, cy {} finite",
                self.fx, self.fy, self.cx, self.cy
            ));
        }
        // Fields of view of 1 to 179 degrees, the principal point within a frame of the frame.
        let fov = |side: u32, f: f64| 2.0 * (0.5 * side as f64 / f).atan().to_degrees();
        let (across, down) = (fov(self.width, self.fx), fov(self.height, self.fy));
        if !((1.0..=179.0).contains(&across) && (1.0..=179.0).contains(&down)) {
            return Err(format!(
                "intrinsics: fx {}, fy {} give fields of view of {across:.3} x {down:.3} degrees \
                 (1 to 179)",
                self.fx, self.fy
            ));
        }
        let (w, h) = (self.width as f64, self.height as f64);
        if !((-w..=2.0 * w).contains(&self.cx) && (-h..=2.0 * h).contains(&self.cy)) {
            return Err(format!(
                "intrinsics: principal point ({}, {}) more than a frame outside the {} x {} frame",
                self.cx, self.cy, self.width, self.height
            ));
        }
        Ok(())
    }

    /// AI2-THOR's camera: `field_of_view` is its `fieldOfView` (Unity's vertical field of view,
    /// degrees; the horizontal one follows from the aspect ratio), square pixels, the principal
    /// point at the frame's centre.
    pub fn from_thor(width: u32, height: u32, field_of_view: f64) -> Self {
        let f = 0.5 * height as f64 / (0.5 * field_of_view.to_radians()).tan();
        Self::square_pixels(width, height, f)
    }

    /// A square-pixel camera with horizontal field of view `fov_deg`.
    pub fn with_fov(width: u32, height: u32, fov_deg: f64) -> Self {
        let f = 0.5 * width as f64 / (0.5 * fov_deg.to_radians()).tan();
        Self::square_pixels(width, height, f)
    }

    /// Focal length `f` in both directions, the principal point at the frame's centre.
    fn square_pixels(width: u32, height: u32, f: f64) -> Self {
        Self {
            width,
            height,
            fx: f,
            fy: f,
            cx: 0.5 * width as f64,
            cy: 0.5 * height as f64,
        }
    }
}

/// A camera's rotation: pitch by the horizon about camera x, then yaw about +y.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Rotation {
    sp: f64,
    cp: f64,
    sy: f64,
    cy: f64,
}

impl Rotation {
    /// Camera frame to world: +horizon tilts the forward axis down, then the yaw turns it as
    /// `geometry::turn` does.
    pub fn apply(&self, v: [f64; 3]) -> [f64; 3] {
        let (sp, cp, s, c) = (self.sp, self.cp, self.sy, self.cy);
        let p = [v[0], v[1] * cp - v[2] * sp, v[1] * sp + v[2] * cp];
        [p[0] * c + p[2] * s, p[1], -p[0] * s + p[2] * c]
    }
}

/// A camera pose in the world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    pub position: [f64; 3],
    pub yaw: f64,
    pub horizon: f64,
}

impl CameraPose {
    /// AI2-THOR's camera pose: `camera_position` is the event's `metadata["cameraPosition"]`
    /// (the agent's position raised to its eye), `rotation_y` the agent's
    /// `rotation["y"]` (degrees, clockwise seen from above, 0 looking along +z) and `horizon`
    /// its `cameraHorizon` (degrees, positive looks down). AI2-THOR's world frame is SPEC's, so
    /// nothing is flipped.
    pub fn from_thor(camera_position: [f64; 3], rotation_y: f64, horizon: f64) -> Self {
        Self {
            position: camera_position,
            yaw: rotation_y,
            horizon,
        }
    }

    /// Camera-to-world rotation applied to a camera-frame direction.
    pub fn to_world(&self, v: [f64; 3]) -> [f64; 3] {
        self.rotation().apply(v)
    }

    /// The camera-to-world rotation, its sines and cosines taken once (a renderer turns
    /// every pixel's ray by it).
    pub fn rotation(&self) -> Rotation {
        let (sp, cp) = self.horizon.to_radians().sin_cos();
        let (sy, cy) = self.yaw.to_radians().sin_cos();
        Rotation { sp, cp, sy, cy }
    }

    /// The 4x4 camera-to-world matrix, row-major (`poses.npy` of SPEC section 9).
    pub fn matrix(&self) -> [[f32; 4]; 4] {
        let (x, y, z) = (
            self.to_world([1.0, 0.0, 0.0]),
            self.to_world([0.0, 1.0, 0.0]),
            self.to_world([0.0, 0.0, 1.0]),
        );
        let p = self.position;
        [
            [x[0] as f32, y[0] as f32, z[0] as f32, p[0] as f32],
            [x[1] as f32, y[1] as f32, z[1] as f32, p[1] as f32],
            [x[2] as f32, y[2] as f32, z[2] as f32, p[2] as f32],
            [0.0, 0.0, 0.0, 1.0],
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The rotation taken once turns as the pitch then `geometry::turn` did, bit for bit.
    #[test]
    fn a_rotation_taken_once_turns_as_pitch_then_yaw() {
        for (yaw, horizon) in [(0.0, 0.0), (90.0, 30.0), (-137.5, -12.25), (359.9, 60.0)] {
            let cam = CameraPose {
                position: [0.0; 3],
                yaw,
                horizon,
            };
            for v in [[1.0, 0.0, 0.0], [0.3, -0.7, 1.0], [-1.2, 0.4, 1.0]] {
                let (sp, cp) = f64::to_radians(horizon).sin_cos();
                let p = [v[0], v[1] * cp - v[2] * sp, v[1] * sp + v[2] * cp];
                assert_eq!(cam.to_world(v), super::super::geometry::turn(yaw, p));
            }
        }
    }

    fn close(a: &[f32], b: &[f32]) -> bool {
        a.iter().zip(b).all(|(x, y)| (x - y).abs() < 1e-6)
    }

    /// Hand-worked AI2-THOR cases: RoomR's 224 x 224 frames at fieldOfView 90 have f = 112; a
    /// 300 x 200 frame at 60 degrees has f = 100 / tan 30 = 173.205 (81.8 degrees across).
    #[test]
    fn thor_field_of_view_is_vertical() {
        let k = Intrinsics::from_thor(224, 224, 90.0);
        assert!((k.fx - 112.0).abs() < 1e-9 && (k.fy - 112.0).abs() < 1e-9);
        assert_eq!((k.cx, k.cy), (112.0, 112.0));
        let k = Intrinsics::from_thor(300, 200, 60.0);
        assert!((k.fy - 173.205_080_756_887_7).abs() < 1e-9 && k.fx == k.fy);
        assert_eq!((k.cx, k.cy), (150.0, 100.0));
        let across = 2.0 * (150.0 / k.fx).atan().to_degrees();
        assert!((across - 81.787).abs() < 1e-3, "{across}");
        assert!(k.validate().is_ok());
        for fov in [180.0, 1e-300, 0.5, 179.5] {
            let err = Intrinsics::from_thor(224, 224, fov).validate().unwrap_err();
            assert!(err.contains("fields of view"), "{fov}: {err}");
        }
        let off = Intrinsics {
            cx: 1e300,
            ..Intrinsics::from_thor(224, 224, 90.0)
        };
        assert!(off.validate().unwrap_err().contains("principal point"));
    }

    /// Rotation 0, horizon 0 is the identity; rotation 90 looks along +x with its right along
    /// -z (clockwise from above in the left-handed frame); horizon 30 tilts the view axis down
    /// to (0, -1/2, sqrt 3 / 2) and the up axis forward.
    #[test]
    fn thor_poses_follow_unity_conventions() {
        let col = |m: &[[f32; 4]; 4], c: usize| [m[0][c], m[1][c], m[2][c]];
        let m = CameraPose::from_thor([1.0, 1.5, -2.0], 0.0, 0.0).matrix();
        for c in 0..3 {
            let mut e = [0.0; 3];
            e[c] = 1.0;
            assert!(close(&col(&m, c), &e), "{m:?}");
        }
        assert_eq!(col(&m, 3), [1.0, 1.5, -2.0]);
        let m = CameraPose::from_thor([0.0; 3], 90.0, 0.0).matrix();
        assert!(close(&col(&m, 2), &[1.0, 0.0, 0.0]), "{m:?}");
        assert!(close(&col(&m, 0), &[0.0, 0.0, -1.0]), "{m:?}");
        let h = 0.5 * 3f32.sqrt();
        let m = CameraPose::from_thor([0.0; 3], 0.0, 30.0).matrix();
        assert!(close(&col(&m, 2), &[0.0, -0.5, h]), "{m:?}");
        assert!(close(&col(&m, 1), &[0.0, h, 0.5]), "{m:?}");
        let m = CameraPose::from_thor([0.0; 3], 90.0, 30.0).matrix();
        assert!(close(&col(&m, 2), &[h, -0.5, 0.0]), "{m:?}");
    }
}
