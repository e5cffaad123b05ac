//! The constraint solver's configuration for `--constrain` and `--constraint-config`.

use std::path::Path;

use rivulet_energy::{Method, SolverConfig};

use crate::{file_error, LearnError};

/// rivulet-energy's default [`SolverConfig`], or the one in the TOML file `path` (fields
/// not given keep their defaults); `method`, when given, replaces the file's.
pub fn constraint_config(
    path: Option<&Path>,
    method: Option<Method>,
) -> Result<SolverConfig, LearnError> {
    let mut config = match path {
        None => SolverConfig::default(),
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .map_err(|e| file_error(path, format!("cannot read: {e}")))?;
            toml::from_str::<SolverConfig>(&text)
                .map_err(|e| file_error(path, format!("not a constraint configuration: {e}")))?
        }
    };
    if let Some(m) = method {
        config.method = m;
    }
    config.validate().map_err(|e| match path {
        Some(p) => file_error(p, e.to_string()),
        None => e.into(),
    })?;
    Ok(config)
}
