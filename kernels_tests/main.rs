//! Every kernel against its f64 reference: the WGSL on the software adapter (lavapipe) and the
//! native backend, on random inputs drawn afresh per case, with outputs poisoned (NaN) so an
//! element a kernel fails to write fails the test.

// References index several arrays by the same loop variable; iterator chains would hide that.
#![allow(clippy::needless_range_loop)]

mod attention;
mod backend;
mod bounded;
mod bridge;
mod cli;
mod common;
mod conditions;
mod elementwise;
mod fusion;
mod fuzz;
mod gmm;
mod grad;
mod hostile;
mod kill;
mod linear;
mod median;
mod model;
mod model_reference;
mod norm;
mod outputs;
mod perception;
mod photometric;
mod pipeline;
mod random;
mod recorded;
mod rows;
mod shaders;
mod shard;
mod structure;
mod train;
