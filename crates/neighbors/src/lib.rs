//! Fixed-radius neighbour search.
//!
//! This crate owns the cell-list search that the SPH solver and the continuous
//! convolutions use: points are bucketed into cubic cells of side `radius` and sorted by
//! cell in row-major order, so that the 27 cells around a query are 9 contiguous runs
//! of memory; callers that re-sort their particles into this order ([`CellList::order`])
//! get neighbours that are close in memory too (as CompactNSearch's z-sort does in
//! SPlisHSPlasH). Queries run in parallel with rayon and produce compressed (CSR)
//! neighbour lists.
//!
//! Hand-written because the tree-based kNN crates (kiddo) answer one query at a time
//! and are several times slower than a cell list for the dense, uniform, fixed-radius
//! queries of SPH, where every particle has 30–60 neighbours.

use glam::{Vec3, Vec3A};
use rayon::prelude::*;
use rustc_hash::FxHashMap;

/// Bits per axis in a cell key; cells span ±2^20 cells around the origin.
const AXIS_BITS: u32 = 21;
const AXIS_OFFSET: i64 = 1 << (AXIS_BITS - 1);
/// Queries handled per rayon task.
const CHUNK: usize = 512;

/// Cell coordinates of a point. Points outside the representable range are clamped to
/// the outermost cells, which keeps the search correct (only slower) for stray points.
fn cell_of(p: Vec3, inv_cell: f32) -> [i64; 3] {
    let c = |x: f32| {
        let v = (x * inv_cell).floor();
        (v as i64).clamp(-AXIS_OFFSET + 1, AXIS_OFFSET - 2)
    };
    [c(p.x), c(p.y), c(p.z)]
}

/// The row-major key of a cell (z, then y, then x): cells next to each other along x
/// have consecutive keys, so the three cells x−1, x, x+1 of a row are one contiguous run
/// of the sorted points and a query scans 9 runs instead of 27 cells.
fn row_key(c: [i64; 3]) -> u64 {
    let u = |v: i64| (v + AXIS_OFFSET) as u64;
    (u(c[2]) << (2 * AXIS_BITS)) | (u(c[1]) << AXIS_BITS) | u(c[0])
}

/// Neighbour lists in compressed sparse row form: the neighbours of query `i` are
/// `indices[offsets[i]..offsets[i + 1]]`, as indices into the indexed point set.
#[derive(Clone, Debug, Default)]
pub struct NeighborLists {
    pub offsets: Vec<u32>,
    pub indices: Vec<u32>,
}

impl NeighborLists {
    /// The neighbours of query `i`.
    #[inline]
    pub fn of(&self, i: usize) -> &[u32] {
        &self.indices[self.offsets[i] as usize..self.offsets[i + 1] as usize]
    }

