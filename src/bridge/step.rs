//! The reverse step t -> n of the bridge over all chains (SPEC.md section 7,
//! `shaders/bridge.wgsl` and its native twin).
//!
//! sigma2 = (var_t - var_n (1-m_t)^2 / (1-m_n)^2) var_n / var_t   (clamped at 0)
//! mean   = (1-m_n) x0_hat + m_n x_T + sqrt((var_n - sigma2) / var_t) (x_t - (1-m_t) x0_hat - m_t x_T)
//! x_n    = mean + eta sqrt(sigma2) z
//! which is linear in (x0_hat, x_T, x_t, z). Every objective's x0_hat is itself linear in
//! (network output, x_T, x_t) (see [`Objective`]), so the host folds schedule and objective into
//! four coefficients in f64 and the kernel takes the network output directly: one multiply-add
//! per term, no separate conversion pass.

use super::{Objective, Schedule};
use crate::backend::tensor::Tensor;
use crate::backend::Device;
use crate::backend::{device_range, host};
use crate::error::{shape_err, Result};
use crate::gpu::{Access, Kernel};
use crate::rng::normal;
use crate::shaders;
use rayon::prelude::*;

/// Width of a token's state: (mu, Cholesky factor, log pi) of SPEC section 5.
pub const STATE: usize = 10;

/// x_n = pred * p + x_big_t * x_T + xt * x_t + z * noise, where p is x0_hat (as built by
/// [`StepCoefficients::new`]) or the network output (after [`StepCoefficients::for_output`]).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct StepCoefficients {
    pub pred: f64,
    pub x_big_t: f64,
    pub xt: f64,
    pub z: f64,
}

impl StepCoefficients {
    /// The step from t to n (n the next entry of the step list); t = 0 returns x0_hat.
    pub fn new(schedule: &Schedule, t: usize, n: usize, eta: f64) -> Self {
        if t == 0 {
            return Self {
                pred: 1.0,
                x_big_t: 0.0,
                xt: 0.0,
                z: 0.0,
            };
        }
        let (m_t, m_n) = (schedule.m(t), schedule.m(n));
        let (var_t, var_n) = (schedule.var(t), schedule.var(n));
        let sigma2 =
            ((var_t - var_n * (1.0 - m_t).powi(2) / (1.0 - m_n).powi(2)) * var_n / var_t).max(0.0);
        let c = ((var_n - sigma2) / var_t).sqrt();
        Self {
            pred: (1.0 - m_n) - c * (1.0 - m_t),
            x_big_t: m_n - c * m_t,
            xt: c,
            z: eta * sigma2.sqrt(),
        }
    }

    /// The same step taking the network output of `objective` at step t instead of x0_hat:
    /// x0_hat = a x_t + b x_T + g out.
    pub fn for_output(self, objective: Objective, schedule: &Schedule, t: usize) -> Self {
        let (m, s) = (schedule.m(t), schedule.var(t).sqrt());
        let (a, b, g) = match objective {
            Objective::Grad => (1.0, 0.0, -1.0),
            Objective::Noise => (1.0 / (1.0 - m), -m / (1.0 - m), -s / (1.0 - m)),
            Objective::Ysubx => (0.0, 1.0, -1.0),
        };
        Self {
            pred: self.pred * g,
            x_big_t: self.x_big_t + self.pred * b,
            xt: self.xt + self.pred * a,
            z: self.z,
        }
    }
}

/// Where a step's noise comes from: the seed's key, the step's index in the step list, and the
/// index of the batch's first episode in the whole input set (so batching never changes noise).
#[derive(Clone, Copy, Debug)]
pub struct NoiseSource {
    pub key: [u32; 2],
    pub step_index: u32,
    pub first_episode: u32,
}

static REVERSE_STEP: Kernel = Kernel {
    shader: &shaders::BRIDGE,
    entry: "reverse_step",
    bindings: &[
        Access::Read,
        Access::Read,
        Access::Read,
        Access::Read,
        Access::ReadWrite,
    ],
};

#[repr(C)]
#[derive(Clone, Copy, bytemuck::Pod, bytemuck::Zeroable)]
struct Params {
    episodes: u32,
    chains: u32,
    tokens: u32,
    step_index: u32,
    first_episode: u32,
    key_lo: u32,
    key_hi: u32,
    _pad: u32,
    c_x0: f32,
    c_x_big_t: f32,
    c_xt: f32,
    c_z: f32,
}

