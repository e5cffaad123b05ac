//! Regression test: random scene 0 of seed 0 (the dataset's `random_0000`) used to stop
//! with "simulation blew up at t = 1.0085 s (step 2124): a particle reached 260.5 m/s".
//! An isolated particle (no fluid neighbours) stopped by the divergence solve at a wall
//! was thrown back out by the next step's warm start, scaled up by a 6.6× jump of the CFL
//! time step. The warm start no longer amplifies a change of time step (see
//! `Dfsph::warm_start`), so no step needs the retake safeguard of `Dfsph::step_limited`.
//!
//! The scene is kept as the generator of that time wrote it (the generator has changed
//! since), so that the test keeps exercising the same steps.

use rivulet_dataset::simulate_record;
use rivulet_scene::Scene;

/// `random_scene(0, 0, 1.02)` of the generator before obstacles (`rivulet-random-scene/1`).
const SCENE_0_OF_SEED_0: &str = r#"name = "random_0000"
duration = 1.02
fps = 50.0
seed = 0
obstacle = []
boundary = []

[solver]
particle_radius = 0.025
rest_density = 1000.0
gravity = [0.0, -9.81, 0.0]
max_error_pct = 0.01
max_error_v_pct = 0.1
max_iterations = 100
max_iterations_v = 100
divergence_solver = true
cfl_factor = 0.5
max_time_step = 0.005
min_time_step = 0.00001
viscosity_method = "implicit"
viscosity_tolerance = 0.01
viscosity_max_iterations = 100
max_speed = 200.0
particle_volume_factor = 1.0
surface_tension = 0.2

[container]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [2.154697, 1.9963528, 2.2298698]

[[fluid]]
shape = "box"
size = [0.53265405, 0.8373432, 0.70408356]
position = [1.3342543, 1.3536685, 1.1092043]
rotation = [197.83124, 149.31831, 298.4344]
scale = 1.0
velocity = [1.2151265, 0.4011706, -1.3828349]
density = 1198.8824
viscosity = 0.010239891
"#;

#[test]
fn random_scene_0_of_seed_0_runs_past_the_former_blow_up() {
    // 1.02 s: the first frame after the former blow-up at t = 1.0085 s.
    let scene = Scene::from_toml(SCENE_0_OF_SEED_0, std::path::Path::new("random_0000")).unwrap();
    let record = simulate_record(&scene, |_| {}).expect("runs past t = 1.0085 s");
    assert_eq!(record.frames, 52);
    record.validate().unwrap();
    let stats: serde_json::Value = serde_json::from_str(&record.metadata["solver_stats"]).unwrap();
    // No step needed a retake, and no particle came near the speed limit in any frame
    // (the fastest, 41 m/s, is a jet along the floor–wall edge after the box hits the corner).
    // `step_retries` is left out of the totals when it is zero, so check the totals are there.
    assert!(stats["steps"].as_u64().is_some_and(|s| s > 0), "{stats}");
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
