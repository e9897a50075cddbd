//! The WGSL programs, one per kernel family (files in `shaders/`). Helper files are concatenated
//! in front of the kernels that use them; WGSL has no include.

use crate::gpu::Shader;

macro_rules! shader {
    ($name:literal $(, $helper:literal)*) => {
        Shader {
            name: $name,
            source: concat!(
                $(include_str!(concat!("../shaders/", $helper, ".wgsl")), "\n",)*
                include_str!(concat!("../shaders/", $name, ".wgsl"))
            ),
        }
    };
}

pub static LINEAR: Shader = shader!("linear", "gelu");
pub static NORM: Shader = shader!("norm");
pub static ELEMENTWISE: Shader = shader!("elementwise", "gelu");
pub static ATTENTION: Shader = shader!("attention");
pub static ROWS: Shader = shader!("rows");
pub static FILL: Shader = shader!("fill");
pub static RANDOM: Shader = shader!("random", "philox");
pub static BRIDGE: Shader = shader!("bridge", "philox");
pub static TOKENS: Shader = shader!("tokens");
pub static POINTER: Shader = shader!("pointer");
pub static FUSE: Shader = shader!("fuse");
pub static VOXEL: Shader = shader!("voxel");
pub static PROJECT: Shader = shader!("project");
pub static GMM: Shader = shader!("gmm");
pub static TSDF: Shader = shader!("tsdf", "volume");
pub static RAYCAST: Shader = shader!("raycast", "volume");
pub static MEDIAN: Shader = shader!("median");

/// Every program the engine compiles.
pub static ALL: &[&Shader] = &[
    &LINEAR,
    &NORM,
    &ELEMENTWISE,
    &ATTENTION,
    &ROWS,
    &FILL,
    &RANDOM,
    &BRIDGE,
    &TOKENS,
    &POINTER,
    &FUSE,
    &VOXEL,
    &PROJECT,
    &GMM,
    &TSDF,
    &RAYCAST,
    &MEDIAN,
];

/// Files in `shaders/` that are only prepended to others (not programs of their own).
pub static HELPERS: &[&str] = &["gelu", "philox", "volume"];
