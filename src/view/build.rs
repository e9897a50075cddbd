//! Views from what a user has: a simulator episode (perceived and planned here, each plan
//! executed and scored), an `eval --dump` (its components and plans, the clouds rendered again
//! from the episode), or a recording with its `plan.json` or weights to plan with.

use super::{
    cloud_view, ActionView, BoxView, ComponentView, MoveView, ObjectEnd, ObjectView, PairView,
    PlanView, Status, View, VIEW_VERSION,
};
use crate::backend::Device;
use crate::bridge::SamplerConfig;
use crate::episodes::scene;
use crate::error::{Error, Result};
use crate::eval::baselines::{km_geometry, GeometryCost};
use crate::eval::execute::{execute, Move, Opened};
use crate::eval::metrics::{object_energy, score, EpisodeMetrics};
use crate::eval::run::EpisodeResult;
use crate::model::{sample_batch, Transformer, Weights};
use crate::perception::fuse::fuse;
use crate::perception::pipeline::{fit_mixtures, observe, token_set, Perceived, Record, Scene};
use crate::plan::recorded::PlanFile;
use crate::plan::{infer, paired, plan, predictions, Component, PlanParams, Prediction};
use crate::scene::frames::{Stage, StageFrames};
use crate::scene::geometry::iou_box_3d;
use crate::sim::episode::{Episode, Pose};
use crate::sim::frames::stage_frames;
use crate::tokens::TokenBatch;
use std::path::Path;

/// How a view is made: the point budget of both clouds together, the sampler and plan rule
/// of the plans made here.
#[derive(Clone, Copy, Debug)]
pub struct ViewSettings {
    pub points: usize,
    pub sampler: SamplerConfig,
    pub plan: PlanParams,
}

impl ViewSettings {
    /// The point budget in its range, the sampler and the plan rule in theirs.
    pub fn validate(&self) -> Result<()> {
        if !(1..=super::MAX_POINTS).contains(&self.points) {
            return Err(Error::InvalidConfig(format!(
                "points {}: 1 to {}",
                self.points,
                super::MAX_POINTS
            )));
        }
        self.plan.validate()?;
        self.sampler.validate()
    }
}

const STAGE_NAMES: [&str; 2] = ["walkthrough (goal) cloud", "unshuffle (shuffled) cloud"];

/// Perception of one scene as the weights' record says (the default settings without one):
/// the mixtures and their tokens.
fn perceive(
    dev: &Device,
    scene: &Scene,
    frames: [&StageFrames; 2],
    record: &Record,
) -> Result<(Perceived, TokenBatch)> {
    record.settings.validate()?;
    let observed = observe(dev, scene, frames, &record.settings)?;
    let mut perceived = fit_mixtures(dev, &[observed], &record.settings.em)?;
    let tokens = token_set(&perceived, record);
    Ok((perceived.remove(0), tokens))
}

/// The perception record of the first model, else the default settings on exact depth.
pub fn record_of(model: Option<(&str, &Weights)>) -> Result<Record> {
    match model {
        Some((name, w)) => Record::from_json(w.config.perception.as_ref(), Path::new(name)),
        None => Ok(Record {
            settings: Default::default(),
            depth_noise: 0.0,
        }),
    }
}

/// Both stages' fused clouds, subsampled to `budget` points together, and the scene centre
/// (perception's: the midpoint of the walkthrough cloud's bounds).
fn clouds(
    frames: [&StageFrames; 2],
    intr: &crate::scene::camera::Intrinsics,
    budget: usize,
) -> ([f64; 3], Vec<super::CloudView>) {
    let fused = frames.map(|f| fuse(f, intr));
    let (lo, hi) = fused[0].xyz.iter().fold(
        ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]),
        |(lo, hi), p| {
            (
                std::array::from_fn(|a| lo[a].min(p[a] as f64)),
                std::array::from_fn(|a| hi[a].max(p[a] as f64)),
            )
        },
    );
    let centre = if fused[0].xyz.is_empty() {
        [0.0; 3]
    } else {
        std::array::from_fn(|a| 0.5 * (lo[a] + hi[a]))
    };
    // Half the budget each; what the walkthrough leaves unused goes to the unshuffle stage.
    let first = cloud_view(STAGE_NAMES[0], &fused[0], centre, budget / 2);
    let second = cloud_view(STAGE_NAMES[1], &fused[1], centre, budget - first.points);
    (centre, vec![first, second])
}

