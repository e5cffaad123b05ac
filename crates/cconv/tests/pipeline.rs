//! Data readers, model files, training (resume, divergence) and evaluation, end to end on
//! small synthetic scenes.

use std::collections::BTreeMap;
use std::path::Path;

use rivulet_cconv::data::{load_split, read_dlf_file, write_dlf_file, DlfFrame, Split};
use rivulet_cconv::model::{self, ModelInfo, MODEL_FORMAT};
use rivulet_cconv::train::{self, TrainConfig, TrainError, TrainState};
use rivulet_cconv::{Architecture, CConvNet, MatmulPrecision};
use rivulet_dataset::SceneRecord;

/// A 4×4×4 block falling ballistically above a floor of boundary particles.
fn falling_block(frames: usize, shift: f32) -> SceneRecord {
    let dt = 0.02f32;
    let mut start = Vec::new();
    for i in 0..4 {
        for j in 0..4 {
            for k in 0..4 {
                start.push([
                    0.3 + 0.05 * i as f32 + shift,
                    0.4 + 0.05 * j as f32,
                    0.3 + 0.05 * k as f32,
                ]);
            }
        }
    }
    let n = start.len();
    let (mut positions, mut velocities) = (Vec::new(), Vec::new());
    for f in 0..frames {
        let t = f as f32 * dt;
        for p in &start {
            positions.push([p[0] + 0.1 * t, p[1] - 0.5 * 9.81 * t * t, p[2]]);
            velocities.push([0.1, -9.81 * t, 0.0]);
        }
    }
    let mut bp = Vec::new();
    for i in 0..24 {
        for k in 0..24 {
            bp.push([0.04 * i as f32, 0.0, 0.04 * k as f32]);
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
        validate_every: 2,
        validation_scenes: 1,
        validation_frame_stride: 2,
        ..Default::default()
    }
}

fn fresh_state(c: &TrainConfig) -> TrainState {
    TrainState::start(CConvNet::new(c.architecture.clone(), c.seed).unwrap())
}

fn with_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

#[test]
fn resume_continues_bit_for_bit() {
    let dir = tempfile::tempdir().unwrap();
    let data = vec![falling_block(8, 0.0), falling_block(8, 0.1)];
    let c = tiny_config();
    let straight = dir.path().join("a.ckpt");
    let split = dir.path().join("b.ckpt");
    with_threads(1, || {
        let mut s = fresh_state(&c);
        train::train(&mut s, &data, &data, &c, 4, "h", &straight, |_| {}).unwrap();
        let mut s = fresh_state(&c);
        train::train(&mut s, &data, &data, &c, 2, "h", &split, |_| {}).unwrap();
        let mut resumed = train::load_checkpoint(&split, &c, "h").unwrap();
        assert_eq!(resumed.iteration, 2);
        train::train(&mut resumed, &data, &data, &c, 4, "h", &split, |_| {}).unwrap();
    });
    assert_eq!(
        std::fs::read(&straight).unwrap(),
        std::fs::read(&split).unwrap()
    );
    // The wall time is logged beside the checkpoint, one entry per run.
    let log = train::TrainLog::load(&train::TrainLog::path(&split)).unwrap();
    let spans: Vec<_> = log
        .runs
        .iter()
        .map(|r| (r.from_iteration, r.to_iteration))
        .collect();
    assert_eq!(spans, [(0, 2), (2, 4)]);
    assert!(log.total_wall_s() > 0.0);
    let one = train::TrainLog::load(&train::TrainLog::path(&straight)).unwrap();
    assert_eq!(one.runs.len(), 1);
    // A checkpoint refuses another configuration or dataset.
    let other = TrainConfig {
        batch_size: 3,
        ..tiny_config()
    };
    let e = train::load_checkpoint(&split, &other, "h")
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("configuration") && e.contains("`batch_size` differs") && e.contains("b.ckpt"),
        "{e}"
    );
    assert!(train::load_checkpoint(&split, &c, "other")
        .unwrap_err()
        .to_string()
        .contains("dataset"));
}

