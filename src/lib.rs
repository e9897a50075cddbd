//! unshuffle: visual room rearrangement by Brownian-bridge diffusion, in Rust and WGSL.
//!
//! The pipeline (SPEC.md section 1) runs on one of three backends (section 2): WGSL kernels on a
//! hardware adapter (`gpu`) or on the software adapter (`fallback`), or native Rust (`cpu`).
//! Stages are written once against [`Device`] and its tensor ops.

pub mod backend;
pub mod bench;
pub mod bridge;
pub mod episodes;
pub mod error;
pub mod eval;
pub mod gpu;
pub mod io;
pub mod model;
pub mod ops;
pub mod perception;
pub mod plan;
pub mod raster;
pub mod rng;
pub mod scene;
pub mod shaders;
pub mod sim;
pub mod tokens;
pub mod train;
pub mod view;

pub use backend::tensor::Tensor;
pub use backend::{BackendKind, Device};
pub use error::{Error, Result};
pub use ops::Activation;
