//! The whole pipeline on one shipped episode (data/): perception, the shipped model's
//! diffusion, planning and execution, on the native backend and on the software adapter; and
//! `eval --tokens` (perception read back) against perceiving again.

use crate::common::*;
use std::path::PathBuf;
use unshuffle::bridge::SamplerConfig;
use unshuffle::eval::baselines::GeometryCost;
use unshuffle::eval::run::{evaluate, EvalConfig, Method};
use unshuffle::model::Weights;
use unshuffle::perception::difference::{DiffParams, Rule};
use unshuffle::perception::pipeline::Settings;
use unshuffle::plan::PlanParams;
use unshuffle::sim::episode::Episode;

/// Few chains and steps (lavapipe runs the transformer at ~1 GFLOP/s) and the shipped tokens'
/// perception settings (the defaults with version 2's rule).
fn small_run() -> EvalConfig {
    EvalConfig {
        samplers: vec![SamplerConfig {
            sample_steps: 20,
            eta: 1.0,
            chains: 4,
            seed: 3,
        }],
        plans: vec![PlanParams::default()],
        geometry: vec![GeometryCost::default()],
        perception: Settings {
            diff: DiffParams {
                rule: Rule::V2,
                ..DiffParams::default()
            },
            ..Settings::default()
        },
        depth_noise: 0.0,
        batch: 1,
        tokens: None,
        allow_settings_mismatch: false,
        first_episode: 0,
        condition: Default::default(),
    }
}

