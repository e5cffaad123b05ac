//! DeepLagrangianFluids' msgpack-numpy scenes, zstd-compressed.
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    let _ = rivulet_cconv::data::decode_dlf(data, Path::new("fuzz.msgpack.zst"));
});
