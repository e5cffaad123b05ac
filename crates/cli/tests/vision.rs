//! End-to-end checks of `rivulet render`, `rivulet reconstruct` and `rivulet eval-recon`.

use std::path::{Path, PathBuf};
use std::process::Command;

use glam::Vec3;

mod common;
use common::{copy_frames, run, small_camera};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// 0.1 s of the falling block at 20 fps (3 frames), rendered with depth and masks.
fn rendered(dir: &Path) -> (PathBuf, PathBuf, PathBuf) {
    common::rendered(dir, "0.1", "20", &["--depth", "--masks"])
}

fn read_ply(p: &Path) -> Vec<Vec3> {
    rivulet_particles::read_particles(p)
        .unwrap()
        .positions
        .iter()
        .map(|q| Vec3::from(*q))
        .collect()
}

#[test]
fn render_then_reconstruct_with_depth_is_within_one_spacing() {
    let tmp = tempfile::tempdir().unwrap();
    let (sim, frames, cam) = rendered(tmp.path());
    for k in 0..3 {
        assert!(frames.join(format!("frame_{k:05}.png")).is_file());
        assert!(frames.join(format!("depth/depth_{k:05}.png")).is_file());
        assert!(frames.join(format!("masks/mask_{k:05}.png")).is_file());
    }
    let depth = image::open(frames.join("depth/depth_00000.png")).unwrap();
    assert!(matches!(depth, image::DynamicImage::ImageLuma16(_)));
    // Rendering again into the same folder needs --force.
    fails_with(
        run(&["render", s(&sim), "--camera", s(&cam), "--out", s(&frames)]),
        &["--force"],
    );

    let out = tmp.path().join("recon");
    let frame_files = tmp.path().join("rgb");
    std::fs::create_dir(&frame_files).unwrap();
    for k in 0..3 {
        let name = format!("frame_{k:05}.png");
        std::fs::copy(frames.join(&name), frame_files.join(&name)).unwrap();
    }
    let (ok, text) = run(&[
        "reconstruct",
        "--frames",
        s(&frame_files),
        "--camera",
        s(&cam),
        "--scene",
        "falling_block",
        "--depth",
        s(&frames.join("depth")),
        "--background",
        s(&frames.join("background/background.png")),
        "--no-mls",
        "--no-outlier",
        "--out",
        s(&out),
    ]);
    assert!(ok, "{text}");
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames_written"], 3);
    assert!(out.join("boundary.ply").is_file());
    assert!(out.join("masks/mask_00002.png").is_file());
    let mut counts = Vec::new();
    for k in 0..3 {
        let rec = read_ply(&out.join(format!("fluid_{k:05}.ply")));
        let truth = read_ply(&sim.join(format!("fluid_{k:05}.ply")));
        counts.push(rec.len());
        // Within one spacing (0.05 m): the RMS nearest-neighbour distance of each direction
        // of eq. 13 below 2r, i.e. CD < 2·(2r)².
        let cd = rivulet_vision::metrics::chamfer(&rec, &truth);
        assert!(cd < 2.0 * 0.05f64.powi(2), "frame {k}: CD {cd}");
        assert_eq!(rec.len(), truth.len());
    }
    assert!(counts.windows(2).all(|w| w[0] == w[1]));
}

/// Asserts that a run failed and that its message holds every needle.
fn fails_with((ok, text): (bool, String), needles: &[&str]) {
    assert!(!ok, "{text}");
    for n in needles {
        assert!(text.contains(n), "no {n:?} in: {text}");
    }
}

/// `rivulet reconstruct --frames FRAMES --camera CAM --out OUT`.
fn reconstruct(frames: &Path, cam: &Path, out: &Path) -> (bool, String) {
    run(&[
        "reconstruct",
        "--frames",
        s(frames),
        "--camera",
        s(cam),
        "--out",
        s(out),
    ])
}

