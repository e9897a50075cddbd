//! The transformer eps_theta (SPEC section 6): cpu and fallback against an f64 composition of
//! the op references, padding invariance, and the token assembly kernel.

use crate::common::*;
use crate::model_reference::*;
use rand::Rng;
use unshuffle::bridge::Objective;
use unshuffle::model::pairs;
use unshuffle::model::{Decoder, ModelConfig, Transformer, Weights};
use unshuffle::tokens::assemble;
use unshuffle::tokens::{TokenBatch, TOKEN};
use unshuffle::Device;

fn forward_both(
    dev: &Device,
    w: &Weights,
    b: &TokenBatch,
    t: usize,
) -> (Vec<f32>, Option<Vec<f32>>) {
    let model = Transformer::new(dev, w).unwrap();
    let scenes = model.scenes(dev, b, 1).unwrap();
    let x_t = dev
        .upload(&b.x_big_t(), &[b.episodes, 1, b.query_tokens, 10])
        .unwrap();
    let (out, p) = model.forward(dev, &scenes, &x_t, t).unwrap();
    (
        dev.to_vec(&out).unwrap(),
        p.map(|p| dev.to_vec(&p).unwrap()),
    )
}

fn forward(dev: &Device, w: &Weights, b: &TokenBatch, t: usize) -> Vec<f32> {
    forward_both(dev, w, b, t).0
}

/// Tolerance 1e-4 relative: two layers of f32 linear, norm and attention (each ~1e-6..1e-5).
fn check_forward(dev: &Device, name: &str, decoder: Decoder, objective: Objective) {
    let (mut rng, seed) = rng(&format!("model forward {name} {decoder:?} {objective:?}"));
    let config = ModelConfig {
        decoder,
        objective,
        ..tiny()
    };
    let w = Weights::init(config.clone(), rng.random()).unwrap();
    let b = random_batch(&mut rng, 3, 4, 6);
    let t = rng.random_range(0..1000);
    let got = forward(dev, &w, &b, t);
    let want = reference_forward(&w, &b, t);
    assert_close(&format!("forward {name} t={t}"), seed, &got, &want, 1e-4);
    if decoder == Decoder::Pointer {
        // Standardised tokens and the pair bias on every layer and the pointer.
        let w = extended_weights(&mut rng, config);
        let (got, p) = forward_both(dev, &w, &b, t);
        let (want, mut probs) = reference_forward_with_probs(&w, &b, t);
        // Padded queries have no assignment (zeros).
        let width = b.context_tokens + 1;
        for (r, row) in probs.chunks_mut(width).enumerate() {
            if b.query_mask[r] == 0 {
                row.fill(0.0);
            }
        }
        assert_close(
            &format!("forward {name} t={t} (pair bias)"),
            seed,
            &got,
            &want,
            1e-4,
        );
        assert_close(
            &format!("assignment {name} (pair bias)"),
            seed,
            &p.unwrap(),
            &probs,
            1e-4,
        );
    }
}

const VARIANTS: [(Decoder, Objective); 4] = [
    (Decoder::Regress, Objective::Grad),
    (Decoder::Pointer, Objective::Grad),
    (Decoder::Pointer, Objective::Noise),
    (Decoder::Pointer, Objective::Ysubx),
];

#[test]
fn forward_cpu_matches_the_f64_composition() {
    for (decoder, objective) in VARIANTS {
        check_forward(&cpu(), "cpu", decoder, objective);
    }
}

