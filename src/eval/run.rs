//! One evaluation run over a set of episodes: perception once, then every method's
//! predictions, plans, execution and metrics (SPEC section 8's comparison table).

use super::align::align_pair;
use super::assign::assign_with_stay;
use super::metrics::{score, EpisodeMetrics, Summary};
use super::plan::{execute, plan, Execution, Move, Opened, OpennessAction, PlanParams, Prediction};
use crate::backend::Device;
use crate::bridge::SamplerConfig;
use crate::error::{Error, Result};
use crate::model::{sample_batch, Transformer, Weights};
use crate::perception::pipeline::{
    fit_mixtures, observe, tokens, Gaussian, Observed, Perceived, Settings,
};
use crate::sim::episode::{Episode, Pose, Stage};
use crate::sim::frames::{stage_frames, VISIBLE_PIXELS};
use crate::tokens::{gaussian_of, TokenBatch, TOKEN};
use serde::Serialize;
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
#[derive(Clone, Debug, Serialize)]
pub struct EpisodeResult {
    pub id: String,
    pub objects: Vec<DumpObject>,
    pub moves: Vec<Move>,
    pub openness: Vec<Opened>,
    pub metrics: EpisodeMetrics,
}

#[derive(Clone, Debug, Serialize)]
pub struct DumpObject {
    pub name: String,
    pub pickupable: bool,
    pub goal: Pose,
    pub start: Pose,
    pub end: Pose,
}

/// Chains within this distance of their mean prediction agree (the confidence of a diffusion
/// prediction is the share that do).
const AGREE_RADIUS: f64 = 0.1;

/// The real (unpadded) tokens of episode `e` on one side: 0 the goal side (context), 1 the
/// shuffled side (query).
fn side_tokens(batch: &TokenBatch, e: usize, side: usize) -> Vec<&[f32]> {
    let (n, toks, mask) = if side == 0 {
        (batch.context_tokens, &batch.context, &batch.context_mask)
    } else {
        (batch.query_tokens, &batch.query, &batch.query_mask)
    };
    (0..n)
        .filter(|&i| mask[e * n + i] == 1)
        .map(|i| &toks[(e * n + i) * TOKEN..][..TOKEN])
        .collect()
}

fn token_gaussians(batch: &TokenBatch, e: usize, side: usize) -> Vec<([f64; 3], [[f64; 3]; 3])> {
    let meta = batch.meta.as_ref().expect("perceived tokens carry meta");
    let (centre, s_p) = (meta.episodes[e].centre, meta.position_scale);
    side_tokens(batch, e, side)
        .into_iter()
        .map(|tok| gaussian_of(&tok[10..20], centre, s_p))
        .collect()
}

/// Predictions from a pairing of queries with contexts (`None`: stay).
fn paired(batch: &TokenBatch, e: usize, pairs: &[Option<usize>]) -> Vec<Prediction> {
    let (goal, now) = (token_gaussians(batch, e, 0), token_gaussians(batch, e, 1));
    now.iter()
        .zip(pairs)
        .enumerate()
        .map(|(i, (u, p))| {
            let (to, cov) = p.map_or(*u, |j| goal[j]);
            Prediction {
                from: u.0,
                to,
                to_covariance: cov,
                confidence: 1.0,
                align: p.and_then(|j| align_pair(batch, e, i, j)),
            }
        })
        .collect()
}

fn direct(batch: &TokenBatch, e: usize) -> Vec<Option<usize>> {
    let order = |toks: &[f32], mask: &[u8], n: usize| {
        let mut idx: Vec<usize> = (0..n).filter(|&i| mask[e * n + i] == 1).collect();
        // Descending weight (log pi, slot 9), ties by index.
        idx.sort_by(|&a, &b| {
            toks[(e * n + b) * TOKEN + 9].total_cmp(&toks[(e * n + a) * TOKEN + 9])
        });
        idx
    };
    let q = order(&batch.query, &batch.query_mask, batch.query_tokens);
    let c = order(&batch.context, &batch.context_mask, batch.context_tokens);
    let mut pairs = vec![None; q.len()];
    for (qi, cj) in q.iter().zip(&c) {
        pairs[*qi] = Some(*cj);
    }
    pairs
}

