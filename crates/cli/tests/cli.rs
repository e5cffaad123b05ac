//! End-to-end checks of the `rivulet` binary on small scenes.

use std::path::Path;

mod common;
use common::{run, SMALL_DAM};

fn summary(dir: &Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("summary.json")).unwrap()).unwrap()
}

#[test]
fn dam_break_stays_in_the_tank() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("dam.toml");
    std::fs::write(&scene, SMALL_DAM).unwrap();
    let out = dir.path().join("out");
    let (ok, text) = run(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--format",
        "vtu",
    ]);
    assert!(ok, "{text}");
    let s = summary(&out);
    assert_eq!(s["status"], "ok");
    assert_eq!(s["escaped_particles"], 0, "{s}");
    assert_eq!(s["frames"], 31);
    assert!(s["fluid_particles"].as_u64().unwrap() > 1200);
    assert!(s["density_error_avg_pct"].as_f64().unwrap() < 0.1, "{s}");
    for key in [
        "boundary_particles",
        "steps",
        "simulated_s",
        "wall_s",
        "ms_per_step",
        "us_per_particle_step",
        "density_error_max_pct",
    ] {
        assert!(s[key].is_number(), "{key} missing in {s}");
    }
    assert!(out.join("fluid.pvd").exists());
    // The last frame reads back and every particle is inside the tank.
    let last = rivulet_particles::read_particles(&out.join("fluid_00030.vtu")).unwrap();
    for p in &last.positions {
        assert!(
            p[0] >= 0.0 && p[0] <= 2.0 && p[1] >= 0.0 && p[2] >= 0.0 && p[2] <= 0.75,
            "{p:?}"
        );
    }
    // The surge has reached the far half of the tank.
    let front = last.positions.iter().map(|p| p[0]).fold(0.0f32, f32::max);
    assert!(front > 1.2, "front at {front}");
}

#[test]
fn existing_output_is_never_overwritten_silently() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("dam.toml");
    std::fs::write(
        &scene,
        SMALL_DAM.replace("duration = 1.5", "duration = 0.05"),
    )
    .unwrap();
    let out = dir.path().join("out");
    std::fs::create_dir(&out).unwrap();
    std::fs::write(out.join("precious.txt"), "keep me").unwrap();
    let (ok, text) = run(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("not empty") && text.contains("--force"),
        "{text}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("precious.txt")).unwrap(),
        "keep me"
    );
    // --force does not clear a folder that is not an earlier rivulet run.
    let sc = scene.to_str().unwrap();
    let (ok, text) = run(&["simulate", sc, "--out", out.to_str().unwrap(), "--force"]);
    assert!(
        !ok && text.contains("not an earlier rivulet output"),
        "{text}"
    );
    assert_eq!(
        std::fs::read_to_string(out.join("precious.txt")).unwrap(),
        "keep me"
    );
    // It does replace an earlier run, which a plain rerun refuses to touch.
    let out = dir.path().join("run");
    let o = out.to_str().unwrap();
    let (ok, text) = run(&["simulate", sc, "--out", o]);
    assert!(ok, "{text}");
    let (ok, text) = run(&["simulate", sc, "--out", o]);
    assert!(!ok && text.contains("--force"), "{text}");
    let (ok, text) = run(&["simulate", sc, "--out", o, "--force", "--format", "bgeo"]);
    assert!(ok, "{text}");
    assert!(!out.join("fluid_00000.ply").exists());
    let frame = rivulet_particles::read_particles(&out.join("fluid_00001.bgeo")).unwrap();
    assert!(frame.velocities.is_some());
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "duration = [\n").unwrap();
    let out = dir.path().join("o");
    let (ok, text) = run(&[
        "simulate",
        bad.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("bad.toml") && text.contains("line"),
        "{text}"
    );
    assert!(
        !out.exists(),
        "a failed scene must not create the output folder"
    );
    let (ok, text) = run(&["simulate", "no_such.toml", "--out", out.to_str().unwrap()]);
    assert!(
        !ok && text.contains("no_such.toml") && text.contains("not found"),
        "{text}"
    );
    let (ok, text) = run(&[
        "simulate",
        "dam_break",
        "--out",
        out.to_str().unwrap(),
        "--format",
        "obj",
    ]);
    assert!(!ok && text.contains("ply"), "{text}");
    let (ok, text) = run(&[
        "simulate",
        "dam_break",
        "--out",
        out.to_str().unwrap(),
        "--seconds=-1",
    ]);
    assert!(!ok && text.contains("--seconds"), "{text}");
}

