//! Training eps_theta (the paper's Algorithm 1) on the native backend.

pub mod adam;
pub mod backprop;
pub mod batch;
pub mod config;
pub mod fixture;
pub mod plot;
pub mod trainer;

pub use backprop::{loss, loss_and_grads, Grads, TrainBatch};
pub use config::TrainConfig;
pub use trainer::{train, validate, RunFiles, Start, TrainReport};
