//! PLY (ASCII, binary little and big endian).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_particles::formats::ply::decode(data, Path::new("fuzz.ply"));
});
