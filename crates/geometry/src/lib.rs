//! rivulet-geometry turns shapes into particles (meshes, primitives, surface and volume
//! sampling), and particles back into surface meshes.
//!
//! * [`TriMesh`]: indexed triangle meshes, OBJ loading, closedness check, containment.
//! * [`Primitive`]: analytic solids (box, sphere, hemisphere, torus, spherical wedge,
//!   cylinder), each centred on its bounding box, with meshes and volumes.
//! * [`sample_primitive_volume`], [`sample_mesh_volume`]: fluid bodies on a cubic lattice
//!   (spacing 2r).
//! * [`sample_surface`]: blue-noise boundary particles with normals (Akinci et al. 2012,
//!   counted as 1.9·area/(π r²) as in DeepLagrangianFluids).
//! * [`surface_mesh`]: the other way, particles to a surface mesh for rendering
//!   (splashsurf's marching cubes), written as OBJ by [`TriMesh::to_obj`].
//!
//! Units are metres, y is up, and all randomness comes from an explicit seed.

mod error;
mod isosurface;
mod mesh;
mod primitive;
mod surface;
mod util;
mod volume;

pub use error::GeometryError;
pub use isosurface::{surface_mesh, SurfaceOptions};
pub use mesh::TriMesh;
pub use primitive::Primitive;
pub use surface::{sample_surface, surface_sample_count, SurfaceSamples};
pub use volume::{sample_mesh_volume, sample_primitive_volume};

#[cfg(test)]
mod tests;