/// The first model's token encoder's output for every token of a batch (padded ones too),
/// `[E*Nc, d]` and `[E*Nq, d]` on the host: what the embedding baseline matches.
struct Embeddings {
    d: usize,
    context: Vec<f32>,
    query: Vec<f32>,
}

impl Embeddings {
    fn of(dev: &Device, w: &Weights, batch: &TokenBatch) -> Result<Self> {
        let model = Transformer::new(dev, w)?;
        let encode = |tokens: &[f32]| -> Result<Vec<f32>> {
            if tokens.is_empty() {
                return Ok(Vec::new());
            }
            dev.to_vec(&model.encode(dev, tokens)?)
        };
        Ok(Self {
            d: w.config.d,
            context: encode(&batch.context)?,
            query: encode(&batch.query)?,
        })
    }

    /// The real tokens' embeddings of episode `e` on one side (0 goal, 1 shuffled).
    fn side(&self, batch: &TokenBatch, e: usize, side: usize) -> Vec<&[f32]> {
        let (n, emb, mask) = if side == 0 {
            (batch.context_tokens, &self.context, &batch.context_mask)
        } else {
            (batch.query_tokens, &self.query, &batch.query_mask)
        };
        (0..n)
            .filter(|&i| mask[e * n + i] == 1)
            .map(|i| &emb[(e * n + i) * self.d..][..self.d])
            .collect()
    }
}

/// Kuhn-Munkres on the cosine distance of the token embeddings (SPEC section 8), in f64.
fn km_embedding(emb: &Embeddings, batch: &TokenBatch, e: usize) -> Vec<Option<usize>> {
    let [c, q] = [0, 1].map(|side| emb.side(batch, e, side));
    let dot =
        |a: &[f32], b: &[f32]| -> f64 { a.iter().zip(b).map(|(&x, &y)| x as f64 * y as f64).sum() };
    let norm = |v: &[f32]| dot(v, v).sqrt().max(1e-12);
    let cost: Vec<f64> = q
        .iter()
        .flat_map(|a| c.iter().map(move |b| 1.0 - dot(a, b) / (norm(a) * norm(b))))
        .collect();
    assign_with_stay(&cost, q.len(), c.len(), &vec![1.0; q.len()])
}

/// The geometry + colour baseline's cost (SPEC section 8): `rgb` ||rgb_i - rgb_j||_2 + `shape`
/// sum |token slots 3..5 difference| + `count` |ln count_i - ln count_j|, and `stay` for
/// leaving a query where it is. SPEC's starting point is 5, 1, 3, 2; the default was chosen on
/// 200 validation episodes from a 320-point grid (README, Results): 33.0% Success there against
/// 8.5% for the starting point, most of it from the higher stay cost.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct GeometryCost {
    pub rgb: f64,
    pub shape: f64,
    pub count: f64,
    pub stay: f64,
}

impl Default for GeometryCost {
    fn default() -> Self {
        Self {
            rgb: 10.0,
            shape: 1.0,
            count: 1.0,
            stay: 6.0,
        }
    }
}

impl std::fmt::Display for GeometryCost {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(
            f,
            "{},{},{},{}",
            self.rgb, self.shape, self.count, self.stay
        )
    }
}

impl std::str::FromStr for GeometryCost {
    type Err = String;

    /// `RGB,SHAPE,COUNT,STAY`, four finite non-negative weights.
    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let w: Vec<f64> = text
            .split(',')
            .map(|x| x.trim().parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|e| format!("{text:?}: {e}"))?;
        match w[..] {
            [rgb, shape, count, stay] if w.iter().all(|x| x.is_finite() && *x >= 0.0) => Ok(Self {
                rgb,
                shape,
                count,
                stay,
            }),
            _ => Err(format!(
                "{text:?}: expected RGB,SHAPE,COUNT,STAY, four non-negative numbers"
            )),
        }
    }
}

