//! The trait rollout against the loop it replaced, the constraint solve after a predictor
//! that runs into a wall, and the evaluation of the inertial guess on exact motion.

use std::collections::BTreeMap;
use std::path::Path;

use rivulet_cconv::eval::{self as metrics, Solids};
use rivulet_cconv::{model, Architecture, BoundaryParticles, CConvNet};
use rivulet_dataset::SceneRecord;
use rivulet_learn::eval::{evaluate, step_errors};
use rivulet_learn::{
    constraint_config, rollout, Boundary, Constrained, DensityKernel, Inertial, LearnError, Method,
    Predictor, Projected, Rollout, SolverConfig, Step, Stop,
};
use rivulet_scene::Scene;

/// A 0.2 m block of water in a 0.6 m box, thrown at the floor at `vy` m/s.
fn tank(vy: f32) -> Scene {
    let text = format!(
        r#"
name = "tank"
duration = 0.1
[container]
shape = "box"
min = [0, 0, 0]
max = [0.6, 0.6, 0.6]
[[fluid]]
shape = "box"
size = [0.2, 0.2, 0.2]
position = [0.3, 0.2, 0.3]
velocity = [0, {vy}, 0]
"#
    );
    Scene::from_toml(&text, Path::new("tank.toml")).unwrap()
}

struct Setup {
    x: Vec<[f32; 3]>,
    v: Vec<[f32; 3]>,
    nu: Vec<f32>,
    boundary: Boundary,
    cconv_boundary: BoundaryParticles,
    solids: Solids,
}

fn setup(scene: &Scene, arch: &Architecture) -> Setup {
    let built = scene.build().unwrap();
    let b = scene.build_boundary().unwrap();
    let bp: Vec<[f32; 3]> = b.boundary.positions.iter().map(|p| (*p).into()).collect();
    let bn: Vec<[f32; 3]> = b.boundary.normals.iter().map(|p| (*p).into()).collect();
    Setup {
        x: built.fluid.positions.iter().map(|p| (*p).into()).collect(),
        v: built.fluid.velocities.iter().map(|p| (*p).into()).collect(),
        nu: built.fluid.viscosity.clone(),
        boundary: Boundary::new(bp.clone(), bn.clone(), arch),
        cconv_boundary: BoundaryParticles::new(bp, bn, arch.conv_radius),
        solids: Solids::Scene(Box::new(b)),
    }
}

/// Every frame of a rollout, the initial one included.
fn frames(p: &dyn Predictor, s: &Setup, n: usize) -> (Vec<Vec<[f32; 3]>>, Option<Stop>, usize) {
    let mut out = Vec::new();
    let start = Rollout {
        positions: &s.x,
        velocities: &s.v,
        viscosity: &s.nu,
        frames: n,
        max_speed: None,
    };
    let summary = rollout(p, &s.boundary, &s.solids, &start, |f| {
        out.push(f.positions.to_vec());
        Ok(())
    })
    .unwrap();
    (out, summary.stop, summary.penetrations)
}

fn bits(x: &[[f32; 3]]) -> Vec<u32> {
    x.iter().flatten().map(|c| c.to_bits()).collect()
}

#[test]
fn the_trait_rollout_is_bit_identical_to_the_loop_it_replaced() {
    let net = model::load("default").unwrap().net;
    // Thrown at the floor, so that the projection has work to do.
    let s = setup(&tank(-6.0), &net.architecture);
    let n = 8;
    let (got, stop, _) = frames(&net, &s, n);
    let (got_p, _, _) = frames(&Projected(&net), &s, n);
    assert_eq!(stop, None);
    // The loop of `predict` before the trait: `net.step`, and for --project-boundary
    // `project_out` at r/2 with v' = (x' − x)·(1/dt).
    let (mut x, mut v) = (s.x.clone(), s.v.clone());
    let (mut xp, mut vp) = (s.x.clone(), s.v.clone());
    assert_eq!(bits(&got[0]), bits(&x));
    for k in 1..=n {
        let out = net.step(&x, &v, Some(&s.nu), &s.cconv_boundary, false);
        (x, v) = (out.positions, out.velocities);
        assert_eq!(bits(&got[k]), bits(&x), "network, frame {k}");
        let mut p = net
            .step(&xp, &vp, Some(&s.nu), &s.cconv_boundary, false)
            .positions;
        s.cconv_boundary
            .project_out(&mut p, 0.5 * net.architecture.particle_radius);
        let inv_dt = 1.0 / net.architecture.dt;
        vp = p
            .iter()
            .zip(&xp)
            .map(|(a, b)| {
                [
                    (a[0] - b[0]) * inv_dt,
                    (a[1] - b[1]) * inv_dt,
                    (a[2] - b[2]) * inv_dt,
                ]
            })
            .collect();
        xp = p;
        assert_eq!(bits(&got_p[k]), bits(&xp), "projected, frame {k}");
    }
    assert!(bits(&x) != bits(&xp), "the projection must move something");
}

