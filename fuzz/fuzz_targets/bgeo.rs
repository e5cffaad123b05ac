//! Houdini BGEO v5, raw or gzipped.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_particles::formats::bgeo::decode(data.to_vec(), Path::new("fuzz.bgeo"));
});
