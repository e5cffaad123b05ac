//! Training and evaluation data.
//!
//! This crate owns rivulet's dataset layout and everything that produces it:
//!
//! - [`random_scene`]: Liquid3D-style random scenes (DESIGN.md §3): 1–3 fluid bodies of
//!   random shape, scale and rotation with random initial velocities, in a random box;
//! - [`SceneRecord`]: one simulated scene, stored as one safetensors file (positions and
//!   velocities at 50 fps, boundary particles and normals, per-particle density and
//!   viscosity, the scene's parameters as metadata) that Python reads with
//!   `safetensors.numpy.load_file` and no rivulet code;
//! - [`generate`]: the `rivulet dataset` job, with a manifest of content hashes, resume
//!   after an interruption, and scenes simulated in parallel;
//! - [`import_splishsplash`]: a SPlisHSPlasH output folder (partio BGEO or VTK frames plus
//!   the scene's boundary OBJs) turned into a record of ours.

mod generate;
mod import;
pub mod random_scene;
mod record;

pub use generate::{generate, DatasetOptions, Manifest, ManifestEntry, MANIFEST};
pub use import::{frame_number, import_splishsplash, ImportOptions};
pub use record::{simulate_record, DatasetError, SceneRecord, METADATA_KEY, RECORD_FORMAT};