/// A record of the tank whose "truth" is the inertial guess, so that the network's errors
/// are not zero.
fn record_of(scene: &Scene, net: &CConvNet, frames: usize) -> SceneRecord {
    let s = setup(scene, &net.architecture);
    let (mut x, mut v) = (s.x.clone(), s.v.clone());
    let (mut pos, mut vel) = (x.clone(), v.clone());
    for _ in 1..frames {
        (x, v) = net.architecture.integrate(&x, &v);
        pos.extend_from_slice(&x);
        vel.extend_from_slice(&v);
    }
    SceneRecord {
        name: "tank".into(),
        fps: 50.0,
        particle_radius: 0.025,
        frames,
        particles: s.x.len(),
        positions: pos,
        velocities: vel,
        boundary_positions: s.cconv_boundary.positions.clone(),
        boundary_normals: s.cconv_boundary.normals.clone(),
        rest_density: vec![1000.0; s.x.len()],
        viscosity: s.nu.clone(),
        metadata: BTreeMap::new(),
    }
}

#[test]
fn step_errors_through_the_trait_equal_the_training_validation_and_dlf_s_definition() {
    let net = model::load("default").unwrap().net;
    let rec = record_of(&tank(0.0), &net, 8);
    let via_trait = step_errors(&net, std::slice::from_ref(&rec), 3).unwrap();
    let training = metrics::step_errors(&net, std::slice::from_ref(&rec), 3);
    // DLF's err_n1, err_n2 by hand: start frames 0 and 3, the second step from the first.
    let b = BoundaryParticles::new(
        rec.boundary_positions.clone(),
        rec.boundary_normals.clone(),
        net.architecture.conv_radius,
    );
    let (mut e1, mut e2) = (0.0, 0.0);
    for k in [0, 3] {
        let o1 = net.step(
            rec.frame_positions(k),
            rec.frame_velocities(k),
            Some(&rec.viscosity),
            &b,
            false,
        );
        let o2 = net.step(
            &o1.positions,
            &o1.velocities,
            Some(&rec.viscosity),
            &b,
            false,
        );
        e1 += metrics::mean_distance(&o1.positions, rec.frame_positions(k + 1)) / 2.0;
        e2 += metrics::mean_distance(&o2.positions, rec.frame_positions(k + 2)) / 2.0;
    }
    assert_eq!(via_trait.samples, 2);
    assert_eq!(
        (via_trait.err_n1, via_trait.err_n2),
        (training.err_n1, training.err_n2)
    );
    assert!(
        (via_trait.err_n1 - e1).abs() <= 1e-12 * e1,
        "{via_trait:?} {e1}"
    );
    assert!(
        (via_trait.err_n2 - e2).abs() <= 1e-12 * e2,
        "{via_trait:?} {e2}"
    );
    assert!(e1 > 1e-5, "the network is not the inertial truth: {e1}");
}

