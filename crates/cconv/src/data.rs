//! Training and validation scenes, from either dataset layout:
//!
//! - rivulet's (`rivulet dataset`): `manifest.json` plus one safetensors record per scene,
//!   split into `train` and `val`;
//! - DeepLagrangianFluids' (DESIGN.md §8): `train/` and `valid/` folders of
//!   `sim_XXXX_NN.msgpack.zst` files, each a zstd-compressed msgpack list of frame dicts
//!   (`pos`, `vel`, `m`, `viscosity`, `frame_id`, `scene_id`, and `box`, `box_normals` in
//!   the first frame of a file) whose arrays are msgpack-numpy maps
//!   (`nd`, `type`, `shape`, `data`). The files `sim_XXXX_00`, `_01`, … of one simulation
//!   are consecutive chunks of its frames.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rivulet_dataset::{Manifest, SceneRecord, MANIFEST};
use rmpv::Value;
use sha2::{Digest, Sha256};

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
    /// sha256 of the manifest (rivulet) or of the sorted file names and sizes (DLF).
    pub dataset_hash: String,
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
    if dir.join(sub).is_dir() {
        return load_dlf(&dir.join(sub));
    }
    Err(invalid(
        dir,
        format!(
            "neither a rivulet dataset ({MANIFEST}) nor a DeepLagrangianFluids dataset \
             (a `{sub}/` folder of *.msgpack.zst files)"
        ),
    ))
}

fn load_rivulet(dir: &Path, split: Split) -> Result<Scenes, DataError> {
    let manifest_path = dir.join(MANIFEST);
    let want = match split {
        Split::Train => "train",
        Split::Validation => "val",
    };
    // Read once: the same bytes give the manifest and the dataset's hash.
    let bytes = std::fs::read(&manifest_path).map_err(|source| DataError::Io {
        path: manifest_path.clone(),
        source,
    })?;
    let manifest: Manifest = serde_json::from_slice(&bytes)
        .map_err(|e| invalid(&manifest_path, format!("corrupt manifest: {e}")))?;
    let dataset_hash = hex(&Sha256::digest(&bytes));
    let mut records = Vec::new();
    let mut sources = Vec::new();
    for entry in manifest.scenes.iter().filter(|e| e.split == want) {
        let path = dir.join(&entry.file);
        let record = SceneRecord::read(&path).map_err(|e| invalid(&path, e.to_string()))?;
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
    })
}

/// Frame rate every learned model here runs at (DESIGN.md §2).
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
    pub m: Vec<f32>,
    pub viscosity: Vec<f32>,
    pub frame_id: i64,
    pub scene_id: String,
    /// Present in the first frame of a file.
    pub boundary: Option<BoundarySamples>,
}

fn key_name(v: &Value) -> Option<&str> {
    match v {
        Value::String(s) => s.as_str(),
        Value::Binary(b) => std::str::from_utf8(b).ok(),
        _ => None,
    }
}

fn map_get<'a>(map: &'a [(Value, Value)], key: &str) -> Option<&'a Value> {
    map.iter()
        .find(|(k, _)| key_name(k) == Some(key))
        .map(|(_, v)| v)
}

