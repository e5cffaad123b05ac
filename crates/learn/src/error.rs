//! Errors of training-free learned prediction: evaluation, rollout and `predict`.

use std::path::PathBuf;

/// Why a rollout, an evaluation or a prediction was refused or stopped.
#[derive(Debug, thiserror::Error)]
pub enum LearnError {
    #[error(transparent)]
    Model(#[from] rivulet_cconv::model::ModelError),
    #[error(transparent)]
    Data(#[from] rivulet_cconv::data::DataError),
    #[error(transparent)]
    Scene(#[from] rivulet_scene::SceneError),
    #[error(transparent)]
    Format(#[from] rivulet_particles::FormatError),
    /// The constraint solve refused its input (e.g. non-finite positions from the network).
    #[error("constraint solve: {0}")]
    Energy(#[from] rivulet_energy::EnergyError),
    #[error("{path}: {message}")]
    File { path: PathBuf, message: String },
    /// A state or scene whose particle radius is not the model's.
    #[error("{what}: particle radius {found} m, but the model was trained for {expected} m")]
    Radius {
        what: String,
        found: f32,
        expected: f32,
    },
    /// Initial particles that lie in a solid or outside the container.
    #[error("{what}: {outside} of {total} particles lie outside the scene's container or inside an obstacle")]
    Outside {
        what: String,
        outside: usize,
        total: usize,
    },
    /// A prediction stopped early; the frames before it were written.
    #[error("{status}; the frames before it are in {}", out.display())]
    Stopped { status: String, out: PathBuf },
    #[error("{0}")]
    Invalid(String),
}

pub(crate) fn file_error(path: &std::path::Path, message: impl Into<String>) -> LearnError {
    LearnError::File {
        path: path.to_path_buf(),
        message: message.into(),
    }
}
