//! One simulated scene on disk: a safetensors file with the trajectories, the boundary and
//! the scene's parameters. Layout (all little-endian):
//!
//! | tensor | dtype | shape |
//! |---|---|---|
//! | `positions` | F32 | [frames, particles, 3] |
//! | `velocities` | F32 | [frames, particles, 3] |
//! | `boundary_positions` | F32 | [boundary, 3] |
//! | `boundary_normals` | F32 | [boundary, 3] (unit, pointing into the fluid) |
//! | `rest_density` | F32 | [particles] (kg/m³) |
//! | `viscosity` | F32 | [particles] (kinematic, m²/s) |
//!
//! Metadata: one safetensors metadata entry, `rivulet`, holding a JSON object of strings:
//! `format`, `name`, `fps`, `particle_radius`, `frames`, `particles`, `scene_toml` (the
//! full scene), `density` and `viscosity` (per scene, when uniform), `solver_stats`
//! (JSON) and `source`. In Python:
//!
//! ```python
//! from safetensors.numpy import load_file
//! from safetensors import safe_open
//! import json
//! arrays = load_file("scene_0000.safetensors")          # positions: (frames, n, 3)
//! meta = json.loads(safe_open("scene_0000.safetensors", "np").metadata()["rivulet"])
//! ```

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use glam::Vec3;
use rivulet_particles::{atomic_write, FormatError};
use rivulet_scene::{Scene, SceneError};
use rivulet_sph::{run_frames, Dfsph, RunError, SolverError};
use safetensors::tensor::{Dtype, SafeTensors, TensorView};

/// The safetensors metadata key under which a record keeps its metadata (a JSON object).
pub const METADATA_KEY: &str = "rivulet";

/// The `format` metadata value of a scene record.
pub const RECORD_FORMAT: &str = "rivulet-scene-record/1";

