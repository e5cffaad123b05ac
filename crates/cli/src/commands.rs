//! One function per subcommand.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Context, Result};
use glam::Vec3;
use indicatif::{ProgressBar, ProgressStyle};
use rivulet_dataset::{generate, DatasetOptions, ImportOptions};
use rivulet_particles::{FrameFormat, FrameWriter, ParticleSet};
use rivulet_scene::Scene;
use rivulet_sph::{run_frames_from, Dfsph, RunError, RunStats};
use serde::Serialize;

use crate::builtin;
use crate::output::prepare_output_dir;

/// Loads a scene from a file, or a built-in scene by name.
pub fn load_scene(name: &str) -> Result<Scene> {
    let path = Path::new(name);
    if path.exists() {
        return Ok(Scene::load(path)?);
    }
    if let Some(text) = builtin::find(name) {
        return Ok(Scene::from_toml(
            text,
            Path::new(&format!("builtin:{name}")),
        )?);
    }
    if name.ends_with(".toml") || name.contains('/') {
        bail!("{name}: scene file not found");
    }
    let names: Vec<&str> = builtin::SCENES.iter().map(|(n, _)| *n).collect();
    bail!(
        "{name}: no such scene file, and not a built-in scene ({})",
        names.join(", ")
    )
}

pub fn bar(len: u64, template: &str) -> ProgressBar {
    let pb = ProgressBar::new(len);
    pb.set_style(
        ProgressStyle::with_template(template)
            .unwrap_or_else(|_| ProgressStyle::default_bar())
            .progress_chars("=> "),
    );
    pb.enable_steady_tick(Duration::from_millis(250));
    pb
}

