//! The perception pipeline as one API: episodes' frames in, Gaussian mixtures of what changed
//! and the tokens of SPEC section 5 out, batched over episodes.

use super::caps::{changed_stride, em_stride, largest_tokens, warn_if_misaligned, warn_if_thinned};
use super::cluster::components_by_colour;
use super::denoise::{median_depth, residual_noise, MAX_RADIUS};
use super::difference::{difference, DiffParams, Rule, SEEN_THROUGH};
use super::fuse::{camera_point, dot4, fuse_posed, kernel_intrinsics, valid_depth, Bounds};
use super::gmm::{fit, EmBatch, EmParams, Mixtures};
use super::openness::{recognise, SidePoints};
use super::photometric::{self, estimate};
use super::raycast::refuse;
use super::register::register;
use super::revealed::{contrast, not_revealed};
use super::tsdf::FusionParams;
use crate::backend::Device;
use crate::error::{Error, Result};
use crate::scene::camera::Intrinsics;
use crate::scene::frames::StageFrames;
use crate::scene::openable::Openable;
use crate::tokens::OpennessAction;
use crate::tokens::{
    features, state, BatchMeta, EpisodeMeta, TokenBatch, ANCHOR, FEATURES, PLACEMENT_POINTS,
    POSITION_SCALE, TOKEN, TOKENS_VERSION,
};
use std::borrow::Cow;

#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Settings {
    pub diff: DiffParams,
    /// Components with fewer points are noise.
    pub min_points: usize,
    pub em: EmParams,
    /// Neighbouring changed voxels whose mean chromaticities differ by more than this stay in
    /// different components (0: 26-connectivity alone, version 1).
    #[serde(default)]
    pub split_chroma: f32,
    /// Refine the camera poses of both stages against each other before fusion
    /// (`perception::register`): for recorded poses that are not exact.
    #[serde(default)]
    pub register: bool,
    /// Correct the unshuffle stage's colours by the gain the places both stages agree on
    /// show, and raise the colour threshold to the noise they show (`perception::photometric`):
    /// for cameras whose exposure, white balance or noise differ between the walks. Absent
    /// from records before it: off.
    #[serde(default)]
    pub photometric: bool,
    /// Rule v3's volumes (unused by v1 and v2, whose records predate it).
    #[serde(default)]
    pub fusion: FusionParams,
}

/// What a token set and a model's weights record of the perception their tokens came from.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Record {
    pub settings: Settings,
    /// Gaussian depth noise added to the frames, metres.
    pub depth_noise: f64,
}

impl Record {
    /// The settings of the version 1 shipped models and token sets, which recorded none
    /// (`--voxel 0.02`, everything else at version 1's defaults).
    pub fn v1() -> Self {
        Self {
            settings: Settings {
                diff: DiffParams::v1(0.02),
                min_points: 25,
                em: EmParams::default(),
                split_chroma: 0.0,
                register: false,
                photometric: false,
                fusion: FusionParams::default(),
            },
            depth_noise: 0.0,
        }
    }

    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self).expect("settings serialise")
    }

    /// A recorded value (`None`: v1's, see `v1`); `what` names its file in an error.
    pub fn from_json(value: Option<&serde_json::Value>, what: &std::path::Path) -> Result<Self> {
        match value {
            None => Ok(Self::v1()),
            Some(v) => serde_json::from_value(v.clone()).map_err(|e| crate::error::Error::Format {
                path: what.to_path_buf(),
                msg: format!("recorded perception settings: {e}"),
            }),
        }
    }
}

impl Settings {
    /// Checks every setting against its domain (an error names it and its value).
    pub fn validate(&self) -> Result<()> {
        let d = &self.diff;
        let within = |name: &str, v: f32, lo: f32, hi: f32| {
            if v.is_finite() && (lo..=hi).contains(&v) {
                Ok(())
            } else {
                Err(Error::InvalidConfig(format!(
                    "{name} {v}: must be {lo} to {hi}"
                )))
            }
        };
        within("voxel", d.voxel, 0.002, 1.0)?;
        within("margin", d.margin, 0.0, 1.0)?;
        within("margin per metre", d.margin_per_metre, 0.0, 1.0)?;
        within("depth noise", d.depth_noise, 0.0, 1.0)?;
        within("colour", d.colour, 0.0, 2.0)?;
        within("split chroma", self.split_chroma, 0.0, 2.0)?;
        within("fusion voxel", self.fusion.voxel, 0.002, 0.5)?;
        within("truncation", self.fusion.truncation, self.fusion.voxel, 1.0)?;
        within("median noise", self.fusion.median_noise, 0.0, 1.0)?;
        within("median from", self.fusion.median_from, 0.0, 1.0)?;
        if self.fusion.median > MAX_RADIUS {
            return Err(Error::InvalidConfig(format!(
                "median {}: at most {MAX_RADIUS}",
                self.fusion.median
            )));
        }
        if self.fusion.min_views == 0 {
            return Err(Error::InvalidConfig("min views 0: at least 1".into()));
        }
        if self.min_points == 0 {
            return Err(Error::InvalidConfig("min points 0: at least 1".into()));
        }
        Ok(())
    }