/// A checkpoint written before `matmul_precision` existed (its stored configuration has
/// no such key) was trained with f32 products: it resumes under an f32 configuration and
/// is refused under the bf16 default.
#[test]
fn checkpoints_without_a_precision_resume_as_f32() {
    let dir = tempfile::tempdir().unwrap();
    let data = vec![falling_block(8, 0.0)];
    let f32_config = TrainConfig {
        matmul_precision: MatmulPrecision::F32,
        ..tiny_config()
    };
    let ckpt = dir.path().join("old.ckpt");
    with_threads(1, || {
        let mut s = fresh_state(&f32_config);
        train::train(&mut s, &data, &[], &f32_config, 1, "h", &ckpt, |_| {}).unwrap();
    });
    // Rewrite it as an older build would have: the same tensors, no precision key.
    let bytes = std::fs::read(&ckpt).unwrap();
    let (mut m, extras) = model::decode(&bytes, &ckpt, &model::CHECKPOINT_EXTRAS).unwrap();
    let before = m.info.training.clone();
    m.info.training = before
        .lines()
        .filter(|l| !l.starts_with("matmul_precision"))
        .map(|l| format!("{l}\n"))
        .collect();
    assert_ne!(m.info.training, before);
    model::save(
        &ckpt,
        &m.net,
        &m.info,
        &[("adam_m", &extras[0]), ("adam_v", &extras[1])],
    )
    .unwrap();
    assert_eq!(
        train::load_checkpoint(&ckpt, &f32_config, "h")
            .unwrap()
            .iteration,
        1
    );
    let e = train::load_checkpoint(&ckpt, &tiny_config(), "h")
        .unwrap_err()
        .to_string();
    assert!(e.contains("`matmul_precision` differs"), "{e}");
}

#[test]
fn training_lowers_the_loss_on_a_simple_motion() {
    let data = vec![falling_block(10, 0.0)];
    let c = TrainConfig {
        iterations: 30,
        batch_size: 1,
        checkpoint_every: 100,
        validate_every: 0,
        random_rotation: false,
        ..Default::default()
    };
    let dir = tempfile::tempdir().unwrap();
    let mut s = fresh_state(&c);
    let mut losses = Vec::new();
    train::train(
        &mut s,
        &data,
        &[],
        &c,
        30,
        "h",
        &dir.path().join("c"),
        |p| losses.push(p.loss),
    )
    .unwrap();
    let first: f64 = losses[..5].iter().sum();
    let last: f64 = losses[25..].iter().sum();
    assert!(last < 0.8 * first, "loss went from {first} to {last}");
}

#[test]
fn divergence_stops_with_the_iteration_and_keeps_the_checkpoint() {
    let data = vec![falling_block(8, 0.0)];
    let c = TrainConfig {
        learning_rate: 1e37,
        lr_milestones: vec![],
        ..tiny_config()
    };
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("d.ckpt");
    let mut s = fresh_state(&c);
    let err = train::train(&mut s, &data, &[], &c, 4, "h", &ckpt, |_| {}).unwrap_err();
    let TrainError::NonFinite { iteration, .. } = &err else {
        panic!("{err}")
    };
    assert!(err.to_string().contains("diverged at iteration"), "{err}");
    if *iteration > 0 {
        let kept = train::load_checkpoint(&ckpt, &c, "h").unwrap();
        assert_eq!(kept.iteration, *iteration);
        assert!(kept.net.params.iter().all(|p| p.is_finite()));
    }
}

#[test]
fn model_files_round_trip_and_reject_other_architectures() {
    let dir = tempfile::tempdir().unwrap();
    let net = CConvNet::new(Architecture::default(), 3).unwrap();
    let info = ModelInfo {
        format: MODEL_FORMAT.into(),
        architecture: net.architecture.clone(),
        ..Default::default()
    };
    let path = dir.path().join("m.safetensors");
    model::save(&path, &net, &info, &[]).unwrap();
    let back = model::load(path.to_str().unwrap()).unwrap();
    assert_eq!(back.net.params, net.params);

    // A checkpoint (the Adam moments as extra tensors) loads as its weights; one with a
    // moment missing is refused, naming the tensor.
    let moments: Vec<f32> = (0..net.params.len()).map(|i| i as f32).collect();
    let ckpt = dir.path().join("m.ckpt.safetensors");
    model::save(
        &ckpt,
        &net,
        &info,
        &[("adam_m", &moments), ("adam_v", &moments)],
    )
    .unwrap();
    let back = model::load(ckpt.to_str().unwrap()).unwrap();
    assert_eq!(back.net.params, net.params);
    let half = model::encode(&net, &info, &[("adam_m", &moments)]).unwrap();
    let e = model::decode_weights(&half, Path::new("h.safetensors"))
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("h.safetensors") && e.contains("no tensor `adam_v/"),
        "{e}"
    );

    // The metadata claims the reference architecture but the tensors have a viscosity row.
    let mut wrong = info.clone();
    wrong.architecture = Architecture::reference();
    let bytes = model::encode(&net, &wrong, &[]).unwrap();
    let e = model::decode(&bytes, Path::new("w.safetensors"), &[])
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("w.safetensors") && e.contains("wrong architecture"),
        "{e}"
    );

    let corrupt = dir.path().join("c.safetensors");
    let mut b = std::fs::read(&path).unwrap();
    b.truncate(b.len() / 2);
    std::fs::write(&corrupt, &b).unwrap();
    let e = model::load(corrupt.to_str().unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(
        e.contains("c.safetensors") && e.contains("not a safetensors file"),
        "{e}"
    );

    let e = model::load(dir.path().join("missing.safetensors").to_str().unwrap())
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("missing.safetensors"), "{e}");
}

