//! A scene simulated into frames with the reference solver: what `rivulet simulate` does
//! (and the demo's ground truth). [`simulate_frames`] writes `boundary.ply`, `scene.toml`,
//! one frame per `1/fps` (PLY, VTU with a `.pvd` series, or BGEO), `checkpoint.json`
//! (atomically, every `checkpoint_every` of wall time and after the last frame) and
//! `summary.json`; from a [`Checkpoint`] it continues bit for bit.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use glam::Vec3;
use rivulet_particles::{FrameFormat, FrameWriter, ParticleSet};
use rivulet_scene::{Scene, SceneParticles};
use rivulet_sph::{run_frames_from, Dfsph, RunError, RunStats};
use serde::Serialize;

use crate::DatasetError;

/// `summary.json` of a simulation.
#[derive(Debug, Serialize)]
pub struct SimulationSummary {
    pub scene: String,
    pub status: String,
    pub fluid_particles: usize,
    pub boundary_particles: usize,
    pub steps: u64,
    pub frames: usize,
    pub simulated_s: f64,
    /// Wall time of the solver steps, frame output excluded.
    pub wall_s: f64,
    /// Wall time of the whole command, scene sampling and output included.
    pub total_wall_s: f64,
    pub ms_per_step: f64,
    pub us_per_particle_step: f64,
    /// wall_s / simulated_s / fluid_particles, in µs: the figure to compare solvers by.
    pub wall_per_sim_s_per_particle_us: f64,
    /// Mean over steps and particles of max(ρ/ρ0 − 1, 0), in percent.
    pub density_error_avg_pct: f64,
    /// Max over steps and particles of max(ρ/ρ0 − 1, 0), in percent.
    pub density_error_max_pct: f64,
    /// Fluid particles outside the container's bounds at the end.
    pub escaped_particles: usize,
    pub threads: usize,
    pub pressure_iterations_avg: f64,
    pub divergence_iterations_avg: f64,
    pub viscosity_iterations_avg: f64,
    pub mean_neighbors: f64,
    pub dropped_in_obstacles: usize,
    pub dropped_too_close: usize,
    pub format: String,
    /// Solver wall time per phase, seconds.
    pub phase_times_s: rivulet_sph::PhaseTimes,
}

/// Writes the scene's solids as Wavefront OBJ meshes in world coordinates, for a renderer
/// or a DCC tool (Blender, Houdini, ParaView): `DIR/container.obj` and
/// `DIR/obstacle_K.obj` and `DIR/boundary_K.obj` (K from 0, in the scene's order), each
/// atomically. Normals face the
/// fluid: inwards for the container, outwards for obstacles. Returns the files written.
pub fn write_solid_meshes(scene: &Scene, dir: &Path) -> Result<Vec<PathBuf>, DatasetError> {
    let (meshes, _) = scene.meshes()?;
    std::fs::create_dir_all(dir).map_err(|e| DatasetError::io(dir, e))?;
    let mut written = Vec::with_capacity(meshes.len());
    for (what, mesh) in &meshes {
        // "[container]" → container.obj, "obstacle[2]" → obstacle_2.obj,
        // "boundary[0]" → boundary_0.obj.
        let stem = what
            .trim_matches(['[', ']'])
            .replace('[', "_")
            .replace(']', "");
        let path = dir.join(format!("{stem}.obj"));
        let text = mesh.to_obj();
        rivulet_particles::atomic_write(&path, |w| w.write_all(text.as_bytes()))
            .map_err(|e| DatasetError::io(&path, e))?;
        written.push(path);
    }
    Ok(written)
}

fn to_set(solver: &Dfsph) -> ParticleSet {
    let arr = |v: Vec<Vec3>| v.into_iter().map(<[f32; 3]>::from).collect();
    ParticleSet {
        positions: arr(solver.positions()),
        velocities: Some(arr(solver.velocities())),
        density: Some(solver.densities()),
        viscosity: None,
    }
}

/// `checkpoint.json` of a simulation: written atomically while it runs, read by `--resume`.
#[derive(Serialize, serde::Deserialize)]
pub struct Checkpoint {
    /// The scene (with its duration), as `scene.toml` holds it.
    pub scene_toml: String,
    pub format: String,
    /// The last frame written; the state is at t = frame / fps.
    pub frame: usize,
    pub stats: RunStats,
    pub state: rivulet_sph::SolverState,
}