    /// Whether two settings make tokens alike: all but the depth noise's share of the margin
    /// and pose registration (a robustness run may perceive noisy frames, or noisy poses
    /// registered, with a model of clean ones).
    pub fn same_tokens(&self, other: &Settings) -> bool {
        let strip = |s: &Settings| {
            let mut s = *s;
            s.diff.depth_noise = 0.0;
            s.register = false;
            if s.diff.rule != Rule::V3 {
                s.fusion = FusionParams::default();
            }
            s
        };
        strip(self) == strip(other)
    }

    /// The settings that differ between `self` and `other` (the depth noise's share of the
    /// margin aside, as in `same_tokens`), one `name: a vs b` each, names as in the JSON record.
    pub fn differences(&self, other: &Settings) -> Vec<String> {
        fn flat(prefix: &str, v: &serde_json::Value, out: &mut Vec<(String, String)>) {
            match v {
                serde_json::Value::Object(m) => {
                    for (k, v) in m {
                        flat(&format!("{prefix}{k}."), v, out);
                    }
                }
                // f32 settings are held widened to f64: shown as f32 when that is exact.
                serde_json::Value::Number(n) => out.push((
                    prefix.trim_end_matches('.').to_string(),
                    match n.as_f64() {
                        Some(x) if x as f32 as f64 == x => (x as f32).to_string(),
                        _ => n.to_string(),
                    },
                )),
                v => out.push((prefix.trim_end_matches('.').to_string(), v.to_string())),
            }
        }
        let fields = |s: &Settings| {
            let mut out = Vec::new();
            flat(
                "",
                &serde_json::to_value(s).expect("settings serialise"),
                &mut out,
            );
            out
        };
        let (a, b) = (fields(self), fields(other));
        a.iter()
            .zip(&b)
            .filter(|((name, x), (_, y))| {
                let fusion_unused = self.diff.rule != Rule::V3 && other.diff.rule != Rule::V3;
                x != y
                    && name != "diff.depth_noise"
                    && name != "register"
                    && !(fusion_unused && name.starts_with("fusion."))
            })
            .map(|((name, x), (_, y))| format!("{name}: {x} vs {y}"))
            .collect()
    }
}

/// The best measured on the first 200 validation episodes of benchmark v2 (README,
/// "Perception"); `Record::v1` gives version 1's.
impl Default for Settings {
    fn default() -> Self {
        Self {
            diff: DiffParams::default(),
            min_points: 25,
            em: EmParams::default(),
            split_chroma: 0.04,
            register: false,
            photometric: false,
            fusion: FusionParams::default(),
        }
    }
}

/// One side's changed points that belong to a component (noise removed).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Side {
    pub xyz: Vec<[f32; 3]>,
    pub rgb: Vec<[u8; 3]>,
    /// Object ids of the points, as the frames carry them (a simulator's ground truth; 0 =
    /// room and furniture, and every point of recorded frames).
    pub ids: Vec<u32>,
    pub label: Vec<u32>,
    pub components: usize,
    pub noise_components: usize,
    /// Components recognised as an openable's parts (an openness change, no token).
    pub openable_components: usize,
}

/// An episode's changes: side 0 the walkthrough's D_w (goal side), side 1 the unshuffle
/// stage's D_u (shuffled side).
#[derive(Clone, Debug, PartialEq)]
pub struct Observed {
    pub id: String,
    /// The episode centre c: the midpoint of the fused walkthrough cloud's bounds.
    pub centre: [f64; 3],
    pub sides: [Side; 2],
    /// The recognised openness changes.
    pub openness: Vec<OpennessAction>,
}

/// How far from an openable part's surface its observed points may lie before depth noise,
/// metres (the renderer's depth is exact; this leaves room for a real camera's few mm).
pub const OPENABLE_TOLERANCE: f64 = 0.01;

