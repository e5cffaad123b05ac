//! Tests against slow, obvious references: O(n²) densities in f64, central finite
//! differences of an f64 energy, brute-force checks of the solve's end state.

use glam::{DVec3, Vec3};
use rivulet_geometry::{sample_surface, TriMesh};

use crate::*;

const R: f32 = 0.025;
const S: f32 = 2.0 * R;

/// An nx×ny×nz lattice at spacing `spacing` with its lowest corner at `min`.
fn block(min: Vec3, n: [usize; 3], spacing: f32) -> Vec<Vec3> {
    let mut v = Vec::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                v.push(min + Vec3::new(i as f32, j as f32, k as f32) * spacing);
            }
        }
    }
    v
}

/// Deterministic pseudo-random offsets in [−a, a]³ (a small LCG: no dependency needed
/// for test jitter).
fn jitter(points: &mut [Vec3], a: f32, seed: u64) {
    let mut s = seed
        .wrapping_mul(6364136223846793005)
        .wrapping_add(1442695040888963407);
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
    };
    for p in points {
        *p += Vec3::new(next(), next(), next()) * a;
    }
}

/// Boundary particles of a closed box container from `min` to `max`, normals inward, as
/// the scene crate samples containers.
fn container(min: Vec3, max: Vec3) -> (Vec<Vec3>, Vec<Vec3>) {
    let s = sample_surface(&TriMesh::box_mesh(min, max), R, 7);
    (s.positions, s.normals.iter().map(|n| -*n).collect())
}

fn solver(config: SolverConfig, b: &(Vec<Vec3>, Vec<Vec3>)) -> Solver {
    Solver::new(config, &b.0, &b.1).unwrap()
}

/// The solver for `config` in a 0.4 × 0.35 × 0.4 m box, and a 7 × 6 × 7 block of fluid at
/// `spacing` in its corner, jittered by up to `amplitude` (seeded): the setting of the
/// neighbour-list tests.
fn block_in_box(
    config: SolverConfig,
    spacing: f32,
    amplitude: f32,
    seed: u64,
) -> (Solver, Vec<Vec3>) {
    let b = container(Vec3::ZERO, Vec3::new(0.4, 0.35, 0.4));
    let mut x = block(Vec3::splat(0.6 * R), [7, 6, 7], spacing);
    jitter(&mut x, amplitude, seed);
    (solver(config, &b), x)
}

fn free_solver(config: SolverConfig) -> Solver {
    Solver::new(config, &[], &[]).unwrap()
}

fn zeros(n: usize) -> Vec<Vec3> {
    vec![Vec3::ZERO; n]
}

/// poly6 in f64, written out again for the references.
fn poly6(h: f64, r2: f64) -> f64 {
    if r2 >= h * h {
        0.0
    } else {
        315.0 / (64.0 * std::f64::consts::PI * h.powi(9)) * (h * h - r2).powi(3)
    }
}

/// The cubic spline (Monaghan 1992) in f64 from its textbook form, for the references.
fn cubic_spline(h: f64, r2: f64) -> f64 {
    let q = r2.sqrt() / h;
    let k = 8.0 / (std::f64::consts::PI * h.powi(3));
    if q <= 0.5 {
        k * (6.0 * q.powi(3) - 6.0 * q * q + 1.0)
    } else if q <= 1.0 {
        k * 2.0 * (1.0 - q).powi(3)
    } else {
        0.0
    }
}

/// ρ_i/ρ0 by brute force over all fluid and boundary particles, in f64.
fn reference_ratios(s: &Solver, p: &[DVec3]) -> Vec<f64> {
    let cfg = s.config();
    let h = cfg.kernel_radius as f64;
    let (w, vf): (fn(f64, f64) -> f64, f64) = match cfg.density_kernel {
        DensityKernel::Poly6 => (
            poly6,
            1.0 / rest_lattice_sum(cfg.particle_radius, cfg.kernel_radius),
        ),
        DensityKernel::CubicSpline => (cubic_spline, (2.0 * cfg.particle_radius as f64).powi(3)),
    };
    let b = s.boundary();
    p.iter()
        .map(|&pi| {
            let f: f64 = p.iter().map(|&pj| w(h, (pi - pj).length_squared())).sum();
            let wb: f64 = b
                .positions()
                .iter()
                .zip(b.volumes())
                .map(|(&q, &v)| v as f64 * w(h, (pi - q.as_dvec3()).length_squared()))
                .sum();
            vf * f + wb
        })
        .collect()
}

/// Position Based Fluids' settings: the poly6 density, spiky gradients in the Jacobi step.
fn pbf() -> SolverConfig {
    SolverConfig {
        density_kernel: DensityKernel::Poly6,
        jacobi_gradient: JacobiGradient::Spiky,
        ..Default::default()
    }
}

fn to_d(v: &[Vec3]) -> Vec<DVec3> {
    v.iter().map(|p| p.as_dvec3()).collect()
}

fn add(x: &[Vec3], y: &[Vec3]) -> Vec<Vec3> {
    x.iter().zip(y).map(|(a, b)| *a + *b).collect()
}

#[test]
fn an_interior_lattice_particle_is_at_rest() {
    let x = block(Vec3::ZERO, [9, 9, 9], S);
    let centre = 4 + 9 * 4 + 81 * 4;
    // Poly6 is calibrated on the lattice: exactly at rest.
    let s = free_solver(pbf());
    let d = s.density_ratios(&x, &zeros(x.len())).unwrap();
    assert!((d[centre] - 1.0).abs() < 1e-5, "ρ/ρ0 = {}", d[centre]);
    // A corner particle has a fraction of the neighbours: well below rest.
    assert!(d[0] < 0.6, "{}", d[0]);
    // The calibrated particle volume is close to (2r)³ (poly6 integrates to 1).
    let vf = s.density_constraint().fluid_volume() / S.powi(3);
    assert!((vf - 1.0).abs() < 0.02, "V_f/(2r)³ = {vf}");
    // The cubic spline keeps the reference solver's (2r)³, whose lattice sum at h = 4r is
    // 0.99997.
    let s = free_solver(SolverConfig::default());
    assert_eq!(s.density_constraint().fluid_volume(), S.powi(3));
    let d = s.density_ratios(&x, &zeros(x.len())).unwrap();
    assert!((d[centre] - 1.0).abs() < 1e-4, "ρ/ρ0 = {}", d[centre]);
}

#[test]
fn densities_match_the_brute_force_reference() {
    densities_match_the_brute_force_reference_for(SolverConfig::default());
}

#[test]
fn poly6_densities_match_the_brute_force_reference() {
    densities_match_the_brute_force_reference_for(pbf());
}