/// The shipped model records the perception settings of its training tokens: perceiving with
/// version 1's differencing would feed it tokens unlike its training data, so evaluation is
/// refused before anything runs, and goes ahead only when asked to.
#[test]
fn a_model_of_other_perception_settings_is_refused() {
    let (_, dirs, weights) = shipped(0, 1);
    let mut cfg = small_run();
    cfg.perception.diff.rule = Rule::V1;
    let models = [("pointer".to_string(), weights)];
    let err = evaluate(&cpu(), &dirs, &models, &[Method::Direct], &cfg, &mut || {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("--allow-settings-mismatch") && err.contains("diff.rule: \"v2\" vs \"v1\""),
        "{err}"
    );
    // The same settings as the tokens it was trained on pass (only the noise's margin differs).
    let mut same = small_run();
    same.perception.diff.depth_noise = 0.01;
    let rows = evaluate(&cpu(), &dirs, &models, &[Method::Direct], &same, &mut || {}).unwrap();
    assert_eq!(rows.len(), 1);
}

/// data/, its shipped episodes `skip..skip + take` and the shipped model.
fn shipped(skip: usize, take: usize) -> (PathBuf, Vec<PathBuf>, Weights) {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data");
    let dirs = Episode::list(&data.join("episodes")).unwrap()[skip..skip + take].to_vec();
    let weights = Weights::load(&data.join("pointer.safetensors")).unwrap();
    (data, dirs, weights)
}

#[test]
fn one_shipped_episode_gives_the_same_moves_on_cpu_and_fallback() {
    let (_, dirs, weights) = shipped(0, 1);
    let cfg = small_run();
    let run = |dev: &unshuffle::Device| {
        let rows = evaluate(
            dev,
            &dirs,
            &[("pointer".into(), weights.clone())],
            &[Method::Diffusion],
            &cfg,
            &mut || {},
        )
        .unwrap();
        rows[0].episodes[0].clone()
    };
    let a = run(&cpu());
    let Some(gpu) = fallback() else { return };
    let b = run(&gpu);
    assert_eq!(
        a.moves.len(),
        b.moves.len(),
        "{:?}\nvs\n{:?}",
        a.moves,
        b.moves
    );
    for (x, y) in a.moves.iter().zip(&b.moves) {
        assert_eq!(x.object, y.object, "different objects picked");
        // The same noise on both backends; f32 rounding differs, so positions agree to ~1 mm.
        for k in 0..3 {
            assert!(
                (x.to[k] - y.to[k]).abs() < 5e-3,
                "targets {:?} vs {:?}",
                x.to,
                y.to
            );
        }
    }
    let (x, y) = (a.metrics, b.metrics);
    assert_eq!(
        (x.success, x.fixed_strict, x.misplaced),
        (y.success, y.fixed_strict, y.misplaced)
    );
    // Energy sums corner distances of poses placed from f32 positions: equal to ~1e-7.
    assert!((x.energy.unwrap_or(0.0) - y.energy.unwrap_or(0.0)).abs() < 1e-4);
}

#[test]
fn shipped_tokens_give_the_table_that_perceiving_again_gives() {
    // `eval --tokens` reads perception's output instead of recomputing it: every method must
    // then score exactly as with perception on the fly (the tokens were made by the same code;
    // EM and the sampler are batch- and padding-invariant). The tokens hold 20 episodes, two
    // are evaluated, the second and third (found by id); two samplers exercise the step sweep.
    let (data, dirs, weights) = shipped(1, 2);
    let mut cfg = small_run();
    cfg.samplers.push(SamplerConfig {
        sample_steps: 10,
        ..cfg.samplers[0]
    });
    let methods = [
        Method::Diffusion,
        Method::Direct,
        Method::KmEmbedding,
        Method::KmGeometry,
        Method::Oracle,
    ];
    let models = [("pointer".to_string(), weights)];
    let table = |cfg: &EvalConfig| {
        evaluate(&cpu(), &dirs, &models, &methods, cfg, &mut || {})
            .unwrap()
            .into_iter()
            .map(|r| {
                let moves: Vec<_> = r
                    .episodes
                    .iter()
                    .map(|e| format!("{:?}", e.moves))
                    .collect();
                (r.method, format!("{:?}", r.summary), moves)
            })
            .collect::<Vec<_>>()
    };
    let again = table(&cfg);
    cfg.tokens = Some(data.join("tokens"));
    let read = table(&cfg);
    assert_eq!(again.len(), 9, "2 diffusion rows, 3 others, 4 oracle rows");
    assert_eq!(again, read);
    // The tokens are really read: an episode they do not hold is refused by name.
    let other = std::env::temp_dir().join(format!("unshuffle-tokens-{}", std::process::id()));
    let mut e = Episode::read(&dirs[0]).unwrap();
    e.id = "test_999_99".into();
    std::fs::create_dir_all(&other).unwrap();
    e.write(&other).unwrap();
    let err = evaluate(
        &cpu(),
        std::slice::from_ref(&other),
        &models,
        &methods,
        &cfg,
        &mut || {},
    )
    .unwrap_err();
    std::fs::remove_dir_all(&other).unwrap();
    let msg = err.to_string();
    assert!(
        msg.contains("meta.json") && msg.contains("test_999_99"),
        "{msg}"
    );
}

/// The library's entry point from perceived tokens to plans (no simulator types): on the
/// shipped tokens it gives what `evaluate` moves, and carries perception's openness actions.
#[test]
fn infer_plans_the_shipped_tokens_as_evaluate_does() {
    use unshuffle::model::Transformer;
    use unshuffle::tokens::TokenDataset;
    let (data, dirs, weights) = shipped(0, 2);
    let set = TokenDataset::read(&data.join("tokens")).unwrap();
    let ids: Vec<String> = dirs
        .iter()
        .map(|d| d.file_name().unwrap().to_string_lossy().to_string())
        .collect();
    let meta = set.batch.meta.as_ref().unwrap();
    let index: Vec<usize> = ids
        .iter()
        .map(|id| meta.episodes.iter().position(|m| &m.id == id).unwrap())
        .collect();
    assert_eq!(index, [0, 1], "the shipped tokens are in episode order");
    let batch = set.batch.slice(0..2);
    let cfg = small_run();
    let dev = cpu();
    let model = Transformer::new(&dev, &weights).unwrap();
    let plans =
        unshuffle::plan::infer(&dev, &model, &batch, cfg.samplers[0], &cfg.plans[0]).unwrap();
    assert_eq!(plans.len(), 2);
    assert!(plans.iter().any(|p| !p.moves.is_empty()), "{plans:?}");
    let rows = evaluate(
        &dev,
        &dirs,
        &[("pointer".into(), weights)],
        &[Method::Diffusion],
        &EvalConfig {
            tokens: Some(data.join("tokens")),
            ..cfg
        },
        &mut || {},
    )
    .unwrap();
    for (e, plan) in plans.iter().enumerate() {
        assert_eq!(
            plan.openness,
            batch.meta.as_ref().unwrap().episodes[e].openness
        );
        let moved: Vec<[f64; 3]> = rows[0].episodes[e].moves.iter().map(|m| m.to).collect();
        let planned: Vec<[f64; 3]> = plan.moves.iter().map(|m| m.to).collect();
        assert_eq!(planned, moved, "episode {e}");
    }
}

/// A regressed mean a few centimetres off its partner is taken to that partner (the shipped
/// token set's true pairs): the nearest-partner rule gives the predictions of the true pairing,
/// alignment included, and keeps each prediction's confidence.
#[test]
fn nearest_partners_recover_a_pairing_from_noisy_means() {
    use unshuffle::plan::{nearest_partners, paired};
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data");
    let set = unshuffle::tokens::TokenDataset::read(&data.join("tokens")).unwrap();
    let (b, nq) = (set.batch.episodes, set.batch.query_tokens);
    let (mut rng, seed) = rng("nearest partners");
    let mut truth = Vec::new();
    let mut noisy = Vec::new();
    for e in 0..b {
        let real: Vec<usize> = (0..nq)
            .filter(|&i| set.batch.query_mask[e * nq + i] == 1)
            .collect();
        // pair.npy: the context index of each query's partner, -1 where it stays.
        let pairs: Vec<Option<usize>> = real
            .iter()
            .map(|&i| usize::try_from(set.pair[e * nq + i]).ok())
            .collect();
        let p = paired(&set.batch, e, &pairs);
        noisy.push(
            p.iter()
                .map(|q| {
                    let mut q = *q;
                    for a in 0..3 {
                        q.to[a] += 0.02 * (rand::Rng::random::<f64>(&mut rng) - 0.5);
                    }
                    q.confidence = 0.7;
                    q.align = None;
                    q
                })
                .collect::<Vec<_>>(),
        );
        truth.push(p);
    }
    let near = nearest_partners(&set.batch, &noisy);
    for (e, (t, n)) in truth.iter().zip(&near).enumerate() {
        for (q, (a, b)) in t.iter().zip(n).enumerate() {
            assert_eq!(a.to, b.to, "seed {seed}: episode {e} query {q}");
            assert_eq!(
                a.align.is_some(),
                b.align.is_some(),
                "episode {e} query {q}"
            );
            assert_eq!(b.confidence, 0.7);
        }
    }
}
