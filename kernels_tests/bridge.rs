//! The bridge sampler and its reverse-step kernel (SPEC section 7) on cpu and fallback.

use crate::common::*;
use rand::{rngs::StdRng, Rng};
use unshuffle::bridge::{
    reverse_step, Denoiser, NoiseSource, Objective, Sampler, SamplerConfig, Schedule,
    ScheduleConfig, StepCoefficients, STATE,
};
use unshuffle::rng::{self, key_of, normal_f64};
use unshuffle::{Activation, Device, Result, Tensor};

/// x0_hat = x_t A^T + b per token: cheap, deterministic, and the same on every backend. It
/// answers in the `grad` form, x_t - x0_hat = x_t (I - A)^T - b, so the sampler's folding of the
/// objective into the step is exercised too.
struct LinearDenoiser {
    a: Vec<f32>,
    b: Vec<f32>,
}

impl Denoiser for LinearDenoiser {
    fn objective(&self) -> Objective {
        Objective::Grad
    }

    fn predict(&self, dev: &Device, x_t: &Tensor, _t: usize) -> Result<Tensor> {
        let rows = x_t.len() / STATE;
        let eye_minus_a: Vec<f32> = (0..STATE * STATE)
            .map(|i| (i / STATE == i % STATE) as u8 as f32 - self.a[i])
            .collect();
        let minus_b: Vec<f32> = self.b.iter().map(|v| -v).collect();
        let a = dev.upload(&eye_minus_a, &[STATE, STATE])?;
        let b = dev.upload(&minus_b, &[STATE])?;
        let y = dev.linear(
            &x_t.reshape(&[rows, STATE]).unwrap(),
            &a,
            Some(&b),
            Activation::None,
        )?;
        Ok(y.reshape(x_t.shape()).unwrap())
    }
}

struct Problem {
    episodes: usize,
    chains: usize,
    tokens: usize,
    x_big_t: Vec<f32>,
    mask: Vec<u32>,
    denoiser: LinearDenoiser,
}

fn problem(rng: &mut StdRng, episodes: usize, chains: usize, tokens: usize) -> Problem {
    let mut x_big_t = normal(rng, episodes * tokens * STATE, 1.0);
    let mut mask = vec![0u32; episodes * tokens];
    for e in 0..episodes {
        // Ragged: episode e has between 1 and `tokens` real query tokens.
        let real = rng.random_range(1..=tokens);
        for k in 0..tokens {
            if k < real {
                mask[e * tokens + k] = 1;
            } else {
                x_big_t[(e * tokens + k) * STATE..][..STATE].fill(0.0);
            }
        }
    }
    let a = normal(rng, STATE * STATE, 0.3 / (STATE as f32).sqrt());
    let b = normal(rng, STATE, 0.2);
    Problem {
        episodes,
        chains,
        tokens,
        x_big_t,
        mask,
        denoiser: LinearDenoiser { a, b },
    }
}

/// Every state of the sampler, computed literally from SPEC's formulas in f64.
fn reference_states(
    p: &Problem,
    schedule: &Schedule,
    cfg: &SamplerConfig,
    first: usize,
) -> Vec<Vec<f64>> {
    let (e_n, c_n, k_n) = (p.episodes, p.chains, p.tokens);
    let idx = |e: usize, c: usize, k: usize, d: usize| ((e * c_n + c) * k_n + k) * STATE + d;
    let xb = |e: usize, k: usize, d: usize| p.x_big_t[(e * k_n + k) * STATE + d] as f64;
    let mut x = vec![0.0f64; e_n * c_n * k_n * STATE];
    for e in 0..e_n {
        for c in 0..c_n {
            for k in 0..k_n {
                for d in 0..STATE {
                    x[idx(e, c, k, d)] = xb(e, k, d);
                }
            }
        }
    }
    let steps = schedule.sample_steps(cfg.sample_steps).unwrap();
    let key = key_of(cfg.seed);
    let mut states = Vec::new();
    for (i, &t) in steps.iter().enumerate() {
        let mut next = x.clone();
        for e in 0..e_n {
            for c in 0..c_n {
                for k in (0..k_n).filter(|&k| p.mask[e * k_n + k] != 0) {
                    let xt: Vec<f64> = (0..STATE).map(|d| x[idx(e, c, k, d)]).collect();
                    let x0: Vec<f64> = (0..STATE)
                        .map(|r| {
                            p.denoiser.b[r] as f64
                                + (0..STATE)
                                    .map(|j| p.denoiser.a[r * STATE + j] as f64 * xt[j])
                                    .sum::<f64>()
                        })
                        .collect();
                    for d in 0..STATE {
                        next[idx(e, c, k, d)] = if t == 0 {
                            x0[d]
                        } else {
                            let n = steps[i + 1];
                            let (m_t, m_n) = (schedule.m(t), schedule.m(n));
                            let (v_t, v_n) = (schedule.var(t), schedule.var(n));
                            let sigma2 = ((v_t - v_n * (1.0 - m_t).powi(2) / (1.0 - m_n).powi(2))
                                * v_n
                                / v_t)
                                .max(0.0);
                            let mean = (1.0 - m_n) * x0[d]
                                + m_n * xb(e, k, d)
                                + ((v_n - sigma2) / v_t).sqrt()
                                    * (xt[d] - (1.0 - m_t) * x0[d] - m_t * xb(e, k, d));
                            let chain_key = ((first + e) * c_n + c) as u32;
                            let z =
                                normal_f64([(k * STATE + d) as u32, i as u32, chain_key, 0], key);
                            mean + cfg.eta * sigma2.sqrt() * z
                        };
                    }
                }
            }
        }
        x = next;
        states.push(x.clone());
    }
    states
}

