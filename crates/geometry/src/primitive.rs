//! Analytic solid primitives ([`Primitive`]): parameter checks, inside tests, bounds,
//! volumes and closed triangle meshes of each shape.
//!
//! Frame convention: every primitive's local frame has the centre of its axis-aligned bounding
//! box at the origin, with y up and the axis of revolution (where there is one) along y. So a
//! hemisphere's flat face is at y = −R/2 and its top at +R/2.

use std::f32::consts::PI;

use glam::Vec3;
use serde::{Deserialize, Serialize};

use crate::{GeometryError, TriMesh};

/// A solid shape in its local frame (see the module docs for the frame convention).
///
/// Deserialises from e.g. `{ "shape": "sphere", "radius": 0.3 }` or, in TOML,
/// `shape = "spherical_wedge"`, `radius = 0.4`, `angle_deg = 90`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(tag = "shape", rename_all = "snake_case")]
pub enum Primitive {
    /// An axis-aligned box with edge lengths `size` (x, y, z).
    Box {
        /// Edge lengths along x, y and z.
        size: [f32; 3],
    },
    /// A ball.
    Sphere {
        /// Radius.
        radius: f32,
    },
    /// The upper half of a ball (dome up, flat face down, at local y = −R/2).
    Hemisphere {
        /// Radius.
        radius: f32,
    },
    /// A ring torus lying flat: its axis of symmetry is y.
    Torus {
        /// Distance from the axis to the centre of the tube.
        major_radius: f32,
        /// Radius of the tube (smaller than `major_radius`).
        minor_radius: f32,
    },
    /// An "orange segment": the part of a ball whose azimuth about the y axis,
    /// φ = atan2(z, x) in [0, 360°) measured from +x towards +z (before centring the bounding
    /// box), lies in [0, `angle_deg`).
    SphericalWedge {
        /// Radius of the ball.
        radius: f32,
        /// Opening angle in degrees, in (0, 360].
        angle_deg: f32,
    },
    /// A solid circular cylinder with axis y.
    Cylinder {
        /// Radius.
        radius: f32,
        /// Length along y.
        height: f32,
    },
}

fn positive(what: &str, name: &str, v: f32) -> Result<(), GeometryError> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(GeometryError::InvalidParameter {
            what: what.to_string(),
            message: format!("{name} must be positive and finite, got {v}"),
        })
    }
}

