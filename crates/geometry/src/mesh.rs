//! Triangle meshes: [`TriMesh`], OBJ loading, transforms, measures (area, bounds, volume),
//! the closedness check, point containment and a few mesh builders (box, icosphere).

use std::collections::HashMap;
use std::io::BufReader;
use std::path::Path;

use glam::{Affine3A, DVec3, Vec3};

use crate::util::FastHash;
use crate::GeometryError;

/// An indexed triangle mesh. Triangles wind counter-clockwise seen from the side their
/// [`face_normal`](TriMesh::face_normal) points to (right-hand rule).
///
/// Methods that return a `Result` check that every index is in range; the others assume it
/// (every constructor in this crate guarantees it) and panic on an out-of-range index, like
/// slice indexing. Use [`TriMesh::check_indices`] on hand-built meshes.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TriMesh {
    /// Vertex positions.
    pub vertices: Vec<Vec3>,
    /// Vertex indices of each triangle.
    pub triangles: Vec<[u32; 3]>,
}

impl TriMesh {
    /// A mesh from its parts (no checks; see [`TriMesh::check_indices`]).
    pub fn new(vertices: Vec<Vec3>, triangles: Vec<[u32; 3]>) -> TriMesh {
        TriMesh {
            vertices,
            triangles,
        }
    }

    /// Loads a Wavefront OBJ file. Polygons are triangulated and all objects/groups in the file
    /// are merged into one mesh. Materials, normals and texture coordinates are ignored.
    ///
    /// Errors (naming `path`) when the file is missing or unreadable, does not parse, has no
    /// faces, has non-finite vertex coordinates, or has face indices out of range.
    pub fn load_obj(path: &Path) -> Result<TriMesh, GeometryError> {
        let bytes = std::fs::read(path).map_err(|e| GeometryError::Obj {
            path: path.to_path_buf(),
            message: format!("cannot read the file: {e}"),
        })?;
        Self::parse_obj(&bytes, path)
    }

    /// [`TriMesh::load_obj`] on bytes already in memory; `path` only names them in errors.
    pub fn parse_obj(bytes: &[u8], path: &Path) -> Result<TriMesh, GeometryError> {
        let err = |message: String| GeometryError::Obj {
            path: path.to_path_buf(),
            message,
        };
        // The struct update covers fields that exist only with optional tobj features, which
        // another crate in the build may switch on.
        #[allow(clippy::needless_update)]
        let options = tobj::LoadOptions {
            triangulate: true,
            single_index: true,
            ignore_points: true,
            ignore_lines: true,
            ..Default::default()
        };
        // Materials are not needed, and skipping them avoids reading `mtllib` files relative to
        // the working directory. tobj is a parser of untrusted text; guard against a panic in
        // it so that a malformed file is an error, not a crash.
        let parsed = std::panic::catch_unwind(|| {
            let mut reader = BufReader::new(bytes);
            tobj::load_obj_buf(&mut reader, &options, |_| {
                Err(tobj::LoadError::OpenFileFailed)
            })
        })
        .map_err(|_| err("the OBJ parser failed on this file".to_string()))?;
        let (models, _materials) = parsed.map_err(|e| err(format!("cannot parse: {e}")))?;

        let mut mesh = TriMesh::default();
        for model in &models {
            let m = &model.mesh;
            if m.positions.len() % 3 != 0 {
                return Err(err(format!(
                    "object '{}' has a position list whose length {} is not a multiple of 3",
                    model.name,
                    m.positions.len()
                )));
            }
            if m.indices.len() % 3 != 0 {
                return Err(err(format!(
                    "object '{}' has {} face indices after triangulation, not a multiple of 3",
                    model.name,
                    m.indices.len()
                )));
            }
            let n_vert = m.positions.len() / 3;
            let base = mesh.vertices.len();
            let Ok(base32) = u32::try_from(base + n_vert) else {
                return Err(err("too many vertices for 32-bit indices".to_string()));
            };
            let base32 = base32 - n_vert as u32;
            for (i, p) in m.positions.chunks_exact(3).enumerate() {
                let v = Vec3::new(p[0], p[1], p[2]);
                if !v.is_finite() {
                    return Err(err(format!(
                        "object '{}': vertex {} has a non-finite coordinate {v}",
                        model.name,
                        i + 1
                    )));
                }
                mesh.vertices.push(v);
            }
            for tri in m.indices.chunks_exact(3) {
                if let Some(&bad) = tri.iter().find(|&&i| i as usize >= n_vert) {
                    return Err(err(format!(
                        "object '{}': face index {} out of range ({} vertices)",
                        model.name,
                        bad as u64 + 1,
                        n_vert
                    )));
                }
                mesh.triangles
                    .push([tri[0] + base32, tri[1] + base32, tri[2] + base32]);
            }
        }
        if mesh.triangles.is_empty() {
            return Err(err("the file has no faces".to_string()));
        }
        Ok(mesh)
    }

