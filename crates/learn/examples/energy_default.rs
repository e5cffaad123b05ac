//! Writes an untrained energy model: the shipped CConv network (`--model default-cconv`)
//! followed by the constraint solve with `rivulet_learn::models::energy_default_solver` (or
//! the configuration of SOLVE.toml, `SolverConfig` fields, the rest default), not trained
//! end to end, for ablations of the solver's knobs. The shipped `default-energy` is trained
//! end to end (models/energy_long.toml), so OUT is required.
//!
//! `cargo run --release -p rivulet-learn --example energy_default -- OUT.safetensors [SOLVE.toml]`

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
    let Some(out) = args.next().map(PathBuf::from) else {
        eprintln!("usage: energy_default OUT.safetensors [SOLVE.toml]");
        std::process::exit(2);
    };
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