/// `summary.json` of a simulation.
#[derive(Serialize)]
pub struct Summary {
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

fn to_set(solver: &Dfsph) -> ParticleSet {
    let arr = |v: Vec<Vec3>| v.into_iter().map(<[f32; 3]>::from).collect();
    ParticleSet {
        positions: arr(solver.positions()),
        velocities: Some(arr(solver.velocities())),
        density: Some(solver.densities()),
        viscosity: None,
    }
}

/// The options of `rivulet simulate`.
pub struct SimulateOptions {
    pub seconds: Option<f64>,
    pub fps: Option<f64>,
    pub format: String,
    pub force: bool,
    pub resume: bool,
    /// The particle limit (default: the scene crate's).
    pub max_particles: Option<u64>,
    /// Wall seconds between checkpoints (one is always written after the last frame).
    pub checkpoint_every_s: f64,
}

/// `rivulet simulate`.
pub fn simulate(scene_name: &str, out: &Path, opts: &SimulateOptions) -> Result<Summary> {
    simulate_into(scene_name, out, opts, false)
}

/// `checkpoint.json` of a simulation: written atomically while it runs, read by `--resume`.
#[derive(Serialize, serde::Deserialize)]
struct Checkpoint {
    /// The scene (with its duration), as `scene.toml` holds it.
    scene_toml: String,
    format: String,
    /// The last frame written; the state is at t = frame / fps.
    frame: usize,
    stats: RunStats,
    state: rivulet_sph::SolverState,
}

/// A checkpoint is written after a frame once this much wall time (seconds) has passed
/// since the last: `simulate --checkpoint-every`'s default.
pub const CHECKPOINT_EVERY_S: f64 = 20.0;

/// The scene's TOML with its duration left out, to compare a scene with a checkpoint's.
fn scene_without_duration(scene: &Scene) -> String {
    let mut s = scene.clone();
    s.duration = Some(1.0);
    s.to_toml()
}

pub fn simulate_into(
    scene_name: &str,
    out: &Path,
    opts: &SimulateOptions,
    demo: bool,
) -> Result<Summary> {
    let started = Instant::now();
    let SimulateOptions {
        seconds,
        fps,
        ref format,
        force,
        resume,
        max_particles,
        checkpoint_every_s,
    } = *opts;
    if !(checkpoint_every_s.is_finite() && checkpoint_every_s >= 0.0) {
        bail!("--checkpoint-every must be a number of seconds ≥ 0, got {checkpoint_every_s}");
    }
    let checkpoint_every = Duration::from_secs_f64(checkpoint_every_s);
    let format: FrameFormat = format
        .parse()
        .map_err(|e| anyhow::anyhow!("--format: {e}"))?;
    let mut scene = load_scene(scene_name)?;
    if let Some(s) = seconds {
        if !(s.is_finite() && s > 0.0) {
            bail!("--seconds must be positive, got {s}");
        }
        scene.duration = Some(s);
    }
    if let Some(f) = fps {
        if !(f.is_finite() && f > 0.0) {
            bail!("--fps must be positive, got {f}");
        }
        scene.fps = f;
    }
    scene.particle_limit = max_particles;
    // The overrides go through the same range checks as the file's values.
    scene.validate()?;
    scene.validate_simulation()?;
    let duration = scene.duration()?;
    let built = scene.build()?;
    let checkpoint_path = out.join("checkpoint.json");
    // Held until the run ends: a second job into the same folder is refused.
    let lock;
    // An earlier run's scene (its TOML, in `path`) must be this one, but for its duration.
    let same_scene = |toml: &str, path: &Path| -> Result<()> {
        let saved = Scene::from_toml(toml, path)?;
        if scene_without_duration(&saved) != scene_without_duration(&scene) {
            bail!(
                "{}: the earlier run simulated a different scene (only --seconds may change on --resume)",
                path.display()
            );
        }
        Ok(())
    };
    let checkpoint: Option<Checkpoint> = if resume
        && !checkpoint_path.exists()
        && crate::output::started_here(out)
    {
        // Killed before its first checkpoint: nothing to keep, so the run starts over in
        // the same folder (its frames are rewritten, identically).
        let scene_path = out.join("scene.toml");
        if let Ok(text) = std::fs::read_to_string(&scene_path) {
            same_scene(&text, &scene_path)?;
        }
        lock = rivulet_particles::OutputLock::acquire(out)?;
        eprintln!(
            "{}: no checkpoint yet (the earlier run stopped before its first); starting from frame 0",
            out.display()
        );
        None
    } else if resume {
        let text = std::fs::read_to_string(&checkpoint_path).with_context(|| {
            format!(
                "{}: no checkpoint to resume from",
                checkpoint_path.display()
            )
        })?;
        let cp: Checkpoint = serde_json::from_str(&text)
            .with_context(|| format!("{}: corrupt checkpoint", checkpoint_path.display()))?;
        same_scene(&cp.scene_toml, &checkpoint_path)?;
        if cp.format != format.to_string() {
            bail!(
                "{}: the run wrote {} frames; pass --format {}",
                checkpoint_path.display(),
                cp.format,
                cp.format
            );
        }
        // Taken once the checkpoint is known good (a mistyped --out gets no folder); a job
        // still running here is refused. Resuming is deterministic, so a checkpoint that a
        // job finishing meanwhile replaced gives the same frames.
        lock = rivulet_particles::OutputLock::acquire(out)?;
        Some(cp)
    } else {
        lock = prepare_output_dir(out, force, demo)?;
        None
    };
    let _lock = lock;
    eprintln!(
        "{}: {} fluid and {} boundary particles, {} s at {} fps → {}",
        scene.name,
        built.fluid.positions.len(),
        built.boundary.positions.len(),
        duration,
        scene.fps,
        out.display()
    );
    if built.dropped_in_obstacles + built.dropped_too_close > 0 {
        eprintln!(
            "note: {} fluid particles started inside obstacles and {} within {}r of a wall or another body; they were left out",
            built.dropped_in_obstacles,
            built.dropped_too_close,
            rivulet_scene::FLUID_BOUNDARY_GAP
        );
    }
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
        .with_context(|| format!("{}: cannot write", scene_path.display()))?;

    let (mut solver, done, stats0) = match checkpoint {
        Some(cp) => {
            let solver = Dfsph::restore(scene.solver.clone(), cp.state, &built.boundary.positions)
                .with_context(|| format!("{}", checkpoint_path.display()))?;
            eprintln!(
                "resuming after frame {} (t = {:.3} s)",
                cp.frame,
                solver.time()
            );
            (solver, Some(cp.frame), cp.stats)
        }
        None => {
            let solver = Dfsph::new(
                scene.solver.clone(),
                built.fluid_init(),
                &built.boundary.positions,
            )
            .with_context(|| format!("{}", scene.source.display()))?;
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
    let pb = bar(
        (duration * 1000.0).round() as u64,
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} ms simulated ({eta} left) {msg}",
    );
    let wall = Instant::now();
    let mut last_msg = Instant::now();
    let fps = scene.fps;
    let frame_count = (duration * fps + 1e-9).floor() as usize;
    let result = run_frames_from(
        &mut solver,
        duration,
        fps,
        done,
        stats0,
        |k, s: &Dfsph, stats: &RunStats| -> Result<()> {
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
                let json = serde_json::to_vec(&cp)?;
                rivulet_particles::atomic_write(&checkpoint_path, |w| w.write_all(&json))
                    .with_context(|| format!("{}: cannot write", checkpoint_path.display()))?;
            }
            Ok(())
        },
        |t| {
            pb.set_position((t * 1000.0) as u64);
            if last_msg.elapsed() > Duration::from_millis(500) {
                last_msg = Instant::now();
                pb.set_message(format!("{:.1} s wall", wall.elapsed().as_secs_f64()));
            }
        },
    );
    pb.finish_and_clear();
    let (stats, error) = match result {
        Ok(s) => (s, None),
        Err(failure) => {
            let (s, e) = *failure;
            (s, Some(e))
        }
    };
    let summary = make_summary(&scene, &stats, &built, &solver, started, format, &error);
    let json = serde_json::to_string_pretty(&summary)?;
    rivulet_particles::atomic_write(&out.join("summary.json"), |w| w.write_all(json.as_bytes()))
        .with_context(|| format!("{}: cannot write summary.json", out.display()))?;
    if let Some(e) = error {
        let kept = writer.paths().len();
        match e {
            RunError::Solver(e) => bail!(
                "{}: {e}; the {kept} frames written so far are kept in {}",
                scene.name,
                out.display()
            ),
            RunError::Frame(e) => bail!("{e}"),
        }
    }
    eprintln!(
        "{} steps in {:.2} s ({:.2} ms/step, {:.3} µs per particle-step), density error avg {:.4} % max {:.3} %, {} escaped",
        summary.steps,
        summary.wall_s,
        summary.ms_per_step,
        summary.us_per_particle_step,
        summary.density_error_avg_pct,
        summary.density_error_max_pct,
        summary.escaped_particles
    );
    Ok(summary)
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
) -> Summary {
    let steps = stats.steps.max(1) as f64;
    let n = solver.fluid_count();
    Summary {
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

/// `rivulet scenes`.
pub fn scenes(name: Option<&str>) -> Result<()> {
    match name {
        None => {
            for (n, text) in builtin::SCENES {
                let first = text.lines().next().unwrap_or("").trim_start_matches("# ");
                println!("{n:20} {first}");
            }
        }
        Some(n) => match builtin::find(n) {
            Some(t) => print!("{t}"),
            None => bail!("{n}: not a built-in scene"),
        },
    }
    Ok(())
}

/// `rivulet dataset`'s arguments.
#[derive(clap::Args)]
pub struct DatasetArgs {
    #[arg(long)]
    out: PathBuf,
    #[arg(long, default_value_t = 200)]
    train: usize,
    #[arg(long, default_value_t = 20)]
    val: usize,
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Simulated seconds per scene (Liquid3D: 16; with --scenes: each scene's own duration).
    #[arg(long)]
    seconds: Option<f64>,
    /// Random obstacles per scene: 0 to this many.
    #[arg(long, default_value_t = rivulet_dataset::random_scene::MAX_OBSTACLES)]
    max_obstacles: usize,
    /// Fluid particles per scene at most (the dam break has 16,399).
    #[arg(long, default_value_t = rivulet_dataset::random_scene::MAX_PARTICLES)]
    max_particles: usize,
    /// A folder of OBJ meshes to use as obstacles besides the primitives (random scale and
    /// rotation).
    #[arg(long)]
    obstacles: Option<PathBuf>,
    /// Only shard K of N (K from 0): the scenes whose index i (train first, then val) has
    /// i mod N = K; merge the shards with `rivulet dataset-merge`.
    #[arg(long, value_name = "K/N")]
    shard: Option<rivulet_dataset::Shard>,
    /// Simulate these scene files instead of random scenes, all as validation scenes (for
    /// held-out evaluation); --train and --val are then not given.
    #[arg(long, num_args = 1.., conflicts_with_all = ["train", "val", "seed", "max_obstacles", "max_particles", "obstacles"])]
    scenes: Vec<PathBuf>,
}

/// `rivulet dataset`.
pub fn dataset(a: DatasetArgs) -> Result<()> {
    let (train, val, seconds) = if a.scenes.is_empty() {
        (a.train, a.val, a.seconds.unwrap_or(16.0))
    } else {
        (0, a.scenes.len(), a.seconds.unwrap_or(0.0))
    };
    let mut opts = DatasetOptions::new(a.out.clone(), train, val, a.seed, seconds);
    opts.scene_files = a.scenes;
    opts.max_obstacles = a.max_obstacles;
    opts.max_particles = a.max_particles;
    opts.obstacles = a.obstacles;
    opts.shard = a.shard;
    let total = a.shard.map_or(train + val, |s| s.scenes_of(train + val));
    let pb = bar(
        total as u64,
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} scenes ({eta} left) {msg}",
    );
    let report = generate(&opts, &|done, _total, name| {
        pb.set_position(done as u64);
        pb.set_message(name.to_string());
    })?;
    pb.finish_and_clear();
    if let Some(m) = &report.manifest {
        print!("{}", rivulet_dataset::stats_table(&m.stats_rows()));
    }
    eprintln!(
        "dataset in {}{}: {} scenes simulated, {} already complete and verified",
        a.out.display(),
        a.shard.map(|s| format!(" (shard {s})")).unwrap_or_default(),
        report.simulated.len(),
        report.skipped.len()
    );
    Ok(())
}

/// `rivulet dataset-merge`.
pub fn dataset_merge(out: &Path, shards: &[PathBuf]) -> Result<()> {
    let report = rivulet_dataset::merge(out, shards)?;
    eprintln!(
        "merged {} shards into {}: {} scenes, every file's SHA-256 checked",
        shards.len(),
        out.display(),
        report.scenes
    );
    Ok(())
}

/// `rivulet dataset-stats`.
pub fn dataset_stats(dir: &Path, json: Option<&Path>) -> Result<()> {
    let rows = rivulet_dataset::dataset_stats(dir)?;
    print!("{}", rivulet_dataset::stats_table(&rows));
    if let Some(path) = json {
        rivulet_dataset::write_stats_json(dir, &rows, path)?;
    }
    Ok(())
}

/// `rivulet import-splishsplash`.
#[allow(clippy::too_many_arguments)]
pub fn import_splishsplash(
    frames: PathBuf,
    boundaries: Vec<PathBuf>,
    fps: f64,
    radius: f32,
    density: f32,
    viscosity: f32,
    out: &Path,
    force: bool,
) -> Result<()> {
    if out.exists() && !force {
        bail!(
            "{}: exists; choose another --out or pass --force to replace it",
            out.display()
        );
    }
    let record = rivulet_dataset::import_splishsplash(&ImportOptions {
        frames,
        boundaries,
        fps,
        particle_radius: radius,
        density,
        viscosity,
        seed: 0,
    })?;
    record.write(out)?;
    eprintln!(
        "{}: {} frames of {} particles, {} boundary particles",
        out.display(),
        record.frames,
        record.particles,
        record.boundary_positions.len()
    );
    Ok(())
}

/// `rivulet convert`.
pub fn convert(input: &Path, output: &Path, force: bool) -> Result<()> {
    use rivulet_particles::formats::{bgeo, ply, vtk_legacy, vtu};
    if output.exists() && !force {
        bail!("{}: exists; pass --force to replace it", output.display());
    }
    let set = rivulet_particles::read_particles(input)?;
    let name = output.to_string_lossy().to_lowercase();
    if name.ends_with(".ply") {
        ply::write(output, &set)?;
    } else if name.ends_with(".vtu") {
        vtu::write(output, &set)?;
    } else if name.ends_with(".vtk") {
        vtk_legacy::write(output, &set)?;
    } else if name.ends_with(".bgeo.gz") {
        bgeo::write(output, &set, true)?;
    } else if name.ends_with(".bgeo") {
        bgeo::write(output, &set, false)?;
    } else {
        bail!(
            "{}: unknown output format (expected .ply, .vtu, .vtk, .bgeo or .bgeo.gz)",
            output.display()
        );
    }
    eprintln!(
        "{} → {}: {} particles",
        input.display(),
        output.display(),
        set.len()
    );
    Ok(())
}
