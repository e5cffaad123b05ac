//! `rivulet train | eval | predict | compare` end to end on a tiny dataset, and their bad-input
//! errors.

use std::path::Path;

mod common;
use common::run;

/// A 0.2 m cube of water in a 0.6 m box (about 60 particles at r = 0.025).
const SMALL_TANK: &str = r#"
name = "small_tank"
duration = 0.1
[container]
shape = "box"
min = [0, 0, 0]
max = [0.6, 0.6, 0.6]
[[fluid]]
shape = "box"
size = [0.2, 0.2, 0.2]
position = [0.3, 0.2, 0.3]
"#;

const TINY_TRAINING: &str = r#"
iterations = 2
batch_size = 1
checkpoint_every = 1
validate_every = 1
validation_scenes = 1
validation_frame_stride = 3
"#;

fn p(path: &Path) -> &str {
    path.to_str().unwrap()
}

/// One training and one validation scene of at most 2,000 particles, `seconds` long.
fn tiny_dataset(data: &Path, seconds: &str, seed: &str) {
    let (ok, text) = run(&[
        "dataset",
        "--out",
        p(data),
        "--train",
        "1",
        "--val",
        "1",
        "--seconds",
        seconds,
        "--seed",
        seed,
        "--max-particles",
        "2000",
    ]);
    assert!(ok, "{text}");
}

#[test]
fn train_eval_predict_end_to_end() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data = d.join("data");
    tiny_dataset(&data, "0.12", "5");
    std::fs::write(d.join("train.toml"), TINY_TRAINING).unwrap();
    let model = d.join("m.safetensors");
    let (ok, text) = run(&[
        "train",
        "--data",
        p(&data),
        "--out",
        p(&model),
        "--config",
        p(&d.join("train.toml")),
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("validation err_n1"), "{text}");
    // A second run refuses to overwrite; --resume of a finished run only rewrites it.
    let (ok, text) = run(&[
        "train",
        "--data",
        p(&data),
        "--out",
        p(&model),
        "--config",
        p(&d.join("train.toml")),
    ]);
    assert!(!ok && text.contains("--resume"), "{text}");

    let json = d.join("eval.json");
    let (ok, text) = run(&[
        "eval",
        "--model",
        p(&model),
        "--data",
        p(&data),
        "--json",
        p(&json),
        "--constrain",
        "global,jacobi",
    ]);
    assert!(ok, "{text}");
    assert!(text.contains("| err_n1 (m) |"), "{text}");
    assert!(text.contains("CConv + constraint (jacobi)"), "{text}");
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    for key in [
        "err_n1",
        "err_n2",
        "whole_seq",
        "mse_T",
        "density_error_avg_pct",
        "density_error_max_pct",
        "penetrations",
        "ms_per_step",
    ] {
        assert!(j[key].is_number(), "{key} in {j}");
        assert!(j["inertial"][key].is_number(), "inertial {key}");
        for c in 0..2 {
            assert!(j["constrained"][c][key].is_number(), "constrained {key}");
        }
    }
    assert_eq!(j["constrained"][0]["name"], "CConv + constraint (global)");

    let scene = d.join("tank.toml");
    std::fs::write(&scene, SMALL_TANK).unwrap();
    let out = d.join("pred");
    let (ok, text) = run(&[
        "predict",
        "--model",
        p(&model),
        "--scene",
        p(&scene),
        "--frames",
        "3",
        "--out",
        p(&out),
    ]);
    assert!(ok, "{text}");
    assert!(out.join("fluid_00003.ply").exists(), "{text}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out.join("summary.json")).unwrap()).unwrap();
    assert_eq!(s["frames"], 3);
    assert!(s["constrain"].is_null());

    // The constraint solve after each step, its configuration from a file.
    let solve = d.join("solve.toml");
    std::fs::write(&solve, "max_iterations = 5\nmethod = \"global\"\n").unwrap();
    let out_c = d.join("pred_c");
    let (ok, text) = run(&[
        "predict",
        "--model",
        p(&model),
        "--scene",
        p(&scene),
        "--frames",
        "2",
        "--constrain",
        "--constraint-config",
        p(&solve),
        "--out",
        p(&out_c),
    ]);
    assert!(ok, "{text}");
    let s: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(out_c.join("summary.json")).unwrap())
            .unwrap();
    assert_eq!(
        (s["frames"].as_u64(), s["constrain"].as_str()),
        (Some(2), Some("global"))
    );
    std::fs::write(&solve, "max_iterations = -5\n").unwrap();
    let (ok, text) = run(&[
        "predict",
        "--model",
        p(&model),
        "--scene",
        p(&scene),
        "--constrain",
        "jacobi",
        "--constraint-config",
        p(&solve),
        "--out",
        p(&d.join("pred_bad")),
    ]);
    assert!(!ok && text.contains("solve.toml"), "{text}");
    assert!(
        !d.join("pred_bad").exists(),
        "no output for a refused configuration"
    );

    // The predicted frame is a valid initial state for another prediction.
    let out2 = d.join("pred2");
    let init = out.join("fluid_00003.ply");
    let (ok, text) = run(&[
        "predict",
        "--model",
        p(&model),
        "--scene",
        p(&scene),
        "--init",
        p(&init),
        "--frames",
        "1",
        "--out",
        p(&out2),
        "--format",
        "vtu",
    ]);
    assert!(ok, "{text}");
    assert!(out2.join("fluid.pvd").exists() || std::fs::read_dir(&out2).unwrap().count() > 2);
}