impl Checkpoint {
    /// Reads `checkpoint.json`.
    pub fn load(path: &Path) -> Result<Checkpoint, DatasetError> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("no checkpoint to resume from ({e})"),
        })?;
        serde_json::from_str(&text).map_err(|e| DatasetError::Invalid {
            path: path.to_path_buf(),
            message: format!("corrupt checkpoint: {e}"),
        })
    }
}

/// The scene's TOML with its duration left out, to compare a scene with a checkpoint's.
fn scene_without_duration(scene: &Scene) -> String {
    let mut s = scene.clone();
    s.duration = Some(1.0);
    s.to_toml()
}

/// Where a `--resume` of `scene` into `out` continues: the checkpoint, or `None` when a
/// job `started` there (its lock file exists) but was killed before its first checkpoint,
/// so the run starts over in the same folder. Refuses a checkpoint (or, without one, the
/// folder's `scene.toml`) of another scene (only the duration may change) or another
/// frame format, and a folder with neither a checkpoint nor a started job.
pub fn resume_checkpoint(
    out: &Path,
    scene: &Scene,
    format: FrameFormat,
    started: bool,
) -> Result<Option<Checkpoint>, DatasetError> {
    let same_scene = |toml: &str, path: &Path| -> Result<(), DatasetError> {
        let saved = Scene::from_toml(toml, path)?;
        if scene_without_duration(&saved) != scene_without_duration(scene) {
            return Err(DatasetError::invalid(
                path,
                "the earlier run simulated a different scene (only --seconds may change on --resume)",
            ));
        }
        Ok(())
    };
    let checkpoint_path = out.join("checkpoint.json");
    if !checkpoint_path.exists() && started {
        let scene_path = out.join("scene.toml");
        if let Ok(text) = std::fs::read_to_string(&scene_path) {
            same_scene(&text, &scene_path)?;
        }
        return Ok(None);
    }
    let cp = Checkpoint::load(&checkpoint_path)?;
    same_scene(&cp.scene_toml, &checkpoint_path)?;
    if cp.format != format.to_string() {
        return Err(DatasetError::invalid(
            &checkpoint_path,
            format!(
                "the run wrote {} frames; pass --format {}",
                cp.format, cp.format
            ),
        ));
    }
    Ok(Some(cp))
}

/// A checkpoint is written after a frame once this much wall time has passed since the
/// last: `simulate --checkpoint-every`'s default.
pub const CHECKPOINT_EVERY: Duration = Duration::from_secs(20);

/// What [`simulate_frames`] runs: a checked scene, its particles, and where to write.
pub struct FramesJob<'a> {
    pub scene: &'a Scene,
    pub built: &'a SceneParticles,
    pub out: &'a Path,
    pub format: FrameFormat,
    pub checkpoint_every: Duration,
    /// Continue from this checkpoint (its frames are in `out`).
    pub checkpoint: Option<Checkpoint>,
    /// When the command started (for `total_wall_s`).
    pub started: Instant,
}

