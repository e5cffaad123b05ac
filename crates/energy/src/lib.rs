//! The energy-based constrained solver of the paper's §3.2–3.3 (Algorithm 2): the physics
//! that holds a learned prediction to incompressibility and to the boundary.
//!
//! This crate owns the numerics, not the network:
//!
//! - [`DensityConstraint`]: the PBD density constraint C_i = ρ_i/ρ0 − 1 (eq. 5) with the
//!   SPH estimator ρ_i = Σ_j W(p_i − p_j, h) (eq. 6, support h = 4r), Akinci boundary
//!   particles included, unilateral (max(C_i, 0)) for free surfaces by default. Two
//!   estimators ([`DensityKernel`]):
//!   - the cubic spline with the reference solver's particle volume (2r)³ and its unscaled
//!     Akinci volumes (the default): the density DFSPH holds at rest in the training data
//!     and that the evaluation's density error measures, so the ground truth satisfies the
//!     constraint and the solve moves only what the data would call compressed;
//!   - poly6, as Position Based Fluids (Macklin & Müller 2013) and the paper's eq. 6: ρ0
//!     calibrated so that a particle inside a lattice of spacing 2r is exactly at rest (see
//!     [`rest_lattice_sum`]), and the Akinci volumes scaled so that fluid 2r in front of a
//!     flat wall is too ([`BoundarySet::rest_scale`]). The reference solver keeps its first
//!     layer further from the walls than that, so near walls poly6 and the data disagree.
//! - A boundary non-penetration constraint: each fluid particle keeps a distance d_min
//!   (default r) in front of the tangent plane of every boundary particle b near its path,
//!   φ_ib = max(0, d_min − n_b·(p_i − b)) with n_b the inward normal.
//! - The scalar energy c(Y) = w_ρ·Σ_i C_i² + w_b·Σ φ_ib² ≥ 0 at p = x + Y, and the learned
//!   metric Σ_i a_i‖Y_i − Ŷ_i‖² as a separate term ([`EnergyTerms`]), with exact
//!   gradients ∇_Y of each ([`Solver::gradient`]), checked against finite differences.
//! - [`Solver::solve_dynamics`]: Algorithm 2, either its global step
//!   λ = −c/(Σ‖g‖² + ε), Y ← Y + λ·g ([`Method::Global`]; the printed line 8 has the
//!   wrong sign) or the per-constraint PBD Jacobi form of eq. 7–9 ([`Method::Jacobi`]).
//!   The learned term acts as the metric: steps are weighted by inverse masses
//!   w_i = 1/a_i, so the solve is the projection of Ŷ onto the constraints in the
//!   a-weighted norm rather than a sum that cannot reach zero.
//!   [`Solver::solve_dynamics_from`] starts from neighbour lists an earlier stage searched
//!   ([`SearchedLists`]: the network's, at x*) instead of searching again.
//! - [`update`]: UPDATE (eq. 10), x' = x + Y, v' = Y/dt.
//! - [`Solver::linearize`]: the active constraints at a solve's end state as matrix-free
//!   J·v and Jᵀ·λ, and the solve's vector-Jacobian product by implicit differentiation
//!   ([`Linearization::vjp`]), for training with the loss taken after the solve; with
//!   confidences, in their metric and with ∂L/∂a as well
//!   ([`Linearization::vjp_with_confidence`]).
//!
//! All knobs are in [`SolverConfig`] (validated, serde). Positions are f32, as the learned
//! parts; energies are summed in f64 in index order, so results do not depend on the number
//! of rayon threads. Measure with `cargo run --release -p rivulet-energy --example solve_bench`.

mod config;
mod constraint;
mod error;
pub mod kernel;
mod linear;
mod solve;

pub use config::{DensityKernel, JacobiGradient, Method, SolverConfig};
pub use constraint::{rest_lattice_sum, BoundarySet, DensityConstraint, SearchedLists};
pub use error::EnergyError;
pub use linear::{CgStats, Linearization};
pub use solve::{update, EnergyGradients, EnergyTerms, Solution, Solver};

#[cfg(test)]
mod tests;
