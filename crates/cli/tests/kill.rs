//! `kill -9` at random moments. Each long job (`simulate`, `dataset`, `train`,
//! `reconstruct`, `run`) is killed several times and resumed with the command a user would
//! type; after every kill no file is half-written under its final name, and the final
//! outputs are byte-identical to those of an uninterrupted run (timings aside).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::{Duration, Instant};

use rand::{RngExt, SeedableRng};

mod common;
use common::{rendered, rivulet, run, SMALL_DAM};

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

/// Every file under `dir` (relative paths), lock files left out. A running job renames
/// files meanwhile, so entries that vanish while listing are skipped.
fn list(dir: &Path) -> Vec<PathBuf> {
    fn walk(root: &Path, dir: &Path, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for e in entries.flatten() {
            let p = e.path();
            if p.is_dir() {
                walk(root, &p, out);
            } else if !p.to_string_lossy().ends_with(".lock") {
                out.push(p.strip_prefix(root).unwrap().to_path_buf());
            }
        }
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out);
    out.sort();
    out
}

/// Every file under `dir` with its bytes, lock files left out (no job may be running).
fn files(dir: &Path) -> BTreeMap<PathBuf, Vec<u8>> {
    list(dir)
        .into_iter()
        .map(|rel| {
            let bytes = std::fs::read(dir.join(&rel)).unwrap();
            (rel, bytes)
        })
        .collect()
}

/// Whether a file name is a temporary file of an atomic write (`.NAME.PID.tmp`, or
/// `.STEM.PID.tmp.EXT` for a video): those are not under a final name.
fn is_temporary(name: &str) -> bool {
    name.starts_with('.') && name.contains(".tmp")
}

/// After a kill: every file under its final name is whole (it parses as its format says).
fn assert_complete(dir: &Path, when: &str) {
    for (rel, bytes) in files(dir) {
        let name = rel.file_name().unwrap().to_string_lossy().into_owned();
        if is_temporary(&name) {
            continue;
        }
        let what = format!("{when}: {} is not whole", rel.display());
        if name.ends_with(".ply") {
            rivulet_particles::formats::ply::decode(&bytes, &rel).expect(&what);
        } else if name.ends_with(".json") {
            serde_json::from_slice::<serde_json::Value>(&bytes).expect(&what);
        } else if name.ends_with(".safetensors") {
            safetensors::SafeTensors::deserialize(&bytes).expect(&what);
        } else if name.ends_with(".png") {
            image::load_from_memory(&bytes).expect(&what);
        } else if name.ends_with(".toml") || name.ends_with(".txt") {
            assert!(std::str::from_utf8(&bytes).is_ok(), "{what}");
        } else if name.ends_with(".html") {
            assert!(
                String::from_utf8_lossy(&bytes)
                    .trim_end()
                    .ends_with("</html>"),
                "{what}"
            );
        }
    }
}

/// JSON with every wall-time figure removed (keys naming seconds or milliseconds of wall
/// time, and per-frame timing lists), for comparing runs.
fn without_timings(bytes: &[u8]) -> serde_json::Value {
    fn strip(v: &mut serde_json::Value) {
        match v {
            serde_json::Value::Object(m) => {
                m.retain(|k, _| {
                    !(k.ends_with("_s")
                        || k.ends_with("_ms")
                        || k.starts_with("ms_")
                        || k.starts_with("us_")
                        || k.ends_with("_us")
                        || k.starts_with("wall")
                        || k == "seconds"
                        || k == "timings"
                        || k == "wall"
                        // How many runs made a model is its history, not its content.
                        || k == "train_runs")
                });
                m.values_mut().for_each(strip);
            }
            serde_json::Value::Array(a) => a.iter_mut().for_each(strip),
            _ => {}
        }
    }
    let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    strip(&mut v);
    v
}

/// Where two JSON values first differ, as a path and the two values there.
fn first_difference(x: &serde_json::Value, y: &serde_json::Value, at: &str) -> String {
    use serde_json::Value;
    match (x, y) {
        (Value::Object(a), Value::Object(b)) => {
            for (k, v) in a {
                match b.get(k) {
                    Some(w) if v != w => return first_difference(v, w, &format!("{at}/{k}")),
                    None => return format!("{at}/{k} only in the first"),
                    _ => {}
                }
            }
            format!("{at}: keys {:?} against {:?}", a.keys(), b.keys())
        }
        (Value::Array(a), Value::Array(b)) if a.len() == b.len() => {
            let i = (0..a.len()).find(|&i| a[i] != b[i]).unwrap_or(0);
            first_difference(&a[i], &b[i], &format!("{at}[{i}]"))
        }
        _ => {
            let short = |v: &Value| v.to_string().chars().take(200).collect::<String>();
            format!("{at}: {} against {}", short(x), short(y))
        }
    }
}

