//! Volume sampling: filling primitives and closed meshes with particles on a regular cubic
//! lattice ("fluid bodies at spacing 2r").
//!
//! Both samplers use the same lattice rule. Along each axis of extent L (the shape's bounding
//! box) there are n = ⌊L/spacing⌋ cells starting at the box minimum, and the candidate points
//! are the cell centres `min + spacing·(0.5 + i)`, i < n; a box of size L gets exactly n
//! points per axis. The leftover L − n·spacing (less than one cell) is left at the maximum
//! side. Starting at the minimum keeps flat faces that lie on the minimum side of the bounding
//! box (a hemisphere's base, a wedge's two cut faces, a cylinder's bottom) exactly on cell
//! boundaries, so their volumes are counted without a systematic loss.

use glam::{Affine3A, Vec3};
use rayon::prelude::*;

use crate::{GeometryError, Primitive, TriMesh};

/// Most lattice candidates a sampler will consider (beyond this the parameters are surely
/// wrong: 2³¹ points at 12 bytes each is 24 GiB).
const MAX_CANDIDATES: u64 = 1 << 31;

/// Lattice cells along one axis, and the coordinate of the first cell centre.
fn axis_lattice(lo: f32, hi: f32, spacing: f32) -> (usize, f64) {
    let ext = (hi - lo) as f64;
    let s = spacing as f64;
    // The small slack keeps exact multiples (1.6 / 0.05 = 31.999…) at their intended count.
    let n = (ext / s + 1e-4).floor().max(0.0);
    (n as usize, lo as f64 + 0.5 * s)
}

fn lattice(lo: Vec3, hi: Vec3, spacing: f32) -> Option<([usize; 3], [f64; 3])> {
    let (nx, ox) = axis_lattice(lo.x, hi.x, spacing);
    let (ny, oy) = axis_lattice(lo.y, hi.y, spacing);
    let (nz, oz) = axis_lattice(lo.z, hi.z, spacing);
    let total = (nx as u64)
        .saturating_mul(ny as u64)
        .saturating_mul(nz as u64);
    (total <= MAX_CANDIDATES).then_some(([nx, ny, nz], [ox, oy, oz]))
}

fn spacing_ok(spacing: f32) -> Result<(), GeometryError> {
    if spacing.is_finite() && spacing > 0.0 {
        Ok(())
    } else {
        Err(GeometryError::InvalidParameter {
            what: "volume sampling spacing".to_string(),
            message: format!("must be positive and finite, got {spacing}"),
        })
    }
}

/// Fills a primitive with particles: the cell centres of a cubic lattice of `spacing` in the
/// primitive's LOCAL frame (see the module docs; the lattice rotates with the body) that
/// [`Primitive::contains_local`] accepts, mapped to world by `to_world`. Ordered by x index,
/// then y, then z (local axes).
///
/// Returns no points when the primitive is invalid ([`Primitive::validate`]), the spacing is
/// not positive and finite, or the lattice would have more than 2³¹ candidates.
pub fn sample_primitive_volume(p: &Primitive, to_world: &Affine3A, spacing: f32) -> Vec<Vec3> {
    if p.validate().is_err() || spacing_ok(spacing).is_err() {
        return Vec::new();
    }
    let (lo, hi) = p.local_aabb();
    let Some(([nx, ny, nz], [ox, oy, oz])) = lattice(lo, hi, spacing) else {
        return Vec::new();
    };
    let s = spacing as f64;
    (0..nx)
        .into_par_iter()
        .flat_map_iter(|i| {
            let x = (ox + s * i as f64) as f32;
            (0..ny).flat_map(move |j| {
                let y = (oy + s * j as f64) as f32;
                (0..nz).filter_map(move |k| {
                    let q = Vec3::new(x, y, (oz + s * k as f64) as f32);
                    p.contains_local(q).then(|| to_world.transform_point3(q))
                })
            })
        })
        .collect()
}