/// What perception knows of a scene besides its frames: a name, the camera, and the openable
/// parts near which an openness change may be recognised (what RoomR's `open` action asks of
/// AI2-THOR; none for recordings that come without them, whose openness changes are then
/// components like any other). A simulator episode's is `episodes::scene`.
#[derive(Clone, Debug)]
pub struct Scene<'a> {
    pub id: &'a str,
    pub intrinsics: &'a Intrinsics,
    pub openables: Cow<'a, [Openable]>,
}

/// Fuses, differences and clusters one scene's two stages on `dev`, and recognises which
/// components are openness changes (they leave the sides and become actions).
pub fn observe(
    dev: &Device,
    scene: &Scene,
    frames: [&StageFrames; 2],
    s: &Settings,
) -> Result<Observed> {
    // Each stage's valid depths (the median below keeps which are valid).
    let mut valid = [0; 2];
    for (side, stage) in ["walkthrough", "unshuffle"].iter().enumerate() {
        valid[side] = crate::perception::fuse::check_depth(&frames[side].depth).map_err(|msg| {
            Error::InvalidConfig(format!("episode {}, {stage} stage: {msg}", scene.id))
        })?;
    }
    // Rule v3 under depth noise of a few centimetres: the median of each frame's depth first
    // (`denoise`), before registration too; the change rule's margins (`diff`) and the
    // volume's blend (`fusion_noise`) take what is left.
    let mut diff = s.diff;
    let mut fusion_noise = s.diff.depth_noise;
    let filtered;
    let noisy = fusion_noise > 0.0 && fusion_noise >= s.fusion.median_from;
    let frames = if s.diff.rule == Rule::V3 && noisy && s.fusion.median > 0 {
        let r = s.fusion.median;
        filtered = [
            median_depth(dev, frames[0], r)?,
            median_depth(dev, frames[1], r)?,
        ];
        fusion_noise = residual_noise(fusion_noise, r);
        diff.depth_noise *= s.fusion.median_noise;
        [&filtered[0], &filtered[1]]
    } else {
        frames
    };
    let poses = if s.register {
        register(frames, scene.intrinsics)
    } else {
        frames.map(|f| f.poses.clone())
    };
    let mut split_chroma = s.split_chroma;
    let corrected;
    let frames = if s.photometric {
        let p = estimate(frames, [&poses[0], &poses[1]], scene.intrinsics, &s.diff);
        // Colour noise widens what counts as the same colour, and as the same hue.
        split_chroma *= p.colour / s.diff.colour.max(1e-6);
        diff.colour = p.colour;
        corrected = photometric::corrected(frames[1], p.gain);
        [frames[0], &corrected]
    } else {
        frames
    };
    let fused = [
        fuse_posed(dev, frames[0], &poses[0], scene.intrinsics)?,
        fuse_posed(dev, frames[1], &poses[1], scene.intrinsics)?,
    ];
    let change = difference(dev, [&fused[0], &fused[1]], &diff)?;
    warn_if_misaligned(scene.id, [0, 1].map(|s| change.xyz[s].len()), valid);
    warn_if_thinned(scene.id, [fused[0].frames, fused[1].frames]);
    let stride = [0, 1].map(|side| changed_stride(scene.id, side, change.index[side].len()));
    let change = change.thinned(stride);
    // Rule v3: version 2's changes, their points placed on each stage's fused surface (the
    // noise of the frames averaged over all of them), for the mixtures and the placement. The
    // volumes are built only where the changed pixels read them.
    let surfaces = if s.diff.rule == Rule::V3 {
        let fuse = |i: usize| {
            refuse(
                dev,
                frames[i],
                &poses[i],
                scene.intrinsics,
                &s.fusion,
                fusion_noise,
                Some(&change.index[i]),
            )
            .map(|(f, _)| f)
        };
        Some([fuse(0)?, fuse(1)?])
    } else {
        None
    };
    let centre = fused[0].bounds.map_or([0.0; 3], |b: Bounds| {
        std::array::from_fn(|a| 0.5 * (b[0][a] as f64 + b[1][a] as f64))
    });
    // Per changed point: its pixel's colour (with `--fused-colour`, the fused surface's there).
    let rgb = [0, 1].map(|side| {
        let f = match &surfaces {
            Some(sf) if s.fusion.colour => &sf[side],
            _ => frames[side],
        };
        change.index[side]
            .iter()
            .map(|&i| {
                let px = i as usize * 3;
                [f.rgb[px], f.rgb[px + 1], f.rgb[px + 2]]
            })
            .collect::<Vec<[u8; 3]>>()
    });
    let components = [0, 1].map(|side| {
        let rgb = &rgb[side];
        let cluster = |xyz: &[[f32; 3]], rgb: &[[u8; 3]]| {
            let colour = (split_chroma > 0.0).then_some((rgb, split_chroma));
            components_by_colour(&change.grid, xyz, colour, s.min_points)
        };
        let c = cluster(&change.xyz[side], rgb);
        // Rule v3 asks the colour too where the noise leaves a flat object's gap undecided.
        let contrast = (s.diff.rule == Rule::V3 && diff.depth_noise > 0.0)
            .then(|| contrast(frames[side], &change, side, &c, diff.base_margin()));
        let keep = not_revealed(&change, side, &c, diff.depth_noise, contrast.as_deref());
        if keep.iter().all(|&k| k) {
            return c;
        }
        // Cluster again without the revealed surfaces (their components may have held an
        // object too, which keeps its own points).
        let kept: Vec<usize> = (0..keep.len()).filter(|&i| keep[i]).collect();
        let xyz: Vec<[f32; 3]> = kept.iter().map(|&i| change.xyz[side][i]).collect();
        let colours: Vec<[u8; 3]> = kept.iter().map(|&i| rgb[i]).collect();
        let again = cluster(&xyz, &colours);
        let mut label = vec![None; keep.len()];
        for (j, &i) in kept.iter().enumerate() {
            label[i] = again.label[j];
        }
        super::cluster::Components { label, ..again }
    });
    // Rule v3: a change seen from too few frames of its stage is one frame's error (a pose
    // that registration could not pin down, as a frame facing one wall), not a moved object.
    let components = if s.diff.rule == Rule::V3 && s.fusion.min_views > 1 {
        let [a, b] = components;
        let hw = |side: usize| frames[side].height * frames[side].width;
        [
            a.seen_in(|i| change.index[0][i] as usize / hw(0), s.fusion.min_views),
            b.seen_in(|i| change.index[1][i] as usize / hw(1), s.fusion.min_views),
        ]
    } else {
        components
    };
    let through = change
        .gap
        .each_ref()
        .map(|g| g.iter().map(|&g| g == SEEN_THROUGH).collect::<Vec<bool>>());
    let points = [0, 1].map(|side| SidePoints {
        xyz: &change.xyz[side],
        seen_through: &through[side],
        label: &components[side].label,
        components: components[side].count(),
    });
    let tolerance = OPENABLE_TOLERANCE + 3.0 * diff.depth_noise as f64;
    let recognised = recognise(&scene.openables, [&points[0], &points[1]], tolerance);
    let sides = [0, 1].map(|side| {
        let (f, c) = (frames[side], &components[side]);
        // The components left once the openables' are removed, numbered anew.
        let mut renumber = vec![None; c.count()];
        let mut n = 0;
        for (k, op) in recognised.openable[side].iter().enumerate() {
            if op.is_none() {
                renumber[k] = Some(n);
                n += 1;
            }
        }
        let mut out = Side {
            components: n as usize,
            noise_components: c.noise_components,
            openable_components: c.count() - n as usize,
            ..Side::default()
        };
        let kept = |label: &Option<u32>| label.and_then(|l| renumber[l as usize]);
        let stride = em_stride(scene.id, side, c.label.iter().filter_map(kept).count());
        let labelled = c
            .label
            .iter()
            .enumerate()
            .filter_map(|(i, l)| Some((i, kept(l)?)));
        for (i, l) in labelled.step_by(stride) {
            let pixel = change.index[side][i] as usize;
            let on_surface = surfaces
                .as_ref()
                .and_then(|sf| pixel_point(&sf[side], &poses[side], scene.intrinsics, pixel));
            out.xyz.push(on_surface.unwrap_or(change.xyz[side][i]));
            out.rgb.push(rgb[side][i]);
            out.ids.push(f.ids[pixel]);
            out.label.push(l);
        }
        out
    });
    Ok(Observed {
        id: scene.id.to_string(),
        centre,
        sides,
        openness: recognised.actions,
    })
}

