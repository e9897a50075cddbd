//! Training eps_theta (the paper's Algorithm 1) on the native backend.

pub mod backprop;

pub use backprop::{loss, loss_and_grads, Grads, TrainBatch};
