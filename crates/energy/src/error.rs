//! Errors of the energy solver.

/// Why a solve (or its set-up) was refused.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum EnergyError {
    /// A [`SolverConfig`](crate::SolverConfig) field is out of range.
    #[error("solver config: `{field}` = {value} is out of range ({expected})")]
    Config {
        field: &'static str,
        value: String,
        expected: String,
    },
    /// An input array holds NaN or infinity.
    #[error("{what}[{index}] is not finite: {value}")]
    NonFinite {
        what: &'static str,
        index: usize,
        value: String,
    },
    /// Two input arrays that must match in length do not.
    #[error("{what} has {got} entries, expected {expected} (one per {per})")]
    Length {
        what: &'static str,
        got: usize,
        expected: usize,
        per: &'static str,
    },
    /// Neighbour lists handed to the solve are not well-formed.
    #[error("{what}: {problem}")]
    Lists { what: &'static str, problem: String },
    /// A confidence a_i is negative (the metric Σ a_i‖Y_i − Ŷ_i‖² needs a_i ≥ 0).
    #[error("confidence[{index}] = {value} is negative")]
    NegativeConfidence { index: usize, value: f32 },
    /// A boundary normal is not a unit vector.
    #[error("boundary normal[{index}] has length {length}, expected 1")]
    BadNormal { index: usize, length: f32 },
    /// The time step of UPDATE (eq. 10) is not positive and finite.
    #[error("time step dt = {0} must be positive and finite")]
    TimeStep(f32),
    /// A solve produced a non-finite value (only on inputs so large that f32 overflows).
    #[error("the solve produced a non-finite {0}; inputs are too large for f32")]
    Overflow(&'static str),
}