#[test]
fn reconstruct_bad_input_names_the_file() {
    let tmp = tempfile::tempdir().unwrap();
    let cam = small_camera(tmp.path());
    let dir = tmp.path();
    let out = |n: &str| dir.join(n);

    // Missing frames folder.
    let missing = dir.join("nope");
    fails_with(reconstruct(&missing, &cam, &out("o1")), &["nope"]);

    // An unreadable frame.
    let bad = dir.join("bad");
    std::fs::create_dir(&bad).unwrap();
    std::fs::write(bad.join("frame_00000.png"), b"not a png").unwrap();
    fails_with(reconstruct(&bad, &cam, &out("o2")), &["frame_00000.png"]);

    // Frames of different sizes.
    let mixed = dir.join("mixed");
    std::fs::create_dir(&mixed).unwrap();
    image::RgbImage::new(320, 240)
        .save(mixed.join("a.png"))
        .unwrap();
    image::RgbImage::new(100, 80)
        .save(mixed.join("b.png"))
        .unwrap();
    fails_with(reconstruct(&mixed, &cam, &out("o3")), &["b.png", "differ"]);

    // A camera file with a missing field.
    let cam_bad = dir.join("cam_bad.toml");
    std::fs::write(
        &cam_bad,
        std::fs::read_to_string(&cam)
            .unwrap()
            .replace("fov_y_deg = 40.0\n", ""),
    )
    .unwrap();
    fails_with(
        reconstruct(&mixed, &cam_bad, &out("o4")),
        &["cam_bad.toml", "fov_y_deg"],
    );

    // A camera that looks away from the scene's container: refused before any frame,
    // naming the camera file.
    let away = dir.join("away.toml");
    std::fs::write(
        &away,
        std::fs::read_to_string(&cam)
            .unwrap()
            .replace("look_at = [1.0, 0.8, 1.0]", "look_at = [1.0, 1.5, 9.0]"),
    )
    .unwrap();
    let (ok, text) = run(&[
        "reconstruct",
        "--frames",
        s(&mixed),
        "--camera",
        s(&away),
        "--scene",
        "falling_block",
        "--out",
        s(&out("o4b")),
    ]);
    fails_with(
        (ok, text),
        &["away.toml", "does not contain the scene's container"],
    );

    // A learned-reconstruction model of the wrong kind: refused, naming the file.
    let junk = dir.join("junk.safetensors");
    std::fs::write(&junk, b"not a model").unwrap();
    let cconv_model =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/cconv_next.safetensors");
    for (model, out_dir, expected) in [
        (&junk, "o4c", ["junk.safetensors", "not a safetensors"]),
        (
            &cconv_model,
            "o4d",
            ["cconv_next.safetensors", "not a reconstruction depth model"],
        ),
    ] {
        let (ok, text) = run(&[
            "reconstruct",
            "--frames",
            s(&mixed),
            "--camera",
            s(&cam),
            "--recon",
            "learned",
            "--recon-model",
            s(model),
            "--out",
            s(&out(out_dir)),
        ]);
        fails_with((ok, text), &expected);
    }
    // A segmentation model of the wrong kind (the shipped depth model): refused, naming it.
    let depth_model =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models/recon_depth.safetensors");
    let (ok, text) = run(&[
        "reconstruct",
        "--frames",
        s(&mixed),
        "--camera",
        s(&cam),
        "--segment",
        "learned",
        "--segment-model",
        s(&depth_model),
        "--out",
        s(&out("o4e")),
    ]);
    fails_with(
        (ok, text),
        &["recon_depth.safetensors", "not a segmentation model"],
    );

    // A frame without fluid: stop, or skip when asked.
    let plain = dir.join("plain");
    std::fs::create_dir(&plain).unwrap();
    let grey = image::RgbImage::from_pixel(320, 240, image::Rgb([128, 128, 128]));
    grey.save(plain.join("frame_00000.png")).unwrap();
    let plate = dir.join("plate.png");
    grey.save(&plate).unwrap();
    let with = |more: &[&str]| {
        let mut a = vec![
            "reconstruct",
            "--frames",
            s(&plain),
            "--camera",
            s(&cam),
            "--background",
            s(&plate),
        ];
        a.extend_from_slice(more);
        run(&a)
    };
    fails_with(
        with(&["--out", s(&out("o5"))]),
        &["frame_00000.png", "no fluid"],
    );
    let (ok, text) = with(&["--out", s(&out("o6")), "--skip-empty"]);
    assert!(ok, "{text}");
    assert!(text.contains("skipped"), "{text}");

    // Depth frames that do not match the colour frames: count, then size, then bit depth.
    let depth = dir.join("depth");
    std::fs::create_dir(&depth).unwrap();
    fails_with(
        with(&["--depth", s(&depth), "--out", s(&out("o7"))]),
        &["depth"],
    );
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(100, 80)
        .save(depth.join("depth_00000.png"))
        .unwrap();
    fails_with(
        with(&["--depth", s(&depth), "--out", s(&out("o8"))]),
        &["depth_00000.png", "100×80"],
    );
    image::GrayImage::new(320, 240)
        .save(depth.join("depth_00000.png"))
        .unwrap();
    fails_with(
        with(&["--depth", s(&depth), "--out", s(&out("o9"))]),
        &["16-bit"],
    );
}

