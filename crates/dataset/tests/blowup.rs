//! Regression test: random scene 0 of seed 0 (the dataset's `random_0000`) used to stop
//! with "simulation blew up at t = 1.0085 s (step 2124): a particle reached 260.5 m/s".
//! An isolated particle (no fluid neighbours) stopped by the divergence solve at a wall
//! was thrown back out by the next step's warm start, scaled up by a 6.6× jump of the CFL
//! time step. The warm start no longer amplifies a change of time step (see
//! `Dfsph::warm_start`), so no step needs the retake safeguard of `Dfsph::step_limited`.

use rivulet_dataset::random_scene::random_scene;
use rivulet_dataset::simulate_record;

#[test]
fn random_scene_0_of_seed_0_runs_past_the_former_blow_up() {
    // 1.02 s: the first frame after the former blow-up at t = 1.0085 s.
    let scene = random_scene(0, 0, 1.02);
    let record = simulate_record(&scene, |_| {}).expect("runs past t = 1.0085 s");
    assert_eq!(record.frames, 52);
    record.validate().unwrap();
    let stats: serde_json::Value = serde_json::from_str(&record.metadata["solver_stats"]).unwrap();
    // No step needed a retake, and no particle came near the speed limit in any frame
    // (the fastest, 41 m/s, is a jet along the floor–wall edge after the box hits the corner).
    assert_eq!(
        stats["step_retries"].as_u64().unwrap_or(0),
        0,
        "a step was retaken: {stats}"
    );
    let max_speed = (0..record.frames)
        .flat_map(|k| record.frame_velocities(k).iter())
        .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
        .fold(0.0f32, f32::max);
    assert!(max_speed < 0.25 * scene.solver.max_speed, "{max_speed} m/s");
}
