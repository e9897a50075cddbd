//! The Brownian bridge between the goal-side mixture x_0 and the shuffled side x_T (SPEC.md
//! section 7, following the official BBDM code rather than the paper's garbled equations).

pub mod random;
pub mod schedule;

pub use schedule::{MtType, Schedule, ScheduleConfig};
