//! From a scene description to particles.

use glam::{Affine3A, Vec3};
use rivulet_geometry::{
    sample_mesh_volume, sample_primitive_volume, sample_surface, Primitive, TriMesh,
};
use rivulet_neighbors::CellList;
use rivulet_sph::FluidInit;

use crate::spec::{Scene, SceneError, ShapeSpec, TransformSpec};

/// Fluid particles closer than this many radii to a boundary particle are dropped. A
/// single layer of Akinci boundary particles adds about 0.3 ρ0 to a fluid particle 2r
/// from the wall and 0.65 ρ0 at r, so fluid sampled right against a wall would start
/// compressed by tens of percent and explode off it; SPlisHSPlasH's fluid blocks keep a
/// gap of 2r for the same reason.
pub const FLUID_BOUNDARY_GAP: f32 = 1.8;

/// Particles of a later fluid body closer than this many radii to an earlier body's are
/// dropped, so that overlapping bodies do not start compressed.
pub const FLUID_FLUID_GAP: f32 = 1.8;

/// Fluid particles, one entry per particle.
#[derive(Clone, Debug, Default)]
pub struct Fluid {
    pub positions: Vec<Vec3>,
    pub velocities: Vec<Vec3>,
    pub rest_density: Vec<f32>,
    pub viscosity: Vec<f32>,
    /// Index of the `[[fluid]]` body each particle came from.
    pub body: Vec<u32>,
}

/// Static boundary particles with normals pointing into the fluid.
#[derive(Clone, Debug, Default)]
pub struct Boundary {
    pub positions: Vec<Vec3>,
    pub normals: Vec<Vec3>,
}

/// A scene turned into particles.
#[derive(Clone, Debug)]
pub struct SceneParticles {
    pub fluid: Fluid,
    pub boundary: Boundary,
    /// The container's axis-aligned bounds: a particle outside them has escaped.
    pub bounds: (Vec3, Vec3),
    /// Fluid particles dropped because they started inside an obstacle.
    pub dropped_in_obstacles: usize,
    /// Fluid particles dropped because they started too close to a boundary or another body.
    pub dropped_too_close: usize,
}

impl SceneParticles {
    /// The solver's initial state.
    pub fn fluid_init(&self) -> FluidInit {
        FluidInit {
            positions: self.fluid.positions.clone(),
            velocities: self.fluid.velocities.clone(),
            rest_density: self.fluid.rest_density.clone(),
            viscosity: self.fluid.viscosity.clone(),
        }
    }

    /// How many of `positions` lie outside the container's bounds.
    pub fn count_outside(&self, positions: &[Vec3]) -> usize {
        count_outside(self.bounds, positions)
    }
}

/// Whether `p` lies outside the box `bounds`.
fn outside((min, max): (Vec3, Vec3), p: Vec3) -> bool {
    p.cmplt(min).any() || p.cmpgt(max).any()
}

/// How many of `positions` lie outside the box `bounds`.
fn count_outside(bounds: (Vec3, Vec3), positions: &[Vec3]) -> usize {
    positions.iter().filter(|p| outside(bounds, **p)).count()
}

/// The static part of a scene.
pub struct SceneBoundary {
    pub boundary: Boundary,
    /// The container's axis-aligned bounds.
    pub bounds: (Vec3, Vec3),
    /// The obstacles, for inside tests.
    pub solids: Vec<SolidRef>,
}

impl SceneBoundary {
    /// How many of `positions` lie outside the container's bounds or inside an obstacle.
    pub fn count_penetrations(&self, positions: &[Vec3]) -> usize {
        positions
            .iter()
            .filter(|p| outside(self.bounds, **p) || self.solids.iter().any(|s| s.contains(**p)))
            .count()
    }
}

/// A solid surface named by its scene table (`[container]`, `obstacle[0]`, ...).
pub type NamedMesh = (String, TriMesh);

/// A solid that fluid must not start inside.
enum Solid {
    Primitive {
        shape: Primitive,
        to_local: Affine3A,
    },
    Mesh(TriMesh),
}

