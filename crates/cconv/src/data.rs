//! Training and validation scenes, from either dataset layout:
//!
//! - rivulet's (`rivulet dataset`): `manifest.json` plus one safetensors record per scene,
//!   split into `train` and `val`;
//! - DeepLagrangianFluids' (DLF): `sim_XXXX_NN.msgpack.zst` files as its
//!   `datasets/create_physics_records.py` writes them, either in `train/` and `valid/`
//!   folders or directly in the folder given. A folder of such files with neither subfolder
//!   serves all its simulations as both the training and the validation scenes, and
//!   [`Scenes::note`] says so.
//!
//! A DLF file is a zstd-compressed msgpack list of frame dicts, written with
//! `msgpack_numpy.patch()` (see [`crate::msgpack_numpy`] for the array and scalar maps):
//! `pos`, `vel` (N×3 float32), `m` (per-particle mass, density0·(2r)³), `viscosity`,
//! `frame_id` (an `np.int64` scalar), `scene_id` (a str), and `box`, `box_normals` (the
//! boundary particles and their inward normals) in the first frame of each file. The files
//! `sim_XXXX_00`, `_01`, … of one simulation are consecutive chunks of its frames
//! (`np.array_split`); they are joined into one scene in `frame_id` order and must agree on
//! `scene_id` and the particle count, with no frame missing or repeated. The particle radius
//! is DLF's `PARTICLE_RADIUS`, 0.025 m, so a particle's rest density is `m / (2r)³`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rivulet_dataset::{Manifest, SceneRecord, MANIFEST};
use rmpv::Value;
use sha2::{Digest, Sha256};

use crate::msgpack_numpy::{self as npy, NumpyValue};

/// A data error, naming the file or folder.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{path}: {message}")]
    Invalid { path: PathBuf, message: String },
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
}

