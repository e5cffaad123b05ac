//! Optimal matching between point clouds, and velocities from frame pairs (§3.1, Table 2).
//!
//! This crate owns:
//! - [`optimal_assignment`]: the one-to-one assignment between two equal-size clouds that
//!   minimises the sum of squared distances, with a certificate of optimality
//!   ([`Assignment::gap_bound`]). It is the paper's "Hungarian" matching made to scale, and
//!   the exact EMD (the assignment cost) of the reconstruction metrics;
//! - [`dense_assignment`]: the O(n³) exact Hungarian method, the reference for tests;
//! - [`velocity`]: velocity inference from two consecutive frames by nearest-neighbour
//!   matching (the paper's failing baseline), the optimal assignment, its mean (free
//!   fall) and a neighbourhood-smoothed field.
//!
//! # How the assignment works
//! 1. Candidates: each point's `k` nearest points of the other cloud after removing the
//!    mean displacement, plus one Morton-order pairing edge per row, which makes the
//!    candidate graph always contain a perfect matching (so every free row has an
//!    augmenting path).
//! 2. An ε-scaling forward auction (Bertsekas) on the candidates, in f64, started from
//!    the prices −2t·b_j of the mean displacement t (a translation changes the costs
//!    only by row and column constants, so it leaves the optimal assignment unchanged).
//!    A phase whose bids exceed a budget (a price war: ties, or rows that must move far
//!    through the candidate graph, make the forward auction's bid count grow like the
//!    price change over ε) assigns its remaining free rows by shortest augmenting paths
//!    (Dijkstra with the auction's prices as potentials), which keeps ε-complementary
//!    slackness, so every phase ends after a bounded amount of work.
//! 3. The certificate: with the final prices p, any u_i ≤ min_j (c_ij + p_j) over *all*
//!    j gives a feasible dual (u, −p), so optimum ≥ Σu − Σp and `gap_bound` =
//!    Σ_i (c_iσ(i) + p_σ(i) − u_i) plus the f64 rounding allowance. A kd-tree
//!    power-distance query over all of the second cloud (not only the candidates) either
//!    finds columns that beat the assigned one by more than ε or proves there are none
//!    (then u_i = c_iσ(i) + p_σ(i) − ε). Missing columns are added as candidates and the
//!    auction resumes (column generation), so the gap bound ends at about n·ε ≤ rel_tol ·
//!    cost.
//!
//! The solve works in the Morton order of both clouds, is deterministic for any thread
//! count, and uses O(n·k) memory.

mod auction;
mod dense;
mod kdtree;
mod sparse;
pub mod velocity;

use auction::NONE;
pub use dense::dense_assignment;
use kdtree::dist2;
pub use sparse::optimal_assignment;

/// Why an assignment could not be computed. Each message names the problem.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum MatchError {
    #[error("the {which} cloud is empty")]
    Empty { which: &'static str },
    #[error("the clouds differ in size ({from} points to {to}); a one-to-one assignment needs equal sizes")]
    SizeMismatch { from: usize, to: usize },
    #[error("point {index} of the {which} cloud has a non-finite coordinate ({value:?})")]
    NotFinite {
        which: &'static str,
        index: usize,
        value: [f32; 3],
    },
    #[error("too many points ({0}; at most 2^32 − 2)")]
    TooMany(usize),
    #[error("invalid option: {0}")]
    InvalidOption(String),
    /// Not returned since phases finish by augmenting paths; kept for API stability.
    #[error("the auction stalled after {bids} bids")]
    Stalled { bids: u64 },
    #[error("internal error: {0}")]
    Internal(String),
}

/// Options of [`optimal_assignment`].
#[derive(Clone, Debug)]
pub struct AssignmentOptions {
    /// Nearest neighbours per point in the initial candidate graph.
    pub k: usize,
    /// The target of `gap_bound / cost`; ε is lowered until n·ε meets it (or f64 prices
    /// cannot resolve a smaller ε, which the reported bound then shows).
    pub rel_tol: f64,
    /// ε is divided by this factor between scaling phases.
    pub scaling: f64,
    /// Certificate rounds at the final ε (each adds the missing candidate edges it finds)
    /// at most; the bound reported after the last one is valid either way.
    pub max_rounds: usize,
}

impl Default for AssignmentOptions {
    fn default() -> Self {
        Self {
            k: 32,
            rel_tol: 1e-10,
            scaling: 8.0,
            max_rounds: 30,
        }
    }
}

