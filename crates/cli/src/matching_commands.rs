//! `rivulet velocity`, `rivulet match` and `rivulet eval-velocity` (§3.1, Table 2).

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_matching::velocity::{infer_velocities, Method, VelocityOptions};
use rivulet_matching::{optimal_assignment, Assignment, AssignmentOptions};
use rivulet_particles::{read_particles, FrameFormat, FrameWriter, ParticleSet};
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

fn write_json<T: Serialize>(path: &Path, value: &T) -> Result<()> {
    let text = serde_json::to_string_pretty(value)? + "\n";
    rivulet_particles::atomic_write(path, |w| w.write_all(text.as_bytes()))
        .with_context(|| format!("{}: cannot write", path.display()))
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
const EVAL_METHODS: [&str; 4] = ["nearest", "hungarian", "hungarian+mean", "hungarian+smooth"];

#[derive(Serialize)]
struct SceneResult {
    scene: String,
    particles: usize,
    frame_pairs: usize,
    /// MSE per method: mean over frame pairs and particles of |v̂ − v|², (m/s)².
    mse: std::collections::BTreeMap<String, f64>,
}

#[derive(Serialize)]
struct EvalRecord {
    seconds: f64,
    fps: f64,
    sigma_m: f64,
    smooth_radius_m: f64,
    seed: u64,
    ground_truth: &'static str,
    scenes: Vec<SceneResult>,
}

/// The 64-bit FNV-1a hash of a name.
fn fnv1a(name: &str) -> u64 {
    name.bytes().fold(0xcbf2_9ce4_8422_2325, |h, b| {
        (h ^ b as u64).wrapping_mul(0x0100_0000_01b3)
    })
}

/// One standard normal variate (Box–Muller).
fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    (-2.0 * u1.ln()).sqrt() * (2.0 * std::f64::consts::PI * u2).cos()
}

fn jittered(p: &[[f32; 3]], sigma: f64, rng: &mut ChaCha8Rng) -> Vec<[f32; 3]> {
    p.iter()
        .map(|q| q.map(|c| (c as f64 + sigma * gaussian(rng)) as f32))
        .collect()
}

/// Simulates a scene and returns (positions, velocities) at every frame, in the
/// particles' original order.
type Frames = Vec<(Vec<[f32; 3]>, Vec<[f32; 3]>)>;
fn simulate_frames(name: &str, seconds: f64, fps: f64) -> Result<(String, f32, Frames)> {
    let mut scene = load_scene(name)?;
    scene.duration = Some(seconds);
    scene.fps = fps;
    let built = scene.build()?;
    let mut solver = rivulet_sph::Dfsph::new(
        scene.solver.clone(),
        built.fluid_init(),
        &built.boundary.positions,
    )
    .with_context(|| format!("{}", scene.source.display()))?;
    let mut frames: Frames = Vec::new();
    let arr = |v: Vec<glam::Vec3>| v.into_iter().map(<[f32; 3]>::from).collect::<Vec<_>>();
    rivulet_sph::run_frames(
        &mut solver,
        seconds,
        fps,
        |_, s: &rivulet_sph::Dfsph, _| -> Result<(), std::convert::Infallible> {
            frames.push((arr(s.positions()), arr(s.velocities())));
            Ok(())
        },
        |_| {},
    )
    .map_err(|f| anyhow::anyhow!("{}: {}", scene.name, f.1))?;
    Ok((scene.name.clone(), scene.solver.particle_radius, frames))
}