#[test]
fn video_output_needs_ffmpeg() {
    let tmp = tempfile::tempdir().unwrap();
    let (sim, frames, cam) = rendered(tmp.path());
    let mp4 = tmp.path().join("out.mp4");
    let (ok, text) = run(&[
        "render",
        s(&sim),
        "--camera",
        s(&cam),
        "--out",
        s(&tmp.path().join("f2")),
        "--video",
        s(&mp4),
    ]);
    assert!(ok, "{text}");
    let have_ffmpeg = Command::new("ffmpeg").arg("-version").output().is_ok();
    if have_ffmpeg {
        assert!(mp4.is_file(), "{text}");
        // And back: reconstruct from the video.
        let (ok, text) = run(&[
            "reconstruct",
            "--video",
            s(&mp4),
            "--camera",
            s(&cam),
            "--scene",
            "falling_block",
            // Three frames of a slowly falling block: the median is not a background.
            "--background",
            s(&frames.join("background/background.png")),
            "--out",
            s(&tmp.path().join("r")),
        ]);
        assert!(ok, "{text}");
        assert!(tmp.path().join("r/fluid_00002.ply").is_file());
    } else {
        eprintln!("note: ffmpeg is not installed; checking the message instead of the MP4");
        assert!(text.contains("ffmpeg is not installed"), "{text}");
        fails_with(
            run(&[
                "reconstruct",
                "--video",
                s(&mp4),
                "--camera",
                s(&cam),
                "--out",
                s(&tmp.path().join("r")),
            ]),
            &["out.mp4"],
        );
    }
}

