//! Particle sets and their file formats.
//!
//! This crate owns the in-memory particle set ([`ParticleSet`]) that every other stage
//! passes around, and reading and writing it in the formats graphics and simulation
//! people use:
//!
//! - PLY (binary little-endian write; binary and ASCII read), vertex `x y z`, optional
//!   `vx vy vz`, `density`, `viscosity`;
//! - VTK XML `.vtu` frames plus a `.pvd` series for ParaView;
//! - Houdini BGEO (partio's uncompressed or gzipped BGEO v5, big-endian), read and write;
//! - SPlisHSPlasH's legacy binary big-endian `.vtk` exports (read, and write in the same
//!   layout); other legacy `.vtk` particle files (ASCII, `double`, VTK 5 cells) are read too.
//!
//! Readers of SPlisHSPlasH exports sort particles by their `id` attribute, because
//! SPlisHSPlasH reorders particles every frame.
//!
//! All writers go through [`atomic_write`], so an interrupted write never leaves a
//! half-written file in place of a good one. Output folders are taken through
//! [`output`]: one job per folder ([`OutputLock`]), never clearing a user's data, and
//! `--resume` only where a job started.

pub mod atomic;
pub mod error;
pub mod formats;
pub mod lock;
pub mod output;
mod set;

pub use atomic::{atomic_write, write_json};
pub use error::FormatError;
pub use formats::{frame_files, read_particles, write_particles, FrameFormat, FrameWriter};
pub use lock::{LockError, OutputLock};
pub use set::ParticleSet;
