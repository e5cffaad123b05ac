//! Per-scene statistics of a dataset: what the scene holds (container, obstacles,
//! particles) and how fast its particles get.
//!
//! A particle that falls freely from the highest initial particle, starting at the fastest
//! initial speed v0, reaches the floor at √(v0² + 2gH) (energy conservation); a particle
//! much faster than that was accelerated by the solver (pressure spikes, a blow-up), not by
//! gravity. The share of particles that ever exceed twice that speed is a cheap check of
//! the ground truth that compares datasets made by different solver versions.

use std::path::Path;

use glam::Vec3;
use rayon::prelude::*;
use rivulet_scene::Scene;
use serde::{Deserialize, Serialize};

use crate::generate::{Manifest, MANIFEST};
use crate::record::{DatasetError, SceneRecord};

/// Gravity, m/s² (y is up).
pub const GRAVITY: f64 = 9.81;

/// The statistics of one scene record.
#[derive(Clone, Debug, Default, Serialize, Deserialize, PartialEq)]
pub struct SceneStats {
    /// The container's extent (m): from the scene TOML, else the boundary particles' bounds.
    pub container: [f32; 3],
    /// `[[obstacle]]` tables of the scene (0 when the record has no scene TOML).
    pub obstacles: usize,
    pub particles: usize,
    /// The fastest initial particle speed, v0 (m/s).
    pub v0: f64,
    /// The highest initial particle above the container's lowest y, H (m).
    pub height: f64,
    /// 2·√(v0² + 2gH) (m/s).
    pub speed_limit: f64,
    /// The fastest particle speed over all frames (m/s).
    pub max_speed: f64,
    /// Particles whose speed exceeds `speed_limit` in at least one frame.
    pub fast_particles: usize,
    /// `fast_particles` per 1,000 particles.
    pub fast_per_mille: f64,
}

/// The container's bounds and the obstacle count of a record's scene, if it keeps one.
fn scene_bounds(record: &SceneRecord) -> (Option<(Vec3, Vec3)>, usize) {
    let Some(scene) = record
        .metadata
        .get("scene_toml")
        .and_then(|t| Scene::from_toml(t, Path::new(&record.name)).ok())
    else {
        return (None, 0);
    };
    let c = &scene.container;
    let bounds = match (c.mesh.as_ref(), c.min, c.max) {
        (None, Some(min), Some(max)) => Some((Vec3::from(min), Vec3::from(max))),
        // A mesh container: its bounds, if the mesh can still be read.
        _ => scene.meshes().ok().map(|(_, b)| b),
    };
    (bounds, scene.obstacles.len())
}

fn bounds_of(points: &[[f32; 3]]) -> Option<(Vec3, Vec3)> {
    (!points.is_empty()).then(|| {
        points
            .iter()
            .fold((Vec3::INFINITY, Vec3::NEG_INFINITY), |(lo, hi), p| {
                (lo.min(Vec3::from(*p)), hi.max(Vec3::from(*p)))
            })
    })
}

fn speed(v: &[f32; 3]) -> f64 {
    let [x, y, z] = v.map(f64::from);
    (x * x + y * y + z * z).sqrt()
}

/// The statistics of `record`. The floor is the container's lowest y (the boundary
/// particles' when the record keeps no scene; the lowest initial particle's when it has no
/// boundary either).
pub fn scene_stats(record: &SceneRecord) -> SceneStats {
    let (bounds, obstacles) = scene_bounds(record);
    let bounds = bounds.or_else(|| bounds_of(&record.boundary_positions));
    let n = record.particles;
    let mut s = SceneStats {
        container: bounds.map_or([0.0; 3], |(lo, hi)| (hi - lo).into()),
        obstacles,
        particles: n,
        ..Default::default()
    };
    if record.frames == 0 || n == 0 {
        return s;
    }
    let x0 = record.frame_positions(0);
    let floor = match bounds {
        Some((lo, _)) => f64::from(lo.y),
        None => x0
            .iter()
            .map(|p| f64::from(p[1]))
            .fold(f64::INFINITY, f64::min),
    };
    s.v0 = record
        .frame_velocities(0)
        .iter()
        .map(speed)
        .fold(0.0, f64::max);
    s.height = x0
        .iter()
        .map(|p| f64::from(p[1]) - floor)
        .fold(0.0, f64::max);
    s.speed_limit = 2.0 * (s.v0 * s.v0 + 2.0 * GRAVITY * s.height).sqrt();
    let mut fast = vec![false; n];
    for k in 0..record.frames {
        for (i, v) in record.frame_velocities(k).iter().enumerate() {
            let u = speed(v);
            s.max_speed = s.max_speed.max(u);
            fast[i] |= u > s.speed_limit;
        }
    }
    s.fast_particles = fast.iter().filter(|&&f| f).count();
    s.fast_per_mille = 1000.0 * s.fast_particles as f64 / n as f64;
    s
}

/// One scene of a dataset with its statistics.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct StatsRow {
    /// The record's path relative to the dataset folder.
    pub file: String,
    #[serde(flatten)]
    pub stats: SceneStats,
}