fn dlf_frames(record: &SceneRecord, range: std::ops::Range<usize>) -> Vec<DlfFrame> {
    range
        .map(|k| DlfFrame {
            pos: record.frame_positions(k).to_vec(),
            vel: record.frame_velocities(k).to_vec(),
            m: vec![125.0 * 0.001; record.particles],
            viscosity: record.viscosity.clone(),
            frame_id: k as i64,
            scene_id: "sim_0001".into(),
            boundary: None,
        })
        .collect()
}

#[test]
fn reads_the_deeplagrangianfluids_layout() {
    let dir = tempfile::tempdir().unwrap();
    let rec = falling_block(10, 0.0);
    for (split, name) in [("train", "sim_0001"), ("valid", "sim_0002")] {
        std::fs::create_dir_all(dir.path().join(split)).unwrap();
        // Two chunks; `box` in the first frame of each file, as DLF writes them.
        for (chunk, range) in [(0, 0..6), (1, 6..10)] {
            let mut frames = dlf_frames(&rec, range);
            frames[0].boundary =
                Some((rec.boundary_positions.clone(), rec.boundary_normals.clone()));
            let path = dir
                .path()
                .join(split)
                .join(format!("{name}_{chunk:02}.msgpack.zst"));
            write_dlf_file(&path, &frames).unwrap();
            assert_eq!(read_dlf_file(&path).unwrap(), frames);
        }
    }
    let scenes = load_split(dir.path(), Split::Train).unwrap();
    assert_eq!(scenes.records.len(), 1);
    let r = &scenes.records[0];
    assert_eq!((r.frames, r.particles), (10, 64));
    assert_eq!(r.positions, rec.positions);
    assert_eq!(r.boundary_positions, rec.boundary_positions);
    assert!((r.rest_density[0] - 1000.0).abs() < 1e-3);
    assert_eq!(
        load_split(dir.path(), Split::Validation)
            .unwrap()
            .records
            .len(),
        1
    );

    // A frame without `vel` is an error naming the file and the field.
    let mut frames = dlf_frames(&rec, 0..3);
    frames[0].boundary = Some((rec.boundary_positions.clone(), rec.boundary_normals.clone()));
    let bad = dir.path().join("bad.msgpack.zst");
    write_dlf_file(&bad, &frames).unwrap();
    let raw = zstd::decode_all(std::fs::read(&bad).unwrap().as_slice()).unwrap();
    let mut value = rmpv::decode::read_value(&mut raw.as_slice()).unwrap();
    if let rmpv::Value::Array(list) = &mut value {
        if let rmpv::Value::Map(m) = &mut list[1] {
            m.retain(|(k, _)| k.as_str() != Some("vel"));
        }
    }
    let mut buf = Vec::new();
    rmpv::encode::write_value(&mut buf, &value).unwrap();
    std::fs::write(&bad, zstd::encode_all(buf.as_slice(), 1).unwrap()).unwrap();
    let e = read_dlf_file(&bad).unwrap_err().to_string();
    assert!(
        e.contains("bad.msgpack.zst") && e.contains("frame 1") && e.contains("`vel`"),
        "{e}"
    );
    std::fs::write(&bad, b"not zstd").unwrap();
    assert!(read_dlf_file(&bad)
        .unwrap_err()
        .to_string()
        .contains("not zstd"));
}