fn densities_match_the_brute_force_reference_for(config: SolverConfig) {
    let (lo, hi) = (Vec3::splat(0.0), Vec3::new(0.5, 0.6, 0.4));
    let b = container(lo, hi);
    let s = solver(config.clone(), &b);
    // A jittered block touching the floor and a wall, some particles closer than 2r.
    let mut x = block(Vec3::new(0.03, 0.03, 0.03), [7, 6, 5], 0.9 * S);
    jitter(&mut x, 0.3 * R, 1);
    let mut y = zeros(x.len());
    jitter(&mut y, 0.2 * R, 2);
    let d = s.density_ratios(&x, &y).unwrap();
    let want = reference_ratios(&s, &to_d(&add(&x, &y)));
    let worst = d
        .iter()
        .zip(&want)
        .map(|(a, b)| (*a as f64 - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 2e-5, "largest difference {worst}");
    // The test is not vacuous: the boundary contributes and some particles are compressed.
    assert!(want.iter().any(|&v| v > 1.1));
    let no_wall = reference_ratios(&free_solver(config), &to_d(&add(&x, &y)));
    assert!(want.iter().zip(&no_wall).any(|(a, b)| a - b > 0.1));
}

/// Summing the density again only around the particles that moved gives the bits of the
/// full sum (what lets a Jacobi iteration skip the untouched fluid).
#[test]
fn the_partial_density_update_has_the_bits_of_the_full_sum() {
    let (lo, hi) = (Vec3::splat(0.0), Vec3::new(0.5, 0.6, 0.4));
    let b = container(lo, hi);
    let s = solver(SolverConfig::default(), &b);
    let mut x = block(Vec3::new(0.03, 0.03, 0.03), [7, 6, 5], 0.9 * S);
    jitter(&mut x, 0.3 * R, 1);
    let nb = s.neighborhood(&x, &x);
    let k = s.constraints();
    let before = k.density_ratios(&x, &nb);
    // Move a corner of the block a little (within the lists' skin), leave the rest.
    let mut moved = x.clone();
    let mut d = zeros(x.len());
    jitter(&mut d, 0.05 * R, 3);
    let mut count = 0;
    for (p, d) in moved.iter_mut().zip(&d) {
        if p.x < 0.1 && p.y < 0.1 {
            *p += *d;
            count += 1;
        }
    }
    assert!(count > 5 && count < x.len() / 3, "{count}");
    let full = k.density_ratios(&moved, &nb);
    let partial = k.density_ratios_update(&moved, &x, &before, &nb);
    assert_eq!(full, partial);
    // Not vacuous: the move changed some densities and left others.
    let changed = full.iter().zip(&before).filter(|(a, b)| a != b).count();
    assert!(changed > count && changed < x.len(), "{changed}");
    assert_eq!(k.density_ratios_update(&x, &x, &before, &nb), before);
}

/// The total energy c + metric in f64 at positions p, with the wall pairs `walls` (the
/// boundary constraint's pair set is fixed for a solve; it is part of the energy's
/// definition, not of its numerics).
fn reference_energy(
    s: &Solver,
    x: &[DVec3],
    y: &[DVec3],
    y_hat: &[Vec3],
    a: &[f32],
    walls: &[Vec<u32>],
) -> [f64; 3] {
    let cfg = s.config();
    let p: Vec<DVec3> = x.iter().zip(y).map(|(a, b)| *a + *b).collect();
    let density: f64 = reference_ratios(s, &p)
        .iter()
        .map(|&d| {
            let c = if cfg.unilateral {
                (d - 1.0).max(0.0)
            } else {
                d - 1.0
            };
            c * c
        })
        .sum::<f64>()
        * cfg.density_weight;
    let b = s.boundary();
    let mut boundary = 0.0;
    for (i, w) in walls.iter().enumerate() {
        for &k in w {
            let n = b.normals()[k as usize].as_dvec3();
            let q = b.positions()[k as usize].as_dvec3();
            let v = (cfg.boundary_distance as f64 - n.dot(p[i] - q)).max(0.0);
            boundary += v * v;
        }
    }
    let metric: f64 = (0..y.len())
        .map(|i| a[i] as f64 * (y[i] - y_hat[i].as_dvec3()).length_squared())
        .sum();
    [density, boundary * cfg.boundary_weight, metric]
}

fn walls_of(s: &Solver, x: &[Vec3], y: &[Vec3]) -> Vec<Vec<u32>> {
    let nb = s.neighborhood(x, &add(x, y));
    (0..x.len()).map(|i| nb.walls.of(i).to_vec()).collect()
}

fn check_gradients(config: SolverConfig) {
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.4, 0.4, 0.4));
    let b = container(lo, hi);
    let s = solver(config, &b);
    // A compressed, jittered block pressed into the floor corner, some particles past
    // the walls' d_min.
    let mut x = block(Vec3::new(0.03, 0.03, 0.03), [4, 4, 3], 0.8 * S);
    jitter(&mut x, 0.2 * R, 3);
    let mut y = zeros(x.len());
    jitter(&mut y, 0.4 * R, 4);
    for yi in y.iter_mut().take(6) {
        yi.y -= 0.8 * R;
    }
    let mut y_hat = y.clone();
    jitter(&mut y_hat, 0.3 * R, 5);
    let a: Vec<f32> = (0..x.len()).map(|i| 0.5 + (i % 5) as f32).collect();
    let (terms, grads) = s.gradient(&x, &y, &y_hat, Some(&a)).unwrap();
    let walls = walls_of(&s, &x, &y);
    let (xd, yd) = (to_d(&x), to_d(&y));
    let reference = reference_energy(&s, &xd, &yd, &y_hat, &a, &walls);
    let got = [terms.density, terms.boundary, terms.metric];
    for t in 0..3 {
        assert!(
            (got[t] - reference[t]).abs() <= 1e-4 * reference[t].abs() + 1e-12,
            "term {t}: {} vs reference {}",
            got[t],
            reference[t]
        );
    }
    assert!(
        reference[0] > 1e-2 && reference[1] > 1e-6 && reference[2] > 1e-6,
        "every term is active: {reference:?}"
    );
    let e = 1e-7;
    for (t, g) in [&grads.density, &grads.boundary, &grads.metric]
        .iter()
        .enumerate()
    {
        let scale = g.iter().map(|v| v.length()).fold(0.0f32, f32::max) as f64;
        assert!(scale > 0.0, "term {t} has a zero gradient");
        for i in 0..x.len() {
            for axis in 0..3 {
                let mut yp = yd.clone();
                let mut ym = yd.clone();
                yp[i][axis] += e;
                ym[i][axis] -= e;
                let fd = (reference_energy(&s, &xd, &yp, &y_hat, &a, &walls)[t]
                    - reference_energy(&s, &xd, &ym, &y_hat, &a, &walls)[t])
                    / (2.0 * e);
                let an = g[i][axis] as f64;
                assert!(
                    (an - fd).abs() <= 2e-3 * scale,
                    "term {t}, particle {i}, axis {axis}: analytic {an}, finite difference {fd} (scale {scale})"
                );
            }
        }
    }
}