#[test]
fn eval_recon_reports_every_row() {
    let tmp = tempfile::tempdir().unwrap();
    let json = tmp.path().join("t1.json");
    let (ok, text) = run(&[
        "eval-recon",
        "--shape",
        "falling_block",
        "--seconds",
        "0.1",
        "--work",
        s(&tmp.path().join("w")),
        "--json",
        s(&json),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("| falling_block | raw |"), "{text}");
    let rows: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    let rows = rows.as_array().unwrap();
    // Inflation ×3, depth-given, lattice floor, learned ×2.
    assert_eq!(rows.len(), 7);
    for r in rows {
        assert!(r["chamfer_m2"].as_f64().unwrap().is_finite());
        if r["row"] != "lattice floor" {
            assert!(r["emd_m"].as_f64().unwrap() > 0.0, "{r}");
        }
        assert!(r["mask_iou"].as_f64().unwrap() > 0.9, "{r}");
    }
}

/// A solids-only scene (no `duration`, no `[[fluid]]`) is valid for `reconstruct`, and a
/// stated particle count that the silhouettes cannot give does not end the run: every
/// frame is reconstructed as well as it can be and flagged.
#[test]
fn unreachable_count_is_flagged_not_fatal_with_a_solids_only_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let (_sim, frames, cam) = rendered(tmp.path());
    let scene = tmp.path().join("solids.toml");
    std::fs::write(
        &scene,
        "[container]\nshape = \"box\"\nmin = [0, 0, 0]\nmax = [2, 2, 2]\n",
    )
    .unwrap();
    let rgb = tmp.path().join("rgb");
    copy_frames(&frames, &rgb, 3);
    let out = tmp.path().join("recon");
    let (ok, text) = run(&[
        "reconstruct",
        "--frames",
        s(&rgb),
        "--camera",
        s(&cam),
        "--scene",
        s(&scene),
        "--background",
        s(&frames.join("background/background.png")),
        "--masks",
        s(&frames.join("masks")),
        "--count",
        "20000",
        "--max-inflation",
        "1.0",
        "--out",
        s(&out),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("warning") && text.contains("flagged"),
        "{text}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["frames_written"], 3);
    assert_eq!(summary["flagged"].as_array().unwrap().len(), 3, "{summary}");
    for k in 0..3 {
        let rec = read_ply(&out.join(format!("fluid_{k:05}.ply")));
        assert_eq!(rec.len(), 20000);
        // Still inside the container.
        assert!(rec
            .iter()
            .all(|p| p.cmpge(Vec3::ZERO).all() && p.cmple(Vec3::splat(2.0)).all()));
    }
}

/// A frame whose silhouette gives not one lattice site, even inflated (here one stray
/// pixel in the image corner, outside the container), does not stop the reconstruction:
/// it repeats the previous frame's particles and is flagged.
#[test]
fn a_frame_without_any_site_repeats_the_previous_one() {
    let tmp = tempfile::tempdir().unwrap();
    let (_sim, frames, cam) = rendered(tmp.path());
    let masks = tmp.path().join("masks");
    std::fs::create_dir(&masks).unwrap();
    for k in 0..3 {
        let name = format!("mask_{k:05}.png");
        std::fs::copy(frames.join("masks").join(&name), masks.join(&name)).unwrap();
    }
    let mut stray = image::GrayImage::new(320, 240);
    stray.put_pixel(0, 0, image::Luma([255]));
    stray.save(masks.join("mask_00001.png")).unwrap();
    let rgb = tmp.path().join("rgb");
    copy_frames(&frames, &rgb, 3);
    let out = tmp.path().join("recon");
    let (ok, text) = run(&[
        "reconstruct",
        "--frames",
        s(&rgb),
        "--camera",
        s(&cam),
        "--scene",
        "falling_block",
        "--masks",
        s(&masks),
        "--out",
        s(&out),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("repeated the previous frame's particles"),
        "{text}"
    );
    let summary: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    let flagged: Vec<u64> = summary["flagged"]
        .as_array()
        .unwrap()
        .iter()
        .map(|f| f["frame"].as_u64().unwrap())
        .collect();
    assert_eq!(flagged, vec![1], "{summary}");
    assert_eq!(
        read_ply(&out.join("fluid_00001.ply")),
        read_ply(&out.join("fluid_00000.ply"))
    );
}

/// `train-segment` trains either network; `--segment-model` takes the file, or several,
/// comma-separated, averaged; a wrong crop side is refused.
#[test]
fn train_segment_then_segment_with_the_model_and_an_ensemble() {
    let tmp = tempfile::tempdir().unwrap();
    let clip =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../bench/pathtraced/clips/opaque_wedge");
    let unet = tmp.path().join("unet.safetensors");
    let pixel = tmp.path().join("pixel.safetensors");
    let (ok, text) = run(&[
        "train-segment",
        "--clips",
        s(&clip),
        "--iterations",
        "3",
        "--batch",
        "2",
        "--crop",
        "32",
        "--out",
        s(&unet),
    ]);
    assert!(
        ok && text.contains("3 iterations of 2 crops of 20 frames"),
        "{text}"
    );
    // Its checkpoint is kept beside it; there is none to resume for another output.
    assert!(tmp.path().join("unet.safetensors.checkpoint").is_file());
    fails_with(
        run(&[
            "train-segment",
            "--clips",
            s(&clip),
            "--iterations",
            "3",
            "--resume",
            "--out",
            s(&tmp.path().join("other.safetensors")),
        ]),
        &["other.safetensors.checkpoint", "no checkpoint to resume"],
    );
    let (ok, text) = run(&[
        "train-segment",
        "--network",
        "pixel",
        "--clips",
        s(&clip),
        "--iterations",
        "20",
        "--out",
        s(&pixel),
    ]);
    assert!(ok && text.contains("cross-entropy"), "{text}");
    // An existing model is not replaced without --force.
    fails_with(
        run(&[
            "train-segment",
            "--clips",
            s(&clip),
            "--iterations",
            "3",
            "--out",
            s(&unet),
        ]),
        &["unet.safetensors", "--force"],
    );
    fails_with(
        run(&[
            "train-segment",
            "--clips",
            s(&clip),
            "--iterations",
            "3",
            "--crop",
            "30",
            "--out",
            s(&tmp.path().join("x.safetensors")),
        ]),
        &["crop side 30"],
    );
    // Both files are segmentation models of their kind.
    for m in [&unet, &pixel] {
        rivulet_vision::segment::load_segmenter(m).unwrap();
    }
    // The shipped files by name, alone and averaged (three steps of training see nothing
    // yet): the average is what `default` is.
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    let unet_file = models.join("segment_unet.safetensors");
    let both = format!(
        "{},{}",
        s(&unet_file),
        s(&models.join("segment.safetensors"))
    );
    let mut iou = Vec::new();
    for (model, name) in [(s(&unet_file), "u"), (both.as_str(), "e"), ("default", "d")] {
        let json = tmp.path().join(format!("{name}.json"));
        let (ok, text) = run(&[
            "eval-recon",
            "--clips",
            s(&clip),
            "--segment",
            "learned",
            "--segment-model",
            model,
            "--no-emd",
            "--no-learned",
            "--work",
            s(&tmp.path().join(name)),
            "--json",
            s(&json),
        ]);
        assert!(ok, "{text}");
        let rows: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        iou.push(rows[0]["mask_iou"].as_f64().unwrap());
    }
    // In-sample (opaque_wedge is a tune clip): measured when written 0.956, 0.953, 0.953.
    assert!(iou[0] > 0.85 && iou[1] > 0.85, "{iou:?}");
    assert_eq!(
        iou[1], iou[2],
        "default is the average of the two shipped models"
    );
}
