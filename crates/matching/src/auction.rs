//! The forward auction of Bertsekas (1988) on a sparse candidate graph, minimisation form.
//!
//! Hand-written: no maintained Rust crate solves sparse assignment (pathfinding's
//! `kuhn_munkres` and the `lapjv` crates are dense, O(n²) memory), and the auction is
//! the sparse method whose ε-complementary slackness gives the certificate directly.
//!
//! Row i bids for the column j that minimises c_ij + p_j and raises p_j until its value
//! is ε above the row's second-best option. After every bid each assigned row holds a
//! column within ε of its best candidate (ε-complementary slackness), so on the
//! candidate graph the assignment is within n·ε of optimal.

use crate::MatchError;

/// Marks "no row" / "no column".
pub const NONE: u32 = u32::MAX;

/// Candidate edges in compressed sparse row form, with their costs.
#[derive(Clone, Debug, Default)]
pub struct Graph {
    pub off: Vec<usize>,
    pub col: Vec<u32>,
    pub cost: Vec<f64>,
}

impl Graph {
    pub fn row(&self, i: usize) -> std::ops::Range<usize> {
        self.off[i]..self.off[i + 1]
    }

    pub fn edges(&self) -> usize {
        self.col.len()
    }

    /// The best value min_j (c_ij + p_j) over row i's candidates, its column and cost, and
    /// the second-best value (infinite for a row with one candidate).
    #[inline]
    pub fn best_two(&self, i: usize, prices: &[f64]) -> (f64, u32, f64, f64) {
        let (mut w1, mut w2, mut j1, mut c1) = (f64::INFINITY, f64::INFINITY, NONE, 0.0);
        for e in self.row(i) {
            let (j, c) = (self.col[e], self.cost[e]);
            let w = c + prices[j as usize];
            if w < w1 {
                w2 = w1;
                w1 = w;
                j1 = j;
                c1 = c;
            } else if w < w2 {
                w2 = w;
            }
        }
        (w1, j1, c1, w2)
    }
}

/// The auction's state: prices, and the assignment in both directions.
pub struct Auction {
    pub prices: Vec<f64>,
    /// Column of each row, or NONE.
    pub target: Vec<u32>,
    /// Row of each column, or NONE.
    pub owner: Vec<u32>,
    pub bids: u64,
}

impl Auction {
    pub fn new(prices: Vec<f64>) -> Self {
        let n = prices.len();
        Self {
            prices,
            target: vec![NONE; n],
            owner: vec![NONE; n],
            bids: 0,
        }
    }

    pub fn unassign(&mut self, i: usize) {
        let j = self.target[i];
        if j != NONE {
            self.owner[j as usize] = NONE;
            self.target[i] = NONE;
        }
    }

    /// Unassigns every row that violates ε-complementary slackness for the new `eps`
    /// (the warm start of the next scaling phase) and returns them.
    pub fn rows_violating(&mut self, g: &Graph, eps: f64) -> Vec<u32> {
        let mut free = Vec::new();
        for i in 0..self.target.len() {
            let j = self.target[i];
            let keep = j != NONE && {
                let (w1, _, _, _) = g.best_two(i, &self.prices);
                let c = g
                    .row(i)
                    .find(|&e| g.col[e] == j)
                    .map_or(f64::INFINITY, |e| g.cost[e]);
                c + self.prices[j as usize] <= w1 + eps
            };
            if !keep {
                self.unassign(i);
                free.push(i as u32);
            }
        }
        free
    }

    /// Runs bids until every row in `free` (and every row they displace) is assigned.
    /// Every row must have a candidate, and the graph must have a perfect matching (the
    /// caller guarantees one); `max_bids` guards against a stall anyway.
    pub fn run(
        &mut self,
        g: &Graph,
        eps: f64,
        free: Vec<u32>,
        max_bids: u64,
    ) -> Result<(), MatchError> {
        // Rows are served first in, first out, in index order.
        let mut queue: std::collections::VecDeque<u32> = free.into();
        let start = self.bids;
        while let Some(i) = queue.pop_front() {
            let i = i as usize;
            let (w1, j1, c1, w2) = g.best_two(i, &self.prices);
            if j1 == NONE {
                return Err(MatchError::Internal(format!("row {i} has no candidate")));
            }
            let p = &mut self.prices[j1 as usize];
            // Raise the price so that j1 is worth ε more than the second-best option to
            // row i; a lone candidate is raised by ε. In f64 a raise below one ulp is
            // taken as the next representable price, so that every bid makes progress.
            let raised = if w2.is_finite() {
                w2 - c1 + eps
            } else {
                w1 - c1 + eps
            };
            *p = if raised > *p { raised } else { p.next_up() };
            let old = self.owner[j1 as usize];
            self.owner[j1 as usize] = i as u32;
            self.target[i] = j1;
            if old != NONE {
                self.target[old as usize] = NONE;
                queue.push_back(old);
            }
            self.bids += 1;
            if self.bids - start > max_bids {
                return Err(MatchError::Stalled { bids: max_bids });
            }
        }
        Ok(())
    }
}