fn invalid(path: &Path, message: impl Into<String>) -> DataError {
    DataError::Invalid {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// Which part of a dataset.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Split {
    Train,
    Validation,
}

/// The scenes of one split and a hash that identifies the dataset.
pub struct Scenes {
    pub records: Vec<SceneRecord>,
    /// Where each record came from.
    pub sources: Vec<PathBuf>,
    /// [`content_hash`] of the manifest (rivulet) or sha256 of the sorted file names and
    /// sizes (DLF).
    pub dataset_hash: String,
    /// What the caller should tell the user about how the split was chosen.
    pub note: Option<String>,
}

/// Loads one split of the dataset in `dir`, detecting its layout.
pub fn load_split(dir: &Path, split: Split) -> Result<Scenes, DataError> {
    if !dir.is_dir() {
        return Err(invalid(dir, "not a folder (expected a dataset folder)"));
    }
    if dir.join(MANIFEST).is_file() {
        return load_rivulet(dir, split);
    }
    let sub = match split {
        Split::Train => "train",
        Split::Validation => "valid",
    };
    // DLF's train/ and valid/ layout, where either folder is present.
    if dir.join("train").is_dir() || dir.join("valid").is_dir() {
        if !dir.join(sub).is_dir() {
            return Err(invalid(
                dir,
                format!("a DeepLagrangianFluids dataset without a `{sub}/` folder"),
            ));
        }
        return load_dlf(&dir.join(sub));
    }
    if !dlf_files(dir)?.is_empty() {
        let mut scenes = load_dlf(dir)?;
        let n = scenes.records.len();
        scenes.note = Some(format!(
            "{}: *.msgpack.zst files with no train/ or valid/ folder; using its {n} \
             simulation{} as both training and validation scenes",
            dir.display(),
            if n == 1 { "" } else { "s" }
        ));
        return Ok(scenes);
    }
    Err(invalid(
        dir,
        format!(
            "neither a rivulet dataset ({MANIFEST}) nor a DeepLagrangianFluids dataset \
             (*.msgpack.zst files, in a `{sub}/` folder or in this one)"
        ),
    ))
}

fn load_rivulet(dir: &Path, split: Split) -> Result<Scenes, DataError> {
    let manifest_path = dir.join(MANIFEST);
    let want = match split {
        Split::Train => "train",
        Split::Validation => "val",
    };
    let bytes = std::fs::read(&manifest_path).map_err(|source| DataError::Io {
        path: manifest_path.clone(),
        source,
    })?;
    let manifest: Manifest = serde_json::from_slice(&bytes)
        .map_err(|e| invalid(&manifest_path, format!("corrupt manifest: {e}")))?;
    let dataset_hash = content_hash(&manifest);
    let mut records = Vec::new();
    let mut sources = Vec::new();
    for entry in manifest.scenes.iter().filter(|e| e.split == want) {
        let path = dir.join(&entry.file);
        let bytes = std::fs::read(&path).map_err(|source| DataError::Io {
            path: path.clone(),
            source,
        })?;
        let record = SceneRecord::from_bytes(&bytes).map_err(|m| invalid(&path, m))?;
        // A broken file is named by what is wrong inside it; a sound one must still match
        // the manifest, whose file hashes make the dataset's hash.
        if hex(&Sha256::digest(&bytes)) != entry.sha256 {
            return Err(invalid(
                &path,
                format!(
                    "does not match the sha256 that {MANIFEST} records for it (changed or \
                     damaged since the dataset was made)"
                ),
            ));
        }
        check_record(&record, &path)?;
        records.push(record);
        sources.push(path);
    }
    if records.is_empty() {
        return Err(invalid(
            &manifest_path,
            format!("no `{want}` scenes listed"),
        ));
    }
    Ok(Scenes {
        records,
        sources,
        dataset_hash,
        note: None,
    })
}

/// The hash that identifies a rivulet dataset: sha256 over its scene files' names and
/// content hashes (from the manifest), sorted. Unlike the manifest's own bytes it leaves out
/// the wall times, so a regenerated dataset, or one merged from shards, has the hash of the
/// original and a checkpoint trained on it resumes.
pub fn content_hash(manifest: &Manifest) -> String {
    let mut lines: Vec<String> = manifest
        .scenes
        .iter()
        .map(|e| format!("{}\t{}\n", e.file, e.sha256))
        .collect();
    lines.sort();
    hex(&Sha256::digest(lines.concat().as_bytes()))
}

/// Frame rate every learned model here runs at (DeepLagrangianFluids' datasets and ours are sampled at 50 fps).
pub const DATA_FPS: f64 = 50.0;

fn check_record(r: &SceneRecord, path: &Path) -> Result<(), DataError> {
    r.validate().map_err(|m| invalid(path, m))?;
    if (r.fps - DATA_FPS).abs() > 1e-6 {
        return Err(invalid(
            path,
            format!(
                "recorded at {} fps; the network steps 1/{DATA_FPS} s",
                r.fps
            ),
        ));
    }
    if r.frames < 3 {
        return Err(invalid(
            path,
            format!("{} frames; training needs at least 3", r.frames),
        ));
    }
    if r.particles == 0 {
        return Err(invalid(path, "no fluid particles"));
    }
    Ok(())
}

fn hex(bytes: &[u8]) -> String {
    bytes.iter().map(|b| format!("{b:02x}")).collect()
}

/// Boundary particles and their normals.
pub type BoundarySamples = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// A frame of a DeepLagrangianFluids file.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct DlfFrame {
    pub pos: Vec<[f32; 3]>,
    pub vel: Vec<[f32; 3]>,
    /// Per-particle mass, density0·(2r)³ (kg).
    pub m: Vec<f32>,
    pub viscosity: Vec<f32>,
    pub frame_id: i64,
    pub scene_id: String,
    /// Present in the first frame of a file.
    pub boundary: Option<BoundarySamples>,
}

/// DLF's `PARTICLE_RADIUS` (`create_physics_scenes.py`), which its files do not store.
pub const DLF_PARTICLE_RADIUS: f32 = 0.025;

fn array<'a>(v: &'a Value, what: &str) -> Result<NumpyValue<'a>, String> {
    match NumpyValue::decode(v, what)? {
        Some(a) if a.shape.is_some() => Ok(a),
        Some(a) => Err(format!(
            "`{what}` is a numpy scalar ({}); expected an array",
            a.dtype.text
        )),
        None => Err(format!("`{what}` is {v}, not a msgpack-numpy array")),
    }
}

