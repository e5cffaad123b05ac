//! The dataset job: records, manifest, resume, and the SPlisHSPlasH importer.

use std::path::Path;

use std::path::PathBuf;

use rivulet_dataset::{
    dataset_stats, generate, import_splishsplash, merge, DatasetOptions, ImportOptions, Manifest,
    SceneRecord, Shard, MANIFEST,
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
    // Too small a particle budget is refused.
    let mut tiny_budget = opts(&dir.path().join("budget"));
    tiny_budget.max_particles = 10;
    let e = generate(&tiny_budget, &|_, _, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("--max-particles must be at least 1000"), "{e}");
    // Other options on the same folder are refused.
    let mut other = opts(&out);
    other.seed = 12;
    let e = generate(&other, &|_, _, _| {}).unwrap_err().to_string();
    assert!(
        e.contains("manifest.json") && e.contains("other options"),
        "{e}"
    );
}

/// Five tiny scenes, one with at most 3 obstacles.
fn tiny(out: &Path, shard: Option<Shard>) -> DatasetOptions {
    let mut o = DatasetOptions::new(out.to_path_buf(), 3, 2, 5, 0.04);
    o.max_particles = 1500;
    o.shard = shard;
    o
}

fn without_wall_times(mut m: Manifest) -> Manifest {
    for e in &mut m.scenes {
        e.wall_s = 0.0;
    }
    m
}

