//! One evaluation run over a set of episodes: perception once, then every method's
//! predictions, plans, execution and metrics (SPEC section 8's comparison table).

use super::baselines::{direct, km_embedding, km_geometry, Embeddings, GeometryCost};
use super::execute::{execute, Execution, Move, Opened};
use super::metrics::{score, EpisodeMetrics, Summary};
use crate::backend::Device;
use crate::bridge::SamplerConfig;
use crate::episodes::condition::Condition;
use crate::episodes::scene;
use crate::error::{Error, Result};
use crate::model::{sample_batch, Decoder, Transformer, Weights};
use crate::perception::pipeline::{
    fit_mixtures, observe, tokens, Gaussian, Observed, Perceived, Record, Settings,
};
use crate::plan::{
    components, nearest_partners, paired, plan, predictions, Component, OpennessAction, PlanParams,
    Prediction,
};
use crate::scene::frames::Stage;
use crate::sim::episode::{Episode, Pose};
use crate::sim::frames::{stage_frames, VISIBLE_PIXELS};
use crate::tokens::TokenBatch;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::PathBuf;
use std::time::Instant;

/// The methods of SPEC section 8.
#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum Method {
    /// The diffusion model of every weights file given (one row each).
    Diffusion,
    /// Both sides sorted by weight, paired in that order.
    Direct,
    /// Kuhn-Munkres on 1 - cosine similarity of the first model's token-encoder outputs.
    KmEmbedding,
    /// Kuhn-Munkres on a colour + shape + size cost.
    KmGeometry,
    /// Every matcher (the first model's diffusion, direct, both Kuhn-Munkres) on oracle
    /// perception: true centres of the moved, visible objects, and the true openness actions
    /// of the changed, visible openables.
    Oracle,
    /// The stored training partners of `--tokens` (`pair.npy`) as the assignment: the
    /// ceiling of any matcher on these tokens (what perception leaves to matching).
    Partners,
}

#[derive(Clone, Debug)]
pub struct EvalConfig {
    /// Every diffusion model samples under each of these (one row each: the sampling-step
    /// sweep); the oracle row uses the first.
    pub samplers: Vec<SamplerConfig>,
    /// Every method is scored under each of these (one row each: a threshold sweep on the
    /// validation split reuses one perception and sampling pass).
    pub plans: Vec<PlanParams>,
    /// The geometry + colour baseline's cost weights (one row each: a sweep on val).
    pub geometry: Vec<GeometryCost>,
    pub perception: Settings,
    pub depth_noise: f64,
    /// Episodes per perception / EM batch.
    pub batch: usize,
    /// A token data set holding these episodes (`unshuffle perceive` output; found by id, it
    /// may hold more) read instead of perceiving again; `perception` and `depth_noise` are then
    /// the ones it was made with.
    pub tokens: Option<PathBuf>,
    /// Warn instead of refusing when a model was trained on tokens of other perception
    /// settings than these episodes are perceived with.
    pub allow_settings_mismatch: bool,
    /// The index of the first episode in the whole set evaluated: the sampler's noise is keyed
    /// by it, so the shards of a run (`eval --skip`) give the whole run's results.
    pub first_episode: usize,
    /// The observations' condition (`Condition::config` sets the perception it implies).
    pub condition: Condition,
}

impl EvalConfig {
    /// This configuration under `c`: its depth noise (and the margins' share of it) and
    /// registration. A token set cannot be perceived again, so conditions refuse one.
    pub fn under(&self, c: &Condition) -> Result<EvalConfig> {
        if self.tokens.is_some() && *c != Condition::default() {
            return Err(Error::InvalidConfig(format!(
                "condition {c}: tokens read from a token set are not perceived again; \
                 leave out --tokens"
            )));
        }
        let record = c.record(&Record {
            settings: self.perception,
            depth_noise: self.depth_noise,
        });
        Ok(EvalConfig {
            condition: *c,
            perception: record.settings,
            depth_noise: record.depth_noise,
            ..self.clone()
        })
    }
}

/// One row of the table.
#[derive(Clone, Debug, Serialize)]
pub struct MethodResult {
    pub method: String,
    pub summary: Summary,
    pub episodes_per_s: f64,
    /// Perception (shared) plus this method's time, per episode, milliseconds.
    pub latency_ms: f64,
    #[serde(skip)]
    pub episodes: Vec<EpisodeResult>,
}

