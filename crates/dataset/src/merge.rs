//! `rivulet dataset-merge`: the shards of one `rivulet dataset --shard K/N` job joined
//! into the dataset that an unsharded run with the same options writes (the same files,
//! byte for byte; the manifest differs only in the scenes' wall times).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rivulet_particles::atomic_write;

use crate::generate::{sha256_hex, Manifest, MANIFEST};
use crate::record::DatasetError;

/// What a merge did.
#[derive(Clone, Debug)]
pub struct MergeReport {
    pub scenes: usize,
    pub manifest: Manifest,
}

/// Checks the shard folders `shards` and merges them into `out` (absent or empty).
///
/// Refused, before anything is written: a folder without a shard manifest; shards of
/// different jobs or shard counts; a shard given twice; a scene listed by a shard it does
/// not belong to; a file whose SHA-256 differs from its shard manifest's (named); a scene
/// no shard holds (named, with its shard).
pub fn merge(out: &Path, shards: &[PathBuf]) -> Result<MergeReport, DatasetError> {
    let Some(first_dir) = shards.first() else {
        return Err(DatasetError::invalid(out, "no shard folders given"));
    };
    let mut manifests: Vec<(PathBuf, Manifest)> = Vec::new();
    for dir in shards {
        let path = dir.join(MANIFEST);
        let m = Manifest::read(&path)?;
        if m.shard.is_none() {
            return Err(DatasetError::invalid(
                &path,
                "is not a shard's manifest (it has no `shard`): merge the folders written by `rivulet dataset --shard K/N`",
            ));
        }
        manifests.push((path, m));
    }
    let (first_path, first) = &manifests[0];
    let count = first.shard.expect("checked").count;
    let mut owner: BTreeMap<usize, &Path> = BTreeMap::new();
    for (path, m) in &manifests {
        let shard = m.shard.expect("checked");
        if !m.same_job(first) || shard.count != count {
            return Err(DatasetError::invalid(
                path,
                format!(
                    "belongs to another job than {} ({} against {})",
                    first_path.display(),
                    m.describe(),
                    first.describe()
                ),
            ));
        }
        if let Some(other) = owner.insert(shard.index, path) {
            return Err(DatasetError::invalid(
                path,
                format!("shard {shard} is also {}", other.display()),
            ));
        }
    }
    // Every file of every shard: its scene must be the shard's own, and its bytes those its
    // manifest lists.
    let jobs = first.jobs();
    let mut held: BTreeMap<&str, (&Path, &crate::ManifestEntry)> = BTreeMap::new();
    for ((path, m), dir) in manifests.iter().zip(shards) {
        let shard = m.shard.expect("checked");
        for e in &m.scenes {
            let Some((_, i, _)) = jobs.iter().find(|j| j.2 == e.file) else {
                return Err(DatasetError::invalid(
                    path,
                    format!("lists {}, which is not a scene of this job", e.file),
                ));
            };
            if !shard.owns(*i as usize) {
                return Err(DatasetError::invalid(
                    path,
                    format!(
                        "lists {} (scene {i}), which belongs to shard {}/{count}, not {shard}",
                        e.file,
                        *i as usize % count
                    ),
                ));
            }
            let file = dir.join(&e.file);
            let bytes = std::fs::read(&file).map_err(|err| DatasetError::io(&file, err))?;
            let sha = sha256_hex(&bytes);
            if sha != e.sha256 {
                return Err(DatasetError::invalid(
                    &file,
                    format!(
                        "changed since its shard was written: SHA-256 {sha}, but {} lists {}",
                        path.display(),
                        e.sha256
                    ),
                ));
            }
            held.insert(e.file.as_str(), (dir.as_path(), e));
        }
    }
    let missing: Vec<String> = jobs
        .iter()
        .filter(|j| !held.contains_key(j.2.as_str()))
        .map(|j| format!("{} (shard {}/{count})", j.2, j.1 as usize % count))
        .collect();
    if !missing.is_empty() {
        let shown = missing
            .iter()
            .take(10)
            .cloned()
            .collect::<Vec<_>>()
            .join(", ");
        return Err(DatasetError::invalid(
            first_dir,
            format!(
                "the shards do not hold {} of the job's {} scenes: {shown}{} (rerun those shards: they resume)",
                missing.len(),
                jobs.len(),
                if missing.len() > 10 { ", ..." } else { "" }
            ),
        ));
    }
    if out.exists()
        && std::fs::read_dir(out)
            .map_err(|e| DatasetError::io(out, e))?
            .next()
            .is_some()
    {
        return Err(DatasetError::invalid(
            out,
            "exists and is not empty: refusing to merge into it",
        ));
    }
    for split in ["train", "val"] {
        let d = out.join(split);
        std::fs::create_dir_all(&d).map_err(|e| DatasetError::io(&d, e))?;
    }
    let mut manifest = first.clone();
    manifest.shard = None;
    manifest.scenes = Vec::new();
    for (file, (dir, entry)) in &held {
        let (src, dst) = (dir.join(file), out.join(file));
        let bytes = std::fs::read(&src).map_err(|e| DatasetError::io(&src, e))?;
        if sha256_hex(&bytes) != entry.sha256 {
            return Err(DatasetError::invalid(&src, "changed during the merge"));
        }
        atomic_write(&dst, |w| w.write_all(&bytes)).map_err(|e| DatasetError::io(&dst, e))?;
        manifest.scenes.push((*entry).clone());
    }
    // Sorted by file, as `generate` keeps its manifest.
    manifest.scenes.sort_by(|a, b| a.file.cmp(&b.file));
    manifest.write(&out.join(MANIFEST))?;
    Ok(MergeReport {
        scenes: manifest.scenes.len(),
        manifest,
    })
}
