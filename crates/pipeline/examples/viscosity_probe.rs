//! Probe: per-frame 1 − IoU of a reference-solver run from one state against masks.
//! cargo run --release -p rivulet-pipeline --example viscosity_probe -- SCENE CAMERA MASKDIR STATE.ply START NU FRAMES
use std::path::Path;
use glam::Vec3;
use rivulet_pipeline::viscosity::{FrameScore, MaskMismatch};
fn main() {
    let a: Vec<String> = std::env::args().collect();
    let scene = rivulet_scene::Scene::load(Path::new(&a[1])).unwrap();
    let camera = rivulet_vision::Camera::load(Path::new(&a[2])).unwrap();
    let masks: Vec<_> = rivulet_vision::images::list_frames(Path::new(&a[3])).unwrap().iter().map(|f| rivulet_vision::images::read_mask(f).unwrap()).collect();
    let set = rivulet_particles::formats::ply::read(Path::new(&a[4])).unwrap();
    let start: usize = a[5].parse().unwrap();
    let nu: f32 = a[6].parse().unwrap();
    let frames: usize = a[7].parse().unwrap();
    let bd = rivulet_vision::render::Backdrop::of_scene(camera.view(), &scene).unwrap();
    let score = MaskMismatch::new(bd, 1.5 * scene.solver.particle_radius, &masks).unwrap();
    let b = scene.build_boundary().unwrap();
    let n = set.positions.len();
    let x0: Vec<Vec3> = set.positions.iter().map(|p| Vec3::from(*p)).collect();
    let relax = std::env::var("RELAX").is_ok();
    let x0 = if relax {
        let mut cfg = rivulet_energy::SolverConfig::default();
        cfg.particle_radius = scene.solver.particle_radius;
        cfg.kernel_radius = 4.0 * cfg.particle_radius;
        cfg.max_iterations = 100;
        let bn: Vec<Vec3> = b.boundary.normals.iter().map(|p| Vec3::from(*p)).collect();
        let bp: Vec<Vec3> = b.boundary.positions.iter().map(|p| Vec3::from(*p)).collect();
        let es = rivulet_energy::Solver::new(cfg, &bp, &bn).unwrap();
        let before = es.density_ratios(&x0, &vec![Vec3::ZERO; n]).unwrap();
        let sol = es.solve_dynamics(&x0, &vec![Vec3::ZERO; n], None).unwrap();
        let after = es.density_ratios(&x0, &sol.y).unwrap();
        let m = |v: &[f32]| v.iter().map(|r| (r - 1.0).max(0.0) as f64).sum::<f64>() / v.len() as f64;
        let disp = sol.y.iter().map(|y| y.length() as f64).sum::<f64>() / n as f64;
        eprintln!("relax: density excess {:.3} -> {:.3}, {} iterations, mean displacement {disp:.4} m", m(&before), m(&after), sol.iterations);
        x0.iter().zip(&sol.y).map(|(a, b)| *a + *b).collect()
    } else { x0 };
    let fluid = rivulet_sph::FluidInit {
        positions: x0,
        velocities: set.velocities.as_ref().unwrap().iter().map(|p| Vec3::from(*p)).collect(),
        rest_density: vec![1000.0; n],
        viscosity: vec![nu; n],
    };
    let mut s = scene.solver.clone();
    s.viscosity_method = rivulet_sph::ViscosityMethod::Implicit;
    let mut solver = rivulet_sph::Dfsph::new(s, fluid, &b.boundary.positions).unwrap();
    let mut line = String::new();
    let mut sum = 0.0;
    rivulet_sph::run_frames(&mut solver, frames as f64 * 0.02, 50.0, |k, d: &rivulet_sph::Dfsph, _: &rivulet_sph::RunStats| {
        let e = score.score(start + k, &d.positions());
        if k > 0 { sum += e; }
        line.push_str(&format!(" {e:.2}"));
        Ok::<(), std::convert::Infallible>(())
    }, |_| {}).unwrap();
    println!("start {start} nu {nu}: mean {:.3} |{line}", sum / frames as f64);
}