/// Decodes a msgpack-numpy array of little-endian f32 (`<f4`) or f64 (`<f8`).
fn decode_array(v: &Value, what: &str) -> Result<(Vec<f32>, Vec<usize>), String> {
    let map = v
        .as_map()
        .ok_or_else(|| format!("`{what}` is not a msgpack-numpy array"))?;
    let ty = map_get(map, "type")
        .and_then(key_name)
        .ok_or_else(|| format!("`{what}` has no dtype"))?;
    let shape: Vec<usize> = map_get(map, "shape")
        .and_then(|s| s.as_array())
        .ok_or_else(|| format!("`{what}` has no shape"))?
        .iter()
        .map(|d| d.as_u64().map(|x| x as usize))
        .collect::<Option<_>>()
        .ok_or_else(|| format!("`{what}` has a bad shape"))?;
    let data = match map_get(map, "data") {
        Some(Value::Binary(b)) => b.as_slice(),
        Some(Value::String(s)) => s.as_bytes(),
        _ => return Err(format!("`{what}` has no data")),
    };
    let count: usize = shape.iter().product();
    let values: Vec<f32> = match ty {
        "<f4" | "f4" | "float32" => {
            if data.len() != 4 * count {
                return Err(format!(
                    "`{what}`: {} bytes for shape {shape:?} of f32",
                    data.len()
                ));
            }
            data.chunks_exact(4)
                .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
                .collect()
        }
        "<f8" | "f8" | "float64" => {
            if data.len() != 8 * count {
                return Err(format!(
                    "`{what}`: {} bytes for shape {shape:?} of f64",
                    data.len()
                ));
            }
            data.chunks_exact(8)
                .map(|c| f64::from_le_bytes(c.try_into().unwrap()) as f32)
                .collect()
        }
        other => return Err(format!("`{what}` has dtype {other}; expected <f4 or <f8")),
    };
    Ok((values, shape))
}

fn vec3(v: &Value, what: &str) -> Result<Vec<[f32; 3]>, String> {
    let (data, shape) = decode_array(v, what)?;
    if shape.len() != 2 || shape[1] != 3 {
        return Err(format!("`{what}` has shape {shape:?}; expected [N, 3]"));
    }
    Ok(data.chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect())
}

fn scalar_array(v: &Value, what: &str, n: usize) -> Result<Vec<f32>, String> {
    let (data, _) = decode_array(v, what)?;
    if data.len() != n {
        return Err(format!(
            "`{what}` has {} values for {n} particles",
            data.len()
        ));
    }
    Ok(data)
}

/// Reads one `*.msgpack.zst` file.
pub fn read_dlf_file(path: &Path) -> Result<Vec<DlfFrame>, DataError> {
    let raw = std::fs::read(path).map_err(|source| DataError::Io {
        path: path.to_path_buf(),
        source,
    })?;
    let bytes = zstd::decode_all(raw.as_slice())
        .map_err(|e| invalid(path, format!("not zstd data: {e}")))?;
    let value = rmpv::decode::read_value(&mut bytes.as_slice())
        .map_err(|e| invalid(path, format!("not msgpack data: {e}")))?;
    let frames = value
        .as_array()
        .ok_or_else(|| invalid(path, "expected a msgpack list of frames"))?;
    let mut out = Vec::with_capacity(frames.len());
    for (k, f) in frames.iter().enumerate() {
        let frame = decode_frame(f).map_err(|m| invalid(path, format!("frame {k}: {m}")))?;
        out.push(frame);
    }
    if out.is_empty() {
        return Err(invalid(path, "no frames"));
    }
    Ok(out)
}