/// The checkpoints of short runs (with and without position gradients), pinned, and the
/// same on one thread and on three: training over the `StepConstraint` extension point
/// with the identity (plain CConv) must write the bytes it wrote when pinned, and the
/// batch's samples, trained in parallel, are summed in an order no thread count changes.
/// The f32 runs are pinned; the bf16 runs (the default) must not depend on the thread
/// count either, and must differ from f32 (their sums' order depends on whether the CPU
/// has AVX512-BF16, so they are not pinned).
#[test]
fn plain_cconv_training_writes_the_pinned_checkpoints() {
    use sha2::Digest;
    let data = vec![falling_block(8, 0.0), falling_block(8, 0.1)];
    let mut hashes = Vec::new();
    for matmul_precision in [MatmulPrecision::F32, MatmulPrecision::Bf16] {
        for position_gradients in [false, true] {
            let c = TrainConfig {
                position_gradients,
                matmul_precision,
                ..tiny_config()
            };
            let mut per_pool = Vec::new();
            for threads in [1, 3] {
                let dir = tempfile::tempdir().unwrap();
                let ckpt = dir.path().join("g.ckpt");
                with_threads(threads, || {
                    let mut s = fresh_state(&c);
                    train::train(&mut s, &data, &[], &c, 4, "h", &ckpt, |_| {}).unwrap();
                });
                let hash = sha2::Sha256::digest(std::fs::read(&ckpt).unwrap());
                per_pool.push(hash.iter().map(|b| format!("{b:02x}")).collect::<String>());
            }
            assert_eq!(per_pool[0], per_pool[1], "one thread against three");
            hashes.push(per_pool.remove(0));
        }
    }
    // Pinned when the configuration gained `matmul_precision` (the stored configuration
    // is part of the file); the f32 products are those pinned since the batch's samples
    // became parallel and each sample's particles were sorted into cell order.
    assert_eq!(
        hashes[..2],
        [
            "62a15172d8e0d49fa01329385e99b7d91135d7549594f89610d41229a6029093".to_string(),
            "efbf136aa3aac78bfdfe680a238bd5576b30242de654ac453c80e183a5e50616".to_string()
        ]
    );
    assert_ne!(hashes[0], hashes[2]);
    assert_ne!(hashes[1], hashes[3]);
}

/// Training sorts each sample's particles into cell order: the same scene with its
/// particles listed in another order (every per-particle array permuted alike, the
/// viscosity varying per particle) gives the same loss and gradient up to the order of the
/// sums.
#[test]
fn a_sample_gradient_does_not_depend_on_the_order_of_the_particles() {
    let c = tiny_config();
    let net = fresh_state(&c).net;
    let mut record = falling_block(6, 0.0);
    let n = record.particles;
    record.viscosity = (0..n).map(|i| 0.002 + 0.001 * i as f32).collect();
    // A splash-like scramble: particle i of the copy is particle 37·i mod 64.
    assert_eq!(n, 64);
    let perm: Vec<usize> = (0..n).map(|i| (37 * i) % n).collect();
    let mut shuffled = record.clone();
    for f in 0..record.frames {
        for (i, &j) in perm.iter().enumerate() {
            shuffled.positions[f * n + i] = record.positions[f * n + j];
            shuffled.velocities[f * n + i] = record.velocities[f * n + j];
        }
    }
    shuffled.viscosity = perm.iter().map(|&j| record.viscosity[j]).collect();
    shuffled.rest_density = perm.iter().map(|&j| record.rest_density[j]).collect();
    let sample = train::Sample {
        scene: 0,
        frame: 2,
        angle: 0.7,
    };
    let gradient = |r: &SceneRecord| {
        let mut g = vec![0.0f32; net.parameter_count()];
        let loss =
            train::sample_gradient_with(&train::Unconstrained, &net, r, sample, &c, 1.0, &mut g)
                .unwrap();
        (loss, g)
    };
    let ((la, ga), (lb, gb)) = (gradient(&record), gradient(&shuffled));
    assert!((la - lb).abs() <= 1e-5 * la.abs(), "loss {la} against {lb}");
    let norm = |g: &[f32]| g.iter().map(|&x| (x as f64).powi(2)).sum::<f64>().sqrt();
    let diff: Vec<f32> = ga.iter().zip(&gb).map(|(a, b)| a - b).collect();
    assert!(norm(&ga) > 0.0);
    assert!(
        norm(&diff) <= 1e-4 * norm(&ga),
        "gradient differs by {} of {}",
        norm(&diff),
        norm(&ga)
    );
}