/// The world point of pixel `pixel` (frame-major) of `frames` at `poses`, as fusion computes it;
/// `None` for a depth that is not valid.
fn pixel_point(
    frames: &StageFrames,
    poses: &[[[f32; 4]; 4]],
    intr: &Intrinsics,
    pixel: usize,
) -> Option<[f32; 3]> {
    let d = frames.depth[pixel];
    if !valid_depth(d) {
        return None;
    }
    let hw = frames.height * frames.width;
    let (f, i) = (pixel / hw, pixel % hw);
    let k = kernel_intrinsics(intr);
    let c = camera_point(i % frames.width, i / frames.width, d, &k);
    let m = &poses[f];
    Some([dot4(&m[0], &c), dot4(&m[1], &c), dot4(&m[2], &c)])
}

/// A fitted component with what its tokens and diagnostics need.
#[derive(Clone, Debug, PartialEq)]
pub struct Gaussian {
    pub weight: f64,
    pub mean: [f64; 3],
    pub covariance: [[f64; 3]; 3],
    /// Responsibility-weighted mean colour, 0..1.
    pub rgb: [f64; 3],
    /// Points whose most likely component this is.
    pub hard_count: usize,
    /// Object ids of those points with their counts, ascending by id.
    pub ids: Vec<(u32, usize)>,
    /// Up to `PLACEMENT_POINTS` of those points, evenly spaced in their order, for placement.
    pub points: Vec<[f32; 3]>,
}