/// With the pair bias, every chain of an episode reads its episode's attention and pointer
/// bias: three chains at the same x_t give the one-chain outputs and assignments of their
/// episode, on cpu and fallback (within 1e-5 of the largest: the same ops on other rows).
#[test]
fn chains_of_an_episode_share_its_pair_bias() {
    let (mut rng, seed) = rng("pair bias over chains");
    let config = ModelConfig {
        decoder: Decoder::Pointer,
        ..tiny()
    };
    let w = extended_weights(&mut rng, config);
    let b = random_batch(&mut rng, 3, 4, 6);
    let t = rng.random_range(0..1000);
    let (nq, chains) = (b.query_tokens, 3);
    let mut devices = vec![cpu()];
    devices.extend(fallback());
    for dev in devices {
        let (one, p_one) = forward_both(&dev, &w, &b, t);
        let model = Transformer::new(&dev, &w).unwrap();
        let scenes = model.scenes(&dev, &b, chains).unwrap();
        let x: Vec<f32> = b
            .x_big_t()
            .chunks(nq * 10)
            .flat_map(|e| e.repeat(chains))
            .collect();
        let x_t = dev.upload(&x, &[b.episodes, chains, nq, 10]).unwrap();
        let (out, p) = model.forward(&dev, &scenes, &x_t, t).unwrap();
        let (out, p) = (dev.to_vec(&out).unwrap(), dev.to_vec(&p.unwrap()).unwrap());
        let repeat = |v: &[f32], per: usize| -> Vec<f64> {
            v.chunks(per)
                .flat_map(|e| e.repeat(chains))
                .map(|v| v as f64)
                .collect()
        };
        let width = b.context_tokens + 1;
        assert_close("chains' outputs", seed, &out, &repeat(&one, nq * 10), 1e-5);
        let p_one = repeat(&p_one.unwrap(), nq * width);
        assert_close("chains' assignments", seed, &p, &p_one, 1e-5);
    }
}

#[test]
fn forward_fallback_matches_the_f64_composition() {
    if let Some(dev) = fallback() {
        for (decoder, objective) in VARIANTS {
            check_forward(&dev, "fallback", decoder, objective);
        }
    }
}

#[test]
fn pointer_assignments_are_distributions_over_real_partners() {
    let (mut rng, seed) = rng("pointer assignment");
    let w = Weights::init(
        ModelConfig {
            decoder: Decoder::Pointer,
            ..tiny()
        },
        4,
    )
    .unwrap();
    let b = random_batch(&mut rng, 3, 4, 6);
    let mut devices = vec![cpu()];
    devices.extend(fallback());
    for dev in &devices {
        let p = forward_both(dev, &w, &b, 0)
            .1
            .expect("pointer decoder gives p");
        let width = b.context_tokens + 1;
        for (row, pr) in p.chunks(width).enumerate() {
            let (e, k) = (row / b.query_tokens, row % b.query_tokens);
            let total: f32 = pr.iter().sum();
            if b.query_mask[e * b.query_tokens + k] == 0 {
                assert_eq!(total, 0.0, "padded query row {row} (seed {seed})");
                continue;
            }
            assert!(
                (total - 1.0).abs() < 1e-5,
                "row {row} sums to {total} (seed {seed})"
            );
            for j in 0..b.context_tokens {
                if b.context_mask[e * b.context_tokens + j] == 0 {
                    assert_eq!(pr[j], 0.0, "padded context {j} has mass (seed {seed})");
                }
            }
        }
    }
}

#[test]
fn padded_tokens_never_change_real_outputs_and_give_zeros() {
    let (mut rng, seed) = rng("model padding");
    let w = Weights::init(tiny(), 5).unwrap();
    let b = random_batch(&mut rng, 3, 5, 7);
    let mut devices = vec![cpu()];
    devices.extend(fallback());
    for dev in &devices {
        let before = forward(dev, &w, &b, 321);
        let mut changed = b.clone();
        for (i, v) in changed.query.iter_mut().enumerate() {
            if b.query_mask[i / TOKEN] == 0 {
                *v = 7.0 * (i as f32).cos();
            }
        }
        for (i, v) in changed.context.iter_mut().enumerate() {
            if b.context_mask[i / TOKEN] == 0 {
                *v = -3.0 * (i as f32).sin();
            }
        }
        let after = forward(dev, &w, &changed, 321);
        assert_eq!(before, after, "{} (seed {seed})", dev.backend_name());
        for (i, &v) in after.iter().enumerate() {
            if b.query_mask[i / 10] == 0 {
                assert_eq!(
                    v,
                    0.0,
                    "padded query output not zero ({})",
                    dev.backend_name()
                );
            }
        }
    }
}

