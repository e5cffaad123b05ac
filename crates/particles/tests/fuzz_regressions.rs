//! Inputs the fuzzers (`fuzz/`) found, kept as regression tests that plain `cargo test`
//! runs: each must give an answer (a set or an error), never hang, panic or abort.

use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::time::Duration;

use rivulet_particles::formats::{bgeo, ply, vtk_legacy, vtu};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/fuzz")
        .join(name)
}

/// Runs `decode` on the file in a thread; a hang fails the test instead of stalling CI.
fn answers(name: &str) -> Result<usize, String> {
    let bytes = std::fs::read(data(name)).unwrap();
    let path = data(name);
    let (tx, rx) = mpsc::channel();
    std::thread::spawn(move || {
        let ext = name_ext(&path);
        let r = match ext.as_str() {
            "ply" => ply::decode(&bytes, &path),
            "bgeo" => bgeo::decode(bytes, &path),
            "vtk" => vtk_legacy::decode(&bytes, &path),
            "vtu" => vtu::decode(&bytes, &path),
            e => panic!("no reader for .{e}"),
        };
        let _ = tx.send(r.map(|s| s.len()).map_err(|e| e.to_string()));
    });
    rx.recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("{name}: no answer within 60 s (a hang)"))
}

fn name_ext(p: &Path) -> String {
    p.extension().unwrap().to_string_lossy().into_owned()
}

#[test]
fn a_ply_element_without_properties_claiming_4e10_rows_is_skipped_at_once() {
    // An element named "verte`x" with 42,222,222,222 rows and no properties: the reader
    // looped over every empty row.
    let e = answers("ply_empty_rows_hang.ply").unwrap_err();
    assert!(e.contains("ply_empty_rows_hang.ply"), "{e}");
}
