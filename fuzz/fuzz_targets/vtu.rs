//! VTK XML UnstructuredGrid (.vtu).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_particles::formats::vtu::decode(data, Path::new("fuzz.vtu"));
});