impl Primitive {
    /// A short name of the shape, used in error messages ("sphere", "spherical_wedge", ...).
    pub fn name(&self) -> &'static str {
        match self {
            Primitive::Box { .. } => "box",
            Primitive::Sphere { .. } => "sphere",
            Primitive::Hemisphere { .. } => "hemisphere",
            Primitive::Torus { .. } => "torus",
            Primitive::SphericalWedge { .. } => "spherical_wedge",
            Primitive::Cylinder { .. } => "cylinder",
        }
    }

    /// Checks the parameters: sizes positive and finite, `minor_radius < major_radius`,
    /// `0 < angle_deg ≤ 360`.
    pub fn validate(&self) -> Result<(), GeometryError> {
        let what = format!("{} primitive", self.name());
        match *self {
            Primitive::Box { size } => {
                for (axis, v) in ["size[0] (x)", "size[1] (y)", "size[2] (z)"]
                    .iter()
                    .zip(size)
                {
                    positive(&what, axis, v)?;
                }
                Ok(())
            }
            Primitive::Sphere { radius } | Primitive::Hemisphere { radius } => {
                positive(&what, "radius", radius)
            }
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => {
                positive(&what, "major_radius", major_radius)?;
                positive(&what, "minor_radius", minor_radius)?;
                if minor_radius >= major_radius {
                    return Err(GeometryError::InvalidParameter {
                        what,
                        message: format!(
                            "minor_radius ({minor_radius}) must be smaller than major_radius \
                             ({major_radius})"
                        ),
                    });
                }
                Ok(())
            }
            Primitive::SphericalWedge { radius, angle_deg } => {
                positive(&what, "radius", radius)?;
                if !(angle_deg > 0.0 && angle_deg <= 360.0) {
                    return Err(GeometryError::InvalidParameter {
                        what,
                        message: format!("angle_deg must be in (0, 360], got {angle_deg}"),
                    });
                }
                Ok(())
            }
            Primitive::Cylinder { radius, height } => {
                positive(&what, "radius", radius)?;
                positive(&what, "height", height)
            }
        }
    }

    /// Bounding box in the "natural" frame: ball centres, torus centre and cylinder centre at
    /// the origin, hemisphere flat face on y = 0.
    fn natural_aabb(&self) -> (Vec3, Vec3) {
        match *self {
            Primitive::Box { size } => {
                let h = Vec3::from(size) * 0.5;
                (-h, h)
            }
            Primitive::Sphere { radius } => (Vec3::splat(-radius), Vec3::splat(radius)),
            Primitive::Hemisphere { radius } => (
                Vec3::new(-radius, 0.0, -radius),
                Vec3::new(radius, radius, radius),
            ),
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => {
                let r = major_radius + minor_radius;
                (
                    Vec3::new(-r, -minor_radius, -r),
                    Vec3::new(r, minor_radius, r),
                )
            }
            Primitive::SphericalWedge { radius, angle_deg } => {
                // The xz projection is the circular sector of angles [0, angle]: its bounds come
                // from the apex, the two end directions and any axis direction inside.
                let a = angle_deg.to_radians();
                let mut pts = vec![
                    (0.0, 0.0),
                    (radius, 0.0),
                    (radius * a.cos(), radius * a.sin()),
                ];
                for (deg, p) in [
                    (90.0, (0.0, radius)),
                    (180.0, (-radius, 0.0)),
                    (270.0, (0.0, -radius)),
                ] {
                    if deg <= angle_deg {
                        pts.push(p);
                    }
                }
                let (mut lo, mut hi) = (Vec3::new(0.0, -radius, 0.0), Vec3::new(0.0, radius, 0.0));
                for (x, z) in pts {
                    lo.x = lo.x.min(x);
                    lo.z = lo.z.min(z);
                    hi.x = hi.x.max(x);
                    hi.z = hi.z.max(z);
                }
                (lo, hi)
            }
            Primitive::Cylinder { radius, height } => {
                let h = Vec3::new(radius, height * 0.5, radius);
                (-h, h)
            }
        }
    }

    /// Where the local origin (the bounding-box centre) lies in the natural frame.
    fn natural_center(&self) -> Vec3 {
        let (lo, hi) = self.natural_aabb();
        (lo + hi) * 0.5
    }

    /// Axis-aligned bounding box `(min, max)` in the local frame (so `min = −max`).
    pub fn local_aabb(&self) -> (Vec3, Vec3) {
        let (lo, hi) = self.natural_aabb();
        let h = (hi - lo) * 0.5;
        (-h, h)
    }

    /// Whether the local-frame point `p` is inside the solid (boundary included).
    pub fn contains_local(&self, p: Vec3) -> bool {
        let q = p + self.natural_center();
        match *self {
            Primitive::Box { size } => {
                let h = Vec3::from(size) * 0.5;
                q.abs().cmple(h).all()
            }
            Primitive::Sphere { radius } => q.length_squared() <= radius * radius,
            Primitive::Hemisphere { radius } => q.y >= 0.0 && q.length_squared() <= radius * radius,
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => {
                let rho = (q.x * q.x + q.z * q.z).sqrt() - major_radius;
                rho * rho + q.y * q.y <= minor_radius * minor_radius
            }
            Primitive::SphericalWedge { radius, angle_deg } => {
                if q.length_squared() > radius * radius {
                    return false;
                }
                if angle_deg >= 360.0 || (q.x == 0.0 && q.z == 0.0) {
                    return true;
                }
                let mut phi = q.z.atan2(q.x);
                if phi < 0.0 {
                    phi += 2.0 * PI;
                }
                phi < angle_deg.to_radians()
            }
            Primitive::Cylinder { radius, height } => {
                q.x * q.x + q.z * q.z <= radius * radius && q.y.abs() <= height * 0.5
            }
        }
    }

    /// Analytic volume.
    pub fn volume(&self) -> f32 {
        match *self {
            Primitive::Box { size } => size[0] * size[1] * size[2],
            Primitive::Sphere { radius } => 4.0 / 3.0 * PI * radius.powi(3),
            Primitive::Hemisphere { radius } => 2.0 / 3.0 * PI * radius.powi(3),
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => 2.0 * PI * PI * major_radius * minor_radius * minor_radius,
            Primitive::SphericalWedge { radius, angle_deg } => {
                4.0 / 3.0 * PI * radius.powi(3) * angle_deg / 360.0
            }
            Primitive::Cylinder { radius, height } => PI * radius * radius * height,
        }
    }

    /// A closed, outward-facing triangle mesh of the shape in its local frame. `segments` is
    /// the number of subdivisions of a full turn about the y axis (clamped to 3..=4096); curved
    /// profiles use a matching angular step. Vertices lie on the true surface. A box ignores
    /// `segments` (12 triangles). Invalid parameters give a mesh of whatever they describe;
    /// call [`validate`](Primitive::validate) first.
    pub fn to_mesh(&self, segments: usize) -> TriMesh {
        let seg = segments.clamp(3, 4096);
        let mut mesh = match *self {
            Primitive::Box { size } => {
                let h = Vec3::from(size) * 0.5;
                return TriMesh::box_mesh(-h, h);
            }
            Primitive::Sphere { radius } => {
                revolve(&semicircle(radius, (seg / 2).max(2)), false, seg, 360.0)
            }
            Primitive::Hemisphere { radius } => {
                // Centre of the flat face, its rim, then the quarter arc up to the pole.
                let q = (seg / 4).max(1);
                let mut profile = vec![[0.0, 0.0]];
                for k in 0..=q {
                    let (s, c) = (PI / 2.0 * k as f32 / q as f32).sin_cos();
                    profile.push([radius * c, radius * s]);
                }
                *profile.last_mut().expect("profile is not empty") = [0.0, radius];
                revolve(&profile, false, seg, 360.0)
            }
            Primitive::Torus {
                major_radius,
                minor_radius,
            } => {
                let profile: Vec<[f32; 2]> = (0..seg)
                    .map(|k| {
                        let (s, c) = (2.0 * PI * k as f32 / seg as f32).sin_cos();
                        [major_radius + minor_radius * c, minor_radius * s]
                    })
                    .collect();
                revolve(&profile, true, seg, 360.0)
            }
            Primitive::SphericalWedge { radius, angle_deg } => {
                let n_az = ((seg as f32 * angle_deg / 360.0).ceil() as usize).max(1);
                revolve(
                    &semicircle(radius, (seg / 2).max(2)),
                    false,
                    n_az,
                    angle_deg,
                )
            }
            Primitive::Cylinder { radius, height } => {
                let h = height * 0.5;
                let profile = [[0.0, -h], [radius, -h], [radius, h], [0.0, h]];
                revolve(&profile, false, seg, 360.0)
            }
        };
        let c = self.natural_center();
        for v in &mut mesh.vertices {
            *v -= c;
        }
        mesh
    }
}