/// The regression decoder runs the last layer past attention on the real queries alone; with
/// none (a scene where nothing was seen to move), every output is still a written zero.
#[test]
fn scenes_without_real_queries_give_zeros() {
    let (mut rng, seed) = rng("model no queries");
    let mut b = random_batch(&mut rng, 2, 3, 4);
    b.query_mask.fill(0);
    let mut devices = vec![cpu()];
    devices.extend(fallback());
    for decoder in [Decoder::Regress, Decoder::Pointer] {
        let w = Weights::init(ModelConfig { decoder, ..tiny() }, 6).unwrap();
        for dev in &devices {
            let out = forward(dev, &w, &b, 17);
            assert_eq!(out.len(), 2 * 3 * 10);
            assert!(
                out.iter().all(|&v| v == 0.0),
                "{decoder:?} on {}: {out:?} (seed {seed})",
                dev.backend_name()
            );
        }
    }
}

#[test]
fn token_assembly_is_identical_on_cpu_and_fallback() {
    let Some(gpu) = fallback() else { return };
    let (mut rng, seed) = rng("token assembly");
    let (e, c, nq, nc) = (2, 3, 4, 5);
    let x = normal(&mut rng, e * c * nq * 10, 1.0);
    let q = normal(&mut rng, e * nq * TOKEN, 1.0);
    let k = normal(&mut rng, e * nc * TOKEN, 1.0);
    let bits = rng.random::<u32>() & 0x00ff_ffff;
    let run = |dev: &Device| {
        let out = assemble(
            dev,
            &dev.upload(&x, &[e, c, nq, 10]).unwrap(),
            &dev.upload(&q, &[e, nq, TOKEN]).unwrap(),
            &dev.upload(&k, &[e, nc, TOKEN]).unwrap(),
            bits,
        )
        .unwrap();
        dev.to_vec(&out).unwrap()
    };
    let want = run(&cpu());
    assert_eq!(want.len(), e * c * (nq + nc) * TOKEN);
    assert_eq!(run(&gpu), want, "seed {seed}");
    // Spot checks of the layout: chain 2 of episode 1, query 3, slot 4 is x_t; context 0 slot 20.
    let n = nq + nc;
    let at = |scene: usize, tok: usize, slot: usize| want[(scene * n + tok) * TOKEN + slot];
    let keep = |slot: usize| (bits >> slot) & 1 != 0;
    assert_eq!(
        at(5, 3, 4),
        if keep(4) {
            x[((5 * nq) + 3) * 10 + 4]
        } else {
            0.0
        }
    );
    assert_eq!(
        at(5, nq, 20),
        if keep(20) { k[nc * TOKEN + 20] } else { 0.0 }
    );
    assert_eq!(
        at(5, 1, 15),
        if keep(15) {
            q[(nq + 1) * TOKEN + 15]
        } else {
            0.0
        }
    );
}

/// The whole sampler with the transformer inside: cpu and fallback give the same chains for one
/// seed and weights, within 1e-4 of the state's norm (8 steps of two-layer forward passes).
#[test]
fn sampled_chains_agree_on_cpu_and_fallback() {
    use unshuffle::bridge::SamplerConfig;
    let Some(gpu) = fallback() else { return };
    let (mut rng, seed) = rng("model sampling cpu vs fallback");
    let w = Weights::init(tiny(), rng.random()).unwrap();
    let b = random_batch(&mut rng, 3, 4, 5);
    let config = SamplerConfig {
        sample_steps: 8,
        eta: 1.0,
        chains: 3,
        seed: rng.random(),
    };
    let run = |dev: &Device| {
        let model = Transformer::new(dev, &w).unwrap();
        unshuffle::model::sample_batch(dev, &model, &b, config, 4, &mut |_| {}).unwrap()
    };
    let (a, g) = (run(&cpu()), run(&gpu));
    let want: Vec<f64> = a.x0.iter().map(|&v| v as f64).collect();
    assert_close("sampled chains, fallback vs cpu", seed, &g.x0, &want, 1e-4);
    assert_eq!(a.spread.len(), 3 * 4);
    assert!(a.spread.iter().all(|s| s.is_finite() && *s >= 0.0));
}

