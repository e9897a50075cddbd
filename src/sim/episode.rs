//! Episodes (SPEC sections 3 and 9): a room, its shuffle and the camera intrinsics, stored as
//! `episode.json`, which determines the episode's frames completely. Splits have fixed seeds:
//! train 80, val 20, test 20 room layouts (room types in turn), 50 episodes each.
//!
//! Version 2 adds openables (listed after the pickupables in `objects`, with openness in
//! their poses), openness changes, and the observation knobs; version 1 files are still read
//! (they have none of these).

use super::catalog::{RoomType, Shape};
use super::layout::{generate, generate_house};
use super::room::{Room, RoomObject};
use super::shuffle::shuffle;
use crate::error::{Error, Result};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::Stage;
use crate::scene::geometry::OrientedBox;
use serde::{Deserialize, Serialize};
use std::path::Path;

pub const EPISODE_VERSION: u32 = 2;
/// The versions this build reads.
const READS: [u32; 2] = [1, 2];
/// Episodes per room layout (RoomR's).
pub const EPISODES_PER_LAYOUT: usize = 50;
/// Frames per stage by default, and at most (SPEC section 3).
pub const MAX_FRAMES: usize = 64;
/// Pixels an object needs in a stage's frames to count as seen there (`gen --stats`).
pub const VISIBLE_PIXELS: usize = 20;
pub use crate::scene::camera::MAX_RESOLUTION;
/// The largest room side (and object size), metres: RoomR's houses are under 20 m.
pub const MAX_ROOM_SIZE: f64 = 50.0;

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

/// A pose as `episode.json` writes it: the box and its 8 corners (corner i has local signs bit
/// 0: x, bit 1: y, bit 2: z).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pose {
    pub center: [f64; 3],
    pub yaw: f64,
    pub size: [f64; 3],
    pub corners: [[f64; 3]; 8],
    /// An openable's openness in [0, 1] (its box is the moving part's at that openness).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub openness: Option<f64>,
}

impl From<&OrientedBox> for Pose {
    fn from(b: &OrientedBox) -> Self {
        Self {
            center: b.center,
            yaw: b.yaw,
            size: b.size,
            corners: b.corners(),
            openness: None,
        }
    }
}

impl Pose {
    /// An openable's pose: its part's box at `openness`.
    pub fn openable(b: &OrientedBox, openness: f64) -> Self {
        Self {
            openness: Some(openness),
            ..Self::from(b)
        }
    }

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
    /// A pickupable's room surface in the goal state.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub surface: Option<usize>,
    /// An openable's index in the room's `openables`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub openable: Option<usize>,
    pub goal: Pose,
    pub start: Pose,
}

/// Standard deviations of the camera pose noise that perception is given (the renderer uses
/// the true poses): position in metres (each axis), yaw and horizon in degrees.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct PoseNoise {
    pub position: f64,
    pub yaw: f64,
    pub horizon: f64,
}

impl PoseNoise {
    pub fn is_zero(&self) -> bool {
        self.position == 0.0 && self.yaw == 0.0 && self.horizon == 0.0
    }
}

/// `POSITION,YAW,HORIZON`: three finite standard deviations >= 0 (metres, degrees, degrees).
impl std::str::FromStr for PoseNoise {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let v: Vec<f64> = text
            .split(',')
            .map(|p| p.trim().parse::<f64>().map_err(|e| format!("{p:?}: {e}")))
            .collect::<std::result::Result<_, _>>()?;
        match v[..] {
            [position, yaw, horizon] if v.iter().all(|x| x.is_finite() && *x >= 0.0) => Ok(Self {
                position,
                yaw,
                horizon,
            }),
            _ => Err(format!(
                "{text:?}: expected three finite standard deviations >= 0, POSITION_M,YAW_DEG,HORIZON_DEG"
            )),
        }
    }
}

/// Robustness knobs of the observations (SPEC section 3), off by default and recorded in
/// episode.json, so that every command rendering the episode makes the same frames.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Observation {
    /// Frames per stage: the first N of the coverage trajectory (an exploration budget).
    pub frames_per_stage: usize,
    pub pose_noise: PoseNoise,
}