impl Gaussian {
    /// The most frequent object id of its points (the lower id on ties); 0 without points.
    pub fn majority_id(&self) -> u32 {
        self.ids
            .iter()
            .fold(
                (0, 0),
                |best, &(id, n)| if n > best.1 { (id, n) } else { best },
            )
            .0
    }

    pub fn count_of(&self, id: u32) -> usize {
        self.ids
            .iter()
            .find(|(i, _)| *i == id)
            .map_or(0, |(_, n)| *n)
    }
}

/// An episode's mixtures: the components that get a token (weight > 0 and a hard point).
#[derive(Clone, Debug, PartialEq)]
pub struct Perceived {
    pub id: String,
    pub centre: [f64; 3],
    pub sides: [Vec<Gaussian>; 2],
    /// Components that emptied or kept no hard point (no token), both sides.
    pub dropped: usize,
    pub iterations: [u32; 2],
    /// The recognised openness changes.
    pub openness: Vec<OpennessAction>,
}

/// Fits the mixtures of every side of `observed` in one EM batch (scene 2e + side).
pub fn fit_mixtures(dev: &Device, observed: &[Observed], em: &EmParams) -> Result<Vec<Perceived>> {
    let sides: Vec<&Side> = observed.iter().flat_map(|o| o.sides.iter()).collect();
    let mut offsets = vec![0];
    let (mut points, mut labels) = (Vec::new(), Vec::new());
    for s in &sides {
        points.extend_from_slice(&s.xyz);
        labels.extend_from_slice(&s.label);
        offsets.push(points.len());
    }
    let k = sides.iter().map(|s| s.components).max().unwrap_or(0).max(1);
    let batch = EmBatch {
        points: &points,
        offsets: &offsets,
        labels: &labels,
        k,
    };
    let m = fit(dev, &batch, em)?;
    let hard = m.hard_labels();
    Ok(observed
        .iter()
        .enumerate()
        .map(|(e, o)| {
            let mut dropped = 0;
            let sides = [0, 1].map(|side| {
                let scene = 2 * e + side;
                let g = gaussians(&m, &hard, scene, offsets[scene], sides[scene]);
                let kept: Vec<Gaussian> = g
                    .into_iter()
                    .filter(|g| g.weight > 0.0 && g.hard_count > 0)
                    .collect();
                let kept = largest_tokens(&o.id, side, kept, |g| g.hard_count);
                dropped += sides[scene].components - kept.len();
                kept
            });
            Perceived {
                id: o.id.clone(),
                centre: o.centre,
                sides,
                dropped,
                iterations: [m.iterations[2 * e], m.iterations[2 * e + 1]],
                openness: o.openness.clone(),
            }
        })
        .collect())
}