/// Fills a closed mesh (already in world coordinates) with particles: the cell centres of a
/// world-axis-aligned cubic lattice of `spacing` over the mesh's bounding box (see the module
/// docs) that lie inside. Ordered by y index, then z, then x.
///
/// Errors when the spacing is not positive and finite, the mesh is not closed
/// ([`TriMesh::check_closed`]), has non-finite vertices, needs more than 2³¹ lattice
/// candidates, or no lattice point falls inside.
///
/// Hand-written rather than calling [`TriMesh::contains`] per point (or a general BVH crate):
/// a fluid body of ~1e6 candidates against ~1e5 triangles would cost 1e11 point–triangle
/// tests that way. Instead each lattice row along x is intersected once with only the
/// triangles whose yz-projection can cover it (triangles are binned into the yz lattice
/// rows), the crossings are sorted, and the inside intervals are filled by winding count:
/// O(candidates + triangles + crossings). The 2-D point-in-triangle predicate is made
/// watertight: edge functions are evaluated with a canonical edge direction (so the two
/// triangles sharing an edge always disagree exactly), in f64 on f32 inputs (exact for
/// coordinates of similar magnitude), and exact zeros—rows through edges or vertices, which a
/// regular lattice hits all the time on axis-aligned meshes—are resolved by a symbolic
/// perturbation of the row, so each row crosses the surface a consistent number of times.
pub fn sample_mesh_volume(mesh: &TriMesh, spacing: f32) -> Result<Vec<Vec3>, GeometryError> {
    const WHAT: &str = "mesh to fill with particles";
    spacing_ok(spacing)?;
    mesh.check_closed(WHAT)?;
    if let Some(v) = mesh.vertices.iter().find(|v| !v.is_finite()) {
        return Err(GeometryError::InvalidParameter {
            what: WHAT.to_string(),
            message: format!("has a non-finite vertex {v}"),
        });
    }
    let (lo, hi) = mesh.aabb();
    let Some(([nx, ny, nz], [ox, oy, oz])) = lattice(lo, hi, spacing) else {
        return Err(GeometryError::InvalidParameter {
            what: WHAT.to_string(),
            message: format!("spacing {spacing} gives more than 2^31 lattice candidates"),
        });
    };
    let s = spacing as f64;
    // Lattice coordinates, rounded to f32 once so that binning, the predicates and the output
    // all see the same values (and the predicates stay exact; see `edge`).
    let xs: Vec<f32> = (0..nx).map(|i| (ox + s * i as f64) as f32).collect();
    let ys: Vec<f32> = (0..ny).map(|j| (oy + s * j as f64) as f32).collect();
    let zs: Vec<f32> = (0..nz).map(|k| (oz + s * k as f64) as f32).collect();

    // Bin triangles into the rows (j, k) that their yz bounding box may cover, padded by one
    // row on each side (the exact predicate decides), as a CSR table.
    let index_range = |min: f32, max: f32, origin: f64, n: usize| -> Option<(usize, usize)> {
        if n == 0 {
            return None;
        }
        let a = ((min as f64 - origin) / s).floor() - 1.0;
        let b = ((max as f64 - origin) / s).ceil() + 1.0;
        let a = a.max(0.0);
        let b = b.min(n as f64 - 1.0);
        (a <= b).then_some((a as usize, b as usize))
    };
    let n_rows = ny * nz;
    // Inclusive (j, k) row ranges of each triangle.
    type RowRange = ((usize, usize), (usize, usize));
    let tri_rows: Vec<Option<RowRange>> = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
            let (mn, mx) = (a.min(b).min(c), a.max(b).max(c));
            Some((
                index_range(mn.y, mx.y, oy, ny)?,
                index_range(mn.z, mx.z, oz, nz)?,
            ))
        })
        .collect();
    let mut row_start = vec![0usize; n_rows + 1];
    for ((j0, j1), (k0, k1)) in tri_rows.iter().flatten() {
        for j in *j0..=*j1 {
            for k in *k0..=*k1 {
                row_start[j * nz + k + 1] += 1;
            }
        }
    }
    for r in 0..n_rows {
        row_start[r + 1] += row_start[r];
    }
    let mut fill = row_start.clone();
    let mut row_tris = vec![0u32; row_start[n_rows]];
    for (t, range) in tri_rows.iter().enumerate() {
        if let Some(((j0, j1), (k0, k1))) = range {
            for j in *j0..=*j1 {
                for k in *k0..=*k1 {
                    let r = j * nz + k;
                    row_tris[fill[r]] = t as u32;
                    fill[r] += 1;
                }
            }
        }
    }

    let points: Vec<Vec3> = (0..ny)
        .into_par_iter()
        .flat_map_iter(|j| {
            let mut crossings: Vec<(f64, i32)> = Vec::new();
            let mut out = Vec::new();
            for (k, &z) in zs.iter().enumerate() {
                let p = [ys[j] as f64, z as f64];
                let r = j * nz + k;
                crossings.clear();
                for &t in &row_tris[row_start[r]..row_start[r + 1]] {
                    let tri = mesh.triangles[t as usize].map(|i| mesh.vertices[i as usize]);
                    if let Some(c) = row_crossing(tri, p) {
                        crossings.push(c);
                    }
                }
                if crossings.is_empty() {
                    continue;
                }
                crossings.sort_by(|a, b| a.0.total_cmp(&b.0));
                let mut winding = 0;
                let mut next = 0;
                for &x in &xs {
                    while next < crossings.len() && crossings[next].0 < x as f64 {
                        winding += crossings[next].1;
                        next += 1;
                    }
                    if winding != 0 {
                        out.push(Vec3::new(x, ys[j], z));
                    }
                }
            }
            out
        })
        .collect();
    if points.is_empty() {
        return Err(GeometryError::Empty {
            what: format!(
                "volume sampling of the {WHAT} at spacing {spacing} (no lattice point inside; \
                 the mesh may be thinner than the spacing)"
            ),
        });
    }
    Ok(points)
}

