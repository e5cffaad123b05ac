//! The dense exact solver: the reference the sparse auction is tested against.

use crate::kdtree::dist2;
use crate::{check_inputs, to_f64, Assignment, AssignmentStats, MatchError};

/// Minimum-cost perfect assignment by the O(n³) shortest-augmenting-path Hungarian
/// method (Kuhn–Munkres with Jonker–Volgenant potentials), in f64, with costs computed
/// on the fly (O(n) memory). Exact up to f64 rounding; `gap_bound` is 0. Meant as the
/// reference for small clouds (2,000 points take about a second); use
/// [`crate::optimal_assignment`] for anything larger.
pub fn dense_assignment(from: &[[f32; 3]], to: &[[f32; 3]]) -> Result<Assignment, MatchError> {
    check_inputs(from, to)?;
    let (a, b) = (to_f64(from), to_f64(to));
    let n = a.len();
    let c = |i: usize, j: usize| dist2(&a[i], &b[j]);
    // 1-based as in the textbook formulation; index 0 is the virtual start column.
    let mut u = vec![0.0f64; n + 1];
    let mut v = vec![0.0f64; n + 1];
    let mut row_of = vec![0usize; n + 1];
    let mut way = vec![0usize; n + 1];
    let mut minv = vec![0.0f64; n + 1];
    let mut used = vec![false; n + 1];
    for i in 1..=n {
        row_of[0] = i;
        let mut j0 = 0usize;
        minv.fill(f64::INFINITY);
        used.fill(false);
        loop {
            used[j0] = true;
            let i0 = row_of[j0];
            let mut delta = f64::INFINITY;
            let mut j1 = 0usize;
            for j in 1..=n {
                if !used[j] {
                    let cur = c(i0 - 1, j - 1) - u[i0] - v[j];
                    if cur < minv[j] {
                        minv[j] = cur;
                        way[j] = j0;
                    }
                    if minv[j] < delta {
                        delta = minv[j];
                        j1 = j;
                    }
                }
            }
            for j in 0..=n {
                if used[j] {
                    u[row_of[j]] += delta;
                    v[j] -= delta;
                } else {
                    minv[j] -= delta;
                }
            }
            j0 = j1;
            if row_of[j0] == 0 {
                break;
            }
        }
        loop {
            let j1 = way[j0];
            row_of[j0] = row_of[j1];
            j0 = j1;
            if j0 == 0 {
                break;
            }
        }
    }
    let mut target_of = vec![0usize; n];
    for j in 1..=n {
        target_of[row_of[j] - 1] = j - 1;
    }
    let cost = crate::assignment_cost(&a, &b, &target_of);
    Ok(Assignment {
        target_of,
        cost,
        gap_bound: 0.0,
        lower_bound: cost,
        stats: AssignmentStats::default(),
    })
}
