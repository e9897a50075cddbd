//! Fusion: back-projecting every depth pixel with its camera pose and intrinsics into world
//! xyz with its colour and object id (SPEC section 4). This is the native implementation; its
//! WGSL twin is the perception issue's.

use crate::error::Result;
use crate::sim::episode::Intrinsics;
use crate::sim::frames::StageFrames;
use std::io::Write;
use std::path::Path;

/// A world point cloud.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Cloud {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
    pub ids: Vec<u32>,
    /// Pixels skipped for depth 0, NaN or infinite.
    pub skipped: usize,
}

/// Back-projects every valid depth pixel: camera point ((u + 1/2 - cx)/fx z, -(v + 1/2 - cy)/fy
/// z, z), then the camera-to-world pose.
pub fn fuse(frames: &StageFrames, intr: &Intrinsics) -> Cloud {
    let (w, h) = (frames.width, frames.height);
    let mut cloud = Cloud::default();
    for f in 0..frames.frames {
        let m = &frames.poses[f];
        for v in 0..h {
            for u in 0..w {
                let i = (f * h + v) * w + u;
                let z = frames.depth[i];
                if !(z.is_finite() && z > 0.0) {
                    cloud.skipped += 1;
                    continue;
                }
                let x = ((u as f64 + 0.5 - intr.cx) / intr.fx) as f32 * z;
                let y = -((v as f64 + 0.5 - intr.cy) / intr.fy) as f32 * z;
                let p: [f32; 3] =
                    std::array::from_fn(|r| m[r][0] * x + m[r][1] * y + m[r][2] * z + m[r][3]);
                cloud.xyz.push(p);
                cloud.rgb.push([
                    frames.rgb[i * 3],
                    frames.rgb[i * 3 + 1],
                    frames.rgb[i * 3 + 2],
                ]);
                cloud.ids.push(frames.ids[i]);
            }
        }
    }
    cloud
}

impl Cloud {
    /// Binary little-endian PLY (x, y, z float; red, green, blue uchar; id uint) for Open3D,
    /// MeshLab or CloudCompare.
    pub fn write_ply(&self, path: &Path) -> Result<()> {
        let mut bytes = Vec::with_capacity(64 + self.xyz.len() * 19);
        write!(
            bytes,
            "ply\nformat binary_little_endian 1.0\nelement vertex {}\nproperty float x\nproperty float y\nproperty float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nproperty uint id\nend_header\n",
            self.xyz.len()
        )
        .expect("in memory");
        for ((p, c), id) in self.xyz.iter().zip(&self.rgb).zip(&self.ids) {
            for v in p {
                bytes.extend_from_slice(&v.to_le_bytes());
            }
            bytes.extend_from_slice(c);
            bytes.extend_from_slice(&id.to_le_bytes());
        }
        crate::io::write_atomic(path, &bytes)
    }
}
