//! The reference solver: divergence-free SPH (DFSPH, Bender & Koschier 2015/2017).
//!
//! This crate owns the physics that produces rivulet's ground truth and training data,
//! following SPlisHSPlasH's `TimeStepDFSPH`, the solver behind the Liquid3D data set:
//!
//! - [`kernel`]: the cubic spline kernel with support 4r and its gradient;
//! - [`Dfsph`]: one adaptive (CFL) time step of neighbour search, density and DFSPH
//!   factor, divergence solve, non-pressure forces, density solve and integration;
//! - [`viscosity`]: the Weiler et al. 2018 viscosity operator, implicit (conjugate
//!   gradients) or explicit;
//! - boundaries as Akinci et al. 2012 boundary particles.
//!
//! Positions and velocities are `f32` (the solver's sums have 30–60 terms and its
//! tolerances are ≥ 1e-4, far above f32's 1e-7); reductions that feed the error
//! criteria accumulate in `f64`.

pub mod driver;
pub mod kernel;
mod solver;
pub mod viscosity;

pub use driver::{run_frames, run_frames_from, RunError, RunFailure, RunStats};
pub use solver::{
    boundary_volumes, Dfsph, FluidInit, PhaseTimes, SolverError, SolverSettings, SolverState,
    StepStats, ViscosityMethod, MAX_STEP_RETRIES,
};
