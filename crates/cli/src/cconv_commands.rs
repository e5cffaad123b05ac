//! `rivulet train | eval | predict | bench cconv`: the CConv network's commands.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rivulet_cconv::data::{load_split, Split};
use rivulet_cconv::eval::{self, EvalReport, Predictor};
use rivulet_cconv::model;
use rivulet_cconv::train::{self, checkpoint_path, TrainConfig, TrainState};
use rivulet_cconv::CConvNet;

use crate::commands::bar;

#[derive(clap::Args)]
pub struct TrainArgs {
    /// Dataset folder: a rivulet dataset (manifest.json) or DeepLagrangianFluids'
    /// *.msgpack.zst files, in train/ and valid/ folders or directly in it (then all
    /// serve both for training and validation).
    #[arg(long)]
    pub data: PathBuf,
    /// The model file to write (.safetensors); the checkpoint goes beside it.
    #[arg(long)]
    pub out: PathBuf,
    /// Training configuration TOML (default: the CPU configuration, see the README).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Continue from the checkpoint beside --out.
    #[arg(long)]
    pub resume: bool,
    /// Replace an existing model file at --out.
    #[arg(long, conflicts_with = "resume")]
    pub force: bool,
    /// Stop after this many iterations of this run (the checkpoint stays resumable).
    #[arg(long)]
    pub stop_after: Option<usize>,
}

pub fn train(args: TrainArgs) -> Result<()> {
    let config = match &args.config {
        Some(p) => TrainConfig::load(p).map_err(anyhow::Error::msg)?,
        None => TrainConfig::default(),
    };
    let ckpt = checkpoint_path(&args.out);
    if !args.resume && !args.force && (args.out.exists() || ckpt.exists()) {
        bail!(
            "{}: a model or checkpoint exists; pass --resume to continue it or --force to start over",
            args.out.display()
        );
    }
    let t0 = Instant::now();
    let train_set = load_split(&args.data, Split::Train)?;
    if let Some(note) = &train_set.note {
        eprintln!("note: {note}");
    }
    let val_set = match load_split(&args.data, Split::Validation) {
        Ok(v) => v.records,
        Err(e) => {
            eprintln!("note: no validation scenes ({e}); training without validation");
            Vec::new()
        }
    };
    let particles: usize = train_set.records.iter().map(|r| r.particles).sum();
    eprintln!(
        "loaded {} training scenes ({} particles on average) and {} validation scenes in {:.1} s",
        train_set.records.len(),
        particles / train_set.records.len().max(1),
        val_set.len(),
        t0.elapsed().as_secs_f64()
    );
    let hash = train_set.dataset_hash.clone();
    let mut state = if args.resume {
        let s = train::load_checkpoint(&ckpt, &config, &hash).map_err(anyhow::Error::msg)?;
        eprintln!(
            "resuming at iteration {} of {}",
            s.iteration, config.iterations
        );
        s
    } else {
        let net =
            CConvNet::new(config.architecture.clone(), config.seed).map_err(anyhow::Error::msg)?;
        let n = net.parameter_count();
        TrainState {
            net,
            adam: train::Adam::new(n),
            iteration: 0,
        }
    };
    // Stopping early keeps the schedule of the full run: only the loop bound changes.
    let stop_at = args
        .stop_after
        .map_or(config.iterations, |k| state.iteration + k);
    let pb = bar(
        config.iterations as u64,
        "{bar:30} {pos}/{len} it  {per_sec}  ETA {eta}  {msg}",
    );
    pb.set_position(state.iteration as u64);
    let mut last_val = None;
    let mut smoothed: Option<f64> = None;
    let result = train::train(
        &mut state,
        &train_set.records,
        &val_set,
        &config,
        stop_at,
        &hash,
        &ckpt,
        |p| {
            smoothed = Some(smoothed.map_or(p.loss, |s| 0.95 * s + 0.05 * p.loss));
            let mut line = None;
            if let Some(v) = p.validation {
                last_val = Some(v);
                line = Some(format!(
                    "iteration {}: loss {:.5}, validation err_n1 {:.3e} m, err_n2 {:.3e} m",
                    p.iteration, p.loss, v.0, v.1
                ));
            } else if pb.is_hidden() && p.iteration % 10 == 0 {
                // No terminal, no bar: a log line instead.
                line = Some(format!(
                    "iteration {}: loss {:.5} (smoothed {:.5}), lr {:.1e}, {:.0} s",
                    p.iteration,
                    p.loss,
                    smoothed.unwrap_or(0.0),
                    p.learning_rate,
                    t0.elapsed().as_secs_f64()
                ));
            }
            if let Some(line) = line {
                if pb.is_hidden() {
                    eprintln!("{line}");
                } else {
                    pb.println(line);
                }
            }
            pb.set_position(p.iteration as u64);
            pb.set_message(format!(
                "loss {:.5}  lr {:.1e}",
                smoothed.unwrap_or(0.0),
                p.learning_rate
            ));
        },
    );
    pb.finish_and_clear();
    result.map_err(|e| anyhow::anyhow!("{e}"))?;
    if state.iteration < config.iterations {
        eprintln!(
            "stopped at iteration {} of {}; continue with --resume",
            state.iteration, config.iterations
        );
        return Ok(());
    }
    let log = train::TrainLog::load(&train::TrainLog::path(&ckpt)).map_err(anyhow::Error::msg)?;
    let mut info = train::final_model_info(&config, &hash, &state, &log);
    if let Some((a, b)) = last_val {
        info.notes
            .insert("validation_err_n1".into(), format!("{a:.6e}"));
        info.notes
            .insert("validation_err_n2".into(), format!("{b:.6e}"));
    }
    model::save(&args.out, &state.net, &info, &[])?;
    eprintln!(
        "wrote {} ({} parameters, {} iterations) in {:.0} s",
        args.out.display(),
        state.net.parameter_count(),
        state.iteration,
        t0.elapsed().as_secs_f64()
    );
    Ok(())
}

