//! Tokens (SPEC section 5): the layout of one token, a component's state and its inverse,
//! the features, token batches and their files, and the kernel that assembles every chain's
//! tokens for the transformer.
//!
//! A token is 24 floats: slots 0..10 the chain's state x_t (a query token's hold x_T on disk;
//! a context token's its own state), 10..20 the anchor state (the component's own), 20..24 the
//! features (mean colour, ln count / 10).

pub mod assemble;
pub mod batch;
pub mod merge;
pub mod state;

pub use assemble::{anchors, assemble};
pub use batch::{
    BatchMeta, EpisodeMeta, OpennessAction, TokenBatch, TokenDataset, PLACEMENT_POINTS,
};
pub use state::{features, gaussian_of, state};

pub use crate::bridge::STATE;

/// Width of a token: x_t (10), anchor state (10), features (4).
pub const TOKEN: usize = 24;
/// Where the anchor state starts in a token.
pub const ANCHOR: usize = STATE;
/// Where the features start in a token.
pub const FEATURES: usize = 2 * STATE;

/// SPEC section 5's position scale s_p, metres per token unit.
pub const POSITION_SCALE: f64 = 2.0;

/// Token format version written to `meta.json`: 2 since openables' components became
/// openness actions (`meta.json`'s per-episode `openness`) and `points.npy` was added; 3 since
/// each episode's fingerprint is recorded (`eval --tokens` refuses a set without them).
pub const TOKENS_VERSION: u32 = 3;