#[test]
fn shards_merge_into_the_unsharded_dataset_byte_for_byte() {
    let dir = tempfile::tempdir().unwrap();
    let whole = dir.path().join("whole");
    generate(&tiny(&whole, None), &|_, _, _| {}).unwrap();
    let shards: Vec<PathBuf> = (0..2)
        .map(|k| dir.path().join(format!("shard_{k}")))
        .collect();
    for (k, out) in shards.iter().enumerate() {
        let shard = Shard { index: k, count: 2 };
        // One thread per shard (a cluster node's share) against the unsharded run's pool.
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let report = pool
            .install(|| generate(&tiny(out, Some(shard)), &|_, _, _| {}))
            .unwrap();
        assert_eq!(report.simulated.len(), [3, 2][k]);
    }
    // Shard 0 holds global scenes 0, 2 and 4 (train 0, train 2, val 1), and the whole job.
    let m0 = Manifest::read(&shards[0].join(MANIFEST)).unwrap();
    assert_eq!(m0.shard, Some(Shard { index: 0, count: 2 }));
    assert_eq!((m0.train, m0.val, m0.seed), (3, 2, 5));
    let files: Vec<&str> = m0.scenes.iter().map(|e| e.file.as_str()).collect();
    assert_eq!(
        files,
        [
            "train/scene_0000.safetensors",
            "train/scene_0002.safetensors",
            "val/scene_0001.safetensors"
        ]
    );

    let merged = dir.path().join("merged");
    let report = merge(&merged, &shards).unwrap();
    assert_eq!(report.scenes, 5);
    let want = Manifest::read(&whole.join(MANIFEST)).unwrap();
    for e in &want.scenes {
        let a = std::fs::read(whole.join(&e.file)).unwrap();
        let b = std::fs::read(merged.join(&e.file)).unwrap();
        assert!(a == b, "{} differs", e.file);
    }
    for split in ["train", "val"] {
        let count = |d: &Path| std::fs::read_dir(d.join(split)).unwrap().count();
        assert_eq!(count(&merged), count(&whole));
    }
    let got = Manifest::read(&merged.join(MANIFEST)).unwrap();
    assert_eq!(without_wall_times(got), without_wall_times(want.clone()));
    // The merged dataset's statistics are those of the records.
    let rows = dataset_stats(&merged).unwrap();
    assert_eq!(rows.len(), 5);
    for (r, e) in rows.iter().zip(&want.scenes) {
        let (a, b) = (&r.stats, e.stats.as_ref().unwrap());
        assert_eq!(
            (a.container, a.obstacles, a.particles, a.fast_particles),
            (b.container, b.obstacles, b.particles, b.fast_particles)
        );
        // serde_json reads floats back to within an ulp.
        for (x, y) in [
            (a.v0, b.v0),
            (a.height, b.height),
            (a.speed_limit, b.speed_limit),
            (a.max_speed, b.max_speed),
        ] {
            assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0), "{a:?} {b:?}");
        }
    }

    // A missing shard: the scenes it should hold are named.
    let e = merge(&dir.path().join("m1"), &shards[..1])
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("do not hold 2 of the job's 5 scenes")
            && e.contains("train/scene_0001.safetensors (shard 1/2)"),
        "{e}"
    );
    // The same shard twice.
    let twice = [shards[0].clone(), shards[0].clone()];
    let e = merge(&dir.path().join("m2"), &twice)
        .unwrap_err()
        .to_string();
    assert!(e.contains("shard 0/2 is also"), "{e}");
    // An unsharded dataset is not a shard.
    let e = merge(&dir.path().join("m3"), &[whole.clone(), shards[1].clone()])
        .unwrap_err()
        .to_string();
    assert!(e.contains("not a shard"), "{e}");
    // A shard of another job (another seed).
    let other = dir.path().join("other");
    std::fs::create_dir(&other).unwrap();
    let mut m1 = Manifest::read(&shards[1].join(MANIFEST)).unwrap();
    m1.seed = 6;
    m1.write(&other.join(MANIFEST)).unwrap();
    let e = merge(&dir.path().join("m4"), &[shards[0].clone(), other])
        .unwrap_err()
        .to_string();
    assert!(e.contains("another job") && e.contains("seed 6"), "{e}");
    // A non-empty output folder.
    let e = merge(&merged, &shards).unwrap_err().to_string();
    assert!(e.contains("not empty"), "{e}");
    // A changed file is named, and nothing is written.
    let changed = shards[1].join("train/scene_0001.safetensors");
    let mut bytes = std::fs::read(&changed).unwrap();
    let last = bytes.len() - 1;
    bytes[last] ^= 1;
    std::fs::write(&changed, bytes).unwrap();
    let out = dir.path().join("m5");
    let e = merge(&out, &shards).unwrap_err().to_string();
    assert!(
        e.contains(&changed.display().to_string()) && e.contains("changed since"),
        "{e}"
    );
    assert!(!out.exists());
    // A shard resumes: only the changed scene is simulated again.
    let again = generate(
        &tiny(&shards[1], Some(Shard { index: 1, count: 2 })),
        &|_, _, _| {},
    )
    .unwrap();
    assert_eq!(again.simulated, ["train/scene_0001.safetensors"]);
    // Another shard spec on the same folder is refused.
    let e = generate(
        &tiny(&shards[1], Some(Shard { index: 0, count: 2 })),
        &|_, _, _| {},
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("other options") && e.contains("shard 1/2"),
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

/// A small scene file of its own (not a random scene): a falling block in a box.
const BLOCK_SCENE: &str = r#"
name = "given_block"
duration = 3.0
fps = 50

[solver]
particle_radius = 0.05

[container]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [1.0, 1.0, 1.0]

[[fluid]]
shape = "box"
size = [0.4, 0.4, 0.4]
position = [0.5, 0.5, 0.5]
"#;

#[test]
fn simulates_given_scene_files_into_val_and_resumes() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("block.toml");
    std::fs::write(&scene, BLOCK_SCENE).unwrap();
    let out = dir.path().join("ds");
    let mut o = DatasetOptions::new(out.clone(), 0, 1, 0, 0.06);
    o.scene_files = vec![scene.clone()];
    let report = generate(&o, &|_, _, _| {}).unwrap();
    assert_eq!(report.simulated, vec!["val/scene_0000.safetensors"]);
    let manifest = Manifest::read(&out.join(MANIFEST)).unwrap();
    assert_eq!(manifest.scene_generator, "scene files");
    assert_eq!(manifest.scene_files.len(), 1);
    assert_eq!(manifest.scenes[0].name, "given_block");
    // --seconds 0.06 at 50 fps replaces the file's 3 s.
    let record = SceneRecord::read(&out.join("val/scene_0000.safetensors")).unwrap();
    assert_eq!(record.name, "given_block");
    assert_eq!(record.frames, manifest.scenes[0].frames);
    assert!(record.frames <= 5, "{} frames", record.frames);
    assert_eq!(generate(&o, &|_, _, _| {}).unwrap().skipped.len(), 1);

    // The same folder with an edited scene file is another job.
    std::fs::write(
        &scene,
        BLOCK_SCENE.replace("0.4, 0.4, 0.4", "0.3, 0.3, 0.3"),
    )
    .unwrap();
    let e = generate(&o, &|_, _, _| {}).unwrap_err().to_string();
    assert!(e.contains("other options"), "{e}");

    // Counts that disagree with the file list, and a broken file, fail before simulating.
    let mut wrong = DatasetOptions::new(dir.path().join("w"), 1, 1, 0, 0.06);
    wrong.scene_files = vec![scene.clone()];
    let e = generate(&wrong, &|_, _, _| {}).unwrap_err().to_string();
    assert!(e.contains("train must be 0"), "{e}");
    let broken = dir.path().join("broken.toml");
    std::fs::write(&broken, "name = 3").unwrap();
    let mut bad = DatasetOptions::new(dir.path().join("b"), 0, 1, 0, 0.06);
    bad.scene_files = vec![broken];
    let e = generate(&bad, &|_, _, _| {}).unwrap_err().to_string();
    assert!(e.contains("broken.toml"), "{e}");
    assert!(!dir.path().join("b").exists());
}

