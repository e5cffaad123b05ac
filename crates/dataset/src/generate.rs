//! The `rivulet dataset` job: random scenes simulated into `DIR/train/*.safetensors` and
//! `DIR/val/*.safetensors`, listed with their SHA-256 in `DIR/manifest.json`.
//!
//! Resuming: the manifest is rewritten atomically after every finished scene. A rerun
//! with the same options skips every scene whose file exists and whose hash matches the
//! manifest, and simulates the rest. Scenes are independent, so they run in parallel
//! (rayon), which on two cores beats one scene on two threads (SPlisHSPlasH-style
//! particle loops scale 1.3–1.4× there, independent scenes 2×).
//!
//! Sharding: `--shard K/N` (K from 0) simulates only the scenes whose global index i
//! (train scenes first, then validation) has i mod N = K, into its own folder whose
//! manifest records the shard and the whole job's options; [`merge`](crate::merge) joins
//! the shards of a cluster job array into the dataset an unsharded run writes.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rayon::prelude::*;
use rivulet_particles::lock::is_lock_file;
use rivulet_particles::{atomic_write, OutputLock};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use rivulet_scene::Scene;

use crate::random_scene::{load_obstacle_meshes, random_scene, SceneOptions};
use crate::record::{simulate_record, DatasetError};
use crate::stats::{scene_stats, SceneStats, StatsRow};

/// The random-scene generator a manifest's scenes come from: another value means other
/// scenes for the same seed, so such a dataset is not resumed.
pub const SCENE_GENERATOR: &str = "rivulet-random-scene/2";

/// Shard `index` of `count` (`--shard K/N`, K counted from 0): the scenes whose global
/// index i has i mod N = K.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct Shard {
    pub index: usize,
    pub count: usize,
}

/// A `--shard` value that is not `K/N` with 0 ≤ K < N.
#[derive(Debug, thiserror::Error)]
#[error("{message}")]
pub struct ShardSpecError {
    pub spec: String,
    pub message: String,
}

impl std::str::FromStr for Shard {
    type Err = ShardSpecError;
    fn from_str(spec: &str) -> Result<Shard, ShardSpecError> {
        let err = |message: String| ShardSpecError {
            spec: spec.to_string(),
            message,
        };
        let (k, n) = spec
            .split_once('/')
            .ok_or_else(|| err("expected K/N, e.g. 0/16 (K counts from 0)".into()))?;
        let parse = |v: &str, what: &str| {
            v.trim().parse::<usize>().map_err(|_| {
                err(format!(
                    "{what} {v:?} is not a non-negative whole number (expected K/N, e.g. 0/16)"
                ))
            })
        };
        let (index, count) = (parse(k, "K")?, parse(n, "N")?);
        if count == 0 {
            return Err(err("N must be at least 1".into()));
        }
        if index >= count {
            return Err(err(format!(
                "K must be below N: shards are numbered 0 to {} (with Slurm, --array=0-{})",
                count - 1,
                count - 1
            )));
        }
        Ok(Shard { index, count })
    }
}

impl std::fmt::Display for Shard {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

impl Shard {
    /// Whether the scene with global index `i` belongs to this shard.
    pub fn owns(&self, i: usize) -> bool {
        i % self.count == self.index
    }

    /// How many of the scenes 0..total belong to this shard.
    pub fn scenes_of(&self, total: usize) -> usize {
        (total + self.count - 1 - self.index) / self.count
    }
}

/// An input file of the job (an OBJ obstacle, a scene file), by absolute path and content
/// hash.
#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ObstacleFile {
    pub path: PathBuf,
    pub sha256: String,
}

/// The manifest's file name inside a dataset folder.
pub const MANIFEST: &str = "manifest.json";

#[derive(Clone, Debug)]
pub struct DatasetOptions {
    pub out: PathBuf,
    pub train: usize,
    pub val: usize,
    pub seed: u64,
    /// Simulated seconds per scene.
    pub seconds: f64,
    /// Random obstacles per scene: 0 to this many.
    pub max_obstacles: usize,
    /// Fluid particles per scene at most.
    pub max_particles: usize,
    /// A folder of OBJ obstacles to pick from besides the primitives.
    pub obstacles: Option<PathBuf>,
    /// Only this shard's scenes.
    pub shard: Option<Shard>,
    /// Scene files to simulate instead of random scenes (all into `val/`, in this order;
    /// `train` must be 0 and `val` their count). `seconds` 0 keeps each scene's own
    /// duration.
    pub scene_files: Vec<PathBuf>,
}

