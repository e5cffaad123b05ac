//! Scene parsing, validation and sampling, including every bad input the README promises
//! a clear error for.

use std::path::Path;

use rivulet_scene::Scene;

const MINIMAL: &str = r#"
duration = 1.0
fps = 50
[container]
shape = "box"
min = [0, 0, 0]
max = [1, 1, 1]
[[fluid]]
shape = "sphere"
radius = 0.2
position = [0.5, 0.5, 0.5]
"#;

fn err(text: &str) -> String {
    Scene::from_toml(text, Path::new("bad.toml"))
        .unwrap_err()
        .to_string()
}

fn write(dir: &Path, name: &str, text: &str) -> std::path::PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn minimal_scene_builds() {
    let s = Scene::from_toml(MINIMAL, Path::new("ok.toml")).unwrap();
    assert_eq!(s.name, "ok");
    let b = s.build().unwrap();
    // A sphere of radius 0.2 at spacing 0.05: about 4/3 π 0.2³ / 0.05³ ≈ 268 particles.
    let n = b.fluid.positions.len();
    assert!((240..=300).contains(&n), "{n}");
    // Container of 1×1×1 m²: 6 m² of walls at 1.9 / (π r²) samples per m².
    let expected = 1.9 * 6.0 / (std::f32::consts::PI * 0.025 * 0.025);
    let nb = b.boundary.positions.len() as f32;
    assert!(
        (nb - expected).abs() < 0.01 * expected,
        "{nb} vs {expected}"
    );
    // Normals of the box's floor samples point up, into the fluid.
    for (p, nrm) in b.boundary.positions.iter().zip(&b.boundary.normals) {
        if p.y.abs() < 1e-5 {
            assert!(nrm.y > 0.99, "{nrm}");
        }
    }
}

#[test]
fn malformed_toml_names_file_and_line() {
    let e = err("duration = 1.0\nfps = = 50\n");
    assert!(e.contains("bad.toml") && e.contains("line 2"), "{e}");
}

#[test]
fn unknown_keys_are_rejected() {
    let e = err(&MINIMAL.replace("fps = 50", "fps = 50\nfsp = 3"));
    assert!(e.contains("fsp"), "{e}");
}

#[test]
fn non_positive_radius_and_fps_are_rejected() {
    let e = err(&format!("{MINIMAL}\n[solver]\nparticle_radius = -0.01\n"));
    assert!(
        e.contains("particle_radius") && e.contains("positive"),
        "{e}"
    );
    let e = err(&MINIMAL.replace("fps = 50", "fps = 0"));
    assert!(e.contains("fps") && e.contains("positive"), "{e}");
    let e = err(&MINIMAL.replace("radius = 0.2", "radius = 0.0"));
    assert!(e.contains("fluid[0]") && e.contains("radius"), "{e}");
}

#[test]
fn fluid_outside_container_is_rejected() {
    let s = Scene::from_toml(
        &MINIMAL.replace("position = [0.5, 0.5, 0.5]", "position = [0.5, 1.5, 0.5]"),
        Path::new("out.toml"),
    )
    .unwrap();
    let e = s.build().unwrap_err().to_string();
    assert!(
        e.contains("out.toml") && e.contains("fluid[0]") && e.contains("outside the container"),
        "{e}"
    );
}

#[test]
fn missing_obj_is_named() {
    let dir = tempfile::tempdir().unwrap();
    let text = MINIMAL.replace(
        "shape = \"sphere\"\nradius = 0.2",
        "mesh = \"nowhere/blob.obj\"",
    );
    let p = write(dir.path(), "s.toml", &text);
    let e = Scene::load(&p).unwrap().build().unwrap_err().to_string();
    assert!(e.contains("blob.obj") && e.contains("fluid[0]"), "{e}");
}

#[test]
fn non_closed_fluid_mesh_is_rejected() {
    let dir = tempfile::tempdir().unwrap();
    // A cube with its top face missing.
    let obj = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n\
               f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 4 8 7\nf 4 7 3\nf 1 5 8\nf 1 8 4\n";
    write(dir.path(), "open.obj", obj);
    let text = MINIMAL.replace(
        "shape = \"sphere\"\nradius = 0.2",
        "mesh = \"open.obj\"\nscale = 0.3",
    );
    let p = write(dir.path(), "s.toml", &text);
    let e = Scene::load(&p).unwrap().build().unwrap_err().to_string();
    assert!(
        e.contains("not a closed mesh") && e.contains("open edge"),
        "{e}"
    );
}

