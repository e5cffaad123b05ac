//! The `rivulet dataset` job: random scenes simulated into `DIR/train/*.safetensors` and
//! `DIR/val/*.safetensors`, listed with their SHA-256 in `DIR/manifest.json`.
//!
//! Resuming: the manifest is rewritten atomically after every finished scene. A rerun
//! with the same options skips every scene whose file exists and whose hash matches the
//! manifest, and simulates the rest. Scenes are independent, so they run in parallel
//! (rayon), which on two cores beats one scene on two threads (SPlisHSPlasH-style
//! particle loops scale 1.3–1.4× there, independent scenes 2×).

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use rayon::prelude::*;
use rivulet_particles::atomic_write;
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::random_scene::random_scene;
use crate::record::{simulate_record, DatasetError};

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
    pub scenes: Vec<ManifestEntry>,
}

impl Manifest {
    pub fn read(path: &Path) -> Result<Manifest, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        serde_json::from_str(&text)
            .map_err(|e| DatasetError::invalid(path, format!("corrupt manifest: {e}")))
    }

    pub fn write(&self, path: &Path) -> Result<(), DatasetError> {
        let text = serde_json::to_string_pretty(self).expect("manifest serialises");
        atomic_write(path, |w| w.write_all(text.as_bytes())).map_err(|e| DatasetError::io(path, e))
    }

    fn same_job(&self, other: &Manifest) -> bool {
        self.format == other.format
            && self.seed == other.seed
            && self.train == other.train
            && self.val == other.val
            && self.seconds == other.seconds
    }
}

/// The SHA-256 of a file, as lowercase hex.
pub fn sha256_file(path: &Path) -> Result<String, DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e))?;
    Ok(sha256_hex(&bytes))
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

/// What happened to each scene of a run.
#[derive(Clone, Debug, Default)]
pub struct GenerateReport {
    pub simulated: Vec<String>,
    pub skipped: Vec<String>,
}

/// Runs the dataset job. `progress(done_scenes, total_scenes, name)` is called as scenes
/// finish (from worker threads).
pub fn generate(
    opts: &DatasetOptions,
    progress: &(dyn Fn(usize, usize, &str) + Sync),
) -> Result<GenerateReport, DatasetError> {
    if !(opts.seconds.is_finite() && opts.seconds > 0.0) {
        return Err(DatasetError::invalid(
            &opts.out,
            format!("--seconds must be positive, got {}", opts.seconds),
        ));
    }
    if opts.train + opts.val == 0 {
        return Err(DatasetError::invalid(
            &opts.out,
            "nothing to do: --train and --val are both 0",
        ));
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
        scenes: Vec::new(),
    };
    let mut manifest = if manifest_path.exists() {
        let old = Manifest::read(&manifest_path)?;
        if !old.same_job(&fresh) {
            return Err(DatasetError::invalid(
                &manifest_path,
                format!(
                    "holds a dataset made with other options (seed {}, train {}, val {}, seconds {}); \
                     choose another --out or repeat those options to resume",
                    old.seed, old.train, old.val, old.seconds
                ),
            ));
        }
        old
    } else {
        if opts.out.exists()
            && std::fs::read_dir(&opts.out)
                .map_err(|e| DatasetError::io(&opts.out, e))?
                .next()
                .is_some()
        {
            return Err(DatasetError::invalid(
                &opts.out,
                "exists, is not empty and has no manifest.json: refusing to write a dataset into it",
            ));
        }
        fresh
    };
    for split in ["train", "val"] {
        let dir = opts.out.join(split);
        std::fs::create_dir_all(&dir).map_err(|e| DatasetError::io(&dir, e))?;
    }

    // The job list: global index i → (split, index within split).
    let jobs: Vec<(String, u64, String)> = (0..opts.train)
        .map(|i| {
            (
                "train".to_string(),
                i as u64,
                format!("train/scene_{i:04}.safetensors"),
            )
        })
        .chain((0..opts.val).map(|i| {
            (
                "val".to_string(),
                (opts.train + i) as u64,
                format!("val/scene_{i:04}.safetensors"),
            )
        }))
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
            let scene = random_scene(opts.seed, *index, opts.seconds);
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
    Ok(report)
}
