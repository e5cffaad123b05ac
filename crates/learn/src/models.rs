//! Models by name: `default`, `default-cconv`, `default-energy` or a model file, loaded as
//! the predictor its metadata declares. A `method = "energy"` file is the CConv network
//! followed by the constraint solve of Algorithm 2 ([`Constrained`]), with the
//! [`SolverConfig`] its `solver` entry holds: the file is the single source of every solver
//! knob of an energy model (fields it leaves out take `SolverConfig`'s defaults, except
//! `density_kernel` and `c_threshold_per_particle`: model files written before they existed
//! were made with poly6 and with the absolute threshold alone, so an entry without them
//! reads that way).

use std::path::{Path, PathBuf};

use rivulet_cconv::model::{self, Model, ModelInfo, CCONV_METHOD};
use rivulet_cconv::{Architecture, CConvNet};
use rivulet_energy::SolverConfig;

use crate::{file_error, Boundary, Constrained, LearnError, Predictor, Step};

/// The shipped CConv model (`rivulet_cconv::model::DEFAULT_MODEL`).
pub const DEFAULT_CCONV: &str = "default-cconv";
/// The shipped energy model ([`ENERGY_DEFAULT_MODEL`]).
pub const DEFAULT_ENERGY: &str = "default-energy";
/// `default`: the shipped model that won Table 3 (`rivulet compare`) on the 8 validation
/// scenes of `data/default`; docs/learned-solvers.md gives the table and the reason.
pub const DEFAULT_WINNER: &str = DEFAULT_ENERGY;

/// The `method` of an energy model file.
pub const ENERGY_METHOD: &str = "energy";

/// The shipped energy model: a CConv network trained end to end through the constraint
/// solve of its `solver` configuration (`method = "energy"`): `models/energy_long.safetensors`,
/// the shipped CConv network fine-tuned 200 iterations through the solve by
/// `models/energy_long.toml`.
pub static ENERGY_DEFAULT_MODEL: &[u8] = include_bytes!("../../../models/energy_long.safetensors");

/// The learned predictor a model file declares.
pub enum LearnedPredictor {
    /// `method = "cconv"`: the network's prediction as is.
    CConv(CConvNet),
    /// `method = "energy"`: the network, then the constraint solve of its configuration.
    Energy(Constrained<CConvNet>),
}

/// A loaded model: its name, metadata and predictor.
pub struct LoadedModel {
    /// What it was loaded by: a shipped model's name, or the file path.
    pub spec: String,
    pub info: ModelInfo,
    pub predictor: LearnedPredictor,
}

impl LoadedModel {
    /// The CConv network (of an energy model, the one whose prediction the solve holds to
    /// the constraints).
    pub fn net(&self) -> &CConvNet {
        match &self.predictor {
            LearnedPredictor::CConv(n) => n,
            LearnedPredictor::Energy(c) => &c.inner,
        }
    }

    /// The solver configuration of an energy model.
    pub fn solver(&self) -> Option<&SolverConfig> {
        match &self.predictor {
            LearnedPredictor::CConv(_) => None,
            LearnedPredictor::Energy(c) => Some(&c.config),
        }
    }
}

impl Predictor for LearnedPredictor {
    fn name(&self) -> String {
        match self {
            LearnedPredictor::CConv(n) => n.name(),
            LearnedPredictor::Energy(c) => c.name(),
        }
    }
    fn architecture(&self) -> &Architecture {
        match self {
            LearnedPredictor::CConv(n) => n.architecture(),
            LearnedPredictor::Energy(c) => c.architecture(),
        }
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        match self {
            LearnedPredictor::CConv(n) => Predictor::step(n, x, v, nu, b),
            LearnedPredictor::Energy(c) => c.step(x, v, nu, b),
        }
    }
}

impl Predictor for LoadedModel {
    fn name(&self) -> String {
        self.predictor.name()
    }
    fn architecture(&self) -> &Architecture {
        self.predictor.architecture()
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        self.predictor.step(x, v, nu, b)
    }
}

/// The file name a shipped model's errors carry.
fn builtin_path(name: &str) -> PathBuf {
    PathBuf::from(format!("<built-in model {name}>"))
}

/// Loads `default` (= [`DEFAULT_WINNER`]), `default-cconv`, `default-energy`, a model
/// file or a training checkpoint, as the predictor its `method` declares.
pub fn load(spec: &str) -> Result<LoadedModel, LearnError> {
    let name = if spec == "default" {
        DEFAULT_WINNER
    } else {
        spec
    };
    let (bytes, path) = match name {
        DEFAULT_CCONV => (model::DEFAULT_MODEL.to_vec(), builtin_path(name)),
        DEFAULT_ENERGY => (ENERGY_DEFAULT_MODEL.to_vec(), builtin_path(name)),
        _ => {
            let path = PathBuf::from(spec);
            let bytes = std::fs::read(&path).map_err(|e| file_error(&path, e.to_string()))?;
            (bytes, path)
        }
    };
    // A training checkpoint loads as its weights (its Adam moments are dropped).
    let m = model::decode_weights(&bytes, &path)?;
    from_model(m, spec, &path)
}