#[test]
fn gradients_match_finite_differences_unilateral() {
    check_gradients(SolverConfig::default());
}

#[test]
fn poly6_gradients_match_finite_differences() {
    check_gradients(pbf());
}

#[test]
fn gradients_match_finite_differences_bilateral_and_weighted() {
    check_gradients(SolverConfig {
        unilateral: false,
        density_weight: 3.0,
        boundary_weight: 200.0,
        kernel_radius: 3.0 * R,
        ..Default::default()
    });
}

/// A block of 8×8×8 particles squeezed by 10 % along every axis, no boundary.
fn squeezed() -> Vec<Vec3> {
    block(Vec3::ZERO, [8, 8, 8], 0.9 * S)
}

fn assert_monotone(history: &[f64], what: &str) {
    assert!(history.len() > 2, "{what}: {history:?}");
    for w in history.windows(2) {
        assert!(
            w[1] < w[0],
            "{what}: c rose from {} to {}: {history:?}",
            w[0],
            w[1]
        );
    }
}

#[test]
fn c_falls_monotonically_on_a_squeezed_block_for_every_method() {
    let x = squeezed();
    for (kernel, method, grad) in [
        (DensityKernel::Poly6, Method::Global, JacobiGradient::Spiky),
        (DensityKernel::Poly6, Method::Jacobi, JacobiGradient::Spiky),
        (DensityKernel::Poly6, Method::Jacobi, JacobiGradient::Exact),
        (
            DensityKernel::CubicSpline,
            Method::Global,
            JacobiGradient::Spiky,
        ),
        (
            DensityKernel::CubicSpline,
            Method::Jacobi,
            JacobiGradient::Spiky,
        ),
        (
            DensityKernel::CubicSpline,
            Method::Jacobi,
            JacobiGradient::Exact,
        ),
    ] {
        let cfg = SolverConfig {
            density_kernel: kernel,
            method,
            jacobi_gradient: grad,
            max_iterations: 200,
            // The absolute rule of Algorithm 2, checked below; the per-particle bound has
            // its own test.
            c_threshold_per_particle: 0.0,
            ..Default::default()
        };
        let s = free_solver(cfg.clone());
        let sol = s.solve_dynamics(&x, &zeros(x.len()), None).unwrap();
        let what = format!("{kernel:?}/{method:?}/{grad:?}");
        assert_monotone(&sol.history, &what);
        assert!(sol.converged, "{what}: {:?}", sol.history);
        assert!(
            sol.history[0] > 100.0 * cfg.c_threshold,
            "{what}: starts violated"
        );
        // The end state satisfies the density constraint to c_threshold, by brute force.
        let p = to_d(&add(&x, &sol.y));
        let c: f64 = reference_ratios(&s, &p)
            .iter()
            .map(|d| (d - 1.0).max(0.0).powi(2))
            .sum();
        assert!(c < cfg.c_threshold, "{what}: reference c = {c}");
        assert!((sol.terms.constraint() - c).abs() < 1e-6);
        eprintln!(
            "{what}: {} iterations, c {:.3e} → {:.3e}",
            sol.iterations, sol.history[0], c
        );
    }
}

#[test]
fn a_per_particle_threshold_stops_on_the_mean_violation_and_keeps_the_walls() {
    // A squeezed block resting in a box, its bottom layer pushed r/2 into the floor: the
    // density and the wall constraints are both violated at the start.
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.6, 0.6, 0.6));
    let b = container(lo, hi);
    let x = block(Vec3::new(0.1, 0.5 * R, 0.1), [8, 8, 8], 0.9 * S);
    let absolute = SolverConfig {
        max_iterations: 200,
        c_threshold_per_particle: 0.0,
        ..Default::default()
    };
    let tau = SolverConfig::default().c_threshold_per_particle;
    assert!(tau > 0.0);
    let per_particle = SolverConfig {
        c_threshold_per_particle: tau,
        ..absolute.clone()
    };
    let a = solver(absolute.clone(), &b)
        .solve_dynamics(&x, &zeros(x.len()), None)
        .unwrap();
    let s = solver(per_particle, &b);
    let p = s.solve_dynamics(&x, &zeros(x.len()), None).unwrap();
    let n = x.len() as f64;
    assert!(
        a.converged && p.converged,
        "{:?} / {:?}",
        a.history,
        p.history
    );
    assert!(p.history[0] > n * tau, "starts violated: {:?}", p.history);
    // It stops before the absolute rule, on a state above c_threshold that meets the mean
    // bound with the walls held to the absolute c_threshold.
    assert!(
        p.iterations < a.iterations,
        "{} / {}",
        p.iterations,
        a.iterations
    );
    assert!(p.terms.constraint() >= absolute.c_threshold);
    assert!(p.terms.constraint() < n * tau);
    assert!(p.terms.boundary < absolute.c_threshold);
    assert_eq!(p.terms.constraint(), *p.history.last().unwrap());
    // The iterates are the same; only the stop differs.
    assert_eq!(p.history[..], a.history[..p.history.len()]);
    eprintln!(
        "per-particle τ = {tau:e}: {} iterations (c {:.3e}), absolute: {} (c {:.3e})",
        p.iterations,
        p.terms.constraint(),
        a.iterations,
        a.terms.constraint()
    );
}

#[test]
fn the_printed_algorithm_2_step_climbs_and_the_corrected_one_descends() {
    let x = squeezed();
    let s = free_solver(SolverConfig {
        method: Method::Global,
        max_iterations: 1,
        ..Default::default()
    });
    let y0 = zeros(x.len());
    let (t, g) = s.gradient(&x, &y0, &y0, None).unwrap();
    let c = t.constraint();
    let gg: f64 = g.density.iter().map(|v| v.length_squared() as f64).sum();
    let lambda = (-c / (gg + s.config().epsilon)) as f32;
    // A small fraction of the step, so the comparison is about the direction.
    let step = |sign: f32| -> f64 {
        let y: Vec<Vec3> = g
            .density
            .iter()
            .map(|g| *g * (sign * 0.1 * lambda))
            .collect();
        s.energy(&x, &y, &y, None).unwrap().constraint()
    };
    assert!(step(-1.0) > c, "line 8 as printed, ΔY = −λ∇f_c, raises c");
    assert!(step(1.0) < c, "ΔY = +λ∇f_c lowers c");
    let sol = s.solve_dynamics(&x, &y0, None).unwrap();
    assert_eq!(sol.iterations, 1);
    assert!(sol.terms.constraint() < c);
}

