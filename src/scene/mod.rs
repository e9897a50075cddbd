//! What a recording is, below both the simulator and perception: the camera model (pinhole
//! intrinsics, camera poses, AI2-THOR's conventions). The synthetic benchmark is one producer
//! of such observations; a user's recordings are another. (Issue 29 brings stage frames,
//! openables and oriented boxes here too.)

pub mod camera;
pub mod frames;
pub mod geometry;
pub mod openable;
