//! Colour frames and 16-bit depth frames (PNG, JPEG).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_vision::images::decode_rgb(data, Path::new("fuzz.png"));
    let _ = rivulet_vision::images::decode_depth(data, Path::new("fuzz.png"));
});