#[test]
fn closed_fluid_mesh_and_world_space_boundary_mesh_work() {
    let dir = tempfile::tempdir().unwrap();
    let cube = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 0 1\nv 1 0 1\nv 1 1 1\nv 0 1 1\n\
                f 1 3 2\nf 1 4 3\nf 5 6 7\nf 5 7 8\nf 1 2 6\nf 1 6 5\nf 4 8 7\nf 4 7 3\nf 1 5 8\nf 1 8 4\nf 2 3 7\nf 2 7 6\n";
    write(dir.path(), "cube.obj", cube);
    // A ramp already in world coordinates, its normal facing up into the fluid.
    write(
        dir.path(),
        "ramp.obj",
        "v 0 0.1 0\nv 1 0.1 0\nv 1 0.3 1\nv 0 0.3 1\nf 1 3 2\nf 1 4 3\n",
    );
    let text = format!(
        "{}\n[[boundary]]\nmesh = \"ramp.obj\"\n",
        MINIMAL.replace(
            "shape = \"sphere\"\nradius = 0.2",
            "mesh = \"cube.obj\"\nscale = 0.3"
        )
    );
    let p = write(dir.path(), "s.toml", &text);
    let b = Scene::load(&p).unwrap().build().unwrap();
    // A 0.3 m cube at spacing 0.05: 6³ = 216 particles.
    assert_eq!(b.fluid.positions.len(), 216);
    assert!(b.boundary.positions.len() > 6000);
}

#[test]
fn obstacles_displace_fluid() {
    let text = format!(
        "{MINIMAL}\n[[obstacle]]\nshape = \"sphere\"\nradius = 0.1\nposition = [0.5, 0.5, 0.5]\n"
    );
    let s = Scene::from_toml(&text, Path::new("o.toml")).unwrap();
    let b = s.build().unwrap();
    assert!(b.dropped_in_obstacles > 20, "{}", b.dropped_in_obstacles);
    for p in &b.fluid.positions {
        assert!((*p - glam::Vec3::splat(0.5)).length() > 0.1);
    }
}

#[test]
fn shipped_scenes_parse_and_build() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../scenes");
    let mut count = 0;
    for entry in std::fs::read_dir(&root).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let s = Scene::load(&path).unwrap_or_else(|e| panic!("{e}"));
            let b = s.build().unwrap_or_else(|e| panic!("{e}"));
            assert!(b.fluid.positions.len() > 1000, "{}", path.display());
            assert_eq!(b.count_outside(&b.fluid.positions), 0);
            if s.name == "dam_break" {
                // SPlisHSPlasH's DamBreakModel block: 31 × 23 × 23.
                assert_eq!(b.fluid.positions.len(), 16_399);
            }
            count += 1;
        }
    }
    assert!(count >= 6);
}

#[test]
fn scene_round_trips_through_toml() {
    let s = Scene::from_toml(MINIMAL, Path::new("ok.toml")).unwrap();
    let again = Scene::from_toml(&s.to_toml(), Path::new("ok.toml")).unwrap();
    assert_eq!(s, again);
}

#[test]
fn missing_obstacle_meshes_are_dropped_and_the_rest_still_builds() {
    let dir = tempfile::tempdir().unwrap();
    write(
        dir.path(),
        "rock.obj",
        "v 0 0 0\nv 0.2 0 0\nv 0 0.2 0\nv 0 0 0.2\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n",
    );
    let text = format!(
        "{MINIMAL}\n[[obstacle]]\nmesh = \"rock.obj\"\nposition = [0.1, 0.1, 0.1]\n\
         [[obstacle]]\nmesh = \"{}\"\n\
         [[obstacle]]\nshape = \"sphere\"\nradius = 0.1\nposition = [0.8, 0.2, 0.8]\n",
        dir.path().join("gone.obj").display()
    );
    let mut scene = Scene::from_toml(&text, &dir.path().join("s.toml")).unwrap();
    assert!(scene.build_boundary().is_err());
    let missing = scene.drop_missing_obstacle_meshes();
    assert_eq!(missing, [dir.path().join("gone.obj")]);
    assert_eq!(scene.obstacles.len(), 2);
    let b = scene.build_boundary().unwrap();
    // The sphere still counts: its centre is inside it.
    assert_eq!(b.count_penetrations(&[glam::Vec3::new(0.8, 0.2, 0.8)]), 1);
}