/// A model or checkpoint file: its tensors' bytes and its metadata, the wall time left out.
fn model_without_wall_time(bytes: &[u8]) -> (BTreeMap<String, Vec<u8>>, serde_json::Value) {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let tensors = st
        .tensors()
        .into_iter()
        .map(|(name, view)| (name, view.data().to_vec()))
        .collect();
    let (_, meta) = safetensors::SafeTensors::read_metadata(bytes).unwrap();
    let meta: BTreeMap<String, String> = meta
        .metadata()
        .clone()
        .unwrap_or_default()
        .into_iter()
        .collect();
    let meta = meta
        .into_iter()
        .map(|(k, v)| {
            let v = serde_json::from_str::<serde_json::Value>(&v)
                .map(|j| without_timings(j.to_string().as_bytes()))
                .unwrap_or(serde_json::Value::String(v));
            (k, v)
        })
        .collect::<serde_json::Map<_, _>>();
    (tensors, serde_json::Value::Object(meta))
}

/// How the outputs of two runs are compared, file by file.
fn assert_same_outputs(a: &Path, b: &Path, job: &str) {
    let (fa, fb) = (files(a), files(b));
    let names = |f: &BTreeMap<PathBuf, Vec<u8>>| -> Vec<PathBuf> {
        f.keys()
            .filter(|p| !is_temporary(&p.file_name().unwrap().to_string_lossy()))
            .cloned()
            .collect()
    };
    assert_eq!(names(&fa), names(&fb), "{job}: the runs wrote other files");
    for (rel, x) in &fa {
        let name = rel.file_name().unwrap().to_string_lossy().into_owned();
        if is_temporary(&name) {
            continue;
        }
        let y = &fb[rel];
        let what = format!(
            "{job}: {} differs from the uninterrupted run's",
            rel.display()
        );
        if name.ends_with(".log.json") {
            // A training log lists each run's iterations and wall time: its history.
            continue;
        } else if name.ends_with(".json") {
            // Paths into the output folder name the run's own folder.
            let local = |bytes: &[u8], dir: &Path| {
                String::from_utf8_lossy(bytes).replace(dir.to_str().unwrap(), "OUT")
            };
            let (x, y) = (
                without_timings(local(x, a).as_bytes()),
                without_timings(local(y, b).as_bytes()),
            );
            assert!(x == y, "{what}: {}", first_difference(&x, &y, ""));
        } else if name.ends_with(".safetensors") {
            let ((tx, mx), (ty, my)) = (model_without_wall_time(x), model_without_wall_time(y));
            assert_eq!(
                tx.keys().collect::<Vec<_>>(),
                ty.keys().collect::<Vec<_>>(),
                "{what}"
            );
            for (t, bytes) in &tx {
                assert!(bytes == &ty[t], "{what}: tensor {t}");
            }
            assert!(
                mx == my,
                "{what}: metadata {}",
                first_difference(&mx, &my, "")
            );
        } else if name.ends_with(".html") {
            // The report shows wall times; its figures come from the JSON compared above.
            continue;
        } else {
            assert!(x == y, "{what}");
        }
    }
}

/// The arguments of a job writing into the given folder.
type Command<'a> = dyn Fn(&Path) -> Vec<String> + 'a;

