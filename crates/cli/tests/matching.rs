//! End-to-end checks of `rivulet match`, `rivulet velocity` and `rivulet eval-velocity`.

use std::path::{Path, PathBuf};
use std::process::Command;

use rivulet_particles::formats::ply;
use rivulet_particles::ParticleSet;

fn run(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rivulet"))
        .env("RAYON_NUM_THREADS", "2")
        .args(args)
        .output()
        .expect("run rivulet");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// A 10 × 8 × 6 lattice at spacing 0.05 m.
fn block() -> Vec<[f32; 3]> {
    let mut p = Vec::new();
    for x in 0..10 {
        for y in 0..8 {
            for z in 0..6 {
                p.push([x as f32 * 0.05, 1.0 + y as f32 * 0.05, z as f32 * 0.05]);
            }
        }
    }
    p
}

/// The block moved by `d` and listed in reverse order (no particle identity).
fn moved(p: &[[f32; 3]], d: [f32; 3]) -> Vec<[f32; 3]> {
    p.iter()
        .rev()
        .map(|q| [q[0] + d[0], q[1] + d[1], q[2] + d[2]])
        .collect()
}

fn write(dir: &Path, name: &str, p: Vec<[f32; 3]>) -> PathBuf {
    let path = dir.join(name);
    ply::write(&path, &ParticleSet::from_positions(p)).unwrap();
    path
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

#[test]
fn match_writes_pairs_and_json_and_refuses_to_overwrite() {
    let dir = tempfile::tempdir().unwrap();
    let a = block();
    let pa = write(dir.path(), "a.ply", a.clone());
    let pb = write(dir.path(), "b.ply", moved(&a, [0.0, -0.03, 0.01]));
    let (out, json) = (dir.path().join("pairs.txt"), dir.path().join("m.json"));
    let args = [
        "match",
        "--from",
        s(&pa),
        "--to",
        s(&pb),
        "--out",
        s(&out),
        "--json",
        s(&json),
    ];
    let (ok, text) = run(&args);
    assert!(ok, "{text}");
    let pairs: Vec<(usize, usize)> = std::fs::read_to_string(&out)
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let mut it = l.split(' ').map(|x| x.parse::<usize>().unwrap());
            (it.next().unwrap(), it.next().unwrap())
        })
        .collect();
    let n = a.len();
    assert_eq!(pairs.len(), n);
    // The translation's optimal assignment undoes the reversal.
    assert!(
        pairs.iter().all(|&(i, j)| j == n - 1 - i),
        "{:?}",
        &pairs[..5]
    );
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(v["n"], n);
    let cost = v["cost"].as_f64().unwrap();
    assert!(
        (cost - n as f64 * (0.03f64.powi(2) + 0.01f64.powi(2))).abs() < 1e-6,
        "{v}"
    );
    assert!(v["gap_bound"].as_f64().unwrap() <= 1e-9 * cost, "{v}");
    assert!(v["seconds"].as_f64().unwrap() >= 0.0);
    let (ok, text) = run(&args);
    assert!(!ok && text.contains("pass --force"), "{text}");
    let mut forced = args.to_vec();
    forced.push("--force");
    assert!(run(&forced).0);
}

