//! Wavefront OBJ meshes (obstacles, containers, fluid shapes).
#![no_main]
use libfuzzer_sys::fuzz_target;
use std::path::Path;

fuzz_target!(|data: &[u8]| {
    if let Ok(mesh) = rivulet_geometry::TriMesh::parse_obj(data, Path::new("fuzz.obj")) {
        // What the scene builder does next with a mesh: area, bounds, closedness, volume.
        let _ = (mesh.area(), mesh.aabb(), mesh.check_closed("fuzz"), mesh.signed_volume());
    }
});
