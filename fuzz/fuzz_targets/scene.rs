//! Scene TOML, taken through to the built particles (under a small particle limit, so the
//! fuzzer measures the parser and the builder, not the sampler's legitimate work).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let Ok(text) = std::str::from_utf8(data) else {
        return;
    };
    // Mesh paths resolve against a folder that does not exist: missing files are errors.
    if let Ok(mut scene) = rivulet_scene::Scene::from_toml(text, Path::new("/nonexistent/fuzz.toml")) {
        scene.particle_limit = Some(20_000);
        let _ = scene.build();
    }
});