    /// The number of queries.
    pub fn len(&self) -> usize {
        self.offsets.len().saturating_sub(1)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The total number of (query, neighbour) pairs.
    pub fn pair_count(&self) -> usize {
        self.indices.len()
    }

    /// The mean number of neighbours per query.
    pub fn mean_count(&self) -> f64 {
        if self.is_empty() {
            0.0
        } else {
            self.pair_count() as f64 / self.len() as f64
        }
    }
}

/// A cell list over a fixed point set, for radius queries up to `radius`.
#[derive(Clone, Debug)]
pub struct CellList {
    radius: f32,
    inv_cell: f32,
    /// The points sorted by cell, as separate coordinate arrays (the distance test of
    /// [`scan_run`] is the hot loop).
    xs: Vec<f32>,
    ys: Vec<f32>,
    zs: Vec<f32>,
    /// Sorted point `k` is point `original[k]` of the input.
    original: Vec<u32>,
    /// Cell key to the range of sorted points it holds.
    cells: FxHashMap<u64, (u32, u32)>,
    /// The non-empty cells in sorted order: (cell coordinates, start, end).
    cell_runs: Vec<([i64; 3], u32, u32)>,
}

impl CellList {
    /// Builds the cell list of `points` for queries of radius at most `radius`.
    ///
    /// # Panics
    /// If `radius` is not positive and finite (a programming error: callers validate
    /// user-supplied radii first).
    pub fn new(points: &[Vec3], radius: f32) -> Self {
        assert!(
            radius.is_finite() && radius > 0.0,
            "search radius must be positive"
        );
        assert!(points.len() < u32::MAX as usize, "too many points");
        let inv_cell = 1.0 / radius;
        let keys: Vec<u64> = points
            .par_iter()
            .map(|&p| row_key(cell_of(p, inv_cell)))
            .collect();
        let mut original: Vec<u32> = (0..points.len() as u32).collect();
        original.par_sort_by_key(|&i| (keys[i as usize], i));

        let mut cells = FxHashMap::default();
        let mut cell_runs = Vec::new();
        let mut start = 0usize;
        while start < original.len() {
            let key = keys[original[start] as usize];
            let mut end = start + 1;
            while end < original.len() && keys[original[end] as usize] == key {
                end += 1;
            }
            cells.insert(key, (start as u32, end as u32));
            let cell = cell_of(points[original[start] as usize], inv_cell);
            cell_runs.push((cell, start as u32, end as u32));
            start = end;
        }
        let coord = |a: usize| original.iter().map(|&i| points[i as usize][a]).collect();
        let (xs, ys, zs) = (coord(0), coord(1), coord(2));
        Self {
            radius,
            inv_cell,
            xs,
            ys,
            zs,
            original,
            cells,
            cell_runs,
        }
    }

    /// `order()[k]` is the input index of the k-th point in cell order. Reordering
    /// particle arrays by it makes them match [`CellList::self_neighbors`].
    pub fn order(&self) -> &[u32] {
        &self.original
    }

    /// The neighbours within `radius` of every indexed point, itself excluded, with both
    /// queries and neighbours numbered in cell order (see [`CellList::order`]). Works cell
    /// by cell: the 9 runs around a cell are looked up once for all its points, and the
    /// points scanned are contiguous in memory, which makes this the fastest search for
    /// a set against itself.
    pub fn self_neighbors(&self, radius: f32) -> NeighborLists {
        assert!(radius <= self.radius * (1.0 + 1e-6));
        let r2 = radius * radius;
        const CELLS_PER_TASK: usize = 64;
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = self
            .cell_runs
            .par_chunks(CELLS_PER_TASK)
            .map(|cells| {
                let points: usize = cells.iter().map(|c| (c.2 - c.1) as usize).sum();
                let mut counts = Vec::with_capacity(points);
                let mut indices = Vec::with_capacity(points * 48);
                let mut ranges = Vec::with_capacity(9);
                for &(cell, start, end) in cells {
                    self.ranges_around(cell, &mut ranges);
                    for i in start as usize..end as usize {
                        let p = self.point(i);
                        let before = indices.len();
                        for &run in &ranges {
                            scan_run(self, run, p, r2, i as u32, &mut indices, |j| j as u32);
                        }
                        counts.push((indices.len() - before) as u32);
                    }
                }
                (counts, indices)
            })
            .collect();
        concat_lists(chunks, self.len())
    }

    /// The neighbours among this list's points of every point of `queries`, numbered in
    /// `queries`' cell order (neighbours as input indices of this list). Both lists must
    /// have the same cell size. Cell by cell, like [`CellList::self_neighbors`].
    pub fn neighbors_of_list(&self, queries: &CellList, radius: f32) -> NeighborLists {
        assert!(radius <= self.radius * (1.0 + 1e-6));
        assert!(
            (queries.inv_cell - self.inv_cell).abs() <= 1e-6 * self.inv_cell,
            "cell sizes differ"
        );
        let r2 = radius * radius;
        const CELLS_PER_TASK: usize = 64;
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = queries
            .cell_runs
            .par_chunks(CELLS_PER_TASK)
            .map(|cells| {
                let points: usize = cells.iter().map(|c| (c.2 - c.1) as usize).sum();
                let mut counts = Vec::with_capacity(points);
                let mut indices = Vec::new();
                let mut ranges = Vec::with_capacity(9);
                for &(cell, start, end) in cells {
                    self.ranges_around(cell, &mut ranges);
                    for q in start as usize..end as usize {
                        let p = queries.point(q);
                        let before = indices.len();
                        for &run in &ranges {
                            scan_run(self, run, p, r2, u32::MAX, &mut indices, |j| {
                                self.original[j]
                            });
                        }
                        counts.push((indices.len() - before) as u32);
                    }
                }
                (counts, indices)
            })
            .collect();
        concat_lists(chunks, queries.len())
    }

