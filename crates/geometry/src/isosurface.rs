//! Surface meshes of particle sets, for rendering in Blender, Houdini or ParaView:
//! marching cubes over the SPH density of the particles, by `splashsurf_lib` (as the
//! `splashsurf reconstruct` command does for SPlisHSPlasH output).

use glam::Vec3;
use splashsurf_lib::nalgebra::Vector3;

use crate::{GeometryError, TriMesh};

/// How [`surface_mesh`] meshes a particle set. Lengths are multiples of the particle radius,
/// as the `splashsurf` command line gives them.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SurfaceOptions {
    /// The kernel's compact support radius (splashsurf's 2 × smoothing length).
    pub support_radius: f32,
    /// The marching-cubes cell edge.
    pub cube_size: f32,
    /// The iso level, as a fraction of the rest density.
    pub iso_threshold: f32,
}

impl Default for SurfaceOptions {
    /// splashsurf's documented settings for SPlisHSPlasH particles: smoothing length 2r
    /// (support 4r), cells of 0.75r, iso level 0.6.
    fn default() -> Self {
        Self {
            support_radius: 4.0,
            cube_size: 0.75,
            iso_threshold: 0.6,
        }
    }
}

/// The surface mesh of particles of radius `r` at `positions` (closed, wound outwards). An
/// empty set gives an empty mesh.
pub fn surface_mesh(
    positions: &[[f32; 3]],
    r: f32,
    opts: &SurfaceOptions,
) -> Result<TriMesh, GeometryError> {
    let bad = |message: String| GeometryError::InvalidParameter {
        what: "surface mesh".into(),
        message,
    };
    if !(r.is_finite() && r > 0.0) {
        return Err(bad(format!(
            "the particle radius must be positive, got {r}"
        )));
    }
    for (name, v) in [
        ("support radius", opts.support_radius),
        ("cube size", opts.cube_size),
        ("iso threshold", opts.iso_threshold),
    ] {
        if !(v.is_finite() && v > 0.0) {
            return Err(bad(format!("the {name} must be positive, got {v}")));
        }
    }
    if let Some(i) = positions
        .iter()
        .position(|p| !p.iter().all(|c| c.is_finite()))
    {
        return Err(bad(format!(
            "particle {i} is not finite: {:?}",
            positions[i]
        )));
    }
    if positions.is_empty() {
        return Ok(TriMesh::new(Vec::new(), Vec::new()));
    }
    let points: Vec<Vector3<f32>> = positions
        .iter()
        .map(|p| Vector3::new(p[0], p[1], p[2]))
        .collect();
    let mut params =
        splashsurf_lib::Parameters::new_relative(r, opts.support_radius, opts.cube_size);
    params.iso_surface_threshold = opts.iso_threshold;
    // Callers mesh many frames at once, one frame per thread.
    params.enable_multi_threading = false;
    let surface = splashsurf_lib::reconstruct_surface::<i64, f32>(&points, &params)
        .map_err(|e| bad(e.to_string()))?;
    let mesh = &surface.mesh;
    let vertices: Vec<Vec3> = mesh
        .vertices
        .iter()
        .map(|v| Vec3::new(v.x, v.y, v.z))
        .collect();
    let triangles = mesh
        .triangles
        .iter()
        .map(|t| {
            let [a, b, c] =
                t.map(|i| u32::try_from(i).map_err(|_| bad("more than 2³² vertices".into())));
            Ok([a?, b?, c?])
        })
        .collect::<Result<Vec<_>, GeometryError>>()?;
    Ok(TriMesh::new(vertices, triangles))
}

impl TriMesh {
    /// The mesh as Wavefront OBJ text (`v` and 1-based `f` lines), which every DCC tool reads.
    /// Written by hand: tobj only reads, and the text is two lines of format.
    pub fn to_obj(&self) -> String {
        use std::fmt::Write;
        let mut s = String::with_capacity(32 * (self.vertices.len() + self.triangles.len()));
        s.push_str("# rivulet mesh\n");
        for v in &self.vertices {
            let _ = writeln!(s, "v {} {} {}", v.x, v.y, v.z);
        }
        for t in &self.triangles {
            let _ = writeln!(s, "f {} {} {}", t[0] + 1, t[1] + 1, t[2] + 1);
        }
        s
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Particles on the 2r lattice inside a ball of radius `radius` around `c`.
    fn ball(c: Vec3, radius: f32, r: f32) -> Vec<[f32; 3]> {
        let n = (radius / (2.0 * r)).ceil() as i32;
        let mut v = Vec::new();
        for i in -n..=n {
            for j in -n..=n {
                for k in -n..=n {
                    let p = c + Vec3::new(i as f32, j as f32, k as f32) * 2.0 * r;
                    if (p - c).length() <= radius {
                        v.push(p.to_array());
                    }
                }
            }
        }
        v
    }

    #[test]
    fn a_ball_of_particles_gives_a_closed_sphere_of_its_volume() {
        let (c, radius, r) = (Vec3::new(0.3, 0.5, -0.2), 0.3, 0.025);
        let pts = ball(c, radius, r);
        let mesh = surface_mesh(&pts, r, &SurfaceOptions::default()).unwrap();
        mesh.check_closed("the ball's surface").unwrap();
        // Outward winding: a positive volume, close to the particles' own volume N·(2r)³
        // (the iso level 0.6 puts the surface near the outer particles' half-spacing).
        let volume = mesh.signed_volume();
        let particles = pts.len() as f64 * (2.0 * r as f64).powi(3);
        assert!(
            (volume / particles - 1.0).abs() < 0.15,
            "mesh volume {volume} against the particles' {particles}"
        );
        // Every vertex lies near the ball's boundary (brute force over the vertices).
        for v in &mesh.vertices {
            let d = (*v - c).length();
            assert!((d - radius).abs() < 2.5 * r, "vertex at distance {d}");
        }
    }

    #[test]
    fn obj_text_reads_back_as_the_same_mesh() {
        let pts = ball(Vec3::ZERO, 0.12, 0.025);
        let mesh = surface_mesh(&pts, 0.025, &SurfaceOptions::default()).unwrap();
        let back =
            TriMesh::parse_obj(mesh.to_obj().as_bytes(), std::path::Path::new("s.obj")).unwrap();
        // The reader may renumber vertices; every triangle's corners come back exactly.
        assert_eq!(back.triangles.len(), mesh.triangles.len());
        let corners = |m: &TriMesh| {
            (0..m.triangles.len())
                .map(|t| m.triangle(t))
                .collect::<Vec<_>>()
        };
        assert!(
            corners(&back) == corners(&mesh),
            "the OBJ text changed the mesh"
        );
    }

    #[test]
    fn bad_input_is_refused_and_nothing_gives_nothing() {
        let o = SurfaceOptions::default();
        assert!(surface_mesh(&[[0.0, f32::NAN, 0.0]], 0.025, &o)
            .unwrap_err()
            .to_string()
            .contains("particle 0"));
        assert!(surface_mesh(&[], -1.0, &o).is_err());
        let zero = SurfaceOptions {
            cube_size: 0.0,
            ..o
        };
        assert!(surface_mesh(&[[0.0; 3]], 0.025, &zero).is_err());
        let empty = surface_mesh(&[], 0.025, &o).unwrap();
        assert!(empty.vertices.is_empty() && empty.triangles.is_empty());
    }
}