fn run(
    dev: &Device,
    p: &Problem,
    schedule: &Schedule,
    cfg: SamplerConfig,
    first: usize,
) -> Vec<Vec<f32>> {
    let x_big_t = dev
        .upload(&p.x_big_t, &[p.episodes, p.tokens, STATE])
        .unwrap();
    let mask = dev.upload(&p.mask, &[p.episodes, p.tokens]).unwrap();
    let sampler = Sampler {
        schedule,
        config: SamplerConfig {
            chains: p.chains,
            ..cfg
        },
    };
    let mut states = Vec::new();
    sampler
        .run_traced(dev, &p.denoiser, &x_big_t, &mask, first, &mut |_, x| {
            states.push(dev.to_vec(x)?);
            Ok(())
        })
        .unwrap();
    states
}

/// Every intermediate state (not only the last, which is x0_hat whatever the step formulas are)
/// against the f64 recurrence. Tolerance 1e-5 of the state's norm: f32 coefficients, f32
/// normals (1e-6 from the f64 formula) and f32 arithmetic over 12 steps.
fn check_recurrence(dev: &Device, name: &str) {
    let (mut rng, seed) = rng(&format!("sampler recurrence {name}"));
    let p = problem(&mut rng, 3, 4, 5);
    let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
    let cfg = SamplerConfig {
        sample_steps: 12,
        eta: 1.0,
        chains: p.chains,
        seed: rng.random(),
    };
    let first = rng.random_range(0..1000);
    let got = run(dev, &p, &schedule, cfg, first);
    let want = reference_states(&p, &schedule, &cfg, first);
    assert_eq!(got.len(), 12);
    for (i, (g, w)) in got.iter().zip(&want).enumerate() {
        assert_close(
            &format!("sampler {name} state after step {i}"),
            seed,
            g,
            w,
            1e-5,
        );
    }
}

#[test]
fn sampler_states_follow_the_f64_recurrence_on_cpu() {
    check_recurrence(&cpu(), "cpu");
}

#[test]
fn sampler_states_follow_the_f64_recurrence_on_fallback() {
    if let Some(dev) = fallback() {
        check_recurrence(&dev, "fallback");
    }
}

#[test]
fn cpu_and_fallback_chains_agree_for_one_seed() {
    let Some(gpu) = fallback() else { return };
    let (mut rng, seed) = rng("sampler cpu vs fallback");
    let p = problem(&mut rng, 2, 8, 6);
    let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
    let cfg = SamplerConfig {
        sample_steps: 20,
        eta: 1.0,
        chains: p.chains,
        seed: rng.random(),
    };
    let a = run(&cpu(), &p, &schedule, cfg, 5);
    let b = run(&gpu, &p, &schedule, cfg, 5);
    let want: Vec<f64> = a.last().unwrap().iter().map(|&v| v as f64).collect();
    assert_close(
        "final states, fallback vs cpu",
        seed,
        b.last().unwrap(),
        &want,
        1e-5,
    );
}

#[test]
fn batching_never_changes_results_and_eta_0_makes_chains_equal() {
    let (mut rng, _) = rng("sampler batching");
    let dev = cpu();
    let p = problem(&mut rng, 3, 3, 4);
    let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
    let cfg = SamplerConfig {
        sample_steps: 10,
        eta: 1.0,
        chains: p.chains,
        seed: 77,
    };
    let whole = run(&dev, &p, &schedule, cfg, 10).pop().unwrap();
    // Episode 0 alone (first index 10), then episodes 1..3 (first index 11).
    let per_episode = p.chains * p.tokens * STATE;
    let split = |lo: usize, hi: usize| Problem {
        episodes: hi - lo,
        chains: p.chains,
        tokens: p.tokens,
        x_big_t: p.x_big_t[lo * p.tokens * STATE..hi * p.tokens * STATE].to_vec(),
        mask: p.mask[lo * p.tokens..hi * p.tokens].to_vec(),
        denoiser: LinearDenoiser {
            a: p.denoiser.a.clone(),
            b: p.denoiser.b.clone(),
        },
    };
    let mut parts = run(&dev, &split(0, 1), &schedule, cfg, 10).pop().unwrap();
    parts.extend(run(&dev, &split(1, 3), &schedule, cfg, 11).pop().unwrap());
    assert_eq!(whole, parts, "splitting the batch changed the chains");

    let calm = run(&dev, &p, &schedule, SamplerConfig { eta: 0.0, ..cfg }, 0)
        .pop()
        .unwrap();
    for e in 0..p.episodes {
        let chain = |c: usize| &calm[e * per_episode + c * p.tokens * STATE..][..p.tokens * STATE];
        for c in 1..p.chains {
            assert_eq!(chain(0), chain(c), "eta = 0: chains of episode {e} differ");
        }
    }
}