/// Runs `fresh(out)` once uninterrupted into `dir/whole`, then into `dir/killed` killed
/// `kills` times and continued with `resume(out)` each time, then to the end. `progress`
/// counts the units of work a folder holds (frames, scenes, iterations); each kill comes at
/// a random unit in the first third of what the job has left when it starts (the
/// uninterrupted run's total gives the end), plus a random few milliseconds, so that it lands inside the work (mid-write,
/// sometimes) however loaded the machine is. Returns how many kills hit a running job.
fn kill_and_resume(
    dir: &Path,
    job: &str,
    (fresh, resume): (&Command<'_>, &Command<'_>),
    progress: &dyn Fn(&Path) -> usize,
    kills: usize,
    seed: u64,
) -> usize {
    let whole = dir.join("whole");
    let killed = dir.join("killed");
    let t0 = Instant::now();
    let args = fresh(&whole);
    let (ok, text) = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{job}, uninterrupted: {text}");
    let full = t0.elapsed().as_secs_f64();
    let total = progress(&whole);
    assert!(
        total >= 4,
        "{job}: {total} units of work are too few to kill inside"
    );
    // Seeded: the kill moments of a run are reproducible.
    let mut moments = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let mut hits = 0;
    let mut args = fresh(&killed);
    for i in 0..kills {
        let now = progress(&killed);
        if now + 1 >= total {
            break;
        }
        // In the first third of what is left, so that the later kills find work too.
        let left = (total - now - 1) as f64;
        let target = now + 1 + moments.random_range(0.0..left / 3.0 + 1.0).floor() as usize;
        let delay = Duration::from_secs_f64(moments.random_range(0.0..0.03));
        let mut child = rivulet()
            .args(&args)
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap();
        let started = Instant::now();
        while progress(&killed) < target && child.try_wait().unwrap().is_none() {
            assert!(
                started.elapsed().as_secs_f64() < 20.0 * full + 60.0,
                "{job}: no progress"
            );
            std::thread::sleep(Duration::from_millis(2));
        }
        std::thread::sleep(delay);
        if child.try_wait().unwrap().is_none() {
            hits += 1;
        }
        child.kill().unwrap(); // SIGKILL
        child.wait().unwrap();
        assert_complete(&killed, &format!("{job}, after kill {}", i + 1));
        // Killed before it even took its folder's lock, a job left nothing to resume.
        let started = std::fs::read_dir(&killed).is_ok_and(|mut d| d.next().is_some());
        args = if started {
            resume(&killed)
        } else {
            fresh(&killed)
        };
    }
    let (ok, text) = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "{job}, the last resume: {text}");
    assert_complete(&killed, job);
    // The resumed jobs removed what the kills left mid-write.
    let left: Vec<PathBuf> = list(&killed)
        .into_iter()
        .filter(|p| is_temporary(&p.file_name().unwrap().to_string_lossy()))
        .collect();
    assert!(
        left.is_empty(),
        "{job}: temporaries left after the last resume: {left:?}"
    );
    assert_same_outputs(&whole, &killed, job);
    eprintln!(
        "{job}: {full:.1} s and {total} units uninterrupted; {hits} of {kills} kills hit the running job"
    );
    hits
}

/// Files under `dir` (recursively) whose name starts with `prefix` and ends with `suffix`.
fn count_files(dir: &Path, prefix: &str, suffix: &str) -> usize {
    list(dir)
        .iter()
        .filter(|p| {
            let n = p.file_name().unwrap().to_string_lossy();
            n.starts_with(prefix) && n.ends_with(suffix)
        })
        .count()
}

fn strings(v: &[&str]) -> Vec<String> {
    v.iter().map(|s| s.to_string()).collect()
}

#[test]
fn simulate_survives_kill_9() {
    let tmp = tempfile::tempdir().unwrap();
    let scene = tmp.path().join("dam.toml");
    // 1.2 s at 25 fps: 31 frames.
    std::fs::write(
        &scene,
        SMALL_DAM
            .replace("duration = 1.5", "duration = 1.2")
            .replace("fps = 20", "fps = 25"),
    )
    .unwrap();
    let sc = scene.to_str().unwrap().to_string();
    let base = |out: &Path| {
        let mut v = strings(&["simulate", &sc, "--out", s(out)]);
        v.extend(strings(&["--checkpoint-every", "0.2"]));
        v
    };
    let resume = |out: &Path| {
        let mut v = base(out);
        v.push("--resume".into());
        v
    };
    let frames = |d: &Path| count_files(d, "fluid_", ".ply");
    let hits = kill_and_resume(tmp.path(), "simulate", (&base, &resume), &frames, 4, 1);
    assert!(hits >= 3, "only {hits} kills hit the running job");
    // What a kill mid-write leaves, planted where the kills may have missed: a resume
    // removes it, and a --force rerun clears the folder around it.
    let killed = tmp.path().join("killed");
    let plant = || {
        std::fs::create_dir_all(killed.join("sub")).unwrap();
        for f in [".fluid_00003.ply.999999999.tmp", "sub/.x.ply.999999999.tmp"] {
            std::fs::write(killed.join(f), b"half").unwrap();
        }
    };
    let temporaries = || {
        list(&killed)
            .into_iter()
            .filter(|p| is_temporary(&p.file_name().unwrap().to_string_lossy()))
            .count()
    };
    plant();
    let args = resume(&killed);
    let (ok, text) = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "resume over planted temporaries: {text}");
    assert_eq!(temporaries(), 0);
    plant();
    let mut args = base(&killed);
    args.push("--force".into());
    let (ok, text) = run(&args.iter().map(String::as_str).collect::<Vec<_>>());
    assert!(ok, "--force over planted temporaries: {text}");
    assert_eq!(temporaries(), 0);
}

