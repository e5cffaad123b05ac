//! DeepLagrangianFluids files written by the real Python `msgpack`, `msgpack-numpy` and
//! `zstandard` packages (`tests/fixtures/dlf/make_fixtures.py`, as DLF's
//! `create_physics_records.py`): read back against the free-fall formula that wrote them,
//! evaluated and trained on, and their broken variants refused with the file and frame named.

use std::path::{Path, PathBuf};

use rivulet_cconv::data::{load_split, read_dlf_file, write_dlf_file, DlfFrame, Split};
use rivulet_cconv::train::{self, TrainConfig, TrainState};
use rivulet_cconv::CConvNet;

fn fixtures() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/dlf")
}

fn flat(name: &str) -> PathBuf {
    fixtures().join("flat").join(name)
}

/// make_fixtures.py's SIM_0001: a 6×6×6 block from corner (0.15, 0.3, 0.2) at spacing 2r,
/// v0 = (0.5, 0, −0.25) m/s, free fall x = x0 + v0 t + g t²/2, v = v0 + g t, 50 fps.
fn sim_0001_truth(frame: usize) -> (Vec<[f64; 3]>, Vec<[f64; 3]>) {
    let (corner, v0, g) = ([0.15, 0.3, 0.2], [0.5, 0.0, -0.25], [0.0, -9.81, 0.0]);
    let t = frame as f64 / 50.0;
    let (mut x, mut v) = (Vec::new(), Vec::new());
    for i in 0..6 {
        for j in 0..6 {
            for k in 0..6 {
                let x0 = [
                    corner[0] + 0.05 * i as f64,
                    corner[1] + 0.05 * j as f64,
                    corner[2] + 0.05 * k as f64,
                ];
                x.push(std::array::from_fn(|a| {
                    x0[a] + v0[a] * t + 0.5 * g[a] * t * t
                }));
                v.push(std::array::from_fn(|a| v0[a] + g[a] * t));
            }
        }
    }
    (x, v)
}

fn max_diff(a: &[[f32; 3]], b: &[[f64; 3]]) -> f64 {
    assert_eq!(a.len(), b.len());
    a.iter()
        .zip(b)
        .flat_map(|(p, q)| (0..3).map(move |k| (p[k] as f64 - q[k]).abs()))
        .fold(0.0, f64::max)
}

#[test]
fn reads_the_files_as_msgpack_numpy_wrote_them() {
    let mut frame = 0;
    for chunk in ["sim_0001_00.msgpack.zst", "sim_0001_01.msgpack.zst"] {
        let frames = read_dlf_file(&flat(chunk)).unwrap();
        // np.array_split(range(10), 2): frames 0–4 and 5–9.
        assert_eq!(frames.len(), 5, "{chunk}");
        for (k, f) in frames.iter().enumerate() {
            assert_eq!(f.frame_id, frame as i64);
            assert_eq!(f.scene_id, "sim_0001");
            let (x, v) = sim_0001_truth(frame);
            // f32 rounding of values below 1 m and 3 m/s.
            assert!(max_diff(&f.pos, &x) < 1e-7, "{chunk} frame {k}");
            assert!(max_diff(&f.vel, &v) < 3e-7, "{chunk} frame {k}");
            // m = density0·(2r)³ = 1000·0.05³ kg.
            assert!(f.m.iter().all(|&m| (m - 0.125).abs() < 1e-7));
            assert!(f.viscosity.iter().all(|&nu| nu == 0.01));
            // The box only in the first frame of each file, as DLF writes it.
            assert_eq!(f.boundary.is_some(), k == 0);
            frame += 1;
        }
        let (b, n) = frames[0].boundary.as_ref().unwrap();
        // 16×16 samples on each of the 6 faces of the 0.8 m cube.
        assert_eq!(b.len(), 6 * 16 * 16);
        for (p, nrm) in b.iter().zip(n) {
            let len = (nrm[0] * nrm[0] + nrm[1] * nrm[1] + nrm[2] * nrm[2]).sqrt();
            assert!((len - 1.0).abs() < 1e-6);
            // Inward: a step along the normal stays inside the box.
            assert!((0..3).all(|a| (0.0..=0.8).contains(&(p[a] + 0.05 * nrm[a]))));
        }
    }
}

