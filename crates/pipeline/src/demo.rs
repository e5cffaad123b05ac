//! `rivulet demo`: the whole pipeline on a scene with a known future, as the paper's §4.4
//! case (a cube of liquid falling into a container with obstacles).
//!
//! 1. the reference solver simulates the scene for the observed and the predicted seconds
//!    (`DIR/truth/`, the ground truth);
//! 2. the renderer films the observed seconds (`DIR/video/`, with a clean plate);
//! 3. [`crate::run_pipeline`] reconstructs the video, matches it, fine-tunes, predicts the
//!    rest and compares it with the truth (`DIR/run/`, with `report.html`).

use std::path::{Path, PathBuf};
use std::time::Instant;

use rivulet_particles::FrameFormat;
use rivulet_scene::Scene;
use rivulet_vision::render::{render_frames, Backdrop, RenderJob, SPLAT_SCALE};
use rivulet_vision::sequence::{FrameSource, SequenceParams};
use rivulet_vision::Camera;

use crate::{file_error, run_pipeline, Parameters, PipelineError, Progress, RunSummary};

/// What the demo runs.
#[derive(Clone, Debug)]
pub struct DemoParams {
    /// The demo's folder; the caller has made it ready (empty, locked).
    pub out: PathBuf,
    /// The scene, with its fluid: the truth simulates it; `run` takes its particle count
    /// from the video's frame 0, not from the fluid bodies.
    pub scene: Scene,
    pub camera: Camera,
    /// Seconds filmed, and seconds predicted after them, at 50 fps.
    pub observed_s: f64,
    pub predicted_s: f64,
    pub finetune_iterations: usize,
}

const FPS: f64 = 50.0;

impl DemoParams {
    /// Checks the times before minutes of simulation and rendering.
    pub fn validate(&self) -> Result<(), PipelineError> {
        for (what, s) in [
            ("observed", self.observed_s),
            ("predicted", self.predicted_s),
        ] {
            if !(s.is_finite() && s * FPS >= 2.0 && s <= 60.0) {
                return Err(PipelineError::Invalid(format!(
                    "the {what} time must be between {} and 60 s, got {s}",
                    2.0 / FPS
                )));
            }
        }
        Ok(())
    }
}

/// What [`simulate_and_film`] writes.
pub(crate) struct Filming<'a> {
    /// The simulation folder (`fluid_NNNNN.ply` per frame).
    pub sim: &'a Path,
    /// The frames' folder (`frame_NNNNN.png`, the clean plate in `background/`).
    pub film: &'a Path,
    pub camera: &'a Camera,
    /// Film frames `0..=last` (all when `None`).
    pub last: Option<usize>,
    /// Also true depth and masks.
    pub depth_and_masks: bool,
}

/// Simulates `scene` (its own duration and fps) with the reference solver, then films it:
/// the truth of a scene with a known future. `simulated(t)` after every step. Returns the
/// particle frame files.
pub(crate) fn simulate_and_film(
    scene: &Scene,
    f: &Filming,
    simulated: &mut dyn FnMut(f64),
    warn: &mut dyn FnMut(&str),
) -> Result<Vec<PathBuf>, PipelineError> {
    scene.validate()?;
    scene.validate_simulation()?;
    let built = scene.build()?;
    std::fs::create_dir_all(f.sim).map_err(|e| file_error(f.sim, format!("cannot create: {e}")))?;
    let mut notes = Vec::new();
    rivulet_dataset::simulate_frames(
        rivulet_dataset::FramesJob {
            scene,
            built: &built,
            out: f.sim,
            format: FrameFormat::Ply,
            checkpoint_every: rivulet_dataset::CHECKPOINT_EVERY,
            checkpoint: None,
            started: Instant::now(),
        },
        |line| notes.push(line.to_string()),
        |t, _| simulated(t),
    )
    .map_err(|e| PipelineError::Invalid(format!("{}: the reference solver: {e}", scene.name)))?;
    for n in &notes {
        warn(n);
    }
    let mut files = crate::particle_frames(f.sim)?;
    if let Some(last) = f.last {
        if files.len() <= last {
            return Err(PipelineError::Invalid(format!(
                "{}: the reference solver wrote {} frames, {} are to be filmed",
                scene.name,
                files.len(),
                last + 1
            )));
        }
        files.truncate(last + 1);
    }
    let backdrop = Backdrop::of_scene(f.camera.view(), scene)?;
    render_frames(
        &RenderJob {
            frames: &files,
            backdrop: &backdrop,
            splat_radius: SPLAT_SCALE * scene.solver.particle_radius,
            out: f.film,
            depth: f.depth_and_masks,
            masks: f.depth_and_masks,
        },
        &|| {},
    )?;
    Ok(files)
}

/// Runs the demo (see the module doc) and returns the run's summary.
pub fn run_demo(
    p: &DemoParams,
    progress: &mut dyn FnMut(Progress),
) -> Result<RunSummary, PipelineError> {
    p.validate()?;
    let observed = (p.observed_s * FPS).round() as usize;
    let predicted = (p.predicted_s * FPS).round() as usize;
    let mut scene = p.scene.clone();
    scene.fps = FPS;
    scene.duration = Some((observed + predicted) as f64 / FPS);

    progress(Progress::Stage("simulate the truth, film the video"));
    let camera_path = p.out.join("camera.toml");
    std::fs::create_dir_all(&p.out)
        .map_err(|e| file_error(&p.out, format!("cannot create: {e}")))?;
    rivulet_particles::atomic_write(&camera_path, |w| w.write_all(p.camera.to_toml().as_bytes()))
        .map_err(|e| file_error(&camera_path, format!("cannot write: {e}")))?;
    let truth = p.out.join("truth");
    let video = p.out.join("video");
    let total_ms = ((observed + predicted) as f64 / FPS * 1000.0) as usize;
    let mut warnings = Vec::new();
    simulate_and_film(
        &scene,
        &Filming {
            sim: &truth,
            film: &video,
            camera: &p.camera,
            last: Some(observed),
            depth_and_masks: false,
        },
        &mut |t| {
            progress(Progress::Step {
                done: (t * 1000.0).round() as usize,
                total: total_ms,
                message: "ms simulated".into(),
            })
        },
        &mut |w| warnings.push(w.to_string()),
    )?;
    for w in &warnings {
        progress(Progress::Warning(w));
    }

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
