//! The pipeline end to end on a tiny scene (a 0.3 m block of water falling in a 1 m box,
//! six frames), its resume, and the bad inputs that must fail before any long work.

use std::path::{Path, PathBuf};

use glam::Vec3;
use rivulet_particles::{FrameFormat, ParticleSet};
use rivulet_pipeline::{
    run_pipeline, FinetuneParams, Parameters, PipelineError, PredictParams, Progress, ReportParams,
    VelocityParams,
};
use rivulet_scene::Scene;
use rivulet_vision::mls::MlsOptions;
use rivulet_vision::outlier::OutlierOptions;
use rivulet_vision::pipeline::Refine;
use rivulet_vision::reconstruct::ReconstructOptions;
use rivulet_vision::render::{Backdrop, Solid};
use rivulet_vision::segment::SegmentOptions;
use rivulet_vision::sequence::{EmptyFrames, FrameSource, SequenceParams};
use rivulet_vision::Camera;

const SCENE: &str = r#"
duration = 0.1
fps = 50
[container]
shape = "box"
min = [0, 0, 0]
max = [1, 1, 1]
[[fluid]]
shape = "box"
size = [0.3, 0.3, 0.3]
position = [0.5, 0.6, 0.5]
"#;

/// The same solids without the fluid and duration: what `run` takes.
const SOLIDS: &str = r#"
[container]
shape = "box"
min = [0, 0, 0]
max = [1, 1, 1]
"#;

const CAMERA: &str = "position = [0.5, 0.7, 3.0]\nlook_at = [0.5, 0.5, 0.5]\nup = [0.0, 1.0, 0.0]\nfov_y_deg = 30.0\nwidth = 240\nheight = 180\n";

struct Fixture {
    _tmp: tempfile::TempDir,
    root: PathBuf,
    frames: PathBuf,
    truth: PathBuf,
    plate: PathBuf,
}

/// Simulates the block for `n` frames, writes the truth as PLY and films it.
fn fixture(n: usize) -> Fixture {
    let tmp = tempfile::tempdir().unwrap();
    let root = tmp.path().to_path_buf();
    let mut scene = Scene::from_toml(SCENE, &root.join("scene.toml")).unwrap();
    scene.duration = Some((n - 1) as f64 / 50.0);
    let record = rivulet_dataset::simulate_record(&scene, |_| {}).unwrap();
    assert_eq!(record.frames, n);
    let truth = root.join("truth");
    std::fs::create_dir(&truth).unwrap();
    let camera = Camera::from_toml(CAMERA, Path::new("camera.toml")).unwrap();
    let (meshes, bounds) = scene.meshes().unwrap();
    let solids: Vec<Solid> = meshes
        .iter()
        .map(|(w, m)| Solid {
            mesh: m,
            container: w == "[container]",
        })
        .collect();
    let bd = Backdrop::new(camera.view(), &solids, bounds.0.y);
    let frames = root.join("frames");
    std::fs::create_dir(&frames).unwrap();
    for k in 0..n {
        let x = record.frame_positions(k).to_vec();
        rivulet_particles::formats::ply::write(
            &truth.join(format!("fluid_{k:05}.ply")),
            &ParticleSet {
                positions: x.clone(),
                velocities: Some(record.frame_velocities(k).to_vec()),
                density: None,
                viscosity: None,
            },
        )
        .unwrap();
        let f = bd.render(&x, 1.5 * 0.025);
        f.rgb
            .save(frames.join(format!("frame_{k:05}.png")))
            .unwrap();
    }
    let plate = root.join("plate.png");
    bd.render(&[], 0.0375).rgb.save(&plate).unwrap();
    Fixture {
        _tmp: tmp,
        root,
        frames,
        truth,
        plate,
    }
}

fn parameters(fx: &Fixture, solids: &str, out: &str) -> Parameters {
    let scene = Scene::from_toml(solids, &fx.root.join("solids.toml")).unwrap();
    let camera = Camera::from_toml(CAMERA, Path::new("camera.toml")).unwrap();
    let view = camera.view();
    let r = 0.025;
    Parameters {
        out: fx.root.join(out),
        reconstruct: SequenceParams {
            frames: FrameSource::Dir(fx.frames.clone()),
            scene: Some(scene.clone()),
            depth: None,
            masks: None,
            background: Some(fx.plate.clone()),
            recon: ReconstructOptions {
                radius: r,
                mid_depth: view.depth_of(Vec3::from(camera.look_at)),
                max_inflation: 3.0,
                bounds: Some(scene.build_boundary().unwrap().bounds),
            },
            segment: SegmentOptions::default(),
            refine: Refine {
                mls: Some(MlsOptions::for_radius(r)),
                outlier: Some(OutlierOptions {
                    mean_k: 16,
                    std_mul: 1.0,
                }),
            },
            camera,
            count: None,
            empty: EmptyFrames::Repeat,
            learned_depth: None,
            min_frames: 2,
            resume: false,
        },
        scene,
        velocity: VelocityParams::default(),
        finetune: FinetuneParams {
            iterations: 2,
            ..Default::default()
        },
        predict: PredictParams {
            model: "default".into(),
            frames: 3,
            format: FrameFormat::Ply,
            project_boundary: false,
            constrain: false,
            max_speed: 200.0,
            viscosity: 0.01,
            surface: Some(rivulet_geometry::SurfaceOptions::default()),
        },
        report: ReportParams {
            truth: Some(fx.truth.clone()),
            previews: 2,
        },
        resume: false,
    }
}

