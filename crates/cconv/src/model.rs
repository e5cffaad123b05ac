//! Model files: safetensors with one tensor per parameter (names as DeepLagrangianFluids'
//! state dict: `conv0_fluid.kernel` [4, 4, 4, cin, cout], `dense1.weight` [cin, cout], …)
//! and one metadata entry, `rivulet`, a JSON object with the format, the architecture,
//! the training configuration, the dataset hash and the iteration count.
//!
//! Checkpoints are model files with the Adam moments as extra tensors (`adam_m/…`,
//! `adam_v/…`) and the iteration in the metadata; [`load`] and [`decode_weights`] read
//! either kind of file as a model.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, TensorView};
use safetensors::SafeTensors;
use serde::{Deserialize, Serialize};

use crate::network::{Architecture, CConvNet};

pub const MODEL_FORMAT: &str = "rivulet-cconv-model-1";
pub const METADATA_KEY: &str = "rivulet";

/// The shipped default model: `models/cconv_next.safetensors`, trained by `rivulet train
/// --config models/cconv_next.toml` (the default configuration, 10,000 iterations) on the
/// default dataset; its metadata records the cost, and docs/learned-solvers.md the command.
pub static DEFAULT_MODEL: &[u8] = include_bytes!("../../../models/cconv_next.safetensors");

/// A model error, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct ModelError {
    pub path: PathBuf,
    pub message: String,
}

fn err(path: &Path, message: impl Into<String>) -> ModelError {
    ModelError {
        path: path.to_path_buf(),
        message: message.into(),
    }
}

/// What a model file records besides its weights.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ModelInfo {
    pub format: String,
    pub architecture: Architecture,
    /// The training configuration (TOML text), empty for an untrained model.
    #[serde(default)]
    pub training: String,
    #[serde(default)]
    pub dataset_hash: String,
    #[serde(default)]
    pub iterations: usize,
    #[serde(default)]
    pub parameters: usize,
    /// Extra facts (e.g. the last validation errors).
    #[serde(default)]
    pub notes: std::collections::BTreeMap<String, String>,
    /// How the network's prediction becomes the next state: `"cconv"` (absent in older
    /// files) uses it as is; `"energy"` holds it to the constraints of `solver` first
    /// (the paper's Algorithm 2, run by `rivulet-learn`).
    #[serde(default = "cconv_method", skip_serializing_if = "is_cconv")]
    pub method: String,
    /// The constraint solver's configuration of an energy model (a JSON object that
    /// `rivulet-energy`'s `SolverConfig` reads); this crate stores it without reading it.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub solver: Option<serde_json::Value>,
}

/// The method of a plain CConv model.
pub const CCONV_METHOD: &str = "cconv";

fn cconv_method() -> String {
    CCONV_METHOD.into()
}

fn is_cconv(method: &String) -> bool {
    method == CCONV_METHOD
}

impl Default for ModelInfo {
    fn default() -> Self {
        Self {
            format: String::new(),
            architecture: Architecture::default(),
            training: String::new(),
            dataset_hash: String::new(),
            iterations: 0,
            parameters: 0,
            notes: Default::default(),
            method: cconv_method(),
            solver: None,
        }
    }
}

/// A loaded model: the network and its record.
pub struct Model {
    pub net: CConvNet,
    pub info: ModelInfo,
}

fn to_bytes(v: &[f32]) -> Vec<u8> {
    v.iter().flat_map(|x| x.to_le_bytes()).collect()
}

