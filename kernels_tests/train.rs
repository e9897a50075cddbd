//! Training (Algorithm 1) on the synthetic fixture: resume is bit for bit, validation loss
//! falls well below predicting zero, and the trained model run through the bridge sampler moves
//! the query means to their partners.

use unshuffle::bridge::SamplerConfig;
use unshuffle::model::{sample_batch, Decoder, ModelConfig, Transformer, Weights};
use unshuffle::train::fixture::synthetic_dataset;
use unshuffle::train::{train, RunFiles, Start, TrainConfig};
use unshuffle::Device;

fn config(d: usize, layers: usize) -> ModelConfig {
    ModelConfig {
        d,
        layers,
        heads: 4,
        ..ModelConfig::small()
    }
}

fn temp(name: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("unshuffle-train-{name}-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    dir
}

#[test]
fn training_resumes_bit_for_bit() {
    let data = synthetic_dataset(1, 32, 5);
    let val = synthetic_dataset(2, 8, 5);
    let cfg = TrainConfig {
        steps: 4,
        batch: 8,
        checkpoint_every: 2,
        val_every: 2,
        ..TrainConfig::default()
    };
    let dir = temp("resume");
    let straight = RunFiles::beside(&dir.join("a.safetensors"));
    let w0 = Weights::init(config(32, 1), 7).unwrap();
    train(
        w0.clone(),
        &data,
        &val,
        &cfg,
        &straight,
        Start::New,
        &mut |_, _| {},
    )
    .unwrap();
    let resumed = RunFiles::beside(&dir.join("b.safetensors"));
    train(
        w0.clone(),
        &data,
        &val,
        &TrainConfig {
            steps: 2,
            ..cfg.clone()
        },
        &resumed,
        Start::New,
        &mut |_, _| {},
    )
    .unwrap();
    // A new run over these files is refused; so is resuming them with another seed.
    let err = train(
        w0.clone(),
        &data,
        &val,
        &cfg,
        &resumed,
        Start::New,
        &mut |_, _| {},
    );
    assert!(err.unwrap_err().to_string().contains("already holds a run"));
    let other_seed = TrainConfig {
        seed: 9,
        ..cfg.clone()
    };
    let err = train(
        w0.clone(),
        &data,
        &val,
        &other_seed,
        &resumed,
        Start::Resume,
        &mut |_, _| {},
    );
    let err = err.unwrap_err().to_string();
    assert!(err.contains("seed: 0 in the checkpoint, 9 now"), "{err}");
    // A kill after the weights file of a later step was written but before its checkpoint:
    // the weights file is ahead of the checkpoint, and the resume continues from the latter.
    Weights::init(config(32, 1), 99)
        .unwrap()
        .save(&resumed.weights)
        .unwrap();
    train(
        w0,
        &data,
        &val,
        &cfg,
        &resumed,
        Start::Resume,
        &mut |_, _| {},
    )
    .unwrap();
    assert_eq!(
        Weights::load(&straight.weights).unwrap(),
        Weights::load(&resumed.weights).unwrap(),
        "2 + 2 resumed steps differ from 4 straight ones"
    );
    assert_eq!(
        std::fs::read_to_string(&straight.log).unwrap(),
        std::fs::read_to_string(&resumed.log).unwrap()
    );
    assert!(resumed.plot.exists());
    // The best-validation weights: the same in both runs, and the weights of the step whose
    // logged validation loss is lowest (validating them again gives that loss).
    let best = Weights::load(&straight.best).unwrap();
    assert_eq!(best, Weights::load(&resumed.best).unwrap());
    let lowest = std::fs::read_to_string(&straight.log)
        .unwrap()
        .lines()
        .filter_map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["val_loss"].as_f64())
        .fold(f64::INFINITY, f64::min);
    let (v, _) = unshuffle::train::validate(&best, &val, &cfg).unwrap();
    assert_eq!(
        v, lowest,
        "the best file is not the lowest validation loss's weights"
    );
    std::fs::remove_dir_all(&dir).unwrap();
}