#[test]
fn bad_inputs_give_clear_errors() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let scene = d.join("tank.toml");
    std::fs::write(&scene, SMALL_TANK).unwrap();

    // A corrupt model file.
    let corrupt = d.join("corrupt.safetensors");
    std::fs::write(&corrupt, b"\x10\x00\x00\x00\x00\x00\x00\x00{garbage").unwrap();
    let (ok, text) = run(&[
        "predict",
        "--model",
        p(&corrupt),
        "--scene",
        p(&scene),
        "--out",
        p(&d.join("o1")),
    ]);
    assert!(!ok && text.contains("corrupt.safetensors"), "{text}");

    // A PLY without velocities.
    let ply = d.join("still.ply");
    std::fs::write(&ply, "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\nend_header\n0.3 0.3 0.3\n").unwrap();
    let (ok, text) = run(&[
        "predict",
        "--scene",
        p(&scene),
        "--init",
        p(&ply),
        "--out",
        p(&d.join("o2")),
    ]);
    assert!(
        !ok && text.contains("still.ply") && text.contains("velocities"),
        "{text}"
    );

    // Particles outside the scene.
    let far = d.join("far.ply");
    std::fs::write(&far, "ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\nproperty float vx\nproperty float vy\nproperty float vz\nend_header\n0.3 0.3 0.3 0 0 0\n5 5 5 0 0 0\n").unwrap();
    let (ok, text) = run(&[
        "predict",
        "--scene",
        p(&scene),
        "--init",
        p(&far),
        "--out",
        p(&d.join("o3")),
    ]);
    assert!(
        !ok && text.contains("far.ply") && text.contains("outside"),
        "{text}"
    );
    assert!(!d.join("o3").exists(), "no output for a refused input");

    // A diverging rollout stops with the frame named and keeps the frames before it.
    let o4 = d.join("o4");
    let (ok, text) = run(&[
        "predict",
        "--scene",
        p(&scene),
        "--frames",
        "3",
        "--max-speed",
        "0.01",
        "--out",
        p(&o4),
    ]);
    assert!(!ok && text.contains("diverged at frame 1"), "{text}");
    assert!(o4.join("fluid_00000.ply").exists() && o4.join("summary.json").exists());

    // A dataset whose record lacks a field.
    let data = d.join("data");
    tiny_dataset(&data, "0.06", "9");
    let val = data.join("val/scene_0000.safetensors");
    // Two sound records swapped: each no longer matches the manifest's sha256.
    let train = data.join("train/scene_0000.safetensors");
    let (a, b) = (std::fs::read(&train).unwrap(), std::fs::read(&val).unwrap());
    std::fs::write(&train, &b).unwrap();
    std::fs::write(&val, &a).unwrap();
    let (ok, text) = run(&["eval", "--data", p(&data)]);
    assert!(!ok && text.contains("does not match the sha256"), "{text}");
    std::fs::write(&train, &a).unwrap();
    std::fs::write(&val, &b).unwrap();
    let bytes = std::fs::read(&val).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let kept: Vec<(String, safetensors::tensor::TensorView)> = st
        .tensors()
        .into_iter()
        .filter(|(n, _)| n != "velocities")
        .collect();
    let stripped = safetensors::serialize(kept, header.metadata().clone()).unwrap();
    std::fs::write(&val, stripped).unwrap();
    let (ok, text) = run(&["eval", "--data", p(&data)]);
    assert!(
        !ok && text.contains("scene_0000.safetensors") && text.contains("velocities"),
        "{text}"
    );
}

