//! Forward sampling of the bridge and the training objectives (SPEC.md section 7).
//!
//! q(x_t | x_0, x_T) = N((1 - m_t) x_0 + m_t x_T, var_t I). The network regresses, per
//! objective: `grad` m_t (x_T - x_0) + sqrt(var_t) eps (the default, the paper's Eq. 10; then
//! x0_hat = x_t - output), `noise` eps, `ysubx` x_T - x_0. These run on the host: training is a
//! native-backend loop, and the sampler only needs [`Objective::x0_hat`].

use super::Schedule;

/// What the denoiser's output means.
#[derive(
    Clone,
    Copy,
    Debug,
    PartialEq,
    Eq,
    Default,
    serde::Serialize,
    serde::Deserialize,
    clap::ValueEnum,
)]
#[serde(rename_all = "lowercase")]
pub enum Objective {
    #[default]
    Grad,
    Noise,
    Ysubx,
}

/// x_t = (1 - m_t) x_0 + m_t x_T + sqrt(var_t) eps, element-wise.
pub fn q_sample(
    schedule: &Schedule,
    t: usize,
    x0: &[f32],
    x_big_t: &[f32],
    eps: &[f32],
) -> Vec<f32> {
    let (m, s) = (schedule.m(t), schedule.var(t).sqrt());
    x0.iter()
        .zip(x_big_t)
        .zip(eps)
        .map(|((&a, &b), &e)| ((1.0 - m) * a as f64 + m * b as f64 + s * e as f64) as f32)
        .collect()
}

impl Objective {
    /// The regression target of a forward sample drawn with noise `eps`.
    pub fn target(
        self,
        schedule: &Schedule,
        t: usize,
        x0: &[f32],
        x_big_t: &[f32],
        eps: &[f32],
    ) -> Vec<f32> {
        let (m, s) = (schedule.m(t), schedule.var(t).sqrt());
        x0.iter()
            .zip(x_big_t)
            .zip(eps)
            .map(|((&a, &b), &e)| {
                let (a, b, e) = (a as f64, b as f64, e as f64);
                (match self {
                    Objective::Grad => m * (b - a) + s * e,
                    Objective::Noise => e,
                    Objective::Ysubx => b - a,
                }) as f32
            })
            .collect()
    }

    /// The x0 estimate implied by the network output `out` at state x_t.
    pub fn x0_hat(self, schedule: &Schedule, t: usize, x_t: f32, x_big_t: f32, out: f32) -> f32 {
        let (m, s) = (schedule.m(t), schedule.var(t).sqrt());
        let (xt, xb, o) = (x_t as f64, x_big_t as f64, out as f64);
        (match self {
            Objective::Grad => xt - o,
            Objective::Noise => (xt - m * xb - s * o) / (1.0 - m),
            Objective::Ysubx => xb - o,
        }) as f32
    }

    /// (alpha, beta, gamma) with output = alpha x_t + beta x_T + gamma x0_hat at step t: the
    /// form the pointer decoder turns its x0 estimate into.
    pub fn output_coefficients(self, schedule: &Schedule, t: usize) -> [f64; 3] {
        let (m, s) = (schedule.m(t), schedule.var(t).sqrt());
        match self {
            Objective::Grad => [1.0, 0.0, -1.0],
            Objective::Noise => [1.0 / s, -m / s, -(1.0 - m) / s],
            Objective::Ysubx => [0.0, 1.0, -1.0],
        }
    }

    /// The output that the x0 estimate `x0_hat` corresponds to.
    pub fn from_x0_hat(
        self,
        schedule: &Schedule,
        t: usize,
        x_t: f32,
        x_big_t: f32,
        x0_hat: f32,
    ) -> f32 {
        let [a, b, g] = self.output_coefficients(schedule, t);
        (a * x_t as f64 + b * x_big_t as f64 + g * x0_hat as f64) as f32
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::bridge::ScheduleConfig;
    use crate::rng::{key_of, normal};

    #[test]
    fn forward_samples_have_the_moments_of_q() {
        let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
        let n = 100_000;
        let key = key_of(42);
        for t in [0usize, 250, 500, 999] {
            let (x0, xb) = (vec![0.3f32; n], vec![-1.2f32; n]);
            let eps: Vec<f32> = (0..n as u32)
                .map(|i| normal([i, t as u32, 9, 0], key))
                .collect();
            let xt = q_sample(&schedule, t, &x0, &xb, &eps);
            let mean = xt.iter().map(|&v| v as f64).sum::<f64>() / n as f64;
            let var = xt.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n as f64;
            let (m, v) = (schedule.m(t), schedule.var(t));
            let want_mean = (1.0 - m) * 0.3 + m * -1.2;
            // 5 standard errors of the mean and of the variance.
            assert!(
                (mean - want_mean).abs() < 5.0 * (v / n as f64).sqrt(),
                "t={t} mean {mean}"
            );
            assert!(
                (var - v).abs() < 5.0 * v * (2.0 / n as f64).sqrt(),
                "t={t} var {var} vs {v}"
            );
        }
    }

    #[test]
    fn every_objective_recovers_x0_from_its_exact_target() {
        let schedule = Schedule::new(ScheduleConfig::default()).unwrap();
        let (x0, xb, eps) = ([0.7f32], [-0.4f32], [1.3f32]);
        for obj in [Objective::Grad, Objective::Noise, Objective::Ysubx] {
            for t in [1usize, 400, 998] {
                let xt = q_sample(&schedule, t, &x0, &xb, &eps)[0];
                let target = obj.target(&schedule, t, &x0, &xb, &eps)[0];
                let back = obj.x0_hat(&schedule, t, xt, xb[0], target);
                assert!((back - x0[0]).abs() < 1e-5, "{obj:?} t={t}: {back}");
                let again = obj.from_x0_hat(&schedule, t, xt, xb[0], back);
                assert!(
                    (again - target).abs() < 1e-4,
                    "{obj:?} t={t}: {again} vs {target}"
                );
            }
        }
    }
}