/// What `--dump` writes for one episode and method.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct EpisodeResult {
    pub id: String,
    pub objects: Vec<DumpObject>,
    pub moves: Vec<Move>,
    pub openness: Vec<Opened>,
    pub metrics: EpisodeMetrics,
    /// The goal side's and the shuffled side's components as the method saw them, and every
    /// prediction in query order, planned or not (what `unshuffle view` draws; dumps made
    /// before it have none).
    #[serde(default)]
    pub components: Option<[Vec<Component>; 2]>,
    #[serde(default)]
    pub predictions: Vec<Prediction>,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct DumpObject {
    pub name: String,
    pub pickupable: bool,
    pub goal: Pose,
    pub start: Pose,
    pub end: Pose,
}

/// Oracle perception: one component per moved object seen (>= VISIBLE_PIXELS) on each side at
/// its true centre, Sigma from its box, its true colour, pi its share of the side's pixels.
fn oracle(e: &Episode, pixels: &[Vec<usize>; 2], centre: [f64; 3]) -> Perceived {
    let sides = [0, 1].map(|side| {
        let seen: Vec<usize> = e
            .moved
            .iter()
            .copied()
            .filter(|&k| pixels[side][k] >= VISIBLE_PIXELS)
            .collect();
        let total: usize = seen.iter().map(|&k| pixels[side][k]).sum();
        seen.iter()
            .map(|&k| {
                let o = &e.objects[k];
                let pose = if side == 0 { &o.goal } else { &o.start };
                let (s, c) = pose.yaw.to_radians().sin_cos();
                // R diag(size^2 / 12) R^T with R the yaw rotation of OrientedBox::rotate.
                let r = [[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]];
                let v = pose.size.map(|x| x * x / 12.0);
                let cov = std::array::from_fn(|i| {
                    std::array::from_fn(|j| (0..3).map(|a| r[i][a] * v[a] * r[j][a]).sum::<f64>())
                });
                Gaussian {
                    weight: pixels[side][k] as f64 / total as f64,
                    mean: pose.center,
                    covariance: cov,
                    rgb: o.colour.map(f64::from),
                    hard_count: pixels[side][k],
                    ids: vec![(k as u32 + 1, pixels[side][k])],
                    points: vec![],
                }
            })
            .collect()
    });
    Perceived {
        id: e.id.clone(),
        centre,
        sides,
        dropped: 0,
        iterations: [0, 0],
        openness: vec![],
    }
}

/// Diffusion's predictions: the sampler on every episode, then its output read as predictions.
fn diffusion(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    cfg: &SamplerConfig,
    first_episode: usize,
) -> Result<Vec<Vec<Prediction>>> {
    let out = sample_batch(dev, model, batch, *cfg, first_episode, &mut |_| {})?;
    Ok(predictions(batch, &out))
}

/// The episodes, what perception made of them and, where asked for, oracle perception.
struct Perceptions {
    episodes: Vec<Episode>,
    tokens: TokenBatch,
    oracle: Option<TokenBatch>,
    /// The oracle's openness actions per episode: each changed openable seen in both stages
    /// set back to its goal openness, found at its goal-state place.
    oracle_openness: Vec<Vec<OpennessAction>>,
    /// With `--tokens`, each query's stored partner `[E, Nq]` (-1: stay).
    partners: Option<Vec<i32>>,
    seconds: f64,
}

/// Episode e's stored partners as a matcher's pairing: for each real query (in order) the
/// place of its partner among the real context tokens, `None` to stay.
fn stored_partners(batch: &TokenBatch, e: usize, pair: &[i32]) -> Vec<Option<usize>> {
    let (nq, nc) = (batch.query_tokens, batch.context_tokens);
    let real = |j: usize| batch.context_mask[e * nc + j] != 0;
    (0..nq)
        .filter(|&i| batch.query_mask[e * nq + i] != 0)
        .map(|i| {
            usize::try_from(pair[e * nq + i])
                .ok()
                .filter(|&j| j < nc && real(j))
                .map(|j| (0..j).filter(|&k| real(k)).count())
        })
        .collect()
}

