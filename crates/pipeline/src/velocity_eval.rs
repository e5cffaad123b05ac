//! The paper's Table 2 for our data (`rivulet eval-velocity`): the velocity fields that
//! nearest-neighbour and optimal (Hungarian) matching infer between consecutive frames,
//! against the reference solver's velocities.
//!
//! Each scene is simulated at 50 fps. Every pair of consecutive frames is jittered by
//! Gaussian noise (a reconstruction's error) and the second frame shuffled (a
//! reconstruction has no particle identity); the truth is the mid-step velocity
//! (v_k + v_{k+1}) / 2 of each particle of frame k.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_matching::velocity::{infer_velocities, Method, VelocityOptions};
use rivulet_scene::Scene;
use serde::Serialize;

use crate::PipelineError;

/// The rows of the table: the matching methods, as named in its JSON.
pub const METHODS: [&str; 4] = ["nearest", "hungarian", "hungarian+mean", "hungarian+smooth"];

const FPS: f64 = 50.0;

/// What [`eval_velocity`] evaluates.
#[derive(Clone, Debug)]
pub struct EvalVelocityParams {
    /// The scenes, with their fluid bodies.
    pub scenes: Vec<Scene>,
    /// Simulated seconds per scene (0.3 s keeps the four falling shapes in free fall).
    pub seconds: f64,
    /// Position noise, as a fraction of the particle spacing 2r (per coordinate).
    pub sigma: f64,
    /// Radius of the smoothed row, in particle spacings.
    pub smooth: f64,
    pub seed: u64,
}

/// One scene's column.
#[derive(Serialize, Clone, Debug)]
pub struct SceneResult {
    pub scene: String,
    pub particles: usize,
    pub frame_pairs: usize,
    /// MSE per method: mean over frame pairs and particles of |v̂ − v|², (m/s)².
    pub mse: std::collections::BTreeMap<String, f64>,
}

/// The table, as `--json` writes it.
#[derive(Serialize, Clone, Debug)]
pub struct VelocityTable {
    pub seconds: f64,
    pub fps: f64,
    pub sigma_m: f64,
    pub smooth_radius_m: f64,
    pub seed: u64,
    pub ground_truth: &'static str,
    pub scenes: Vec<SceneResult>,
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

/// Evaluates every scene (see the module doc); `progress(scene, pairs done, pairs)` after
/// each frame pair.
pub fn eval_velocity(
    p: &EvalVelocityParams,
    progress: &mut dyn FnMut(&str, usize, usize),
) -> Result<VelocityTable, PipelineError> {
    if !(p.seconds.is_finite() && p.seconds >= 2.0 / FPS) {
        return Err(PipelineError::Invalid(format!(
            "--seconds must be at least 0.04 (two frames at 50 fps), got {}",
            p.seconds
        )));
    }
    if !(p.sigma.is_finite() && p.sigma >= 0.0) {
        return Err(PipelineError::Invalid(format!(
            "--sigma must be ≥ 0, got {}",
            p.sigma
        )));
    }
    if !(p.smooth.is_finite() && p.smooth > 0.0) {
        return Err(PipelineError::Invalid(format!(
            "--smooth must be positive, got {}",
            p.smooth
        )));
    }
    let dt = 1.0 / FPS;
    let mut results = Vec::new();
    let (mut sigma_m, mut smooth_m) = (0.0, 0.0);
    for scene in &p.scenes {
        let mut scene = scene.clone();
        scene.duration = Some(p.seconds);
        scene.fps = FPS;
        let record = rivulet_dataset::simulate_record(&scene, |_| {})
            .map_err(|e| PipelineError::Invalid(e.to_string()))?;
        let name = scene.name.clone();
        let spacing = 2.0 * record.particle_radius as f64;
        sigma_m = p.sigma * spacing;
        smooth_m = p.smooth * spacing;
        let mut sums = [0.0f64; 4];
        let pairs = record.frames - 1;
        for k in 0..pairs {
            // Seeded by scene name and frame, so a scene's figures do not depend on the
            // other scenes evaluated with it.
            let mut rng = ChaCha8Rng::seed_from_u64(p.seed ^ fnv1a(&name) ^ k as u64);
            let (pa, va) = (record.frame_positions(k), record.frame_velocities(k));
            let (pb, vb) = (
                record.frame_positions(k + 1),
                record.frame_velocities(k + 1),
            );
            let a = jittered(pa, sigma_m, &mut rng);
            // B in a shuffled order: a reconstruction has no particle identity.
            let mut order: Vec<usize> = (0..pb.len()).collect();
            for i in (1..order.len()).rev() {
                order.swap(i, rng.random_range(0..=i));
            }
            let b_sorted = jittered(pb, sigma_m, &mut rng);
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
                let field = infer_velocities(&a, &b, &opts).map_err(|e| {
                    PipelineError::Invalid(format!("{name}, frames {k} → {}: {e}", k + 1))
                })?;
                let se: f64 = field
                    .velocities
                    .iter()
                    .zip(&gt)
                    .map(|(v, g)| (0..3).map(|d| (v[d] as f64 - g[d]).powi(2)).sum::<f64>())
                    .sum();
                sums[m] += se / a.len() as f64;
            }
            progress(&name, k + 1, pairs);
        }
        results.push(SceneResult {
            scene: name,
            particles: record.particles,
            frame_pairs: pairs,
            mse: METHODS
                .iter()
                .zip(sums)
                .map(|(m, s)| (m.to_string(), s / pairs as f64))
                .collect(),
        });
    }
    Ok(VelocityTable {
        seconds: p.seconds,
        fps: FPS,
        sigma_m,
        smooth_radius_m: smooth_m,
        seed: p.seed,
        ground_truth: "(v_k + v_{k+1}) / 2 of the reference solver, per particle of frame k",
        scenes: results,
    })
}

/// The table as Markdown (MSE ×10⁻³ m²/s²), with its settings above it.
pub fn markdown(t: &VelocityTable) -> String {
    let mut s = format!(
        "MSE of the velocity field (×10⁻³ m²/s²), {} s at 50 fps, noise σ = {:.4} m, smoothing radius {:.3} m, seed {}\n\n",
        t.seconds, t.sigma_m, t.smooth_radius_m, t.seed
    );
    let header: Vec<&str> = t.scenes.iter().map(|r| r.scene.as_str()).collect();
    s += &format!("| method | {} |\n", header.join(" | "));
    s += &format!("|---|{}\n", "---|".repeat(header.len()));
    for m in METHODS {
        let cells: Vec<String> = t
            .scenes
            .iter()
            .map(|r| format!("{:.3}", r.mse[m] * 1e3))
            .collect();
        s += &format!("| {m} | {} |\n", cells.join(" | "));
    }
    s
}