impl Default for Observation {
    fn default() -> Self {
        Self {
            frames_per_stage: MAX_FRAMES,
            pose_noise: PoseNoise::default(),
        }
    }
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
    /// Indices (into `objects`) of the openables whose openness the shuffle changed.
    #[serde(default)]
    pub opened: Vec<usize>,
    #[serde(default)]
    pub observation: Observation,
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
        Self::generate_with(split, layout, index, house, false, intrinsics)
    }

    /// `generate`, with `twins`: the same layouts with about half the objects exact copies of
    /// others (several identical objects a scene; `gen --twins`).
    pub fn generate_with(
        split: Split,
        layout: usize,
        index: usize,
        house: bool,
        twins: bool,
        intrinsics: Intrinsics,
    ) -> Self {
        let layout_seed = split.base_seed() + layout as u64 + if house { 500_000 } else { 0 };
        let room = if house {
            generate_house(layout_seed, twins)
        } else {
            generate(RoomType::ALL[layout % 4], layout_seed, twins)
        };
        let seed = layout_seed * 1000 + index as u64;
        let s = shuffle(&room, seed);
        let mut objects: Vec<EpisodeObject> = room
            .objects
            .iter()
            .zip(&s.start)
            .map(|(o, start)| EpisodeObject {
                name: o.name.clone(),
                category: o.category.clone(),
                pickupable: true,
                shape: o.shape,
                colour: o.colour,
                surface: Some(o.surface),
                openable: None,
                goal: Pose::from(&o.pose),
                start: Pose::from(start),
            })
            .collect();
        let first_openable = objects.len();
        let mut per_category = std::collections::HashMap::new();
        for (j, (op, &start)) in room.openables.iter().zip(&s.openness).enumerate() {
            let n = per_category
                .entry(op.part.category.as_str())
                .or_insert(0usize);
            objects.push(EpisodeObject {
                name: format!("{}_{n}", op.part.category),
                category: op.part.category.clone(),
                pickupable: false,
                shape: Shape::Box,
                colour: op.colour,
                surface: None,
                openable: Some(j),
                goal: Pose::openable(&op.part.outline_at(op.openness), op.openness),
                start: Pose::openable(&op.part.outline_at(start), start),
            });
            *n += 1;
        }
        // The objects live in the episode's `objects` (goal and start poses, openness); the
        // stored room is the geometry alone (`goal_room` puts them back).
        let mut room = Room {
            objects: Vec::new(),
            ..room
        };
        for o in &mut room.openables {
            o.openness = 0.0;
        }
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
            opened: s.opened.iter().map(|j| first_openable + j).collect(),
            observation: Observation::default(),
        }
    }

    /// Checks what the simulator indexes by: objects list the pickupables first and then the
    /// room's openables in order (ids and scoring rely on it); every index in range; the
    /// observation knobs in their domains.
    fn validate(&self) -> std::result::Result<(), String> {
        // Ids name files (`eval --dump`'s METHOD/ID.json) and directories.
        let id = Path::new(&self.id);
        if self.id.contains(['/', '\\']) || id.components().count() != 1 || id.file_name().is_none()
        {
            return Err(format!(
                "id {:?}: an episode id is a plain name (no `/` or `\\`, not `.` or `..`)",
                self.id
            ));
        }
        let room = &self.room;
        self.intrinsics.validate()?;
        if !room
            .size
            .iter()
            .all(|s| s.is_finite() && (0.5..=MAX_ROOM_SIZE).contains(s))
        {
            return Err(format!(
                "room.size {:?}: each side 0.5 to {MAX_ROOM_SIZE} m",
                room.size
            ));
        }
        for (i, o) in self.objects.iter().enumerate() {
            for pose in [&o.goal, &o.start] {
                let finite = pose.center.iter().chain(&pose.size).all(|v| v.is_finite())
                    && pose.yaw.is_finite();
                let far = pose.center.iter().any(|c| c.abs() > 2.0 * MAX_ROOM_SIZE);
                if !finite || far || pose.size.iter().any(|&s| s <= 0.0 || s > MAX_ROOM_SIZE) {
                    return Err(format!(
                        "objects[{i}] ({}): pose centre {:?}, yaw {}, size {:?} (finite, centres within {} m of the origin, sizes positive)",
                        o.name, pose.center, pose.yaw, pose.size, 2.0 * MAX_ROOM_SIZE
                    ));
                }
            }
        }
        let first = self.objects.iter().take_while(|o| o.pickupable).count();
        let openables_ok = self.objects.len() - first == room.openables.len()
            && self.objects[first..].iter().enumerate().all(|(j, o)| {
                !o.pickupable
                    && o.openable == Some(j)
                    && o.goal.openness.is_some_and(|v| (0.0..=1.0).contains(&v))
                    && o.start.openness.is_some_and(|v| (0.0..=1.0).contains(&v))
            });
        if !openables_ok {
            return Err(format!(
                "objects must list the {first} pickupables first, then the room's {} openables in order, each with goal and start openness in [0, 1]",
                room.openables.len()
            ));
        }
        let (nr, ns, no) = (
            room.receptacles.len(),
            room.surfaces.len(),
            room.openables.len(),
        );
        for (i, sf) in room.surfaces.iter().enumerate() {
            if sf.receptacle >= nr || sf.openable.is_some_and(|j| j >= no) {
                return Err(format!("room.surfaces[{i}]: receptacle {} or openable {:?} out of range ({nr} receptacles, {no} openables)", sf.receptacle, sf.openable));
            }
        }
        for (j, op) in room.openables.iter().enumerate() {
            if op.receptacle >= nr {
                return Err(format!(
                    "room.openables[{j}].receptacle {} of {nr}",
                    op.receptacle
                ));
            }
        }
        for (k, o) in self.objects[..first].iter().enumerate() {
            if o.surface.is_none_or(|sf| sf >= ns) {
                return Err(format!(
                    "objects[{k}] ({}): surface {:?} of {ns}",
                    o.name, o.surface
                ));
            }
        }
        if let Some(k) = self.moved.iter().find(|&&k| k >= first) {
            return Err(format!(
                "moved: {k} is not a pickupable (there are {first})"
            ));
        }
        if self.same_receptacle.len() != self.moved.len() {
            return Err(format!(
                "same_receptacle has {} entries for {} moved objects",
                self.same_receptacle.len(),
                self.moved.len()
            ));
        }
        if let Some(k) = self
            .opened
            .iter()
            .find(|&&k| k < first || k >= self.objects.len())
        {
            return Err(format!(
                "opened: {k} is not an openable (objects {first}..{})",
                self.objects.len()
            ));
        }
        let obs = self.observation;
        if !(1..=MAX_FRAMES).contains(&obs.frames_per_stage) {
            return Err(format!(
                "observation.frames_per_stage {}: must be 1 to {}",
                obs.frames_per_stage, MAX_FRAMES
            ));
        }
        let n = obs.pose_noise;
        if ![n.position, n.yaw, n.horizon]
            .iter()
            .all(|v| v.is_finite() && *v >= 0.0)
        {
            return Err(format!(
                "observation.pose_noise {n:?}: standard deviations must be finite and >= 0"
            ));
        }
        Ok(())
    }

    /// The pickupable objects' indices (all but the openables).
    pub fn pickupables(&self) -> impl Iterator<Item = usize> + '_ {
        (0..self.objects.len()).filter(|&k| self.objects[k].pickupable)
    }

    /// Every openable's openness in `stage` (index: the room's openables).
    pub fn openness(&self, stage: Stage) -> Vec<f64> {
        let mut out = vec![0.0; self.room.openables.len()];
        for o in &self.objects {
            if let Some(j) = o.openable {
                let pose = match stage {
                    Stage::Walkthrough => &o.goal,
                    Stage::Unshuffle => &o.start,
                };
                if let Some(v) = out.get_mut(j) {
                    *v = pose.openness.unwrap_or(0.0);
                }
            }
        }
        out
    }

    /// Every change of the shuffle: the moved objects, then the openables it opened or closed.
    pub fn changed(&self) -> impl Iterator<Item = usize> + '_ {
        self.moved.iter().chain(&self.opened).copied()
    }

    /// Per moved object: whether it has at least `VISIBLE_PIXELS` pixels in the frames of
    /// both stages (`counts[stage][k]`: pixels of object k).
    pub fn moved_visible_in_both(&self, counts: [&[usize]; 2]) -> Vec<bool> {
        self.seen_in_both(&self.moved, counts)
    }

    /// Per object of `which`: whether it has at least `VISIBLE_PIXELS` pixels in both stages.
    pub fn seen_in_both(&self, which: &[usize], counts: [&[usize]; 2]) -> Vec<bool> {
        let min = VISIBLE_PIXELS;
        which
            .iter()
            .map(|&k| counts[0][k] >= min && counts[1][k] >= min)
            .collect()
    }

    /// The room with its pickupables in their goal poses and its openables at their goal
    /// openness.
    pub fn goal_room(&self) -> Room {
        let mut room = self.room.clone();
        room.objects = self
            .objects
            .iter()
            .filter(|o| o.pickupable)
            .map(|o| RoomObject {
                name: o.name.clone(),
                category: o.category.clone(),
                shape: o.shape,
                colour: o.colour,
                pose: o.goal.oriented_box(),
                surface: o.surface.unwrap_or(0),
            })
            .collect();
        for (o, v) in room
            .openables
            .iter_mut()
            .zip(self.openness(Stage::Walkthrough))
        {
            o.openness = v;
        }
        room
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
        let text = std::fs::read_to_string(&file).map_err(Error::io(&file))?;
        let e: Episode = serde_json::from_str(&text).map_err(|err| Error::Format {
            path: file.clone(),
            msg: format!("invalid episode: {err}"),
        })?;
        if !READS.contains(&e.version) {
            return Err(Error::Format {
                path: file,
                msg: format!(
                    "episode version {} (this build reads versions {READS:?})",
                    e.version
                ),
            });
        }
        e.validate()
            .map_err(|msg| Error::Format { path: file, msg })?;
        Ok(e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::stats::Stats;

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
        assert_eq!(back.goal_room().objects.len(), e.pickupables().count());
        assert_eq!(
            back.goal_room().goal_openness(),
            e.openness(Stage::Walkthrough)
        );
        std::fs::write(dir.join("episode.json"), "{}").unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(
            err.contains("episode.json") && err.contains("invalid episode"),
            "{err}"
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// The whole val and test splits of rooms (generation only: 4000 episodes a second) keep
    /// every figure benchmark v2 holds against RoomR within its band; houses keep theirs.
    #[test]
    fn splits_keep_the_roomr_bands() {
        let intr = Intrinsics::with_fov(32, 32, 90.0);
        for (split, houses) in [
            (Split::Val, false),
            (Split::Test, false),
            (Split::Val, true),
        ] {
            let episodes: Vec<Episode> = (0..split.layouts() * EPISODES_PER_LAYOUT)
                .map(|i| {
                    Episode::generate(
                        split,
                        i % split.layouts(),
                        i / split.layouts(),
                        houses,
                        intr,
                    )
                })
                .collect();
            let stats = Stats::of(&episodes, &[]);
            for r in stats.rows(houses) {
                assert!(
                    r.within != Some(false),
                    "{split:?} houses {houses}: {} = {} outside {:?}",
                    r.statistic,
                    r.ours,
                    r.band
                );
            }
            // Uniform 1-5 changes: each count within 25% of a fifth.
            for c in stats.changes_histogram {
                assert!(
                    (150..=250).contains(&c),
                    "{split:?}: {:?}",
                    stats.changes_histogram
                );
            }
        }
    }

    #[test]
    fn pose_noise_parses_and_refuses_bad_values() {
        let n: PoseNoise = "0.05,2,1.5".parse().unwrap();
        assert_eq!((n.position, n.yaw, n.horizon), (0.05, 2.0, 1.5));
        for bad in ["0.05,2", "a,1,1", "-1,0,0", "inf,0,0", "1,2,3,4"] {
            assert!(bad.parse::<PoseNoise>().is_err(), "{bad}");
        }
    }

    #[test]
    fn unknown_versions_are_refused_and_version_1_is_read() {
        let dir = std::env::temp_dir().join(format!("unshuffle-version-{}", std::process::id()));
        let mut e = Episode::generate(Split::Val, 1, 0, false, Intrinsics::with_fov(32, 32, 90.0));
        e.version = 3;
        e.write(&dir).unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(
            err.contains("episode version 3") && err.contains("episode.json"),
            "{err}"
        );
        // A version 1 file: no openables, no observation knobs, every object pickupable.
        let mut v1 = e.clone();
        v1.version = 1;
        v1.objects.retain(|o| o.pickupable);
        v1.room.openables.clear();
        for s in &mut v1.room.surfaces {
            s.openable = None;
        }
        v1.opened.clear();
        let mut json = serde_json::to_value(&v1).unwrap();
        json.as_object_mut().unwrap().remove("observation");
        json.as_object_mut().unwrap().remove("opened");
        std::fs::write(dir.join("episode.json"), json.to_string()).unwrap();
        let back = Episode::read(&dir).unwrap();
        // Indices out of range are refused with the field named, before anything uses them.
        let mut bad = e.clone();
        bad.version = 2;
        bad.moved.push(bad.objects.len() + 5);
        bad.same_receptacle.push(false);
        bad.write(&dir).unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(err.contains("moved"), "{err}");
        let mut bad = e.clone();
        bad.version = 2;
        bad.room.openables[0].receptacle = 99;
        bad.write(&dir).unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(err.contains("room.openables[0].receptacle"), "{err}");
        let mut bad = e.clone();
        bad.version = 2;
        bad.observation.frames_per_stage = 0;
        bad.write(&dir).unwrap();
        let err = Episode::read(&dir).unwrap_err().to_string();
        assert!(err.contains("frames_per_stage"), "{err}");
        std::fs::write(dir.join("episode.json"), json.to_string()).unwrap();
        assert_eq!(back.observation, Observation::default());
        assert!(back.room.openables.is_empty() && back.opened.is_empty());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