    /// Checks that every triangle index refers to a vertex.
    pub fn check_indices(&self, what: &str) -> Result<(), GeometryError> {
        let n = self.vertices.len();
        for (t, tri) in self.triangles.iter().enumerate() {
            if let Some(&bad) = tri.iter().find(|&&i| i as usize >= n) {
                return Err(GeometryError::InvalidParameter {
                    what: what.to_string(),
                    message: format!("triangle {t} refers to vertex {bad}, but there are {n}"),
                });
            }
        }
        Ok(())
    }

    /// The three corners of triangle `t`.
    pub fn triangle(&self, t: usize) -> [Vec3; 3] {
        let [a, b, c] = self.triangles[t];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// The mesh with every vertex mapped by `t`. When `t` mirrors (negative determinant) the
    /// winding is reversed too, so outward-facing stays outward-facing.
    pub fn transformed(&self, t: &Affine3A) -> TriMesh {
        let vertices = self
            .vertices
            .iter()
            .map(|&v| t.transform_point3(v))
            .collect();
        let mut out = TriMesh {
            vertices,
            triangles: self.triangles.clone(),
        };
        if t.matrix3.determinant() < 0.0 {
            out.flip_in_place();
        }
        out
    }

    /// The mesh with reversed winding (every face normal negated).
    pub fn flipped(&self) -> TriMesh {
        let mut out = self.clone();
        out.flip_in_place();
        out
    }

    fn flip_in_place(&mut self) {
        for tri in &mut self.triangles {
            tri.swap(1, 2);
        }
    }

    /// Total surface area.
    pub fn area(&self) -> f32 {
        (0..self.triangles.len())
            .map(|t| triangle_area_f64(self.triangle(t)))
            .sum::<f64>() as f32
    }

    /// Axis-aligned bounding box `(min, max)` of the vertices; `(0, 0)` for a mesh without
    /// vertices.
    pub fn aabb(&self) -> (Vec3, Vec3) {
        if self.vertices.is_empty() {
            return (Vec3::ZERO, Vec3::ZERO);
        }
        self.vertices.iter().fold(
            (Vec3::splat(f32::INFINITY), Vec3::splat(f32::NEG_INFINITY)),
            |(lo, hi), &v| (lo.min(v), hi.max(v)),
        )
    }

    /// Signed enclosed volume (divergence theorem), computed in f64 about the bounding-box
    /// centre to limit cancellation. Positive for a closed mesh whose normals face outward.
    pub fn signed_volume(&self) -> f64 {
        let (lo, hi) = self.aabb();
        let c = ((lo + hi) * 0.5).as_dvec3();
        (0..self.triangles.len())
            .map(|t| {
                let [a, b, c2] = self.triangle(t).map(|v| v.as_dvec3() - c);
                a.dot(b.cross(c2))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Unit normal of triangle `t` by the right-hand rule, `normalize((b−a)×(c−a))`; zero for a
    /// degenerate triangle.
    pub fn face_normal(&self, t: usize) -> Vec3 {
        let [a, b, c] = self.triangle(t);
        let n = (b.as_dvec3() - a.as_dvec3()).cross(c.as_dvec3() - a.as_dvec3());
        n.normalize_or_zero().as_vec3()
    }

    /// For each vertex, the index of its representative after welding vertices that lie within
    /// `tolerance` of an earlier representative.
    pub fn weld_map(&self, tolerance: f32) -> Vec<u32> {
        // Vertices closer than `tol` are in the same or neighbouring cells of a grid of cell
        // size `tol`, so checking the 27 neighbouring cells finds every candidate.
        let tol = tolerance.max(f32::MIN_POSITIVE) as f64;
        let cell_of = |v: Vec3| {
            let q = v.as_dvec3() / tol;
            (q.x.floor() as i64, q.y.floor() as i64, q.z.floor() as i64)
        };
        let mut grid: HashMap<(i64, i64, i64), Vec<u32>, FastHash> = HashMap::default();
        let mut map = Vec::with_capacity(self.vertices.len());
        let tol2 = tol * tol;
        for (i, &v) in self.vertices.iter().enumerate() {
            let (cx, cy, cz) = cell_of(v);
            let mut found = None;
            'search: for dx in -1..=1i64 {
                for dy in -1..=1i64 {
                    for dz in -1..=1i64 {
                        let key = (
                            cx.saturating_add(dx),
                            cy.saturating_add(dy),
                            cz.saturating_add(dz),
                        );
                        if let Some(list) = grid.get(&key) {
                            for &r in list {
                                let d = self.vertices[r as usize].as_dvec3() - v.as_dvec3();
                                if d.length_squared() <= tol2 {
                                    found = Some(r);
                                    break 'search;
                                }
                            }
                        }
                    }
                }
            }
            match found {
                Some(r) => map.push(r),
                None => {
                    grid.entry((cx, cy, cz)).or_default().push(i as u32);
                    map.push(i as u32);
                }
            }
        }
        map
    }

    /// Checks that the mesh is closed: after welding vertices that coincide within 1e-6 of the
    /// bounding-box diagonal (OBJ exporters duplicate vertices along seams), every undirected
    /// edge must be used by exactly two triangles, in opposite directions. Triangles that
    /// collapse under welding are ignored. `what` names the mesh in the error.
    pub fn check_closed(&self, what: &str) -> Result<(), GeometryError> {
        if self.triangles.is_empty() {
            return Err(GeometryError::Empty {
                what: format!("{what} (a mesh without triangles)"),
            });
        }
        self.check_indices(what)?;
        let (lo, hi) = self.aabb();
        let weld = self.weld_map(1e-6 * (hi - lo).length());
        // Directed edges as (undirected key, forward?) sorted, so that equal keys are adjacent.
        let mut edges: Vec<(u64, bool)> = Vec::with_capacity(self.triangles.len() * 3);
        for tri in &self.triangles {
            let [a, b, c] = tri.map(|i| weld[i as usize]);
            if a == b || b == c || c == a {
                continue;
            }
            for (u, v) in [(a, b), (b, c), (c, a)] {
                let key = ((u.min(v) as u64) << 32) | u.max(v) as u64;
                edges.push((key, u < v));
            }
        }
        if edges.is_empty() {
            return Err(GeometryError::Empty {
                what: format!("{what} (every triangle is degenerate)"),
            });
        }
        edges.sort_unstable();
        let (mut open, mut non_manifold, mut misoriented) = (0, 0, 0);
        for group in edges.chunk_by(|x, y| x.0 == y.0) {
            let forward = group.iter().filter(|e| e.1).count();
            match group.len() {
                1 => open += 1,
                2 if forward != 1 => misoriented += 1,
                2 => {}
                _ => non_manifold += 1,
            }
        }
        if open + non_manifold + misoriented > 0 {
            return Err(GeometryError::NotClosed {
                what: what.to_string(),
                open_edges: open,
                non_manifold_edges: non_manifold,
                misoriented_edges: misoriented,
            });
        }
        Ok(())
    }

    /// Whether `p` is inside the closed mesh, by the generalised winding number (the sum of the
    /// solid angles of the triangles seen from `p`, over 4π). Unlike a single ray cast this has
    /// no special cases for rays through edges or vertices. Either orientation counts as a
    /// solid (|winding| > ½). Cost is linear in the number of triangles. Points on the surface
    /// may go either way.
    pub fn contains(&self, p: Vec3) -> bool {
        let p = p.as_dvec3();
        let mut total = 0.0f64;
        for t in 0..self.triangles.len() {
            let [a, b, c] = self.triangle(t).map(|v| v.as_dvec3() - p);
            total += solid_angle(a, b, c);
        }
        (total / (4.0 * std::f64::consts::PI)).abs() > 0.5
    }

    /// An axis-aligned box from `min` to `max`: 8 vertices, 12 triangles, normals outward.
    pub fn box_mesh(min: Vec3, max: Vec3) -> TriMesh {
        let (lo, hi) = (min.min(max), min.max(max));
        // Corner i has x = hi if bit 0 set, y = hi if bit 1, z = hi if bit 2.
        let vertices = (0..8)
            .map(|i| {
                Vec3::new(
                    if i & 1 != 0 { hi.x } else { lo.x },
                    if i & 2 != 0 { hi.y } else { lo.y },
                    if i & 4 != 0 { hi.z } else { lo.z },
                )
            })
            .collect();
        // Two triangles per face, wound so that (b−a)×(c−a) points out of the box.
        let triangles = vec![
            [0, 4, 6], // −x
            [0, 6, 2],
            [1, 3, 7], // +x
            [1, 7, 5],
            [0, 1, 5], // −y
            [0, 5, 4],
            [2, 6, 7], // +y
            [2, 7, 3],
            [0, 2, 3], // −z
            [0, 3, 1],
            [4, 5, 7], // +z
            [4, 7, 6],
        ];
        TriMesh {
            vertices,
            triangles,
        }
    }

    /// A sphere of `radius` centred at the origin, made by subdividing an icosahedron
    /// `subdivisions` times (20·4^s triangles, vertices on the sphere, normals outward).
    /// `subdivisions` is capped at 8.
    pub fn icosphere(radius: f32, subdivisions: u32) -> TriMesh {
        let t = (1.0 + 5f64.sqrt()) / 2.0;
        let mut verts: Vec<DVec3> = [
            (-1.0, t, 0.0),
            (1.0, t, 0.0),
            (-1.0, -t, 0.0),
            (1.0, -t, 0.0),
            (0.0, -1.0, t),
            (0.0, 1.0, t),
            (0.0, -1.0, -t),
            (0.0, 1.0, -t),
            (t, 0.0, -1.0),
            (t, 0.0, 1.0),
            (-t, 0.0, -1.0),
            (-t, 0.0, 1.0),
        ]
        .iter()
        .map(|&(x, y, z)| DVec3::new(x, y, z).normalize())
        .collect();
        let mut tris: Vec<[u32; 3]> = vec![
            [0, 11, 5],
            [0, 5, 1],
            [0, 1, 7],
            [0, 7, 10],
            [0, 10, 11],
            [1, 5, 9],
            [5, 11, 4],
            [11, 10, 2],
            [10, 7, 6],
            [7, 1, 8],
            [3, 9, 4],
            [3, 4, 2],
            [3, 2, 6],
            [3, 6, 8],
            [3, 8, 9],
            [4, 9, 5],
            [2, 4, 11],
            [6, 2, 10],
            [8, 6, 7],
            [9, 8, 1],
        ];
        for _ in 0..subdivisions.min(8) {
            let mut mid: HashMap<(u32, u32), u32> = HashMap::new();
            let mut midpoint = |a: u32, b: u32, verts: &mut Vec<DVec3>| -> u32 {
                *mid.entry((a.min(b), a.max(b))).or_insert_with(|| {
                    verts.push(((verts[a as usize] + verts[b as usize]) * 0.5).normalize());
                    (verts.len() - 1) as u32
                })
            };
            let mut next = Vec::with_capacity(tris.len() * 4);
            for &[a, b, c] in &tris {
                let ab = midpoint(a, b, &mut verts);
                let bc = midpoint(b, c, &mut verts);
                let ca = midpoint(c, a, &mut verts);
                next.extend([[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
            }
            tris = next;
        }
        TriMesh {
            vertices: verts
                .iter()
                .map(|v| (*v * radius as f64).as_vec3())
                .collect(),
            triangles: tris,
        }
    }
}

/// Area of a triangle, in f64.
pub(crate) fn triangle_area_f64([a, b, c]: [Vec3; 3]) -> f64 {
    let (a, b, c) = (a.as_dvec3(), b.as_dvec3(), c.as_dvec3());
    0.5 * (b - a).cross(c - a).length()
}

/// Signed solid angle of the triangle (a, b, c) seen from the origin (Van Oosterom & Strackee
/// 1983).
fn solid_angle(a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let num = a.dot(b.cross(c));
    let den = la * lb * lc + a.dot(b) * lc + a.dot(c) * lb + b.dot(c) * la;
    2.0 * num.atan2(den)
}