#[test]
fn dataset_survives_kill_9() {
    let tmp = tempfile::tempdir().unwrap();
    // The same command resumes a dataset.
    let cmd = |out: &Path| {
        strings(&[
            "dataset",
            "--out",
            s(out),
            "--train",
            "11",
            "--val",
            "1",
            "--seconds",
            "0.2",
            "--seed",
            "4",
            "--max-particles",
            "1500",
        ])
    };
    let scenes = |d: &Path| count_files(d, "scene_", ".safetensors");
    let hits = kill_and_resume(tmp.path(), "dataset", (&cmd, &cmd), &scenes, 4, 2);
    assert!(hits >= 3, "only {hits} kills hit the running job");
}

#[test]
fn train_survives_kill_9() {
    let tmp = tempfile::tempdir().unwrap();
    let data = tmp.path().join("data");
    let (ok, text) = run(&[
        "dataset",
        "--out",
        s(&data),
        "--train",
        "1",
        "--val",
        "1",
        "--seconds",
        "0.12",
        "--seed",
        "5",
        "--max-particles",
        "2000",
    ]);
    assert!(ok, "{text}");
    let config = tmp.path().join("train.toml");
    std::fs::write(
        &config,
        "iterations = 16\nbatch_size = 1\ncheckpoint_every = 2\nvalidate_every = 8\nvalidation_scenes = 1\nvalidation_frame_stride = 3\n",
    )
    .unwrap();
    let (d, c) = (s(&data).to_string(), s(&config).to_string());
    let fresh = |out: &Path| {
        strings(&[
            "train",
            "--data",
            &d,
            "--out",
            s(&out.join("m.safetensors")),
            "--config",
            &c,
        ])
    };
    let resume = |out: &Path| {
        let mut v = fresh(out);
        v.push("--resume".into());
        v
    };
    // The iterations that the training log beside the checkpoint records.
    let iterations = |d: &Path| {
        std::fs::read(d.join("m.safetensors.ckpt.safetensors.log.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok())
            .and_then(|v| {
                v["runs"]
                    .as_array()?
                    .iter()
                    .filter_map(|r| r["to_iteration"].as_u64())
                    .max()
            })
            .unwrap_or(0) as usize
    };
    let hits = kill_and_resume(tmp.path(), "train", (&fresh, &resume), &iterations, 4, 3);
    assert!(hits >= 3, "only {hits} kills hit the running job");
}

#[test]
fn reconstruct_and_run_survive_kill_9() {
    let tmp = tempfile::tempdir().unwrap();
    // 0.6 s at 50 fps: 31 frames.
    let (_, frames, cam) = rendered(tmp.path(), "0.6", "50", &[]);
    let plate = frames.join("background/background.png");
    let (f, c, b) = (
        s(&frames).to_string(),
        s(&cam).to_string(),
        s(&plate).to_string(),
    );
    let recon = |out: &Path| {
        strings(&[
            "reconstruct",
            "--frames",
            &f,
            "--camera",
            &c,
            "--scene",
            "falling_block",
            "--background",
            &b,
            "--out",
            s(out),
        ])
    };
    let recon_resume = |out: &Path| {
        let mut v = recon(out);
        v.push("--resume".into());
        v
    };
    let dir = tmp.path().join("reconstruct");
    let frames = |d: &Path| count_files(d, "fluid_", ".ply");
    let hits = kill_and_resume(&dir, "reconstruct", (&recon, &recon_resume), &frames, 4, 4);
    assert!(
        hits >= 3,
        "reconstruct: only {hits} kills hit the running job"
    );

    let pipeline = |out: &Path| {
        strings(&[
            "run",
            "--frames",
            &f,
            "--camera",
            &c,
            "--scene",
            "falling_block",
            "--background",
            &b,
            "--predict",
            "20",
            "--finetune-iterations",
            "4",
            "--out",
            s(out),
        ])
    };
    let pipeline_resume = |out: &Path| {
        let mut v = pipeline(out);
        v.push("--resume".into());
        v
    };
    let dir = tmp.path().join("run");
    // Reconstructed, matched and predicted frames, and the fine-tuned model.
    let units =
        |d: &Path| count_files(d, "fluid_", ".ply") + count_files(d, "model", ".safetensors");
    let hits = kill_and_resume(&dir, "run", (&pipeline, &pipeline_resume), &units, 4, 5);
    assert!(hits >= 3, "run: only {hits} kills hit the running job");
}
