//! The whole pipeline on one shipped episode (data/): perception, the shipped model's
//! diffusion, planning and execution, on the native backend and on the software adapter.

use crate::common::*;
use std::path::PathBuf;
use unshuffle::bridge::SamplerConfig;
use unshuffle::eval::plan::PlanParams;
use unshuffle::eval::run::{evaluate, EvalConfig, Method};
use unshuffle::model::Weights;
use unshuffle::perception::difference::DiffParams;
use unshuffle::perception::pipeline::Settings;
use unshuffle::sim::episode::Episode;

#[test]
fn one_shipped_episode_gives_the_same_moves_on_cpu_and_fallback() {
    let data = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data");
    let dirs: Vec<PathBuf> = Episode::list(&data.join("episodes"))
        .unwrap()
        .into_iter()
        .take(1)
        .collect();
    let weights = Weights::load(&data.join("pointer.safetensors")).unwrap();
    let cfg = EvalConfig {
        // Few chains and steps: lavapipe runs the transformer at ~1 GFLOP/s.
        sampler: SamplerConfig {
            sample_steps: 20,
            eta: 1.0,
            chains: 4,
            seed: 3,
        },
        plans: vec![PlanParams::default()],
        perception: Settings {
            diff: DiffParams {
                voxel: 0.02,
                margin: 0.05,
            },
            ..Settings::default()
        },
        depth_noise: 0.0,
        batch: 1,
    };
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