fn decode_frame(f: &Value) -> Result<DlfFrame, String> {
    let map = f.as_map().ok_or("not a dict")?;
    let need = |key: &str| map_get(map, key).ok_or_else(|| format!("missing field `{key}`"));
    let pos = vec3(need("pos")?, "pos")?;
    let vel = vec3(need("vel")?, "vel")?;
    if vel.len() != pos.len() {
        return Err(format!(
            "{} velocities for {} positions",
            vel.len(),
            pos.len()
        ));
    }
    let n = pos.len();
    let m = scalar_array(need("m")?, "m", n)?;
    let viscosity = scalar_array(need("viscosity")?, "viscosity", n)?;
    let frame_id = need("frame_id")?
        .as_i64()
        .ok_or("`frame_id` is not an integer")?;
    let scene_id = match need("scene_id")? {
        v if key_name(v).is_some() => key_name(v).unwrap_or_default().to_string(),
        v => v.to_string(),
    };
    let boundary = match (map_get(map, "box"), map_get(map, "box_normals")) {
        (Some(b), Some(nrm)) => {
            let b = vec3(b, "box")?;
            let nrm = vec3(nrm, "box_normals")?;
            if b.len() != nrm.len() {
                return Err("`box` and `box_normals` differ in length".into());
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

fn array_value(data: &[f32], shape: &[usize]) -> Value {
    let bytes: Vec<u8> = data.iter().flat_map(|x| x.to_le_bytes()).collect();
    Value::Map(vec![
        (Value::from("nd"), Value::Boolean(true)),
        (Value::from("type"), Value::from("<f4")),
        (Value::from("kind"), Value::from("")),
        (
            Value::from("shape"),
            Value::Array(shape.iter().map(|&d| Value::from(d as u64)).collect()),
        ),
        (Value::from("data"), Value::Binary(bytes)),
    ])
}

/// Writes frames in DeepLagrangianFluids' layout (for tests and for exporting).
pub fn write_dlf_file(path: &Path, frames: &[DlfFrame]) -> Result<(), DataError> {
    let flat = |v: &[[f32; 3]]| v.iter().flatten().copied().collect::<Vec<f32>>();
    let list: Vec<Value> = frames
        .iter()
        .map(|f| {
            let n = f.pos.len();
            let mut m = vec![
                (Value::from("pos"), array_value(&flat(&f.pos), &[n, 3])),
                (Value::from("vel"), array_value(&flat(&f.vel), &[n, 3])),
                (Value::from("m"), array_value(&f.m, &[n])),
                (Value::from("viscosity"), array_value(&f.viscosity, &[n])),
                (Value::from("frame_id"), Value::from(f.frame_id)),
                (Value::from("scene_id"), Value::from(f.scene_id.as_str())),
            ];
            if let Some((b, nrm)) = &f.boundary {
                m.push((Value::from("box"), array_value(&flat(b), &[b.len(), 3])));
                m.push((
                    Value::from("box_normals"),
                    array_value(&flat(nrm), &[nrm.len(), 3]),
                ));
            }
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

/// Loads a folder of DLF files, one scene per simulation (`sim_XXXX_NN` chunks joined).
fn load_dlf(dir: &Path) -> Result<Scenes, DataError> {
    let entries = std::fs::read_dir(dir).map_err(|source| DataError::Io {
        path: dir.to_path_buf(),
        source,
    })?;
    let mut files: Vec<PathBuf> = entries
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.to_string_lossy().ends_with(".msgpack.zst"))
        .collect();
    files.sort();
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
    for (name, chunks) in groups {
        let mut frames = Vec::new();
        let mut boundary = None;
        for c in &chunks {
            let mut fr = read_dlf_file(c)?;
            if boundary.is_none() {
                boundary = fr.iter().find_map(|f| f.boundary.clone());
            }
            frames.append(&mut fr);
        }
        frames.sort_by_key(|f| f.frame_id);
        let first = &chunks[0];
        let (bp, bn) =
            boundary.ok_or_else(|| invalid(first, "no `box`/`box_normals` in any frame"))?;
        let n = frames[0].pos.len();
        if let Some(f) = frames.iter().find(|f| f.pos.len() != n) {
            return Err(invalid(
                first,
                format!(
                    "frame {} has {} particles, frame 0 has {n}",
                    f.frame_id,
                    f.pos.len()
                ),
            ));
        }
        let radius = 0.025f32;
        let volume = (2.0 * radius).powi(3);
        let mut metadata = BTreeMap::new();
        metadata.insert(
            "source".into(),
            format!("DeepLagrangianFluids {}", first.display()),
        );
        let record = SceneRecord {
            name,
            fps: DATA_FPS,
            particle_radius: radius,
            frames: frames.len(),
            particles: n,
            positions: frames.iter().flat_map(|f| f.pos.iter().copied()).collect(),
            velocities: frames.iter().flat_map(|f| f.vel.iter().copied()).collect(),
            boundary_positions: bp,
            boundary_normals: bn,
            rest_density: frames[0].m.iter().map(|m| m / volume).collect(),
            viscosity: frames[0].viscosity.clone(),
            metadata,
        };
        check_record(&record, first)?;
        records.push(record);
        sources.push(first.clone());
    }
    Ok(Scenes {
        records,
        sources,
        dataset_hash: hex(&hasher.finalize()),
    })
}