fn events(
    p: &Parameters,
) -> (
    Result<rivulet_pipeline::RunSummary, PipelineError>,
    Vec<String>,
) {
    let mut log = Vec::new();
    let r = run_pipeline(p, &mut |e| match e {
        Progress::Stage(s) => log.push(format!("stage {s}")),
        Progress::Resumed(s) => log.push(format!("resumed {s}")),
        Progress::Warning(w) => log.push(format!("warning {w}")),
        Progress::Step { .. } => {}
    });
    (r, log)
}

#[test]
fn tiny_scene_runs_end_to_end_and_resumes() {
    let fx = fixture(6);
    let p = parameters(&fx, SOLIDS, "run");
    let (r, log) = events(&p);
    let s = r.unwrap();
    let out = &p.out;
    // The documented layout.
    for f in [
        "reconstruction/fluid_00005.ply",
        "reconstruction/masks/mask_00000.png",
        "velocity/fluid_00005.ply",
        "finetune/model.safetensors",
        "prediction/fluid_00000.ply",
        "prediction/fluid_00003.ply",
        "prediction/surface_00000.obj",
        "prediction/surface_00003.obj",
        "report.html",
        "summary.json",
        "parameters.txt",
    ] {
        assert!(out.join(f).is_file(), "{f} missing; log {log:?}");
    }
    assert_eq!((s.frames_observed, s.prediction.frames), (6, 3));
    // A closed surface mesh of every predicted frame, around its particles.
    assert_eq!(s.prediction.surface_meshes, 4);
    let obj = out.join("prediction/surface_00003.obj");
    let mesh = rivulet_geometry::TriMesh::load_obj(&obj).unwrap();
    mesh.check_closed("the predicted surface").unwrap();
    let (lo, hi) = mesh.aabb();
    let frame = rivulet_particles::read_particles(&out.join("prediction/fluid_00003.ply")).unwrap();
    for q in &frame.positions {
        let q = Vec3::from(*q);
        assert!(
            q.cmpge(lo).all() && q.cmple(hi).all(),
            "{q} outside the mesh's box"
        );
    }
    assert_eq!(s.finetune.iterations, 2);
    assert_eq!(s.finetune.loss.len(), 2);
    // Frame 0 of the prediction is the last observed frame, with its velocities.
    let last = rivulet_particles::read_particles(&out.join("velocity/fluid_00005.ply")).unwrap();
    let p0 = rivulet_particles::read_particles(&out.join("prediction/fluid_00000.ply")).unwrap();
    assert_eq!(p0.len() + s.prediction.dropped_in_solids, last.len());
    if s.prediction.dropped_in_solids == 0 {
        assert_eq!(p0.positions, last.positions);
        assert_eq!(p0.velocities, last.velocities);
    }
    // The block falls: the mean observed velocity points down, at about g·t after 0.1 s.
    let v = last.velocities.unwrap();
    let vy = v.iter().map(|v| v[1]).sum::<f32>() / v.len() as f32;
    assert!((-2.0..-0.4).contains(&vy), "mean vy {vy}");
    // One particle order: consecutive velocity frames match particle by particle within
    // a few spacings (the fluid moves ≈ 2 cm per frame).
    let a = rivulet_particles::read_particles(&out.join("velocity/fluid_00003.ply")).unwrap();
    let b = rivulet_particles::read_particles(&out.join("velocity/fluid_00004.ply")).unwrap();
    let worst = a
        .positions
        .iter()
        .zip(&b.positions)
        .map(|(x, y)| (Vec3::from(*x) - Vec3::from(*y)).length())
        .fold(0.0, f32::max);
    assert!(worst < 0.2, "worst match {worst} m");
    // The truth is compared frame by frame.
    let t = s.truth.as_ref().unwrap();
    assert_eq!(
        t.chamfer_per_frame.len(),
        1,
        "the truth has frames 0..5 only"
    );
    assert_eq!(t.reconstruction_chamfer.len(), 6);
    assert!(
        t.reconstruction_chamfer.iter().all(|c| *c < 0.01),
        "{:?}",
        t.reconstruction_chamfer
    );
    // The report is self-contained: images inline, SVG plots inline, no external links.
    let html = std::fs::read_to_string(out.join("report.html")).unwrap();
    assert!(html.contains("data:image/png;base64,"));
    assert!(html.matches("<svg").count() >= 3);
    assert!(!html.contains("src=\"http") && !html.contains("src=\"/"));
    // Resume: every stage is kept, and the outputs stay.
    let model_before = std::fs::read(out.join("finetune/model.safetensors")).unwrap();
    let mut again = p.clone();
    again.resume = true;
    let (r, log) = events(&again);
    r.unwrap();
    for st in ["reconstruction", "velocity", "finetune", "prediction"] {
        assert!(log.contains(&format!("resumed {st}")), "{log:?}");
    }
    assert_eq!(
        std::fs::read(out.join("finetune/model.safetensors")).unwrap(),
        model_before
    );
    // A stopped run resumes from its last finished stage: remove the prediction's marker.
    std::fs::remove_file(out.join("prediction/done.json")).unwrap();
    let (r, log) = events(&again);
    r.unwrap();
    assert!(log.contains(&"resumed finetune".to_string()), "{log:?}");
    assert!(log.contains(&"stage prediction".to_string()), "{log:?}");
    // VTU frames with a ParaView series, no fine-tuning.
    let mut vtu = parameters(&fx, SOLIDS, "vtu");
    vtu.predict.format = FrameFormat::Vtu;
    vtu.finetune.iterations = 0;
    vtu.finetune.fit_viscosity = Some(rivulet_pipeline::ViscosityFitMethod::Solver);
    vtu.predict.frames = 2;
    let (r, log) = events(&vtu);
    let s = r.unwrap();
    // The solver viscosity fit: its estimate inside its interval, in summary.json, the 9
    // grid values and 2 refinements, and the prediction's viscosity input, clamped to the
    // network's training range.
    let fit = s.finetune.viscosity.as_ref().unwrap();
    assert_eq!(fit.method, rivulet_pipeline::ViscosityFitMethod::Solver);
    let e = fit.viscosity_estimate;
    assert_eq!(s.viscosity_estimate, Some(e));
    let [lo, hi] = s.viscosity_interval.unwrap();
    // At least the validated factor either side of the estimate (the bootstrap of one
    // window has no spread of its own).
    let f = rivulet_pipeline::viscosity::SOLVER_FIT_FACTOR;
    assert!(e / lo >= f * 0.999 && hi / e >= f * 0.999, "{lo} {e} {hi}");
    assert_eq!(fit.curve.len(), rivulet_pipeline::VISCOSITY_GRID.len() + 2);
    assert_eq!(fit.windows, vec![0], "six frames leave one start");
    let (a, b) = rivulet_dataset::random_scene::VISCOSITY_RANGE;
    assert_eq!(fit.network_input, e.clamp(a, b));
    let json = std::fs::read_to_string(vtu.out.join("summary.json")).unwrap();
    assert!(json.contains("\"viscosity_estimate\"") && json.contains("\"viscosity_interval\""));
    let first =
        rivulet_particles::read_particles(&vtu.out.join("finetune/initial_state.ply")).unwrap();
    assert!(first
        .viscosity
        .unwrap()
        .iter()
        .all(|v| (*v as f64 - fit.network_input).abs() < 1e-6));
    assert!(vtu.out.join("prediction/fluid.pvd").is_file(), "{log:?}");
    assert!(vtu.out.join("prediction/fluid_00002.vtu").is_file());
    assert_eq!(s.prediction.frames, 2);
    assert_eq!(s.finetune.model, "default");
    // A stated count the silhouettes cannot give: every frame is flagged, the run goes on.
    let mut many = parameters(&fx, SOLIDS, "many");
    many.reconstruct.count = Some(1500);
    many.reconstruct.recon.max_inflation = 1.0;
    many.finetune.iterations = 0;
    many.finetune.fit_viscosity = Some(rivulet_pipeline::ViscosityFitMethod::Network);
    many.predict.frames = 1;
    let (r, log) = events(&many);
    let s = r.unwrap();
    // The network fit: the grid value of least err_n2, inside its interval.
    let fit = s.finetune.viscosity.as_ref().unwrap();
    let best = fit.curve.iter().min_by(|a, b| a.1.total_cmp(&b.1)).unwrap();
    assert_eq!(s.viscosity_estimate, Some(best.0));
    let [lo, hi] = s.viscosity_interval.unwrap();
    assert!(
        lo <= best.0 && best.0 <= hi && lo < hi,
        "{lo} {} {hi}",
        best.0
    );
    assert_eq!(fit.curve.len(), rivulet_pipeline::VISCOSITY_GRID.len());
    assert_eq!(s.flagged_frames.len(), 6, "{log:?}");
    assert_eq!(s.particles, 1500);
    assert!(
        log.iter().filter(|l| l.starts_with("warning")).count() >= 6,
        "{log:?}"
    );
    let json = std::fs::read_to_string(many.out.join("summary.json")).unwrap();
    assert!(
        json.contains("flagged_frames") && json.contains("lattice sites"),
        "{json}"
    );
    // Other parameters on resume are refused.
    let mut other = again.clone();
    other.predict.frames = 4;
    let (r, _) = events(&other);
    let e = r.unwrap_err().to_string();
    assert!(
        e.contains("parameters.txt") && e.contains("other parameters"),
        "{e}"
    );
}

