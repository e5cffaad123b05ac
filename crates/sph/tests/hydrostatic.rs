//! Physical checks of the DFSPH solver on small scenes with hand-made boundaries.

use glam::Vec3;
use rivulet_sph::{Dfsph, FluidInit, SolverSettings, ViscosityMethod};

/// Boundary particles on the five walls (open top) of an axis-aligned box, on a square
/// grid of spacing `s`.
fn open_box(min: Vec3, max: Vec3, s: f32) -> Vec<Vec3> {
    let mut out = Vec::new();
    let n = ((max - min) / s).round();
    let (nx, ny, nz) = (n.x as i32, n.y as i32, n.z as i32);
    let p = |i: i32, j: i32, k: i32| min + Vec3::new(i as f32, j as f32, k as f32) * s;
    for i in 0..=nx {
        for k in 0..=nz {
            out.push(p(i, 0, k));
        }
    }
    for j in 1..=ny {
        for i in 0..=nx {
            out.push(p(i, j, 0));
            out.push(p(i, j, nz));
        }
        for k in 1..nz {
            out.push(p(0, j, k));
            out.push(p(nx, j, k));
        }
    }
    out
}

fn block(min: Vec3, counts: [i32; 3], spacing: f32) -> Vec<Vec3> {
    let mut out = Vec::new();
    for i in 0..counts[0] {
        for j in 0..counts[1] {
            for k in 0..counts[2] {
                out.push(min + (Vec3::new(i as f32, j as f32, k as f32) + 0.5) * spacing);
            }
        }
    }
    out
}

fn fluid(positions: Vec<Vec3>, viscosity: f32) -> FluidInit {
    let n = positions.len();
    FluidInit {
        positions,
        velocities: vec![Vec3::ZERO; n],
        rest_density: vec![1000.0; n],
        viscosity: vec![viscosity; n],
    }
}

#[test]
fn hydrostatic_tank_settles() {
    let r = 0.025;
    let settings = SolverSettings {
        particle_radius: r,
        max_error_pct: 0.01,
        ..Default::default()
    };
    let boundary = open_box(Vec3::ZERO, Vec3::new(0.5, 0.8, 0.5), r);
    // SPlisHSPlasH-style block: a gap of 2r to the walls.
    let water = block(Vec3::splat(r), [9, 8, 9], 2.0 * r);
    let n = water.len();
    let mut solver = Dfsph::new(settings, fluid(water, 0.01), &boundary).unwrap();
    let mut last: rivulet_sph::StepStats = Default::default();
    let mut avg_tail = 0.0;
    let mut tail = 0;
    while solver.time() < 5.0 {
        last = solver.step().unwrap();
        if solver.time() > 4.5 {
            avg_tail += last.density_error_avg;
            tail += 1;
        }
    }
    let avg = avg_tail / tail as f64;
    eprintln!(
        "avg density error {:.4} %, max speed {}",
        avg * 100.0,
        last.max_speed
    );
    assert!(avg < 1e-3, "average density error {:.4} %", avg * 100.0);
    assert!(last.max_speed < 0.05, "max speed {} m/s", last.max_speed);
    // Nobody leaks through the walls or floor.
    let x = solver.positions();
    assert_eq!(x.len(), n);
    for p in &x {
        assert!(
            p.y > 0.0 && p.x > 0.0 && p.x < 0.5 && p.z > 0.0 && p.z < 0.5,
            "{p}"
        );
    }
    // The column settles from 8 layers of 2r (height 0.4 m) with 0.8·(2r)³ particles
    // spread over the tank: its top ends below the start and above 0.8 of the volume.
    let top = x.iter().map(|p| p.y).fold(0.0f32, f32::max);
    assert!(top < 0.42 && top > 0.25, "top particle at {top}");
}

#[test]
fn free_fall_follows_gravity() {
    let r = 0.025;
    let water = block(Vec3::new(0.0, 1.0, 0.0), [4, 4, 4], 2.0 * r);
    let mut solver = Dfsph::new(
        SolverSettings {
            particle_radius: r,
            ..Default::default()
        },
        fluid(water.clone(), 0.0),
        &[],
    )
    .unwrap();
    while solver.time() < 0.2 {
        solver.step().unwrap();
    }
    let t = solver.time() as f32;
    let x = solver.positions();
    let mean_dy: f32 = x.iter().zip(&water).map(|(a, b)| a.y - b.y).sum::<f32>() / x.len() as f32;
    // Symplectic Euler over steps of ≤ 5 ms: within one step's drop of ½gt².
    let exact = -0.5 * 9.81 * t * t;
    assert!(
        (mean_dy - exact).abs() < 9.81 * t * 0.005 + 1e-3,
        "{mean_dy} vs {exact}"
    );
    let v = solver.velocities();
    assert!(v
        .iter()
        .all(|v| (v.y + 9.81 * t).abs() < 1e-3 && v.x.abs() < 1e-4));
}

/// Mean rate of stretching `|(v_i − v_j)·x_ij| / |x_ij|²` over close pairs: zero for a
/// rigid motion, which viscosity cannot (and must not) damp.
fn stretching_rate(x: &[Vec3], v: &[Vec3], within: f32) -> f32 {
    let (mut sum, mut count) = (0.0, 0);
    for i in 0..x.len() {
        for j in 0..i {
            let d = x[i] - x[j];
            if d.length() < within {
                sum += ((v[i] - v[j]).dot(d) / d.length_squared()).abs();
                count += 1;
            }
        }
    }
    sum / count as f32
}

