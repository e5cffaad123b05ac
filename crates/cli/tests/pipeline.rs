//! `rivulet run` and solids-only scenes from the command line. The pipeline itself is
//! tested in `crates/pipeline/tests` (a tiny scene end to end, resume, bad inputs).

mod common;
use common::run;

const SOLIDS: &str = "[container]\nshape = \"box\"\nmin = [0, 0, 0]\nmax = [1, 1, 1]\n";

#[test]
fn simulate_still_needs_a_duration_and_a_fluid() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("solids.toml");
    std::fs::write(&scene, SOLIDS).unwrap();
    let out = tmp.path().join("sim");
    let (ok, text) = run(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !ok && text.contains("solids.toml") && text.contains("duration"),
        "{text}"
    );
    let (ok, text) = run(&[
        "simulate",
        scene.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
        "--seconds",
        "0.1",
    ]);
    assert!(!ok && text.contains("no fluid body"), "{text}");
}

#[test]
fn run_refuses_a_single_frame_before_any_work() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("solids.toml");
    std::fs::write(&scene, SOLIDS).unwrap();
    let frames = tmp.path().join("frames");
    std::fs::create_dir(&frames).unwrap();
    image::RgbImage::from_pixel(64, 48, image::Rgb([200, 100, 50]))
        .save(frames.join("frame_00000.png"))
        .unwrap();
    let cam = tmp.path().join("cam.toml");
    std::fs::write(
        &cam,
        "position = [0.5, 0.5, 3.0]\nlook_at = [0.5, 0.5, 0.5]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 30.0\nwidth = 64\nheight = 48\n",
    )
    .unwrap();
    let out = tmp.path().join("run");
    let (ok, text) = run(&[
        "run",
        "--frames",
        frames.to_str().unwrap(),
        "--camera",
        cam.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--predict",
        "3",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(!ok && text.contains("1 frame(s); at least 2"), "{text}");
    assert!(!text.contains("stage: velocity"), "{text}");
}

/// `rivulet run --video`: an MP4 rendered at the model's 50 fps goes through the whole
/// pipeline (with ffmpeg; without it, the run stops at once naming the video).
#[test]
fn run_takes_a_video_file() {
    let tmp = tempfile::tempdir().unwrap();
    let p = |q: &std::path::Path| q.to_str().unwrap().to_string();
    let mp4 = tmp.path().join("clip.mp4");
    let (_, frames, cam) = common::rendered(
        tmp.path(),
        "0.12",
        "50",
        &["--video", &p(&mp4), "--fps", "50"],
    );
    let out = tmp.path().join("run");
    let (ok, text) = run(&[
        "run",
        "--video",
        &p(&mp4),
        "--camera",
        &p(&cam),
        "--scene",
        "falling_block",
        "--background",
        &p(&frames.join("background/background.png")),
        "--predict",
        "3",
        "--finetune-iterations",
        "0",
        "--out",
        &p(&out),
    ]);
    if mp4.is_file() {
        assert!(ok, "{text}");
        // The video's 7 frames (0 to 0.12 s at 50 fps), then 3 predicted ones.
        assert!(
            out.join("reconstruction/fluid_00006.ply").is_file(),
            "{text}"
        );
        assert!(out.join("prediction/fluid_00003.ply").is_file(), "{text}");
    } else {
        assert!(!ok && text.contains("clip.mp4"), "{text}");
    }
}
