//! Importing a SPlisHSPlasH run: its exported frames (partio `.bgeo` or legacy `.vtk`,
//! e.g. `output/partio/ParticleData_Fluid_12.bgeo`) plus the scene's boundary OBJs become
//! one [`SceneRecord`]. Frames are ordered by the number at the end of their file name,
//! and each frame's particles by their `id` (SPlisHSPlasH reorders particles every frame;
//! the readers in rivulet-particles sort by id).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rivulet_geometry::{sample_surface, TriMesh};
use rivulet_particles::read_particles;

use crate::record::{DatasetError, SceneRecord};

#[derive(Clone, Debug)]
pub struct ImportOptions {
    /// The folder holding the frames.
    pub frames: PathBuf,
    /// Boundary meshes in world coordinates, normals pointing into the fluid.
    pub boundaries: Vec<PathBuf>,
    /// The frame rate the frames were exported at (SPlisHSPlasH's `dataExportFPS`).
    pub fps: f64,
    pub particle_radius: f32,
    /// Rest density and kinematic viscosity of the fluid, recorded per particle.
    pub density: f32,
    pub viscosity: f32,
    pub seed: u64,
}

/// The trailing number of a frame file's stem: `ParticleData_Fluid_12.bgeo` → 12.
pub fn frame_number(path: &Path) -> Option<u64> {
    let name = path.file_name()?.to_str()?;
    let stem = name.split('.').next()?;
    let digits: String = stem
        .chars()
        .rev()
        .take_while(|c| c.is_ascii_digit())
        .collect();
    digits.chars().rev().collect::<String>().parse().ok()
}

/// Reads a SPlisHSPlasH output folder into a record.
pub fn import_splishsplash(opts: &ImportOptions) -> Result<SceneRecord, DatasetError> {
    let dir = &opts.frames;
    if !(opts.fps.is_finite() && opts.fps > 0.0) {
        return Err(DatasetError::invalid(
            dir,
            format!("fps must be positive, got {}", opts.fps),
        ));
    }
    if !(opts.particle_radius.is_finite() && opts.particle_radius > 0.0) {
        return Err(DatasetError::invalid(
            dir,
            format!(
                "particle radius must be positive, got {}",
                opts.particle_radius
            ),
        ));
    }
    let mut frames: Vec<(u64, PathBuf)> = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| DatasetError::io(dir, e))? {
        let path = entry.map_err(|e| DatasetError::io(dir, e))?.path();
        let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if name.ends_with(".bgeo") || name.ends_with(".bgeo.gz") || name.ends_with(".vtk") {
            if let Some(k) = frame_number(&path) {
                frames.push((k, path));
            }
        }
    }
    if frames.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            "holds no numbered .bgeo or .vtk frames (e.g. ParticleData_Fluid_1.bgeo)",
        ));
    }
    frames.sort();
    let mut positions = Vec::new();
    let mut velocities = Vec::new();
    let mut particles = 0;
    let mut missing_velocity = false;
    for (i, (_, path)) in frames.iter().enumerate() {
        let set = read_particles(path)?;
        if i == 0 {
            particles = set.len();
            if particles == 0 {
                return Err(DatasetError::invalid(path, "frame has no particles"));
            }
        } else if set.len() != particles {
            return Err(DatasetError::invalid(
                path,
                format!("has {} particles but the first frame has {particles}: emitters and deletions are not supported", set.len()),
            ));
        }
        positions.extend_from_slice(&set.positions);
        match set.velocities {
            Some(v) => velocities.extend(v),
            None => {
                missing_velocity = true;
                velocities.extend(std::iter::repeat_n([0.0f32; 3], particles));
            }
        }
    }
    let n_frames = frames.len();
    if missing_velocity {
        // Central differences of positions (one-sided at the ends).
        if n_frames < 2 {
            return Err(DatasetError::invalid(
                dir,
                "frames carry no velocity and there is only one frame to difference",
            ));
        }
        let dt = 1.0 / opts.fps as f32;
        for k in 0..n_frames {
            let (a, b, h) = if k == 0 {
                (0, 1, dt)
            } else if k == n_frames - 1 {
                (k - 1, k, dt)
            } else {
                (k - 1, k + 1, 2.0 * dt)
            };
            for i in 0..particles {
                let pa = positions[a * particles + i];
                let pb = positions[b * particles + i];
                velocities[k * particles + i] = [
                    (pb[0] - pa[0]) / h,
                    (pb[1] - pa[1]) / h,
                    (pb[2] - pa[2]) / h,
                ];
            }
        }
    }
    let mut boundary_positions = Vec::new();
    let mut boundary_normals = Vec::new();
    for (k, obj) in opts.boundaries.iter().enumerate() {
        let mesh = TriMesh::load_obj(obj).map_err(|e| DatasetError::invalid(obj, e.to_string()))?;
        let s = sample_surface(
            &mesh,
            opts.particle_radius,
            opts.seed.wrapping_add(k as u64),
        );
        boundary_positions.extend(s.positions.into_iter().map(<[f32; 3]>::from));
        boundary_normals.extend(s.normals.into_iter().map(<[f32; 3]>::from));
    }
    let mut metadata = BTreeMap::new();
    metadata.insert(
        "source".into(),
        format!("SPlisHSPlasH frames from {}", dir.display()),
    );
    metadata.insert("density".into(), opts.density.to_string());
    metadata.insert("viscosity".into(), opts.viscosity.to_string());
    metadata.insert(
        "boundary_meshes".into(),
        opts.boundaries
            .iter()
            .map(|p| p.display().to_string())
            .collect::<Vec<_>>()
            .join(";"),
    );
    if missing_velocity {
        metadata.insert(
            "velocity_source".into(),
            "central differences of positions".into(),
        );
    }
    let record = SceneRecord {
        name: dir
            .file_name()
            .map(|n| n.to_string_lossy().into_owned())
            .unwrap_or_default(),
        fps: opts.fps,
        particle_radius: opts.particle_radius,
        frames: n_frames,
        particles,
        positions,
        velocities,
        boundary_positions,
        boundary_normals,
        rest_density: vec![opts.density; particles],
        viscosity: vec![opts.viscosity; particles],
        metadata,
    };
    record
        .validate()
        .map_err(|m| DatasetError::invalid(dir, m))?;
    Ok(record)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_numbers_come_from_the_stem() {
        assert_eq!(
            frame_number(Path::new("a/ParticleData_Fluid_12.bgeo")),
            Some(12)
        );
        assert_eq!(
            frame_number(Path::new("ParticleData_Fluid_3.bgeo.gz")),
            Some(3)
        );
        assert_eq!(frame_number(Path::new("frame.vtk")), None);
    }
}
