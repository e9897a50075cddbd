//! `bridge::Schedule`: the bridge coefficients m_t and var_t, and the skip-step list of the
//! sampler (SPEC.md section 7). Computed in f64, stored in f32 as the kernels use them.

use crate::error::{Error, Result};

/// How m_t grows from ~0 (x_0) to ~1 (x_T).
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
pub enum MtType {
    /// m_t = linspace(0.001, 0.999, T).
    #[default]
    Linear,
    /// BBDM's "sin" variant: m = 1.0075^linspace(0, T, T), m /= m[T-1], m[T-1] = 0.999.
    Sin,
}

/// The most timesteps a schedule has (the paper uses 1000).
pub const MAX_TIMESTEPS: usize = 100_000;

/// The schedule's parameters; the defaults are SPEC's (T = 1000, linear, max_var 1).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ScheduleConfig {
    /// Number of bridge steps T.
    pub timesteps: usize,
    pub mt: MtType,
    /// s in var_t = 2 s (m_t - m_t^2).
    pub max_var: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        Self {
            timesteps: 1000,
            mt: MtType::Linear,
            max_var: 1.0,
        }
    }
}

/// m_t and var_t for t = 0..T-1, in f64 (for the host's step coefficients) and f32.
#[derive(Clone, Debug)]
pub struct Schedule {
    pub config: ScheduleConfig,
    m: Vec<f64>,
    var: Vec<f64>,
}

/// numpy's linspace(start, stop, n) in f64: start + i * step, the last element exactly stop.
fn linspace(start: f64, stop: f64, n: usize) -> Vec<f64> {
    let step = (stop - start) / (n - 1) as f64;
    let mut v: Vec<f64> = (0..n).map(|i| start + i as f64 * step).collect();
    v[n - 1] = stop;
    v
}

impl Schedule {
    pub fn new(config: ScheduleConfig) -> Result<Self> {
        let t = config.timesteps;
        if !(3..=MAX_TIMESTEPS).contains(&t) {
            return Err(Error::InvalidConfig(format!(
                "a bridge schedule has 3 to {MAX_TIMESTEPS} timesteps, got {t}"
            )));
        }
        if !(config.max_var.is_finite() && config.max_var > 0.0) {
            return Err(Error::InvalidConfig(format!(
                "max_var must be a positive number, got {}",
                config.max_var
            )));
        }
        let m = match config.mt {
            MtType::Linear => linspace(0.001, 0.999, t),
            MtType::Sin => {
                let mut m: Vec<f64> = linspace(0.0, t as f64, t)
                    .into_iter()
                    .map(|x| 1.0075f64.powf(x))
                    .collect();
                let last = m[t - 1];
                m.iter_mut().for_each(|v| *v /= last);
                m[t - 1] = 0.999;
                m
            }
        };
        let var = m
            .iter()
            .map(|&m| 2.0 * config.max_var * (m - m * m))
            .collect();
        Ok(Self { config, m, var })
    }

    pub fn timesteps(&self) -> usize {
        self.config.timesteps
    }

    /// m_t in f64.
    pub fn m(&self, t: usize) -> f64 {
        self.m[t]
    }

    /// var_t in f64.
    pub fn var(&self, t: usize) -> f64 {
        self.var[t]
    }

    /// All m_t, stored in f32.
    pub fn m_f32(&self) -> Vec<f32> {
        self.m.iter().map(|&v| v as f32).collect()
    }

    /// All var_t, stored in f32.
    pub fn var_f32(&self) -> Vec<f32> {
        self.var.iter().map(|&v| v as f32).collect()
    }

    /// The sampler's S steps (BBDM `skip_sample`, `linear`): for i = 0..=S-3,
    /// trunc(f32((T-1) - i * ((T-1)/(S-2)))) with the arithmetic in f64 and one rounding to f32,
    /// then 1 and 0. The single f32 rounding reproduces BBDM's float32 list without depending on
    /// torch's SIMD rounding (T=1000, S=200: steps[154] = 222 where pure f64 gives 221).
    pub fn sample_steps(&self, s: usize) -> Result<Vec<usize>> {
        let t = self.timesteps();
        if s < 3 || s > t {
            return Err(Error::InvalidConfig(format!(
                "--sample-steps must lie in 3..={t} (the schedule's T), got {s}"
            )));
        }
        let last = (t - 1) as f64;
        let stride = last / (s - 2) as f64;
        let mut steps: Vec<usize> = (0..=s - 3)
            .map(|i| ((last - i as f64 * stride) as f32).trunc() as usize)
            .collect();
        steps.extend([1, 0]);
        Ok(steps)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn linear() -> Schedule {
        Schedule::new(ScheduleConfig::default()).unwrap()
    }

    #[test]
    fn linear_schedule_values() {
        let s = linear();
        let (m, var) = (s.m_f32(), s.var_f32());
        assert_eq!(m[0], 0.001);
        assert_eq!(var[0], 0.001998);
        assert_eq!(m[999], 0.999);
        assert_eq!(var[999], (2.0 * (0.999f64 - 0.999 * 0.999)) as f32);
        assert_eq!(var[499], 0.499_999_5);
        let m1 = 0.001 + 0.998 / 999.0;
        assert_eq!(m[1], m1 as f32);
        assert_eq!(var[1], (2.0 * (m1 - m1 * m1)) as f32);
        let m500 = 0.001 + 500.0 * 0.998 / 999.0;
        assert_eq!(var[500], (2.0 * (m500 - m500 * m500)) as f32);
        // var_t peaks at 0.5 in the middle and is symmetric.
        assert!((var[499] - var[500]).abs() < 1e-6);
    }

    #[test]
    fn sin_schedule_ends_at_0_999_and_grows() {
        let s = Schedule::new(ScheduleConfig {
            mt: MtType::Sin,
            ..ScheduleConfig::default()
        })
        .unwrap();
        let m = s.m_f32();
        assert_eq!(m[999], 0.999);
        assert!(m.windows(2).take(998).all(|w| w[0] < w[1]));
        assert!((s.m(0) - 1.0 / 1.0075f64.powf(1000.0)).abs() < 1e-12);
    }

    #[test]
    fn step_lists_follow_bbdm() {
        let s = linear();
        assert_eq!(
            s.sample_steps(10).unwrap(),
            [999, 874, 749, 624, 499, 374, 249, 124, 1, 0]
        );
        let s200 = s.sample_steps(200).unwrap();
        assert_eq!(&s200[..4], &[999, 993, 988, 983]);
        assert_eq!(s200[154], 222);
        assert_eq!(s200.len(), 200);
        assert_eq!(s.sample_steps(233).unwrap()[154], 333);
        // S = T: BBDM's list with its repeated 1.
        let full = s.sample_steps(1000).unwrap();
        assert_eq!(full.len(), 1000);
        assert_eq!(&full[996..], &[2, 1, 1, 0]);
        assert_eq!(s.sample_steps(3).unwrap(), [999, 1, 0]);
    }

    #[test]
    fn out_of_range_step_counts_are_errors() {
        let s = linear();
        for bad in [0, 2, 1001] {
            let err = s.sample_steps(bad).unwrap_err().to_string();
            assert!(err.contains("3..=1000"), "{err}");
        }
        assert!(Schedule::new(ScheduleConfig {
            timesteps: 2,
            ..ScheduleConfig::default()
        })
        .is_err());
    }
}
