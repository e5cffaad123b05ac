//! Surface sampling: blue-noise boundary particles on a mesh (Akinci et al. 2012 style), as
//! DeepLagrangianFluids samples its boxes with Open3D's `SamplePointsPoissonDisk`.
//!
//! Method (Yuksel 2015, "Sample Elimination for Generating Poisson Disk Sample Sets", with the
//! constants Open3D uses): draw 5·n area-weighted uniform random candidates, give each the
//! weight Σ_j (1 − d_ij/r_max)^8 over neighbours closer than r_max (distances clamped below at
//! r_min), and repeatedly remove the heaviest candidate, updating its neighbours, until n
//! remain. Neighbours are found once with a uniform grid; the removal order uses an indexed
//! max-heap with decrease-key (weights only fall).

use std::collections::HashMap;

use glam::Vec3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;

use crate::mesh::triangle_area_f64;
use crate::util::FastHash;
use crate::TriMesh;

/// Integer coordinates of a grid cell.
type CellKey = (i32, i32, i32);

/// Points on a surface with the unit normal of the triangle each lies on.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SurfaceSamples {
    /// Sample positions.
    pub positions: Vec<Vec3>,
    /// Unit normals, `mesh.face_normal(t)` of each sample's triangle.
    pub normals: Vec<Vec3>,
}

/// The number of boundary particles of radius `radius` for a surface of `area`:
/// round(1.9·area/(π r²)), at least 1 for a positive area, 0 for invalid input.
pub fn surface_sample_count(area: f64, radius: f32) -> usize {
    if !(radius.is_finite() && radius > 0.0 && area.is_finite() && area > 0.0) {
        return 0;
    }
    let r = radius as f64;
    ((1.9 * area / (std::f64::consts::PI * r * r)).round() as usize).max(1)
}

