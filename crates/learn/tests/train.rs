//! End-to-end training with the constraint solve in the loop: resume bit for bit, the
//! metadata of an energy checkpoint, and the training file's [solver] table.

use std::collections::BTreeMap;

use rivulet_cconv::model;
use rivulet_cconv::train::{self, TrainConfig, TrainState};
use rivulet_cconv::CConvNet;
use rivulet_dataset::SceneRecord;
use rivulet_learn::train::{
    save_checkpoint, EnergyConstraint, EnergyTraining, SolveGradient, TrainFile, TrainMethod,
};
use rivulet_learn::SolverConfig;

/// A 4×4×4 block at 0.9 of the rest spacing falling onto a floor of boundary particles
/// from just above it, so that the network's predictions violate both constraints.
fn falling_block(frames: usize, shift: f32) -> SceneRecord {
    let dt = 0.02f32;
    let mut start = Vec::new();
    for i in 0..4 {
        for j in 0..4 {
            for k in 0..4 {
                start.push([
                    0.3 + 0.045 * i as f32 + shift,
                    0.03 + 0.045 * j as f32,
                    0.3 + 0.045 * k as f32,
                ]);
            }
        }
    }
    let n = start.len();
    let (mut positions, mut velocities) = (Vec::new(), Vec::new());
    for f in 0..frames {
        let t = f as f32 * dt;
        for p in &start {
            positions.push([p[0] + 0.1 * t, p[1] - 0.2 * t, p[2]]);
            velocities.push([0.1, -0.2, 0.0]);
        }
    }
    let mut bp = Vec::new();
    for i in 0..36 {
        for k in 0..36 {
            bp.push([0.025 * i as f32, 0.0, 0.025 * k as f32]);
        }
    }
    SceneRecord {
        name: format!("block{shift}"),
        fps: 50.0,
        particle_radius: 0.025,
        frames,
        particles: n,
        positions,
        velocities,
        boundary_normals: vec![[0.0, 1.0, 0.0]; bp.len()],
        boundary_positions: bp,
        rest_density: vec![1000.0; n],
        viscosity: vec![0.01; n],
        metadata: BTreeMap::new(),
    }
}

fn tiny_config() -> TrainConfig {
    TrainConfig {
        iterations: 4,
        batch_size: 2,
        checkpoint_every: 1,
        validate_every: 0,
        ..Default::default()
    }
}

fn fresh_state(c: &TrainConfig) -> TrainState {
    TrainState::start(CConvNet::new(c.architecture.clone(), c.seed).unwrap())
}

fn one_thread<R: Send>(f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(1)
        .build()
        .unwrap()
        .install(f)
}

/// Trains iterations `from..to` of `c` end to end into `ckpt`.
fn run(
    state: &mut TrainState,
    c: &TrainConfig,
    data: &[SceneRecord],
    to: usize,
    ckpt: &std::path::Path,
) -> EnergyConstraint {
    let energy = Some(EnergyTraining {
        solver: SolverConfig::default(),
        gradient: SolveGradient::Implicit,
        prediction_loss_weight: 0.0,
    });
    let e = EnergyConstraint::new(SolverConfig::default()).unwrap();
    train::train_with(
        &e,
        |s, _| save_checkpoint(ckpt, s, c, "h", TrainMethod::Energy, &energy, &None),
        state,
        data,
        &[],
        c,
        to,
        ckpt,
        |_| {},
    )
    .unwrap();
    e
}

#[test]
fn energy_training_resumes_bit_for_bit_and_records_its_solver() {
    let dir = tempfile::tempdir().unwrap();
    let data = vec![falling_block(8, 0.0), falling_block(8, 0.1)];
    let c = tiny_config();
    let straight = dir.path().join("a.ckpt");
    let split = dir.path().join("b.ckpt");
    let plain = dir.path().join("c.ckpt");
    let totals = one_thread(|| {
        let mut s = fresh_state(&c);
        let e = run(&mut s, &c, &data, 4, &straight);
        let mut s = fresh_state(&c);
        run(&mut s, &c, &data, 2, &split);
        let mut resumed = train::load_checkpoint(&split, &c, "h").unwrap();
        assert_eq!(resumed.iteration, 2);
        run(&mut resumed, &c, &data, 4, &split);
        let mut s = fresh_state(&c);
        train::train(&mut s, &data, &[], &c, 4, "h", &plain, |_| {}).unwrap();
        e.totals()
    });
    let a = std::fs::read(&straight).unwrap();
    assert_eq!(a, std::fs::read(&split).unwrap());
    // The solve acted (the block is compressed and lands on the floor) and changed the
    // gradients: the weights differ from plain CConv training's.
    assert!(
        totals.solves == 4 * 2 * 2 && totals.iterations > 0,
        "{totals:?}"
    );
    assert!(totals.cg_iterations > 0, "{totals:?}");
    let m = model::decode(&a, &straight, &model::CHECKPOINT_EXTRAS)
        .unwrap()
        .0;
    let p = model::decode(
        &std::fs::read(&plain).unwrap(),
        &plain,
        &model::CHECKPOINT_EXTRAS,
    )
    .unwrap()
    .0;
    // A checkpoint also loads as a model: its weights, the Adam moments dropped.
    let loaded = model::load(plain.to_str().unwrap()).unwrap();
    assert_eq!(loaded.net.params, p.net.params);
    assert_eq!(loaded.info.iterations, p.info.iterations);
    assert_ne!(m.net.params, p.net.params);
    assert_eq!(m.info.method, "energy");
    let stored: SolverConfig = serde_json::from_value(m.info.solver.unwrap()).unwrap();
    assert_eq!(stored, SolverConfig::default());
    assert_eq!(p.info.method, "cconv");
    assert!(p.info.solver.is_none());
}

