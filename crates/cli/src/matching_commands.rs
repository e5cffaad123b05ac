//! `rivulet velocity`, `rivulet match` and `rivulet eval-velocity` (§3.1, Table 2).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rivulet_matching::velocity::{infer_velocities, Method, VelocityOptions};
use rivulet_matching::{optimal_assignment, Assignment, AssignmentOptions};
use rivulet_particles::write_json;
use rivulet_particles::{read_particles, FrameFormat, FrameWriter, ParticleSet};
use rivulet_pipeline::velocity_eval::{self, EvalVelocityParams};
use serde::Serialize;

use crate::commands::{bar, load_scene};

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

fn refuse_existing(path: &Path, force: bool) -> Result<()> {
    if path.exists() && !force {
        bail!(
            "{}: exists; choose another path or pass --force to replace it",
            path.display()
        );
    }
    Ok(())
}

fn read_cloud(path: &Path) -> Result<ParticleSet> {
    let set = read_particles(path)?;
    if set.is_empty() {
        bail!("{}: the file holds no particles", path.display());
    }
    Ok(set)
}

/// Reads both clouds and infers the velocities of `from`'s particles.
fn velocity_pair(
    from: &Path,
    to: &Path,
    opts: &VelocityOptions,
) -> Result<(ParticleSet, Option<Assignment>)> {
    let (a, b) = (read_cloud(from)?, read_cloud(to)?);
    let field = infer_velocities(&a.positions, &b.positions, opts)
        .with_context(|| format!("{} → {}", from.display(), to.display()))?;
    let set = ParticleSet {
        positions: a.positions,
        velocities: Some(field.velocities),
        ..Default::default()
    };
    Ok((set, field.assignment))
}

/// The particle frames of a folder, sorted by frame number.
fn list_frames(dir: &Path) -> Result<Vec<(u64, PathBuf)>> {
    let mut frames = Vec::new();
    for entry in
        std::fs::read_dir(dir).with_context(|| format!("{}: cannot list", dir.display()))?
    {
        let path = entry
            .with_context(|| format!("{}: cannot list", dir.display()))?
            .path();
        let name = path
            .file_name()
            .map(|n| n.to_string_lossy().to_ascii_lowercase())
            .unwrap_or_default();
        let particle = [".ply", ".vtu", ".vtk", ".bgeo", ".bgeo.gz"]
            .iter()
            .any(|e| name.ends_with(e));
        if particle && !name.starts_with('.') && name != "boundary.ply" {
            if let Some(k) = rivulet_dataset::frame_number(&path) {
                frames.push((k, path));
            }
        }
    }
    frames.sort();
    if let Some(w) = frames.windows(2).find(|w| w[0].0 == w[1].0) {
        bail!(
            "{}: two frames numbered {} ({} and {})",
            dir.display(),
            w[0].0,
            w[0].1.display(),
            w[1].1.display()
        );
    }
    if frames.len() < 2 {
        bail!(
            "{}: needs at least two numbered particle frames, found {}",
            dir.display(),
            frames.len()
        );
    }
    Ok(frames)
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
        let frames = list_frames(&args.from)?;
        let mut writer = FrameWriter::new(&args.out, FrameFormat::Ply, "velocity")?;
        let out_path = |k: u64| args.out.join(format!("velocity_{k:05}.ply"));
        for (k, _) in &frames[..frames.len() - 1] {
            refuse_existing(&out_path(*k), args.force)?;
        }
        let pb = bar(
            frames.len() as u64 - 1,
            "{spinner} [{elapsed_precise}] {bar:40} {pos}/{len} frame pairs ({eta} left)",
        );
        let started = Instant::now();
        for w in frames.windows(2) {
            let ((k, a), (_, b)) = (&w[0], &w[1]);
            let (set, _) = velocity_pair(a, b, &opts)?;
            writer.write_frame(*k as usize, *k as f64 * args.dt, &set)?;
            pb.inc(1);
        }
        pb.finish_and_clear();
        eprintln!(
            "{}: {} velocity frames ({label}) in {:.2} s",
            args.out.display(),
            frames.len() - 1,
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
    refuse_existing(&args.out, args.force)?;
    let started = Instant::now();
    let (set, assignment) = velocity_pair(&args.from, to, &opts)?;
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

/// The `--json` record of `rivulet match`.
#[derive(Serialize)]
struct MatchRecord {
    n: usize,
    cost: f64,
    gap_bound: f64,
    /// Wall time of the assignment (file reading and writing excluded).
    seconds: f64,
    lower_bound: f64,
    /// The EMD as the mean matched distance, metres.
    mean_distance: f64,
    candidate_edges: usize,
    added_edges: usize,
    phases: usize,
    rounds: usize,
    bids: u64,
    epsilon: f64,
}

/// `rivulet match`.
pub fn match_clouds(args: &MatchArgs) -> Result<()> {
    refuse_existing(&args.out, args.force)?;
    if let Some(j) = &args.json {
        refuse_existing(j, args.force)?;
    }
    let (a, b) = (read_cloud(&args.from)?, read_cloud(&args.to)?);
    let t0 = Instant::now();
    let r = optimal_assignment(&a.positions, &b.positions, &args.assignment.options())
        .with_context(|| format!("{} → {}", args.from.display(), args.to.display()))?;
    let seconds = t0.elapsed().as_secs_f64();
    let n = r.target_of.len();
    let mut text = String::with_capacity(16 * n + 100);
    text.push_str(&format!(
        "# n {n} cost {:e} gap_bound {:e} seconds {seconds:.6}\n",
        r.cost, r.gap_bound
    ));
    for (i, j) in r.target_of.iter().enumerate() {
        text.push_str(&format!("{i} {j}\n"));
    }
    rivulet_particles::atomic_write(&args.out, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("{}: cannot write", args.out.display()))?;
    let record = MatchRecord {
        n,
        cost: r.cost,
        gap_bound: r.gap_bound,
        seconds,
        lower_bound: r.lower_bound,
        mean_distance: r.mean_distance(&a.positions, &b.positions),
        candidate_edges: r.stats.candidate_edges,
        added_edges: r.stats.added_edges,
        phases: r.stats.phases,
        rounds: r.stats.rounds,
        bids: r.stats.bids,
        epsilon: r.stats.epsilon,
    };
    if let Some(j) = &args.json {
        write_json(j, &record)?;
    }
    println!(
        "n {n}  cost {:.9e}  gap_bound {:.2e} ({:.1e} relative)  {seconds:.3} s",
        r.cost,
        r.gap_bound,
        r.gap_bound / r.cost.max(f64::MIN_POSITIVE)
    );
    Ok(())
}

/// The methods of Table 2, plus the smoothed field.
/// `rivulet eval-velocity`: Table 2 on scenes simulated by the reference solver.
pub fn eval_velocity(args: &EvalVelocityArgs) -> Result<()> {
    if let Some(j) = &args.json {
        refuse_existing(j, args.force)?;
    }
    let names: Vec<String> = if args.scenes.is_empty() {
        crate::builtin::FALLING_SHAPES.map(String::from).to_vec()
    } else {
        args.scenes.clone()
    };
    let params = EvalVelocityParams {
        scenes: names.iter().map(|n| load_scene(n)).collect::<Result<_>>()?,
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
