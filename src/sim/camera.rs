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
        Ok(())
    }

    /// A square-pixel camera with horizontal field of view `fov_deg`.
    pub fn with_fov(width: u32, height: u32, fov_deg: f64) -> Self {
        let f = 0.5 * width as f64 / (0.5 * fov_deg.to_radians()).tan();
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

/// A camera pose in the world.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct CameraPose {
    pub position: [f64; 3],
    pub yaw: f64,
    pub horizon: f64,
}

impl CameraPose {
    /// Camera-to-world rotation applied to a camera-frame direction.
    pub fn to_world(&self, v: [f64; 3]) -> [f64; 3] {
        let (sp, cp) = self.horizon.to_radians().sin_cos();
        // Pitch about camera x: +horizon tilts the forward axis down.
        let p = [v[0], v[1] * cp - v[2] * sp, v[1] * sp + v[2] * cp];
        let (sy, cy) = self.yaw.to_radians().sin_cos();
        [p[0] * cy + p[2] * sy, p[1], -p[0] * sy + p[2] * cy]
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