/// Simulates `job.scene` into `job.out` (see the module doc); `progress` gets the
/// simulated time and the wall seconds so far, `note` a line to show. A blow-up stops the
/// run with an error, after the frames so far and `summary.json` (its status) are written.
pub fn simulate_frames(
    job: FramesJob,
    mut note: impl FnMut(&str),
    mut progress: impl FnMut(f64, f64),
) -> Result<SimulationSummary, DatasetError> {
    let FramesJob {
        scene,
        built,
        out,
        format,
        checkpoint_every,
        checkpoint,
        started,
    } = job;
    let io = |path: &Path| {
        let path = path.to_path_buf();
        move |e| DatasetError::Io { path, source: e }
    };
    let solver_error = |e| DatasetError::Solver {
        scene: scene.name.clone(),
        source: e,
    };
    let duration = scene.duration()?;
    let checkpoint_path = out.join("checkpoint.json");
    let boundary = ParticleSet::from_positions(
        built
            .boundary
            .positions
            .iter()
            .map(|p| (*p).into())
            .collect(),
    );
    rivulet_particles::formats::ply::write(&out.join("boundary.ply"), &boundary)?;
    let scene_path = out.join("scene.toml");
    rivulet_particles::atomic_write(&scene_path, |w| w.write_all(scene.to_toml().as_bytes()))
        .map_err(io(&scene_path))?;
    let (mut solver, done, stats0) = match checkpoint {
        Some(cp) => {
            let solver = Dfsph::restore(scene.solver.clone(), cp.state, &built.boundary.positions)
                .map_err(solver_error)?;
            note(&format!(
                "resuming after frame {} (t = {:.3} s)",
                cp.frame,
                solver.time()
            ));
            (solver, Some(cp.frame), cp.stats)
        }
        None => {
            let solver = Dfsph::new(
                scene.solver.clone(),
                built.fluid_init(),
                &built.boundary.positions,
            )
            .map_err(solver_error)?;
            (solver, None, RunStats::default())
        }
    };
    let mut writer = FrameWriter::new(out, format, "fluid")?;
    if let Some(done) = done {
        for k in 0..=done {
            writer.adopt(k, k as f64 / scene.fps)?;
        }
    }
    let scene_toml = scene.to_toml();
    let mut last_checkpoint = Instant::now();
    let wall = Instant::now();
    let fps = scene.fps;
    let frame_count = (duration * fps + 1e-9).floor() as usize;
    let result = run_frames_from(
        &mut solver,
        duration,
        fps,
        done,
        stats0,
        |k, s: &Dfsph, stats: &RunStats| -> Result<(), DatasetError> {
            writer.write_frame(k, k as f64 / fps, &to_set(s))?;
            if last_checkpoint.elapsed() >= checkpoint_every || k == frame_count {
                last_checkpoint = Instant::now();
                let cp = Checkpoint {
                    scene_toml: scene_toml.clone(),
                    format: format.to_string(),
                    frame: k,
                    stats: stats.clone(),
                    state: s.state(),
                };
                let json = serde_json::to_vec(&cp).expect("a checkpoint serialises");
                rivulet_particles::atomic_write(&checkpoint_path, |w| w.write_all(&json))
                    .map_err(io(&checkpoint_path))?;
            }
            Ok(())
        },
        |t| progress(t, wall.elapsed().as_secs_f64()),
    );
    let (stats, error) = match result {
        Ok(s) => (s, None),
        Err(failure) => {
            let (s, e) = *failure;
            (s, Some(e))
        }
    };
    let summary = make_summary(scene, &stats, built, &solver, started, format, &error);
    let json = serde_json::to_string_pretty(&summary).expect("a summary serialises");
    let summary_path = out.join("summary.json");
    rivulet_particles::atomic_write(&summary_path, |w| w.write_all(json.as_bytes()))
        .map_err(io(&summary_path))?;
    match error {
        None => Ok(summary),
        Some(RunError::Solver(e)) => Err(DatasetError::Invalid {
            path: out.to_path_buf(),
            message: format!(
                "{}: {e}; the {} frames written so far are kept",
                scene.name,
                writer.paths().len()
            ),
        }),
        Some(RunError::Frame(e)) => Err(e),
    }
}

#[allow(clippy::too_many_arguments)]
fn make_summary<E: std::fmt::Display>(
    scene: &Scene,
    stats: &RunStats,
    built: &rivulet_scene::SceneParticles,
    solver: &Dfsph,
    started: Instant,
    format: FrameFormat,
    error: &Option<RunError<E>>,
) -> SimulationSummary {
    let steps = stats.steps.max(1) as f64;
    let n = solver.fluid_count();
    SimulationSummary {
        scene: scene.name.clone(),
        status: match error {
            None => "ok".into(),
            Some(e) => e.to_string(),
        },
        fluid_particles: n,
        boundary_particles: solver.boundary_count(),
        steps: stats.steps,
        frames: stats.frames,
        simulated_s: stats.simulated_s,
        wall_s: stats.wall_s,
        total_wall_s: started.elapsed().as_secs_f64(),
        ms_per_step: stats.wall_s / steps * 1e3,
        us_per_particle_step: stats.wall_s / steps / n as f64 * 1e6,
        wall_per_sim_s_per_particle_us: stats.wall_s / stats.simulated_s.max(1e-12) / n as f64
            * 1e6,
        density_error_avg_pct: stats.density_error_avg * 100.0,
        density_error_max_pct: stats.density_error_max * 100.0,
        escaped_particles: built.count_outside(&solver.positions()),
        threads: rayon::current_num_threads(),
        pressure_iterations_avg: stats.pressure_iterations_avg,
        divergence_iterations_avg: stats.divergence_iterations_avg,
        viscosity_iterations_avg: stats.viscosity_iterations_avg,
        mean_neighbors: stats.mean_neighbors,
        dropped_in_obstacles: built.dropped_in_obstacles,
        dropped_too_close: built.dropped_too_close,
        format: format.to_string(),
        phase_times_s: solver.phase_times(),
    }
}

