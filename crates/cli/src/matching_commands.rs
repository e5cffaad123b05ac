//! `rivulet velocity`, `rivulet match` and `rivulet eval-velocity` (§3.1, Table 2).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{bail, Result};
use rivulet_matching::velocity::{Method, VelocityOptions};
use rivulet_matching::AssignmentOptions;
use rivulet_particles::output::refuse_existing_file;
use rivulet_particles::write_json;
use rivulet_pipeline::velocity_eval::{self, EvalVelocityParams};
use rivulet_pipeline::velocity_files::{match_files, velocity_between_files, velocity_folder};
use rivulet_scene::Scene;

use crate::commands::bar;

/// Options of the optimal assignment shared by the commands.
#[derive(clap::Args, Clone, Debug)]
pub struct AssignmentArgs {
    /// Nearest neighbours per point in the auction's initial candidate graph.
    #[arg(long, default_value_t = AssignmentOptions::default().k)]
    pub k: usize,
    /// Target of gap_bound / cost for the certificate.
    #[arg(long, default_value_t = AssignmentOptions::default().rel_tol)]
    pub rel_tol: f64,
}

impl AssignmentArgs {
    fn options(&self) -> AssignmentOptions {
        AssignmentOptions {
            k: self.k,
            rel_tol: self.rel_tol,
            ..Default::default()
        }
    }
}

#[derive(clap::Args, Debug)]
pub struct VelocityArgs {
    /// The earlier frame (a particle file), or a folder of numbered frames.
    #[arg(long)]
    pub from: PathBuf,
    /// The later frame (a particle file); not used with a folder.
    #[arg(long)]
    pub to: Option<PathBuf>,
    /// Seconds between the frames (50 fps: 0.02).
    #[arg(long, default_value_t = 0.02)]
    pub dt: f64,
    /// nearest (each point to its nearest neighbour) or hungarian (optimal one-to-one).
    #[arg(long, default_value = "hungarian")]
    pub method: Method,
    /// Give every particle the mean velocity (free fall).
    #[arg(long, conflicts_with = "smooth")]
    pub mean: bool,
    /// Average velocities over neighbours within this radius, metres (poly6 weights).
    #[arg(long, value_name = "RADIUS")]
    pub smooth: Option<f32>,
    /// Output PLY (x y z vx vy vz), or a folder with --from a folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Replace existing output files.
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub assignment: AssignmentArgs,
}

#[derive(clap::Args, Debug)]
pub struct MatchArgs {
    #[arg(long)]
    pub from: PathBuf,
    #[arg(long)]
    pub to: PathBuf,
    /// Pairs file: one `i j` line per point (0-based, i into --from, j into --to), after a
    /// `#` comment line with n, the cost, the gap bound and the time.
    #[arg(long)]
    pub out: PathBuf,
    /// Also write n, cost, gap_bound and seconds (the assignment's wall time, file I/O
    /// excluded) and the solver's counters as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[arg(long)]
    pub force: bool,
    #[command(flatten)]
    pub assignment: AssignmentArgs,
}

#[derive(clap::Args, Debug)]
pub struct EvalVelocityArgs {
    /// Scene files or built-in names (repeatable; default: the four falling shapes).
    #[arg(long = "scene")]
    pub scenes: Vec<String>,
    /// Simulated seconds per scene (frames at 50 fps); 0.3 s keeps all four shapes in
    /// free fall.
    #[arg(long, default_value_t = 0.3)]
    pub seconds: f64,
    /// Position noise of the "reconstructed" frames, as a fraction of the particle
    /// spacing 2r (Gaussian, per coordinate).
    #[arg(long, default_value_t = 0.1)]
    pub sigma: f64,
    /// Radius of the extra smoothed column, in particle spacings.
    #[arg(long, default_value_t = 2.0)]
    pub smooth: f64,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Write the results as JSON.
    #[arg(long)]
    pub json: Option<PathBuf>,
    #[arg(long)]
    pub force: bool,
}