/// The wall pairs against brute force over every boundary particle: b within
/// boundary_search of the segment x_i → x_i + Y_i, with x_i at most d_min behind b's
/// tangent plane. Slow particles take the filtered density list, fast ones (here up to
/// 0.4 m per step) the queries along the path.
#[test]
fn wall_pairs_match_the_brute_force_capsule() {
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.5, 0.4, 0.45));
    let b = container(lo, hi);
    let cfg = SolverConfig::default();
    let s = solver(cfg.clone(), &b);
    let mut x = block(Vec3::splat(0.2 * R), [9, 7, 8], S);
    jitter(&mut x, 0.5 * R, 21);
    let mut y = zeros(x.len());
    jitter(&mut y, 2.0 * R, 22);
    for (i, yi) in y.iter_mut().enumerate().step_by(7) {
        *yi *= 1.0 + (i % 9) as f32;
    }
    let walls = walls_of(&s, &x, &y);
    let (rs, dmin) = (cfg.boundary_search as f64, cfg.boundary_distance as f64);
    let (mut pairs, mut fast) = (0, 0);
    for i in 0..x.len() {
        let (a, seg) = (x[i].as_dvec3(), y[i].as_dvec3());
        fast += usize::from(seg.length() + rs > (cfg.kernel_radius + cfg.skin) as f64);
        let want: Vec<u32> = (0..b.0.len() as u32)
            .filter(|&k| {
                let q = s.boundary().positions()[k as usize].as_dvec3();
                let n = s.boundary().normals()[k as usize].as_dvec3();
                let t = ((q - a).dot(seg) / seg.length_squared().max(1e-30)).clamp(0.0, 1.0);
                (a + seg * t - q).length() <= rs && n.dot(a - q) >= -dmin
            })
            .collect();
        assert_eq!(walls[i], want, "particle {i}, Y = {}", y[i]);
        pairs += want.len();
    }
    assert!(
        pairs > 100 && fast > 5,
        "{pairs} pairs, {fast} fast particles"
    );
}

#[test]
fn a_refresh_keeps_the_boundary_lists_of_particles_that_stayed_and_remakes_the_others() {
    let cfg = SolverConfig::default();
    let (s, x) = block_in_box(cfg.clone(), S, 0.3 * R, 31);
    let mut y = zeros(x.len());
    jitter(&mut y, 0.5 * R, 32);
    let p1 = add(&x, &y);
    let mut nb = s.neighborhood(&x, &p1);
    // Every third particle moves 0.8 skin (its lists are remade), the others 0.3 skin.
    let mut dir = zeros(x.len());
    jitter(&mut dir, 1.0, 33);
    let moved = |i: usize| i.is_multiple_of(3);
    let p2: Vec<Vec3> = (0..x.len())
        .map(|i| {
            let d = dir[i].normalize_or(Vec3::X) * cfg.skin * if moved(i) { 0.8 } else { 0.3 };
            p1[i] + d
        })
        .collect();
    let before = nb.clone();
    nb.refresh(s.config(), s.boundary(), &x, &p2);
    let fresh = s.neighborhood(&x, &p2);
    assert_eq!(nb.fluid.offsets, fresh.fluid.offsets);
    assert_eq!(nb.fluid.indices, fresh.fluid.indices);
    let h2 = cfg.kernel_radius * cfg.kernel_radius;
    let (mut kept, mut remade) = (0, 0);
    for (i, &pi) in p2.iter().enumerate() {
        if moved(i) {
            assert_eq!(nb.boundary.of(i), fresh.boundary.of(i), "particle {i}");
            assert_eq!(nb.walls.of(i), fresh.walls.of(i), "particle {i}");
            remade += usize::from(!fresh.walls.of(i).is_empty());
        } else {
            assert_eq!(nb.boundary.of(i), before.boundary.of(i), "particle {i}");
            assert_eq!(nb.walls.of(i), before.walls.of(i), "particle {i}");
            kept += usize::from(!before.walls.of(i).is_empty());
        }
        // Complete for the next skin/2 of motion in any direction: every boundary particle
        // within h of p2 + d, |d| < skin/2, is listed.
        for d in [Vec3::X, -Vec3::Y, Vec3::Z, Vec3::ONE.normalize()] {
            let q = pi + d * (0.49 * cfg.skin);
            for (k, bk) in s.boundary().positions().iter().enumerate() {
                if (q - *bk).length_squared() < h2 {
                    assert!(
                        nb.boundary.of(i).contains(&(k as u32)),
                        "particle {i}, boundary {k}"
                    );
                }
            }
        }
    }
    assert!(kept > 20 && remade > 10, "{kept} kept, {remade} remade");
}

#[test]
fn a_fast_particle_aimed_at_a_wall_ends_on_the_fluid_side() {
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.6, 0.6, 0.6));
    let b = container(lo, hi);
    let dt = 0.02;
    // Two particles: one falling at 15 m/s onto the floor from 3r above it, one flying
    // diagonally at a side wall at 20 m/s; either would end 0.2–0.3 m past the wall.
    let x = vec![Vec3::new(0.3, 3.0 * R, 0.3), Vec3::new(0.5, 0.3, 0.3)];
    let v = [Vec3::new(0.0, -15.0, 0.0), Vec3::new(16.0, -12.0, 0.0)];
    let y0: Vec<Vec3> = v.iter().map(|v| *v * dt).collect();
    assert!(add(&x, &y0).iter().all(|p| p.y < 0.0 || p.x > 0.6));
    for method in [Method::Global, Method::Jacobi] {
        let cfg = SolverConfig {
            method,
            max_iterations: 100,
            c_threshold: 1e-8,
            ..Default::default()
        };
        let d_min = cfg.boundary_distance;
        let s = solver(cfg, &b);
        let sol = s.solve_dynamics(&x, &y0, None).unwrap();
        let (xn, _) = update(&x, &sol.y, dt).unwrap();
        assert!(sol.converged, "{method:?}: {:?}", sol.history);
        // Inside the box by about d_min (up to the blue-noise sampling's tangent planes).
        for p in &xn {
            let inside = (p.x.min(p.y).min(p.z)).min((Vec3::splat(0.6) - *p).min_element());
            assert!(inside > 0.9 * d_min, "{method:?}: {p} is {inside} m inside");
        }
    }
}