#[test]
fn bad_inputs_fail_before_any_long_work() {
    let fx = fixture(3);
    // 1. A container that does not hold the reconstructed fluid (in view, beside it).
    let beside = SOLIDS.replace(
        "min = [0, 0, 0]\nmax = [1, 1, 1]",
        "min = [1.2, 0, 0]\nmax = [2, 1, 1]",
    );
    let p = parameters(&fx, &beside, "beside");
    let (r, _) = events(&p);
    let e = r.unwrap_err().to_string();
    assert!(
        e.contains("solids.toml") && e.contains("does not contain the fluid"),
        "{e}"
    );
    assert!(!p.out.join("reconstruction/fluid_00000.ply").exists());
    // Out of the camera's view altogether: refused as such.
    let far = SOLIDS.replace(
        "min = [0, 0, 0]\nmax = [1, 1, 1]",
        "min = [30, 0, 0]\nmax = [31, 1, 1]",
    );
    let p = parameters(&fx, &far, "far");
    let (r, _) = events(&p);
    let e = r.unwrap_err().to_string();
    assert!(e.contains("view does not contain the container"), "{e}");
    assert!(!p.out.join("reconstruction/fluid_00000.ply").exists());

    // 2. A video shorter than two frames.
    let one = fx.root.join("one");
    std::fs::create_dir(&one).unwrap();
    std::fs::copy(
        fx.frames.join("frame_00000.png"),
        one.join("frame_00000.png"),
    )
    .unwrap();
    let mut p = parameters(&fx, SOLIDS, "one");
    p.reconstruct.frames = FrameSource::Dir(one.clone());
    let (r, _) = events(&p);
    let e = r.unwrap_err().to_string();
    assert!(
        e.contains("one") && e.contains("1 frame(s); at least 2"),
        "{e}"
    );

    // 3. A model file of another architecture: its metadata describes other layer widths
    // than its tensors have.
    let m = rivulet_cconv::model::load("default").unwrap();
    let mut info = m.info.clone();
    info.architecture.widths = [32, 32, 3];
    let bad_model = fx.root.join("other.safetensors");
    std::fs::write(
        &bad_model,
        rivulet_cconv::model::encode(&m.net, &info, &[]).unwrap(),
    )
    .unwrap();
    let mut p = parameters(&fx, SOLIDS, "model");
    p.predict.model = bad_model.display().to_string();
    let (r, log) = events(&p);
    let e = r.unwrap_err().to_string();
    assert!(
        e.contains("other.safetensors") && e.contains("wrong architecture"),
        "{e}"
    );
    assert!(log.is_empty(), "no stage may start: {log:?}");

    // 4. A model for another particle radius.
    let mut p = parameters(
        &fx,
        &format!("{SOLIDS}[solver]\nparticle_radius = 0.05\n"),
        "radius",
    );
    p.reconstruct.scene = Some(p.scene.clone());
    let (r, log) = events(&p);
    let e = r.unwrap_err().to_string();
    assert!(e.contains("particle radius"), "{e}");
    assert!(log.is_empty(), "{log:?}");
}

