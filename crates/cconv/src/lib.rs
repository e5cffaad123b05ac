//! Continuous convolutions and the CConv fluid network (Ummenhofer et al., ICLR 2020;
//! DeepLagrangianFluids), rivulet's learned baseline.
//!
//! This crate owns:
//! - [`mapping`]: the filter coordinates of a neighbour (ball-to-cube map, poly6 window,
//!   trilinear taps) and their exact derivatives;
//! - [`conv`]: the [`ContinuousConv`] operator and [`Dense`] layers, forward and backward
//!   (filters, features and positions), parallel with rayon, GEMM through faer, or
//!   with bfloat16 inputs ([`MatmulPrecision`]) through AVX512-BF16 kernels of its own;
//! - [`network`]: the [`CConvNet`] of DLF's `default_torch.py`, one step forward and backward;
//! - [`model`]: model files (safetensors with metadata) and the shipped default model;
//! - [`data`]: training scenes from rivulet datasets and DeepLagrangianFluids'
//!   `*.msgpack.zst` files, whose numpy arrays [`msgpack_numpy`] decodes;
//! - [`train`]: the loss, Adam, the schedule, checkpoints and resume;
//! - [`eval`]: the metrics (err_n1, err_n2, whole_seq, mse_T, density error,
//!   penetrations); the rollout over any predictor is `rivulet-learn`'s;
//! - [`bench`]: the timings of `rivulet bench cconv`.

pub mod bench;
pub mod conv;
pub mod data;
pub mod eval;
mod gemm;
mod gemm_bf16;
pub mod mapping;
pub mod model;
pub mod msgpack_numpy;
pub mod network;
pub mod train;

pub use conv::{ContinuousConv, ConvPairs, Dense, MatmulPrecision};
pub use network::{Architecture, BoundaryParticles, CConvNet, NetworkError, StepLists};

#[cfg(test)]
mod tests;