impl Solid {
    fn contains(&self, p: Vec3) -> bool {
        match self {
            Solid::Primitive { shape, to_local } => {
                shape.contains_local(to_local.transform_point3(p))
            }
            Solid::Mesh(m) => m.contains(p),
        }
    }
}

/// Tessellation of primitive obstacles: fine enough that the facets deviate from the true
/// surface by well under a particle radius for obstacles up to a few metres.
fn segments_for(p: &Primitive, r: f32) -> usize {
    let (min, max) = p.local_aabb();
    let extent = (max - min).max_element();
    ((std::f32::consts::PI * extent / (2.0 * r)).ceil() as usize).clamp(16, 256)
}

impl Scene {
    fn load_mesh(&self, what: &str, path: &std::path::Path) -> Result<TriMesh, SceneError> {
        TriMesh::load_obj(&self.resolve(path)).map_err(|e| self.geometry(what, e))
    }

    pub(crate) fn shape_mesh(
        &self,
        what: &str,
        shape: &ShapeSpec,
        t: &TransformSpec,
    ) -> Result<TriMesh, SceneError> {
        let path = shape.mesh.as_ref().expect("mesh shape");
        let mesh = self.load_mesh(what, path)?;
        let to_world = t.rigid() * Affine3A::from_scale(Vec3::splat(t.scale));
        Ok(mesh.transformed(&to_world))
    }

    /// The scene's solids: boundary particles, the container's bounds and the obstacles.
    pub fn build_boundary(&self) -> Result<SceneBoundary, SceneError> {
        self.check_particle_budget()?;
        let (meshes, bounds, solids) = self.solid_meshes()?;
        let r = self.solver.particle_radius;
        let mut boundary = Boundary::default();
        for (k, (what, mesh)) in meshes.iter().enumerate() {
            if mesh.triangles.is_empty() {
                return Err(self.invalid(what, "mesh has no triangles"));
            }
            let s = sample_surface(mesh, r, self.seed.wrapping_add(k as u64));
            boundary.positions.extend(s.positions);
            boundary.normals.extend(s.normals);
        }
        Ok(SceneBoundary {
            boundary,
            bounds,
            solids,
        })
    }

    /// The scene's solid surfaces in world coordinates, named by table (`[container]`,
    /// `obstacle[0]`, ...), with normals pointing into the fluid; and the container's bounds.
    /// The renderer draws these.
    pub fn meshes(&self) -> Result<(Vec<NamedMesh>, (Vec3, Vec3)), SceneError> {
        let (meshes, bounds, _) = self.solid_meshes()?;
        Ok((meshes, bounds))
    }

    #[allow(clippy::type_complexity)]
    fn solid_meshes(&self) -> Result<(Vec<NamedMesh>, (Vec3, Vec3), Vec<SolidRef>), SceneError> {
        let r = self.solver.particle_radius;
        let mut meshes: Vec<NamedMesh> = Vec::new();
        let bounds = match self.container_bounds_spec()? {
            Some((min, max)) => {
                meshes.push(("[container]".into(), TriMesh::box_mesh(min, max).flipped()));
                (min, max)
            }
            None => {
                let path = self.container.mesh.as_ref().expect("validated");
                let mut mesh = self.load_mesh("[container]", path)?;
                // A closed container mesh with outward normals is flipped so that its
                // normals face the fluid inside.
                if mesh.check_closed("[container]").is_ok() && mesh.signed_volume() > 0.0 {
                    mesh = mesh.flipped();
                }
                let b = mesh.aabb();
                meshes.push(("[container]".into(), mesh));
                b
            }
        };
        let mut solids = Vec::new();
        for (i, o) in self.obstacles.iter().enumerate() {
            let what = format!("obstacle[{i}]");
            if o.shape.mesh.is_some() {
                let mut mesh = self.shape_mesh(&what, &o.shape, &o.transform)?;
                if mesh.check_closed(&what).is_ok() {
                    if mesh.signed_volume() < 0.0 {
                        mesh = mesh.flipped();
                    }
                    solids.push(SolidRef(Solid::Mesh(mesh.clone())));
                }
                meshes.push((what, mesh));
            } else {
                let p = self.primitive_scaled(&what, &o.shape, o.transform.scale)?;
                let rigid = o.transform.rigid();
                let mesh = p.to_mesh(segments_for(&p, r)).transformed(&rigid);
                solids.push(SolidRef(Solid::Primitive {
                    shape: p,
                    to_local: rigid.inverse(),
                }));
                meshes.push((what, mesh));
            }
        }
        for (i, b) in self.boundaries.iter().enumerate() {
            let what = format!("boundary[{i}]");
            let mesh = self.load_mesh(&what, &b.mesh)?;
            meshes.push((what, mesh));
        }
        Ok((meshes, bounds, solids))
    }