/// `predict` takes a scene that describes only the solids when the fluid comes from a
/// particle file.
#[test]
fn predict_accepts_a_solids_only_scene() {
    use rivulet_learn::predict::{PredictOptions, Prediction};
    let tmp = tempfile::tempdir().unwrap();
    let scene = Scene::from_toml(SOLIDS, &tmp.path().join("solids.toml")).unwrap();
    let init = tmp.path().join("init.ply");
    let mut x = Vec::new();
    for i in 0..5 {
        for j in 0..5 {
            for k in 0..5 {
                // Closer than the rest spacing 2r = 0.05 m: the constraint solve has work.
                x.push([
                    0.4 + 0.042 * i as f32,
                    0.3 + 0.042 * j as f32,
                    0.4 + 0.042 * k as f32,
                ]);
            }
        }
    }
    let n = x.len();
    rivulet_particles::formats::ply::write(
        &init,
        &ParticleSet {
            positions: x,
            velocities: Some(vec![[0.0; 3]; n]),
            density: None,
            viscosity: None,
        },
    )
    .unwrap();
    let options = |model: &str, init: Option<PathBuf>, network_only: bool| PredictOptions {
        model: model.into(),
        init,
        frames: 2,
        project_boundary: false,
        constrain: false,
        method: None,
        constraint_config: None,
        max_speed: 200.0,
        network_only,
    };
    let pred = Prediction::prepare(options("default", Some(init.clone()), false), &scene).unwrap();
    let out = tmp.path().join("out");
    std::fs::create_dir(&out).unwrap();
    let s = pred.run(&out, FrameFormat::Ply, |_, _| {}).unwrap();
    assert_eq!((s.frames, s.particles), (2, n));
    // The network alone: an energy model without its solve is the CConv model of the
    // same weights, frame for frame (an untrained energy model of the shipped CConv
    // network; the shipped default-energy has weights of its own).
    let untrained = tmp.path().join("untrained.safetensors");
    std::fs::write(
        &untrained,
        rivulet_learn::models::untrained_energy_default().unwrap(),
    )
    .unwrap();
    let untrained = untrained.to_str().unwrap().to_string();
    let frame2 = |model: &str, network_only: bool| {
        let pred =
            Prediction::prepare(options(model, Some(init.clone()), network_only), &scene).unwrap();
        let tag = if model == untrained {
            "untrained"
        } else {
            model
        };
        let out = tmp.path().join(format!("{tag}_{network_only}"));
        std::fs::create_dir(&out).unwrap();
        let s = pred.run(&out, FrameFormat::Ply, |_, _| {}).unwrap();
        let x = rivulet_particles::read_particles(&out.join("fluid_00002.ply"))
            .unwrap()
            .positions;
        (x, s.constrain)
    };
    let (alone, solve) = frame2(&untrained, true);
    assert_eq!(solve, None, "the network alone reports no solve");
    assert_eq!(alone, frame2("default-cconv", false).0);
    let (solved, solve) = frame2(&untrained, false);
    assert_eq!(solve.as_deref(), Some("jacobi"));
    assert_ne!(alone, solved, "the solve moved the compressed block");
    // Without --init there is no fluid to predict: a clear error.
    let e = Prediction::prepare(options("default", None, false), &scene)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("no fluid body"), "{e}");
}