/// With the pointer decoder the sampler keeps each chain's own choice: with one chain, the
/// argmax of the (chain-averaged) assignment probabilities, a partner or the stay column.
#[test]
fn each_chain_choice_is_its_own_argmax() {
    use unshuffle::bridge::SamplerConfig;
    let (mut rng, seed) = rng("chain choices");
    let config = ModelConfig {
        decoder: Decoder::Pointer,
        ..tiny()
    };
    let w = Weights::init(config, rng.random()).unwrap();
    let (e, nq, nc) = (3, 4, 5);
    let b = random_batch(&mut rng, e, nq, nc);
    let sampler = SamplerConfig {
        sample_steps: 5,
        eta: 1.0,
        chains: 1,
        seed: rng.random(),
    };
    let dev = cpu();
    let model = Transformer::new(&dev, &w).unwrap();
    let out = unshuffle::model::sample_batch(&dev, &model, &b, sampler, 0, &mut |_| {}).unwrap();
    let (p, choices) = (out.assignment.unwrap(), out.choices.unwrap());
    assert_eq!(choices.len(), e * nq, "seed {seed}");
    for (row, &choice) in p.chunks(nc + 1).zip(&choices) {
        let best = row.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        assert_eq!(
            row[choice as usize], best,
            "seed {seed}: {row:?} chose {choice}"
        );
    }
}

/// The whole model's parameter gradients (the training backward pass) against central finite
/// differences of the f64 composition above, at 3 random coordinates of every tensor. The loss
/// is the mean squared error over real query tokens; h = 1e-2 on the weights; tolerance 2e-3 of
/// the tensor's largest gradient, or 2e-2 relative for the coordinate itself.
#[test]
fn model_gradients_match_finite_differences() {
    for (decoder, objective) in VARIANTS {
        model_gradients(decoder, objective, 0.0, false);
        if decoder == Decoder::Pointer {
            // With the pairing loss: -ln p_i(partner), weighted, added to the error.
            model_gradients(decoder, objective, 0.7, false);
            // Standardised tokens and the pair bias (the pair MLP's gradients among them).
            model_gradients(decoder, objective, 0.7, true);
        }
    }
}