    /// The number of non-empty cells.
    pub fn cell_count(&self) -> usize {
        self.cells.len()
    }

    pub fn radius(&self) -> f32 {
        self.radius
    }

    pub fn len(&self) -> usize {
        self.xs.len()
    }

    pub fn is_empty(&self) -> bool {
        self.xs.is_empty()
    }

    /// Sorted point `k`.
    fn point(&self, k: usize) -> Vec3A {
        Vec3A::new(self.xs[k], self.ys[k], self.zs[k])
    }

    /// The runs of sorted points covering the 27 cells around `cell`: one run per (y, z) row
    /// of three cells.
    fn ranges_around(&self, cell: [i64; 3], out: &mut Vec<(u32, u32)>) {
        out.clear();
        for dz in -1..=1 {
            for dy in -1..=1 {
                let (y, z) = (cell[1] + dy, cell[2] + dz);
                let mut run: Option<(u32, u32)> = None;
                for dx in -1..=1 {
                    if let Some(&(s, e)) = self.cells.get(&row_key([cell[0] + dx, y, z])) {
                        run = Some(match run {
                            None => (s, e),
                            Some((s0, _)) => (s0, e),
                        });
                    }
                }
                if let Some(r) = run {
                    out.push(r);
                }
            }
        }
    }

    /// Appends to `out` the indices of all points within `radius` of `p` (distance
    /// strictly less than `radius`, which must not exceed the list's radius).
    pub fn query(&self, p: Vec3, radius: f32, out: &mut Vec<u32>) {
        debug_assert!(radius <= self.radius);
        let mut ranges = Vec::with_capacity(9);
        self.ranges_around(cell_of(p, self.inv_cell), &mut ranges);
        let r2 = radius * radius;
        let p = Vec3A::from(p);
        for &run in &ranges {
            scan_run(self, run, p, r2, u32::MAX, out, |j| self.original[j]);
        }
    }