#[test]
fn a_blow_up_stops_with_a_clear_error_and_keeps_frames() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("fast.toml");
    // A body thrown at 80 m/s with max_speed 50: the solver must stop, not write NaNs.
    let text = SMALL_DAM
        .replace("[solver]", "[solver]\nmax_speed = 50.0")
        .replace(
            "position = [0.45, 0.55, 0.375]",
            "position = [0.45, 0.55, 0.375]\nvelocity = [0.0, 80.0, 0.0]",
        );
    std::fs::write(&scene, text).unwrap();
    let out = dir.path().join("out");
    let (ok, text) = run(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("blew up") && text.contains("kept"),
        "{text}"
    );
    assert!(out.join("fluid_00000.ply").exists());
    let s = summary(&out);
    assert!(s["status"].as_str().unwrap().contains("blew up"), "{s}");
}

#[test]
fn builtin_scenes_are_listed() {
    let (ok, text) = run(&["scenes"]);
    assert!(ok);
    for name in [
        "dam_break",
        "falling_hemisphere",
        "falling_block",
        "falling_donut",
        "falling_wedge",
        "cube_obstacles",
    ] {
        assert!(text.contains(name), "{text}");
    }
}

#[test]
fn convert_between_formats() {
    let dir = tempfile::tempdir().unwrap();
    let set = rivulet_particles::ParticleSet {
        positions: vec![[0.0, 1.0, 2.0], [3.0, 4.0, 5.0]],
        velocities: Some(vec![[0.5, 0.0, 0.0], [0.0, -1.0, 0.0]]),
        density: Some(vec![1000.0, 1001.0]),
        viscosity: None,
    };
    let src = dir.path().join("a.bgeo.gz");
    rivulet_particles::formats::bgeo::write(&src, &set, true).unwrap();
    for ext in ["ply", "vtu", "vtk", "bgeo"] {
        let dst = dir.path().join(format!("b.{ext}"));
        let (ok, text) = run(&["convert", src.to_str().unwrap(), dst.to_str().unwrap()]);
        assert!(ok, "{text}");
        let back = rivulet_particles::read_particles(&dst).unwrap();
        assert_eq!(back.positions, set.positions);
        assert_eq!(back.velocities, set.velocities);
    }
    let (ok, text) = run(&[
        "convert",
        src.to_str().unwrap(),
        dir.path().join("b.ply").to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("--force"), "{text}");
    let bad = dir.path().join("bad.ply");
    std::fs::write(&bad, "ply\nformat ascii 1.0\nelement vertex 3\n").unwrap();
    let (ok, text) = run(&[
        "convert",
        bad.to_str().unwrap(),
        dir.path().join("c.vtu").to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("bad.ply"), "{text}");
}

#[test]
fn resume_continues_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("dam.toml");
    std::fs::write(
        &scene,
        SMALL_DAM.replace("duration = 1.5", "duration = 0.6"),
    )
    .unwrap();
    let sc = scene.to_str().unwrap();
    let (a, b) = (dir.path().join("a"), dir.path().join("b"));
    let (ok, text) = run(&["simulate", sc, "--out", a.to_str().unwrap()]);
    assert!(ok, "{text}");
    // The same run in two pieces: 0.3 s, then resumed (extended) to the scene's 0.6 s.
    let (ok, text) = run(&[
        "simulate",
        sc,
        "--out",
        b.to_str().unwrap(),
        "--seconds",
        "0.3",
    ]);
    assert!(ok, "{text}");
    assert!(b.join("checkpoint.json").exists());
    let (ok, text) = run(&["simulate", sc, "--out", b.to_str().unwrap(), "--resume"]);
    assert!(ok && text.contains("resuming after frame 6"), "{text}");
    for k in [6, 9, 12] {
        let name = format!("fluid_{k:05}.ply");
        assert_eq!(
            std::fs::read(a.join(&name)).unwrap(),
            std::fs::read(b.join(&name)).unwrap(),
            "{name} differs"
        );
    }
    assert_eq!(summary(&a)["steps"], summary(&b)["steps"]);
    assert_eq!(
        summary(&a)["density_error_avg_pct"],
        summary(&b)["density_error_avg_pct"]
    );
    // A different scene is refused.
    std::fs::write(
        &scene,
        SMALL_DAM
            .replace("duration = 1.5", "duration = 0.6")
            .replace("fps = 20", "fps = 25"),
    )
    .unwrap();
    let (ok, text) = run(&["simulate", sc, "--out", b.to_str().unwrap(), "--resume"]);
    assert!(!ok && text.contains("different scene"), "{text}");
    let (ok, text) = run(&[
        "simulate",
        sc,
        "--out",
        dir.path().join("none").to_str().unwrap(),
        "--resume",
    ]);
    assert!(!ok && text.contains("no checkpoint"), "{text}");
}

#[test]
fn sharded_dataset_merges_and_reports_fast_particles() {
    let dir = tempfile::tempdir().unwrap();
    let d = |name: &str| dir.path().join(name).to_str().unwrap().to_string();
    let job = |shard: &str, out: &str| {
        run(&[
            "dataset",
            "--out",
            &d(out),
            "--train",
            "2",
            "--val",
            "1",
            "--seconds",
            "0.04",
            "--seed",
            "4",
            "--max-particles",
            "1500",
            "--shard",
            shard,
        ])
    };
    for bad in ["3/2", "0/0", "a/b", "1/0"] {
        let (ok, text) = job(bad, "refused");
        assert!(!ok && text.contains(&format!("'{bad}'")), "{text}");
        assert!(
            text.contains("K must be below N")
                || text.contains("N must be at least 1")
                || text.contains("not a non-negative whole number"),
            "{text}"
        );
        assert!(!dir.path().join("refused").exists());
    }
    let (ok, text) = job("0/2", "s0");
    assert!(ok, "{text}");
    // The statistics table: one row per scene of the shard (global scenes 0 and 2).
    assert!(
        text.contains("| train/scene_0000.safetensors |")
            && text.contains("| val/scene_0000.safetensors |")
            && !text.contains("train/scene_0001")
            && text.contains("fast (‰)"),
        "{text}"
    );
    let (ok, text) = job("1/2", "s1");
    assert!(ok, "{text}");
    let (ok, text) = run(&["dataset-merge", "--out", &d("merged"), &d("s0"), &d("s1")]);
    assert!(ok && text.contains("3 scenes"), "{text}");
    let (ok, text) = run(&["dataset-stats", &d("merged"), "--json", &d("stats.json")]);
    assert!(ok && text.contains("all 3 scenes"), "{text}");
    let stats: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d("stats.json")).unwrap()).unwrap();
    assert_eq!(stats["scenes"].as_array().unwrap().len(), 3);
    assert!(stats["scenes"][0]["fast_per_mille"].as_f64().is_some());
    // A changed file is named.
    let changed = dir.path().join("s1/train/scene_0001.safetensors");
    let mut bytes = std::fs::read(&changed).unwrap();
    bytes.push(0);
    std::fs::write(&changed, bytes).unwrap();
    let (ok, text) = run(&["dataset-merge", "--out", &d("m2"), &d("s0"), &d("s1")]);
    assert!(
        !ok && text.contains("s1/train/scene_0001.safetensors") && text.contains("changed"),
        "{text}"
    );
}