impl DatasetOptions {
    /// The defaults of `rivulet dataset` for the given folder and job size.
    pub fn new(out: PathBuf, train: usize, val: usize, seed: u64, seconds: f64) -> Self {
        DatasetOptions {
            out,
            train,
            val,
            seed,
            seconds,
            max_obstacles: crate::random_scene::MAX_OBSTACLES,
            max_particles: crate::random_scene::MAX_PARTICLES,
            obstacles: None,
            shard: None,
            scene_files: Vec::new(),
        }
    }
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct ManifestEntry {
    pub name: String,
    pub split: String,
    /// Path relative to the dataset folder.
    pub file: String,
    pub sha256: String,
    pub bytes: u64,
    pub frames: usize,
    pub fluid_particles: usize,
    pub boundary_particles: usize,
    pub wall_s: f64,
    /// Container, obstacles and fast-particle statistics (absent in older manifests).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stats: Option<SceneStats>,
}

#[derive(Clone, Debug, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub generator: String,
    pub seed: u64,
    pub train: usize,
    pub val: usize,
    pub seconds: f64,
    pub fps: f64,
    /// [`SCENE_GENERATOR`] (empty in manifests written before it existed).
    #[serde(default)]
    pub scene_generator: String,
    #[serde(default)]
    pub max_obstacles: usize,
    #[serde(default)]
    pub max_particles: usize,
    #[serde(default)]
    pub obstacle_meshes: Vec<ObstacleFile>,
    /// The scene files of a `--scenes` job (empty for random scenes).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub scene_files: Vec<ObstacleFile>,
    /// Set in a shard's manifest: `scenes` then lists only this shard's scenes.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub shard: Option<Shard>,
    pub scenes: Vec<ManifestEntry>,
}

impl Manifest {
    pub fn read(path: &Path) -> Result<Manifest, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        let manifest: Manifest = serde_json::from_str(&text)
            .map_err(|e| DatasetError::invalid(path, format!("corrupt manifest: {e}")))?;
        // The counts drive allocations and divisions (job lists, shard ownership).
        if manifest
            .train
            .checked_add(manifest.val)
            .is_none_or(|n| n > 10_000_000)
        {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "implausible scene counts (train {}, val {})",
                    manifest.train, manifest.val
                ),
            ));
        }
        if let Some(s) = &manifest.shard {
            if s.count == 0 || s.index >= s.count {
                return Err(DatasetError::invalid(
                    path,
                    format!("bad shard {}/{} (need 0 ≤ K < N)", s.index, s.count),
                ));
            }
        }
        Ok(manifest)
    }

    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let text = serde_json::to_string_pretty(self).expect("manifest serialises");
        atomic_write(path, |w| w.write_all(text.as_bytes())).map_err(|e| DatasetError::io(path, e))
    }

    /// Whether both describe the same scenes (shard aside).
    pub(crate) fn same_job(&self, other: &Manifest) -> bool {
        self.format == other.format
            && self.scene_generator == other.scene_generator
            && self.seed == other.seed
            && self.train == other.train
            && self.val == other.val
            && self.seconds == other.seconds
            && self.fps == other.fps
            && self.max_obstacles == other.max_obstacles
            && self.max_particles == other.max_particles
            && self.obstacle_meshes == other.obstacle_meshes
            && self.scene_files == other.scene_files
    }

    /// The job's options, for messages.
    pub(crate) fn describe(&self) -> String {
        let mut s = format!(
            "seed {}, train {}, val {}, seconds {}, max obstacles {}, max particles {}, {} OBJ obstacles, generator {:?}",
            self.seed,
            self.train,
            self.val,
            self.seconds,
            self.max_obstacles,
            self.max_particles,
            self.obstacle_meshes.len(),
            self.scene_generator
        );
        if !self.scene_files.is_empty() {
            s += &format!(", {} scene files", self.scene_files.len());
        }
        if let Some(sh) = self.shard {
            s += &format!(", shard {sh}");
        }
        s
    }

    /// Every scene of the whole job: (split, global index, file relative to the folder).
    pub(crate) fn jobs(&self) -> Vec<(String, u64, String)> {
        job_list(self.train, self.val)
    }

    /// The stats table's rows of the scenes that have statistics.
    pub fn stats_rows(&self) -> Vec<StatsRow> {
        self.scenes
            .iter()
            .filter_map(|e| {
                e.stats.clone().map(|stats| StatsRow {
                    file: e.file.clone(),
                    stats,
                })
            })
            .collect()
    }
}

/// The job list: global index i → (split, i, file); train scenes first, then validation.
fn job_list(train: usize, val: usize) -> Vec<(String, u64, String)> {
    (0..train)
        .map(|i| {
            (
                "train".to_string(),
                i as u64,
                format!("train/scene_{i:04}.safetensors"),
            )
        })
        .chain((0..val).map(|i| {
            (
                "val".to_string(),
                (train + i) as u64,
                format!("val/scene_{i:04}.safetensors"),
            )
        }))
        .collect()
}

/// The SHA-256 of a file, as lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String, DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    Ok(sha256_hex(&bytes))
}

