//! Episodes (SPEC sections 3 and 9): a room, its shuffle and the camera intrinsics, stored as
//! `episode.json`, which determines the episode's frames completely. Splits have fixed seeds:
//! train 80, val 20, test 20 room layouts (room types in turn), 50 episodes each.

use super::catalog::{RoomType, Shape};
use super::geometry::OrientedBox;
use super::room::{generate, generate_house, Room, RoomObject};
use super::shuffle::shuffle;
use crate::error::{Error, Result};
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const EPISODE_VERSION: u32 = 1;
/// Episodes per room layout (RoomR's).
pub const EPISODES_PER_LAYOUT: usize = 50;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Split {
    Train,
    Val,
    Test,
}

impl Split {
    pub fn layouts(self) -> usize {
        match self {
            Split::Train => 80,
            Split::Val | Split::Test => 20,
        }
    }

    fn base_seed(self) -> u64 {
        match self {
            Split::Train => 1_000_000,
            Split::Val => 2_000_000,
            Split::Test => 3_000_000,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Split::Train => "train",
            Split::Val => "val",
            Split::Test => "test",
        }
    }
}

/// The two stages of an episode: the goal state (walkthrough) and the shuffled one.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Stage {
    Walkthrough,
    Unshuffle,
}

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

impl Intrinsics {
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

/// A pose as `episode.json` writes it: the box and its 8 corners (corner i has local signs bit
/// 0: x, bit 1: y, bit 2: z).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub center: [f64; 3],
    pub yaw: f64,
    pub size: [f64; 3],
    pub corners: [[f64; 3]; 8],
}

impl From<&OrientedBox> for Pose {
    fn from(b: &OrientedBox) -> Self {
        Self {
            center: b.center,
            yaw: b.yaw,
            size: b.size,
            corners: b.corners(),
        }
    }
}

impl Pose {
    pub fn oriented_box(&self) -> OrientedBox {
        OrientedBox {
            center: self.center,
            yaw: self.yaw,
            size: self.size,
        }
    }
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeObject {
    pub name: String,
    pub category: String,
    pub pickupable: bool,
    pub shape: Shape,
    pub colour: [f32; 3],
    /// Index of the room surface it rests on in the goal state.
    pub surface: usize,
    pub goal: Pose,
    pub start: Pose,
}

#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Episode {
    pub version: u32,
    pub id: String,
    pub split: Split,
    pub layout: usize,
    /// From the multi-room house set (else a single room).
    #[serde(default)]
    pub house: bool,
    pub seed: u64,
    pub room: Room,
    pub intrinsics: Intrinsics,
    pub objects: Vec<EpisodeObject>,
    /// Indices of the objects the shuffle moved.
    pub moved: Vec<usize>,
    /// Per moved object: whether it stayed on the same receptacle.
    pub same_receptacle: Vec<bool>,
}

impl Episode {
    /// Episode `index` of room layout `layout` in `split`: a single room (room types in turn)
    /// or, with `house`, a house of 2-4 rooms.
    pub fn generate(
        split: Split,
        layout: usize,
        index: usize,
        house: bool,
        intrinsics: Intrinsics,
    ) -> Self {
        let layout_seed = split.base_seed() + layout as u64 + if house { 500_000 } else { 0 };
        let room = if house {
            generate_house(layout_seed)
        } else {
            generate(RoomType::ALL[layout % 4], layout_seed)
        };
        let seed = layout_seed * 1000 + index as u64;
        let s = shuffle(&room, seed);
        let objects = room
            .objects
            .iter()
            .zip(&s.start)
            .map(|(o, start)| EpisodeObject {
                name: o.name.clone(),
                category: o.category.clone(),
                pickupable: true,
                shape: o.shape,
                colour: o.colour,
                surface: o.surface,
                goal: Pose::from(&o.pose),
                start: Pose::from(start),
            })
            .collect();
        // The objects live in the episode's `objects` (goal and start poses); the stored room
        // is the geometry alone.
        let room = Room {
            objects: Vec::new(),
            ..room
        };
        Self {
            version: EPISODE_VERSION,
            id: format!(
                "{}{}_{layout:03}_{index:02}",
                split.name(),
                if house { "_house" } else { "" }
            ),
            split,
            layout,
            house,
            seed,
            room,
            intrinsics,
            objects,
            moved: s.moved,
            same_receptacle: s.same_receptacle,
        }
    }

    /// Per moved object: whether it has at least `VISIBLE_PIXELS` pixels in the frames of
    /// both stages (`counts[stage][k]`: pixels of object k).
    pub fn moved_visible_in_both(&self, counts: [&[usize]; 2]) -> Vec<bool> {
        let min = super::frames::VISIBLE_PIXELS;
        self.moved
            .iter()
            .map(|&k| counts[0][k] >= min && counts[1][k] >= min)
            .collect()
    }

    /// The room with its objects in their goal poses.
    pub fn goal_room(&self) -> Room {
        let mut room = self.room.clone();
        room.objects = self
            .objects
            .iter()
            .map(|o| RoomObject {
                name: o.name.clone(),
                category: o.category.clone(),
                shape: o.shape,
                colour: o.colour,
                pose: o.goal.oriented_box(),
                surface: o.surface,
            })
            .collect();
        room
    }

