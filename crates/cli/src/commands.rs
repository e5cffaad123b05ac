//! One function per subcommand.

use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

use anyhow::{bail, Result};
use indicatif::{ProgressBar, ProgressStyle};
use rivulet_dataset::{
    generate, run_simulation, DatasetOptions, ImportOptions, SimulationEvent, SimulationJob,
    SimulationSummary,
};
use rivulet_particles::output::refuse_existing_file;
use rivulet_particles::FrameFormat;
use rivulet_scene::Scene;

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

/// `rivulet simulate`'s arguments.
#[derive(clap::Args)]
pub struct SimulateArgs {
    /// A scene TOML file, or the name of a built-in scene (see `rivulet scenes`).
    pub scene: String,
    #[arg(long)]
    pub out: PathBuf,
    /// Simulated seconds (default: the scene's duration).
    #[arg(long)]
    pub seconds: Option<f64>,
    /// Frames per second (default: the scene's fps).
    #[arg(long)]
    pub fps: Option<f64>,
    /// Frame format: ply, vtu (with a .pvd series) or bgeo.
    #[arg(long, default_value = "ply")]
    pub format: String,
    /// Replace the contents of an existing output folder.
    #[arg(long)]
    pub force: bool,
    /// Continue an interrupted run in --out from its checkpoint.json (or extend a
    /// finished one with a larger --seconds).
    #[arg(long, conflicts_with = "force")]
    pub resume: bool,
    /// Refuse scenes estimated above this many particles, fluid and boundary together
    /// (default 20,000,000).
    #[arg(long)]
    pub max_particles: Option<u64>,
    /// Write checkpoint.json after the first frame that ends this many seconds of wall
    /// time after the last one (and always after the last frame).
    #[arg(long, default_value_t = rivulet_dataset::CHECKPOINT_EVERY.as_secs_f64())]
    pub checkpoint_every: f64,
}

/// `rivulet simulate`.
pub fn simulate(args: &SimulateArgs) -> Result<SimulationSummary> {
    let out = args.out.as_path();
    let format: FrameFormat = args
        .format
        .parse()
        .map_err(|e| anyhow::anyhow!("--format: {e}"))?;
    let job = SimulationJob {
        scene: Scene::load_or_builtin(&args.scene)?,
        out,
        seconds: args.seconds,
        fps: args.fps,
        format,
        force: args.force,
        resume: args.resume,
        max_particles: args.max_particles,
        checkpoint_every_s: args.checkpoint_every,
    };
    let mut pb: Option<ProgressBar> = None;
    let mut last_msg = Instant::now();
    let summary = run_simulation(job, |event| match event {
        SimulationEvent::Started {
            scene,
            built,
            duration,
        } => {
            eprintln!(
                "{}: {} fluid and {} boundary particles, {} s at {} fps → {}",
                scene.name,
                built.fluid.positions.len(),
                built.boundary.positions.len(),
                duration,
                scene.fps,
                out.display()
            );
            pb = Some(bar(
                (duration * 1000.0).round() as u64,
                "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} ms simulated ({eta} left) {msg}",
            ));
        }
        SimulationEvent::Note(line) => match &pb {
            Some(p) => p.suspend(|| eprintln!("note: {line}")),
            None => eprintln!("note: {line}"),
        },
        SimulationEvent::Progress {
            simulated_s,
            wall_s,
        } => {
            if let Some(p) = &pb {
                p.set_position((simulated_s * 1000.0) as u64);
                if last_msg.elapsed() > Duration::from_millis(500) {
                    last_msg = Instant::now();
                    p.set_message(format!("{wall_s:.1} s wall"));
                }
            }
        }
    });
    if let Some(p) = pb {
        p.finish_and_clear();
    }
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
        for path in rivulet_dataset::write_solid_meshes(&Scene::load_or_builtin(n)?, dir)? {
            println!("{}", path.display());
        }
        return Ok(());
    }
    match name {
        None => {
            for (n, text) in rivulet_scene::BUILTIN_SCENES {
                let first = text.lines().next().unwrap_or("").trim_start_matches("# ");
                println!("{n:20} {first}");
            }
        }
        Some(n) => match rivulet_scene::builtin::builtin_text(n) {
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

/// `rivulet import-splishsplash`'s arguments.
#[derive(clap::Args)]
pub struct ImportArgs {
    /// Folder with ParticleData_Fluid_N.bgeo / .vtk frames.
    pub frames: PathBuf,
    /// Boundary OBJ in world coordinates, normals into the fluid (repeatable).
    #[arg(long = "boundary")]
    pub boundaries: Vec<PathBuf>,
    /// The frames' export rate (SPlisHSPlasH's dataExportFPS).
    #[arg(long)]
    pub fps: f64,
    #[arg(long, default_value_t = 0.025)]
    pub radius: f32,
    #[arg(long, default_value_t = 1000.0)]
    pub density: f32,
    #[arg(long, default_value_t = 0.01)]
    pub viscosity: f32,
    /// The output scene file (.safetensors).
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long)]
    pub force: bool,
}

/// `rivulet import-splishsplash`.
pub fn import_splishsplash(args: &ImportArgs) -> Result<()> {
    let out = &args.out;
    refuse_existing_file(out, args.force)?;
    let record = rivulet_dataset::import_splishsplash(&ImportOptions {
        frames: args.frames.clone(),
        boundaries: args.boundaries.clone(),
        fps: args.fps,
        particle_radius: args.radius,
        density: args.density,
        viscosity: args.viscosity,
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
    refuse_existing_file(output, force)?;
    let set = rivulet_particles::read_particles(input)?;
    rivulet_particles::write_particles(output, &set)?;
    eprintln!(
        "{} → {}: {} particles",
        input.display(),
        output.display(),
        set.len()
    );
    Ok(())
}