/// Mean distance, in metres, from each real query's mean (slots 0..3 of `states` [B, Nq, 10])
/// to its partner's (the target), over the moved queries (those whose x_T is not already there),
/// with their count and the share within 0.1 m.
fn moved_error(
    states: &[f32],
    target: &[f32],
    start: &[f32],
    mask: &[u8],
    scale: f64,
) -> (f64, usize, f64) {
    let dist = |a: &[f32], b: &[f32]| {
        (0..3)
            .map(|i| ((a[i] - b[i]) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
            * scale
    };
    let (mut sum, mut n, mut close) = (0.0, 0, 0);
    for r in 0..mask.len() {
        let (s, t, x) = (&states[r * 10..], &target[r * 10..], &start[r * 10..]);
        if mask[r] != 0 && dist(x, t) > 0.05 {
            sum += dist(s, t);
            n += 1;
            close += (dist(s, t) < 0.1) as usize;
        }
    }
    (sum / n.max(1) as f64, n, close as f64 / n.max(1) as f64)
}

/// Trains one decoder on the fixture, samples the validation episodes with it, and returns
/// (validation loss, zero-prediction loss, mean distance of moved queries to their partners
/// before and after sampling in metres, share within 0.1 m).
fn learn(decoder: Decoder, steps: u64) -> (f64, f64, f64, f64, f64) {
    let data = synthetic_dataset(11, 512, 6);
    let val = synthetic_dataset(12, 128, 6);
    let cfg = TrainConfig {
        steps,
        batch: 64,
        checkpoint_every: steps,
        val_every: steps.min(250),
        val_episodes: 128,
        ..TrainConfig::default()
    };
    let dir = temp(&format!("learn-{decoder:?}"));
    let files = RunFiles::beside(&dir.join("w.safetensors"));
    let t0 = std::time::Instant::now();
    let model = ModelConfig {
        decoder,
        ..config(64, 2)
    };
    let report = train(
        Weights::init(model, 3).unwrap(),
        &data,
        &val,
        &cfg,
        &files,
        Start::New,
        &mut |_, _| {},
    )
    .unwrap();
    eprintln!(
        "{decoder:?}: {report:?} ({:.0} s)",
        t0.elapsed().as_secs_f64()
    );
    let dev = Device::cpu();
    let w = Weights::load(&files.weights).unwrap();
    let model = Transformer::new(&dev, &w).unwrap();
    let sampler = SamplerConfig {
        sample_steps: 50,
        eta: 1.0,
        chains: 4,
        seed: 5,
    };
    let out = sample_batch(&dev, &model, &val.batch, sampler, 0, &mut |_| {}).unwrap();
    let start = val.batch.x_big_t();
    let (before, n, _) = moved_error(&start, &val.target, &start, &val.batch.query_mask, 2.0);
    let (after, _, within) =
        moved_error(&out.mean, &val.target, &start, &val.batch.query_mask, 2.0);
    eprintln!(
        "{decoder:?}: {n} moved queries; mean distance to partner {before:.3} m at x_T, {after:.3} m after sampling; {:.0}% within 0.1 m",
        100.0 * within
    );
    std::fs::remove_dir_all(&dir).unwrap();
    (report.val_loss, report.val_zero_loss, before, after, within)
}

/// Both decoders on the same data (1500 steps of a d=64, L=2 model, batch 64): validation loss
/// well below predicting zero, and sampling moves the displaced queries' means to their
/// partners. Two minutes on 2 cores: `cargo test -- --ignored both_decoders`; the suite runs
/// the smoke version below.
#[test]
#[ignore]
fn both_decoders_learn_the_synthetic_pairing_and_the_sampler_uses_it() {
    for decoder in [Decoder::Regress, Decoder::Pointer] {
        let (val, zero, before, after, _) = learn(decoder, 1500);
        assert!(
            val < 0.5 * zero,
            "{decoder:?}: validation loss {val} not well below predicting zero ({zero})"
        );
        assert!(
            after < 0.3 * before,
            "{decoder:?}: sampling moved the means from {before:.3} m only to {after:.3} m"
        );
    }
}

/// The smoke version, 200 steps (17 s): each decoder's validation loss already under a
/// quarter of predicting zero's (measured 0.041 against 0.351 for both), and sampling already
/// takes the displaced queries a fifth of the way to their partners (measured 2.23 m to
/// 1.44 m). Training and sampling are seeded, so the figures do not vary between runs.
#[test]
fn both_decoders_start_to_learn_the_synthetic_pairing() {
    for decoder in [Decoder::Regress, Decoder::Pointer] {
        let (val, zero, before, after, _) = learn(decoder, 200);
        assert!(
            val < 0.25 * zero,
            "{decoder:?}: validation loss {val} after 200 steps (predicting zero: {zero})"
        );
        assert!(
            after < 0.8 * before,
            "{decoder:?}: sampling moved the means from {before:.3} m only to {after:.3} m"
        );
    }
}