/// A perceived scene's components; `object` names the object of a frame id (0: none).
fn perceived_components(
    p: &Perceived,
    object: impl Fn(u32) -> Option<String>,
) -> [Vec<ComponentView>; 2] {
    [0, 1].map(|side| {
        let gaussians = &p.sides[side];
        let as_tokens: Vec<Component> = gaussians
            .iter()
            .map(|g| Component {
                mean: g.mean,
                covariance: g.covariance,
                rgb: g.rgb,
                weight: g.weight,
                points: g.hard_count,
            })
            .collect();
        component_views(&as_tokens, |i| object(gaussians[i].majority_id()))
    })
}

/// Components as drawn; `object(i)` names the object of the i-th, where known.
fn component_views(
    side: &[Component],
    object: impl Fn(usize) -> Option<String>,
) -> Vec<ComponentView> {
    side.iter()
        .enumerate()
        .map(|(i, c)| ComponentView {
            mean: c.mean,
            covariance: c.covariance,
            rgb: c.rgb,
            weight: c.weight,
            points: c.points,
            object: object(i),
        })
        .collect()
}

/// A pose's box, its corners made from its centre, yaw and size (not read from a file).
fn boxed(p: &Pose) -> BoxView {
    BoxView {
        center: p.center,
        corners: p.oriented_box().corners(),
    }
}

/// The episode's objects with their goal and start boxes.
fn objects(e: &Episode) -> Vec<ObjectView> {
    let changed: Vec<usize> = e.changed().collect();
    e.objects
        .iter()
        .enumerate()
        .map(|(k, o)| ObjectView {
            name: o.name.clone(),
            category: o.category.clone(),
            pickupable: o.pickupable,
            moved: changed.contains(&k),
            goal: boxed(&o.goal),
            start: boxed(&o.start),
            goal_openness: o.goal.openness,
            start_openness: o.start.openness,
        })
        .collect()
}

/// Every object's end under a plan: status from the energies of its start and end against
/// its goal (SPEC section 8), IoU of its end box with its goal box.
fn ends(goal: &[Pose], start: &[Pose], end: &[Pose]) -> Vec<ObjectEnd> {
    (0..goal.len())
        .map(|k| ObjectEnd {
            center: end[k].center,
            corners: end[k].oriented_box().corners(),
            openness: end[k].openness,
            status: Status::of(
                object_energy(&goal[k], &start[k]),
                object_energy(&goal[k], &end[k]),
            ),
            iou: iou_box_3d(&goal[k].oriented_box(), &end[k].oriented_box()),
        })
        .collect()
}

/// The predictions that leave their component's place.
fn pairs(preds: &[Prediction]) -> Vec<PairView> {
    preds
        .iter()
        .filter(|p| p.from != p.to)
        .map(|p| PairView {
            from: p.from,
            to: p.to,
        })
        .collect()
}

/// An executed plan of a simulator episode (or a dump of one) as a layer.
fn executed(
    e: &Episode,
    name: String,
    preds: &[Prediction],
    (moves, opened): (&[Move], &[Opened]),
    end: &[Pose],
    metrics: EpisodeMetrics,
) -> PlanView {
    let object = |k: Option<usize>| k.and_then(|k| e.objects.get(k)).map(|o| o.name.clone());
    let goal: Vec<Pose> = e.objects.iter().map(|o| o.goal.clone()).collect();
    let start: Vec<Pose> = e.objects.iter().map(|o| o.start.clone()).collect();
    PlanView {
        name,
        moves: moves
            .iter()
            .map(|m| MoveView {
                from: m.from,
                to: m.to,
                confidence: m.confidence,
                agreement: m.agreement,
                object: object(m.object),
            })
            .collect(),
        openness: opened
            .iter()
            .map(|a| ActionView {
                at: a.at,
                openness: a.openness,
                object: object(a.object),
            })
            .collect(),
        pairs: pairs(preds),
        metrics: Some(metrics),
        objects: ends(&goal, &start, end),
    }
}