#[test]
fn other_dtypes_read_as_the_float32_file() {
    // The same frames as >f4 (Fortran order), <f8 and >f8 arrays, with int32, uint8, plain
    // int and 0-d array frame ids.
    let reference = read_dlf_file(&flat("sim_0001_00.msgpack.zst")).unwrap();
    let other = read_dlf_file(&fixtures().join("dtypes/sim_0101_00.msgpack.zst")).unwrap();
    assert_eq!(other.len(), reference.len());
    for (a, b) in other.iter().zip(&reference) {
        assert_eq!(a.scene_id, "sim_0101");
        assert_eq!(
            DlfFrame {
                scene_id: b.scene_id.clone(),
                ..a.clone()
            },
            *b
        );
    }
}

#[test]
fn the_writer_produces_the_values_python_wrote() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["sim_0001_00.msgpack.zst", "sim_0002_00.msgpack.zst"] {
        let frames = read_dlf_file(&flat(name)).unwrap();
        let ours = dir.path().join(name);
        write_dlf_file(&ours, &frames).unwrap();
        let unpack = |p: &Path| zstd::decode_all(std::fs::read(p).unwrap().as_slice()).unwrap();
        assert!(unpack(&ours) == unpack(&flat(name)), "{name}");
    }
}

#[test]
fn a_flat_folder_serves_both_splits_and_m_gives_the_rest_density() {
    for split in [Split::Train, Split::Validation] {
        let scenes = load_split(&fixtures().join("flat"), split).unwrap();
        let note = scenes.note.as_deref().unwrap();
        assert!(note.contains("both training and validation"), "{note}");
        let summary: Vec<(&str, usize, usize)> = scenes
            .records
            .iter()
            .map(|r| (r.name.as_str(), r.frames, r.particles))
            .collect();
        assert_eq!(summary, [("sim_0001", 10, 216), ("sim_0002", 8, 124)]);
        // The two chunks of sim_0001 joined in frame order.
        let r = &scenes.records[0];
        for frame in [0, 4, 5, 9] {
            let (x, _) = sim_0001_truth(frame);
            assert!(
                max_diff(r.frame_positions(frame), &x) < 1e-7,
                "frame {frame}"
            );
        }
        // sim_0002: 60 particles of density0 1000 then 64 of 1500, ν 0.01 and 0.05.
        let r = &scenes.records[1];
        for (i, (&rho, &nu)) in r.rest_density.iter().zip(&r.viscosity).enumerate() {
            let (want_rho, want_nu) = if i < 60 {
                (1000.0, 0.01)
            } else {
                (1500.0, 0.05)
            };
            assert!((rho - want_rho).abs() < 1e-2, "particle {i}: {rho}");
            assert_eq!(nu, want_nu);
        }
    }
}

fn split_layout(with_valid: bool) -> tempfile::TempDir {
    let dir = tempfile::tempdir().unwrap();
    let train = dir.path().join("train");
    std::fs::create_dir(&train).unwrap();
    for name in ["sim_0001_00.msgpack.zst", "sim_0001_01.msgpack.zst"] {
        std::fs::copy(flat(name), train.join(name)).unwrap();
    }
    if with_valid {
        let valid = dir.path().join("valid");
        std::fs::create_dir(&valid).unwrap();
        std::fs::copy(
            flat("sim_0002_00.msgpack.zst"),
            valid.join("sim_0002_00.msgpack.zst"),
        )
        .unwrap();
    }
    dir
}

#[test]
fn train_and_valid_folders_are_the_two_splits() {
    let dir = split_layout(true);
    let train = load_split(dir.path(), Split::Train).unwrap();
    let valid = load_split(dir.path(), Split::Validation).unwrap();
    assert!(train.note.is_none() && valid.note.is_none());
    assert_eq!(train.records[0].name, "sim_0001");
    assert_eq!(valid.records[0].name, "sim_0002");
    let dir = split_layout(false);
    let e = load_split(dir.path(), Split::Validation)
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("without a `valid/` folder"), "{e}");
}