/// The predictor of a decoded model file (`path` names it in errors).
pub fn from_model(m: Model, spec: &str, path: &Path) -> Result<LoadedModel, LearnError> {
    let Model { net, info } = m;
    let predictor = match solver_config(&info, path)? {
        None => LearnedPredictor::CConv(net),
        Some(config) => LearnedPredictor::Energy(
            Constrained::new(net, config).map_err(|e| file_error(path, e.to_string()))?,
        ),
    };
    Ok(LoadedModel {
        spec: spec.to_string(),
        info,
        predictor,
    })
}

/// The solver fields added after energy model files were first written, each with the value
/// a file without it was made with (not today's default): poly6, the only kernel before the
/// cubic spline; 0, the absolute c_threshold alone, the only stopping rule before the
/// per-particle bound. (The skin is not here: it changes rounding only.)
fn legacy_solver_fields() -> [(&'static str, serde_json::Value); 2] {
    [
        ("density_kernel", "poly6".into()),
        ("c_threshold_per_particle", 0.0.into()),
    ]
}

/// The checked solver configuration of an energy model (`None` for a CConv model).
pub fn solver_config(info: &ModelInfo, path: &Path) -> Result<Option<SolverConfig>, LearnError> {
    match info.method.as_str() {
        CCONV_METHOD => {
            if info.solver.is_some() {
                return Err(file_error(
                    path,
                    "a `solver` configuration in a model whose method is \"cconv\" (set method = \"energy\", or remove it)",
                ));
            }
            Ok(None)
        }
        ENERGY_METHOD => {
            let mut value = info.solver.clone().ok_or_else(|| {
                file_error(
                    path,
                    "method \"energy\" but no `solver` configuration in the model's metadata",
                )
            })?;
            if let Some(entry) = value.as_object_mut() {
                for (field, made_with) in legacy_solver_fields() {
                    entry.entry(field).or_insert(made_with);
                }
            }
            let config: SolverConfig = serde_json::from_value(value)
                .map_err(|e| file_error(path, format!("solver config: {e}")))?;
            // The error names the field, its value and its range.
            config
                .validate()
                .map_err(|e| file_error(path, e.to_string()))?;
            Ok(Some(config))
        }
        other => Err(file_error(
            path,
            format!(
                "unknown method \"{other}\" (expected \"{CCONV_METHOD}\" or \"{ENERGY_METHOD}\")"
            ),
        )),
    }
}

/// The metadata of the energy model made of a CConv model's network (`base`) and the
/// solver configuration `config`: `base` with `method = "energy"` and `solver` set.
pub fn energy_model_info(base: &ModelInfo, config: &SolverConfig) -> Result<ModelInfo, LearnError> {
    config.validate()?;
    // Through the text, so that f32 fields keep their shortest form (0.025, not the f64
    // widening 0.02500000037252903); either reads back as the same f32.
    let solver = serde_json::to_string(config)
        .and_then(|t| serde_json::from_str(&t))
        .map_err(|e| LearnError::Invalid(format!("cannot encode the solver configuration: {e}")))?;
    Ok(ModelInfo {
        method: ENERGY_METHOD.into(),
        solver: Some(solver),
        ..base.clone()
    })
}

/// The solver configuration of the shipped energy model: `SolverConfig`'s defaults (the
/// Jacobi step of eq. 9 on the cubic-spline density, h = 4r, c_threshold 1e-4 with
/// c_threshold_per_particle 1e-6, N_max 50, ε 1e-6, unit weights), the setting that
/// measured best on `data/default`'s validation scenes and `bench/unseen/`
/// (docs/learned-solvers.md, "Table 3": poly6, the global step, c_threshold 1e-3, N_max 10
/// and h = 3r lost; 1e-3 lets particles a few mm deep into the solids stay there; the
/// per-particle bound halves the iterations on the larger held-out scenes at the same
/// errors).
pub fn energy_default_solver() -> SolverConfig {
    SolverConfig::default()
}

/// The `notes` key that marks an energy model whose network was not trained with the solve
/// in the loop.
pub const UNTRAINED_NOTE: &str = "end_to_end";

/// An untrained energy model as the example `energy_default` writes it: the shipped CConv
/// model's network and metadata, `method = "energy"`, the solver configuration
/// [`energy_default_solver`], and a note that it is not trained end to end (the shipped
/// `default-energy` was this until a model trained end to end replaced it).
pub fn untrained_energy_default() -> Result<Vec<u8>, LearnError> {
    untrained_energy_model(&energy_default_solver())
}

/// An energy model of the shipped CConv network with the solver configuration `config`,
/// marked as not trained end to end (for ablations of the solver's knobs).
pub fn untrained_energy_model(config: &SolverConfig) -> Result<Vec<u8>, LearnError> {
    let path = builtin_path(DEFAULT_CCONV);
    let (base, _) = model::decode(model::DEFAULT_MODEL, &path, &[])?;
    let mut info = energy_model_info(&base.info, config)?;
    info.notes.insert(
        UNTRAINED_NOTE.into(),
        "NOT trained end to end: the shipped CConv network (models/cconv_next.safetensors) \
         followed by the constraint solve, with no training through it; a model trained with \
         the solve in the loop will replace this file (same format)"
            .into(),
    );
    model::encode(&base.net, &info, &[]).map_err(|m| file_error(&path, m))
}
