//! Iterations and time per `solve_dynamics` for ~2,000 and ~16,000 particles, as ratios
//! against baselines run side by side (the machines are shared and noisy).
//!
//! The scenes are the dam break of the reference-solver measurements (a 1.6×1.2×1.2 m block
//! in a 4×3×1.5 m tank), and the same at half size. Two initial guesses:
//! - `squeezed`: the block compressed by 10 % along every axis, resting on the floor;
//! - `falling`: the block 2r above the floor with Y⁰ = g·dt² plus a ±0.2r pseudo-random
//!   error standing in for the predictor's.
//!
//! Baselines, timed in the same loop: one neighbour search of the block and one 1/50 s frame
//! of the reference DFSPH solver on it.
//!
//! Run: `cargo run --release -p rivulet-energy --example solve_bench [repeats [c_per_particle]]`
//! (set `RAYON_NUM_THREADS=1` for single-thread figures).

use std::time::Instant;

use glam::Vec3;
use rivulet_energy::{Method, Solver, SolverConfig};
use rivulet_geometry::{sample_surface, TriMesh};
use rivulet_neighbors::CellList;
use rivulet_sph::{Dfsph, FluidInit, SolverSettings};

const R: f32 = 0.025;
const S: f32 = 2.0 * R;
const DT: f32 = 0.02;

fn block(min: Vec3, n: [usize; 3], spacing: f32) -> Vec<Vec3> {
    let mut v = Vec::with_capacity(n[0] * n[1] * n[2]);
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                v.push(min + Vec3::new(i as f32, j as f32, k as f32) * spacing);
            }
        }
    }
    v
}

/// A fixed pseudo-random error in [−a, a]³ per particle (a hash, so runs are identical).
fn error(i: usize, a: f32) -> Vec3 {
    let h = |k: u64| {
        let mut z = (i as u64).wrapping_mul(0x9E3779B97F4A7C15).wrapping_add(k);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58476D1CE4E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D049BB133111EB);
        ((z >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    Vec3::new(h(1), h(2), h(3)) * a
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(f64::total_cmp);
    v[v.len() / 2]
}

/// Wall-clock milliseconds of `f`.
fn ms<T>(f: impl FnOnce() -> T) -> (f64, T) {
    let t = Instant::now();
    let out = f();
    (t.elapsed().as_secs_f64() * 1e3, out)
}

/// One 1/50 s frame of the reference DFSPH solver (rivulet-sph, default settings: CFL steps
/// of at most 5 ms) from the block at rest, in ms.
fn dfsph_frame(x: &[Vec3], boundary: &[Vec3]) -> f64 {
    let n = x.len();
    let init = FluidInit {
        positions: x.to_vec(),
        velocities: vec![Vec3::ZERO; n],
        rest_density: vec![1000.0; n],
        viscosity: vec![0.0; n],
    };
    let mut sph = Dfsph::new(SolverSettings::default(), init, boundary).expect("valid scene");
    ms(|| {
        while sph.time() < DT as f64 - 1e-9 {
            sph.step().expect("stable");
        }
    })
    .0
}

fn main() {
    let repeats: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5)
        .max(1);
    // Optional: c_threshold per particle (c_threshold = n × this), instead of the default.
    // Either way the absolute rule alone decides (c_threshold_per_particle = 0), with the
    // skin of r/2, as when the table of docs/learned-solvers.md was measured.
    let per_particle: Option<f64> = std::env::args().nth(2).and_then(|s| s.parse().ok());
    println!(
        "threads {}, medians of {repeats}, c_threshold {}; baselines in the same loop: one neighbour search \
         (CellList at h) and one DFSPH frame (1/50 s) of the same block",
        rayon::current_num_threads(),
        per_particle.map_or(
            format!("{}", SolverConfig::default().c_threshold),
            |t| format!("n × {t}")
        )
    );
    println!(
        "{:>6} {:>9} {:>7} {:>5} {:>4} {:>9} {:>9} {:>9} {:>9} {:>9} {:>8} {:>8}",
        "fluid",
        "guess",
        "method",
        "iters",
        "nbs",
        "c0",
        "c",
        "solve ms",
        "search ms",
        "dfsph ms",
        "/search",
        "/dfsph"
    );
    for scale in [0.5f32, 1.0] {
        let tank = Vec3::new(4.0, 3.0, 1.5) * scale;
        let s = sample_surface(&TriMesh::box_mesh(Vec3::ZERO, tank), R, 1);
        let normals: Vec<Vec3> = s.normals.iter().map(|n| -*n).collect();
        let n = [
            (32.0 * scale) as usize,
            (24.0 * scale) as usize,
            (24.0 * scale) as usize,
        ];
        let rest = block(Vec3::splat(S), n, S);
        for guess in ["squeezed", "falling"] {
            let (x, y0): (Vec<Vec3>, Vec<Vec3>) = if guess == "squeezed" {
                let x = block(Vec3::splat(S), n, 0.9 * S);
                let y0 = vec![Vec3::ZERO; x.len()];
                (x, y0)
            } else {
                let g = Vec3::new(0.0, -9.81, 0.0) * DT * DT;
                let y0 = (0..rest.len()).map(|i| g + error(i, 0.2 * R)).collect();
                (rest.clone(), y0)
            };
            let p: Vec<Vec3> = x.iter().zip(&y0).map(|(a, b)| *a + *b).collect();
            for method in [Method::Global, Method::Jacobi] {
                let defaults = SolverConfig::default();
                let config = SolverConfig {
                    method,
                    c_threshold: per_particle.map_or(defaults.c_threshold, |t| t * x.len() as f64),
                    c_threshold_per_particle: 0.0,
                    skin: 0.5 * defaults.particle_radius,
                    ..defaults
                };
                let h = config.kernel_radius;
                let solver = Solver::new(config, &s.positions, &normals).expect("valid scene");
                let (mut solve, mut search, mut dfsph) = (Vec::new(), Vec::new(), Vec::new());
                let mut last = None;
                for _ in 0..repeats {
                    let (t, sol) = ms(|| solver.solve_dynamics(&x, &y0, None));
                    solve.push(t);
                    last = Some(sol.expect("finite input"));
                    let (t, lists) = ms(|| CellList::new(&p, h).neighbors(&p, h, true));
                    search.push(t);
                    std::hint::black_box(lists);
                    dfsph.push(dfsph_frame(&rest, &s.positions));
                }
                let sol = last.expect("one repeat");
                // Ratios per repeat (each solve against the baselines timed right after it),
                // then their median: slow spells of the shared machine hit both sides.
                let rs = median(solve.iter().zip(&search).map(|(a, b)| a / b).collect());
                let rd = median(solve.iter().zip(&dfsph).map(|(a, b)| a / b).collect());
                let (a, b, d) = (median(solve), median(search), median(dfsph));
                println!(
                    "{:>6} {:>9} {:>7} {:>5} {:>4} {:>9.2e} {:>9.2e} {:>9.1} {:>9.2} {:>9.1} {:>8.1} {:>8.2}{}",
                    x.len(),
                    guess,
                    format!("{method:?}").to_lowercase(),
                    sol.iterations,
                    sol.rebuilds,
                    sol.history[0],
                    sol.terms.constraint(),
                    a,
                    b,
                    d,
                    rs,
                    rd,
                    if sol.converged { "" } else { "  not converged" }
                );
            }
        }
    }
}