fn model_gradients(decoder: Decoder, objective: Objective, pairing: f32, extended: bool) {
    use unshuffle::tokens::anchors;
    use unshuffle::train::trainer::assemble_on_host;
    use unshuffle::train::{loss_and_grads, TrainBatch};
    let (mut rng, seed) = rng(&format!("model gradients {decoder:?} {objective:?}"));
    let config = ModelConfig {
        decoder,
        objective,
        ..tiny()
    };
    let mut w = if extended {
        extended_weights(&mut rng, config)
    } else {
        Weights::init(config, rng.random()).unwrap()
    };
    let b = random_batch(&mut rng, 2, 3, 4);
    let t = rng.random_range(0..1000);
    let (nq, nc) = (b.query_tokens, b.context_tokens);
    let target = normal(&mut rng, 2 * nq * 10, 1.0);
    let batch = TrainBatch {
        scenes: 2,
        queries: nq,
        contexts: nc,
        tokens: assemble_on_host(&w.config, &b.x_big_t(), &b.query, &b.context, [2, nq, nc]),
        x_t: b.x_big_t(),
        anchors: anchors(&w.config.token_mask, &b.query, &b.context, [2, nq, nc]),
        mask: (0..2)
            .flat_map(|e| {
                b.query_mask[e * nq..][..nq]
                    .iter()
                    .chain(&b.context_mask[e * nc..][..nc])
                    .map(|&m| m as u32)
                    .collect::<Vec<_>>()
            })
            .collect(),
        t: vec![t, t],
        target: target.clone(),
        // Each query's partner: a real context token or stay (-1).
        partner: (0..2 * nq)
            .map(|r| {
                let real: Vec<i32> = (0..nc as i32)
                    .filter(|&j| b.context_mask[(r / nq) * nc + j as usize] != 0)
                    .collect();
                let k = rng.random_range(0..=real.len());
                real.get(k).copied().unwrap_or(-1)
            })
            .collect(),
        pairing,
        pairs: if extended {
            pairs::batch_comparisons(&b, w.config.position_scale)
        } else {
            Vec::new()
        },
    };
    let (loss, grads) = loss_and_grads(&w, &batch).unwrap();
    let reference_loss = |w: &Weights| {
        let (y, probs) = reference_forward_with_probs(w, &b, t);
        let (mut sum, mut count) = (0.0, 0usize);
        for (r, chunk) in y.chunks(10).enumerate() {
            if b.query_mask[r] != 0 {
                sum += chunk
                    .iter()
                    .zip(&target[r * 10..])
                    .map(|(a, &b)| (a - b as f64).powi(2))
                    .sum::<f64>();
                count += 10;
            }
        }
        let mut ce = (0.0, 0usize);
        for (r, &j) in batch.partner.iter().enumerate() {
            if pairing > 0.0 && b.query_mask[r] != 0 {
                let label = if j < 0 { nc } else { j as usize };
                ce.0 -= probs[r * (nc + 1) + label].ln();
                ce.1 += 1;
            }
        }
        sum / count as f64 + pairing as f64 * ce.0 / ce.1.max(1) as f64
    };
    let want = reference_loss(&w);
    assert!(
        (loss - want).abs() < 1e-3 * want.abs().max(1.0),
        "pairing {pairing} (seed {seed}): loss {loss} against the reference's {want}"
    );
    let names: Vec<String> = w.params.keys().cloned().collect();
    for name in names {
        let g = &grads[&name];
        let scale = g.iter().fold(1e-8f32, |a, b| a.max(b.abs())) as f64;
        for _ in 0..3 {
            let i = rng.random_range(0..g.len());
            let v = w.params[&name].data[i];
            w.params.get_mut(&name).unwrap().data[i] = v + 1e-2;
            let up = reference_loss(&w);
            w.params.get_mut(&name).unwrap().data[i] = v - 1e-2;
            let down = reference_loss(&w);
            w.params.get_mut(&name).unwrap().data[i] = v;
            let fd = (up - down) / 2e-2;
            let err = (fd - g[i] as f64).abs();
            assert!(
                err < 2e-3 * scale || err < 2e-2 * fd.abs(),
                "{name}[{i}] (seed {seed}): backward {} vs finite difference {fd}",
                g[i]
            );
        }
    }
}

/// The first prediction of fresh weights over a batch of many parts, on many threads: the
/// weights are packed while other parts already want them. A packing that waited inside the
/// cache cell's initialiser could pick up another part's call on the same cell and hang (it did,
/// within 15-60 rounds on 16 threads); a watchdog turns a hang into a failure.
#[test]
fn many_parts_pack_fresh_weights_without_hanging() {
    use unshuffle::bridge::{Denoiser, STATE};
    use unshuffle::model::BatchDenoiser;
    let (done_tx, done_rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let (mut rng, _) = rng("many parts");
        let config = ModelConfig {
            d: 128,
            layers: 1,
            heads: 4,
            decoder: Decoder::Pointer,
            ..ModelConfig::small()
        };
        let w = Weights::init(config, 4).unwrap();
        let (episodes, nq, nc) = (640, 4, 4);
        let batch = random_batch(&mut rng, episodes, nq, nc);
        let x = normal(&mut rng, episodes * nq * STATE, 1.0);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(16)
            .build()
            .unwrap();
        pool.install(|| {
            let dev = Device::cpu();
            let xt = dev.upload(&x, &[episodes, 1, nq, STATE]).unwrap();
            for _ in 0..50 {
                let model = Transformer::new(&dev, &w).unwrap();
                let denoiser = BatchDenoiser::new(&dev, &model, &batch, 1).unwrap();
                denoiser.predict(&dev, &xt, 0).unwrap();
            }
        });
        done_tx.send(()).unwrap();
    });
    let finished = done_rx.recv_timeout(std::time::Duration::from_secs(120));
    assert!(
        finished.is_ok(),
        "the first predictions over many parts hung"
    );
}
