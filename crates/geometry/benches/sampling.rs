//! Timing of the samplers at the project's sizes (`cargo bench -p rivulet-geometry`): the
//! dam-break tank's boundary particles, a ~1e6-candidate mesh fill and the fluid block.
//! Prints the median of several runs of each case (single runs on shared machines are noisy).

use std::time::Instant;

use glam::{Affine3A, Vec3};
use rivulet_geometry::{
    sample_mesh_volume, sample_primitive_volume, sample_surface, Primitive, TriMesh,
};

fn median_ms(runs: usize, mut f: impl FnMut() -> usize) -> (f64, usize) {
    let mut times = Vec::with_capacity(runs);
    let mut n = 0;
    for _ in 0..runs {
        let t = Instant::now();
        n = std::hint::black_box(f());
        times.push(t.elapsed().as_secs_f64() * 1e3);
    }
    times.sort_by(f64::total_cmp);
    (times[runs / 2], n)
}

fn main() {
    let threads = rayon::current_num_threads();
    println!("rayon threads: {threads}");

    let tank = TriMesh::box_mesh(Vec3::ZERO, Vec3::new(4.0, 3.0, 1.5)).flipped();
    let (ms, n) = median_ms(7, || sample_surface(&tank, 0.025, 0).positions.len());
    println!("sample_surface, 4x3x1.5 m tank, r 0.025: {n} samples, median {ms:.1} ms");

    let sphere = TriMesh::icosphere(0.4, 4);
    let (ms, n) = median_ms(7, || sample_surface(&sphere, 0.01, 0).positions.len());
    println!("sample_surface, icosphere 5120 triangles, r 0.01: {n} samples, median {ms:.1} ms");

    let ico = TriMesh::icosphere(1.0, 6);
    let (ms, n) = median_ms(7, || sample_mesh_volume(&ico, 0.02).map_or(0, |p| p.len()));
    println!(
        "sample_mesh_volume, icosphere {} triangles, 100^3 candidates: {n} points, median {ms:.1} ms",
        ico.triangles.len()
    );

    let block = Primitive::Box {
        size: [1.6, 1.2, 1.2],
    };
    let (ms, n) = median_ms(7, || {
        sample_primitive_volume(&block, &Affine3A::IDENTITY, 0.05).len()
    });
    println!("sample_primitive_volume, 1.6x1.2x1.2 box at 0.05: {n} points, median {ms:.2} ms");

    let ball = Primitive::Sphere { radius: 1.0 };
    let (ms, n) = median_ms(7, || {
        sample_primitive_volume(&ball, &Affine3A::IDENTITY, 0.02).len()
    });
    println!("sample_primitive_volume, unit sphere at 0.02 (1e6 candidates): {n} points, median {ms:.1} ms");

    let (ms, _) = median_ms(7, || ico.check_closed("icosphere").map_or(0, |_| 1));
    println!(
        "check_closed, {} triangles: median {ms:.1} ms",
        ico.triangles.len()
    );
}
