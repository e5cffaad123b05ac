//! rivulet's model files and checkpoints (safetensors with Adam moments).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_cconv::model::decode(data, Path::new("fuzz.safetensors"), &["adam_m", "adam_v"]);
});
