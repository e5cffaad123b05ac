//! Files written by other tools read with our readers: VTK 9 and plyfile (see
//! tests/data/generate.py) and splashsurf_lib 0.14 (`splashsurf_positions.bgeo`, written
//! by `particles_to_bgeo` with compression for points (i, 1, -2), i = 0..7).

use std::path::PathBuf;

use rivulet_particles::read_particles;

fn data(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data")
        .join(name)
}

/// The fixture particles in file order (ids 2 0 3 1).
const POS: [[f32; 3]; 4] = [
    [0.5, 1.0, -2.0],
    [3.0, 0.25, 1.5],
    [-1.0, -1.0, 4.0],
    [2.0, 2.0, 2.0],
];
const VEL: [[f32; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.0, 2.0, 0.0],
    [0.0, 0.0, 3.0],
    [4.0, 5.0, 6.0],
];
const RHO: [f32; 4] = [1000.0, 1001.5, 999.25, 1002.0];
/// File order sorted by id.
const BY_ID: [usize; 4] = [1, 3, 0, 2];

#[test]
fn vtk_legacy_files_written_by_vtk9_are_sorted_by_id() {
    // 5.1 binary (OFFSETS/CONNECTIVITY cells, FIELD arrays with `id 1 4 unsigned_int`),
    // 4.2 binary and 5.1 ASCII.
    for name in ["vtk9_binary.vtk", "vtk42_binary.vtk", "vtk9_ascii.vtk"] {
        let set = read_particles(&data(name)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(set.positions, BY_ID.map(|i| POS[i]).to_vec(), "{name}");
        assert_eq!(
            set.velocities.unwrap(),
            BY_ID.map(|i| VEL[i]).to_vec(),
            "{name}"
        );
        assert_eq!(
            set.density.unwrap(),
            BY_ID.map(|i| RHO[i]).to_vec(),
            "{name}"
        );
        assert_eq!(set.viscosity, None);
    }
}

#[test]
fn vtu_files_written_by_vtk9() {
    // Appended raw with UInt64 and UInt32 headers, and ascii (which carries a compressor
    // attribute that only applies to binary data).
    for name in [
        "vtk9_appended_raw.vtu",
        "vtk9_appended_raw32.vtu",
        "vtk9_ascii.vtu",
    ] {
        let set = read_particles(&data(name)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(set.positions, POS.to_vec(), "{name}");
        assert_eq!(set.velocities.unwrap(), VEL.to_vec(), "{name}");
        assert_eq!(set.density.unwrap(), RHO.to_vec(), "{name}");
    }
}

#[test]
fn compressed_base64_vtu_is_refused_clearly() {
    let p = data("vtk9_default.vtu");
    let m = read_particles(&p).unwrap_err().to_string();
    assert!(
        m.contains("vtk9_default.vtu") && m.contains("base64"),
        "{m}"
    );
}

#[test]
fn ply_files_written_by_plyfile() {
    // ASCII and big-endian binary, a face element before the vertices, extra double and
    // uchar vertex properties, double density.
    for name in ["plyfile_ascii.ply", "plyfile_be.ply"] {
        let set = read_particles(&data(name)).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(set.positions, POS.to_vec(), "{name}");
        assert_eq!(set.velocities.unwrap(), VEL.to_vec(), "{name}");
        assert_eq!(set.density.unwrap(), RHO.to_vec(), "{name}");
        assert_eq!(set.viscosity.unwrap(), vec![1e-6f32; 4], "{name}");
    }
}

#[test]
fn bgeo_written_by_splashsurf() {
    let set = read_particles(&data("splashsurf_positions.bgeo")).unwrap_or_else(|e| panic!("{e}"));
    let expected: Vec<[f32; 3]> = (0..7).map(|i| [i as f32, 1.0, -2.0]).collect();
    assert_eq!(set.positions, expected);
    assert_eq!(set.velocities, None);
    assert_eq!(set.density, None);
}
