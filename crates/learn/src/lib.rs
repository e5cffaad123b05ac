//! One home for learned predictors: the [`Predictor`] trait (one frame step) and, written
//! once over it, the rollout, the evaluation and `predict`.
//!
//! Predictors: the CConv network (`impl Predictor for CConvNet`), the inertial guess
//! ([`Inertial`]), the boundary projection ([`Projected`]) and the constraint solve of the
//! paper's Algorithm 2 after any predictor ([`Constrained`]: Ŷ = x' − x held to the PBD
//! density and boundary constraints by `rivulet_energy`, then UPDATE, eq. 10).
//!
//! - [`rollout()`]: the one rollout loop, with a per-frame callback, the divergence stop and
//!   the penetration count;
//! - [`eval`]: err_n1, err_n2, whole_seq, mse_T, density error, penetrations and time per
//!   step of any predictor, and `rivulet eval` ([`eval::run_eval`]);
//! - [`predict`]: `rivulet predict` (initial state, rollout, frames, summary);
//! - [`models`]: the shipped models by name (`default`, `default-cconv`, `default-energy`)
//!   or a model file, as the predictor its metadata declares (an energy model: the network
//!   and the constraint solve of its own configuration);
//! - [`compare`]: `rivulet compare`, the paper's Table 3 and Figure 3 for several models;
//! - [`train`]: `rivulet train`, the network alone or end to end with the constraint solve
//!   after each step ([`train::EnergyConstraint`], its VJP by implicit differentiation).

pub mod compare;
mod config;
mod error;
pub mod eval;
pub mod models;
pub mod predict;
mod predictor;
pub mod rollout;
pub mod train;

pub use config::constraint_config;
pub(crate) use error::file_error;
pub use error::LearnError;
pub use predictor::{
    method_name, Boundary, Constrained, Inertial, Predictor, Projected, SolveStats, Step,
};
pub use rivulet_energy::{DensityKernel, JacobiGradient, Method, SolverConfig};
pub use rollout::{rollout, Frame, Rollout, RolloutSummary, Stop};
