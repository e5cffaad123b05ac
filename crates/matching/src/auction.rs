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
    /// Rows assigned by shortest augmenting paths.
    pub augmented: u64,
}

impl Auction {
    pub fn new(prices: Vec<f64>) -> Self {
        let n = prices.len();
        Self {
            prices,
            target: vec![NONE; n],
            owner: vec![NONE; n],
            bids: 0,
            augmented: 0,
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
        use rayon::prelude::*;
        let (target, prices) = (&self.target, &self.prices);
        // One pass per row (in parallel): its best value and the value of its own column.
        let free: Vec<u32> = (0..target.len() as u32)
            .into_par_iter()
            .filter(|&i| {
                let j = target[i as usize];
                let (mut best, mut own) = (f64::INFINITY, f64::INFINITY);
                for e in g.row(i as usize) {
                    let w = g.cost[e] + prices[g.col[e] as usize];
                    best = best.min(w);
                    if g.col[e] == j {
                        own = w;
                    }
                }
                j == NONE || own > best + eps
            })
            .collect();
        for &i in &free {
            self.unassign(i as usize);
        }
        free
    }

    /// Runs bids until every row in `free` (and every row they displace) is assigned.
    /// Every row must have a candidate, and the graph must have a perfect matching (the
    /// caller guarantees one).
    ///
    /// The forward auction alone can need a number of bids proportional to (price
    /// change)/ε: a free row that has to travel a long alternating path, with ties (equal
    /// costs on a lattice) making every raise exactly ε, starts a price war. So after
    /// `bid_budget` bids the rows still free are assigned by shortest augmenting paths
    /// instead (see [`Self::augment`]), which costs one Dijkstra search per row whatever
    /// the price change (the auction/augmentation hybrid of Bertsekas, "Network
    /// Optimization", §7.3, and of Jonker & Volgenant 1987).
    pub fn run(
        &mut self,
        g: &Graph,
        eps: f64,
        free: Vec<u32>,
        bid_budget: u64,
        sap: &mut Sap,
    ) -> Result<(), MatchError> {
        // Rows are served first in, first out, in index order.
        let mut queue: std::collections::VecDeque<u32> = free.into();
        let start = self.bids;
        while let Some(i) = queue.pop_front() {
            if self.bids - start >= bid_budget {
                // Each queued row is free exactly once; finish them in queue order.
                queue.push_front(i);
                for i in queue {
                    self.augment(g, i as usize, sap)?;
                }
                return Ok(());
            }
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
        }
        Ok(())
    }

    /// Assigns the free row `root` along a shortest augmenting path (Dijkstra over the
    /// candidate graph), keeping ε-complementary slackness.
    ///
    /// Row duals are implicit: u_i = c_iσ(i) + p_σ(i) for an assigned row (its edge is
    /// tight), min_j (c_ij + p_j) for the root. ε-CS says every reduced cost
    /// c_ij + p_j − u_i is ≥ −ε; the search uses max(0, ·) of it, i.e. it solves exactly
    /// the problem whose costs are raised by at most ε where they are below the duals.
    /// The price update p_j += D − d_j on the scanned columns (d_j their distances, D the
    /// distance of the free column reached) keeps reduced costs ≥ min(their old value, 0)
    /// and makes the path tight, so after augmenting every assigned row still holds a
    /// column within ε of its best: the invariant the auction and the certificate rely on.
    pub fn augment(&mut self, g: &Graph, root: usize, sap: &mut Sap) -> Result<(), MatchError> {
        use std::cmp::Reverse;
        sap.prepare(self.prices.len());
        let mut heap = std::mem::take(&mut sap.heap);
        heap.clear();
        let relax = |sap: &mut Sap,
                     heap: &mut std::collections::BinaryHeap<Reverse<(u64, u32)>>,
                     prices: &[f64],
                     target: &[u32],
                     i: usize,
                     d: f64| {
            let own = target[i];
            let u = if own == NONE {
                g.row(i)
                    .map(|e| g.cost[e] + prices[g.col[e] as usize])
                    .fold(f64::INFINITY, f64::min)
            } else {
                g.row(i)
                    .find(|&e| g.col[e] == own)
                    .map(|e| g.cost[e] + prices[own as usize])
                    .expect("an assigned row's column is a candidate")
            };
            for e in g.row(i) {
                let j = g.col[e] as usize;
                if sap.done[j] {
                    continue;
                }
                let nd = d + (g.cost[e] + prices[j] - u).max(0.0);
                if nd < sap.dist[j] {
                    if sap.dist[j] == f64::INFINITY {
                        sap.touched.push(j as u32);
                    }
                    sap.dist[j] = nd;
                    sap.pred[j] = i as u32;
                    // Distances are ≥ 0, so their bits order like the values.
                    heap.push(Reverse((nd.to_bits(), j as u32)));
                }
            }
        };
        relax(sap, &mut heap, &self.prices, &self.target, root, 0.0);
        let (sink, reach) = loop {
            let Some(Reverse((bits, j))) = heap.pop() else {
                sap.heap = heap;
                return Err(MatchError::Internal(format!(
                    "row {root} has no augmenting path (the candidate graph lost its perfect matching)"
                )));
            };
            let (j, d) = (j as usize, f64::from_bits(bits));
            if sap.done[j] || d > sap.dist[j] {
                continue;
            }
            sap.done[j] = true;
            sap.scanned.push(j as u32);
            let owner = self.owner[j];
            if owner == NONE {
                break (j, d);
            }
            relax(
                sap,
                &mut heap,
                &self.prices,
                &self.target,
                owner as usize,
                d,
            );
        };
        sap.heap = heap;
        for &j in &sap.scanned {
            let j = j as usize;
            self.prices[j] += reach - sap.dist[j];
        }
        // Augment: every row on the path takes the column that led to it.
        let mut j = sink;
        loop {
            let i = sap.pred[j] as usize;
            let prev = self.target[i];
            self.target[i] = j as u32;
            self.owner[j] = i as u32;
            if i == root {
                break;
            }
            j = prev as usize;
        }
        self.augmented += 1;
        Ok(())
    }
}

/// Scratch space of [`Auction::augment`], reset in time proportional to what a search
/// touched.
#[derive(Default)]
pub struct Sap {
    dist: Vec<f64>,
    pred: Vec<u32>,
    done: Vec<bool>,
    touched: Vec<u32>,
    scanned: Vec<u32>,
    heap: std::collections::BinaryHeap<std::cmp::Reverse<(u64, u32)>>,
}

impl Sap {
    fn prepare(&mut self, n: usize) {
        if self.dist.len() != n {
            self.dist = vec![f64::INFINITY; n];
            self.pred = vec![NONE; n];
            self.done = vec![false; n];
        }
        for &j in &self.touched {
            self.dist[j as usize] = f64::INFINITY;
            self.done[j as usize] = false;
        }
        self.touched.clear();
        self.scanned.clear();
    }
}
