//! `rivulet train | eval | predict | compare | bench cconv`: the learned models' commands.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use rivulet_learn::compare::{run_compare, CompareJob};
use rivulet_learn::eval::{run_eval, EvalJob};
use rivulet_learn::predict::{PredictOptions, Prediction};
use rivulet_learn::train::{run_training, TrainEvent, TrainJob, TrainMethod};
use rivulet_learn::{constraint_config, Method};
use rivulet_particles::FrameFormat;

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
    /// Training configuration TOML (default: the CPU configuration, see
    /// docs/learned-solvers.md).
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
    /// `cconv`: the network alone (DLF); `energy`: end to end, the constraint solve of the
    /// config's `[solver]` table after each network step and the loss after it.
    #[arg(long, value_enum, default_value = "cconv")]
    pub method: TrainMethodArg,
    /// Start the weights from this model or checkpoint file (fresh Adam; its architecture
    /// must be the configuration's).
    #[arg(long, conflicts_with = "resume")]
    pub init: Option<PathBuf>,
}

#[derive(Clone, Copy, clap::ValueEnum)]
pub enum TrainMethodArg {
    Cconv,
    Energy,
}

pub fn train(args: TrainArgs) -> Result<()> {
    let job = TrainJob {
        data: args.data,
        out: args.out,
        config: args.config,
        resume: args.resume,
        force: args.force,
        stop_after: args.stop_after,
        method: match args.method {
            TrainMethodArg::Cconv => TrainMethod::Cconv,
            TrainMethodArg::Energy => TrainMethod::Energy,
        },
        init: args.init,
    };
    let t0 = Instant::now();
    let pb = bar(0, "{bar:30} {pos}/{len} it  {per_sec}  ETA {eta}  {msg}");
    let mut smoothed: Option<f64> = None;
    let validated = match job.method {
        TrainMethod::Cconv => "network",
        TrainMethod::Energy => "after the solve",
    };
    let say = |pb: &indicatif::ProgressBar, line: String| {
        if pb.is_hidden() {
            eprintln!("{line}");
        } else {
            pb.println(line);
        }
    };
    let outcome = run_training(&job, |e| match e {
        TrainEvent::Note(n) => say(&pb, format!("note: {n}")),
        TrainEvent::Started { from, iterations } => {
            pb.set_length(iterations as u64);
            pb.set_position(from as u64);
        }
        TrainEvent::Iteration(p) => {
            smoothed = Some(smoothed.map_or(p.loss, |s| 0.95 * s + 0.05 * p.loss));
            if let Some(v) = p.validation {
                say(
                    &pb,
                    format!(
                        "iteration {}: loss {:.5}, validation err_n1 {:.3e} m, err_n2 {:.3e} m ({validated})",
                        p.iteration, p.loss, v.0, v.1
                    ),
                );
            } else if pb.is_hidden() && p.iteration % 10 == 0 {
                // No terminal, no bar: a log line instead.
                say(
                    &pb,
                    format!(
                        "iteration {}: loss {:.5} (smoothed {:.5}), lr {:.1e}, {:.0} s",
                        p.iteration,
                        p.loss,
                        smoothed.unwrap_or(0.0),
                        p.learning_rate,
                        t0.elapsed().as_secs_f64()
                    ),
                );
            }
            pb.set_position(p.iteration as u64);
            pb.set_message(format!(
                "loss {:.5}  lr {:.1e}",
                smoothed.unwrap_or(0.0),
                p.learning_rate
            ));
        }
    });
    pb.finish_and_clear();
    let outcome = outcome?;
    if let Some(s) = &outcome.solve {
        eprintln!(
            "constraint solves: {} ({:.1} iterations each, {} above c_threshold at N_max), {:.1} CG iterations per VJP ({} above CG tolerance, {} non-finite replaced by the straight-through gradient)",
            s.solves,
            s.iterations as f64 / s.solves.max(1) as f64,
            s.unconverged,
            s.cg_iterations as f64 / s.solves.max(1) as f64,
            s.cg_unconverged,
            s.straight_through
        );
    }
    match &outcome.model {
        None => eprintln!(
            "stopped at iteration {} of {}; continue with --resume",
            outcome.iteration, outcome.iterations
        ),
        Some(m) => eprintln!(
            "wrote {} ({} parameters, {} iterations) in {:.0} s",
            m.display(),
            outcome.parameters,
            outcome.iteration,
            t0.elapsed().as_secs_f64()
        ),
    }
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
            print!("{}", r.markdown());
            let scale = args
                .scale
                .then(|| rivulet_cconv::bench::scale(args.repeats.max(1)));
            if let Some(points) = &scale {
                print!("\n{}", rivulet_cconv::bench::scale_markdown(points));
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

/// `--constrain`'s methods (rivulet-energy's `Method`).
#[derive(Clone, Copy, clap::ValueEnum)]
pub enum ConstrainMethod {
    /// Algorithm 2's global step, one λ for the whole state.
    Global,
    /// The per-constraint PBD Jacobi step (eq. 9).
    Jacobi,
}

impl From<ConstrainMethod> for Method {
    fn from(m: ConstrainMethod) -> Method {
        match m {
            ConstrainMethod::Global => Method::Global,
            ConstrainMethod::Jacobi => Method::Jacobi,
        }
    }
}

#[derive(clap::Args)]
pub struct EvalArgs {
    /// A model file or training checkpoint, or a shipped model: `default-cconv`,
    /// `default-energy`, or `default`
    /// (the one of the two that wins on the validation set, see docs/learned-solvers.md).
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
    /// Also evaluate the network followed by the PBD constraint solve (Algorithm 2), once
    /// per method given (`--constrain global,jacobi`; no value: the configuration's).
    /// Refused for an energy model, which runs its own solve.
    #[arg(long, value_enum, value_delimiter = ',', num_args = 0..)]
    pub constrain: Option<Vec<ConstrainMethod>>,
    /// The constraint solver's configuration (TOML, rivulet-energy's `SolverConfig`
    /// fields; default: its defaults).
    #[arg(long, requires = "constrain")]
    pub constraint_config: Option<PathBuf>,
}

pub fn eval(args: EvalArgs) -> Result<()> {
    let constrain = match &args.constrain {
        None => Vec::new(),
        Some(m) if m.is_empty() => {
            vec![constraint_config(args.constraint_config.as_deref(), None)?.method]
        }
        Some(m) => m.iter().map(|&m| m.into()).collect(),
    };
    let job = EvalJob {
        model: args.model,
        data: args.data,
        stride: args.stride,
        scenes: args.scenes,
        project_boundary: args.project_boundary,
        constrain,
        constraint_config: args.constraint_config,
    };
    let pb = bar(0, "{bar:30} {pos}/{len} rollouts  ETA {eta}  {msg}");
    let outcome = run_eval(&job, |p| {
        pb.set_length(p.total as u64);
        pb.set_position(p.done as u64);
        pb.set_message(p.name.to_string());
    });
    pb.finish_and_clear();
    let outcome = outcome?;
    for note in &outcome.notes {
        eprintln!("note: {note}");
    }
    for c in &outcome.columns {
        if c.report.unconverged_solves > 0 {
            eprintln!(
                "warning: {}: {} of {} constraint solves stopped at N_max above c_threshold; each took its best iterate",
                c.name, c.report.unconverged_solves, c.report.solves
            );
        }
    }
    print!("{}", outcome.table());
    if let Some(p) = &args.json {
        outcome.write_json(p)?;
    }
    Ok(())
}

#[derive(clap::Args)]
pub struct PredictArgs {
    /// A model file or training checkpoint, or a shipped model: `default-cconv`,
    /// `default-energy`, or `default`
    /// (the one of the two that wins on the validation set, see docs/learned-solvers.md).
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
    /// After each step, the PBD density and boundary constraint solve (Algorithm 2) on the
    /// network's update, with this method (no value: the configuration's). Refused for an
    /// energy model, which runs its own solve.
    #[arg(long, value_enum, num_args = 0..=1)]
    pub constrain: Option<Option<ConstrainMethod>>,
    /// The constraint solver's configuration (TOML, rivulet-energy's `SolverConfig`
    /// fields; default: its defaults).
    #[arg(long, requires = "constrain")]
    pub constraint_config: Option<PathBuf>,
    /// Stop when a particle gets faster than this (m/s): the rollout has diverged (as the
    /// reference solver's `max_speed`).
    #[arg(long, default_value_t = 200.0)]
    pub max_speed: f32,
}

pub fn predict(args: PredictArgs) -> Result<()> {
    let format: FrameFormat = args.format.parse().map_err(anyhow::Error::msg)?;
    let scene = rivulet_scene::Scene::load_or_builtin(&args.scene)?;
    let prediction = Prediction::prepare(
        PredictOptions {
            model: args.model,
            init: args.init,
            frames: args.frames,
            project_boundary: args.project_boundary,
            constrain: args.constrain.is_some(),
            method: args.constrain.flatten().map(Into::into),
            constraint_config: args.constraint_config,
            max_speed: args.max_speed,
            network_only: false,
        },
        &scene,
    )?;
    let _lock = rivulet_particles::output::prepare_output_dir(&args.out, args.force, false)?;
    let pb = bar(
        args.frames as u64,
        "{bar:30} {pos}/{len} frames  ETA {eta}  {msg}",
    );
    let summary = prediction.run(&args.out, format, |k, penetrations| {
        pb.set_position(k as u64);
        pb.set_message(format!("{penetrations} penetrations"));
    });
    pb.finish_and_clear();
    let summary = summary?;
    if summary.unconverged_solves > 0 {
        eprintln!(
            "warning: {} of {} constraint solves stopped at N_max above c_threshold; each took its best iterate",
            summary.unconverged_solves, summary.frames
        );
    }
    eprintln!(
        "{} frames of {} particles in {}: {} penetrations, density error avg {:.3} % max {:.1} %, {:.1} ms per step",
        summary.frames,
        summary.particles,
        args.out.display(),
        summary.penetrations,
        summary.density_error_avg_pct,
        summary.density_error_max_pct,
        summary.ms_per_step
    );
    Ok(())
}

#[derive(clap::Args)]
pub struct CompareArgs {
    /// Models to compare, in order (names as --model, or files); ratios are against the
    /// first.
    #[arg(long, required = true, num_args = 1..)]
    pub models: Vec<String>,
    /// Dataset folder (its validation scenes, as `eval`).
    #[arg(long)]
    pub data: PathBuf,
    /// Write the figures as JSON (`{"models": [...]}`, in the order given).
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// Write one SVG per metric of its error against the frame (mean over the validation
    /// rollouts, one line per model) into this folder.
    #[arg(long)]
    pub svg: Option<PathBuf>,
    /// Start frames for err_n1/err_n2 and scored frames of whole_seq: every N-th (DLF: 5).
    #[arg(long, default_value_t = 5)]
    pub stride: usize,
    /// Compare only on the first N validation scenes.
    #[arg(long)]
    pub scenes: Option<usize>,
}

pub fn compare(args: CompareArgs) -> Result<()> {
    let job = CompareJob {
        models: args.models,
        data: args.data,
        stride: args.stride,
        scenes: args.scenes,
    };
    let pb = bar(0, "{bar:30} {pos}/{len} rollouts  ETA {eta}  {msg}");
    let outcome = run_compare(&job, |p| {
        pb.set_length(p.total as u64);
        pb.set_position(p.done as u64);
        pb.set_message(p.model.to_string());
    });
    pb.finish_and_clear();
    let outcome = outcome?;
    for note in &outcome.notes {
        eprintln!("note: {note}");
    }
    for w in outcome.warnings() {
        eprintln!("warning: {w}");
    }
    print!("{}", outcome.table());
    if let Some(p) = &args.json {
        outcome.write_json(p)?;
    }
    if let Some(dir) = &args.svg {
        for f in outcome.write_svgs(dir)? {
            eprintln!("wrote {}", f.display());
        }
    }
    Ok(())
}