fn km_geometry(batch: &TokenBatch, e: usize, w: &GeometryCost) -> Vec<Option<usize>> {
    let (q, c) = (side_tokens(batch, e, 1), side_tokens(batch, e, 0));
    let cost: Vec<f64> = q
        .iter()
        .flat_map(|a| {
            c.iter().map(move |b| {
                let d = |s: usize| (a[s] - b[s]) as f64;
                let rgb = (d(20).powi(2) + d(21).powi(2) + d(22).powi(2)).sqrt();
                let shape: f64 = (3..6).map(|s| d(s).abs()).sum();
                // Slot 23 is ln(count) / 10.
                w.rgb * rgb + w.shape * shape + w.count * (10.0 * d(23)).abs()
            })
        })
        .collect();
    assign_with_stay(&cost, q.len(), c.len(), &vec![w.stay; q.len()])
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

fn diffusion(
    dev: &Device,
    model: &Transformer,
    batch: &TokenBatch,
    cfg: &SamplerConfig,
) -> Result<Vec<Vec<Prediction>>> {
    let out = sample_batch(dev, model, batch, *cfg, 0, &mut |_| {})?;
    let meta = batch.meta.as_ref().expect("perceived tokens carry meta");
    let (nq, nc, c) = (batch.query_tokens, batch.context_tokens, cfg.chains);
    Ok((0..batch.episodes)
        .map(|e| {
            let (centre, s_p) = (meta.episodes[e].centre, meta.position_scale);
            let (goal, now) = (token_gaussians(batch, e, 0), token_gaussians(batch, e, 1));
            let real: Vec<usize> = (0..nq)
                .filter(|&i| batch.query_mask[e * nq + i] == 1)
                .collect();
            if let Some(p) = &out.assignment {
                // The pointer decoder: the chain-averaged assignment probabilities of the last
                // step give each move's partner, one to one by Kuhn-Munkres on -ln p (a stay
                // column per query), and its confidence.
                let prob = |i: usize, j: usize| p[(e * nq + i) * (nc + 1) + j].max(1e-12) as f64;
                let cost: Vec<f64> = real
                    .iter()
                    .flat_map(|&i| (0..goal.len()).map(move |j| -prob(i, j).ln()))
                    .collect();
                let stay: Vec<f64> = real.iter().map(|&i| -prob(i, nc).ln()).collect();
                let pairs = assign_with_stay(&cost, real.len(), goal.len(), &stay);
                return real
                    .iter()
                    .zip(&now)
                    .zip(pairs)
                    .enumerate()
                    .map(|(q, ((&i, u), pair))| {
                        let (to, cov) = pair.map_or(*u, |j| goal[j]);
                        Prediction {
                            from: u.0,
                            to,
                            to_covariance: cov,
                            confidence: prob(i, pair.unwrap_or(nc)),
                            align: pair.and_then(|j| align_pair(batch, e, q, j)),
                        }
                    })
                    .collect();
            }
            // The regress decoder: the chains' mean state, confidence the share of chains
            // that agree with it.
            real.iter()
                .zip(&now)
                .map(|(&i, u)| {
                    let (to, cov) = gaussian_of(&out.mean[(e * nq + i) * 10..][..10], centre, s_p);
                    let agree = (0..c)
                        .filter(|&ch| {
                            let x = &out.x0[((e * c + ch) * nq + i) * 10..][..3];
                            let d2: f64 = (0..3)
                                .map(|a| (x[a] as f64 * s_p + centre[a] - to[a]).powi(2))
                                .sum();
                            d2.sqrt() <= AGREE_RADIUS
                        })
                        .count();
                    Prediction {
                        from: u.0,
                        to,
                        to_covariance: cov,
                        confidence: agree as f64 / c as f64,
                        align: None,
                    }
                })
                .collect()
        })
        .collect())
}

/// The episodes, what perception made of them and, where asked for, oracle perception.
struct Perceptions {
    episodes: Vec<Episode>,
    tokens: TokenBatch,
    oracle: Option<TokenBatch>,
    /// The oracle's openness actions per episode: each changed openable seen in both stages
    /// set back to its goal openness, found at its goal-state place.
    oracle_openness: Vec<Vec<OpennessAction>>,
    seconds: f64,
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
    with_oracle: bool,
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
                if with_oracle {
                    let counts = pixels(dir, &e)?;
                    oracles.push(oracle(&e, &counts, meta.episodes[i].centre));
                    oracle_actions.push(oracle_openness(&e, &counts));
                }
                picked.push(i);
                episodes.push(e);
                tick();
            }
            all.select(&picked)
        }
        None => {
            let mut perceived = Vec::with_capacity(dirs.len());
            for chunk in dirs.chunks(cfg.batch.max(1)) {
                let mut observed: Vec<Observed> = Vec::new();
                for dir in chunk {
                    let e = Episode::read(dir)?;
                    let [w, u] = [Stage::Walkthrough, Stage::Unshuffle]
                        .map(|s| stage_frames(dir, &e, s, cfg.depth_noise));
                    let (w, u) = (w?, u?);
                    let o = observe(dev, &e, [&w, &u], &cfg.perception)?;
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
            tokens(&perceived).batch
        }
    };
    Ok(Perceptions {
        episodes,
        tokens: batch,
        oracle: with_oracle.then(|| tokens(&oracles).batch),
        oracle_openness: oracle_actions,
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
                "model {name} was trained on tokens perceived with {:?}, these are perceived with {:?}",
                trained, used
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
    check_settings(models, cfg)?;
    let with_oracle = methods.contains(&Method::Oracle) && !models.is_empty();
    let Perceptions {
        episodes,
        tokens: batch,
        oracle: oracle_batch,
        oracle_openness,
        seconds: perception_s,
    } = perceive_all(dev, dirs, cfg, with_oracle, tick)?;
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
    let mut add =
        |name: String, preds: Vec<Vec<Prediction>>, openness: &[Vec<OpennessAction>], secs: f64| {
            for pp in &cfg.plans {
                let results: Vec<EpisodeResult> = episodes
                    .iter()
                    .zip(&preds)
                    .enumerate()
                    .map(|(i, (e, p))| {
                        let actions = openness.get(i).map_or(&[][..], Vec::as_slice);
                        let Execution { end, moves, opened } =
                            execute(e, &plan(p, pp), actions, pp);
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
                        }
                    })
                    .collect();
                let metrics: Vec<EpisodeMetrics> = results.iter().map(|r| r.metrics).collect();
                rows.push(MethodResult {
                    method: if sweep {
                        format!(
                            "{name} (move > {} m, confidence >= {}, {:?} placement)",
                            pp.move_threshold, pp.min_confidence, pp.placement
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
                        let p = diffusion(dev, &model, &batch, sampler)?;
                        let name = if cfg.samplers.len() > 1 {
                            format!("diffusion {name}, {} steps", sampler.sample_steps)
                        } else {
                            format!("diffusion {name}")
                        };
                        add(name, p, &openness, t.elapsed().as_secs_f64());
                    }
                }
            }
            Method::Direct => {
                let p = (0..n)
                    .map(|e| paired(&batch, e, &direct(&batch, e)))
                    .collect();
                add("direct".into(), p, &openness, t.elapsed().as_secs_f64());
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
                    add(name, p, &openness, t.elapsed().as_secs_f64());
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
                        &openness,
                        t.elapsed().as_secs_f64(),
                    );
                }
            }
            Method::Oracle => {
                // One oracle row per matcher: how much each loses to perception.
                if let (Some((name, w)), Some(ob), Some(sampler)) =
                    (models.first(), &oracle_batch, cfg.samplers.first())
                {
                    let p = diffusion(dev, &Transformer::new(dev, w)?, ob, sampler)?;
                    let label = |m: &str| format!("oracle perception, {m}");
                    add(
                        label(&format!("diffusion {name}")),
                        p,
                        &oracle_openness,
                        t.elapsed().as_secs_f64(),
                    );
                    let t = Instant::now();
                    let p = (0..n).map(|e| paired(ob, e, &direct(ob, e))).collect();
                    add(
                        label("direct"),
                        p,
                        &oracle_openness,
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
                        &oracle_openness,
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
                        add(label(&m), p, &oracle_openness, t.elapsed().as_secs_f64());
                    }
                }
            }
        }
    }
    Ok(rows)
}
