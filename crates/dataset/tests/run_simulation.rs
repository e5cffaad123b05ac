//! `run_simulation`, the `rivulet simulate` job: overrides checked before anything is
//! written, frames and a checkpoint written, a second run into the same folder refused.

use rivulet_dataset::{run_simulation, SimulationEvent, SimulationJob};
use rivulet_particles::FrameFormat;
use rivulet_scene::Scene;

fn job(out: &std::path::Path) -> SimulationJob<'_> {
    SimulationJob {
        scene: Scene::builtin("falling_block").unwrap().unwrap(),
        out,
        seconds: Some(0.04),
        fps: Some(50.0),
        format: FrameFormat::Ply,
        force: false,
        resume: false,
        max_particles: None,
        checkpoint_every_s: 60.0,
    }
}

#[test]
fn overrides_are_checked_before_the_folder_is_taken_and_a_run_writes_its_frames() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sim");
    for (seconds, fps, every, flag) in [
        (Some(-1.0), Some(50.0), 60.0, "--seconds"),
        (Some(0.04), Some(0.0), 60.0, "--fps"),
        (Some(0.04), Some(50.0), f64::NAN, "--checkpoint-every"),
    ] {
        let e = run_simulation(
            SimulationJob {
                seconds,
                fps,
                checkpoint_every_s: every,
                ..job(&out)
            },
            |_| {},
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains(flag) && e.contains("sim"), "{e}");
        assert!(!out.exists(), "nothing is written for a bad override");
    }

    let mut started = 0;
    let summary = run_simulation(job(&out), |e| {
        if let SimulationEvent::Started { duration, .. } = e {
            assert_eq!(duration, 0.04);
            started += 1;
        }
    })
    .unwrap();
    assert_eq!(started, 1);
    assert_eq!(summary.frames, 3);
    for f in [
        "fluid_00000.ply",
        "fluid_00002.ply",
        "checkpoint.json",
        "summary.json",
    ] {
        assert!(out.join(f).exists(), "{f}");
    }
    // An earlier output is never replaced without `force`.
    let e = run_simulation(job(&out), |_| {}).unwrap_err().to_string();
    assert!(e.contains("sim"), "{e}");
}