/// Scene `scene`'s components (its own, not the padding) with colours, hard counts and ids.
fn gaussians(m: &Mixtures, hard: &[u32], scene: usize, first: usize, side: &Side) -> Vec<Gaussian> {
    let k = m.k;
    (0..side.components)
        .map(|j| {
            let c = scene * k + j;
            let (mut mass, mut rgb) = (0.0, [0.0; 3]);
            let mut ids = std::collections::BTreeMap::new();
            let mut hard_count = 0;
            let mut points = Vec::new();
            for i in 0..side.xyz.len() {
                let r = m.resp[(first + i) * k + j] as f64;
                mass += r;
                for a in 0..3 {
                    rgb[a] += r * side.rgb[i][a] as f64 / 255.0;
                }
                if hard[first + i] as usize == j {
                    hard_count += 1;
                    *ids.entry(side.ids[i]).or_insert(0) += 1;
                    points.push(side.xyz[i]);
                }
            }
            let n = points.len();
            let points = if n > PLACEMENT_POINTS {
                (0..PLACEMENT_POINTS)
                    .map(|k| points[k * n / PLACEMENT_POINTS])
                    .collect()
            } else {
                points
            };
            Gaussian {
                weight: if m.empty[c] { 0.0 } else { m.weights[c] },
                mean: m.means[c],
                covariance: m.covariances[c],
                rgb: rgb.map(|v| if mass > 0.0 { v / mass } else { 0.0 }),
                hard_count,
                ids: ids.into_iter().collect(),
                points,
            }
        })
        .collect()
}

/// The tokens of SPEC sections 5 and 9 for `episodes` (a data set's labels, which need the
/// simulator's object ids, are `episodes::labels`'s).
pub fn tokens(episodes: &[Perceived]) -> TokenBatch {
    let s_p = POSITION_SCALE;
    let b = episodes.len();
    let nq = episodes
        .iter()
        .map(|e| e.sides[1].len())
        .max()
        .unwrap_or(0)
        .max(1);
    let nc = episodes
        .iter()
        .map(|e| e.sides[0].len())
        .max()
        .unwrap_or(0)
        .max(1);
    let mut batch = TokenBatch {
        episodes: b,
        query_tokens: nq,
        context_tokens: nc,
        query: vec![0.0; b * nq * TOKEN],
        context: vec![0.0; b * nc * TOKEN],
        query_mask: vec![0; b * nq],
        context_mask: vec![0; b * nc],
        meta: Some(BatchMeta {
            version: TOKENS_VERSION,
            position_scale: s_p,
            episodes: episodes
                .iter()
                .map(|e| EpisodeMeta {
                    id: e.id.clone(),
                    centre: e.centre,
                    openness: e.openness.clone(),
                    fingerprint: None,
                })
                .collect(),
            perception: None,
            shard: None,
            condition: None,
        }),
        points: None,
    };
    let with_points = episodes
        .iter()
        .any(|e| e.sides.iter().flatten().any(|g| !g.points.is_empty()));
    let per_episode = (nq + nc) * PLACEMENT_POINTS * 3;
    let mut points = vec![0.0f32; if with_points { b * per_episode } else { 0 }];
    // Token `slot` (query tokens first) of episode `e` gets `g`'s points, repeated cyclically.
    let mut put = |e: usize, slot: usize, g: &Gaussian| {
        if with_points && !g.points.is_empty() {
            let out = &mut points[e * per_episode + slot * PLACEMENT_POINTS * 3..];
            for k in 0..PLACEMENT_POINTS {
                out[k * 3..k * 3 + 3].copy_from_slice(&g.points[k % g.points.len()]);
            }
        }
    };
    for (e, ep) in episodes.iter().enumerate() {
        let goal: Vec<[f32; 10]> = ep.sides[0]
            .iter()
            .map(|g| state(g.weight, g.mean, &g.covariance, ep.centre, s_p))
            .collect();
        for (j, g) in ep.sides[0].iter().enumerate() {
            let t = &mut batch.context[(e * nc + j) * TOKEN..][..TOKEN];
            t[..10].copy_from_slice(&goal[j]);
            t[ANCHOR..FEATURES].copy_from_slice(&goal[j]);
            t[FEATURES..].copy_from_slice(&features(g.rgb, g.hard_count));
            batch.context_mask[e * nc + j] = 1;
            put(e, nq + j, g);
        }
        for (i, g) in ep.sides[1].iter().enumerate() {
            let u = state(g.weight, g.mean, &g.covariance, ep.centre, s_p);
            let t = &mut batch.query[(e * nq + i) * TOKEN..][..TOKEN];
            t[..10].copy_from_slice(&u);
            t[ANCHOR..FEATURES].copy_from_slice(&u);
            t[FEATURES..].copy_from_slice(&features(g.rgb, g.hard_count));
            batch.query_mask[e * nq + i] = 1;
            put(e, i, g);
        }
    }
    batch.points = with_points.then_some(points);
    batch
}

/// The tokens of `perceived`, their meta recording the perception settings.
pub fn token_set(perceived: &[Perceived], record: &Record) -> TokenBatch {
    let mut batch = tokens(perceived);
    if let Some(meta) = batch.meta.as_mut() {
        meta.perception = Some(record.to_json());
    }
    batch
}
