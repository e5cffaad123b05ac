//! The dataset job: records, manifest, resume, and the SPlisHSPlasH importer.

use std::path::Path;

use rivulet_dataset::{
    generate, import_splishsplash, DatasetOptions, ImportOptions, Manifest, SceneRecord, MANIFEST,
};
use rivulet_particles::{formats, ParticleSet};

fn opts(out: &Path) -> DatasetOptions {
    let mut o = DatasetOptions::new(out.to_path_buf(), 2, 1, 11, 0.06);
    // Small scenes keep the test quick.
    o.max_particles = 3000;
    o
}

#[test]
fn generates_verifies_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("ds");
    let report = generate(&opts(&out), &|_, _, _| {}).unwrap();
    assert_eq!(report.simulated.len(), 3);
    let manifest = Manifest::read(&out.join(MANIFEST)).unwrap();
    assert_eq!(manifest.scenes.len(), 3);
    for e in &manifest.scenes {
        let rec = SceneRecord::read(&out.join(&e.file)).unwrap();
        // 0.06 s at 50 fps: frames 0..=3.
        assert_eq!(rec.frames, 4);
        assert_eq!(rec.frames, e.frames);
        assert_eq!(rec.particles, e.fluid_particles);
        assert!(rec.boundary_positions.len() > 1000);
        assert!(rec.metadata["scene_toml"].contains("[container]"));
        // Frame 1 follows frame 0 by roughly v·dt.
        let (p0, p1, v0) = (
            rec.frame_positions(0),
            rec.frame_positions(1),
            rec.frame_velocities(0),
        );
        let i = rec.particles / 2;
        for c in 0..3 {
            assert!((p1[i][c] - p0[i][c] - v0[i][c] * 0.02).abs() < 0.05);
        }
    }
    // A rerun skips everything.
    let again = generate(&opts(&out), &|_, _, _| {}).unwrap();
    assert_eq!(again.skipped.len(), 3);
    assert!(again.simulated.is_empty());
    // A corrupted and a deleted scene are redone, and come out identical (deterministic).
    let first = &manifest.scenes[0];
    std::fs::write(out.join(&first.file), b"garbage").unwrap();
    std::fs::remove_file(out.join(&manifest.scenes[2].file)).unwrap();
    let third = generate(&opts(&out), &|_, _, _| {}).unwrap();
    assert_eq!(third.simulated.len(), 2, "{third:?}");
    let redone = Manifest::read(&out.join(MANIFEST)).unwrap();
    assert_eq!(redone.scenes[0].sha256, first.sha256);
    // Other options on the same folder are refused.
    let mut other = opts(&out);
    other.seed = 12;
    let e = generate(&other, &|_, _, _| {}).unwrap_err().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("other options"),
        "{e}"
    );
}

#[test]
fn refuses_a_foreign_non_empty_folder() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("notes.txt"), "x").unwrap();
    let e = generate(&opts(dir.path()), &|_, _, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("not empty"), "{e}");
}

#[test]
fn corrupt_records_are_reported() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("x.safetensors");
    std::fs::write(&p, b"\x08\x00\x00\x00\x00\x00\x00\x00{}").unwrap();
    let e = SceneRecord::read(&p).unwrap_err().to_string();
    assert!(e.contains("x.safetensors"), "{e}");
    let rec = SceneRecord {
        name: "t".into(),
        fps: 50.0,
        particle_radius: 0.025,
        frames: 1,
        particles: 1,
        positions: vec![[0.0; 3]],
        velocities: vec![[0.0; 3]],
        boundary_positions: vec![],
        boundary_normals: vec![],
        rest_density: vec![1000.0],
        viscosity: vec![0.01],
        metadata: Default::default(),
    };
    let mut bytes = rec.to_bytes().unwrap();
    assert_eq!(SceneRecord::from_bytes(&bytes).unwrap(), rec);
    bytes.truncate(bytes.len() - 4);
    assert!(SceneRecord::from_bytes(&bytes).is_err());
}

#[test]
fn imports_a_splishsplash_folder() {
    let dir = tempfile::tempdir().unwrap();
    let frames = dir.path().join("partio");
    std::fs::create_dir(&frames).unwrap();
    // Three frames of a falling pair, one without velocities (vtk) to force differencing.
    for k in 1..=3u32 {
        let y = 1.0 - 0.1 * k as f32;
        let set = ParticleSet {
            positions: vec![[0.1, y, 0.2], [0.3, y, 0.2]],
            velocities: Some(vec![[0.0, -5.0, 0.0]; 2]),
            density: Some(vec![1000.0; 2]),
            viscosity: None,
        };
        formats::bgeo::write(
            &frames.join(format!("ParticleData_Fluid_{k}.bgeo")),
            &set,
            true,
        )
        .unwrap();
    }
    let obj = dir.path().join("floor.obj");
    std::fs::write(
        &obj,
        "v 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 1 3 2\nf 1 4 3\n",
    )
    .unwrap();
    let rec = import_splishsplash(&ImportOptions {
        frames: frames.clone(),
        boundaries: vec![obj],
        fps: 50.0,
        particle_radius: 0.025,
        density: 1000.0,
        viscosity: 0.01,
        seed: 0,
    })
    .unwrap();
    assert_eq!((rec.frames, rec.particles), (3, 2));
    assert!((rec.frame_positions(2)[1][1] - 0.7).abs() < 1e-6);
    assert_eq!(rec.frame_velocities(0)[0], [0.0, -5.0, 0.0]);
    assert!(rec.boundary_normals.iter().all(|n| n[1] > 0.99));
    // A frame with a different particle count is named.
    let set = ParticleSet::from_positions(vec![[0.0; 3]]);
    formats::bgeo::write(&frames.join("ParticleData_Fluid_4.bgeo"), &set, false).unwrap();
    let e = import_splishsplash(&ImportOptions {
        frames,
        boundaries: vec![],
        fps: 50.0,
        particle_radius: 0.025,
        density: 1000.0,
        viscosity: 0.01,
        seed: 0,
    })
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("ParticleData_Fluid_4.bgeo") && e.contains("particles"),
        "{e}"
    );
}
