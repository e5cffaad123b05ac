//! A static kd-tree whose points carry an additive weight, answering "the k points that
//! minimise ‖q − b_j‖² + w_j" by branch and bound.
//!
//! With all weights zero this is a plain k-nearest-neighbour search (the candidate graph
//! and the `nearest` velocity method). With the auction's prices as weights it finds
//! min_j (c_ij + p_j) over *all* points, which is what the optimality certificate needs
//! (a power-diagram query). kiddo 6 answers only the unweighted query, so the one tree
//! here serves both.

/// Points per leaf.
const LEAF: usize = 8;

#[derive(Clone, Debug)]
struct Node {
    lo: [f64; 3],
    hi: [f64; 3],
    start: u32,
    end: u32,
    /// Index of the left child (the right one follows its subtree); 0 for a leaf.
    left: u32,
    right: u32,
    /// The smallest weight in the subtree.
    wmin: f64,
}

/// A kd-tree over a fixed point set. Weights start at zero.
#[derive(Clone, Debug)]
pub struct KdTree {
    /// Points in tree order.
    pts: Vec<[f64; 3]>,
    /// `idx[k]`: the input index of tree point k.
    idx: Vec<u32>,
    /// Weights in tree order.
    w: Vec<f64>,
    nodes: Vec<Node>,
}

/// Squared distance from `q` to the box `[lo, hi]`.
fn box_dist2(q: &[f64; 3], lo: &[f64; 3], hi: &[f64; 3]) -> f64 {
    let mut d = 0.0;
    for a in 0..3 {
        let e = (lo[a] - q[a]).max(q[a] - hi[a]).max(0.0);
        d += e * e;
    }
    d
}

/// ‖a − b‖² in f64. For inputs that are f32 values this is exact up to the final two
/// additions (differences and squares of f32s are exact in f64).
#[inline]
pub fn dist2(a: &[f64; 3], b: &[f64; 3]) -> f64 {
    let (x, y, z) = (a[0] - b[0], a[1] - b[1], a[2] - b[2]);
    x * x + y * y + z * z
}

impl KdTree {
    pub fn new(points: &[[f64; 3]]) -> Self {
        let mut tree = Self {
            pts: points.to_vec(),
            idx: (0..points.len() as u32).collect(),
            w: vec![0.0; points.len()],
            nodes: Vec::with_capacity(2 * points.len() / LEAF + 1),
        };
        if !points.is_empty() {
            tree.build(0, points.len());
        }
        tree
    }

    /// Builds the subtree over tree points `s..e` and returns its node index.
    fn build(&mut self, s: usize, e: usize) -> u32 {
        let (mut lo, mut hi) = ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3]);
        for p in &self.pts[s..e] {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        let id = self.nodes.len() as u32;
        self.nodes.push(Node {
            lo,
            hi,
            start: s as u32,
            end: e as u32,
            left: 0,
            right: 0,
            wmin: 0.0,
        });
        if e - s > LEAF {
            let axis = (0..3)
                .max_by(|&a, &b| (hi[a] - lo[a]).total_cmp(&(hi[b] - lo[b])))
                .unwrap_or(0);
            let mid = (s + e) / 2;
            // Sort points and their indices together by the split axis.
            let mut pairs: Vec<([f64; 3], u32)> = self.pts[s..e]
                .iter()
                .copied()
                .zip(self.idx[s..e].iter().copied())
                .collect();
            pairs.select_nth_unstable_by(mid - s, |x, y| x.0[axis].total_cmp(&y.0[axis]));
            for (k, (p, i)) in pairs.into_iter().enumerate() {
                self.pts[s + k] = p;
                self.idx[s + k] = i;
            }
            let left = self.build(s, mid);
            let right = self.build(mid, e);
            self.nodes[id as usize].left = left;
            self.nodes[id as usize].right = right;
        }
        id
    }

    pub fn is_empty(&self) -> bool {
        self.pts.is_empty()
    }

    /// Sets the weight of every point (`weights[j]` for input point j) and the subtree
    /// minima.
    pub fn set_weights(&mut self, weights: &[f64]) {
        for (k, &i) in self.idx.iter().enumerate() {
            self.w[k] = weights[i as usize];
        }
        // Children come after their parent, so a reverse sweep sees children first.
        for n in (0..self.nodes.len()).rev() {
            let node = &self.nodes[n];
            let wmin = if node.left == 0 {
                self.w[node.start as usize..node.end as usize]
                    .iter()
                    .fold(f64::INFINITY, |m, &x| m.min(x))
            } else {
                self.nodes[node.left as usize]
                    .wmin
                    .min(self.nodes[node.right as usize].wmin)
            };
            self.nodes[n].wmin = wmin;
        }
    }

    /// The `k` input points with the smallest ‖q − b_j‖² + w_j, best first, as
    /// (value, input index), into `out` (cleared first). Ties are broken by tree order.
    pub fn k_best(&self, q: &[f64; 3], k: usize, out: &mut Vec<(f64, u32)>) {
        out.clear();
        if self.is_empty() || k == 0 {
            return;
        }
        let mut stack: Vec<(f64, u32)> = Vec::with_capacity(64);
        let bound = |n: &Node| box_dist2(q, &n.lo, &n.hi) + n.wmin;
        stack.push((bound(&self.nodes[0]), 0));
        while let Some((b, n)) = stack.pop() {
            let worst = if out.len() == k {
                out[k - 1].0
            } else {
                f64::INFINITY
            };
            if b >= worst {
                continue;
            }
            let node = &self.nodes[n as usize];
            if node.left == 0 {
                for t in node.start as usize..node.end as usize {
                    let v = dist2(q, &self.pts[t]) + self.w[t];
                    if out.len() < k || v < out[out.len() - 1].0 {
                        if out.len() == k {
                            out.pop();
                        }
                        let at = out.partition_point(|e| e.0 <= v);
                        out.insert(at, (v, self.idx[t]));
                    }
                }
            } else {
                let (l, r) = (node.left, node.right);
                let (bl, br) = (
                    bound(&self.nodes[l as usize]),
                    bound(&self.nodes[r as usize]),
                );
                // Push the farther child first so that the nearer one is searched first.
                if bl <= br {
                    stack.push((br, r));
                    stack.push((bl, l));
                } else {
                    stack.push((bl, l));
                    stack.push((br, r));
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lcg_points(n: usize, seed: u64) -> Vec<[f64; 3]> {
        let mut s = seed;
        let mut next = || {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            (s >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..n).map(|_| [next(), next(), next()]).collect()
    }

    #[test]
    fn weighted_k_best_matches_brute_force() {
        let pts = lcg_points(500, 1);
        let weights: Vec<f64> = lcg_points(500, 2).iter().map(|p| p[0] * 0.3).collect();
        let mut tree = KdTree::new(&pts);
        for weighted in [false, true] {
            let w: Vec<f64> = if weighted {
                weights.clone()
            } else {
                vec![0.0; 500]
            };
            tree.set_weights(&w);
            let mut out = Vec::new();
            for q in lcg_points(50, 3) {
                tree.k_best(&q, 5, &mut out);
                let mut all: Vec<(f64, u32)> = pts
                    .iter()
                    .enumerate()
                    .map(|(j, p)| (dist2(&q, p) + w[j], j as u32))
                    .collect();
                all.sort_by(|a, b| a.0.total_cmp(&b.0));
                let got: Vec<f64> = out.iter().map(|e| e.0).collect();
                let want: Vec<f64> = all[..5].iter().map(|e| e.0).collect();
                assert_eq!(got, want);
            }
        }
    }
}
