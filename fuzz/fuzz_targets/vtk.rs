//! SPlisHSPlasH's legacy VTK particles (ASCII and binary).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_particles::formats::vtk_legacy::decode(data, Path::new("fuzz.vtk"));
});