/// x* = (x'_x, 0.5·x'_y + 0.1, x'_z): an affine stand-in for a constraint solve whose VJP
/// is known exactly (or, with `straight_through`, ignored), with the prediction loss
/// weight β.
/// With confidences a_i (a network with a confidence output), x*_y also takes
/// 0.02·a_i, so that ∂L/∂a_i = 0.02·∂L/∂x*_y.
struct Squash {
    straight_through: bool,
    beta: f32,
}

impl train::StepConstraint for Squash {
    type Tape = bool;
    fn forward(
        &self,
        _: &train::StepContext,
        _: &[[f32; 3]],
        p: Vec<[f32; 3]>,
        confidence: Option<&[f32]>,
    ) -> Result<(Vec<[f32; 3]>, bool), TrainError> {
        let a = |i: usize| confidence.map_or(0.0, |a| a[i]);
        Ok((
            p.iter()
                .enumerate()
                .map(|(i, p)| [p[0], 0.5 * p[1] + 0.1 + 0.02 * a(i), p[2]])
                .collect(),
            confidence.is_some(),
        ))
    }
    fn backward(&self, with_confidence: &bool, g: Vec<[f32; 3]>) -> train::ConstraintGradients {
        if self.straight_through {
            return g.into();
        }
        train::ConstraintGradients {
            confidence: with_confidence.then(|| g.iter().map(|g| 0.02 * g[1]).collect()),
            positions: g.iter().map(|g| [g[0], 0.5 * g[1], g[2]]).collect(),
        }
    }
    fn prediction_loss_weight(&self) -> f32 {
        self.beta
    }
}

/// The two-step parameter gradient through a step constraint, against central
/// differences of the two-step loss: the chain rule must carry the VJP in both steps and
/// start step 2 from (x1*, (x1* − x0)/dt).
#[test]
fn the_two_step_gradient_through_a_constraint_matches_finite_differences() {
    // β = 0: the loss after the constraint; β = 0.7: plus 0.7 × the loss before it; and a
    // network with a confidence output, whose confidences the constraint uses.
    for (beta, confidence) in [(0.0, false), (0.7, false), (0.0, true)] {
        two_step_gradient_through_a_constraint(beta, confidence);
    }
}

fn two_step_gradient_through_a_constraint(beta: f32, confidence_output: bool) {
    use rand::{RngExt, SeedableRng};
    let record = falling_block(6, 0.0);
    let mut c = TrainConfig {
        position_gradients: true,
        random_rotation: false,
        ..tiny_config()
    };
    c.architecture.confidence_output = confidence_output;
    let mut net = CConvNet::new(c.architecture.clone(), 5).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    for spec in net.tensors.clone() {
        if spec.name.ends_with(".bias") {
            for v in &mut net.params[spec.offset..spec.offset + spec.len] {
                *v = rng.random_range(-0.1..0.1);
            }
        }
    }
    let sample = train::Sample {
        scene: 0,
        frame: 1,
        angle: 0.0,
    };
    let exact = Squash {
        straight_through: false,
        beta,
    };
    let gradient = |k: &Squash| {
        let mut g = vec![0.0f32; net.parameter_count()];
        train::sample_gradient_with(k, &net, &record, sample, &c, 1.0, &mut g).unwrap();
        g
    };
    let (g_exact, g_st) = (
        gradient(&exact),
        gradient(&Squash {
            straight_through: true,
            beta,
        }),
    );
    let loss = |n: &CConvNet| {
        let mut g = vec![0.0f32; n.parameter_count()];
        train::sample_gradient_with(&exact, n, &record, sample, &c, 1.0, &mut g).unwrap()
    };
    let (mut checked, mut agreed, mut st_agreed) = (0, 0, 0);
    let mut confidence_checked = 0;
    for spec in &net.tensors {
        // The last entry of each tensor of the last layer is the confidence channel's.
        for k in [0, spec.len / 3, spec.len - 2, spec.len - 1] {
            let idx = spec.offset + k;
            let h = 4e-3f32;
            let (mut p, mut m) = (net.clone(), net.clone());
            p.params[idx] += h;
            m.params[idx] -= h;
            let fd = (loss(&p) - loss(&m)) / (2.0 * h as f64);
            if fd.abs() < 1e-5 {
                continue;
            }
            let close = |g: f32| (fd - g as f64).abs() < 2e-2 * fd.abs() + 1e-5;
            let last_layer = spec.name.starts_with("conv3.") || spec.name.starts_with("dense3.");
            if confidence_output && k == spec.len - 1 && last_layer {
                assert!(
                    close(g_exact[idx]),
                    "{}: {} against {fd}",
                    spec.name,
                    g_exact[idx]
                );
                confidence_checked += 1;
            }
            checked += 1;
            agreed += usize::from(close(g_exact[idx]));
            st_agreed += usize::from(close(g_st[idx]));
        }
    }
    assert!(checked >= 20, "{checked}");
    if confidence_output {
        // The four tensors of the last layer, each through its confidence entry.
        assert_eq!(confidence_checked, 4);
    }
    assert!(
        agreed as f64 >= 0.9 * checked as f64,
        "β = {beta}: {agreed} of {checked}"
    );
    // Leaving the VJP out is visibly wrong.
    assert!(
        st_agreed as f64 <= 0.5 * checked as f64,
        "β = {beta}, straight-through: {st_agreed} of {checked}"
    );
}