#[test]
fn the_particle_estimate_matches_the_sampled_count_and_refuses_huge_scenes() {
    // Against the sampled scene: a box fluid is exact up to the lattice's edges, the
    // boundary count is the sampler's own formula.
    let text = MINIMAL.replace(
        "shape = \"sphere\"\nradius = 0.2",
        "shape = \"box\"\nsize = [0.4, 0.4, 0.4]",
    );
    let scene = Scene::from_toml(&text, Path::new("box.toml")).unwrap();
    let e = scene.estimate_particles().unwrap();
    let built = scene.build().unwrap();
    let fluid = built.fluid.positions.len() as f64;
    assert!((e.fluid - fluid).abs() / fluid < 0.2, "{e:?} vs {fluid}");
    let boundary = built.boundary.positions.len() as f64;
    assert!(
        (e.boundary - boundary).abs() / boundary < 0.01,
        "{e:?} vs {boundary}"
    );

    // A 1 m box holding a 0.4 m ball at r = 0.1 mm (~4·10⁹ particles) is refused before
    // anything is sampled, with the estimate; a low limit refuses even the small scene.
    let tiny = MINIMAL.replace("fps = 50", "fps = 50\n[solver]\nparticle_radius = 0.0001");
    let scene = Scene::from_toml(&tiny, Path::new("tiny.toml")).unwrap();
    let e = scene.build().err().unwrap().to_string();
    assert!(e.contains("tiny.toml") && e.contains("e9 particles"), "{e}");
    assert!(e.contains("--max-particles"), "{e}");
    let small = Scene::from_toml(MINIMAL, Path::new("m.toml")).unwrap();
    let mut limited = small.clone();
    limited.particle_limit = Some(10);
    assert!(limited.build_boundary().is_err());
    assert!(small.build().is_ok());
}

#[test]
fn absurd_durations_rates_and_sizes_are_refused_with_the_range() {
    for (from, to, want) in [
        (
            "duration = 1.0",
            "duration = 1e308",
            "out of range (0 to 1e6 s)",
        ),
        ("fps = 50", "fps = 1e9", "10,000 frames per second"),
        (
            "duration = 1.0",
            "duration = 9e5",
            "frames, above the limit",
        ),
        (
            "radius = 0.2",
            "radius = 0.2\nvelocity = [1e9, 0, 0]",
            "velocity is out of range",
        ),
        (
            "radius = 0.2",
            "radius = 0.2\ndensity = 1e9",
            "density 1000000000",
        ),
        ("max = [1, 1, 1]", "max = [1e9, 1, 1]", "within 1e6 m"),
    ] {
        let text = MINIMAL.replace(from, to);
        assert_ne!(text, MINIMAL, "{to}");
        let e = err(&text);
        assert!(e.contains("bad.toml") && e.contains(want), "{to}: {e}");
    }
    let e = err(&MINIMAL.replace("fps = 50", "fps = 50\n[solver]\nparticle_radius = 20.0"));
    assert!(e.contains("1e-5 to 10 m"), "{e}");
}

/// A scene that describes only the solids (no `duration`, no `[[fluid]]`), as `run`,
/// `predict` and `reconstruct` take: the fluid comes from a video or a particle file.
const SOLIDS_ONLY: &str = r#"
[container]
shape = "box"
min = [0, 0, 0]
max = [1, 1, 1]
[[obstacle]]
shape = "sphere"
radius = 0.2
position = [0.5, 0.2, 0.5]
"#;

#[test]
fn solids_only_scene_is_valid_and_gives_its_boundary() {
    let s = Scene::from_toml(SOLIDS_ONLY, Path::new("solids.toml")).unwrap();
    assert_eq!(s.duration, None);
    assert!(s.fluids.is_empty());
    let b = s.build_boundary().unwrap();
    assert!(!b.boundary.positions.is_empty());
    // The obstacle's inside counts as a penetration, the container's inside does not.
    let inside = [
        glam::Vec3::new(0.5, 0.2, 0.5),
        glam::Vec3::new(0.2, 0.8, 0.2),
    ];
    assert_eq!(b.count_penetrations(&inside), 1);
    // It round-trips through TOML without inventing a duration.
    let again = Scene::from_toml(&s.to_toml(), Path::new("solids.toml")).unwrap();
    assert_eq!(again.duration, None);
}

#[test]
fn solids_only_scene_cannot_be_simulated() {
    let s = Scene::from_toml(SOLIDS_ONLY, Path::new("solids.toml")).unwrap();
    let e = s.validate_simulation().unwrap_err().to_string();
    assert!(e.contains("solids.toml") && e.contains("duration"), "{e}");
    let with_duration = Scene::from_toml(
        &format!("duration = 1.0\n{SOLIDS_ONLY}"),
        Path::new("solids.toml"),
    )
    .unwrap();
    let e = with_duration.validate_simulation().unwrap_err().to_string();
    assert!(e.contains("no fluid body"), "{e}");
    let e = with_duration.build().err().unwrap().to_string();
    assert!(e.contains("no fluid body"), "{e}");
    let ok = Scene::from_toml(MINIMAL, Path::new("ok.toml")).unwrap();
    ok.validate_simulation().unwrap();
}

#[test]
fn a_given_duration_must_still_be_positive() {
    let e = err(&MINIMAL.replace("duration = 1.0", "duration = -1.0"));
    assert!(e.contains("duration") && e.contains("positive"), "{e}");
}