#[test]
fn the_constraint_keeps_a_block_thrown_at_the_floor_out_of_it() {
    let arch = Architecture::default();
    let s = setup(&tank(-4.0), &arch);
    let n = 8;
    let (plain, _, plain_pen) = frames(&Inertial(arch.clone()), &s, n);
    assert!(
        plain_pen > 0,
        "the scene must make the plain predictor penetrate"
    );
    let floor_crossers = plain[n].iter().filter(|p| p[1] < 0.0).count();
    assert!(floor_crossers > 0);
    // Not the cubic spline with the global step: its one λ for the whole state is
    // dominated by the density of the layer the reference solver's Akinci volumes read as
    // compressed, and after N_max = 50 (or 400) steps 11–16 of these particles are still
    // below the floor (the solver ablation of docs/learned-solvers.md).
    for (kernel, method) in [
        (DensityKernel::CubicSpline, Method::Jacobi),
        (DensityKernel::Poly6, Method::Jacobi),
        (DensityKernel::Poly6, Method::Global),
    ] {
        let config = SolverConfig {
            density_kernel: kernel,
            method,
            ..Default::default()
        };
        let c = Constrained::new(Inertial(arch.clone()), config).unwrap();
        let (got, stop, _) = frames(&c, &s, n);
        assert_eq!(stop, None);
        for (k, f) in got.iter().enumerate() {
            assert!(
                f.iter().flatten().all(|c| c.is_finite()),
                "{kernel:?}/{method:?} frame {k}"
            );
            let pts: Vec<glam::Vec3> = f.iter().map(|p| glam::Vec3::from(*p)).collect();
            let inside = match &s.solids {
                Solids::Scene(b) => b.count_penetrations(&pts),
                _ => unreachable!(),
            };
            assert_eq!(
                inside, 0,
                "{kernel:?}/{method:?}: {inside} particles in a solid at frame {k}"
            );
        }
    }
}

/// Steps the inertial guess, but returns NaN from the second step on.
struct Breaks(Architecture, std::sync::atomic::AtomicUsize);

impl Predictor for Breaks {
    fn name(&self) -> String {
        "breaks".into()
    }
    fn architecture(&self) -> &Architecture {
        &self.0
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        _: &[f32],
        _: &Boundary,
    ) -> Result<Step, LearnError> {
        let k = self.1.fetch_add(1, std::sync::atomic::Ordering::SeqCst);
        let (mut p, v) = self.0.integrate(x, v);
        if k >= 1 {
            p[0][1] = f32::NAN;
        }
        Ok(Step {
            positions: p,
            velocities: v,
            confidence: None,
            solve: None,
            searched: None,
        })
    }
}

#[test]
fn a_diverging_predictor_stops_the_rollout_and_leaves_no_nan_frame() {
    let arch = Architecture::default();
    let s = setup(&tank(0.0), &arch);
    let c = Constrained::new(Breaks(arch.clone(), 0.into()), SolverConfig::default()).unwrap();
    let (got, stop, _) = frames(&c, &s, 5);
    assert_eq!(stop, Some(Stop::NonFinite { frame: 2 }));
    assert_eq!(got.len(), 2);
    assert!(got.iter().flatten().flatten().all(|c| c.is_finite()));
}

#[test]
fn the_inertial_guess_scores_free_fall_exactly() {
    // x* = x + dt(v + v*)/2 with v* = v + dt·g is exact for free fall, so any misread byte,
    // dtype or frame order of DLF's files shows as an error above f32 rounding.
    let fixtures = Path::new(env!("CARGO_MANIFEST_DIR")).join("../cconv/tests/fixtures/dlf/flat");
    let scenes =
        rivulet_cconv::data::load_split(&fixtures, rivulet_cconv::data::Split::Validation).unwrap();
    let arch = Architecture::default();
    let r = evaluate(&Inertial(arch.clone()), &scenes.records, 5, |_| {}).unwrap();
    assert!(
        r.err_n1 < 1e-6 && r.err_n2 < 1e-6 && r.whole_seq < 1e-6 && r.mse_t < 1e-11,
        "{r:?}"
    );
    assert_eq!((r.scenes, r.penetrations, r.diverged_scenes), (2, 0, 0));
    // Velocities one frame late are not: the check can fail.
    let mut shifted = scenes.records[0].clone();
    let n = shifted.particles;
    shifted.velocities.drain(..n);
    let last = shifted.velocities.len() - n;
    shifted.velocities.extend_from_within(last..);
    let r = evaluate(&Inertial(arch), &[shifted], 5, |_| {}).unwrap();
    assert!(r.err_n1 > 1e-3, "{r:?}");
}