#[test]
fn a_free_surface_block_at_rest_is_left_almost_untouched() {
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.8, 0.8, 0.8));
    let b = container(lo, hi);
    // At spacing 2r, 2r from the floor and the walls (the scene crate's fluid gap).
    // PBF's poly6, whose boundary volumes are scaled for that gap; the cubic spline reads
    // the layer next to the walls compressed as the reference solver does, so it is
    // checked on a block without walls.
    let x = block(Vec3::splat(S), [8, 6, 8], S);
    for (kernel, method) in [
        (DensityKernel::Poly6, Method::Global),
        (DensityKernel::Poly6, Method::Jacobi),
        (DensityKernel::CubicSpline, Method::Global),
        (DensityKernel::CubicSpline, Method::Jacobi),
    ] {
        let cfg = SolverConfig {
            density_kernel: kernel,
            method,
            ..Default::default()
        };
        let s = match kernel {
            DensityKernel::Poly6 => solver(cfg.clone(), &b),
            DensityKernel::CubicSpline => free_solver(cfg.clone()),
        };
        let sol = s.solve_dynamics(&x, &zeros(x.len()), None).unwrap();
        let moved = sol.y.iter().map(|y| y.length()).fold(0.0f32, f32::max);
        eprintln!(
            "{kernel:?}/{method:?}: c0 {:.3e}, {} iterations, moved {moved}",
            sol.history[0], sol.iterations
        );
        assert!(sol.converged);
        assert!(
            moved < 0.05 * R,
            "{kernel:?}/{method:?}: a particle moved {moved} m"
        );
    }
    // Bilaterally, the free surface is under-dense and gets pulled in.
    let s = solver(
        SolverConfig {
            unilateral: false,
            ..Default::default()
        },
        &b,
    );
    let e = s
        .energy(&x, &zeros(x.len()), &zeros(x.len()), None)
        .unwrap();
    assert!(e.density > 1.0, "{e:?}");
}

#[test]
fn confident_particles_move_less() {
    // Two particles at half the rest spacing; particle 0 is 9× as confident.
    let x = vec![Vec3::ZERO, Vec3::new(0.5 * S, 0.0, 0.0)];
    let a = [9.0f32, 1.0];
    for method in [Method::Global, Method::Jacobi] {
        let cfg = SolverConfig {
            method,
            max_iterations: 1,
            kernel_radius: 2.5 * R,
            unilateral: false,
            // No clamp on the step, which would hide the ratio.
            max_step: 2.5 * R,
            ..Default::default()
        };
        let s = free_solver(cfg);
        let sol = s.solve_dynamics(&x, &zeros(2), Some(&a)).unwrap();
        let (m0, m1) = (sol.y[0].length(), sol.y[1].length());
        assert!(m1 > 0.0);
        assert!(
            (m0 / m1 - 1.0 / 9.0).abs() < 1e-3,
            "{method:?}: {m0} vs {m1}"
        );
        // And they are pushed apart.
        assert!(sol.y[0].x < 0.0 && sol.y[1].x > 0.0);
    }
}

#[test]
fn non_finite_and_mismatched_input_is_refused() {
    let s = free_solver(SolverConfig::default());
    let x = block(Vec3::ZERO, [3, 3, 3], S);
    let y = zeros(x.len());
    let mut bad = x.clone();
    bad[4].y = f32::NAN;
    assert!(matches!(
        s.solve_dynamics(&bad, &y, None),
        Err(EnergyError::NonFinite {
            what: "positions",
            index: 4,
            ..
        })
    ));
    let mut bad = y.clone();
    bad[2].z = f32::INFINITY;
    assert!(matches!(
        s.solve_dynamics(&x, &bad, None),
        Err(EnergyError::NonFinite {
            what: "Y",
            index: 2,
            ..
        })
    ));
    let mut a = vec![1.0f32; x.len()];
    a[1] = f32::NAN;
    assert!(matches!(
        s.solve_dynamics(&x, &y, Some(&a)),
        Err(EnergyError::NonFinite {
            what: "confidences",
            index: 1,
            ..
        })
    ));
    a[1] = -1.0;
    assert!(matches!(
        s.solve_dynamics(&x, &y, Some(&a)),
        Err(EnergyError::NegativeConfidence { index: 1, .. })
    ));
    assert!(matches!(
        s.solve_dynamics(&x, &y[1..], None),
        Err(EnergyError::Length { what: "Y", .. })
    ));
    assert!(matches!(
        s.energy(&x, &y, &y[1..], None),
        Err(EnergyError::Length { what: "Ŷ", .. })
    ));
    let cfg = SolverConfig::default();
    assert!(matches!(
        Solver::new(cfg.clone(), &[Vec3::new(0.0, f32::NAN, 0.0)], &[Vec3::Y]),
        Err(EnergyError::NonFinite {
            what: "boundary positions",
            ..
        })
    ));
    assert!(matches!(
        Solver::new(cfg.clone(), &[Vec3::ZERO], &[Vec3::new(0.0, 2.0, 0.0)]),
        Err(EnergyError::BadNormal { index: 0, .. })
    ));
    assert!(matches!(
        Solver::new(cfg.clone(), &[Vec3::ZERO], &[]),
        Err(EnergyError::Length { .. })
    ));
    assert!(matches!(
        Solver::new(
            SolverConfig {
                epsilon: -1.0,
                ..cfg
            },
            &[],
            &[]
        ),
        Err(EnergyError::Config {
            field: "epsilon",
            ..
        })
    ));
    assert_eq!(update(&x, &y, 0.0), Err(EnergyError::TimeStep(0.0)));
    assert!(update(&x, &y, f32::NAN).is_err());
    // Zero confidence is allowed (the particle is free to move) and gives finite output.
    let xs = squeezed();
    let a: Vec<f32> = (0..xs.len()).map(|i| (i % 2) as f32).collect();
    let sol = free_solver(SolverConfig::default())
        .solve_dynamics(&xs, &zeros(xs.len()), Some(&a))
        .unwrap();
    assert!(sol.y.iter().all(|y| y.is_finite()) && sol.terms.total().is_finite());
}