/// `rivulet velocity`.
pub fn velocity(args: &VelocityArgs) -> Result<()> {
    let opts = VelocityOptions {
        method: args.method,
        mean: args.mean,
        smooth: args.smooth,
        dt: args.dt,
        assignment: args.assignment.options(),
    };
    let label = format!(
        "{}{}",
        args.method,
        if args.mean {
            " + mean"
        } else if args.smooth.is_some() {
            " + smooth"
        } else {
            ""
        }
    );
    if args.from.is_dir() {
        if let Some(to) = &args.to {
            bail!("{}: --to is not used when --from is a folder", to.display());
        }
        let pb = bar(
            0,
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frame pairs ({eta} left)",
        );
        let started = Instant::now();
        let pairs = velocity_folder(&args.from, &args.out, &opts, args.force, |done, total| {
            pb.set_length(total as u64);
            pb.set_position(done as u64);
        });
        pb.finish_and_clear();
        let pairs = pairs?;
        eprintln!(
            "{}: {} velocity frames ({label}) in {:.2} s",
            args.out.display(),
            pairs,
            started.elapsed().as_secs_f64()
        );
        return Ok(());
    }
    let Some(to) = &args.to else {
        bail!(
            "--to is required when --from is a file ({})",
            args.from.display()
        );
    };
    refuse_existing_file(&args.out, args.force)?;
    let started = Instant::now();
    let (set, assignment) = velocity_between_files(&args.from, to, &opts)?;
    rivulet_particles::formats::ply::write(&args.out, &set)?;
    let cert = assignment
        .map(|a| {
            format!(
                ", assignment cost {:.6e} (gap ≤ {:.1e})",
                a.cost, a.gap_bound
            )
        })
        .unwrap_or_default();
    eprintln!(
        "{}: {} velocities ({label}){cert}, {:.2} s",
        args.out.display(),
        set.len(),
        started.elapsed().as_secs_f64()
    );
    Ok(())
}

/// `rivulet match`.
pub fn match_clouds(args: &MatchArgs) -> Result<()> {
    refuse_existing_file(&args.out, args.force)?;
    if let Some(j) = &args.json {
        refuse_existing_file(j, args.force)?;
    }
    let record = match_files(&args.from, &args.to, &args.out, &args.assignment.options())?;
    if let Some(j) = &args.json {
        write_json(j, &record)?;
    }
    println!(
        "n {}  cost {:.9e}  gap_bound {:.2e} ({:.1e} relative)  {:.3} s",
        record.n,
        record.cost,
        record.gap_bound,
        record.gap_bound / record.cost.max(f64::MIN_POSITIVE),
        record.seconds
    );
    Ok(())
}

/// `rivulet eval-velocity`: Table 2 on scenes simulated by the reference solver.
pub fn eval_velocity(args: &EvalVelocityArgs) -> Result<()> {
    if let Some(j) = &args.json {
        refuse_existing_file(j, args.force)?;
    }
    let names: Vec<String> = if args.scenes.is_empty() {
        rivulet_scene::FALLING_SHAPES.map(String::from).to_vec()
    } else {
        args.scenes.clone()
    };
    let params = EvalVelocityParams {
        scenes: names
            .iter()
            .map(|n| Scene::load_or_builtin(n))
            .collect::<Result<_, _>>()?,
        seconds: args.seconds,
        sigma: args.sigma,
        smooth: args.smooth,
        seed: args.seed,
    };
    let pb = bar(0, "{spinner} {msg} {bar:30} {pos}/{len} frame pairs");
    let table = velocity_eval::eval_velocity(&params, &mut |scene, done, total| {
        pb.set_length(total as u64);
        pb.set_position(done as u64);
        pb.set_message(scene.to_string());
    })?;
    pb.finish_and_clear();
    print!("{}", velocity_eval::markdown(&table));
    if let Some(j) = &args.json {
        write_json(j, &table)?;
    }
    Ok(())
}