#[test]
fn solid_meshes_are_written_as_obj_in_world_coordinates() {
    let scene = rivulet_scene::Scene::from_toml(
        r#"
[container]
shape = "box"
min = [0, 0, 0]
max = [2, 1, 1]
[[obstacle]]
shape = "sphere"
radius = 0.2
position = [1.0, 0.3, 0.5]
[[obstacle]]
shape = "box"
size = [0.2, 0.2, 0.2]
position = [1.6, 0.1, 0.5]
"#,
        Path::new("solids.toml"),
    )
    .unwrap();
    let dir = tempfile::tempdir().unwrap();
    let written = rivulet_dataset::write_solid_meshes(&scene, dir.path()).unwrap();
    let names: Vec<String> = written
        .iter()
        .map(|p| p.file_name().unwrap().to_string_lossy().into_owned())
        .collect();
    assert_eq!(names, ["container.obj", "obstacle_0.obj", "obstacle_1.obj"]);
    let (meshes, _) = scene.meshes().unwrap();
    for (path, (_, mesh)) in written.iter().zip(&meshes) {
        // The OBJ reader may renumber vertices: compare the surfaces, orientation included.
        let back = rivulet_geometry::TriMesh::load_obj(path).unwrap();
        assert_eq!(back.triangles.len(), mesh.triangles.len());
        assert!((back.area() - mesh.area()).abs() < 1e-4 * mesh.area());
        assert!((back.signed_volume() - mesh.signed_volume()).abs() < 1e-4);
        assert_eq!(back.aabb(), mesh.aabb());
    }
    let (lo, hi) = rivulet_geometry::TriMesh::load_obj(&written[1])
        .unwrap()
        .aabb();
    assert!(
        (lo - glam::Vec3::new(0.8, 0.1, 0.3)).abs().max_element() < 0.01,
        "{lo}"
    );
    assert!(
        (hi - glam::Vec3::new(1.2, 0.5, 0.7)).abs().max_element() < 0.01,
        "{hi}"
    );
}