    /// The room with its objects in the poses of `stage`, and the stage's poses.
    pub fn stage_scene(&self, stage: Stage) -> super::render::Scene {
        let room = self.goal_room();
        let poses: Vec<OrientedBox> = self
            .objects
            .iter()
            .map(|o| match stage {
                Stage::Walkthrough => o.goal.oriented_box(),
                Stage::Unshuffle => o.start.oriented_box(),
            })
            .collect();
        super::render::Scene::new(&room, &poses)
    }

    pub fn write(&self, dir: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("episode serialises");
        crate::io::write_atomic(&dir.join("episode.json"), text.as_bytes())
    }

    /// The episode directories in `dir` (those holding an episode.json), sorted by name.
    pub fn list(dir: &Path) -> Result<Vec<std::path::PathBuf>> {
        let io = |source| Error::Io {
            path: dir.to_path_buf(),
            source,
        };
        let mut dirs = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(io)? {
            let path = entry.map_err(io)?.path();
            if path.join("episode.json").is_file() {
                dirs.push(path);
            }
        }
        dirs.sort();
        if dirs.is_empty() {
            return Err(Error::Format {
                path: dir.to_path_buf(),
                msg: "no episode directories (with an episode.json) in it".into(),
            });
        }
        Ok(dirs)
    }

    /// Reads `episode.json` from an episode directory (or the file itself).
    pub fn read(path: &Path) -> Result<Self> {
        let file = if path.is_dir() {
            path.join("episode.json")
        } else {
            path.to_path_buf()
        };
        let text = std::fs::read_to_string(&file).map_err(|source| Error::Io {
            path: file.clone(),
            source,
        })?;
        let e: Episode = serde_json::from_str(&text).map_err(|err| Error::Format {
            path: file.clone(),
            msg: format!("invalid episode: {err}"),
        })?;
        if e.version != EPISODE_VERSION {
            return Err(Error::Format {
                path: file,
                msg: format!(
                    "episode version {} (this build reads {EPISODE_VERSION})",
                    e.version
                ),
            });
        }
        Ok(e)
    }
}

/// Statistics of a set of episodes (`unshuffle gen --stats`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct Stats {
    pub episodes: usize,
    pub objects_mean: f64,
    pub objects_min: usize,
    pub objects_max: usize,
    pub moves_mean: f64,
    /// Episodes with 1..=5 moves.
    pub moves_histogram: [usize; 5],
    pub same_receptacle_share: f64,
    /// Moved objects with at least `frames::VISIBLE_PIXELS` pixels in both stages' frames,
    /// over the episodes whose visibility was measured (`visibility_episodes`).
    pub visible_both_share: Option<f64>,
    pub visibility_episodes: usize,
}

impl Stats {
    /// The statistics of `episodes`; `visible[e]`, where given, says per moved object of
    /// episode e whether it was seen in both stages.
    pub fn of(episodes: &[Episode], visible: &[Vec<bool>]) -> Self {
        let n = episodes.len().max(1) as f64;
        let counts: Vec<usize> = episodes.iter().map(|e| e.objects.len()).collect();
        let mut hist = [0usize; 5];
        for e in episodes {
            hist[e.moved.len().clamp(1, 5) - 1] += 1;
        }
        let moves: usize = episodes.iter().map(|e| e.moved.len()).sum();
        let same: usize = episodes
            .iter()
            .map(|e| e.same_receptacle.iter().filter(|&&s| s).count())
            .sum();
        Self {
            episodes: episodes.len(),
            objects_mean: counts.iter().sum::<usize>() as f64 / n,
            objects_min: counts.iter().copied().min().unwrap_or(0),
            objects_max: counts.iter().copied().max().unwrap_or(0),
            moves_mean: moves as f64 / n,
            moves_histogram: hist,
            same_receptacle_share: same as f64 / moves.max(1) as f64,
            visible_both_share: (!visible.is_empty()).then(|| {
                let seen = visible.iter().flatten().filter(|&&v| v).count();
                seen as f64 / visible.iter().map(Vec::len).sum::<usize>().max(1) as f64
            }),
            visibility_episodes: visible.len(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn episodes_round_trip_through_json_and_are_deterministic() {
        let dir = std::env::temp_dir().join(format!("unshuffle-episode-{}", std::process::id()));
        let e = Episode::generate(
            Split::Val,
            3,
            7,
            false,
            Intrinsics::with_fov(224, 224, 90.0),
        );
        assert_eq!(
            e,
            Episode::generate(
                Split::Val,
                3,
                7,
                false,
                Intrinsics::with_fov(224, 224, 90.0)
            )
        );
        assert!((e.intrinsics.fx - 112.0).abs() < 1e-9);
        e.write(&dir).unwrap();
        let back = Episode::read(&dir).unwrap();
        assert_eq!(back, e);
        assert_eq!(back.goal_room().objects.len(), e.objects.len());
        std::fs::write(dir.join("episode.json"), "{}").unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(
            err.contains("episode.json") && err.contains("invalid episode"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