#[test]
fn a_bad_constraint_configuration_names_the_file_and_the_field() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("solve.toml");
    std::fs::write(&p, "max_iterations = 8\nmethod = \"global\"\n").unwrap();
    let c = constraint_config(Some(&p), None).unwrap();
    assert_eq!((c.max_iterations, c.method), (8, Method::Global));
    assert_eq!(
        constraint_config(Some(&p), Some(Method::Jacobi))
            .unwrap()
            .method,
        Method::Jacobi
    );
    std::fs::write(&p, "max_iteration = 8\n").unwrap();
    let e = constraint_config(Some(&p), None).unwrap_err().to_string();
    assert!(
        e.contains("solve.toml") && e.contains("max_iteration"),
        "{e}"
    );
    std::fs::write(&p, "kernel_radius = 1.0\n").unwrap();
    let e = constraint_config(Some(&p), None).unwrap_err().to_string();
    assert!(
        e.contains("solve.toml") && e.contains("kernel_radius"),
        "{e}"
    );
    let e = constraint_config(Some(&dir.path().join("none.toml")), None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("none.toml"), "{e}");
    // A configuration for another particle radius than the model's.
    let other = SolverConfig {
        particle_radius: 0.05,
        kernel_radius: 0.2,
        boundary_distance: 0.05,
        boundary_search: 0.1,
        max_step: 0.05,
        skin: 0.025,
        ..Default::default()
    };
    let e = Constrained::new(Inertial(Architecture::default()), other)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("particle radius"), "{e}");
}

#[test]
fn a_speed_limit_that_is_not_a_positive_number_is_refused() {
    let arch = Architecture::default();
    let s = setup(&tank(0.0), &arch);
    for limit in [f32::NAN, 0.0, -1.0, f32::INFINITY] {
        let start = Rollout {
            positions: &s.x,
            velocities: &s.v,
            viscosity: &s.nu,
            frames: 2,
            max_speed: Some(limit),
        };
        let err = rollout(
            &Inertial(arch.clone()),
            &s.boundary,
            &s.solids,
            &start,
            |_| Ok(()),
        )
        .expect_err("refused");
        assert!(err.to_string().contains("speed limit"), "{err}");
    }
}

/// The cubic-spline density constraint is the evaluation's density (the reference solver's
/// estimator), so a solve that meets it leaves no density error to report; poly6 is not.
#[test]
fn the_cubic_spline_constraint_measures_the_density_the_evaluation_reports() {
    let arch = Architecture::default();
    let scene = tank(0.0);
    let s = setup(&scene, &arch);
    // The boundary particles the solver gets (setup's), for the evaluation's probe too.
    let Solids::Scene(b) = &s.solids else {
        unreachable!()
    };
    let bp: Vec<[f32; 3]> = b.boundary.positions.iter().map(|p| (*p).into()).collect();
    let probe = metrics::DensityProbe::new(&bp, arch.particle_radius);
    // The block squeezed to 0.92 of its spacing and set on the floor: compressed, and
    // touching the boundary.
    let x: Vec<[f32; 3]> =
        s.x.iter()
            .map(|p| {
                [
                    0.3 + 0.92 * (p[0] - 0.3),
                    0.92 * (p[1] - 0.1) + 0.05,
                    0.3 + 0.92 * (p[2] - 0.3),
                ]
            })
            .collect();
    let want = probe.ratios(&x);
    let v3: Vec<glam::Vec3> = x.iter().map(|p| glam::Vec3::from(*p)).collect();
    let zero = vec![glam::Vec3::ZERO; x.len()];
    let ratios = |kernel| {
        let config = SolverConfig {
            density_kernel: kernel,
            ..Default::default()
        };
        let solver = s.boundary.energy_solver(&config).unwrap();
        solver.density_ratios(&v3, &zero).unwrap()
    };
    let worst = |got: &[f32]| {
        got.iter()
            .zip(&want)
            .map(|(a, b)| (a - b).abs())
            .fold(0.0f32, f32::max)
    };
    assert!(want.iter().any(|&d| d > 1.1), "the block is compressed");
    let cubic = worst(&ratios(DensityKernel::CubicSpline));
    assert!(cubic < 1e-5, "cubic spline: largest difference {cubic}");
    let poly6 = worst(&ratios(DensityKernel::Poly6));
    assert!(poly6 > 0.02, "poly6: largest difference {poly6}");
}

