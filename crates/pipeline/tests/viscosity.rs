//! The solver viscosity fit recovers known viscosities from reference-solver sequences,
//! scored against their rendered masks.

use std::path::Path;

use glam::Vec3;
use rivulet_dataset::SceneRecord;
use rivulet_pipeline::viscosity::{fit_viscosity_solver, MaskMismatch, SolverFitParams};
use rivulet_pipeline::ViscosityFitMethod;
use rivulet_scene::Scene;
use rivulet_vision::render::Backdrop;
use rivulet_vision::Camera;

const CAMERA: &str = r#"
position = [0.8, 1.0, 3.2]
look_at = [0.8, 0.3, 0.4]
up = [0.0, 1.0, 0.0]
fov_y_deg = 40.0
width = 160
height = 120
"#;

/// The truth's masks as the video would show them.
fn masks(scene: &Scene, record: &SceneRecord) -> MaskMismatch {
    let camera = Camera::from_toml(CAMERA, Path::new("camera.toml")).unwrap();
    let bd = Backdrop::of_scene(camera.view(), scene).unwrap();
    let r = 1.5 * scene.solver.particle_radius;
    let n = record.particles;
    let images: Vec<image::GrayImage> = (0..record.frames)
        .map(|k| {
            let frame = &record.positions[k * n..(k + 1) * n];
            bd.render(frame, r).mask
        })
        .collect();
    MaskMismatch::new(bd, r, &images).unwrap()
}

/// A block of liquid thrown sideways onto the floor of a small box, so that it spreads:
/// how far depends on the viscosity.
fn scene(nu: f64) -> Scene {
    let text = format!(
        r#"
name = "thrown_block"
duration = 0.4
fps = 50
[solver]
particle_radius = 0.04
[container]
shape = "box"
min = [0.0, 0.0, 0.0]
max = [1.6, 1.0, 0.8]
[[fluid]]
shape = "box"
size = [0.4, 0.4, 0.4]
position = [0.4, 0.45, 0.4]
velocity = [1.5, -1.0, 0.0]
viscosity = {nu}
"#
    );
    Scene::from_toml(&text, Path::new("thrown_block.toml")).unwrap()
}

#[test]
fn solver_fit_recovers_the_viscosity_within_a_factor_of_two() {
    // 0.2 lies between grid values: the parabola, not the grid, has to find it.
    for truth in [0.03, 0.2, 1.0] {
        let s = scene(truth);
        let record = rivulet_dataset::simulate_record(&s, |_| {}).unwrap();
        let mut params = SolverFitParams::new(s.solver.clone());
        params.windows = 2;
        params.horizon = 10;
        let score = masks(&s, &record);
        let fit = fit_viscosity_solver(&record, &score, &params, &mut |_| {}).unwrap();
        let e = fit.viscosity_estimate;
        assert_eq!(fit.method, ViscosityFitMethod::Solver);
        assert!(
            e > truth / 2.0 && e < truth * 2.0,
            "truth {truth}: estimate {e}, curve {:?}",
            fit.curve
        );
        // The interval holds the truth, and spans at least the validated factor either side.
        let [lo, hi] = fit.viscosity_interval;
        assert!(lo <= truth && truth <= hi, "{lo} {truth} {hi}");
        let f = rivulet_pipeline::viscosity::SOLVER_FIT_FACTOR;
        assert!(e / lo >= f * 0.999 && hi / e >= f * 0.999, "{lo} {e} {hi}");
        // 9 grid values and 2 refinements, sorted, all finite.
        assert_eq!(fit.curve.len(), 11);
        assert!(fit.curve.windows(2).all(|w| w[0].0 < w[1].0));
        assert!(fit.curve.iter().all(|c| c.1.is_finite() && c.1 >= 0.0));
        // Two windows, each leaving at least min_horizon of the 21 frames to compare.
        assert_eq!(fit.windows.len(), 2);
        assert!(fit.windows[0] < fit.windows[1] && fit.windows[1] <= 20 - params.min_horizon);
        assert!(fit.start_mismatch.iter().all(|m| (0.0..0.2).contains(m)));
        eprintln!("truth {truth}: estimate {e:.4} [{lo:.4}, {hi:.4}]");
    }
}

#[test]
fn solver_fit_refuses_a_single_frame() {
    let s = scene(0.1);
    let mut record = rivulet_dataset::simulate_record(&s, |_| {}).unwrap();
    let n = record.particles;
    record.frames = 1;
    record.positions.truncate(n);
    record.velocities.truncate(n);
    let score = masks(&s, &record);
    let params = SolverFitParams::new(s.solver.clone());
    let err = fit_viscosity_solver(&record, &score, &params, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("at least 2"), "{err}");
    // No frame left to compare with: refused, not a NaN score.
    let mut none = params.clone();
    none.min_horizon = 0;
    let full = rivulet_dataset::simulate_record(&s, |_| {}).unwrap();
    let all = masks(&s, &full);
    let err = fit_viscosity_solver(&full, &all, &none, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("min_horizon"), "{err}");
    // Fewer masks than frames: refused, not a panic.
    let err = fit_viscosity_solver(&full, &score, &params, &mut |_| {}).unwrap_err();
    assert!(err.to_string().contains("frames to compare with"), "{err}");
}

#[test]
fn mask_mismatch_is_zero_on_the_truth_and_refuses_other_sizes() {
    let s = scene(0.1);
    let record = rivulet_dataset::simulate_record(&s, |_| {}).unwrap();
    let score = masks(&s, &record);
    let n = record.particles;
    let frame: Vec<Vec3> = record.positions[5 * n..6 * n]
        .iter()
        .map(|p| Vec3::from(*p))
        .collect();
    use rivulet_pipeline::viscosity::FrameScore;
    assert_eq!(score.score(5, &frame), 0.0);
    let shifted: Vec<Vec3> = frame
        .iter()
        .map(|p| *p + Vec3::new(0.2, 0.0, 0.0))
        .collect();
    assert!(score.score(5, &shifted) > 0.1);
    let camera = Camera::from_toml(CAMERA, Path::new("camera.toml")).unwrap();
    let bd = Backdrop::of_scene(camera.view(), &s).unwrap();
    let err = MaskMismatch::new(bd, 0.06, &[image::GrayImage::new(10, 10)])
        .err()
        .unwrap();
    assert!(err.to_string().contains("10×10"), "{err}");
}