#[test]
fn a_second_job_into_a_running_jobs_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let scene = dir.path().join("dam.toml");
    std::fs::write(
        &scene,
        SMALL_DAM.replace("duration = 1.5", "duration = 60.0"),
    )
    .unwrap();
    let sc = scene.to_str().unwrap();
    let out = dir.path().join("out");
    let o = out.to_str().unwrap();
    // A job that runs far longer than this test: it is killed with -9 below.
    let mut first = common::rivulet()
        .args(["simulate", sc, "--out", o])
        .stderr(std::process::Stdio::null())
        .spawn()
        .unwrap();
    let lock = out.join(".rivulet.lock");
    let checkpoint = out.join("checkpoint.json");
    let t0 = std::time::Instant::now();
    while !(checkpoint.exists() && std::fs::read_to_string(&lock).is_ok_and(|t| !t.is_empty())) {
        assert!(t0.elapsed().as_secs() < 120, "the first job never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let (ok, text) = run(&["simulate", sc, "--out", o]);
    assert!(!ok && text.contains("not empty"), "{text}");
    // --force would clear the running job's frames, --resume would write beside them.
    for extra in ["--force", "--resume"] {
        let (ok, text) = run(&["simulate", sc, "--out", o, extra]);
        assert!(
            !ok && text.contains("another rivulet job"),
            "{extra}: {text}"
        );
        assert!(text.contains(&format!("process {}", first.id())), "{text}");
    }
    assert!(
        checkpoint.exists(),
        "--force cleared a running job's folder"
    );
    assert!(
        first.try_wait().unwrap().is_none(),
        "the first job must still run"
    );
    // kill -9 releases the lock: the next job may replace the folder.
    first.kill().unwrap();
    first.wait().unwrap();
    let (ok, text) = run(&["simulate", sc, "--out", o, "--force", "--seconds", "0.04"]);
    assert!(ok, "{text}");
    assert!(summary(&out)["frames"].as_u64() >= Some(1));
}