#[test]
fn the_network_step_hands_the_solve_the_pairs_it_searched() {
    // What `Constrained` passes to the solve after a network step: the pairs within the
    // conv radius at x*, for the step's particles in their order (brute force here).
    let net = model::load("default").unwrap().net;
    let s = setup(&tank(-2.0), &net.architecture);
    let step = Predictor::step(&net, &s.x, &s.v, &s.nu, &s.boundary).unwrap();
    let l = step.searched.expect("the network's step carries its lists");
    let (x_star, _) = net.integrate(&s.x, &s.v);
    let radius = net.architecture.conv_radius;
    assert_eq!(l.radius, radius);
    assert_eq!(l.at.len(), s.x.len());
    let bp = &s.boundary.particles().positions;
    let (mut fluid_pairs, mut boundary_pairs) = (0, 0);
    for (i, a) in l.at.iter().enumerate() {
        assert_eq!(a.to_array(), x_star[i], "particle {i}");
        let mut got = l.fluid.of(i).to_vec();
        got.sort_unstable();
        let want: Vec<u32> = (0..l.at.len())
            .filter(|&j| j != i && (l.at[j] - *a).length() < radius)
            .map(|j| j as u32)
            .collect();
        assert_eq!(got, want, "fluid neighbours of {i}");
        fluid_pairs += want.len();
        let mut got = l.boundary.of(i).to_vec();
        got.sort_unstable();
        let want: Vec<u32> = (0..bp.len())
            .filter(|&k| (glam::Vec3::from(bp[k]) - *a).length() < radius)
            .map(|k| k as u32)
            .collect();
        assert_eq!(got, want, "boundary neighbours of {i}");
        boundary_pairs += want.len();
    }
    assert!(
        fluid_pairs > 0 && boundary_pairs > 0,
        "{fluid_pairs}, {boundary_pairs}"
    );
}

#[test]
fn constrained_solves_from_the_lists_its_network_searched() {
    // `Constrained` over the network: its step must be the network's step, then the solve
    // started from the lists that step searched (bit for bit), not a solve that searches
    // for itself (which sums the same pairs in another order).
    let net = model::load("default").unwrap().net;
    let mut s = setup(&tank(-2.0), &net.architecture);
    // The block squeezed by 7 % about its centre, so that the solve has work to do.
    let n = s.x.len() as f32;
    let c = s.x.iter().fold([0.0f32; 3], |a, p| {
        [a[0] + p[0] / n, a[1] + p[1] / n, a[2] + p[2] / n]
    });
    for p in &mut s.x {
        for k in 0..3 {
            p[k] = c[k] + 0.93 * (p[k] - c[k]);
        }
    }
    let config = SolverConfig::default();
    let constrained = Constrained::new(&net, config.clone()).unwrap();
    let got = Predictor::step(&constrained, &s.x, &s.v, &s.nu, &s.boundary).unwrap();
    let guess = Predictor::step(&net, &s.x, &s.v, &s.nu, &s.boundary).unwrap();
    let solver = s.boundary.energy_solver(&config).unwrap();
    let xs: Vec<glam::Vec3> = s.x.iter().map(|p| glam::Vec3::from(*p)).collect();
    let y_hat: Vec<glam::Vec3> = guess
        .positions
        .iter()
        .zip(&xs)
        .map(|(p, q)| glam::Vec3::from(*p) - *q)
        .collect();
    let a = guess.confidence.as_deref();
    let from_lists = solver
        .solve_dynamics_from(&xs, &y_hat, a, guess.searched.clone())
        .unwrap();
    let searching = solver.solve_dynamics(&xs, &y_hat, a).unwrap();
    assert!(from_lists.iterations > 0, "the solve has work to do");
    // UPDATE (eq. 10) after a solve, as `Constrained` takes it.
    let positions = |y: &[glam::Vec3]| -> Vec<[f32; 3]> {
        let (x1, _) = rivulet_energy::update(&xs, y, net.architecture.dt).unwrap();
        x1.into_iter().map(Into::into).collect()
    };
    assert_eq!(got.positions, positions(&from_lists.y));
    assert_ne!(
        got.positions,
        positions(&searching.y),
        "the searched lists were not used"
    );
}
