//! End to end (SPEC section 8): plans from the methods' predictions, their execution in the
//! simulator, and the RoomR metrics.

pub mod align;
pub mod assign;
pub mod metrics;
pub mod plan;
pub mod run;