/// The statistics of every scene of a dataset folder, computed from its records: those the
/// manifest lists, or, without a manifest, every `train/*.safetensors` and
/// `val/*.safetensors`.
pub fn dataset_stats(dir: &Path) -> Result<Vec<StatsRow>, DatasetError> {
    let manifest = dir.join(MANIFEST);
    let files: Vec<String> = if manifest.exists() {
        Manifest::read(&manifest)?
            .scenes
            .into_iter()
            .map(|e| e.file)
            .collect()
    } else {
        let mut files = Vec::new();
        for split in ["train", "val"] {
            let d = dir.join(split);
            if !d.is_dir() {
                continue;
            }
            for e in std::fs::read_dir(&d).map_err(|e| DatasetError::io(&d, e))? {
                let name = e.map_err(|e| DatasetError::io(&d, e))?.file_name();
                let name = name.to_string_lossy();
                if name.ends_with(".safetensors") {
                    files.push(format!("{split}/{name}"));
                }
            }
        }
        files.sort();
        files
    };
    if files.is_empty() {
        return Err(DatasetError::invalid(
            dir,
            "no scene records: neither a manifest.json nor train/ or val/ *.safetensors",
        ));
    }
    files
        .par_iter()
        .map(|file| {
            let record = SceneRecord::read(&dir.join(file))?;
            Ok(StatsRow {
                file: file.clone(),
                stats: scene_stats(&record),
            })
        })
        .collect()
}

/// The statistics of a dataset as a whole.
#[derive(Clone, Debug, Serialize, PartialEq)]
pub struct StatsSummary {
    pub scenes: usize,
    pub particles_mean: f64,
    pub particles_max: usize,
    pub obstacles_mean: f64,
    pub max_speed: f64,
    /// The mean over scenes of `fast_per_mille`.
    pub fast_per_mille_mean: f64,
    /// All fast particles per 1,000 particles of the whole dataset.
    pub fast_per_mille_all: f64,
    /// Scenes with at least one fast particle.
    pub scenes_with_fast: usize,
}

pub fn summarize(rows: &[StatsRow]) -> StatsSummary {
    let n = rows.len().max(1) as f64;
    let particles: usize = rows.iter().map(|r| r.stats.particles).sum();
    let fast: usize = rows.iter().map(|r| r.stats.fast_particles).sum();
    StatsSummary {
        scenes: rows.len(),
        particles_mean: particles as f64 / n,
        particles_max: rows.iter().map(|r| r.stats.particles).max().unwrap_or(0),
        obstacles_mean: rows.iter().map(|r| r.stats.obstacles as f64).sum::<f64>() / n,
        max_speed: rows.iter().map(|r| r.stats.max_speed).fold(0.0, f64::max),
        fast_per_mille_mean: rows.iter().map(|r| r.stats.fast_per_mille).sum::<f64>() / n,
        fast_per_mille_all: 1000.0 * fast as f64 / particles.max(1) as f64,
        scenes_with_fast: rows.iter().filter(|r| r.stats.fast_particles > 0).count(),
    }
}

/// The statistics as a Markdown table, one row per scene and a summary row.
pub fn stats_table(rows: &[StatsRow]) -> String {
    let mut t = String::from(
        "| scene | container (m) | obstacles | particles | v0 (m/s) | H (m) | 2√(v0²+2gH) (m/s) | max speed (m/s) | fast (‰) |\n\
         |---|---|---|---|---|---|---|---|---|\n",
    );
    for r in rows {
        let s = &r.stats;
        let [x, y, z] = s.container;
        t += &format!(
            "| {} | {x:.2}×{y:.2}×{z:.2} | {} | {} | {:.2} | {:.2} | {:.2} | {:.2} | {:.2} |\n",
            r.file,
            s.obstacles,
            s.particles,
            s.v0,
            s.height,
            s.speed_limit,
            s.max_speed,
            s.fast_per_mille
        );
    }
    let m = summarize(rows);
    t += &format!(
        "| all {} scenes | | {:.2} (mean) | {:.0} (mean), {} (max) | | | | {:.2} (max) | {:.2} (mean), {:.2} (all particles); {} scenes with any |\n",
        m.scenes,
        m.obstacles_mean,
        m.particles_mean,
        m.particles_max,
        m.max_speed,
        m.fast_per_mille_mean,
        m.fast_per_mille_all,
        m.scenes_with_fast
    );
    t
}

/// The JSON file `rivulet dataset-stats --json` writes.
#[derive(Serialize)]
pub struct StatsReport<'a> {
    pub dataset: &'a Path,
    pub summary: StatsSummary,
    pub scenes: &'a [StatsRow],
}