#[test]
fn bad_clouds_are_errors_naming_the_problem() {
    let dir = tempfile::tempdir().unwrap();
    let a = block();
    let pa = write(dir.path(), "a.ply", a.clone());
    let short = write(dir.path(), "short.ply", a[..100].to_vec());
    let empty = write(dir.path(), "empty.ply", Vec::new());
    let out = dir.path().join("p.txt");
    let (ok, text) = run(&[
        "match",
        "--from",
        s(&pa),
        "--to",
        s(&short),
        "--out",
        s(&out),
    ]);
    assert!(
        !ok && text.contains("differ in size (480 points to 100)"),
        "{text}"
    );
    let (ok, text) = run(&[
        "match",
        "--from",
        s(&empty),
        "--to",
        s(&pa),
        "--out",
        s(&out),
    ]);
    assert!(
        !ok && text.contains("empty.ply") && text.contains("no particles"),
        "{text}"
    );
    // A NaN coordinate: the file, hand-made in ASCII PLY, is rejected naming the particle.
    let nan = dir.path().join("nan.ply");
    std::fs::write(&nan, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 nan 0\n").unwrap();
    let (ok, text) = run(&[
        "match",
        "--from",
        s(&nan),
        "--to",
        s(&nan),
        "--out",
        s(&out),
    ]);
    assert!(
        !ok && text.contains("nan.ply") && text.contains("particle 1"),
        "{text}"
    );
    assert!(!out.exists());
    // Nearest matching accepts different sizes; the one-to-one methods do not.
    let v = dir.path().join("v.ply");
    let (ok, text) = run(&[
        "velocity",
        "--from",
        s(&pa),
        "--to",
        s(&short),
        "--method",
        "nearest",
        "--out",
        s(&v),
    ]);
    assert!(ok, "{text}");
    let (ok, text) = run(&[
        "velocity",
        "--from",
        s(&pa),
        "--to",
        s(&short),
        "--out",
        s(&dir.path().join("w.ply")),
    ]);
    assert!(!ok && text.contains("differ in size"), "{text}");
}

#[test]
fn velocity_of_a_pair_and_of_a_folder() {
    let dir = tempfile::tempdir().unwrap();
    let a = block();
    let pa = write(dir.path(), "a.ply", a.clone());
    let pb = write(dir.path(), "b.ply", moved(&a, [0.0, -0.04, 0.0]));
    let out = dir.path().join("v.ply");
    let (ok, text) = run(&[
        "velocity",
        "--from",
        s(&pa),
        "--to",
        s(&pb),
        "--dt",
        "0.02",
        "--out",
        s(&out),
    ]);
    assert!(ok, "{text}");
    let v = ply::read(&out).unwrap();
    assert_eq!(v.positions, a);
    assert!(v
        .velocities
        .unwrap()
        .iter()
        .all(|v| (v[1] + 2.0).abs() < 1e-3 && v[0].abs() < 1e-3));
    let (ok, text) = run(&[
        "velocity",
        "--from",
        s(&pa),
        "--to",
        s(&pb),
        "--method",
        "nearest",
        "--mean",
        "--out",
        s(&out),
        "--force",
    ]);
    assert!(ok, "{text}");

    // A folder of frames, numbered as `rivulet simulate` writes them.
    let frames = dir.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    for k in 0..3 {
        write(
            &frames,
            &format!("fluid_{k:05}.ply"),
            moved(&a, [0.0, -0.01 * (k * k) as f32, 0.0]),
        );
    }
    let vout = dir.path().join("vel");
    let (ok, text) = run(&[
        "velocity",
        "--from",
        s(&frames),
        "--method",
        "hungarian",
        "--smooth",
        "0.1",
        "--out",
        s(&vout),
    ]);
    assert!(ok, "{text}");
    let v1 = ply::read(&vout.join("velocity_00001.ply"))
        .unwrap()
        .velocities
        .unwrap();
    assert!(v1.iter().all(|v| (v[1] + 1.5).abs() < 1e-3), "{:?}", v1[0]);
    assert!(!vout.join("velocity_00002.ply").exists());
    let (ok, text) = run(&["velocity", "--from", s(&frames), "--out", s(&vout)]);
    assert!(
        !ok && text.contains("velocity_00000.ply") && text.contains("--force"),
        "{text}"
    );
}

#[test]
fn eval_velocity_shows_the_table_2_pattern() {
    let dir = tempfile::tempdir().unwrap();
    let json = dir.path().join("t2.json");
    let (ok, text) = run(&[
        "eval-velocity",
        "--scene",
        "falling_donut",
        "--seconds",
        "0.2",
        "--json",
        s(&json),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("| hungarian+mean |"), "{text}");
    let v: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let mse = &v["scenes"][0]["mse"];
    let m = |k: &str| mse[k].as_f64().unwrap();
    assert!(m("nearest") > 5.0 * m("hungarian"), "{mse}");
    assert!(m("hungarian") > 10.0 * m("hungarian+mean"), "{mse}");
}