/// A simulator episode perceived (exact depth, the first model's perception settings) and
/// planned by every model (and by Kuhn-Munkres on geometry + colour with `baseline`), each
/// plan executed and scored.
pub fn episode(
    dev: &Device,
    dir: &Path,
    models: &[(String, Weights)],
    baseline: bool,
    s: &ViewSettings,
) -> Result<View> {
    if models.is_empty() && !baseline {
        return Err(Error::InvalidConfig(
            "nothing to plan with: give --weights or --baseline".into(),
        ));
    }
    s.validate()?;
    let e = Episode::read(dir)?;
    let record = record_of(models.first().map(|(n, w)| (n.as_str(), w)))?;
    // One perception serves every model: each must have been trained on tokens made alike.
    for (name, w) in models.iter().skip(1) {
        let theirs = record_of(Some((name, w)))?.settings;
        if !theirs.same_tokens(&record.settings) {
            return Err(Error::InvalidConfig(format!(
                "model {name} was trained on tokens perceived with other settings than {}'s \
                 ({}): view them one at a time",
                models[0].0,
                theirs.differences(&record.settings).join(", ")
            )));
        }
    }
    let [w, u] = [Stage::Walkthrough, Stage::Unshuffle].map(|st| stage_frames(dir, &e, st, 0.0));
    let (w, u) = (w?, u?);
    let (perceived, tokens) = perceive(dev, &scene(&e), [&w, &u], &record)?;
    let mut methods: Vec<(String, Vec<Prediction>)> = Vec::new();
    for (name, weights) in models {
        let model = Transformer::new(dev, weights)?;
        let out = sample_batch(dev, &model, &tokens, s.sampler, 0, &mut |_| {})?;
        methods.push((
            format!("diffusion {name}"),
            predictions(&tokens, &out).remove(0),
        ));
    }
    if baseline {
        let pairing = km_geometry(&tokens, 0, &GeometryCost::default());
        methods.push(("km geometry+colour".into(), paired(&tokens, 0, &pairing)));
    }
    let goal: Vec<Pose> = e.objects.iter().map(|o| o.goal.clone()).collect();
    let start: Vec<Pose> = e.objects.iter().map(|o| o.start.clone()).collect();
    let plans = methods
        .iter()
        .map(|(name, preds)| {
            let ex = execute(&e, &plan(preds, &s.plan), &perceived.openness, &s.plan);
            let metrics = score(&goal, &start, &ex.end);
            executed(
                &e,
                name.clone(),
                preds,
                (&ex.moves, &ex.opened),
                &ex.end,
                metrics,
            )
        })
        .collect();
    let components = perceived_components(&perceived, |id| {
        (id as usize)
            .checked_sub(1)
            .and_then(|k| e.objects.get(k))
            .map(|o| o.name.clone())
    });
    let (_, clouds) = clouds([&w, &u], &e.intrinsics, s.points);
    let view = View {
        version: VIEW_VERSION,
        title: format!("episode {}", e.id),
        notes: vec![format!(
            "perceived and planned here from {} (exact depth); {} chains x {} steps",
            dir.display(),
            s.sampler.chains,
            s.sampler.sample_steps
        )],
        centre: perceived.centre,
        clouds,
        components,
        plans,
        objects: objects(&e),
    };
    view.validate().map_err(|msg| Error::Format {
        path: dir.to_path_buf(),
        msg,
    })?;
    Ok(view)
}