#[test]
fn the_solver_table_is_read_and_checked() {
    let f = TrainFile::parse("iterations = 7\n[solver]\nmethod = \"global\"\nmax_iterations = 9\n")
        .unwrap();
    assert_eq!(f.train.iterations, 7);
    let s = f.solver.unwrap();
    assert_eq!(
        (s.max_iterations, s.epsilon),
        (9, SolverConfig::default().epsilon)
    );
    let plain = TrainFile::parse("iterations = 7\n").unwrap();
    assert!(plain.solver.is_none());
    assert_eq!(plain.solve_gradient, SolveGradient::Implicit);
    let st = TrainFile::parse("solve_gradient = \"straight_through\"\n[solver]\n").unwrap();
    assert_eq!(st.solve_gradient, SolveGradient::StraightThrough);
    assert_eq!(plain.prediction_loss_weight, 0.0);
    let beta = TrainFile::parse("prediction_loss_weight = 0.5\n").unwrap();
    assert_eq!(beta.prediction_loss_weight, 0.5);
    for (text, names) in [
        ("[solver]\nmax_step = 0.0\n", "max_step"),
        ("[solver]\nkernel_radius = 1.0\n", "kernel_radius"),
        ("[solver]\nmax_iteration = 3\n", "max_iteration"),
        ("iterations = 0\n", "iterations"),
        ("learning_rat = 1.0\n", "learning_rat"),
        ("solve_gradient = \"unrolled\"\n", "solve_gradient"),
        ("prediction_loss_weight = -1\n", "prediction_loss_weight"),
        ("prediction_loss_weight = \"a\"\n", "prediction_loss_weight"),
    ] {
        let e = TrainFile::parse(text).unwrap_err();
        assert!(e.contains(names), "{text}: {e}");
    }
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.toml");
    std::fs::write(&p, "[solver]\nepsilon = -1\n").unwrap();
    let e = TrainFile::load(&p).unwrap_err().to_string();
    assert!(e.contains("t.toml") && e.contains("epsilon"), "{e}");
}

/// A network widened with a confidence output trains end to end: its confidences start
/// at 1 and the solve's ∂L/∂a reaches the new channel's weights, which leave zero.
#[test]
fn energy_training_learns_the_confidences_of_a_widened_network() {
    let dir = tempfile::tempdir().unwrap();
    let data = vec![falling_block(8, 0.0), falling_block(8, 0.1)];
    let mut c = tiny_config();
    c.architecture.confidence_output = true;
    let ckpt = dir.path().join("w.ckpt");
    let start = CConvNet::new(TrainConfig::default().architecture, c.seed)
        .unwrap()
        .with_confidence_output();
    let channel = |net: &CConvNet| -> Vec<f32> {
        let spec = net
            .tensors
            .iter()
            .find(|t| t.name == "conv3.kernel")
            .unwrap();
        net.params[spec.offset..spec.offset + spec.len]
            .chunks(4)
            .map(|w| w[3])
            .collect()
    };
    assert!(channel(&start).iter().all(|&w| w == 0.0));
    let mut state = TrainState::start(start);
    let totals = one_thread(|| run(&mut state, &c, &data, 4, &ckpt).totals());
    assert_eq!(totals.straight_through, 0, "{totals:?}");
    let moved = channel(&state.net).iter().filter(|&&w| w != 0.0).count();
    assert!(moved > 1000, "{moved} confidence weights moved");
    let r = &data[0];
    let b = rivulet_cconv::BoundaryParticles::new(
        r.boundary_positions.clone(),
        r.boundary_normals.clone(),
        c.architecture.conv_radius,
    );
    let out = state.net.step(
        r.frame_positions(1),
        r.frame_velocities(1),
        Some(&r.viscosity),
        &b,
        false,
    );
    let a = out.confidence.unwrap();
    assert!(a.iter().all(|a| a.is_finite() && *a > 0.0));
    assert!(
        a.iter().any(|&a| (a - 1.0).abs() > 1e-4),
        "confidences still 1"
    );
}

/// The shipped confidence run's configuration is the default architecture with the
/// confidence output (so `--init` from a default three-output model widens it).
#[test]
fn the_confidence_configuration_is_the_default_architecture_widened() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../models/energy_confidence.toml");
    let f = TrainFile::load(&path).unwrap();
    let expected = rivulet_cconv::Architecture {
        confidence_output: true,
        ..Default::default()
    };
    assert_eq!(f.train.architecture, expected);
    assert_eq!(f.prediction_loss_weight, 1.0);
}