/// DLF files written by the real msgpack-numpy (crates/cconv/tests/fixtures/dlf).
fn dlf_fixtures() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../cconv/tests/fixtures/dlf")
}

#[test]
fn train_and_eval_on_deeplagrangianfluids_files() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let flat = dlf_fixtures().join("flat");
    std::fs::write(d.join("train.toml"), TINY_TRAINING).unwrap();
    let model = d.join("m.safetensors");
    let (ok, text) = run(&[
        "train",
        "--data",
        p(&flat),
        "--out",
        p(&model),
        "--config",
        p(&d.join("train.toml")),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("using its 2 simulations as both training and validation scenes")
            && text.contains("loaded 2 training scenes")
            && text.contains("validation err_n1"),
        "{text}"
    );

    // DLF's own layout: train/ and valid/ folders.
    let data = d.join("dlf");
    for (split, names) in [
        ("train", &["sim_0001_00", "sim_0001_01"][..]),
        ("valid", &["sim_0002_00"][..]),
    ] {
        std::fs::create_dir_all(data.join(split)).unwrap();
        for n in names {
            let name = format!("{n}.msgpack.zst");
            std::fs::copy(flat.join(&name), data.join(split).join(&name)).unwrap();
        }
    }
    for (folder, scenes) in [(&flat, 2), (&data, 1)] {
        let json = d.join("eval.json");
        let (ok, text) = run(&[
            "eval",
            "--model",
            p(&model),
            "--data",
            p(folder),
            "--json",
            p(&json),
        ]);
        assert!(ok, "{text}");
        assert_eq!(text.contains("note: "), folder == &flat, "{text}");
        let j: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        assert_eq!(j["scenes"], scenes, "{j}");
        assert!(j["err_n1"].as_f64().unwrap() > 0.0, "{j}");
        // The fixtures fall freely, which the integration alone reproduces.
        assert!(j["inertial"]["err_n1"].as_f64().unwrap() < 1e-6, "{j}");
    }

    for (case, want) in [
        ("missing_pos", "frame 1 (frame_id 1): missing field `pos`"),
        ("missing_vel", "frame 2 (frame_id 2): missing field `vel`"),
        (
            "mismatched",
            "frame 3 (frame_id 3): `vel` has 123 rows, `pos` 124",
        ),
    ] {
        let folder = dlf_fixtures().join("broken").join(case);
        let (ok, text) = run(&["eval", "--data", p(&folder)]);
        assert!(
            !ok && text.contains(&format!("sim_0003_00.msgpack.zst: {want}")),
            "{case}: {text}"
        );
    }
}

