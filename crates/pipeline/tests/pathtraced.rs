//! `rivulet eval-recon --clips` on a committed path-traced clip (Blender Cycles, opaque
//! honey-coloured liquid; `bench/pathtraced/make_clips.py`), and a broken clip refused.

use std::path::{Path, PathBuf};

use rivulet_pipeline::recon_eval::{eval_recon, EvalReconParams};
use rivulet_vision::learned::DepthNet;
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::segment::SegmentOptions;
use rivulet_vision::Camera;

fn clip(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../bench/pathtraced/clips")
        .join(name)
}

fn params(clips: Vec<PathBuf>, work: &Path) -> EvalReconParams {
    EvalReconParams {
        scenes: Vec::new(),
        seconds: 0.0,
        fps: 50.0,
        camera: Camera::load(&clip("opaque_wedge").join("camera.toml")).unwrap(),
        work: work.to_path_buf(),
        pictures: Some(work.join("pictures")),
        mls_radius: None,
        mls_surface_only: None,
        outlier: OutlierOptions::default(),
        emd: false,
        clips,
        segment: SegmentOptions::default(),
        learned: Some(DepthNet::shipped()),
    }
}

#[test]
fn a_path_traced_clip_is_scored_against_its_truth() {
    let work = tempfile::tempdir().unwrap();
    let rows = eval_recon(&params(vec![clip("opaque_wedge")], work.path())).unwrap();
    let row = |name: &str| rows.iter().find(|r| r.row == name).unwrap();
    assert_eq!(rows.len(), 7);
    assert!(rows
        .iter()
        .all(|r| r.shape == "opaque_wedge" && r.frames == 20));
    assert_eq!(row("raw").particles, 1056);
    // Measured when written: IoU 0.92; CD raw 22.7e-3, depth-given 2.8e-3, floor 0.58e-3.
    assert!(row("raw").mask_iou > 0.85, "{}", row("raw").mask_iou);
    assert!(row("depth-given").chamfer_m2 < 0.5 * row("raw").chamfer_m2);
    assert!(row("lattice floor").chamfer_m2 < row("depth-given").chamfer_m2);
    assert!(rows
        .iter()
        .all(|r| r.chamfer_m2.is_finite() && r.empty_frames == 0));
    assert!(work.path().join("pictures/opaque_wedge.png").exists());
}