#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error(transparent)]
    Scene(#[from] SceneError),
    #[error(transparent)]
    Lock(#[from] rivulet_particles::LockError),
    #[error(transparent)]
    Format(#[from] FormatError),
    #[error("{scene}: {source}")]
    Solver {
        scene: String,
        #[source]
        source: SolverError,
    },
}

impl DatasetError {
    pub(crate) fn io(path: &Path, source: std::io::Error) -> Self {
        Self::Io {
            path: path.to_path_buf(),
            source,
        }
    }
    pub(crate) fn invalid(path: &Path, message: impl Into<String>) -> Self {
        Self::Invalid {
            path: path.to_path_buf(),
            message: message.into(),
        }
    }
}

/// A simulated scene: trajectories sampled at `fps`, plus its static boundary.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SceneRecord {
    pub name: String,
    pub fps: f64,
    pub particle_radius: f32,
    pub frames: usize,
    pub particles: usize,
    /// `frames × particles` positions, frame-major.
    pub positions: Vec<[f32; 3]>,
    pub velocities: Vec<[f32; 3]>,
    pub boundary_positions: Vec<[f32; 3]>,
    pub boundary_normals: Vec<[f32; 3]>,
    pub rest_density: Vec<f32>,
    pub viscosity: Vec<f32>,
    /// Free-form string metadata (scene TOML, solver statistics, provenance).
    pub metadata: BTreeMap<String, String>,
}

fn bytes3(v: &[[f32; 3]]) -> Vec<u8> {
    v.iter().flatten().flat_map(|x| x.to_le_bytes()).collect()
}

fn bytes1(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

impl SceneRecord {
    /// Positions of frame `k`.
    pub fn frame_positions(&self, k: usize) -> &[[f32; 3]] {
        &self.positions[k * self.particles..(k + 1) * self.particles]
    }

    /// Velocities of frame `k`.
    pub fn frame_velocities(&self, k: usize) -> &[[f32; 3]] {
        &self.velocities[k * self.particles..(k + 1) * self.particles]
    }

    /// Checks shapes and finiteness.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.particles;
        if self.positions.len() != self.frames * n || self.velocities.len() != self.frames * n {
            return Err(format!(
                "positions/velocities do not hold {} frames of {n} particles",
                self.frames
            ));
        }
        if self.rest_density.len() != n || self.viscosity.len() != n {
            return Err(format!("rest_density/viscosity do not hold {n} particles"));
        }
        if self.boundary_positions.len() != self.boundary_normals.len() {
            return Err("boundary_positions and boundary_normals differ in length".into());
        }
        let finite3 = |v: &[[f32; 3]]| v.iter().flatten().all(|x| x.is_finite());
        if !finite3(&self.positions)
            || !finite3(&self.velocities)
            || !finite3(&self.boundary_positions)
        {
            return Err("non-finite values".into());
        }
        Ok(())
    }

    /// The record as safetensors bytes.
    pub fn to_bytes(&self) -> Result<Vec<u8>, String> {
        self.validate()?;
        let (f, n, b) = (self.frames, self.particles, self.boundary_positions.len());
        let data: Vec<(&str, Vec<u8>, Vec<usize>)> = vec![
            ("positions", bytes3(&self.positions), vec![f, n, 3]),
            ("velocities", bytes3(&self.velocities), vec![f, n, 3]),
            (
                "boundary_positions",
                bytes3(&self.boundary_positions),
                vec![b, 3],
            ),
            (
                "boundary_normals",
                bytes3(&self.boundary_normals),
                vec![b, 3],
            ),
            ("rest_density", bytes1(&self.rest_density), vec![n]),
            ("viscosity", bytes1(&self.viscosity), vec![n]),
        ];
        let views: Vec<(&str, TensorView)> = data
            .iter()
            .map(|(name, bytes, shape)| {
                TensorView::new(Dtype::F32, shape.clone(), bytes).map(|v| (*name, v))
            })
            .collect::<Result<_, _>>()
            .map_err(|e| e.to_string())?;
        // One metadata entry holding a JSON object with sorted keys: safetensors keeps
        // metadata in a HashMap, whose order (and so the file's bytes and hash) would
        // otherwise change from run to run.
        let mut all = self.metadata.clone();
        all.insert("format".into(), RECORD_FORMAT.into());
        all.insert("name".into(), self.name.clone());
        all.insert("fps".into(), self.fps.to_string());
        all.insert("particle_radius".into(), self.particle_radius.to_string());
        all.insert("frames".into(), f.to_string());
        all.insert("particles".into(), n.to_string());
        let json = serde_json::to_string(&all).map_err(|e| e.to_string())?;
        let meta: HashMap<String, String> = HashMap::from([(METADATA_KEY.to_string(), json)]);
        safetensors::serialize(views, Some(meta)).map_err(|e| e.to_string())
    }

    /// Writes the record atomically.
    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let bytes = self
            .to_bytes()
            .map_err(|m| DatasetError::invalid(path, m))?;
        atomic_write(path, |w| w.write_all(&bytes)).map_err(|e| DatasetError::io(path, e))
    }

    /// Reads and checks a record.
    pub fn read(path: &Path) -> Result<SceneRecord, DatasetError> {
        let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
        Self::from_bytes(&bytes).map_err(|m| DatasetError::invalid(path, m))
    }

    pub fn from_bytes(bytes: &[u8]) -> Result<SceneRecord, String> {
        let (_, header) = SafeTensors::read_metadata(bytes)
            .map_err(|e| format!("not a safetensors file: {e}"))?;
        let json = header
            .metadata()
            .as_ref()
            .and_then(|m| m.get(METADATA_KEY))
            .ok_or_else(|| format!("no `{METADATA_KEY}` metadata: not a rivulet scene record"))?;
        let meta: BTreeMap<String, String> = serde_json::from_str(json).map_err(|e| {
            format!("metadata `{METADATA_KEY}` is not a JSON object of strings: {e}")
        })?;
        if meta.get("format").map(String::as_str) != Some(RECORD_FORMAT) {
            return Err(format!("metadata `format` is not {RECORD_FORMAT}"));
        }
        let tensors = SafeTensors::deserialize(bytes)
            .map_err(|e| format!("corrupt safetensors data: {e}"))?;
        let get = |name: &str, cols: usize| -> Result<(Vec<f32>, Vec<usize>), String> {
            let t = tensors
                .tensor(name)
                .map_err(|_| format!("missing tensor `{name}`"))?;
            if t.dtype() != Dtype::F32 {
                return Err(format!("tensor `{name}` is {:?}, expected F32", t.dtype()));
            }
            let shape = t.shape().to_vec();
            if cols > 1 && shape.last() != Some(&cols) {
                return Err(format!(
                    "tensor `{name}` has shape {shape:?}, expected last axis {cols}"
                ));
            }
            let v = t
                .data()
                .chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect();
            Ok((v, shape))
        };
        let to3 = |v: Vec<f32>| {
            v.chunks_exact(3)
                .map(|c| [c[0], c[1], c[2]])
                .collect::<Vec<_>>()
        };
        let (pos, shape) = get("positions", 3)?;
        if shape.len() != 3 {
            return Err(format!(
                "tensor `positions` has shape {shape:?}, expected [frames, particles, 3]"
            ));
        }
        let (vel, vshape) = get("velocities", 3)?;
        if vshape != shape {
            return Err(format!(
                "velocities shape {vshape:?} differs from positions {shape:?}"
            ));
        }
        let parse = |key: &str| -> Result<f64, String> {
            meta.get(key)
                .ok_or_else(|| format!("missing metadata `{key}`"))?
                .parse::<f64>()
                .map_err(|_| format!("metadata `{key}` is not a number"))
        };
        let record = SceneRecord {
            name: meta.get("name").cloned().unwrap_or_default(),
            fps: parse("fps")?,
            particle_radius: parse("particle_radius")? as f32,
            frames: shape[0],
            particles: shape[1],
            positions: to3(pos),
            velocities: to3(vel),
            boundary_positions: to3(get("boundary_positions", 3)?.0),
            boundary_normals: to3(get("boundary_normals", 3)?.0),
            rest_density: get("rest_density", 1)?.0,
            viscosity: get("viscosity", 1)?.0,
            metadata: meta
                .into_iter()
                .filter(|(k, _)| {
                    !matches!(
                        k.as_str(),
                        "format" | "name" | "fps" | "particle_radius" | "frames" | "particles"
                    )
                })
                .collect(),
        };
        record.validate()?;
        Ok(record)
    }
}