pub(crate) fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// The manifest's `scene_generator` of a `--scenes` job.
pub const SCENE_FILES_GENERATOR: &str = "scene files";

/// The scenes of a `--scenes` job, loaded, validated and given `--seconds`, with their
/// hashes (a resumed job must name the same files with the same contents).
fn load_scene_files(
    opts: &DatasetOptions,
) -> Result<(Vec<Scene>, Vec<ObstacleFile>), DatasetError> {
    if opts.scene_files.is_empty() {
        return Ok((Vec::new(), Vec::new()));
    }
    if opts.train != 0 || opts.val != opts.scene_files.len() {
        return Err(DatasetError::invalid(
            &opts.out,
            format!(
                "a job of {} scene files writes them all to val/: train must be 0 and val {} (got train {}, val {})",
                opts.scene_files.len(),
                opts.scene_files.len(),
                opts.train,
                opts.val
            ),
        ));
    }
    let mut scenes = Vec::new();
    let mut files = Vec::new();
    for path in &opts.scene_files {
        let mut scene = Scene::load(path)?;
        if opts.seconds > 0.0 {
            scene.duration = Some(opts.seconds);
        }
        scene.validate()?;
        scene.validate_simulation()?;
        let absolute = std::fs::canonicalize(path).map_err(|e| DatasetError::io(path, e))?;
        files.push(ObstacleFile {
            path: absolute,
            sha256: sha256_file(path)?,
        });
        scenes.push(scene);
    }
    Ok((scenes, files))
}

/// What happened to each scene of a run.
#[derive(Clone, Debug, Default)]
pub struct GenerateReport {
    pub simulated: Vec<String>,
    pub skipped: Vec<String>,
    /// The manifest as written at the end.
    pub manifest: Option<Manifest>,
}