#[test]
fn update_is_eq_10() {
    let x = vec![Vec3::new(1.0, 2.0, 3.0), Vec3::ZERO];
    let y = vec![Vec3::new(0.02, -0.04, 0.0), Vec3::new(0.0, 0.0, 0.1)];
    let (xn, v) = update(&x, &y, 0.02).unwrap();
    assert_eq!(
        xn,
        vec![Vec3::new(1.02, 1.96, 3.0), Vec3::new(0.0, 0.0, 0.1)]
    );
    assert!((v[0] - Vec3::new(1.0, -2.0, 0.0)).length() < 1e-5);
    assert!((v[1] - Vec3::new(0.0, 0.0, 5.0)).length() < 1e-5);
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let b = container(Vec3::ZERO, Vec3::splat(0.6));
    let mut x = block(Vec3::splat(0.03), [10, 8, 10], 0.9 * S);
    jitter(&mut x, 0.1 * R, 9);
    let y0: Vec<Vec3> = x
        .iter()
        .map(|p| Vec3::new(0.0, -0.02 - 0.01 * p.x, 0.0))
        .collect();
    for method in [Method::Global, Method::Jacobi] {
        let s = solver(
            SolverConfig {
                method,
                max_iterations: 10,
                ..Default::default()
            },
            &b,
        );
        let run = |threads: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap()
                .install(|| s.solve_dynamics(&x, &y0, None).unwrap())
        };
        let (one, three) = (run(1), run(3));
        assert_eq!(one.y, three.y, "{method:?}");
        assert_eq!(one.history, three.history, "{method:?}");
        assert!(one.iterations > 1);
    }
}

#[test]
fn a_stretched_block_is_not_a_violation_when_unilateral() {
    let x = block(Vec3::ZERO, [6, 6, 6], 1.1 * S);
    let s = free_solver(SolverConfig::default());
    let sol = s.solve_dynamics(&x, &zeros(x.len()), None).unwrap();
    assert!(sol.converged && sol.iterations == 0 && sol.terms.constraint() == 0.0);
    assert!(sol.y.iter().all(|y| *y == Vec3::ZERO));
}

#[test]
fn poly6_fluid_2r_from_a_flat_wall_is_at_rest() {
    let b = container(Vec3::ZERO, Vec3::splat(0.8));
    let x = block(Vec3::splat(S), [8, 6, 8], S);
    let s = solver(pbf(), &b);
    let d = s.density_ratios(&x, &zeros(x.len())).unwrap();
    let idx = |i: usize, j: usize, k: usize| i + 8 * j + 48 * k;
    // Away from edges the blue-noise sampling leaves ±1 %; without the volume scale the
    // floor layer reads 1.09 (the scale is ~2/3).
    for (name, i) in [
        ("floor", idx(4, 0, 4)),
        ("side", idx(0, 3, 4)),
        ("interior", idx(4, 3, 4)),
    ] {
        assert!((d[i] - 1.0).abs() < 0.01, "{name}: ρ/ρ0 = {}", d[i]);
    }
    let scale = s.boundary().rest_scale();
    assert!((0.55..0.8).contains(&scale), "{scale}");
    // The free surface at the top is under-dense.
    assert!(d[idx(4, 5, 4)] < 0.85);
    // The cubic spline keeps the reference solver's Akinci volumes: its fluid rests
    // further from the wall than 2r, and the floor layer here reads compressed.
    let s = solver(SolverConfig::default(), &b);
    assert_eq!(s.boundary().rest_scale(), 1.0);
    let d = s.density_ratios(&x, &zeros(x.len())).unwrap();
    assert!(d[idx(4, 0, 4)] > 1.03, "floor: ρ/ρ0 = {}", d[idx(4, 0, 4)]);
    assert!(
        (d[idx(4, 3, 4)] - 1.0).abs() < 0.01,
        "interior: {}",
        d[idx(4, 3, 4)]
    );
}

#[test]
fn backtracking_keeps_c_falling_for_a_block_pressed_on_a_floor() {
    // Squeezed by 10 % and resting on the floor of a tank: the plain λ steps overshoot
    // here (c rises on some iterations); halving them restores a monotone descent.
    let b = container(Vec3::ZERO, Vec3::new(0.8, 0.6, 0.8));
    let x = block(Vec3::splat(S), [10, 8, 10], 0.9 * S);
    for method in [Method::Global, Method::Jacobi] {
        let run = |backtracking| {
            let cfg = SolverConfig {
                method,
                backtracking,
                max_iterations: 25,
                ..Default::default()
            };
            solver(cfg, &b)
                .solve_dynamics(&x, &zeros(x.len()), None)
                .unwrap()
        };
        let plain = run(0);
        let rises = plain.history.windows(2).filter(|w| w[1] >= w[0]).count();
        eprintln!("{method:?}: plain steps raise c {rises} times");
        let safe = run(10);
        assert_monotone(&safe.history, &format!("{method:?} with backtracking"));
        // The best iterate is returned when not converged.
        let lowest = safe.history.iter().cloned().fold(f64::INFINITY, f64::min);
        assert!(!safe.converged && (safe.terms.constraint() - lowest).abs() < 1e-9 * lowest);
    }
}

#[test]
fn the_exact_jacobi_step_solves_the_linearised_constraint_and_spiky_does_not() {
    // A particle with six neighbours at distance d on the axes: only it is compressed
    // (poly6 at 0.03 m: ρ/ρ0 ≈ 1.07, the arms ≈ 0.82; cubic spline at 0.04 m: ≈ 1.13 and
    // 0.67), so one λ is active and eq. 7–9 predict C(p + tΔp) ≈ (1 − t)·C for small t
    // when ∇W is the exact gradient of the density.
    for (kernel, d) in [
        (DensityKernel::Poly6, 0.03),
        (DensityKernel::CubicSpline, 0.04),
    ] {
        exact_jacobi_rate(kernel, d);
    }
}

fn exact_jacobi_rate(kernel: DensityKernel, d: f32) {
    let mut x = vec![Vec3::ZERO];
    for a in [Vec3::X, Vec3::Y, Vec3::Z] {
        x.push(a * d);
        x.push(-a * d);
    }
    let a: Vec<f32> = (0..7).map(|i| 1.0 + i as f32).collect();
    let w: Vec<f32> = a.iter().map(|a| 1.0 / a).collect();
    let rate = |gradient| {
        let s = free_solver(SolverConfig {
            density_kernel: kernel,
            method: Method::Jacobi,
            jacobi_gradient: gradient,
            ..Default::default()
        });
        let nb = s.neighborhood(&x, &x);
        let k = s.constraints();
        let c = k.violations(&k.density_ratios(&x, &nb));
        assert!(c[0] > 0.05 && c[1..].iter().all(|&c| c == 0.0), "{c:?}");
        let step = k.jacobi_density(&x, &nb, &c, &w);
        let t = 1e-3;
        let moved: Vec<DVec3> = x
            .iter()
            .zip(&step)
            .map(|(x, d)| x.as_dvec3() + d.as_dvec3() * t)
            .collect();
        let c0 = reference_ratios(&s, &to_d(&x))[0] - 1.0;
        let c1 = reference_ratios(&s, &moved)[0] - 1.0;
        // Inverse masses: particle i moves in proportion to w_i (the neighbours are symmetric).
        let ratio = step[6].length() / step[1].length();
        assert!((ratio - w[6] / w[1]).abs() < 1e-3 * ratio, "{ratio}");
        (c1 - c0) / (t * c0)
    };
    let exact = rate(JacobiGradient::Exact);
    assert!((exact + 1.0).abs() < 2e-3, "{kernel:?}: dC/dt = {exact}·C");
    let spiky = rate(JacobiGradient::Spiky);
    assert!(
        (spiky + 1.0).abs() > 0.05,
        "{kernel:?}, spiky: dC/dt = {spiky}·C"
    );
    eprintln!("linearised rate, {kernel:?}: exact {exact}, spiky {spiky}");
}