/// Simulates `scene` with the reference solver and records it at the scene's fps.
pub fn simulate_record(
    scene: &Scene,
    progress: impl FnMut(f64),
) -> Result<SceneRecord, DatasetError> {
    scene.validate_simulation()?;
    let duration = scene.duration()?;
    let built = scene.build()?;
    let mut solver = Dfsph::new(
        scene.solver.clone(),
        built.fluid_init(),
        &built.boundary.positions,
    )
    .map_err(|source| DatasetError::Solver {
        scene: scene.source.display().to_string(),
        source,
    })?;
    let n = built.fluid.positions.len();
    let mut positions = Vec::new();
    let mut velocities = Vec::new();
    let to_arr = |v: Vec<Vec3>| v.into_iter().map(<[f32; 3]>::from);
    let stats = run_frames(
        &mut solver,
        duration,
        scene.fps,
        |_, s: &Dfsph, _: &rivulet_sph::RunStats| {
            positions.extend(to_arr(s.positions()));
            velocities.extend(to_arr(s.velocities()));
            Ok::<(), std::convert::Infallible>(())
        },
        progress,
    )
    .map_err(|failure| match failure.1 {
        RunError::Solver(source) => DatasetError::Solver {
            scene: scene.name.clone(),
            source,
        },
        RunError::Frame(never) => match never {},
    })?;
    let mut metadata = BTreeMap::new();
    metadata.insert("scene_toml".into(), scene.to_toml());
    // Wall time is left out so that the same scene always gives the same bytes.
    let stats = rivulet_sph::RunStats {
        wall_s: 0.0,
        ..stats
    };
    metadata.insert(
        "solver_stats".into(),
        serde_json::to_string(&stats).unwrap_or_default(),
    );
    metadata.insert("source".into(), "rivulet DFSPH".into());
    if let Some(f) = scene.fluids.first() {
        if scene
            .fluids
            .iter()
            .all(|g| g.density == f.density && g.viscosity == f.viscosity)
        {
            metadata.insert("density".into(), f.density.to_string());
            metadata.insert("viscosity".into(), f.viscosity.to_string());
        }
    }
    let frames = positions.len() / n;
    Ok(SceneRecord {
        name: scene.name.clone(),
        fps: scene.fps,
        particle_radius: scene.solver.particle_radius,
        frames,
        particles: n,
        positions,
        velocities,
        boundary_positions: built
            .boundary
            .positions
            .into_iter()
            .map(Into::into)
            .collect(),
        boundary_normals: built.boundary.normals.into_iter().map(Into::into).collect(),
        rest_density: built.fluid.rest_density,
        viscosity: built.fluid.viscosity,
        metadata,
    })
}
