//! Simulator episodes through perception, above both: what needs an episode's ground truth.
//! Perception knows frames, a camera and openable parts alone (a user's recording has no more);
//! here a directory of benchmark episodes is perceived into a labelled token data set
//! (`perceive`), the training pairs are labelled from the simulator's object ids (`labels`),
//! and perception is scored against the simulator's truth (`quality`).

pub mod condition;
pub mod labels;
pub mod perceive;
pub mod quality;

use crate::perception::pipeline::Scene;
use crate::sim::episode::Episode;

/// A simulator episode as perception sees it: its id, its camera and its openable parts.
pub fn scene(e: &Episode) -> Scene<'_> {
    Scene {
        id: &e.id,
        intrinsics: &e.intrinsics,
        openables: e.room.openables.iter().map(|o| o.part.clone()).collect(),
    }
}
