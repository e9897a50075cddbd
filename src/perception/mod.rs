//! Perception (SPEC section 4): frames to fused clouds, voxel differencing, connected
//! components, batched EM for Gaussian mixtures, and the tokens of SPEC section 5.

// Sides, scenes and axes index several parallel arrays by one loop variable.
#![allow(clippy::needless_range_loop)]

pub mod caps;
pub mod cluster;
pub mod denoise;
pub mod difference;
mod focus;
pub mod fuse;
pub mod gmm;
mod linalg;
pub mod openness;
pub mod photometric;
pub mod pipeline;
pub mod raycast;
pub mod real;
pub mod register;
pub mod revealed;
pub mod tsdf;
