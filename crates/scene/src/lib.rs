//! Scenes: what a simulation starts from.
//!
//! This crate owns the TOML scene format (documented in the README) and turns a scene into
//! particles: the fluid bodies sampled at spacing 2r, and every solid (container, obstacles,
//! user meshes) sampled as Akinci boundary particles with normals pointing into the fluid.
//!
//! A scene holds a container (a box, or an OBJ already in world coordinates), static
//! obstacles (primitives or OBJ with a transform), `[[boundary]]` meshes already in world
//! coordinates, fluid bodies (primitive or closed OBJ, with transform, initial velocity,
//! density and viscosity), solver settings, a duration and a frame rate.

mod budget;
mod build;
pub mod builtin;
mod spec;

pub use budget::{ParticleEstimate, DEFAULT_PARTICLE_LIMIT, MAX_FRAMES};
pub use build::{
    Boundary, Fluid, NamedMesh, SceneBoundary, SceneParticles, SolidRef, FLUID_BOUNDARY_GAP,
    FLUID_FLUID_GAP,
};
pub use builtin::{FALLING_SHAPES, SCENES as BUILTIN_SCENES};
pub use spec::{
    BoundarySpec, ContainerSpec, FluidSpec, ObstacleSpec, Scene, SceneError, ShapeSpec,
    TransformSpec,
};