/// Edge function of `p` against the directed edge u→v in the (y, z) plane, as (value, sign).
///
/// The value is computed with the endpoints in a canonical (lexicographic) order and negated if
/// needed, so the two triangles sharing an edge get exactly opposite results. With f32 inputs
/// widened to f64 the differences and products are exact for coordinates of similar
/// magnitude, so the sign is exact. A zero is resolved by perturbing `p` by (ε, ε²), which
/// puts it strictly on one side of every non-degenerate edge, consistently for all triangles.
fn edge(u: [f64; 2], v: [f64; 2], p: [f64; 2]) -> (f64, i32) {
    let swap = (v[0], v[1]) < (u[0], u[1]);
    let (a, b) = if swap { (v, u) } else { (u, v) };
    let val = (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0]);
    let mut sign = if val > 0.0 {
        1
    } else if val < 0.0 {
        -1
    } else {
        // d(val)/d(p.y) = −(b.z − a.z) at order ε, d(val)/d(p.z) = (b.y − a.y) at order ε².
        let dz = b[1] - a[1];
        let dy = b[0] - a[0];
        if dz != 0.0 {
            if dz < 0.0 {
                1
            } else {
                -1
            }
        } else if dy > 0.0 {
            1
        } else if dy < 0.0 {
            -1
        } else {
            0
        }
    };
    let mut val = val;
    if swap {
        val = -val;
        sign = -sign;
    }
    (val, sign)
}

/// Where the line {(x, p.y, p.z)} crosses the triangle, if it does: (x, winding change), with
/// +1 when the line enters the solid (face normal has negative x) and −1 when it leaves.
fn row_crossing(tri: [Vec3; 3], p: [f64; 2]) -> Option<(f64, i32)> {
    let yz = tri.map(|v| [v.y as f64, v.z as f64]);
    let (w0, s0) = edge(yz[1], yz[2], p);
    let (w1, s1) = edge(yz[2], yz[0], p);
    let (w2, s2) = edge(yz[0], yz[1], p);
    if s0 == 0 || s0 != s1 || s1 != s2 {
        return None;
    }
    let sum = w0 + w1 + w2;
    let x = if sum != 0.0 {
        (w0 * tri[0].x as f64 + w1 * tri[1].x as f64 + w2 * tri[2].x as f64) / sum
    } else {
        (tri[0].x as f64 + tri[1].x as f64 + tri[2].x as f64) / 3.0
    };
    // All edge functions positive ⇔ counter-clockwise in (y, z) ⇔ normal with positive x.
    Some((x, -s0))
}