impl AssignmentOptions {
    fn validate(&self) -> Result<(), MatchError> {
        if self.k < 1 {
            return Err(MatchError::InvalidOption("k must be at least 1".into()));
        }
        if !(self.rel_tol.is_finite() && self.rel_tol >= 0.0) {
            return Err(MatchError::InvalidOption(format!(
                "rel_tol must be finite and ≥ 0, got {}",
                self.rel_tol
            )));
        }
        if !(self.scaling.is_finite() && self.scaling > 1.0) {
            return Err(MatchError::InvalidOption(format!(
                "scaling must be > 1, got {}",
                self.scaling
            )));
        }
        Ok(())
    }
}

/// Counters of a solve.
#[derive(Clone, Debug, Default)]
pub struct AssignmentStats {
    /// Candidate edges at the end (initial kNN and pairing edges plus added ones).
    pub candidate_edges: usize,
    /// Edges added because the certificate found a better column outside the candidates.
    pub added_edges: usize,
    /// ε-scaling phases.
    pub phases: usize,
    /// Certificate rounds.
    pub rounds: usize,
    pub bids: u64,
    /// Rows assigned by shortest augmenting paths.
    pub augmented: u64,
    /// The final ε.
    pub epsilon: f64,
}

/// A one-to-one assignment `from[i] ↦ to[target_of[i]]` with its certificate.
#[derive(Clone, Debug)]
pub struct Assignment {
    pub target_of: Vec<usize>,
    /// Σ_i ‖from[i] − to[target_of[i]]‖², in f64.
    pub cost: f64,
    /// A certified upper bound on cost − optimum (from a feasible dual over all n² pairs,
    /// f64 rounding included).
    pub gap_bound: f64,
    /// cost − gap_bound: a certified lower bound on the optimum.
    pub lower_bound: f64,
    pub stats: AssignmentStats,
}

impl Assignment {
    /// The exact EMD as the mean distance convention: √(cost / n) is the root mean square
    /// matched distance; this returns the mean of the matched distances ‖a_i − b_σ(i)‖.
    pub fn mean_distance(&self, from: &[[f32; 3]], to: &[[f32; 3]]) -> f64 {
        let n = self.target_of.len().max(1) as f64;
        self.target_of
            .iter()
            .enumerate()
            .map(|(i, &j)| dist2(&f64s(from[i]), &f64s(to[j])).sqrt())
            .sum::<f64>()
            / n
    }
}

fn f64s(p: [f32; 3]) -> [f64; 3] {
    [p[0] as f64, p[1] as f64, p[2] as f64]
}

pub(crate) fn to_f64(p: &[[f32; 3]]) -> Vec<[f64; 3]> {
    p.iter().map(|&q| f64s(q)).collect()
}

/// Checks that a cloud is non-empty and finite.
pub fn check_cloud(p: &[[f32; 3]], which: &'static str) -> Result<(), MatchError> {
    if p.is_empty() {
        return Err(MatchError::Empty { which });
    }
    if p.len() >= NONE as usize {
        return Err(MatchError::TooMany(p.len()));
    }
    if let Some(index) = p.iter().position(|q| q.iter().any(|c| !c.is_finite())) {
        return Err(MatchError::NotFinite {
            which,
            index,
            value: p[index],
        });
    }
    Ok(())
}

pub(crate) fn check_inputs(from: &[[f32; 3]], to: &[[f32; 3]]) -> Result<(), MatchError> {
    check_cloud(from, "from")?;
    check_cloud(to, "to")?;
    if from.len() != to.len() {
        return Err(MatchError::SizeMismatch {
            from: from.len(),
            to: to.len(),
        });
    }
    Ok(())
}

/// Neumaier's compensated sum.
pub(crate) fn sum_f64(values: impl IntoIterator<Item = f64>) -> f64 {
    let (mut s, mut comp) = (0.0f64, 0.0f64);
    for x in values {
        let t = s + x;
        comp += if s.abs() >= x.abs() {
            (s - t) + x
        } else {
            (x - t) + s
        };
        s = t;
    }
    s + comp
}

pub(crate) fn assignment_cost(a: &[[f64; 3]], b: &[[f64; 3]], target_of: &[usize]) -> f64 {
    sum_f64(
        target_of
            .iter()
            .enumerate()
            .map(|(i, &j)| dist2(&a[i], &b[j])),
    )
}

#[cfg(test)]
mod tests;