/// One reverse step for every chain. x_t, pred `[episodes, chains, tokens, 10]`,
/// x_T `[episodes, tokens, 10]`, mask `[episodes, tokens]` -> x_n like x_t. Padded tokens keep
/// x_t.
pub fn reverse_step(
    dev: &Device,
    coef: StepCoefficients,
    noise: NoiseSource,
    x_t: &Tensor,
    x0_hat: &Tensor,
    x_big_t: &Tensor,
    mask: &Tensor<u32>,
) -> Result<Tensor> {
    let s = x_t.shape();
    if s.len() != 4 || s[3] != STATE {
        return Err(shape_err!(
            "reverse_step",
            "states {s:?} should be [episodes, chains, tokens, {STATE}]"
        ));
    }
    let (episodes, chains, tokens) = (s[0], s[1], s[2]);
    if x0_hat.shape() != s
        || x_big_t.shape() != [episodes, tokens, STATE]
        || mask.shape() != [episodes, tokens]
    {
        return Err(shape_err!(
            "reverse_step",
            "x0_hat {:?}, x_T {:?} and mask {:?} do not match states {s:?}",
            x0_hat.shape(),
            x_big_t.shape(),
            mask.shape()
        ));
    }
    match dev {
        Device::Cpu(cpu) => {
            let (xt, x0, xb, m) = (
                host("reverse_step", x_t)?,
                host("reverse_step", x0_hat)?,
                host("reverse_step", x_big_t)?,
                host("reverse_step", mask)?,
            );
            let c = [
                coef.pred as f32,
                coef.x_big_t as f32,
                coef.xt as f32,
                coef.z as f32,
            ];
            let per_chain = tokens * STATE;
            let mut out = cpu.alloc::<f32>(x_t.len());
            if per_chain > 0 {
                out.par_chunks_mut(per_chain)
                    .enumerate()
                    .for_each(|(ec, o)| {
                        let (e, chain) = (ec / chains, ec % chains);
                        let base = ec * per_chain;
                        let chain_key =
                            (noise.first_episode + e as u32) * chains as u32 + chain as u32;
                        for (within, o) in o.iter_mut().enumerate() {
                            let i = base + within;
                            if m[e * tokens + within / STATE] == 0 {
                                *o = xt[i];
                                continue;
                            }
                            let mut v =
                                c[0] * x0[i] + c[1] * xb[e * per_chain + within] + c[2] * xt[i];
                            if c[3] != 0.0 {
                                let counter = [within as u32, noise.step_index, chain_key, 0];
                                v += c[3] * normal(counter, noise.key);
                            }
                            *o = v;
                        }
                    });
            }
            Ok(cpu.tensor(s.to_vec(), out))
        }
        Device::Gpu(ctx) => {
            let out = Device::output_gpu::<f32>(ctx, s);
            let params = Params {
                episodes: episodes as u32,
                chains: chains as u32,
                tokens: tokens as u32,
                step_index: noise.step_index,
                first_episode: noise.first_episode,
                key_lo: noise.key[0],
                key_hi: noise.key[1],
                _pad: 0,
                c_x0: coef.pred as f32,
                c_x_big_t: coef.x_big_t as f32,
                c_xt: coef.xt as f32,
                c_z: coef.z as f32,
            };
            let buffers = [
                device_range("reverse_step", x_t)?,
                device_range("reverse_step", x0_hat)?,
                device_range("reverse_step", x_big_t)?,
                device_range("reverse_step", mask)?,
                device_range("reverse_step", &out)?,
            ];
            for b in &buffers {
                if b.size > ctx.max_binding() {
                    return Err(shape_err!(
                        "reverse_step",
                        "{episodes} episodes x {chains} chains exceed one storage binding; \
                         sample in smaller batches"
                    ));
                }
            }
            let groups = ctx.grid((x_t.len() as u32).div_ceil(256));
            ctx.dispatch(&REVERSE_STEP, &params, &buffers, groups);
            Ok(out)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bridge::ScheduleConfig;

    #[test]
    fn folding_the_objective_gives_the_same_step() {
        let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
        let (x0, xb, xt) = (0.37f32, -1.1f32, 0.52f32);
        for obj in [Objective::Grad, Objective::Noise, Objective::Ysubx] {
            for (t, n) in [(999, 993), (400, 380), (1, 0), (0, 0)] {
                let c = StepCoefficients::new(&schedule, t, n, 0.0);
                let via_x0 = c.pred * x0 as f64 + c.x_big_t * xb as f64 + c.xt * xt as f64;
                let out = obj.from_x0_hat(&schedule, t, xt, xb, x0);
                let f = c.for_output(obj, &schedule, t);
                let via_out = f.pred * out as f64 + f.x_big_t * xb as f64 + f.xt * xt as f64;
                assert!(
                    (via_x0 - via_out).abs() < 1e-5,
                    "{obj:?} {t}->{n}: {via_x0} vs {via_out}"
                );
            }
        }
    }
}
