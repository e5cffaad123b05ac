//! `rivulet demo`: the whole pipeline on a scene with a known future, as the paper's §4.4
//! case (a cube of liquid falling into a container with obstacles).
//!
//! 1. the reference solver simulates the scene for the observed and the predicted seconds
//!    (`DIR/truth/`, the ground truth);
//! 2. the renderer films the observed seconds (`DIR/video/`, with a clean plate);
//! 3. [`crate::run_pipeline`] reconstructs the video, matches it, fine-tunes, predicts the
//!    rest and compares it with the truth (`DIR/run/`, with `report.html`).

use std::path::PathBuf;
use std::time::Instant;

use rivulet_particles::FrameFormat;
use rivulet_scene::Scene;
use rivulet_vision::render::{render_frames, Backdrop, RenderJob};
use rivulet_vision::sequence::FrameSource;
use rivulet_vision::sequence::SequenceParams;
use rivulet_vision::Camera;

use crate::{file_error, run_pipeline, Parameters, PipelineError, Progress, RunSummary};

/// What the demo runs.
#[derive(Clone, Debug)]
pub struct DemoParams {
    /// The demo's folder; the caller has made it ready (empty, locked).
    pub out: PathBuf,
    /// The scene, with its fluid: the truth simulates it and `run` sees only its solids.
    pub scene: Scene,
    pub camera: Camera,
    /// Seconds filmed, and seconds predicted after them, at 50 fps.
    pub observed_s: f64,
    pub predicted_s: f64,
    pub finetune_iterations: usize,
}

const FPS: f64 = 50.0;

/// Runs the demo (see the module doc) and returns the run's summary.
pub fn run_demo(
    p: &DemoParams,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary, PipelineError> {
    // Checked before minutes of simulation and rendering.
    for (what, s) in [("observed", p.observed_s), ("predicted", p.predicted_s)] {
        if !(s.is_finite() && s * FPS >= 2.0 && s <= 60.0) {
            return Err(PipelineError::Invalid(format!(
                "the {what} time must be between {} and 60 s, got {s}",
                2.0 / FPS
            )));
        }
    }
    let observed = (p.observed_s * FPS).round() as usize;
    let predicted = (p.predicted_s * FPS).round() as usize;
    let mut scene = p.scene.clone();
    scene.fps = FPS;
    scene.duration = Some((observed + predicted) as f64 / FPS);
    scene.validate()?;
    scene.validate_simulation()?;
    let built = scene.build()?;

    progress(Progress::Stage("simulate the truth"));
    let truth = p.out.join("truth");
    std::fs::create_dir_all(&truth)
        .map_err(|e| file_error(&truth, format!("cannot create: {e}")))?;
    let total_ms = (observed + predicted) as f64 / FPS * 1000.0;
    let mut notes = Vec::new();
    let summary = rivulet_dataset::simulate_frames(
        rivulet_dataset::FramesJob {
            scene: &scene,
            built: &built,
            out: &truth,
            format: FrameFormat::Ply,
            checkpoint_every: rivulet_dataset::CHECKPOINT_EVERY,
            checkpoint: None,
            started: Instant::now(),
        },
        |line| notes.push(line.to_string()),
        |t, _| {
            progress(Progress::Step {
                done: (t * 1000.0).round() as usize,
                total: total_ms as usize,
                message: "ms simulated".into(),
            })
        },
    )
    .map_err(|e| PipelineError::Invalid(format!("demo: the reference solver: {e}")))?;
    for n in &notes {
        progress(Progress::Warning(n));
    }
    if summary.frames < observed + 1 {
        return Err(PipelineError::Invalid(format!(
            "demo: the reference solver stopped after {} frames",
            summary.frames
        )));
    }

    progress(Progress::Stage("film the video"));
    let camera_path = p.out.join("camera.toml");
    rivulet_particles::atomic_write(&camera_path, |w| w.write_all(p.camera.to_toml().as_bytes()))
        .map_err(|e| file_error(&camera_path, format!("cannot write: {e}")))?;
    let video = p.out.join("video");
    let files: Vec<PathBuf> = (0..=observed)
        .map(|k| truth.join(format!("fluid_{k:05}.ply")))
        .collect();
    let backdrop = Backdrop::of_scene(p.camera.view(), &scene)?;
    render_frames(
        &RenderJob {
            frames: &files,
            backdrop: &backdrop,
            splat_radius: 1.5 * scene.solver.particle_radius,
            out: &video,
            depth: false,
            masks: false,
        },
        &|| {},
    )?;

    let mut reconstruct = SequenceParams::new(
        FrameSource::Dir(video.clone()),
        p.camera.clone(),
        Some(scene.clone()),
    )?;
    reconstruct.background = Some(video.join("background").join("background.png"));
    let mut params = Parameters::new(p.out.join("run"), scene, reconstruct);
    params.finetune.iterations = p.finetune_iterations;
    params.predict.frames = predicted;
    // Meshes for Blender, Houdini or ParaView beside the predicted particles.
    params.predict.surface = Some(Default::default());
    params.report.truth = Some(truth);
    run_pipeline(&params, progress)
}