/// `rivulet eval-velocity`: Table 2 on scenes simulated by the reference solver.
pub fn eval_velocity(args: &EvalVelocityArgs) -> Result<()> {
    if let Some(j) = &args.json {
        refuse_existing(j, args.force)?;
    }
    if !(args.seconds.is_finite() && args.seconds >= 0.04) {
        bail!(
            "--seconds must be at least 0.04 (two frames at 50 fps), got {}",
            args.seconds
        );
    }
    if !(args.sigma.is_finite() && args.sigma >= 0.0) {
        bail!("--sigma must be ≥ 0, got {}", args.sigma);
    }
    if !(args.smooth.is_finite() && args.smooth > 0.0) {
        bail!("--smooth must be positive, got {}", args.smooth);
    }
    let fps = 50.0;
    let dt = 1.0 / fps;
    let names: Vec<String> = if args.scenes.is_empty() {
        crate::builtin::FALLING_SHAPES.map(String::from).to_vec()
    } else {
        args.scenes.clone()
    };
    let mut results = Vec::new();
    let (mut sigma_m, mut smooth_m) = (0.0, 0.0);
    for name in &names {
        let t0 = Instant::now();
        let (scene, radius, frames) = simulate_frames(name, args.seconds, fps)?;
        let spacing = 2.0 * radius as f64;
        sigma_m = args.sigma * spacing;
        smooth_m = args.smooth * spacing;
        let mut sums = [0.0f64; 4];
        let pairs = frames.len() - 1;
        let pb = bar(
            pairs as u64,
            "{spinner} {msg} {bar:30} {pos}/{len} frame pairs",
        );
        pb.set_message(scene.clone());
        for k in 0..pairs {
            // Seeded by scene name and frame, so a scene's figures do not depend on the
            // other scenes evaluated with it.
            let mut rng = ChaCha8Rng::seed_from_u64(args.seed ^ fnv1a(&scene) ^ k as u64);
            let (pa, va) = &frames[k];
            let (pb_, vb) = &frames[k + 1];
            let a = jittered(pa, sigma_m, &mut rng);
            // B in a shuffled order: a reconstruction has no particle identity.
            let mut order: Vec<usize> = (0..pb_.len()).collect();
            for i in (1..order.len()).rev() {
                order.swap(i, rng.random_range(0..=i));
            }
            let b_sorted = jittered(pb_, sigma_m, &mut rng);
            let b: Vec<[f32; 3]> = order.iter().map(|&i| b_sorted[i]).collect();
            // Ground truth: the velocity at the middle of the step, (v_k + v_{k+1}) / 2.
            let gt: Vec<[f64; 3]> = va
                .iter()
                .zip(vb)
                .map(|(x, y)| [0, 1, 2].map(|d| 0.5 * (x[d] as f64 + y[d] as f64)))
                .collect();
            let variants = [
                (Method::Nearest, false, None),
                (Method::Hungarian, false, None),
                (Method::Hungarian, true, None),
                (Method::Hungarian, false, Some(smooth_m as f32)),
            ];
            for (m, (method, mean, smooth)) in variants.into_iter().enumerate() {
                let opts = VelocityOptions {
                    method,
                    mean,
                    smooth,
                    dt,
                    ..Default::default()
                };
                let field = infer_velocities(&a, &b, &opts)
                    .with_context(|| format!("{scene}, frames {k} → {}", k + 1))?;
                let se: f64 = field
                    .velocities
                    .iter()
                    .zip(&gt)
                    .map(|(v, g)| (0..3).map(|d| (v[d] as f64 - g[d]).powi(2)).sum::<f64>())
                    .sum();
                sums[m] += se / a.len() as f64;
            }
            pb.inc(1);
        }
        pb.finish_and_clear();
        eprintln!(
            "{scene}: {} particles, {pairs} frame pairs, {:.1} s",
            frames[0].0.len(),
            t0.elapsed().as_secs_f64()
        );
        results.push(SceneResult {
            scene,
            particles: frames[0].0.len(),
            frame_pairs: pairs,
            mse: EVAL_METHODS
                .iter()
                .zip(sums)
                .map(|(m, s)| (m.to_string(), s / pairs as f64))
                .collect(),
        });
    }
    println!(
        "MSE of the velocity field (×10⁻³ m²/s²), {} s at 50 fps, noise σ = {:.4} m, smoothing radius {:.3} m, seed {}\n",
        args.seconds, sigma_m, smooth_m, args.seed
    );
    let header: Vec<&str> = results.iter().map(|r| r.scene.as_str()).collect();
    println!("| method | {} |", header.join(" | "));
    println!("|---|{}", "---|".repeat(header.len()));
    for m in EVAL_METHODS {
        let cells: Vec<String> = results
            .iter()
            .map(|r| format!("{:.3}", r.mse[m] * 1e3))
            .collect();
        println!("| {m} | {} |", cells.join(" | "));
    }
    if let Some(j) = &args.json {
        write_json(
            j,
            &EvalRecord {
                seconds: args.seconds,
                fps,
                sigma_m,
                smooth_radius_m: smooth_m,
                seed: args.seed,
                ground_truth:
                    "(v_k + v_{k+1}) / 2 of the reference solver, per particle of frame k",
                scenes: results,
            },
        )?;
    }
    Ok(())
}
