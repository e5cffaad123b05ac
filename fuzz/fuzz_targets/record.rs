//! rivulet's dataset records (safetensors).
#![no_main]
use libfuzzer_sys::fuzz_target;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_dataset::SceneRecord::from_bytes(data);
});