/// Runs the dataset job. `progress(done_scenes, total_scenes, name)` is called as scenes
/// finish (from worker threads).
pub fn generate(
    opts: &DatasetOptions,
    progress: &(dyn Fn(usize, usize, &str) + Sync),
) -> Result<GenerateReport, DatasetError> {
    let own_durations = !opts.scene_files.is_empty() && opts.seconds == 0.0;
    let positive = opts.seconds.is_finite() && opts.seconds > 0.0;
    if !(positive || own_durations) {
        return Err(DatasetError::invalid(
            &opts.out,
            format!("--seconds must be positive, got {}", opts.seconds),
        ));
    }
    if opts.max_particles < 1000 {
        return Err(DatasetError::invalid(
            &opts.out,
            format!(
                "--max-particles must be at least 1000 (a scene whose bodies do not fit falls back to a ball of about 520), got {}",
                opts.max_particles
            ),
        ));
    }
    if opts.train + opts.val == 0 {
        return Err(DatasetError::invalid(
            &opts.out,
            "nothing to do: --train and --val are both 0",
        ));
    }
    // Every scene file is read and checked before any simulation starts.
    let (given_scenes, scene_files) = load_scene_files(opts)?;
    let mut scene_opts = SceneOptions::new(opts.seconds);
    scene_opts.max_obstacles = opts.max_obstacles;
    scene_opts.max_particles = opts.max_particles;
    let mut obstacle_meshes = Vec::new();
    if let Some(dir) = &opts.obstacles {
        scene_opts.obstacle_meshes = load_obstacle_meshes(dir)?;
        for m in &scene_opts.obstacle_meshes {
            obstacle_meshes.push(ObstacleFile {
                path: m.path.clone(),
                sha256: sha256_file(&m.path)?,
            });
        }
    }
    let manifest_path = opts.out.join(MANIFEST);
    let fresh = Manifest {
        format: crate::RECORD_FORMAT.into(),
        generator: format!("rivulet {}", env!("CARGO_PKG_VERSION")),
        seed: opts.seed,
        train: opts.train,
        val: opts.val,
        seconds: opts.seconds,
        fps: 50.0,
        scene_generator: if given_scenes.is_empty() {
            SCENE_GENERATOR.into()
        } else {
            SCENE_FILES_GENERATOR.into()
        },
        max_obstacles: opts.max_obstacles,
        max_particles: opts.max_particles,
        obstacle_meshes,
        scene_files,
        shard: opts.shard,
        scenes: Vec::new(),
    };
    let mut manifest = if manifest_path.exists() {
        let old = Manifest::read(&manifest_path)?;
        if !old.same_job(&fresh) || old.shard != fresh.shard {
            return Err(DatasetError::invalid(
                &manifest_path,
                format!(
                    "holds a dataset made with other options ({}); \
                     choose another --out or repeat those options to resume",
                    old.describe()
                ),
            ));
        }
        old
    } else {
        if opts.out.exists()
            && std::fs::read_dir(&opts.out)
                .map_err(|e| DatasetError::io(&opts.out, e))?
                .filter_map(|e| e.ok())
                .any(|e| !is_lock_file(&e.file_name()))
        {
            return Err(DatasetError::invalid(
                &opts.out,
                "exists, is not empty and has no manifest.json: refusing to write a dataset into it",
            ));
        }
        fresh
    };
    // A second job into the same folder is refused while this one runs (taken after the
    // checks above, so a foreign folder gets no lock file).
    let _lock = OutputLock::acquire(&opts.out)?;
    // The manifest comes first: a job killed before its first scene is resumed by the same
    // command, not refused as a folder without a manifest.
    if !manifest_path.exists() {
        manifest.write(&manifest_path)?;
    }
    for split in ["train", "val"] {
        let dir = opts.out.join(split);
        std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    }

    let jobs: Vec<(String, u64, String)> = manifest
        .jobs()
        .into_iter()
        .filter(|(_, i, _)| opts.shard.is_none_or(|s| s.owns(*i as usize)))
        .collect();
    let mut report = GenerateReport::default();
    let mut todo = Vec::new();
    for job in &jobs {
        let path = opts.out.join(&job.2);
        let done = manifest.scenes.iter().find(|e| e.file == job.2);
        let verified = match done {
            Some(e) if path.exists() => sha256_file(&path)? == e.sha256,
            _ => false,
        };
        if verified {
            report.skipped.push(job.2.clone());
        } else {
            manifest.scenes.retain(|e| e.file != job.2);
            todo.push(job.clone());
        }
    }
    let total = jobs.len();
    let done_count = Mutex::new(report.skipped.len());
    let manifest = Mutex::new(manifest);
    let results: Vec<Result<String, DatasetError>> = todo
        .par_iter()
        .map(|(split, index, file)| {
            let scene = match given_scenes.get(*index as usize) {
                Some(scene) => scene.clone(),
                None => random_scene(opts.seed, *index, &scene_opts),
            };
            let t0 = std::time::Instant::now();
            let record = simulate_record(&scene, |_| {})?;
            let path = opts.out.join(file);
            let bytes = record
                .to_bytes()
                .map_err(|m| DatasetError::invalid(&path, m))?;
            atomic_write(&path, |w| w.write_all(&bytes)).map_err(|e| DatasetError::io(&path, e))?;
            let entry = ManifestEntry {
                name: scene.name.clone(),
                split: split.clone(),
                file: file.clone(),
                sha256: sha256_hex(&bytes),
                bytes: bytes.len() as u64,
                frames: record.frames,
                fluid_particles: record.particles,
                boundary_particles: record.boundary_positions.len(),
                wall_s: t0.elapsed().as_secs_f64(),
                stats: Some(scene_stats(&record)),
            };
            {
                let mut m = manifest.lock().expect("manifest lock");
                m.scenes.push(entry);
                m.scenes.sort_by(|a, b| a.file.cmp(&b.file));
                m.write(&manifest_path)?;
            }
            let mut d = done_count.lock().expect("count lock");
            *d += 1;
            progress(*d, total, file);
            Ok(file.clone())
        })
        .collect();
    for r in results {
        report.simulated.push(r?);
    }
    report.manifest = Some(manifest.into_inner().expect("manifest lock"));
    Ok(report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_specs_parse_and_split_the_scenes_once() {
        assert_eq!(
            "0/1".parse::<Shard>().unwrap(),
            Shard { index: 0, count: 1 }
        );
        assert_eq!(
            "15/16".parse::<Shard>().unwrap(),
            Shard {
                index: 15,
                count: 16
            }
        );
        for (spec, want) in [
            ("3/2", "K must be below N: shards are numbered 0 to 1"),
            ("2/2", "K must be below N"),
            ("0/0", "N must be at least 1"),
            ("1/0", "N must be at least 1"),
            ("a/b", "K \"a\" is not a non-negative whole number"),
            ("1/b", "N \"b\" is not"),
            ("-1/2", "K \"-1\""),
            ("1/2/3", "N \"2/3\""),
            ("3", "expected K/N"),
            ("", "expected K/N"),
        ] {
            let e = spec.parse::<Shard>().unwrap_err();
            assert!(e.to_string().contains(want), "{spec}: {e}");
            assert_eq!(e.spec, spec);
        }
        // Against a brute-force count: every scene in exactly one shard.
        for total in 0..20 {
            for count in 1..7 {
                let shards: Vec<Shard> = (0..count).map(|index| Shard { index, count }).collect();
                for i in 0..total {
                    assert_eq!(shards.iter().filter(|s| s.owns(i)).count(), 1);
                }
                for s in &shards {
                    assert_eq!(
                        s.scenes_of(total),
                        (0..total).filter(|&i| s.owns(i)).count()
                    );
                }
            }
        }
    }
}