/// Meridian of a ball from the south pole to the north pole, `m` steps, as (ρ, y).
fn semicircle(radius: f32, m: usize) -> Vec<[f32; 2]> {
    let mut p: Vec<[f32; 2]> = (0..=m)
        .map(|k| {
            let (s, c) = (PI * k as f32 / m as f32).sin_cos();
            [radius * s, -radius * c]
        })
        .collect();
    p[0] = [0.0, -radius];
    p[m] = [0.0, radius];
    p
}

/// Surface of revolution about y of a profile given as (ρ, y) points, counter-clockwise
/// around the solid in the (ρ, y) half plane (then the faces point outward).
///
/// * `closed_loop`: the profile is a loop off the axis (torus); otherwise it starts and ends on
///   the axis (ρ = 0), and those ends become single pole vertices.
/// * `sweep_deg`: the azimuth range [0, sweep] with φ = atan2(z, x), in `n_az` steps. Below 360
///   an open profile gets two flat caps (at φ = 0 and φ = sweep), fanned from the middle of the
///   axis segment between the poles, so the result is still closed (spherical wedge).
fn revolve(profile: &[[f32; 2]], closed_loop: bool, n_az: usize, sweep_deg: f32) -> TriMesh {
    let full = sweep_deg >= 360.0;
    let sweep = if full {
        2.0 * PI
    } else {
        sweep_deg.to_radians()
    };
    let ring_len = if full { n_az } else { n_az + 1 };
    let m = profile.len();
    let is_pole = |i: usize| !closed_loop && (i == 0 || i == m - 1);
    let mut vertices = Vec::new();
    let mut row_start = Vec::with_capacity(m);
    for (i, &[rho, y]) in profile.iter().enumerate() {
        row_start.push(vertices.len() as u32);
        if is_pole(i) {
            vertices.push(Vec3::new(0.0, y, 0.0));
        } else {
            for j in 0..ring_len {
                let (s, c) = (sweep * j as f32 / n_az as f32).sin_cos();
                vertices.push(Vec3::new(rho * c, y, rho * s));
            }
        }
    }
    let vid = |i: usize, j: usize| -> u32 {
        if is_pole(i) {
            row_start[i]
        } else if full {
            row_start[i] + (j % n_az) as u32
        } else {
            row_start[i] + j as u32
        }
    };
    let mut triangles = Vec::new();
    let n_rows = if closed_loop { m } else { m - 1 };
    for i in 0..n_rows {
        let i1 = (i + 1) % m;
        for j in 0..n_az {
            let (a, b, c, d) = (vid(i, j), vid(i1, j), vid(i1, j + 1), vid(i, j + 1));
            if is_pole(i) {
                triangles.push([a, b, c]);
            } else if is_pole(i1) {
                triangles.push([a, b, d]);
            } else {
                triangles.push([a, b, c]);
                triangles.push([a, c, d]);
            }
        }
    }
    if !full && !closed_loop {
        let yc = 0.5 * (profile[0][1] + profile[m - 1][1]);
        let centre = vertices.len() as u32;
        vertices.push(Vec3::new(0.0, yc, 0.0));
        for k in 0..m - 1 {
            // At φ = 0 the outward side is −φ, at φ = sweep it is +φ.
            triangles.push([centre, vid(k + 1, 0), vid(k, 0)]);
            triangles.push([centre, vid(k, n_az), vid(k + 1, n_az)]);
        }
    }
    TriMesh {
        vertices,
        triangles,
    }
}