#[derive(clap::Subcommand)]
pub enum BenchWhat {
    /// Times the continuous convolution and the CConv network (the sizes of `bench/open3d/`).
    Cconv(BenchCconvArgs),
}

#[derive(clap::Args)]
pub struct BenchCconvArgs {
    /// Write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Timed repetitions (the median is reported).
    #[arg(long, default_value_t = 5)]
    pub repeats: usize,
    /// Also time a network step from 2k to 50k fluid particles, with peak memory.
    #[arg(long)]
    pub scale: bool,
}

#[derive(serde::Serialize)]
struct BenchJson {
    #[serde(flatten)]
    report: rivulet_cconv::bench::BenchReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    scale: Option<Vec<rivulet_cconv::bench::ScalePoint>>,
}

pub fn bench(what: BenchWhat) -> Result<()> {
    match what {
        BenchWhat::Cconv(args) => {
            let r = rivulet_cconv::bench::run(args.repeats.max(1));
            println!("| measurement | ms (median of {}) |", r.repeats);
            println!("|---|---|");
            println!(
                "| 96→64 layer forward, {} points, {:.1} neighbours | {:.1} |",
                r.points, r.mean_neighbors, r.layer_96_64_forward_ms
            );
            println!(
                "| 96→64 layer forward + backward (filter and feature gradients) | {:.1} |",
                r.layer_96_64_forward_backward_ms
            );
            println!("| 4→32 layer forward | {:.1} |", r.layer_4_32_forward_ms);
            println!(
                "| neighbour search and filter taps of the 10k cloud | {:.1} |",
                r.pair_search_ms
            );
            println!(
                "| network forward, {} fluid + {} box particles, with neighbour search | {:.1} |",
                r.network_fluid_particles, r.network_boundary_particles, r.network_forward_ms
            );
            println!("({} threads)", r.threads);
            let scale = args
                .scale
                .then(|| rivulet_cconv::bench::scale(args.repeats.max(1)));
            if let Some(points) = &scale {
                println!("\n| fluid particles | boundary particles | ms per step | µs per particle | peak RSS (MiB) |");
                println!("|---|---|---|---|---|");
                for p in points {
                    println!(
                        "| {} | {} | {:.1} | {:.1} | {} |",
                        p.fluid_particles,
                        p.boundary_particles,
                        p.step_ms,
                        1e3 * p.step_ms / p.fluid_particles as f64,
                        p.peak_rss_mib.map_or("–".into(), |m| format!("{m:.0}"))
                    );
                }
            }
            if let Some(p) = &args.json {
                let text = serde_json::to_string_pretty(&BenchJson { report: r, scale })?;
                rivulet_particles::atomic_write(p, |w| w.write_all(text.as_bytes()))
                    .with_context(|| format!("{}: cannot write", p.display()))?;
            }
            Ok(())
        }
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// A model file, or `default` for the shipped model.
    #[arg(long, default_value = "default")]
    pub model: String,
    /// Dataset folder (its validation scenes are evaluated: rivulet's `val`, DLF's `valid/`,
    /// or every *.msgpack.zst file directly in it).
    #[arg(long)]
    pub data: PathBuf,
    /// Write the figures as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Start frames for err_n1/err_n2 and scored frames of whole_seq: every N-th (DLF: 5).
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Evaluate only the first N validation scenes.
    #[arg(long)]
    pub scenes: Option<usize>,
    /// Also evaluate the network with the boundary projection of `predict
    /// --project-boundary` (not part of DLF's method).
    #[arg(long)]
    pub project_boundary: bool,
}

#[derive(serde::Serialize)]
struct EvalJson<'a> {
    #[serde(flatten)]
    model: &'a EvalReport,
    model_file: String,
    dataset_hash: String,
    /// The same metrics for x' = x* (integration only, no network).
    inertial: &'a EvalReport,
    #[serde(skip_serializing_if = "Option::is_none")]
    projected: Option<&'a EvalReport>,
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let m = model::load(&args.model)?;
    let mut val = load_split(&args.data, Split::Validation)?;
    if let Some(note) = &val.note {
        eprintln!("note: {note}");
    }
    if let Some(k) = args.scenes {
        val.records.truncate(k.max(1));
    }
    let arch = &m.net.architecture;
    for (r, src) in val.records.iter().zip(&val.sources) {
        if (r.particle_radius - arch.particle_radius).abs() > 1e-6 {
            bail!(
                "{}: particle radius {} m, but the model was trained for {} m",
                src.display(),
                r.particle_radius,
                arch.particle_radius
            );
        }
    }
    let n = val.records.len() as u64;
    let runs = if args.project_boundary { 3 } else { 2 };
    let pb = bar(runs * n, "{bar:30} {pos}/{len} rollouts  ETA {eta}  {msg}");
    pb.set_message("network");
    let report = eval::evaluate(
        Predictor::Network(&m.net),
        &val.records,
        args.stride,
        |_| pb.inc(1),
    );
    pb.set_message("inertial baseline");
    let inertial = eval::evaluate(Predictor::Inertial(arch), &val.records, args.stride, |_| {
        pb.inc(1)
    });
    let projected = args.project_boundary.then(|| {
        pb.set_message("network + boundary projection");
        eval::evaluate(
            Predictor::Projected(&m.net),
            &val.records,
            args.stride,
            |_| pb.inc(1),
        )
    });
    pb.finish_and_clear();
    println!(
        "{} validation scenes of {}, model {} ({} iterations)\n",
        report.scenes,
        args.data.display(),
        args.model,
        m.info.iterations
    );
    let mut columns = vec![("CConv (rivulet)", &report)];
    if let Some(p) = &projected {
        columns.push(("CConv + boundary projection", p));
    }
    columns.push(("inertial, no network", &inertial));
    let head: Vec<&str> = columns.iter().map(|c| c.0).collect();
    println!("| metric | {} | DLF published |", head.join(" | "));
    println!("|---|{}---|", "---|".repeat(columns.len()));
    let row = |name: &str, f: &dyn Fn(&EvalReport) -> String, published: &str| {
        let cells: Vec<String> = columns.iter().map(|c| f(c.1)).collect();
        println!("| {name} | {} | {published} |", cells.join(" | "));
    };
    row("err_n1 (m)", &|r| format!("{:.4e}", r.err_n1), "0.859e-3");
    row("err_n2 (m)", &|r| format!("{:.4e}", r.err_n2), "2.42e-3");
    row(
        "whole_seq (m)",
        &|r| format!("{:.4e}", r.whole_seq),
        "30.3e-3",
    );
    row("mse_T (m², eq. 15)", &|r| format!("{:.4e}", r.mse_t), "–");
    row(
        "density error avg (%)",
        &|r| format!("{:.3}", r.density_error_avg_pct),
        "–",
    );
    row(
        "density error max (%)",
        &|r| format!("{:.1}", r.density_error_max_pct),
        "–",
    );
    row(
        "penetrations (particle-frames)",
        &|r| r.penetrations.to_string(),
        "–",
    );
    row("ms per step", &|r| format!("{:.1}", r.ms_per_step), "–");
    if let Some(p) = &args.json {
        let j = EvalJson {
            model: &report,
            model_file: args.model.clone(),
            dataset_hash: val.dataset_hash.clone(),
            inertial: &inertial,
            projected: projected.as_ref(),
        };
        let text = serde_json::to_string_pretty(&j)?;
        rivulet_particles::atomic_write(p, |w| w.write_all(text.as_bytes()))
            .with_context(|| format!("{}: cannot write", p.display()))?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct PredictArgs {
    /// A model file, or `default` for the shipped model.
    #[arg(long, default_value = "default")]
    pub model: String,
    /// The scene (TOML file or built-in name) whose boundaries the fluid moves in.
    #[arg(long)]
    pub scene: String,
    /// Initial particles with velocities (PLY vertex x y z vx vy vz, or any particle
    /// format); default: the scene's own fluid bodies.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Frames to predict (at the model's 50 fps).
    #[arg(long, default_value_t = 250)]
    pub frames: usize,
    #[arg(long)]
    pub out: PathBuf,
    /// ply, vtu (with a .pvd series) or bgeo.
    #[arg(long, default_value = "ply")]
    pub format: String,
    /// Replace an earlier rivulet output in --out.
    #[arg(long)]
    pub force: bool,
    /// After each step, push particles that crossed a wall or an obstacle back out along
    /// the nearest boundary particle's normal (a safeguard; not part of DLF's method).
    #[arg(long)]
    pub project_boundary: bool,
    /// Stop when a particle gets faster than this (m/s): the rollout has diverged (as the
    /// reference solver's `max_speed`).
    #[arg(long, default_value_t = 200.0)]
    pub max_speed: f32,
}

#[derive(serde::Serialize)]
struct PredictSummary {
    model: String,
    scene: String,
    init: String,
    particles: usize,
    boundary_particles: usize,
    frames: usize,
    dt: f32,
    penetrations: usize,
    project_boundary: bool,
    ms_per_step: f64,
    wall_s: f64,
    status: String,
}

pub fn predict(args: PredictArgs) -> Result<()> {
    use rivulet_particles::{FrameFormat, FrameWriter, ParticleSet};
    let format: FrameFormat = args.format.parse().map_err(anyhow::Error::msg)?;
    let m = model::load(&args.model)?;
    let scene = crate::commands::load_scene(&args.scene)?;
    let arch = m.net.architecture.clone();
    if (scene.solver.particle_radius - arch.particle_radius).abs() > 1e-6 {
        bail!(
            "{}: particle radius {} m, but the model was trained for {} m",
            scene.source.display(),
            scene.solver.particle_radius,
            arch.particle_radius
        );
    }
    let built_boundary = scene.build_boundary()?;
    let (x0, v0, nu, init_name) = match &args.init {
        Some(path) => {
            let set = rivulet_particles::formats::read_particles(path)?;
            let v = set.velocities.clone().ok_or_else(|| {
                anyhow::anyhow!(
                    "{}: no velocities (the initial state needs vertex properties vx vy vz)",
                    path.display()
                )
            })?;
            if set.is_empty() {
                bail!("{}: no particles", path.display());
            }
            let nu = set.viscosity.clone().unwrap_or_else(|| {
                vec![scene.fluids.first().map_or(0.01, |f| f.viscosity); set.len()]
            });
            (set.positions, v, nu, path.display().to_string())
        }
        None => {
            let built = scene.build()?;
            let f = built.fluid;
            let p: Vec<[f32; 3]> = f.positions.iter().map(|p| (*p).into()).collect();
            let v: Vec<[f32; 3]> = f.velocities.iter().map(|p| (*p).into()).collect();
            (
                p,
                v,
                f.viscosity.clone(),
                format!("{} (its fluid bodies)", scene.source.display()),
            )
        }
    };
    let penetrating = |x: &[[f32; 3]]| {
        let pts: Vec<glam::Vec3> = x.iter().map(|p| glam::Vec3::from(*p)).collect();
        built_boundary.count_penetrations(&pts)
    };
    let outside = penetrating(&x0);
    if outside > 0 {
        bail!(
            "{init_name}: {outside} of {} particles lie outside the scene's container or inside an obstacle",
            x0.len()
        );
    }
    let boundary = rivulet_cconv::BoundaryParticles::new(
        built_boundary
            .boundary
            .positions
            .iter()
            .map(|p| (*p).into())
            .collect(),
        built_boundary
            .boundary
            .normals
            .iter()
            .map(|p| (*p).into())
            .collect(),
        arch.conv_radius,
    );
    crate::output::prepare_output_dir(&args.out, args.force, false)?;
    // Marks the folder as a rivulet run from the start, so that --force can replace an
    // interrupted prediction.
    let summary_path = args.out.join("summary.json");
    std::fs::write(&summary_path, "{\"status\": \"running\"}\n")
        .with_context(|| format!("{}: cannot write", summary_path.display()))?;
    let mut writer = FrameWriter::new(&args.out, format, "fluid")?;
    let set_of = |x: &[[f32; 3]], v: &[[f32; 3]]| ParticleSet {
        positions: x.to_vec(),
        velocities: Some(v.to_vec()),
        density: None,
        viscosity: Some(nu.clone()),
    };
    let dt = arch.dt as f64;
    writer.write_frame(0, 0.0, &set_of(&x0, &v0))?;
    let pb = bar(
        args.frames as u64,
        "{bar:30} {pos}/{len} frames  ETA {eta}  {msg}",
    );
    let t0 = Instant::now();
    let (mut x, mut v) = (x0, v0);
    let mut penetrations = 0;
    let mut status = "ok".to_string();
    let mut step_s = 0.0;
    for k in 1..=args.frames {
        let t = Instant::now();
        let out = m.net.step(&x, &v, Some(&nu), &boundary, false);
        let (nx, nv) = if args.project_boundary {
            let mut p = out.positions;
            rivulet_cconv::eval::project_step(&m.net, &x, &mut p, &boundary)
        } else {
            (out.positions, out.velocities)
        };
        step_s += t.elapsed().as_secs_f64();
        if nx.iter().flatten().any(|c| !c.is_finite()) {
            status = format!("stopped: non-finite positions at frame {k}");
            break;
        }
        let top = nv
            .iter()
            .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
            .fold(0.0f32, f32::max);
        if top > args.max_speed {
            status = format!(
                "stopped: the rollout diverged at frame {k} (a particle reached {top:.0} m/s, above --max-speed {})",
                args.max_speed
            );
            break;
        }
        x = nx;
        v = nv;
        penetrations += penetrating(&x);
        writer.write_frame(k, k as f64 * dt, &set_of(&x, &v))?;
        pb.inc(1);
        pb.set_message(format!("{penetrations} penetrations"));
    }
    pb.finish_and_clear();
    let frames = writer.paths().len().saturating_sub(1);
    let summary = PredictSummary {
        model: args.model.clone(),
        scene: scene.name.clone(),
        init: init_name,
        particles: x.len(),
        boundary_particles: boundary.positions.len(),
        frames,
        dt: arch.dt,
        penetrations,
        project_boundary: args.project_boundary,
        ms_per_step: 1e3 * step_s / frames.max(1) as f64,
        wall_s: t0.elapsed().as_secs_f64(),
        status: status.clone(),
    };
    let text = serde_json::to_string_pretty(&summary)?;
    rivulet_particles::atomic_write(&summary_path, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("{}: cannot write", summary_path.display()))?;
    eprintln!(
        "{frames} frames of {} particles in {}: {penetrations} penetrations, {:.1} ms per step",
        summary.particles,
        args.out.display(),
        summary.ms_per_step
    );
    if status != "ok" {
        bail!(
            "{status}; the frames before it are in {}",
            args.out.display()
        );
    }
    Ok(())
}
