//! Perception (SPEC section 4): from frames to point clouds (and, later, differencing,
//! clustering and EM).

pub mod fuse;
