//! End to end (SPEC section 8): every method (diffusion and the baselines) on a set of
//! episodes, their plans executed in the simulator, and the RoomR metrics with intervals.

pub mod baselines;
pub mod execute;
pub mod metrics;
pub mod run;