#[test]
fn high_viscosity_is_stable_and_damps_motion() {
    // A lava-like viscosity (ν = 20 m²/s) with an initial shear: the implicit solve must
    // stay bounded and reduce the flow to a rigid motion (the shear's rotation remains).
    let r = 0.025;
    let water = block(Vec3::new(0.0, 0.0, 0.0), [6, 6, 6], 2.0 * r);
    let n = water.len();
    let mut init = fluid(water, 20.0);
    init.velocities = init
        .positions
        .iter()
        .map(|p| Vec3::new(p.y * 4.0, 0.0, 0.0))
        .collect();
    let before = stretching_rate(&init.positions, &init.velocities, 3.0 * r);
    let settings = SolverSettings {
        particle_radius: r,
        gravity: [0.0; 3],
        viscosity_method: ViscosityMethod::Implicit,
        viscosity_tolerance: 1e-4,
        ..Default::default()
    };
    let mut solver = Dfsph::new(settings, init, &[]).unwrap();
    for _ in 0..40 {
        let stats = solver.step().unwrap();
        assert!(stats.max_speed < 1.3, "speed grew to {}", stats.max_speed);
    }
    let v = solver.velocities();
    let after = stretching_rate(&solver.positions(), &v, 3.0 * r);
    assert!(
        after < 0.05 * before,
        "stretching rate {before} -> {after} 1/s"
    );
    // Momentum is conserved by the symmetric operator.
    let mean = v.iter().copied().sum::<Vec3>() / n as f32;
    assert!((mean.x - 0.15 * 4.0).abs() < 0.05, "mean vx {}", mean.x);
}

#[test]
fn explicit_and_implicit_viscosity_agree_when_small() {
    // For small ν·dt/h² both integrations of the same operator give the same flow.
    let r = 0.025;
    let water = block(Vec3::ZERO, [6, 6, 6], 2.0 * r);
    let run = |method| {
        let mut init = fluid(water.clone(), 0.01);
        init.velocities = init
            .positions
            .iter()
            .map(|p| Vec3::new((p.y * 20.0).sin(), 0.0, 0.0))
            .collect();
        let settings = SolverSettings {
            particle_radius: r,
            gravity: [0.0; 3],
            viscosity_method: method,
            viscosity_tolerance: 1e-5,
            max_time_step: 0.001,
            ..Default::default()
        };
        let mut solver = Dfsph::new(settings, init, &[]).unwrap();
        for _ in 0..10 {
            solver.step().unwrap();
        }
        solver.velocities()
    };
    let (a, b, c) = (
        run(ViscosityMethod::Explicit),
        run(ViscosityMethod::Implicit),
        run(ViscosityMethod::None),
    );
    let diff = |p: &[Vec3], q: &[Vec3]| {
        p.iter()
            .zip(q)
            .map(|(x, y)| (*x - *y).length())
            .fold(0.0, f32::max)
    };
    assert!(
        diff(&a, &b) < 0.2 * diff(&a, &c),
        "explicit vs implicit {} vs effect {}",
        diff(&a, &b),
        diff(&a, &c)
    );
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let r = 0.04;
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let boundary = open_box(Vec3::ZERO, Vec3::new(0.8, 0.8, 0.8), r);
            let mut init = fluid(block(Vec3::splat(r), [7, 6, 7], 2.0 * r), 0.05);
            init.velocities = init
                .positions
                .iter()
                .map(|p| Vec3::new(p.y, 0.0, -p.x))
                .collect();
            let mut solver = Dfsph::new(
                SolverSettings {
                    particle_radius: r,
                    ..Default::default()
                },
                init,
                &boundary,
            )
            .unwrap();
            for _ in 0..60 {
                solver.step().unwrap();
            }
            solver.positions()
        })
    };
    let (one, two, three) = (run(1), run(2), run(3));
    assert!(one
        .iter()
        .zip(&two)
        .all(|(a, b)| a.to_array() == b.to_array()));
    assert!(one
        .iter()
        .zip(&three)
        .all(|(a, b)| a.to_array() == b.to_array()));
}

#[test]
fn surface_tension_rounds_a_cube() {
    // Without gravity, a cube of water with surface tension pulls its corners in; without
    // surface tension it keeps its shape.
    let r = 0.025;
    let run = |gamma: f32| {
        let cube = block(Vec3::ZERO, [8, 8, 8], 2.0 * r);
        let settings = SolverSettings {
            particle_radius: r,
            gravity: [0.0; 3],
            surface_tension: gamma,
            ..Default::default()
        };
        let mut solver = Dfsph::new(settings, fluid(cube, 0.01), &[]).unwrap();
        while solver.time() < 0.5 {
            solver.step().unwrap();
        }
        let x = solver.positions();
        let c = x.iter().copied().sum::<Vec3>() / x.len() as f32;
        let d: Vec<f32> = x.iter().map(|p| (*p - c).length()).collect();
        // Ratio of the farthest particle to the mean distance: √3·(…) for a cube corner,
        // lower for a rounder body.
        d.iter().copied().fold(0.0, f32::max) / (d.iter().sum::<f32>() / d.len() as f32)
    };
    let (without, with) = (run(0.0), run(1.0));
    eprintln!("corner/mean {without} -> {with}");
    assert!(
        with < 0.95 * without,
        "corner/mean distance {without} without, {with} with surface tension"
    );
}