#[test]
fn demo_simulates_films_runs_and_compares() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("demo");
    let p = rivulet_pipeline::demo::DemoParams {
        out: out.clone(),
        scene: Scene::from_toml(SCENE, &tmp.path().join("scene.toml")).unwrap(),
        camera: Camera::from_toml(CAMERA, Path::new("camera.toml")).unwrap(),
        observed_s: 0.1,
        predicted_s: 0.06,
        finetune_iterations: 1,
    };
    let mut stages = Vec::new();
    let s = rivulet_pipeline::demo::run_demo(&p, &mut |e| {
        if let Progress::Stage(s) = e {
            stages.push(s.to_string())
        }
    })
    .unwrap();
    assert_eq!(stages[0], "simulate the truth, film the video");
    // The truth covers the observed and predicted frames; the video the observed ones.
    assert!(out.join("truth/fluid_00008.ply").is_file());
    assert!(!out.join("truth/fluid_00009.ply").exists());
    assert!(out.join("video/frame_00005.png").is_file());
    assert!(!out.join("video/frame_00006.png").exists());
    assert!(out.join("video/background/background.png").is_file());
    assert_eq!((s.frames_observed, s.prediction.frames), (6, 3));
    let t = s.truth.as_ref().expect("compared with the truth");
    assert!(t.chamfer_mean.is_finite());
    assert!(out.join("run/report.html").is_file());
    assert!(out.join("run/prediction/surface_00003.obj").is_file());
    // Bad times are refused before any work.
    let mut bad = p.clone();
    bad.out = tmp.path().join("bad");
    bad.predicted_s = 0.0;
    let err = rivulet_pipeline::demo::run_demo(&bad, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("predicted time"), "{err}");
    assert!(!bad.out.exists());
}