#[test]
fn two_training_iterations_on_the_fixtures() {
    let scenes = load_split(&fixtures().join("flat"), Split::Train).unwrap();
    let config = TrainConfig {
        iterations: 2,
        batch_size: 2,
        checkpoint_every: 1,
        validate_every: 2,
        validation_scenes: 2,
        validation_frame_stride: 3,
        ..Default::default()
    };
    let net = CConvNet::new(config.architecture.clone(), config.seed).unwrap();
    let mut state = TrainState::start(net);
    let dir = tempfile::tempdir().unwrap();
    let ckpt = dir.path().join("m.ckpt.safetensors");
    let (mut losses, mut validation) = (Vec::new(), None);
    train::train(
        &mut state,
        &scenes.records,
        &scenes.records,
        &config,
        2,
        &scenes.dataset_hash,
        &ckpt,
        |p| {
            losses.push(p.loss);
            validation = validation.or(p.validation);
        },
    )
    .unwrap();
    assert_eq!(state.iteration, 2);
    assert!(losses.len() == 2 && losses.iter().all(|l| l.is_finite() && *l > 0.0));
    let (n1, n2) = validation.unwrap();
    assert!(n1.is_finite() && n2.is_finite() && n1 > 0.0);
    assert!(ckpt.is_file());
}

fn error_of(path: &Path) -> String {
    read_dlf_file(path).unwrap_err().to_string()
}

#[test]
fn broken_files_name_the_file_and_the_frame() {
    for (case, frame, want) in [
        ("missing_pos", 1, "missing field `pos`"),
        ("missing_vel", 2, "missing field `vel`"),
        ("mismatched", 3, "`vel` has 123 rows, `pos` 124"),
    ] {
        let folder = fixtures().join("broken").join(case);
        let file = folder.join("sim_0003_00.msgpack.zst");
        let at = format!("frame {frame} (frame_id {frame}): ");
        for e in [
            error_of(&file),
            load_split(&folder, Split::Validation)
                .err()
                .unwrap()
                .to_string(),
        ] {
            assert!(
                e.contains(&format!("{}: {at}{want}", file.display())),
                "{case}: {e}"
            );
        }
    }
}

#[test]
fn refused_encodings_name_the_file_frame_and_dtype() {
    for (case, want) in [
        ("record", "`pos` is a record array"),
        (
            "object",
            "`vel` is an object array, which msgpack-numpy pickles",
        ),
        ("float16", "`pos`: dtype `<f2` (float16)"),
        ("int", "`pos` has dtype <i4; expected floats"),
    ] {
        let file = fixtures()
            .join("refused")
            .join(format!("{case}.msgpack.zst"));
        let e = error_of(&file);
        assert!(
            e.contains(&format!("{}: frame 1 (frame_id 1): {want}", file.display())),
            "{case}: {e}"
        );
    }
}

#[test]
fn chunks_that_do_not_join_are_refused_with_the_file_and_frame() {
    let first = read_dlf_file(&flat("sim_0001_00.msgpack.zst")).unwrap();
    let second = read_dlf_file(&flat("sim_0001_01.msgpack.zst")).unwrap();
    type Change = Box<dyn Fn(&mut DlfFrame)>;
    let cases: Vec<(&str, Change, &str)> = vec![
        (
            "gap",
            Box::new(|f| f.frame_id += 1),
            "frame 0 (frame_id 6) does not follow on (a chunk is missing?) from",
        ),
        (
            "repeat",
            Box::new(|f| f.frame_id -= 5),
            "frame 0 (frame_id 0) repeats the frame_id of",
        ),
        (
            "scene",
            Box::new(|f| f.scene_id = "sim_0009".into()),
            "frame 0 (frame_id 5) has scene_id `sim_0009`",
        ),
        (
            "count",
            Box::new(|f| {
                f.pos.pop();
                f.vel.pop();
                f.m.pop();
                f.viscosity.pop();
            }),
            "frame 0 (frame_id 5) has 215 particles",
        ),
    ];
    for (case, change, want) in cases {
        let dir = tempfile::tempdir().unwrap();
        write_dlf_file(&dir.path().join("sim_0001_00.msgpack.zst"), &first).unwrap();
        let mut frames = second.clone();
        frames.iter_mut().for_each(&change);
        let path = dir.path().join("sim_0001_01.msgpack.zst");
        write_dlf_file(&path, &frames).unwrap();
        let e = load_split(dir.path(), Split::Train)
            .err()
            .unwrap()
            .to_string();
        assert!(
            e.contains(&format!("{}: {want}", path.display())),
            "{case}: {e}"
        );
    }
}