#[test]
fn vanishing_gradients_neither_blow_up_nor_produce_nan() {
    // Two particles 1e-5 m apart inside a squeezed cluster (the poly6 gradient between
    // them is ~0, so c/(‖g‖² + ε) is large), and two exactly coincident ones (no
    // direction at all).
    let mut x = block(Vec3::ZERO, [3, 3, 3], 0.6 * S);
    x.push(x[13] + Vec3::new(1e-5, 0.0, 0.0));
    x.push(x[4]);
    for method in [Method::Global, Method::Jacobi] {
        let cfg = SolverConfig {
            method,
            max_iterations: 1,
            ..Default::default()
        };
        let max_step = cfg.max_step;
        let sol = free_solver(cfg)
            .solve_dynamics(&x, &zeros(x.len()), None)
            .unwrap();
        assert!(sol.terms.total().is_finite() && sol.y.iter().all(|y| y.is_finite()));
        let longest = sol.y.iter().map(|y| y.length()).fold(0.0f32, f32::max);
        assert!(
            longest > 0.0 && longest <= max_step * (1.0 + 1e-5),
            "{method:?}: {longest}"
        );
        assert!(sol.terms.constraint() < sol.history[0]);
    }
}

/// Every fluid pair closer than `h` at `p` is listed both ways, once, and no list holds
/// its own particle.
fn assert_fluid_lists_complete(nb: &crate::constraint::Neighborhood, p: &[Vec3], h: f32) {
    for i in 0..p.len() {
        let list = nb.fluid.of(i);
        let mut sorted = list.to_vec();
        sorted.sort_unstable();
        sorted.dedup();
        assert_eq!(
            sorted.len(),
            list.len(),
            "particle {i} lists a neighbour twice"
        );
        assert!(!list.contains(&(i as u32)), "particle {i} lists itself");
        for (j, pj) in p.iter().enumerate() {
            if j != i && (p[i] - *pj).length_squared() < h * h {
                assert!(
                    list.contains(&(j as u32)),
                    "pair ({i}, {j}) at {} m is not listed",
                    (p[i] - *pj).length()
                );
            }
        }
    }
}

/// Lists searched at `at` within `radius`, as the network searches them.
fn searched_lists(s: &Solver, at: &[Vec3], radius: f32) -> SearchedLists {
    use rivulet_neighbors::CellList;
    let b = s.boundary().positions();
    SearchedLists {
        at: at.to_vec(),
        radius,
        fluid: CellList::new(at, radius).neighbors(at, radius, true),
        boundary: CellList::new(b, radius).neighbors(at, radius, false),
    }
}

#[test]
fn lists_searched_elsewhere_give_the_lists_of_a_fresh_search() {
    let cfg = SolverConfig {
        skin: 0.5 * R,
        ..Default::default()
    };
    let (h, sk) = (cfg.kernel_radius, cfg.skin);
    let (s, x) = block_in_box(cfg, S, 0.3 * R, 41);
    // The network searched at x* = x + dt·v; the solve starts at x* + Δx with every
    // particle within skin/2 of x* (the searched fluid lists are kept), or with every
    // fifth further, moving fast toward a wall (the fluid lists are built again, those
    // particles' boundary lists too, and their wall pairs come from queries along the
    // path).
    let mut v = zeros(x.len());
    jitter(&mut v, 0.6 * R, 42);
    let at = add(&x, &v);
    let radius = 4.5 * R;
    for far in [false, true] {
        let mut dx = zeros(x.len());
        jitter(&mut dx, 0.2 * sk, 43);
        for (i, d) in dx.iter_mut().enumerate() {
            if far && i % 5 == 0 {
                *d = Vec3::new(-0.2, -1.5 * sk, 0.0);
            }
        }
        let p = add(&at, &dx);
        let searched = searched_lists(&s, &at, radius);
        let nb = crate::constraint::Neighborhood::from_searched(
            s.config(),
            s.boundary(),
            &x,
            &p,
            searched.clone(),
        );
        assert_eq!(nb.fluid.indices == searched.fluid.indices, !far);
        let fresh = s.neighborhood(&x, &p);
        assert_fluid_lists_complete(&nb, &p, h);
        let bp = s.boundary().positions();
        for (i, pi) in p.iter().enumerate() {
            assert_eq!(nb.walls.of(i), fresh.walls.of(i), "particle {i}");
            for (k, q) in bp.iter().enumerate() {
                if (*pi - *q).length() < h + 0.49 * sk {
                    assert!(nb.boundary.of(i).contains(&(k as u32)), "({i}, {k})");
                }
            }
        }
        let walls: usize = (0..p.len()).map(|i| fresh.walls.of(i).len()).sum();
        assert!(walls > 100, "{walls} wall pairs");
    }
}