/// What `rivulet simulate` runs: a scene with its command-line overrides, into a folder.
pub struct SimulationJob<'a> {
    pub scene: Scene,
    pub out: &'a Path,
    /// Simulated seconds (default: the scene's duration).
    pub seconds: Option<f64>,
    /// Frames per second (default: the scene's).
    pub fps: Option<f64>,
    pub format: FrameFormat,
    /// Replace an earlier rivulet output in `out`.
    pub force: bool,
    /// Continue from `out`'s checkpoint.
    pub resume: bool,
    /// The particle limit (default: the scene crate's).
    pub max_particles: Option<u64>,
    /// Wall seconds between checkpoints (one is always written after the last frame).
    pub checkpoint_every_s: f64,
}

/// What [`run_simulation`] reports while it runs.
pub enum SimulationEvent<'a> {
    /// The scene is built and the folder taken: particle counts and the simulated span.
    Started {
        scene: &'a Scene,
        built: &'a SceneParticles,
        duration: f64,
    },
    /// A line to show the user.
    Note(String),
    /// Simulated seconds so far, wall seconds so far.
    Progress { simulated_s: f64, wall_s: f64 },
}

/// `rivulet simulate`: applies the overrides (checked as the file's own values are),
/// builds the scene, takes `out` (one job per folder; an earlier output only with `force`,
/// or continued with `resume`) and simulates it with [`simulate_frames`].
pub fn run_simulation(
    job: SimulationJob,
    mut event: impl FnMut(SimulationEvent),
) -> Result<SimulationSummary, DatasetError> {
    let started = Instant::now();
    let SimulationJob {
        mut scene,
        out,
        seconds,
        fps,
        format,
        force,
        resume,
        max_particles,
        checkpoint_every_s,
    } = job;
    let invalid = |message: String| DatasetError::invalid(out, message);
    if !(checkpoint_every_s.is_finite() && checkpoint_every_s >= 0.0) {
        return Err(invalid(format!(
            "the checkpoint interval (--checkpoint-every) must be a number of seconds ≥ 0, got {checkpoint_every_s}"
        )));
    }
    if let Some(s) = seconds {
        if !(s.is_finite() && s > 0.0) {
            return Err(invalid(format!(
                "the simulated seconds (--seconds) must be positive, got {s}"
            )));
        }
        scene.duration = Some(s);
    }
    if let Some(f) = fps {
        if !(f.is_finite() && f > 0.0) {
            return Err(invalid(format!(
                "the frame rate (--fps) must be positive, got {f}"
            )));
        }
        scene.fps = f;
    }
    scene.particle_limit = max_particles;
    // The overrides go through the same range checks as the file's values.
    scene.validate()?;
    scene.validate_simulation()?;
    let duration = scene.duration()?;
    let built = scene.build()?;
    // Held until the run ends: a second job into the same folder is refused.
    let (_lock, checkpoint) = if resume {
        let cp = resume_checkpoint(
            out,
            &scene,
            format,
            rivulet_particles::output::started_here(out),
        )?;
        if cp.is_none() {
            event(SimulationEvent::Note(format!(
                "{}: no checkpoint yet (the earlier run stopped before its first); starting from frame 0",
                out.display()
            )));
        }
        // Taken once the checkpoint is known good (a mistyped folder gets no folder); a job
        // still running here is refused. Resuming is deterministic, so a checkpoint that a
        // job finishing meanwhile replaced gives the same frames.
        (rivulet_particles::OutputLock::acquire(out)?, cp)
    } else {
        (
            rivulet_particles::output::prepare_output_dir(out, force, false)?,
            None,
        )
    };
    event(SimulationEvent::Started {
        scene: &scene,
        built: &built,
        duration,
    });
    if built.dropped_in_obstacles + built.dropped_too_close > 0 {
        event(SimulationEvent::Note(format!(
            "{} fluid particles started inside obstacles and {} within {}r of a wall or another body; they were left out",
            built.dropped_in_obstacles,
            built.dropped_too_close,
            rivulet_scene::FLUID_BOUNDARY_GAP
        )));
    }
    // Both callbacks report through `event`; a cell lets the two closures share it.
    let event = std::cell::RefCell::new(event);
    simulate_frames(
        FramesJob {
            scene: &scene,
            built: &built,
            out,
            format,
            checkpoint_every: Duration::from_secs_f64(checkpoint_every_s),
            checkpoint,
            started,
        },
        |line| (event.borrow_mut())(SimulationEvent::Note(line.to_string())),
        |simulated_s, wall_s| {
            (event.borrow_mut())(SimulationEvent::Progress {
                simulated_s,
                wall_s,
            })
        },
    )
}