    /// Samples the whole scene; an error when it has no fluid body (use
    /// [`Scene::build_boundary`] for the solids alone).
    pub fn build(&self) -> Result<SceneParticles, SceneError> {
        if self.fluids.is_empty() {
            return Err(self.invalid(
                "[[fluid]]",
                "the scene has no fluid body (it describes only the solids; give the fluid as particles, e.g. --init STATE.ply)",
            ));
        }
        let r = self.solver.particle_radius;
        let spacing = 2.0 * r;
        let SceneBoundary {
            boundary,
            bounds,
            solids,
        } = self.build_boundary()?;
        let boundary_cells = (!boundary.positions.is_empty())
            .then(|| CellList::new(&boundary.positions, FLUID_BOUNDARY_GAP * r));
        let mut fluid = Fluid::default();
        let mut dropped_in_obstacles = 0;
        let mut dropped_too_close = 0;
        let mut scratch = Vec::new();
        for (i, f) in self.fluids.iter().enumerate() {
            let what = format!("fluid[{i}]");
            let points = if f.shape.mesh.is_some() {
                let mesh = self.shape_mesh(&what, &f.shape, &f.transform)?;
                sample_mesh_volume(&mesh, spacing).map_err(|e| self.geometry(&what, e))?
            } else {
                let p = self.primitive_scaled(&what, &f.shape, f.transform.scale)?;
                sample_primitive_volume(&p, &f.transform.rigid(), spacing)
            };
            if points.is_empty() {
                return Err(self.invalid(&what, format!("holds no particle at spacing {spacing} m: it is smaller than the particle size")));
            }
            let (min, max) = bounds;
            let outside = count_outside(bounds, &points);
            if outside > 0 {
                return Err(self.invalid(
                    &what,
                    format!("{outside} of its {} particles lie outside the container (bounds {min} to {max})", points.len()),
                ));
            }
            let earlier = (!fluid.positions.is_empty())
                .then(|| CellList::new(&fluid.positions, FLUID_FLUID_GAP * r));
            let before = points.len();
            let mut kept = Vec::with_capacity(points.len());
            for p in points {
                if solids.iter().any(|s| s.0.contains(p)) {
                    dropped_in_obstacles += 1;
                    continue;
                }
                scratch.clear();
                if let Some(c) = &boundary_cells {
                    c.query(p, FLUID_BOUNDARY_GAP * r, &mut scratch);
                }
                if let Some(c) = &earlier {
                    c.query(p, FLUID_FLUID_GAP * r, &mut scratch);
                }
                if !scratch.is_empty() {
                    dropped_too_close += 1;
                    continue;
                }
                kept.push(p);
            }
            if kept.is_empty() {
                return Err(self.invalid(
                    &what,
                    format!("all {before} of its particles start inside a solid or against a wall"),
                ));
            }
            let n = kept.len();
            fluid.positions.extend(kept);
            fluid
                .velocities
                .extend(std::iter::repeat_n(Vec3::from(f.velocity), n));
            fluid.rest_density.extend(std::iter::repeat_n(f.density, n));
            fluid.viscosity.extend(std::iter::repeat_n(f.viscosity, n));
            fluid.body.extend(std::iter::repeat_n(i as u32, n));
        }
        Ok(SceneParticles {
            fluid,
            boundary,
            bounds,
            dropped_in_obstacles,
            dropped_too_close,
        })
    }
}

/// A solid obstacle of a built scene (opaque).
pub struct SolidRef(Solid);

impl SolidRef {
    /// Whether `p` lies inside the obstacle.
    pub fn contains(&self, p: Vec3) -> bool {
        self.0.contains(p)
    }
}
