//! Writes `models/energy_default.safetensors`, the shipped energy model (`--model
//! default-energy`): the shipped CConv network followed by the constraint solve with the
//! configuration of `rivulet_learn::models::energy_default_solver`, not trained end to end.
//!
//! `cargo run --release -p rivulet-learn --example energy_default [-- OUT.safetensors]`

use std::path::PathBuf;

fn main() {
    let out = std::env::args().nth(1).map_or_else(
        || PathBuf::from("models/energy_default.safetensors"),
        PathBuf::from,
    );
    let bytes = match rivulet_learn::models::untrained_energy_default() {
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