/// With an oracle denoiser (x0_hat = x_0) and eta = 1, states drawn from q_t land, after the
/// step t -> n, with the mean and variance of q_n. 10 x `chains` samples per step pair, pooled
/// after standardising; bound 5 standard errors (a false alarm about once in 10^6 runs).
fn check_oracle_moments(dev: &Device, chains: usize) {
    let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
    let (mut rng, seed) = rng("oracle step moments");
    let x0 = normal(&mut rng, STATE, 1.0);
    let xb = normal(&mut rng, STATE, 1.0);
    let key = key_of(rng.random());
    for (t, n) in [(999usize, 993usize), (500, 450), (120, 1), (1, 0)] {
        let (m_t, v_t) = (schedule.m(t), schedule.var(t));
        // x_t ~ q_t from an independent stream (counter word 3 = 1).
        let x_t: Vec<f32> = (0..chains * STATE)
            .map(|i| {
                let d = i % STATE;
                let z = rng::normal([i as u32, t as u32, 0, 1], key) as f64;
                ((1.0 - m_t) * x0[d] as f64 + m_t * xb[d] as f64 + v_t.sqrt() * z) as f32
            })
            .collect();
        let oracle: Vec<f32> = (0..chains * STATE).map(|i| x0[i % STATE]).collect();
        let shape = [1, chains, 1, STATE];
        let out = reverse_step(
            dev,
            StepCoefficients::new(&schedule, t, n, 1.0),
            NoiseSource {
                key,
                step_index: 3,
                first_episode: 0,
            },
            &dev.upload(&x_t, &shape).unwrap(),
            &dev.upload(&oracle, &shape).unwrap(),
            &dev.upload(&xb, &[1, 1, STATE]).unwrap(),
            &dev.upload(&[1u32], &[1, 1]).unwrap(),
        )
        .unwrap();
        let out = dev.to_vec(&out).unwrap();
        let (m_n, v_n) = (schedule.m(n), schedule.var(n));
        let z: Vec<f64> = out
            .iter()
            .enumerate()
            .map(|(i, &v)| {
                let d = i % STATE;
                (v as f64 - ((1.0 - m_n) * x0[d] as f64 + m_n * xb[d] as f64)) / v_n.sqrt()
            })
            .collect();
        let count = z.len() as f64;
        let mean = z.iter().sum::<f64>() / count;
        let var = z.iter().map(|v| v * v).sum::<f64>() / count - mean * mean;
        assert!(
            mean.abs() < 5.0 / count.sqrt(),
            "{t}->{n} (seed {seed}): standardised mean {mean}"
        );
        assert!(
            (var - 1.0).abs() < 5.0 * (2.0 / count).sqrt(),
            "{t}->{n} (seed {seed}): standardised variance {var}"
        );
    }
}

#[test]
fn oracle_step_has_the_moments_of_q_n_on_cpu() {
    check_oracle_moments(&cpu(), 20_000);
}

#[test]
fn oracle_step_has_the_moments_of_q_n_on_fallback() {
    if let Some(dev) = fallback() {
        check_oracle_moments(&dev, 5_000);
    }
}

#[test]
fn sampler_buffers_are_allocated_once_per_batch_not_per_step() {
    let Some(dev) = fresh_fallback() else { return };
    let (mut rng, _) = rng("sampler allocations");
    let p = problem(&mut rng, 2, 4, 3);
    let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
    let x_big_t = dev
        .upload(&p.x_big_t, &[p.episodes, p.tokens, STATE])
        .unwrap();
    let mask = dev.upload(&p.mask, &[p.episodes, p.tokens]).unwrap();
    let created = |steps| {
        let sampler = Sampler {
            schedule: &schedule,
            config: SamplerConfig {
                sample_steps: steps,
                eta: 1.0,
                chains: p.chains,
                seed: 1,
            },
        };
        let x = sampler.run(&dev, &p.denoiser, &x_big_t, &mask, 0).unwrap();
        dev.to_vec(&x).unwrap();
        dev.gpu().unwrap().pool_stats().created
    };
    let after_short = created(5);
    let after_long = created(200);
    assert_eq!(
        after_short, after_long,
        "a 200-step run allocated buffers a 5-step run did not"
    );
}
