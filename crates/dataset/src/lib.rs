//! Training and evaluation data.
//!
//! This crate owns rivulet's dataset layout and everything that produces it:
//!
//! - [`random_scene`]: Liquid3D-style random scenes: 1–3 fluid bodies of random shape,
//!   scale and rotation with random initial velocities (or a block at rest in a corner), in
//!   a random box up to the dam break's, with random primitive or OBJ obstacles;
//! - [`SceneRecord`]: one simulated scene, stored as one safetensors file (positions and
//!   velocities at 50 fps, boundary particles and normals, per-particle density and
//!   viscosity, the scene's parameters as metadata) that Python reads with
//!   `safetensors.numpy.load_file` and no rivulet code;
//! - [`run_simulation`] over [`simulate_frames`]: a scene simulated into particle frames
//!   with checkpoints, the `rivulet simulate` job (frames for users and ground truth, where
//!   records are for training);
//! - [`generate`]: the `rivulet dataset` job, with a manifest of content hashes, resume
//!   after an interruption, scenes simulated in parallel, and `--shard K/N` for job arrays;
//! - [`merge`]: a sharded job's folders checked (hashes, coverage) and joined;
//! - [`scene_stats`]: per-scene container, obstacle and fast-particle statistics;
//! - [`import_splishsplash`]: a SPlisHSPlasH output folder (partio BGEO or VTK frames plus
//!   the scene's boundary OBJs) turned into a record of ours.

mod generate;
mod import;
mod merge;
pub mod random_scene;
mod record;
mod simulate;
mod stats;

pub use generate::{
    generate, DatasetOptions, GenerateReport, Manifest, ManifestEntry, ObstacleFile, Shard,
    ShardSpecError, MANIFEST, SCENE_GENERATOR,
};
pub use import::{frame_number, import_splishsplash, ImportOptions};
pub use merge::{merge, MergeReport};
pub use record::{simulate_record, DatasetError, SceneRecord, METADATA_KEY, RECORD_FORMAT};
pub use simulate::{
    resume_checkpoint, run_simulation, simulate_frames, write_solid_meshes, Checkpoint, FramesJob,
    SimulationEvent, SimulationJob, SimulationSummary, CHECKPOINT_EVERY,
};
pub use stats::{
    dataset_stats, scene_stats, stats_table, summarize, write_stats_json, SceneStats, StatsRow,
    StatsSummary, GRAVITY,
};