#[test]
fn a_solve_from_searched_lists_matches_one_that_searches() {
    let cfg = SolverConfig {
        skin: 0.5 * R,
        ..Default::default()
    };
    // A compressed block on the floor: the solve takes several iterations.
    let (s, x) = block_in_box(cfg, 0.9 * S, 0.1 * R, 51);
    let mut y0 = zeros(x.len());
    jitter(&mut y0, 0.3 * R, 52);
    let at: Vec<Vec3> = add(&x, &y0);
    let plain = s.solve_dynamics(&x, &y0, None).unwrap();
    let from = s
        .solve_dynamics_from(&x, &y0, None, Some(searched_lists(&s, &at, 4.5 * R)))
        .unwrap();
    assert!(plain.iterations >= 2, "{:?}", plain.history);
    assert_eq!(from.iterations, plain.iterations);
    assert_eq!(from.converged, plain.converged);
    // The largest coordinate difference from the plain solve's Y.
    let gap = |y: &[Vec3]| {
        (plain.y.iter().zip(y))
            .map(|(a, b)| (*a - *b).abs().max_element())
            .fold(0.0f32, f32::max)
    };
    let far = gap(&from.y);
    assert!(far < 1e-6, "the solves differ by {far} m");
    // Each searched list reversed: the same pairs summed in another order, so a solve that
    // uses them rounds differently from one that searches, by little.
    let mut reversed = searched_lists(&s, &at, 4.5 * R);
    for lists in [&mut reversed.fluid, &mut reversed.boundary] {
        for w in lists.offsets.windows(2) {
            lists.indices[w[0] as usize..w[1] as usize].reverse();
        }
    }
    let other = s
        .solve_dynamics_from(&x, &y0, None, Some(reversed))
        .unwrap();
    assert_ne!(other.y, plain.y, "the searched lists were not used");
    assert_eq!(other.iterations, plain.iterations);
    let far = gap(&other.y);
    assert!(far < 1e-5, "the solves differ by {far} m");
    // Lists searched too narrowly are not used: the very bits of the plain solve.
    let narrow = s
        .solve_dynamics_from(&x, &y0, None, Some(searched_lists(&s, &at, 4.1 * R)))
        .unwrap();
    assert_eq!(narrow.y, plain.y);
    // Malformed lists are refused, naming them.
    let mut bad = searched_lists(&s, &at, 4.5 * R);
    bad.at.pop();
    let e = s.solve_dynamics_from(&x, &y0, None, Some(bad)).unwrap_err();
    assert!(e.to_string().contains("searched positions"), "{e}");
    let mut bad = searched_lists(&s, &at, 4.5 * R);
    bad.boundary.indices[0] = s.boundary().len() as u32;
    let e = s.solve_dynamics_from(&x, &y0, None, Some(bad)).unwrap_err();
    assert!(e.to_string().contains("searched boundary lists"), "{e}");
    let mut bad = searched_lists(&s, &at, 4.5 * R);
    bad.fluid.offsets[3] = bad.fluid.offsets[2] - 1;
    let e = s.solve_dynamics_from(&x, &y0, None, Some(bad)).unwrap_err();
    assert!(e.to_string().contains("offsets decrease"), "{e}");
    // No fluid, and lists without their one offset: refused, not a panic.
    let empty = SearchedLists {
        at: Vec::new(),
        radius: 4.5 * R,
        fluid: Default::default(),
        boundary: Default::default(),
    };
    let e = s
        .solve_dynamics_from(&[], &[], None, Some(empty))
        .unwrap_err();
    assert!(e.to_string().contains("searched fluid lists"), "{e}");
}

/// The spiky gradient in f64 from its textbook form, −45/(π h⁶)·(h − r)²·x/r.
fn spiky_grad(h: f64, x: DVec3) -> DVec3 {
    let r = x.length();
    if r >= h || r <= 1e-9 * h {
        DVec3::ZERO
    } else {
        x * (-45.0 / (std::f64::consts::PI * h.powi(6)) * (h - r).powi(2) / r)
    }
}

#[test]
fn the_jacobi_step_matches_eq_9_summed_over_all_pairs() {
    // A compressed, jittered block on the floor of a container, with unequal inverse
    // masses: eq. 7–9 written out over every pair in f64, with no neighbour lists.
    let (lo, hi) = (Vec3::ZERO, Vec3::new(0.4, 0.35, 0.4));
    let b = container(lo, hi);
    for kernel in [DensityKernel::Poly6, DensityKernel::CubicSpline] {
        let cfg = SolverConfig {
            density_kernel: kernel,
            ..Default::default()
        };
        let s = solver(cfg.clone(), &b);
        let mut x = block(Vec3::splat(0.6 * R), [6, 5, 6], 0.85 * S);
        jitter(&mut x, 0.25 * R, 61);
        let mut w: Vec<f32> = zeros(x.len()).iter().map(|_| 0.0).collect();
        let mut noise = zeros(x.len());
        jitter(&mut noise, 1.0, 62);
        for (w, n) in w.iter_mut().zip(&noise) {
            *w = 1.0 + 0.5 * n.x;
        }
        let nb = s.neighborhood(&x, &x);
        let k = s.constraints();
        let c = k.violations(&k.density_ratios(&x, &nb));
        let violated = c.iter().filter(|&&c| c > 0.0).count();
        assert!(
            violated > 20 && violated < x.len(),
            "{violated} of {} violated",
            x.len()
        );
        let step = k.jacobi_density(&x, &nb, &c, &w);

        let h = cfg.kernel_radius as f64;
        let vf = s.density_constraint().fluid_volume() as f64;
        let bd = s.boundary();
        let p = to_d(&x);
        // ∇_i C_i, then λ_i = −C_i / (Σ_k w_k‖∇_k C_i‖² + ε).
        let own: Vec<DVec3> = p
            .iter()
            .enumerate()
            .map(|(i, &pi)| {
                let fluid: DVec3 = (0..p.len())
                    .filter(|&j| j != i)
                    .map(|j| spiky_grad(h, pi - p[j]) * vf)
                    .sum();
                let wall: DVec3 = bd
                    .positions()
                    .iter()
                    .zip(bd.volumes())
                    .map(|(q, &v)| spiky_grad(h, pi - q.as_dvec3()) * v as f64)
                    .sum();
                fluid + wall
            })
            .collect();
        let lambda: Vec<f64> = (0..p.len())
            .map(|i| {
                if c[i] == 0.0 {
                    return 0.0;
                }
                let others: f64 = (0..p.len())
                    .filter(|&j| j != i)
                    .map(|j| w[j] as f64 * (spiky_grad(h, p[i] - p[j]) * vf).length_squared())
                    .sum();
                let denom = w[i] as f64 * own[i].length_squared() + others + cfg.epsilon;
                -(c[i] as f64) / denom
            })
            .collect();
        // Δp_k = w_k·Σ_i λ_i·∇_k C_i, with ∇_k C_i = −V_f·∇W(p_i − p_k) for i ≠ k.
        let mut largest = 0.0f64;
        let mut worst = 0.0f64;
        for kk in 0..p.len() {
            let mut d = own[kk] * lambda[kk];
            for i in 0..p.len() {
                if i != kk {
                    d -= spiky_grad(h, p[i] - p[kk]) * (vf * lambda[i]);
                }
            }
            let d = d * w[kk] as f64;
            let d = if d.length() > cfg.max_step as f64 {
                d * (cfg.max_step as f64 / d.length())
            } else {
                d
            };
            largest = largest.max(d.length());
            worst = worst.max((d - step[kk].as_dvec3()).length());
        }
        assert!(
            largest > 1e-3 * R as f64,
            "{kernel:?}: the step is {largest} m"
        );
        assert!(
            worst < 1e-4 * largest,
            "{kernel:?}: off by {worst} m of {largest} m"
        );
    }
}
