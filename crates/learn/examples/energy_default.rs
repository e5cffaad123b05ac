//! Writes `models/energy_default.safetensors`, the shipped energy model (`--model
//! default-energy`): the shipped CConv network followed by the constraint solve with the
//! configuration of `rivulet_learn::models::energy_default_solver`, not trained end to end.
//! With a constraint configuration (TOML, `SolverConfig` fields, the rest default), it
//! writes the same model with that configuration instead, for ablations of the knobs.
//!
//! `cargo run --release -p rivulet-learn --example energy_default [-- OUT.safetensors [SOLVE.toml]]`

use std::path::{Path, PathBuf};

use rivulet_learn::{constraint_config, models, LearnError};

fn bytes(config: Option<&Path>) -> Result<Vec<u8>, LearnError> {
    match config {
        None => models::untrained_energy_default(),
        Some(p) => models::untrained_energy_model(&constraint_config(Some(p), None)?),
    }
}

fn main() {
    let mut args = std::env::args().skip(1);
    let out = args.next().map_or_else(
        || PathBuf::from("models/energy_default.safetensors"),
        PathBuf::from,
    );
    let config = args.next().map(PathBuf::from);
    let bytes = match bytes(config.as_deref()) {
        Ok(b) => b,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    if let Err(e) = rivulet_particles::atomic_write(&out, |w| w.write_all(&bytes)) {
        eprintln!("error: {}: cannot write: {e}", out.display());
        std::process::exit(1);
    }
    eprintln!("wrote {} ({} bytes)", out.display(), bytes.len());
}