/// Serialises the network (and optional extra named tensors with the parameters' layout,
/// e.g. Adam moments) with its metadata.
pub fn encode(
    net: &CConvNet,
    info: &ModelInfo,
    extra: &[(&str, &[f32])],
) -> Result<Vec<u8>, String> {
    let mut buffers: Vec<(String, Vec<usize>, Vec<u8>)> = Vec::new();
    for spec in &net.tensors {
        let data = &net.params[spec.offset..spec.offset + spec.len];
        buffers.push((spec.name.clone(), spec.shape.clone(), to_bytes(data)));
        for (prefix, values) in extra {
            let data = &values[spec.offset..spec.offset + spec.len];
            buffers.push((
                format!("{prefix}/{}", spec.name),
                spec.shape.clone(),
                to_bytes(data),
            ));
        }
    }
    let views: Vec<(String, TensorView)> = buffers
        .iter()
        .map(|(name, shape, bytes)| {
            TensorView::new(Dtype::F32, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<_, _>>()?;
    let meta = serde_json::to_string(info).map_err(|e| e.to_string())?;
    let metadata = HashMap::from([(METADATA_KEY.to_string(), meta)]);
    safetensors::serialize(views, Some(metadata)).map_err(|e| e.to_string())
}

/// Writes a model file atomically.
pub fn save(
    path: &Path,
    net: &CConvNet,
    info: &ModelInfo,
    extra: &[(&str, &[f32])],
) -> Result<(), ModelError> {
    let bytes = encode(net, info, extra).map_err(|m| err(path, m))?;
    rivulet_particles::atomic_write(path, |w| w.write_all(&bytes))
        .map_err(|e| err(path, e.to_string()))
}

/// The metadata of a model or checkpoint file (format and architecture checked), from its
/// header alone: for what a file says about its training without reading its tensors.
pub fn read_info(bytes: &[u8], path: &Path) -> Result<ModelInfo, ModelError> {
    let (_, header) = SafeTensors::read_metadata(bytes)
        .map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
    let meta = header
        .metadata()
        .as_ref()
        .and_then(|m| m.get(METADATA_KEY))
        .ok_or_else(|| {
            err(
                path,
                format!("no `{METADATA_KEY}` metadata: not a rivulet model"),
            )
        })?;
    let info: ModelInfo =
        serde_json::from_str(meta).map_err(|e| err(path, format!("bad model metadata: {e}")))?;
    if info.format != MODEL_FORMAT {
        return Err(err(
            path,
            format!("format `{}`, expected `{MODEL_FORMAT}`", info.format),
        ));
    }
    info.architecture
        .validate()
        .map_err(|m| err(path, format!("architecture: {m}")))?;
    Ok(info)
}

/// Parses a model (or checkpoint) file; returns also the extra tensors with `prefixes`.
pub fn decode(
    bytes: &[u8],
    path: &Path,
    prefixes: &[&str],
) -> Result<(Model, Vec<Vec<f32>>), ModelError> {
    let tensors = SafeTensors::deserialize(bytes)
        .map_err(|e| err(path, format!("not a safetensors file: {e}")))?;
    let info = read_info(bytes, path)?;
    let mut net = CConvNet::zeros(info.architecture.clone());
    let mut extras = vec![vec![0.0f32; net.params.len()]; prefixes.len()];
    let mut expected = 0;
    for spec in net.tensors.clone() {
        let read = |name: &str, out: &mut [f32]| -> Result<(), ModelError> {
            let t = tensors
                .tensor(name)
                .map_err(|_| err(path, format!("wrong architecture: no tensor `{name}`")))?;
            if t.dtype() != Dtype::F32 || t.shape() != spec.shape.as_slice() {
                return Err(err(
                    path,
                    format!(
                        "wrong architecture: tensor `{name}` is {:?} {:?}, expected F32 {:?}",
                        t.dtype(),
                        t.shape(),
                        spec.shape
                    ),
                ));
            }
            for (o, c) in out.iter_mut().zip(t.data().chunks_exact(4)) {
                *o = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
            }
            if out.iter().any(|v| !v.is_finite()) {
                return Err(err(
                    path,
                    format!("tensor `{name}` holds non-finite values"),
                ));
            }
            Ok(())
        };
        read(
            &spec.name,
            &mut net.params[spec.offset..spec.offset + spec.len],
        )?;
        expected += 1;
        for (p, extra) in prefixes.iter().zip(extras.iter_mut()) {
            read(
                &format!("{p}/{}", spec.name),
                &mut extra[spec.offset..spec.offset + spec.len],
            )?;
            expected += 1;
        }
    }
    if tensors.len() != expected {
        let known: Vec<String> = net.tensors.iter().map(|t| t.name.clone()).collect();
        let unknown: Vec<String> = tensors
            .names()
            .into_iter()
            .filter(|n| {
                !known.iter().any(|k| k == *n)
                    && !prefixes.iter().any(|p| n.starts_with(&format!("{p}/")))
            })
            .map(|n| n.to_string())
            .collect();
        if !unknown.is_empty() {
            return Err(err(
                path,
                format!("wrong architecture: unexpected tensors {unknown:?}"),
            ));
        }
    }
    Ok((Model { net, info }, extras))
}

/// The extra tensors of a training checkpoint: Adam's first and second moments.
pub const CHECKPOINT_EXTRAS: [&str; 2] = ["adam_m", "adam_v"];

/// Parses a model file or a training checkpoint, whose Adam moments are checked and
/// dropped, so that a run's checkpoint can be evaluated or fine-tuned from while it trains
/// (as DeepLagrangianFluids evaluates its checkpoints).
pub fn decode_weights(bytes: &[u8], path: &Path) -> Result<Model, ModelError> {
    let checkpoint = SafeTensors::deserialize(bytes).is_ok_and(|t| {
        t.names()
            .iter()
            .any(|n| n.starts_with(&format!("{}/", CHECKPOINT_EXTRAS[0])))
    });
    let prefixes: &[&str] = if checkpoint { &CHECKPOINT_EXTRAS } else { &[] };
    decode(bytes, path, prefixes).map(|(m, _)| m)
}

/// Loads a model file or a training checkpoint ([`decode_weights`]), or the shipped model
/// for `default`.
pub fn load(spec: &str) -> Result<Model, ModelError> {
    if spec == "default" {
        return decode(DEFAULT_MODEL, Path::new("<built-in default model>"), &[]).map(|(m, _)| m);
    }
    let path = Path::new(spec);
    let bytes = std::fs::read(path).map_err(|e| err(path, e.to_string()))?;
    decode_weights(&bytes, path)
}