/// One method's row of an `eval --dump` (`DUMP/METHOD/ID.json`) drawn with its episode (from
/// `episodes/ID`, frames rendered again on exact depth).
pub fn dump(file: &Path, episodes: &Path, s: &ViewSettings) -> Result<View> {
    s.validate()?;
    let text = std::fs::read_to_string(file).map_err(Error::io(file))?;
    let r: EpisodeResult = serde_json::from_str(&text).map_err(|e| Error::Format {
        path: file.to_path_buf(),
        msg: format!("invalid episode result: {e}"),
    })?;
    let bad = |msg: String| Error::Format {
        path: file.to_path_buf(),
        msg,
    };
    let Some(components) = &r.components else {
        return Err(bad(
            "holds no components: a dump made before `eval --dump` recorded \
                        them; run eval again"
                .into(),
        ));
    };
    // The id names the episode's directory: it must be the file's own name.
    if file.file_stem().and_then(|n| n.to_str()) != Some(r.id.as_str()) {
        return Err(bad(format!(
            "is the result of episode {:?}, not of the episode its name says",
            r.id
        )));
    }
    let dir = episodes.join(&r.id);
    let e = Episode::read(&dir)?;
    if r.objects.len() != e.objects.len()
        || r.objects
            .iter()
            .zip(&e.objects)
            .any(|(a, b)| a.name != b.name)
    {
        return Err(bad(format!(
            "its objects are not those of episode {} in {}",
            r.id,
            dir.display()
        )));
    }
    let [w, u] = [Stage::Walkthrough, Stage::Unshuffle].map(|st| stage_frames(&dir, &e, st, 0.0));
    let (w, u) = (w?, u?);
    let end: Vec<Pose> = r.objects.iter().map(|o| o.end.clone()).collect();
    let method = file
        .parent()
        .and_then(Path::file_name)
        .map_or("dumped plan".into(), |n| n.to_string_lossy().into_owned());
    let plan = executed(
        &e,
        method,
        &r.predictions,
        (&r.moves, &r.openness),
        &end,
        r.metrics,
    );
    let (centre, clouds) = clouds([&w, &u], &e.intrinsics, s.points);
    let view = View {
        version: VIEW_VERSION,
        title: format!("episode {}", e.id),
        notes: vec![format!(
            "from {}; the clouds rendered again from {} on exact depth",
            file.display(),
            dir.display()
        )],
        centre,
        clouds,
        components: [0, 1].map(|side| component_views(&components[side], |_| None)),
        plans: vec![plan],
        objects: objects(&e),
    };
    view.validate().map_err(bad)?;
    Ok(view)
}

/// What to draw as a recording's plan.
pub enum RecordedPlan<'a> {
    /// A `plan.json` (named for errors).
    File(&'a Path, &'a PlanFile),
    /// Planned here with these weights.
    Model(&'a str, &'a Weights),
}

/// A recording perceived (with `record`'s settings) and its plan: read from a `plan.json` or
/// made here. A recording has no ground truth: no objects, no metrics.
pub fn recording(
    dev: &Device,
    scene: &Scene,
    frames: [&StageFrames; 2],
    record: &Record,
    planned: RecordedPlan,
    s: &ViewSettings,
) -> Result<View> {
    s.validate()?;
    let (perceived, tokens) = perceive(dev, scene, frames, record)?;
    let (name, file, source) = match planned {
        RecordedPlan::File(path, file) => {
            let name = path
                .file_name()
                .map_or("plan".into(), |n| n.to_string_lossy().into());
            (name, file.clone(), Some(path))
        }
        RecordedPlan::Model(name, weights) => {
            let model = Transformer::new(dev, weights)?;
            let mut plans = infer(dev, &model, &tokens, s.sampler, &s.plan)?;
            let file = PlanFile::of(&plans.remove(0));
            (format!("diffusion {name}"), file, None)
        }
    };
    let moves: Vec<MoveView> = file
        .moves
        .iter()
        .map(|m| MoveView {
            from: m.from,
            to: m.to,
            confidence: m.confidence,
            agreement: m.agreement,
            object: None,
        })
        .collect();
    // A plan file holds the moves alone: there are no other predictions to join.
    let plan = PlanView {
        name: name.clone(),
        pairs: Vec::new(),
        moves,
        openness: file
            .openness
            .iter()
            .map(|a| ActionView {
                at: a.at,
                openness: a.openness,
                object: None,
            })
            .collect(),
        metrics: None,
        objects: Vec::new(),
    };
    let (_, clouds) = clouds(frames, scene.intrinsics, s.points);
    let view = View {
        version: VIEW_VERSION,
        title: format!("recording {}", scene.id),
        notes: vec![match source {
            Some(path) => format!("the plan of {}", path.display()),
            None => format!("planned here: {name}"),
        }],
        centre: perceived.centre,
        clouds,
        components: perceived_components(&perceived, |_| None),
        plans: vec![plan],
        objects: Vec::new(),
    };
    view.validate().map_err(|msg| match source {
        Some(path) => Error::Format {
            path: path.to_path_buf(),
            msg,
        },
        None => Error::InvalidConfig(msg),
    })?;
    Ok(view)
}
