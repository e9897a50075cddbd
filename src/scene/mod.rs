//! What a recording is, below both the simulator and perception: the camera model (pinhole
//! intrinsics, camera poses, AI2-THOR's conventions), a stage's frames, oriented boxes and yaw
//! turns, and openable parts as geometry and kinematics. The synthetic benchmark (`sim`) is one
//! producer of such observations; a user's recordings are another. Nothing here imports either.

pub mod camera;
pub mod frames;
pub mod geometry;
pub mod openable;