/// Refuses non-finite input, as the energy solve does.
struct Picky;

impl train::StepConstraint for Picky {
    type Tape = ();
    fn forward(
        &self,
        _: &train::StepContext,
        _: &[[f32; 3]],
        p: Vec<[f32; 3]>,
        _: Option<&[f32]>,
    ) -> Result<(Vec<[f32; 3]>, ()), TrainError> {
        if p.iter().flatten().any(|c| !c.is_finite()) {
            return Err(TrainError::Constraint("non-finite input".into()));
        }
        Ok((p, ()))
    }
    fn backward(&self, _: &(), g: Vec<[f32; 3]>) -> train::ConstraintGradients {
        g.into()
    }
}

/// A network whose step is not finite is a divergence at that iteration, named as the
/// network's, not the constraint's refusal of its input.
#[test]
fn a_non_finite_network_step_is_a_divergence_not_a_constraint_error() {
    let data = vec![falling_block(8, 0.0)];
    let c = tiny_config();
    let dir = tempfile::tempdir().unwrap();
    let mut s = fresh_state(&c);
    let bias = s
        .net
        .tensors
        .iter()
        .rfind(|t| t.name.ends_with(".bias"))
        .unwrap()
        .clone();
    // The output layer's bias: no ReLU after it to swallow the NaN.
    s.net.params[bias.offset] = f32::NAN;
    let err = train::train_with(
        &Picky,
        |_, _| Ok(()),
        &mut s,
        &data,
        &[],
        &c,
        4,
        &dir.path().join("n.ckpt"),
        |_| {},
    )
    .unwrap_err();
    let TrainError::NonFinite { iteration, what } = &err else {
        panic!("{err}")
    };
    assert_eq!(*iteration, 0);
    assert!(what.contains("the network's step 1"), "{what}");
}

/// Validation during training reports what the trained model predicts: with the identity
/// constraint the network's own step errors (the same bits), with a constraint the errors
/// after it.
#[test]
fn validation_is_taken_after_the_step_constraint() {
    let data = vec![falling_block(8, 0.0), falling_block(8, 0.1)];
    let c = tiny_config();
    let net = CConvNet::new(c.architecture.clone(), 3).unwrap();
    let plain = rivulet_cconv::eval::step_errors(&net, &data, 2);
    let identity = train::validation_errors(&train::Unconstrained, &net, 5, &data, 2).unwrap();
    assert_eq!(
        (plain.err_n1, plain.err_n2),
        (identity.err_n1, identity.err_n2)
    );
    let squash = Squash {
        straight_through: false,
        beta: 0.0,
    };
    let after = train::validation_errors(&squash, &net, 5, &data, 2).unwrap();
    assert!(
        (after.err_n1 - plain.err_n1).abs() > 1e-3 * plain.err_n1,
        "{} against {}",
        after.err_n1,
        plain.err_n1
    );
}
