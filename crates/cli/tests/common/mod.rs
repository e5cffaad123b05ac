//! What every end-to-end test of the `rivulet` binary uses.
// Each test crate uses a different part of this module.
#![allow(dead_code)]

use std::process::Command;

/// The binary, on 2 threads.
pub fn rivulet() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_rivulet"));
    c.env("RAYON_NUM_THREADS", "2");
    c
}

/// Runs the binary; (success, stdout + stderr).
pub fn run(args: &[&str]) -> (bool, String) {
    let out = rivulet().args(args).output().expect("run rivulet");
    let text =
        String::from_utf8_lossy(&out.stdout).into_owned() + &String::from_utf8_lossy(&out.stderr);
    (out.status.success(), text)
}

/// A coarse dam break (r = 0.03: about 1,500 particles) in a 2 × 1.5 × 0.75 m tank,
/// 1.5 s at 20 fps.
pub const SMALL_DAM: &str = r#"
name = "small_dam"
duration = 1.5
fps = 20
[solver]
particle_radius = 0.03
[container]
shape = "box"
min = [0, 0, 0]
max = [2.0, 1.5, 0.75]
[[fluid]]
shape = "box"
size = [0.7, 0.9, 0.55]
position = [0.45, 0.55, 0.375]
"#;

/// Writes `dir/camera.toml`: the built-in front camera at 320 × 240.
pub fn small_camera(dir: &std::path::Path) -> std::path::PathBuf {
    let p = dir.join("camera.toml");
    std::fs::write(
        &p,
        "position = [1.0, 1.5, 5.0]\nlook_at = [1.0, 0.8, 1.0]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 40.0\nwidth = 320\nheight = 240\n",
    )
    .unwrap();
    p
}

/// Copies the colour frames `frame_00000.png`.. of `from` (the first `n`) into a new `to`.
pub fn copy_frames(from: &std::path::Path, to: &std::path::Path, n: usize) {
    std::fs::create_dir(to).unwrap();
    for k in 0..n {
        let name = format!("frame_{k:05}.png");
        std::fs::copy(from.join(&name), to.join(&name)).unwrap();
    }
}

/// Simulates the built-in falling block for `seconds` at `fps` and renders it with the
/// 320 × 240 front camera (plus `render_args`, e.g. `--depth`). Returns (simulation
/// folder, render folder, camera file); the render folder holds `background/background.png`.
pub fn rendered(
    dir: &std::path::Path,
    seconds: &str,
    fps: &str,
    render_args: &[&str],
) -> (std::path::PathBuf, std::path::PathBuf, std::path::PathBuf) {
    let p = |q: &std::path::Path| q.to_str().unwrap().to_string();
    let sim = dir.join("sim");
    let (ok, text) = run(&[
        "simulate",
        "falling_block",
        "--out",
        &p(&sim),
        "--seconds",
        seconds,
        "--fps",
        fps,
    ]);
    assert!(ok, "{text}");
    let cam = small_camera(dir);
    let frames = dir.join("frames");
    let (sim_s, cam_s, frames_s) = (p(&sim), p(&cam), p(&frames));
    let mut args = vec!["render", &sim_s, "--camera", &cam_s, "--out", &frames_s];
    args.extend_from_slice(render_args);
    let (ok, text) = run(&args);
    assert!(ok, "{text}");
    (sim, frames, cam)
}
