//! One function per subcommand.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rivulet_dataset::{
    generate, simulate_frames, DatasetOptions, FramesJob, ImportOptions, SimulationSummary,
};
use rivulet_particles::FrameFormat;
use rivulet_scene::Scene;

use crate::builtin;
use rivulet_particles::output::prepare_output_dir;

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
pub fn simulate(scene_name: &str, out: &Path, opts: &SimulateOptions) -> Result<SimulationSummary> {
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
    // Held until the run ends: a second job into the same folder is refused.
    let lock;
    let checkpoint = if resume {
        let cp = rivulet_dataset::resume_checkpoint(
            out,
            &scene,
            format,
            rivulet_particles::output::started_here(out),
        )?;
        if cp.is_none() {
            eprintln!(
                "{}: no checkpoint yet (the earlier run stopped before its first); starting from frame 0",
                out.display()
            );
        }
        // Taken once the checkpoint is known good (a mistyped --out gets no folder); a job
        // still running here is refused. Resuming is deterministic, so a checkpoint that a
        // job finishing meanwhile replaced gives the same frames.
        lock = rivulet_particles::OutputLock::acquire(out)?;
        cp
    } else {
        lock = prepare_output_dir(out, force, false)?;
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
    let pb = bar(
        (duration * 1000.0).round() as u64,
        "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} ms simulated ({eta} left) {msg}",
    );
    let mut last_msg = Instant::now();
    let summary = simulate_frames(
        FramesJob {
            scene: &scene,
            built: &built,
            out,
            format,
            checkpoint_every,
            checkpoint,
            started,
        },
        |line| pb.suspend(|| eprintln!("{line}")),
        |t, wall| {
            pb.set_position((t * 1000.0) as u64);
            if last_msg.elapsed() > Duration::from_millis(500) {
                last_msg = Instant::now();
                pb.set_message(format!("{wall:.1} s wall"));
            }
        },
    );
    pb.finish_and_clear();
    let summary = summary?;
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

/// `rivulet scenes`.
pub fn scenes(name: Option<&str>, obj: Option<&Path>) -> Result<()> {
    if let (Some(n), Some(dir)) = (name, obj) {
        for path in rivulet_dataset::write_solid_meshes(&load_scene(n)?, dir)? {
            println!("{}", path.display());
        }
        return Ok(());
    }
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
