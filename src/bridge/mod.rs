//! The Brownian bridge between the goal-side mixture x_0 and the shuffled side x_T (SPEC.md
//! section 7, following the official BBDM code rather than the paper's garbled equations).

pub mod objective;
pub mod sampler;
pub mod schedule;
pub mod step;

pub use objective::Objective;
pub use sampler::{Denoiser, SampleOutput, Sampler, SamplerConfig};
pub use schedule::{MtType, Schedule, ScheduleConfig};
pub use step::{reverse_step, NoiseSource, StepCoefficients, STATE};