/// The true openness actions of an episode's changed openables seen (>= VISIBLE_PIXELS) in both
/// stages.
fn oracle_openness(e: &Episode, pixels: &[Vec<usize>; 2]) -> Vec<OpennessAction> {
    e.opened
        .iter()
        .filter(|&&k| pixels[0][k] >= VISIBLE_PIXELS && pixels[1][k] >= VISIBLE_PIXELS)
        .filter_map(|&k| {
            let goal = &e.objects[k].goal;
            goal.openness.map(|openness| OpennessAction {
                at: goal.center,
                openness,
            })
        })
        .collect()
}

/// Renders, fuses, differences and clusters every episode and fits its mixtures, or reads the
/// tokens of `cfg.tokens`; oracle perception needs the frames' pixel counts, so with tokens
/// the frames are rendered for it alone.
fn perceive_all(
    dev: &Device,
    dirs: &[PathBuf],
    cfg: &EvalConfig,
    (with_oracle, with_partners): (bool, bool),
    tick: &mut dyn FnMut(),
) -> Result<Perceptions> {
    let t0 = Instant::now();
    let pixels = |dir: &PathBuf, e: &Episode| -> Result<[Vec<usize>; 2]> {
        let [w, u] = [Stage::Walkthrough, Stage::Unshuffle].map(|s| stage_frames(dir, e, s, 0.0));
        Ok([w?, u?].map(|f| f.pixel_counts(e.objects.len())))
    };
    let mut episodes = Vec::with_capacity(dirs.len());
    let mut oracles = Vec::new();
    let mut oracle_actions = Vec::new();
    let mut partners = None;
    let batch = match &cfg.tokens {
        Some(path) => {
            let all = TokenBatch::read(path)?;
            let meta = all.meta.as_ref().ok_or_else(|| Error::Format {
                path: path.join("meta.json"),
                msg: "missing: the episode ids and centres are needed".into(),
            })?;
            let index: HashMap<&str, usize> = meta
                .episodes
                .iter()
                .enumerate()
                .map(|(i, m)| (m.id.as_str(), i))
                .collect();
            let mut picked = Vec::with_capacity(dirs.len());
            for dir in dirs {
                let e = Episode::read(dir)?;
                let &i = index.get(e.id.as_str()).ok_or_else(|| Error::Format {
                    path: path.join("meta.json"),
                    msg: format!("has no episode {} (from {})", e.id, dir.display()),
                })?;
                let here = crate::sim::frames::episode_fingerprint(dir)?;
                match &meta.episodes[i].fingerprint {
                    Some(f) if *f == here => {}
                    recorded => {
                        return Err(Error::Format {
                            path: path.join("meta.json"),
                            msg: match recorded {
                                Some(f) => format!(
                                    "episode {} was perceived from another episode of that id \
                                     (fingerprint {f}; {} has {here}): perceive these episodes",
                                    e.id,
                                    dir.display()
                                ),
                                None => format!(
                                    "episode {} has no fingerprint (a token set made before \
                                     version 3), so nothing shows it was perceived from {}: \
                                     perceive it again",
                                    e.id,
                                    dir.display()
                                ),
                            },
                        })
                    }
                }
                if with_oracle {
                    let counts = pixels(dir, &e)?;
                    oracles.push(oracle(&e, &counts, meta.episodes[i].centre));
                    oracle_actions.push(oracle_openness(&e, &counts));
                }
                picked.push(i);
                episodes.push(e);
                tick();
            }
            if with_partners {
                let pair = crate::io::npy::read::<i32>(&path.join("pair.npy"), 2)?;
                if pair.data.len() != all.episodes * all.query_tokens {
                    return Err(Error::Format {
                        path: path.join("pair.npy"),
                        msg: format!(
                            "holds {} partners for {} episodes of {} queries",
                            pair.data.len(),
                            all.episodes,
                            all.query_tokens
                        ),
                    });
                }
                let nq = all.query_tokens;
                partners = Some(
                    picked
                        .iter()
                        .flat_map(|&e| pair.data[e * nq..][..nq].to_vec())
                        .collect(),
                );
            }
            all.select(&picked)
        }
        None => {
            let mut perceived = Vec::with_capacity(dirs.len());
            for chunk in dirs.chunks(cfg.batch.max(1)) {
                let mut observed: Vec<Observed> = Vec::new();
                for dir in chunk {
                    let mut e = Episode::read(dir)?;
                    cfg.condition.observe(dir, &mut e)?;
                    let [w, u] = [Stage::Walkthrough, Stage::Unshuffle]
                        .map(|s| stage_frames(dir, &e, s, cfg.depth_noise));
                    let (mut w, mut u) = (w?, u?);
                    cfg.condition.photometric(&e, Stage::Walkthrough, &mut w);
                    cfg.condition.photometric(&e, Stage::Unshuffle, &mut u);
                    let o = observe(dev, &scene(&e), [&w, &u], &cfg.perception)?;
                    if with_oracle {
                        let counts = [w, u].map(|f| f.pixel_counts(e.objects.len()));
                        oracles.push(oracle(&e, &counts, o.centre));
                        oracle_actions.push(oracle_openness(&e, &counts));
                    }
                    observed.push(o);
                    episodes.push(e);
                    tick();
                }
                perceived.extend(fit_mixtures(dev, &observed, &cfg.perception.em)?);
            }
            tokens(&perceived)
        }
    };
    Ok(Perceptions {
        episodes,
        tokens: batch,
        oracle: with_oracle.then(|| tokens(&oracles)),
        oracle_openness: oracle_actions,
        partners,
        seconds: t0.elapsed().as_secs_f64(),
    })
}