fn vec3(v: &Value, what: &str) -> Result<Vec<[f32; 3]>, String> {
    let a = array(v, what)?;
    let shape = a.shape.as_deref().unwrap_or_default();
    if shape.len() != 2 || shape[1] != 3 {
        return Err(format!("`{what}` has shape {shape:?}; expected [N, 3]"));
    }
    let data = a.to_f32(what)?;
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        return Err(format!("`{what}` of particle {} is not finite", i / 3));
    }
    Ok(data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

fn per_particle(v: &Value, what: &str, n: usize) -> Result<Vec<f32>, String> {
    let data = array(v, what)?.to_f32(what)?;
    if data.len() != n {
        return Err(format!(
            "`{what}` has {} values for the {n} particles of `pos`",
            data.len()
        ));
    }
    if let Some(i) = data.iter().position(|x| !x.is_finite()) {
        return Err(format!("`{what}` of particle {i} is not finite"));
    }
    Ok(data)
}

/// Reads one `*.msgpack.zst` file; an error names the file and the frame.
pub fn read_dlf_file(path: &Path) -> Result<Vec<DlfFrame>, DataError> {
    let raw = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    decode_dlf(&raw, path)
}

/// [`read_dlf_file`] on the file's bytes already in memory; `path` only names them in errors.
pub fn decode_dlf(raw: &[u8], path: &Path) -> Result<Vec<DlfFrame>, DataError> {
    let bytes = unzstd(raw, path)?;
    let value = rmpv::decode::read_value(&mut bytes.as_slice())
        .map_err(|e| invalid(path, format!("not msgpack data: {e}")))?;
    let frames = value
        .as_array()
        .ok_or_else(|| invalid(path, "expected a msgpack list of frames"))?;
    let out = frames
        .iter()
        .enumerate()
        .map(|(k, f)| decode_frame(f, k).map_err(|m| invalid(path, m)))
        .collect::<Result<Vec<_>, _>>()?;
    if out.is_empty() {
        return Err(invalid(path, "no frames"));
    }
    Ok(out)
}

/// Decompressed DLF data may be at most this many times its compressed size (or
/// [`DLF_MIN_LIMIT`], whichever is larger). DLF files are float32 arrays, which zstd shrinks
/// by a small factor; without a bound, 64 KB of RLE blocks decompress to 2 GiB (a zstd bomb,
/// found by constructing one against the `dlf` fuzz target).
const DLF_MAX_RATIO: u64 = 1000;
/// The decompressed size always allowed, however small the file.
const DLF_MIN_LIMIT: u64 = 64 << 20;

/// All zstd frames of `raw`, refused once they decompress past the limit above.
fn unzstd(raw: &[u8], path: &Path) -> Result<Vec<u8>, DataError> {
    use std::io::Read;
    let limit = (raw.len() as u64)
        .saturating_mul(DLF_MAX_RATIO)
        .max(DLF_MIN_LIMIT);
    let not_zstd = |e: std::io::Error| invalid(path, format!("not zstd data: {e}"));
    let mut out = Vec::new();
    zstd::stream::read::Decoder::with_buffer(raw)
        .map_err(not_zstd)?
        .take(limit + 1)
        .read_to_end(&mut out)
        .map_err(not_zstd)?;
    if out.len() as u64 > limit {
        return Err(invalid(
            path,
            format!(
                "zstd data of {} bytes decompresses to more than {limit} bytes \
                 (over {DLF_MAX_RATIO} times its size): not a DLF file",
                raw.len()
            ),
        ));
    }
    Ok(out)
}

/// Frame `index` of a file; the message names it by index and, once read, `frame_id`.
fn decode_frame(f: &Value, index: usize) -> Result<DlfFrame, String> {
    let map = f
        .as_map()
        .ok_or_else(|| format!("frame {index}: not a dict"))?;
    let frame_id = match npy::map_get(map, "frame_id") {
        Some(v) => npy::integer(v, "frame_id").map_err(|e| format!("frame {index}: {e}"))?,
        None => return Err(format!("frame {index}: missing field `frame_id`")),
    };
    decode_fields(map, frame_id).map_err(|e| format!("frame {index} (frame_id {frame_id}): {e}"))
}

fn decode_fields(map: &[(Value, Value)], frame_id: i64) -> Result<DlfFrame, String> {
    let need = |key: &str| npy::map_get(map, key).ok_or_else(|| format!("missing field `{key}`"));
    let pos = vec3(need("pos")?, "pos")?;
    let vel = vec3(need("vel")?, "vel")?;
    let n = pos.len();
    if vel.len() != n {
        return Err(format!("`vel` has {} rows, `pos` {n}", vel.len()));
    }
    let m = per_particle(need("m")?, "m", n)?;
    if let Some(i) = m.iter().position(|&x| x <= 0.0) {
        return Err(format!(
            "`m` of particle {i} is {}; masses are positive",
            m[i]
        ));
    }
    let viscosity = per_particle(need("viscosity")?, "viscosity", n)?;
    let scene_id = need("scene_id")?;
    let scene_id = npy::text(scene_id).map_or_else(|| scene_id.to_string(), str::to_string);
    let boundary = match (npy::map_get(map, "box"), npy::map_get(map, "box_normals")) {
        (Some(b), Some(nrm)) => {
            let b = vec3(b, "box")?;
            let nrm = vec3(nrm, "box_normals")?;
            if b.len() != nrm.len() {
                return Err(format!(
                    "`box` has {} rows, `box_normals` {}",
                    b.len(),
                    nrm.len()
                ));
            }
            Some((b, nrm))
        }
        (None, None) => None,
        _ => return Err("`box` without `box_normals` or the reverse".into()),
    };
    Ok(DlfFrame {
        pos,
        vel,
        m,
        viscosity,
        frame_id,
        scene_id,
        boundary,
    })
}

/// Writes frames as DLF's `create_physics_records.py` does: msgpack-numpy maps with bin keys,
/// `frame_id` an `np.int64` scalar, the fields in its order (for tests and exporting).
pub fn write_dlf_file(path: &Path, frames: &[DlfFrame]) -> Result<(), DataError> {
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let list: Vec<Value> = frames
        .iter()
        .map(|f| {
            let n = f.pos.len();
            let mut m = Vec::new();
            if let Some((b, nrm)) = &f.boundary {
                m.push((Value::from("box"), npy::encode_f32(&flat(b), &[b.len(), 3])));
                m.push((
                    Value::from("box_normals"),
                    npy::encode_f32(&flat(nrm), &[nrm.len(), 3]),
                ));
            }
            m.extend([
                (Value::from("frame_id"), npy::encode_i64_scalar(f.frame_id)),
                (Value::from("scene_id"), Value::from(f.scene_id.as_str())),
                (Value::from("pos"), npy::encode_f32(&flat(&f.pos), &[n, 3])),
                (Value::from("vel"), npy::encode_f32(&flat(&f.vel), &[n, 3])),
                (Value::from("m"), npy::encode_f32(&f.m, &[f.m.len()])),
                (
                    Value::from("viscosity"),
                    npy::encode_f32(&f.viscosity, &[f.viscosity.len()]),
                ),
            ]);
            Value::Map(m)
        })
        .collect();
    let mut buf = Vec::new();
    rmpv::encode::write_value(&mut buf, &Value::Array(list))
        .map_err(|e| invalid(path, e.to_string()))?;
    let compressed = zstd::encode_all(buf.as_slice(), 3).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    rivulet_particles::atomic_write(path, |w| w.write_all(&compressed))
        .map_err(|e| invalid(path, e.to_string()))
}

/// The `*.msgpack.zst` files directly in `dir`, sorted.
fn dlf_files(dir: &Path) -> Result<Vec<PathBuf>, DataError> {
    let entries = std::fs::read_dir(dir).map_err(|source| DataError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && p.to_string_lossy().ends_with(".msgpack.zst"))
        .collect();
    files.sort();
    Ok(files)
}

/// Loads a folder of DLF files, one scene per simulation (`sim_XXXX_NN` chunks joined).
fn load_dlf(dir: &Path) -> Result<Scenes, DataError> {
    let files = dlf_files(dir)?;
    if files.is_empty() {
        return Err(invalid(dir, "no *.msgpack.zst files"));
    }
    let mut hasher = Sha256::new();
    let mut groups: BTreeMap<String, Vec<PathBuf>> = BTreeMap::new();
    for f in &files {
        let name = f
            .file_name()
            .unwrap_or_default()
            .to_string_lossy()
            .to_string();
        let size = std::fs::metadata(f).map(|m| m.len()).unwrap_or(0);
        hasher.update(format!("{name} {size}\n"));
        let stem = name.trim_end_matches(".msgpack.zst");
        // sim_0001_03 → sim_0001; a name without a chunk suffix is its own scene.
        let key = match stem.rsplit_once('_') {
            Some((head, tail))
                if tail.chars().all(|c| c.is_ascii_digit()) && head.contains('_') =>
            {
                head
            }
            _ => stem,
        };
        groups.entry(key.to_string()).or_default().push(f.clone());
    }
    let mut records = Vec::new();
    let mut sources = Vec::new();
    for (key, chunks) in groups {
        let record = join_chunks(&key, &chunks)?;
        check_record(&record, &chunks[0])?;
        records.push(record);
        sources.push(chunks[0].clone());
    }
    Ok(Scenes {
        records,
        sources,
        dataset_hash: hex(&hasher.finalize()),
        note: None,
    })
}

/// One simulation from its chunk files; errors name the file and the frame.
fn join_chunks(key: &str, chunks: &[PathBuf]) -> Result<SceneRecord, DataError> {
    // (chunk, index in its file, frame)
    let mut frames: Vec<(usize, usize, DlfFrame)> = Vec::new();
    for (c, path) in chunks.iter().enumerate() {
        let read = read_dlf_file(path)?;
        frames.extend(read.into_iter().enumerate().map(|(k, f)| (c, k, f)));
    }
    frames.sort_by_key(|(_, _, f)| f.frame_id);
    let where_ = |c: usize, k: usize, f: &DlfFrame| {
        format!(
            "{} frame {k} (frame_id {})",
            chunks[c].display(),
            f.frame_id
        )
    };
    let (c0, k0, first) = &frames[0];
    let n = first.pos.len();
    for pair in frames.windows(2) {
        let ((ca, ka, a), (cb, kb, b)) = (&pair[0], &pair[1]);
        if a.frame_id.checked_add(1) != Some(b.frame_id) {
            let what = if a.frame_id == b.frame_id {
                "repeats the frame_id of"
            } else {
                "does not follow on (a chunk is missing?) from"
            };
            return Err(invalid(
                &chunks[*cb],
                format!(
                    "frame {kb} (frame_id {}) {what} {}",
                    b.frame_id,
                    where_(*ca, *ka, a)
                ),
            ));
        }
    }
    for (c, k, f) in &frames {
        if f.pos.len() != n {
            return Err(invalid(
                &chunks[*c],
                format!(
                    "frame {k} (frame_id {}) has {} particles, {} has {n}",
                    f.frame_id,
                    f.pos.len(),
                    where_(*c0, *k0, first)
                ),
            ));
        }
        if f.scene_id != first.scene_id {
            return Err(invalid(
                &chunks[*c],
                format!(
                    "frame {k} (frame_id {}) has scene_id `{}`, {} has `{}`",
                    f.frame_id,
                    f.scene_id,
                    where_(*c0, *k0, first),
                    first.scene_id
                ),
            ));
        }
    }
    // DLF's reader takes the box from the first frame of a file.
    let (bp, bn) = frames
        .iter()
        .find_map(|(_, _, f)| f.boundary.clone())
        .ok_or_else(|| invalid(&chunks[0], "no `box`/`box_normals` in any frame"))?;
    let radius = DLF_PARTICLE_RADIUS;
    // m = density0·(2r)³ in create_physics_records.py, so density0 = m/(2r)³.
    let volume = (2.0 * radius).powi(3);
    let rest_density = first.m.iter().map(|m| m / volume).collect();
    let viscosity = first.viscosity.clone();
    let name = if first.scene_id.is_empty() {
        key.to_string()
    } else {
        first.scene_id.clone()
    };
    let mut metadata = BTreeMap::new();
    metadata.insert(
        "source".into(),
        format!("DeepLagrangianFluids {}", chunks[0].display()),
    );
    Ok(SceneRecord {
        name,
        fps: DATA_FPS,
        particle_radius: radius,
        frames: frames.len(),
        particles: n,
        positions: frames
            .iter()
            .flat_map(|(_, _, f)| f.pos.iter().copied())
            .collect(),
        velocities: frames
            .iter()
            .flat_map(|(_, _, f)| f.vel.iter().copied())
            .collect(),
        boundary_positions: bp,
        boundary_normals: bn,
        rest_density,
        viscosity,
        metadata,
    })
}