/// Writes `rows` of the dataset `dir` as JSON to `path` (atomically).
pub fn write_stats_json(dir: &Path, rows: &[StatsRow], path: &Path) -> Result<(), DatasetError> {
    let report = StatsReport {
        dataset: dir,
        summary: summarize(rows),
        scenes: rows,
    };
    let text = serde_json::to_string_pretty(&report).expect("stats serialise");
    rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))
        .map_err(|e| DatasetError::io(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeMap;

    /// Three particles, three frames, in a 2 × 3 × 1 m box whose floor is at y = −1.
    fn synthetic() -> SceneRecord {
        let scene = "duration = 1.0\n[container]\nshape = \"box\"\nmin = [0.0, -1.0, 0.0]\nmax = [2.0, 2.0, 1.0]\n\
                     [[obstacle]]\nshape = \"sphere\"\nradius = 0.2\nposition = [1.0, 0.0, 0.5]\n\
                     [[fluid]]\nshape = \"sphere\"\nradius = 0.2\nposition = [1.0, 1.0, 0.5]\n";
        // Initial heights above the floor: 1.0, 2.0 (the highest) and 1.5 m; initial speeds
        // 3 (the fastest: [0, 0, 3]), 0 and 1 m/s.
        let positions = vec![
            [0.5, 0.0, 0.5],
            [0.5, 1.0, 0.5],
            [0.5, 0.5, 0.5],
            [0.5, -0.1, 0.5],
            [0.5, 0.9, 0.5],
            [0.5, 0.4, 0.5],
            [0.5, -0.2, 0.5],
            [0.5, 0.8, 0.5],
            [0.5, 0.3, 0.5],
        ];
        let velocities = vec![
            [0.0, 0.0, 3.0],
            [0.0, 0.0, 0.0],
            [1.0, 0.0, 0.0],
            // Frame 1: particle 1 at 14 m/s, just above the limit 2√(9 + 2·9.81·2) = 13.89.
            [0.0, -2.0, 0.0],
            [0.0, -14.0, 0.0],
            [0.0, -1.0, 0.0],
            // Frame 2: particle 0 at exactly 13 m/s = √(5² + 12²), below it.
            [5.0, -12.0, 0.0],
            [0.0, -3.0, 0.0],
            [0.0, -1.0, 0.0],
        ];
        SceneRecord {
            name: "synthetic".into(),
            fps: 50.0,
            particle_radius: 0.025,
            frames: 3,
            particles: 3,
            positions,
            velocities,
            boundary_positions: vec![[0.0, -5.0, 0.0]],
            boundary_normals: vec![[0.0, 1.0, 0.0]],
            rest_density: vec![1000.0; 3],
            viscosity: vec![0.01; 3],
            metadata: BTreeMap::from([("scene_toml".to_string(), scene.to_string())]),
        }
    }

    #[test]
    fn fast_particle_statistics_match_a_hand_computation() {
        let r = synthetic();
        let s = scene_stats(&r);
        assert_eq!(s.container, [2.0, 3.0, 1.0]);
        assert_eq!(s.obstacles, 1);
        assert_eq!(s.particles, 3);
        assert!((s.v0 - 3.0).abs() < 1e-12);
        // The floor is the container's y = −1, not the boundary particle's −5.
        assert!((s.height - 2.0).abs() < 1e-6, "{}", s.height);
        let limit = 2.0 * (9.0f64 + 2.0 * 9.81 * 2.0).sqrt();
        assert!((limit - 13.891).abs() < 1e-3);
        assert!((s.speed_limit - limit).abs() < 1e-5);
        assert!((s.max_speed - 14.0).abs() < 1e-12);
        assert_eq!(s.fast_particles, 1);
        assert!((s.fast_per_mille - 1000.0 / 3.0).abs() < 1e-9);

        // Without a scene, the boundary particles' lowest y is the floor: H = 1 + 5 = 6 m.
        let mut bare = r.clone();
        bare.metadata.clear();
        let s = scene_stats(&bare);
        assert_eq!((s.obstacles, s.container), (0, [0.0; 3]));
        assert!((s.height - 6.0).abs() < 1e-6);
        assert_eq!(s.fast_particles, 0);
        // Without a boundary either, the lowest initial particle: H = 1 m, limit 2√(9 +
        // 19.62) = 10.70, exceeded by particles 0 (13 m/s) and 1 (14 m/s).
        bare.boundary_positions.clear();
        bare.boundary_normals.clear();
        let s = scene_stats(&bare);
        assert!((s.height - 1.0).abs() < 1e-6);
        assert_eq!(s.fast_particles, 2);
    }

    #[test]
    fn the_table_and_summary_cover_every_scene() {
        let rows: Vec<StatsRow> = (0..2)
            .map(|i| StatsRow {
                file: format!("train/scene_{i:04}.safetensors"),
                stats: scene_stats(&synthetic()),
            })
            .collect();
        let m = summarize(&rows);
        assert_eq!((m.scenes, m.particles_max, m.scenes_with_fast), (2, 3, 2));
        assert!((m.fast_per_mille_all - 1000.0 / 3.0).abs() < 1e-9);
        let t = stats_table(&rows);
        assert_eq!(t.lines().count(), 2 + 2 + 1, "{t}");
        assert!(t.contains("| train/scene_0001.safetensors | 2.00×3.00×1.00 | 1 | 3 | 3.00 | 2.00 | 13.89 | 14.00 | 333.33 |"), "{t}");
    }
}