#[test]
fn compare_writes_the_table_json_and_svgs_and_constrain_on_an_energy_model_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data = dlf_fixtures().join("flat");
    let json = d.join("compare.json");
    let svg = d.join("svg");
    let (ok, text) = run(&[
        "compare",
        "--models",
        "default-cconv",
        "default-energy",
        "--data",
        p(&data),
        "--json",
        p(&json),
        "--svg",
        p(&svg),
    ]);
    assert!(ok, "{text}");
    assert!(
        text.contains("| err_n1 (m) |") && text.contains("(×"),
        "{text}"
    );
    let j: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
    assert_eq!(j["models"][0]["model"], "default-cconv");
    assert_eq!(j["models"][1]["model"], "default-energy");
    assert!(j["models"][1]["penetrations"].is_u64());
    for f in [
        "whole_seq.svg",
        "mse.svg",
        "density_error.svg",
        "penetrations.svg",
    ] {
        assert!(svg.join(f).is_file(), "{f}");
    }
    let (ok, text) = run(&[
        "eval",
        "--model",
        "default-energy",
        "--data",
        p(&data),
        "--constrain",
        "jacobi",
    ]);
    assert!(!ok && text.contains("energy model"), "{text}");
    let (ok, text) = run(&[
        "compare",
        "--models",
        "nope.safetensors",
        "--data",
        p(&data),
    ]);
    assert!(!ok && text.contains("nope.safetensors"), "{text}");
}

/// `--method energy` from a CConv model (`--init`), its metadata, a bad [solver] table.
#[test]
fn end_to_end_training_from_a_cconv_model() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    let data = d.join("data");
    tiny_dataset(&data, "0.12", "5");
    let cfg = d.join("train.toml");
    std::fs::write(
        &cfg,
        format!("{TINY_TRAINING}\n[solver]\nmethod = \"jacobi\"\nmax_iterations = 20\n"),
    )
    .unwrap();
    let start = d.join("start.safetensors");
    let (ok, text) = run(&[
        "train",
        "--data",
        p(&data),
        "--out",
        p(&start),
        "--config",
        p(&cfg),
    ]);
    assert!(ok, "{text}");
    let energy = d.join("e.safetensors");
    let args = [
        "train",
        "--data",
        p(&data),
        "--out",
        p(&energy),
        "--config",
        p(&cfg),
        "--method",
        "energy",
        "--init",
        p(&start),
    ];
    let (ok, text) = run(&args);
    assert!(ok, "{text}");
    assert!(
        text.contains("fresh Adam") && text.contains("constraint solves"),
        "{text}"
    );
    let bytes = std::fs::read(&energy).unwrap();
    let (_, header) = safetensors::SafeTensors::read_metadata(&bytes).unwrap();
    let meta: serde_json::Value =
        serde_json::from_str(&header.metadata().as_ref().unwrap()["rivulet"]).unwrap();
    assert_eq!(meta["method"], "energy");
    assert_eq!(meta["solver"]["max_iterations"], 20);
    assert!(meta["notes"]["init"]
        .as_str()
        .unwrap()
        .starts_with("start.safetensors"));
    // A resume with another method is refused, naming the checkpoint.
    let (ok, text) = run(&[
        "train",
        "--data",
        p(&data),
        "--out",
        p(&energy),
        "--config",
        p(&cfg),
        "--resume",
    ]);
    assert!(
        !ok && text.contains("e.safetensors.ckpt.safetensors") && text.contains("method"),
        "{text}"
    );
    // An out-of-range solver field, or an unknown product precision, names the file and
    // the field (and the precision's choices).
    let bad: [(&str, &str, &[&str]); 2] = [
        ("[solver]\nmax_step = -1\n", "energy", &["max_step"]),
        (
            "matmul_precision = \"fp8\"\n",
            "cconv",
            &["matmul_precision", "`f32` or `bf16`"],
        ),
    ];
    for (extra, method, needles) in bad {
        std::fs::write(&cfg, format!("{TINY_TRAINING}\n{extra}")).unwrap();
        let (ok, text) = run(&[
            "train",
            "--data",
            p(&data),
            "--out",
            p(&d.join("f.safetensors")),
            "--config",
            p(&cfg),
            "--method",
            method,
        ]);
        assert!(!ok && text.contains("train.toml"), "{text}");
        for needle in needles {
            assert!(text.contains(needle), "{needle}: {text}");
        }
    }
}
