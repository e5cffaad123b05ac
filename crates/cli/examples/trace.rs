use rivulet_scene::Scene;
use rivulet_sph::Dfsph;
fn main() {
    let path = std::env::args().nth(1).unwrap();
    let scene = Scene::load(std::path::Path::new(&path)).unwrap();
    let mut built = scene.build().unwrap();
    if std::env::var("REGULAR").is_ok() {
        // Regular grid on the box faces, same density 1.9/(πr²).
        let (min, max) = built.bounds;
        let r = scene.solver.particle_radius;
        let s = r * (std::f32::consts::PI / 1.9).sqrt();
        let mut b = Vec::new();
        let n = ((max - min) / s).ceil();
        let (nx, ny, nz) = (n.x as i32, n.y as i32, n.z as i32);
        let d = (max - min) / glam::Vec3::new(nx as f32, ny as f32, nz as f32);
        let p = |i: i32, j: i32, k: i32| {
            min + glam::Vec3::new(i as f32 * d.x, j as f32 * d.y, k as f32 * d.z)
        };
        for i in 0..=nx {
            for k in 0..=nz {
                b.push(p(i, 0, k));
                b.push(p(i, ny, k));
            }
        }
        for j in 1..ny {
            for i in 0..=nx {
                b.push(p(i, j, 0));
                b.push(p(i, j, nz));
            }
            for k in 1..nz {
                b.push(p(0, j, k));
                b.push(p(nx, j, k));
            }
        }
        println!(
            "regular boundary {} (blue noise {})",
            b.len(),
            built.boundary.positions.len()
        );
        built.boundary.positions = b;
    }
    let mut s = Dfsph::new(
        scene.solver.clone(),
        built.fluid_init(),
        &built.boundary.positions,
    )
    .unwrap();
    let mut k = 0;
    while s.time() < scene.duration {
        match s.step() {
            Ok(st) => {
                k += 1;
                if k % 200 == 0 {
                    let _ = 0;
                    println!(
                        "t {:.4} dt {:.5} vmax {:.2} p {} d {} err {:.5}% max {:.3}%",
                        s.time(),
                        st.dt,
                        st.max_speed,
                        st.pressure_iterations,
                        st.divergence_iterations,
                        st.density_error_avg * 100.0,
                        st.density_error_max * 100.0
                    );
                }
            }
            Err(e) => {
                println!("{e}");
                break;
            }
        }
    }
}