/// The perception settings of the tokens the models will see: the token set's record with
/// `--tokens`, else `cfg.perception`; each model's training tokens must have been made alike
/// (refused, or with `allow_settings_mismatch` warned about). Weights or token sets without a
/// record are taken to be of version 1's settings, with a warning.
fn check_settings(models: &[(String, Weights)], cfg: &EvalConfig) -> Result<()> {
    use crate::perception::pipeline::Record;
    let used = match &cfg.tokens {
        Some(dir) => {
            let meta_file = dir.join("meta.json");
            let batch_meta: Option<serde_json::Value> = std::fs::read_to_string(&meta_file)
                .ok()
                .and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok())
                .and_then(|v| v.get("perception").cloned());
            if batch_meta.is_none() {
                eprintln!(
                    "warning: {} records no perception settings; taken to be version 1's",
                    meta_file.display()
                );
            }
            Record::from_json(batch_meta.as_ref(), &meta_file)?.settings
        }
        None => cfg.perception,
    };
    for (name, w) in models {
        let file = std::path::Path::new(name);
        if w.config.perception.is_none() {
            eprintln!(
                "warning: model {name} records no perception settings; taken to be version 1's"
            );
        }
        let trained = Record::from_json(w.config.perception.as_ref(), file)?.settings;
        if !trained.same_tokens(&used) {
            let msg = format!(
                "model {name} was trained on tokens perceived with other settings than these \
                 (training vs here: {})",
                trained.differences(&used).join(", ")
            );
            if !cfg.allow_settings_mismatch {
                return Err(Error::InvalidConfig(format!(
                    "{msg} (pass --allow-settings-mismatch to evaluate anyway)"
                )));
            }
            eprintln!("warning: {msg}");
        }
    }
    Ok(())
}