/// Blue-noise samples of the mesh surface for boundary particles of `radius`:
/// [`surface_sample_count`] of them (see the module docs for the method), each with its
/// triangle's [`face_normal`](TriMesh::face_normal) (orient the mesh so these point into the
/// fluid). Deterministic for a given `seed`. Returns no samples for a non-positive or
/// non-finite radius or a mesh of zero area.
///
/// # Panics
/// If a triangle index is out of range (see [`TriMesh::check_indices`]).
pub fn sample_surface(mesh: &TriMesh, radius: f32, seed: u64) -> SurfaceSamples {
    let areas: Vec<f64> = (0..mesh.triangles.len())
        .map(|t| triangle_area_f64(mesh.triangle(t)))
        .collect();
    let total: f64 = areas.iter().sum();
    let n = surface_sample_count(total, radius);
    if n == 0 {
        return SurfaceSamples::default();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let candidates = uniform_candidates(mesh, &areas, 5 * n, &mut rng);
    eliminate(mesh, candidates, n, total)
}

/// Plain area-weighted uniform random samples (no blue noise), for comparison in tests.
#[cfg(test)]
pub(crate) fn sample_surface_uniform(mesh: &TriMesh, count: usize, seed: u64) -> SurfaceSamples {
    let areas: Vec<f64> = (0..mesh.triangles.len())
        .map(|t| triangle_area_f64(mesh.triangle(t)))
        .collect();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let c = uniform_candidates(mesh, &areas, count, &mut rng);
    SurfaceSamples {
        positions: c.iter().map(|c| c.0).collect(),
        normals: c.iter().map(|c| mesh.face_normal(c.1 as usize)).collect(),
    }
}

/// `count` area-weighted uniform random points as (position, triangle).
fn uniform_candidates(
    mesh: &TriMesh,
    areas: &[f64],
    count: usize,
    rng: &mut ChaCha8Rng,
) -> Vec<(Vec3, u32)> {
    let mut cumulative = Vec::with_capacity(areas.len());
    let mut acc = 0.0;
    for &a in areas {
        acc += a;
        cumulative.push(acc);
    }
    let total = acc;
    (0..count)
        .map(|_| {
            let target = rng.random::<f64>() * total;
            // First triangle whose cumulative area exceeds the target (never a zero-area one).
            let t = cumulative
                .partition_point(|&c| c <= target)
                .min(areas.len() - 1);
            let [a, b, c] = mesh.triangle(t);
            let (mut u, mut v) = (rng.random::<f32>(), rng.random::<f32>());
            if u + v > 1.0 {
                (u, v) = (1.0 - u, 1.0 - v);
            }
            (a + (b - a) * u + (c - a) * v, t as u32)
        })
        .collect()
}

/// Weighted sample elimination of `candidates` down to `n`.
fn eliminate(mesh: &TriMesh, candidates: Vec<(Vec3, u32)>, n: usize, area: f64) -> SurfaceSamples {
    // Open3D's constants: alpha = 8, beta = 0.5, gamma = 1.5, and r_max the spacing of a
    // hexagonal packing of n points on the area (Yuksel's 2·r_max).
    const ALPHA: i32 = 8;
    const BETA: f64 = 0.5;
    const GAMMA: f64 = 1.5;
    let m = candidates.len();
    let r_max = 2.0 * (area / n as f64 / (2.0 * 3f64.sqrt())).sqrt();
    let ratio = n as f64 / m as f64;
    let r_min = r_max * BETA * (1.0 - ratio.powf(GAMMA));

    // Sort candidates by grid cell (cell size r_max) so each cell is a contiguous range.
    let cell = r_max;
    let cell_of = |p: Vec3| -> CellKey {
        let q = p.as_dvec3() / cell;
        (q.x.floor() as i32, q.y.floor() as i32, q.z.floor() as i32)
    };
    let mut keyed: Vec<(CellKey, u32)> = candidates
        .iter()
        .enumerate()
        .map(|(i, c)| (cell_of(c.0), i as u32))
        .collect();
    keyed.sort_unstable();
    let pts: Vec<Vec3> = keyed
        .iter()
        .map(|&(_, i)| candidates[i as usize].0)
        .collect();
    let tris: Vec<u32> = keyed
        .iter()
        .map(|&(_, i)| candidates[i as usize].1)
        .collect();
    let mut cells: HashMap<CellKey, (u32, u32), FastHash> = HashMap::default();
    let mut start = 0;
    for group in keyed.chunk_by(|a, b| a.0 == b.0) {
        cells.insert(group[0].0, (start as u32, (start + group.len()) as u32));
        start += group.len();
    }

    // Neighbour lists with their weights, one cell (and its 27 neighbours) at a time.
    let weight_of = |d2: f64| -> f32 {
        let d = d2.sqrt().max(r_min);
        (1.0 - d / r_max).powi(ALPHA) as f32
    };
    let r2 = r_max * r_max;
    let cell_list: Vec<(CellKey, (u32, u32))> = {
        let mut v: Vec<_> = cells.iter().map(|(&k, &r)| (k, r)).collect();
        v.sort_unstable_by_key(|e| e.1 .0);
        v
    };
    // Per cell: the neighbour count of each of its points, then all their neighbours.
    type CellNeighbours = (Vec<u32>, Vec<(u32, f32)>);
    let per_cell: Vec<CellNeighbours> = cell_list
        .par_iter()
        .map(|&((cx, cy, cz), (s, e))| {
            let mut ranges = Vec::with_capacity(27);
            for dx in -1..=1 {
                for dy in -1..=1 {
                    for dz in -1..=1 {
                        let key = (
                            cx.saturating_add(dx),
                            cy.saturating_add(dy),
                            cz.saturating_add(dz),
                        );
                        if let Some(&r) = cells.get(&key) {
                            ranges.push(r);
                        }
                    }
                }
            }
            let mut counts = Vec::with_capacity((e - s) as usize);
            let mut nb = Vec::new();
            for i in s..e {
                let p = pts[i as usize];
                let before = nb.len();
                for &(a, b) in &ranges {
                    for j in a..b {
                        let d2 = (pts[j as usize] - p).length_squared() as f64;
                        if d2 < r2 && j != i {
                            nb.push((j, weight_of(d2)));
                        }
                    }
                }
                counts.push((nb.len() - before) as u32);
            }
            (counts, nb)
        })
        .collect();
    let mut nb_start = Vec::with_capacity(m + 1);
    nb_start.push(0usize);
    let mut nbs: Vec<(u32, f32)> = Vec::with_capacity(per_cell.iter().map(|c| c.1.len()).sum());
    for (counts, list) in per_cell {
        nbs.extend_from_slice(&list);
        for c in counts {
            nb_start.push(nb_start[nb_start.len() - 1] + c as usize);
        }
    }

    let weights: Vec<f64> = (0..m)
        .map(|i| {
            nbs[nb_start[i]..nb_start[i + 1]]
                .iter()
                .map(|&(_, w)| w as f64)
                .sum()
        })
        .collect();
    let mut heap = IndexedMaxHeap::new(&weights);
    let mut alive = m;
    let mut deleted = vec![false; m];
    while alive > n {
        let Some(i) = heap.pop() else { break };
        deleted[i] = true;
        alive -= 1;
        for &(j, w) in &nbs[nb_start[i]..nb_start[i + 1]] {
            if !deleted[j as usize] {
                heap.decrease(j as usize, w as f64);
            }
        }
    }

    let mut out = SurfaceSamples {
        positions: Vec::with_capacity(n),
        normals: Vec::with_capacity(n),
    };
    for i in (0..m).filter(|&i| !deleted[i]) {
        out.positions.push(pts[i]);
        out.normals.push(mesh.face_normal(tris[i] as usize));
    }
    out
}

/// A binary max-heap of (weight, index) entries that tracks where every index sits, so a
/// decreased weight can sink in place. Ties break on the smaller index.
struct IndexedMaxHeap {
    heap: Vec<(f64, u32)>,
    pos: Vec<u32>,
}

const GONE: u32 = u32::MAX;

impl IndexedMaxHeap {
    fn new(w: &[f64]) -> Self {
        let mut h = IndexedMaxHeap {
            heap: w.iter().enumerate().map(|(i, &w)| (w, i as u32)).collect(),
            pos: (0..w.len() as u32).collect(),
        };
        for i in (0..w.len() / 2).rev() {
            h.sink(i);
        }
        h
    }

    fn above(a: (f64, u32), b: (f64, u32)) -> bool {
        a.0 > b.0 || (a.0 == b.0 && a.1 < b.1)
    }

    fn sink(&mut self, mut i: usize) {
        let n = self.heap.len();
        let entry = self.heap[i];
        loop {
            let (l, r) = (2 * i + 1, 2 * i + 2);
            if l >= n {
                break;
            }
            let c = if r < n && Self::above(self.heap[r], self.heap[l]) {
                r
            } else {
                l
            };
            if !Self::above(self.heap[c], entry) {
                break;
            }
            self.heap[i] = self.heap[c];
            self.pos[self.heap[i].1 as usize] = i as u32;
            i = c;
        }
        self.heap[i] = entry;
        self.pos[entry.1 as usize] = i as u32;
    }

    /// Removes and returns the index with the largest weight.
    fn pop(&mut self) -> Option<usize> {
        let last = self.heap.pop()?;
        let top = if self.heap.is_empty() {
            last
        } else {
            let top = self.heap[0];
            self.heap[0] = last;
            self.sink(0);
            top
        };
        self.pos[top.1 as usize] = GONE;
        Some(top.1 as usize)
    }

    /// Lowers the weight of `idx` by `by` (≥ 0) and restores the heap below it.
    fn decrease(&mut self, idx: usize, by: f64) {
        let p = self.pos[idx];
        if p != GONE {
            self.heap[p as usize].0 -= by;
            self.sink(p as usize);
        }
    }
}