#[test]
fn a_clip_whose_truth_does_not_match_its_frames_is_refused_naming_it() {
    let work = tempfile::tempdir().unwrap();
    let broken = work.path().join("broken");
    let src = clip("opaque_wedge");
    for sub in ["", "background", "masks", "depth", "truth"] {
        std::fs::create_dir_all(broken.join(sub)).unwrap();
        for e in std::fs::read_dir(src.join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                std::fs::copy(e.path(), broken.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    std::fs::remove_file(broken.join("truth/fluid_00019.ply")).unwrap();
    let err = eval_recon(&params(vec![broken.clone()], work.path()))
        .unwrap_err()
        .to_string();
    assert!(err.contains("broken"), "{err}");
    assert!(
        err.contains("20 frames but 19 true particle frames"),
        "{err}"
    );
}

#[test]
fn reconstruct_with_the_learned_depth_keeps_the_count_on_every_frame() {
    use rivulet_vision::sequence::{reconstruct_sequence, FrameSource, SequenceParams};
    let dir = clip("opaque_wedge");
    let scene = rivulet_scene::Scene::load(&dir.join("scene.toml")).unwrap();
    let camera = Camera::load(&dir.join("camera.toml")).unwrap();
    let mut p = SequenceParams::new(FrameSource::Dir(dir.clone()), camera, Some(scene)).unwrap();
    p.background = Some(dir.join("background/background.png"));
    p.count = Some(1056);
    p.learned_depth = Some(DepthNet::shipped());
    let out = tempfile::tempdir().unwrap();
    let summary = reconstruct_sequence(&p, out.path(), |_| {}).unwrap();
    assert!(summary.learned_depth && !summary.depth_given);
    assert_eq!(summary.frames_written, 20);
    for k in 0..20 {
        let set = rivulet_particles::read_particles(&out.path().join(format!("fluid_{k:05}.ply")))
            .unwrap();
        assert_eq!(set.positions.len(), 1056);
        assert!(set.positions.iter().flatten().all(|c| c.is_finite()));
    }
}

#[test]
fn frames_without_fluid_at_the_start_and_in_the_middle_are_flagged_not_fatal() {
    use rivulet_vision::sequence::{
        reconstruct_sequence, EmptyFrames, FrameSource, SequenceParams,
    };
    let src = clip("opaque_wedge");
    let work = tempfile::tempdir().unwrap();
    let frames = work.path().join("frames");
    std::fs::create_dir_all(&frames).unwrap();
    let plate = src.join("background/background.png");
    for k in 0..6 {
        // Frames 0, 1 and 4 show only the background, as clear water against a flat wall
        // can.
        let from = if k == 0 || k == 1 || k == 4 {
            plate.clone()
        } else {
            src.join(format!("frame_{k:05}.png"))
        };
        std::fs::copy(from, frames.join(format!("frame_{k:05}.png"))).unwrap();
    }
    let scene = rivulet_scene::Scene::load(&src.join("scene.toml")).unwrap();
    let camera = Camera::load(&src.join("camera.toml")).unwrap();
    let mut p = SequenceParams::new(FrameSource::Dir(frames), camera, Some(scene)).unwrap();
    p.background = Some(plate);
    p.count = Some(1056);
    p.empty = EmptyFrames::Repeat;
    let out = work.path().join("out");
    std::fs::create_dir_all(&out).unwrap();
    let summary = reconstruct_sequence(&p, &out, |_| {}).unwrap();
    assert_eq!(summary.frames_written, 6);
    let flagged: Vec<usize> = summary.flagged.iter().map(|f| f.frame).collect();
    assert_eq!(flagged, [0, 1, 4], "{:?}", summary.flagged);
    // Frame 0 takes frame 2's particles; frame 1 then repeats frame 0's.
    let reason = |i: usize| summary.flagged[i].reason.as_str();
    assert!(
        reason(0).contains("frame 2, the first that shows fluid"),
        "{}",
        reason(0)
    );
    assert!(reason(1).contains("previous frame"), "{}", reason(1));
    assert!(reason(2).contains("previous frame"), "{}", reason(2));
    let read = |k: usize| {
        rivulet_particles::read_particles(&out.join(format!("fluid_{k:05}.ply")))
            .unwrap()
            .positions
    };
    for k in 0..6 {
        assert_eq!(read(k).len(), 1056);
    }
    assert_eq!(read(0), read(2));
    assert_eq!(read(1), read(2));
    assert_eq!(read(4), read(3));
}

#[test]
fn the_segmenter_trains_deterministically_records_its_data_and_refuses_a_clip_without_masks() {
    use rivulet_pipeline::recon_train::train_segmenter;
    use rivulet_vision::segment_net::TrainOptions;
    let opts = TrainOptions {
        iterations: 60,
        batch: 256,
        ..Default::default()
    };
    let clips = vec![clip("opaque_wedge")];
    let (a, log) = train_segmenter(&clips, &opts, |_, _| {}).unwrap();
    let (b, _) = train_segmenter(&clips, &opts, |_, _| {}).unwrap();
    assert!(
        a.w == b.w && a.b == b.b && a.mean == b.mean && a.scale == b.scale,
        "the same seed gives the same weights"
    );
    assert_eq!(log.last().unwrap().iteration, 60);
    assert_eq!(a.metadata["frames"], "20");
    assert_eq!(a.metadata["pixels"], "40000");
    assert_eq!(a.metadata["clips"], "opaque_wedge");
    assert_eq!(a.metadata["data_sha256"].len(), 64);
    // A clip with one mask too few is refused, naming it.
    let work = tempfile::tempdir().unwrap();
    let broken = work.path().join("no_masks");
    for sub in ["", "background", "masks", "truth"] {
        std::fs::create_dir_all(broken.join(sub)).unwrap();
        for e in std::fs::read_dir(clip("opaque_wedge").join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                std::fs::copy(e.path(), broken.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    std::fs::remove_file(broken.join("masks/mask_00007.png")).unwrap();
    let err = train_segmenter(&[broken], &opts, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("no_masks") && err.contains("19 masks"),
        "{err}"
    );
}

#[test]
fn the_convolutional_segmenter_trains_deterministically_and_records_its_data() {
    use rivulet_pipeline::recon_train::train_unet_segmenter;
    use rivulet_vision::segment_unet::TrainOptions;
    let opts = TrainOptions {
        iterations: 4,
        batch: 2,
        crop: 32,
        ..Default::default()
    };
    let clips = vec![clip("opaque_wedge")];
    let (a, log) = train_unet_segmenter(&clips, &opts, None, |_, _| {}).unwrap();
    let one = rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap();
    let (b, _) = one
        .install(|| train_unet_segmenter(&clips, &opts, None, |_, _| {}))
        .unwrap();
    assert!(
        a.layers == b.layers,
        "the same seed gives the same weights on any thread count"
    );
    assert_eq!(log.last().unwrap().iteration, 4);
    assert_eq!(a.metadata["frames"], "20");
    assert_eq!(a.metadata["crop"], "32");
    assert_eq!(a.metadata["clips"], "opaque_wedge");
    assert_eq!(a.metadata["data_sha256"].len(), 64);
    // A clip whose plate has another size than its frames is refused, naming the frame.
    let work = tempfile::tempdir().unwrap();
    let broken = work.path().join("small_plate");
    for sub in ["", "background", "masks"] {
        std::fs::create_dir_all(broken.join(sub)).unwrap();
        for e in std::fs::read_dir(clip("opaque_wedge").join(sub)).unwrap() {
            let e = e.unwrap();
            if e.file_type().unwrap().is_file() {
                std::fs::copy(e.path(), broken.join(sub).join(e.file_name())).unwrap();
            }
        }
    }
    image::RgbImage::new(64, 48)
        .save(broken.join("background/background.png"))
        .unwrap();
    let err = train_unet_segmenter(&[broken], &opts, None, |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("frame_00000.png") && err.contains("differ in size"),
        "{err}"
    );
}