/// Evaluates `methods` (diffusion once per model and sampler) on the episodes in `dirs`.
pub fn evaluate(
    dev: &Device,
    dirs: &[PathBuf],
    models: &[(String, Weights)],
    methods: &[Method],
    cfg: &EvalConfig,
    tick: &mut dyn FnMut(),
) -> Result<Vec<MethodResult>> {
    if dirs.is_empty() {
        return Err(Error::InvalidConfig("no episodes to evaluate".into()));
    }
    if cfg.batch == 0 {
        return Err(Error::InvalidConfig(
            "batch 0: at least 1 episode a batch".into(),
        ));
    }
    cfg.plans.iter().try_for_each(|p| p.validate())?;
    cfg.samplers.iter().try_for_each(|s| s.validate())?;
    // Sampling steps against every model's schedule, before minutes of perception.
    for (name, w) in models {
        let schedule = crate::bridge::Schedule::new(w.config.schedule)?;
        for s in &cfg.samplers {
            schedule.sample_steps(s.sample_steps).map_err(|e| match e {
                Error::InvalidConfig(m) => Error::InvalidConfig(format!("model {name}: {m}")),
                e => e,
            })?;
        }
    }
    cfg.perception.validate()?;
    check_settings(models, cfg)?;
    let with_oracle = methods.contains(&Method::Oracle) && !models.is_empty();
    let Perceptions {
        episodes,
        tokens: batch,
        oracle: oracle_batch,
        oracle_openness,
        partners,
        seconds: perception_s,
    } = perceive_all(
        dev,
        dirs,
        cfg,
        (with_oracle, methods.contains(&Method::Partners)),
        tick,
    )?;
    let n = episodes.len();
    let mut rows = Vec::new();
    let sweep = cfg.plans.len() > 1;
    // `openness[e]`: episode e's openness actions, as perception recognised them (token sets
    // made before recognition hold none) or the oracle's.
    let openness: Vec<Vec<OpennessAction>> = batch
        .meta
        .as_ref()
        .map(|m| m.episodes.iter().map(|e| e.openness.clone()).collect())
        .unwrap_or_default();
    let mut add = |name: String,
                   preds: Vec<Vec<Prediction>>,
                   (tokens, openness): (&TokenBatch, &[Vec<OpennessAction>]),
                   secs: f64| {
        for pp in &cfg.plans {
            let results: Vec<EpisodeResult> = episodes
                .iter()
                .zip(&preds)
                .enumerate()
                .map(|(i, (e, p))| {
                    let actions = openness.get(i).map_or(&[][..], Vec::as_slice);
                    let Execution { end, moves, opened } = execute(e, &plan(p, pp), actions, pp);
                    let goal: Vec<_> = e.objects.iter().map(|o| o.goal.clone()).collect();
                    let start: Vec<_> = e.objects.iter().map(|o| o.start.clone()).collect();
                    EpisodeResult {
                        id: e.id.clone(),
                        metrics: score(&goal, &start, &end),
                        objects: e
                            .objects
                            .iter()
                            .zip(&end)
                            .map(|(o, b)| DumpObject {
                                name: o.name.clone(),
                                pickupable: o.pickupable,
                                goal: o.goal.clone(),
                                start: o.start.clone(),
                                end: b.clone(),
                            })
                            .collect(),
                        moves,
                        openness: opened,
                        components: Some([0, 1].map(|side| components(tokens, i, side))),
                        predictions: p.clone(),
                    }
                })
                .collect();
            let metrics: Vec<EpisodeMetrics> = results.iter().map(|r| r.metrics).collect();
            rows.push(MethodResult {
                method: if sweep {
                    format!(
                        "{name} (move > {} m, {:?} >= {}, {:?} placement)",
                        pp.move_threshold, pp.confidence, pp.min_confidence, pp.placement
                    )
                } else {
                    name.clone()
                },
                summary: Summary::of(&metrics),
                episodes_per_s: n as f64 / (perception_s + secs),
                latency_ms: 1e3 * (perception_s + secs) / n.max(1) as f64,
                episodes: results,
            });
        }
    };
    for &m in methods {
        let t = Instant::now();
        match m {
            Method::Diffusion => {
                for (name, w) in models {
                    // Uploaded once for every sampler of the sweep.
                    let model = Transformer::new(dev, w)?;
                    for sampler in &cfg.samplers {
                        let t = Instant::now();
                        let p = diffusion(dev, &model, &batch, sampler, cfg.first_episode)?;
                        let name = if cfg.samplers.len() > 1 {
                            format!(
                                "diffusion {name}, {} chains x {} steps",
                                sampler.chains, sampler.sample_steps
                            )
                        } else {
                            format!("diffusion {name}")
                        };
                        // A regressing decoder's states also taken to their nearest partners.
                        let near = (w.config.decoder == Decoder::Regress)
                            .then(|| nearest_partners(&batch, &p));
                        let secs = t.elapsed().as_secs_f64();
                        add(name.clone(), p, (&batch, &openness), secs);
                        if let Some(near) = near {
                            add(
                                format!("{name}, nearest partner"),
                                near,
                                (&batch, &openness),
                                secs,
                            );
                        }
                    }
                }
            }
            Method::Direct => {
                let p = (0..n)
                    .map(|e| paired(&batch, e, &direct(&batch, e)))
                    .collect();
                add(
                    "direct".into(),
                    p,
                    (&batch, &openness),
                    t.elapsed().as_secs_f64(),
                );
            }
            Method::KmGeometry => {
                for w in &cfg.geometry {
                    let t = Instant::now();
                    let p = (0..n)
                        .map(|e| paired(&batch, e, &km_geometry(&batch, e, w)))
                        .collect();
                    let name = if cfg.geometry.len() > 1 {
                        format!("km geometry+colour (cost {w})")
                    } else {
                        "km geometry+colour".into()
                    };
                    add(name, p, (&batch, &openness), t.elapsed().as_secs_f64());
                }
            }
            Method::KmEmbedding => {
                if let Some((name, w)) = models.first() {
                    let emb = Embeddings::of(dev, w, &batch)?;
                    let p = (0..n)
                        .map(|e| paired(&batch, e, &km_embedding(&emb, &batch, e)))
                        .collect();
                    add(
                        format!("km embedding ({name})"),
                        p,
                        (&batch, &openness),
                        t.elapsed().as_secs_f64(),
                    );
                }
            }
            Method::Partners => {
                let Some(pair) = &partners else {
                    return Err(Error::InvalidConfig(
                        "--method partners reads the stored partners of --tokens".into(),
                    ));
                };
                let p = (0..n)
                    .map(|e| paired(&batch, e, &stored_partners(&batch, e, pair)))
                    .collect();
                add(
                    "stored partners".into(),
                    p,
                    (&batch, &openness),
                    t.elapsed().as_secs_f64(),
                );
            }
            Method::Oracle => {
                // One oracle row per matcher: how much each loses to perception.
                if let (Some((name, w)), Some(ob), Some(sampler)) =
                    (models.first(), &oracle_batch, cfg.samplers.first())
                {
                    let model = Transformer::new(dev, w)?;
                    let p = diffusion(dev, &model, ob, sampler, cfg.first_episode)?;
                    let label = |m: &str| format!("oracle perception, {m}");
                    add(
                        label(&format!("diffusion {name}")),
                        p,
                        (ob, &oracle_openness),
                        t.elapsed().as_secs_f64(),
                    );
                    let t = Instant::now();
                    let p = (0..n).map(|e| paired(ob, e, &direct(ob, e))).collect();
                    add(
                        label("direct"),
                        p,
                        (ob, &oracle_openness),
                        t.elapsed().as_secs_f64(),
                    );
                    let t = Instant::now();
                    let emb = Embeddings::of(dev, w, ob)?;
                    let p = (0..n)
                        .map(|e| paired(ob, e, &km_embedding(&emb, ob, e)))
                        .collect();
                    let secs = t.elapsed().as_secs_f64();
                    add(
                        label(&format!("km embedding ({name})")),
                        p,
                        (ob, &oracle_openness),
                        secs,
                    );
                    for g in &cfg.geometry {
                        let t = Instant::now();
                        let p = (0..n)
                            .map(|e| paired(ob, e, &km_geometry(ob, e, g)))
                            .collect();
                        let m = if cfg.geometry.len() > 1 {
                            format!("km geometry+colour (cost {g})")
                        } else {
                            "km geometry+colour".into()
                        };
                        add(
                            label(&m),
                            p,
                            (ob, &oracle_openness),
                            t.elapsed().as_secs_f64(),
                        );
                    }
                }
            }
        }
    }
    Ok(rows)
}

#[cfg(test)]
mod tests {
    use super::stored_partners;
    use crate::tokens::TokenBatch;

    /// A stored partner names a context column; the pairing counts real contexts only, and a
    /// query that stays, or names a padded column, stays.
    #[test]
    fn stored_partners_count_real_contexts_only() {
        let batch = TokenBatch {
            episodes: 2,
            query_tokens: 3,
            context_tokens: 4,
            query: vec![0.0; 2 * 3 * 24],
            context: vec![0.0; 2 * 4 * 24],
            query_mask: vec![1, 1, 0, 1, 1, 1],
            context_mask: vec![1, 0, 1, 1, 0, 1, 1, 1],
            meta: None,
            points: None,
        };
        let pair = [3, -1, 2, 1, 3, 0];
        assert_eq!(stored_partners(&batch, 0, &pair), [Some(2), None]);
        assert_eq!(stored_partners(&batch, 1, &pair), [Some(0), Some(2), None]);
    }
}