    /// The neighbours within `radius` of every query point, in parallel.
    ///
    /// With `exclude` set, query `i` does not list point `i` (for a set searched against
    /// itself). Queries in cell order (see [`CellList::order`]) run fastest, because consecutive
    /// queries then reuse the same 27 cells.
    pub fn neighbors(&self, queries: &[Vec3], radius: f32, exclude_self: bool) -> NeighborLists {
        assert!(radius <= self.radius * (1.0 + 1e-6));
        let r2 = radius * radius;
        let chunks: Vec<(Vec<u32>, Vec<u32>)> = queries
            .par_chunks(CHUNK)
            .enumerate()
            .map(|(c, chunk)| {
                let mut counts = Vec::with_capacity(chunk.len());
                let mut indices = Vec::with_capacity(chunk.len() * 48);
                let mut ranges = Vec::with_capacity(9);
                let mut last_cell = None;
                for (k, &p) in chunk.iter().enumerate() {
                    let qi = (c * CHUNK + k) as u32;
                    let cell = cell_of(p, self.inv_cell);
                    if last_cell != Some(cell) {
                        self.ranges_around(cell, &mut ranges);
                        last_cell = Some(cell);
                    }
                    let before = indices.len();
                    let skip = if exclude_self { qi } else { u32::MAX };
                    for &run in &ranges {
                        scan_run(self, run, Vec3A::from(p), r2, skip, &mut indices, |j| {
                            self.original[j]
                        });
                    }
                    counts.push((indices.len() - before) as u32);
                }
                (counts, indices)
            })
            .collect();
        concat_lists(chunks, queries.len())
    }
}

/// Appends `index(k)` to `out` for every sorted point k in the run `s..e` with
/// |point(k) − p|² < r2 and `index(k) ≠ skip` (`u32::MAX`: skip nothing). The one scan
/// behind every query of [`CellList`]. Branch-free: every candidate is written
/// and the write cursor advances only on a hit, which avoids a mispredicted branch per
/// candidate (hits are about one in seven).
#[inline]
fn scan_run(
    list: &CellList,
    (s, e): (u32, u32),
    p: Vec3A,
    r2: f32,
    skip: u32,
    out: &mut Vec<u32>,
    index: impl Fn(usize) -> u32,
) {
    let (s, e) = (s as usize, e as usize);
    let base = out.len();
    out.resize(base + (e - s), 0);
    let mut w = base;
    for (k, ((&x, &y), &z)) in list.xs[s..e]
        .iter()
        .zip(&list.ys[s..e])
        .zip(&list.zs[s..e])
        .enumerate()
    {
        let (dx, dy, dz) = (x - p.x, y - p.y, z - p.z);
        let o = index(s + k);
        out[w] = o;
        w += ((dx * dx + dy * dy + dz * dz < r2) & (o != skip)) as usize;
    }
    out.truncate(w);
}

/// Joins per-task (counts, indices) pieces, in order, into one CSR list.
fn concat_lists(chunks: Vec<(Vec<u32>, Vec<u32>)>, queries: usize) -> NeighborLists {
    let total: usize = chunks.iter().map(|(_, i)| i.len()).sum();
    let mut offsets = Vec::with_capacity(queries + 1);
    let mut indices = Vec::with_capacity(total);
    offsets.push(0u32);
    let mut acc = 0u32;
    for (counts, idx) in chunks {
        for c in counts {
            acc += c;
            offsets.push(acc);
        }
        indices.extend_from_slice(&idx);
    }
    NeighborLists { offsets, indices }
}

/// Brute-force O(n·m) search with the same semantics as [`CellList::neighbors`], as the
/// reference for tests.
pub fn brute_force_neighbors(
    points: &[Vec3],
    queries: &[Vec3],
    radius: f32,
    exclude_self: bool,
) -> NeighborLists {
    let r2 = radius * radius;
    let mut offsets = vec![0u32];
    let mut indices = Vec::new();
    for (i, &q) in queries.iter().enumerate() {
        for (j, &p) in points.iter().enumerate() {
            if exclude_self && i == j {
                continue;
            }
            if (p - q).length_squared() < r2 {
                indices.push(j as u32);
            }
        }
        offsets.push(indices.len() as u32);
    }
    NeighborLists { offsets, indices }
}

/// Splits per-pair data of CSR lists (`offsets`, as [`NeighborLists::offsets`]) into the
/// slices that belong to consecutive chunks of `chunk` queries, so each task writes its
/// own pairs without synchronisation.
pub fn split_by_offsets<'a, T>(
    offsets: &[u32],
    mut data: &'a mut [T],
    chunk: usize,
) -> Vec<&'a mut [T]> {
    let n = offsets.len() - 1;
    let mut out = Vec::with_capacity(n.div_ceil(chunk));
    let mut start = 0;
    while start < n {
        let end = (start + chunk).min(n);
        let len = (offsets[end] - offsets[start]) as usize;
        let (head, tail) = data.split_at_mut(len);
        out.push(head);
        data = tail;
        start = end;
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn sorted_lists(n: &NeighborLists) -> Vec<Vec<u32>> {
        (0..n.len())
            .map(|i| {
                let mut v = n.of(i).to_vec();
                v.sort_unstable();
                v
            })
            .collect()
    }

    fn arb_points(max: usize, extent: f32) -> impl Strategy<Value = Vec<Vec3>> {
        prop::collection::vec(
            (-extent..extent, -extent..extent, -extent..extent)
                .prop_map(|(x, y, z)| Vec3::new(x, y, z)),
            0..max,
        )
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]

        #[test]
        fn self_search_matches_brute_force(points in arb_points(400, 0.5), radius in 0.01f32..0.3) {
            let list = CellList::new(&points, radius);
            let fast = list.neighbors(&points, radius, true);
            let slow = brute_force_neighbors(&points, &points, radius, true);
            prop_assert_eq!(sorted_lists(&fast), sorted_lists(&slow));
        }

        #[test]
        fn cell_ordered_self_search_matches_brute_force(points in arb_points(400, 0.5), radius in 0.01f32..0.3) {
            let list = CellList::new(&points, radius);
            let order = list.order();
            let sorted: Vec<Vec3> = order.iter().map(|&i| points[i as usize]).collect();
            let fast = list.self_neighbors(radius);
            let slow = brute_force_neighbors(&sorted, &sorted, radius, true);
            prop_assert_eq!(sorted_lists(&fast), sorted_lists(&slow));
        }

        #[test]
        fn cell_ordered_cross_search_matches_brute_force(
            points in arb_points(300, 1.0),
            queries in arb_points(300, 1.2),
            radius in 0.05f32..0.5,
        ) {
            let list = CellList::new(&points, radius);
            let qlist = CellList::new(&queries, radius);
            let sorted_q: Vec<Vec3> = qlist.order().iter().map(|&i| queries[i as usize]).collect();
            let fast = list.neighbors_of_list(&qlist, radius);
            let slow = brute_force_neighbors(&points, &sorted_q, radius, false);
            prop_assert_eq!(sorted_lists(&fast), sorted_lists(&slow));
        }

        #[test]
        fn cross_search_matches_brute_force(
            points in arb_points(300, 1.0),
            queries in arb_points(300, 1.2),
            radius in 0.05f32..0.5,
            shrink in 0.5f32..1.0,
        ) {
            // A query radius below the cell size must also be exact.
            let list = CellList::new(&points, radius);
            let fast = list.neighbors(&queries, radius * shrink, false);
            let slow = brute_force_neighbors(&points, &queries, radius * shrink, false);
            prop_assert_eq!(sorted_lists(&fast), sorted_lists(&slow));
            for (i, &q) in queries.iter().enumerate().take(20) {
                let mut one = Vec::new();
                list.query(q, radius * shrink, &mut one);
                one.sort_unstable();
                prop_assert_eq!(&one, &sorted_lists(&slow)[i]);
            }
        }
    }

    #[test]
    fn far_away_and_negative_points_are_found() {
        let points = vec![
            Vec3::new(-1e3, 5.0, -7.0),
            Vec3::new(-1e3 + 0.01, 5.0, -7.0),
            Vec3::new(1e9, 0.0, 0.0),
            Vec3::ZERO,
        ];
        let list = CellList::new(&points, 0.1);
        let n = list.neighbors(&points, 0.1, true);
        assert_eq!(n.of(0), &[1]);
        assert_eq!(n.of(1), &[0]);
        assert!(n.of(2).is_empty());
        assert!(n.of(3).is_empty());
    }

    #[test]
    fn cell_order_is_a_permutation_grouping_cells() {
        let points: Vec<Vec3> = (0..1000)
            .map(|i| {
                let f = i as f32;
                Vec3::new((f * 0.37).sin(), (f * 0.11).cos(), (f * 0.07).sin())
            })
            .collect();
        let list = CellList::new(&points, 0.2);
        let order = list.order().to_vec();
        let mut seen = order.clone();
        seen.sort_unstable();
        assert_eq!(seen, (0..1000).collect::<Vec<u32>>());
        // Points of one cell are contiguous in the order, and cells follow row-major keys.
        let keys: Vec<u64> = order
            .iter()
            .map(|&i| row_key(cell_of(points[i as usize], 5.0)))
            .collect();
        assert!(keys.windows(2).all(|w| w[0] <= w[1]));
    }
}
