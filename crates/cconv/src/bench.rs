//! `rivulet bench cconv`: the operator and network timings, on the problem
//! sizes of our Open3D measurements (`bench/open3d/`) (10k points, about 40 neighbours; the
//! full network on 10k fluid plus 10k box particles).

use std::time::Instant;

use glam::Vec3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_geometry::{sample_surface, TriMesh};
use serde::Serialize;

use crate::conv::{ContinuousConv, ConvPairs, MatmulPrecision};
use crate::network::{Architecture, BoundaryParticles, CConvNet};

#[derive(Clone, Debug, Serialize)]
pub struct BenchReport {
    pub layer_96_64_forward_ms: f64,
    pub layer_96_64_forward_backward_ms: f64,
    /// The same with bf16 products ([`MatmulPrecision::Bf16`], as training runs).
    pub layer_96_64_forward_backward_bf16_ms: f64,
    pub layer_4_32_forward_ms: f64,
    pub network_forward_ms: f64,
    pub mean_neighbors: f64,
    /// Building the pairs of the 10k cloud: the fixed-radius search plus the filter taps.
    pub pair_search_ms: f64,
    pub points: usize,
    pub network_fluid_particles: usize,
    pub network_boundary_particles: usize,
    pub repeats: usize,
    pub threads: usize,
}

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn time_ms(repeats: usize, mut f: impl FnMut()) -> f64 {
    f(); // warm-up
    median(
        (0..repeats)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64() * 1e3
            })
            .collect(),
    )
}

/// `n` uniform random points in a cube sized so that a point has about `neighbors`
/// others within `radius` (fewer near the faces).
pub fn random_cloud(n: usize, radius: f32, neighbors: f32, seed: u64) -> Vec<[f32; 3]> {
    let ball = 4.0 / 3.0 * std::f32::consts::PI * radius.powi(3);
    let side = (n as f32 * ball / neighbors).cbrt();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| {
            [
                rng.random_range(0.0..side),
                rng.random_range(0.0..side),
                rng.random_range(0.0..side),
            ]
        })
        .collect()
}

/// A fluid block of `nx·ny·nz` particles at spacing 2r on the floor of a box whose walls
/// are sampled as boundary particles (normals inward).
pub fn box_scene(nx: usize, ny: usize, nz: usize, r: f32) -> (Vec<[f32; 3]>, BoundaryParticles) {
    let s = 2.0 * r;
    let size = Vec3::new(nx as f32 * s + 0.06, 1.3, nz as f32 * s + 0.06);
    let mesh = TriMesh::box_mesh(Vec3::ZERO, size).flipped();
    let samples = sample_surface(&mesh, r, 0);
    let mut fluid = Vec::with_capacity(nx * ny * nz);
    for i in 0..nx {
        for j in 0..ny {
            for k in 0..nz {
                fluid.push([
                    0.03 + (i as f32 + 0.5) * s,
                    0.03 + (j as f32 + 0.5) * s,
                    0.03 + (k as f32 + 0.5) * s,
                ]);
            }
        }
    }
    let boundary = BoundaryParticles::new(
        samples.positions.iter().map(|p| p.to_array()).collect(),
        samples.normals.iter().map(|p| p.to_array()).collect(),
        4.5 * r,
    );
    (fluid, boundary)
}

pub fn run(repeats: usize) -> BenchReport {
    let arch = Architecture::reference();
    let radius = arch.conv_radius;
    let n = 10_000;
    // 45 requested gives about 40 measured: points near the cube's faces have fewer.
    let pts = random_cloud(n, radius, 45.0, 1);
    let pairs = ConvPairs::search(&pts, &pts, radius, true);
    let mean_neighbors = pairs.len() as f64 / n as f64;
    let pair_search_ms = time_ms(repeats, || {
        std::hint::black_box(ConvPairs::search(&pts, &pts, radius, true));
    });
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let mut rand_vec =
        |len: usize| -> Vec<f32> { (0..len).map(|_| rng.random_range(-1.0..1.0f32)).collect() };

    let big = ContinuousConv::new(96, 64);
    let filter = rand_vec(big.filter_len());
    let bias = rand_vec(64);
    let feats = rand_vec(n * 96);
    let grad_out = rand_vec(n * 64);
    let fwd = time_ms(repeats, || {
        std::hint::black_box(big.forward(&pairs, &filter, &bias, &feats));
    });
    let mut gf = vec![0.0f32; big.filter_len()];
    let mut gb = vec![0.0f32; 64];
    let fwd_bwd = time_ms(repeats, || {
        std::hint::black_box(big.forward(&pairs, &filter, &bias, &feats));
        std::hint::black_box(big.backward(
            &pairs, &filter, &feats, &grad_out, &mut gf, &mut gb, true, false,
        ));
    });
    let big_bf16 = big.with_precision(MatmulPrecision::Bf16);
    let fwd_bwd_bf16 = time_ms(repeats, || {
        std::hint::black_box(big_bf16.forward(&pairs, &filter, &bias, &feats));
        std::hint::black_box(big_bf16.backward(
            &pairs, &filter, &feats, &grad_out, &mut gf, &mut gb, true, false,
        ));
    });
    let small = ContinuousConv::new(4, 32);
    let filter4 = rand_vec(small.filter_len());
    let bias4 = rand_vec(32);
    let feats4 = rand_vec(n * 4);
    let fwd4 = time_ms(repeats, || {
        std::hint::black_box(small.forward(&pairs, &filter4, &bias4, &feats4));
    });

    let r = arch.particle_radius;
    let net = CConvNet::new(arch, 0).expect("valid architecture");
    let (fluid, boundary) = box_scene(25, 16, 25, r);
    let v = vec![[0.0f32; 3]; fluid.len()];
    let network = time_ms(repeats, || {
        std::hint::black_box(net.step(&fluid, &v, None, &boundary, false));
    });
    BenchReport {
        layer_96_64_forward_ms: fwd,
        layer_96_64_forward_backward_ms: fwd_bwd,
        layer_96_64_forward_backward_bf16_ms: fwd_bwd_bf16,
        layer_4_32_forward_ms: fwd4,
        network_forward_ms: network,
        mean_neighbors,
        pair_search_ms,
        points: n,
        network_fluid_particles: fluid.len(),
        network_boundary_particles: boundary.positions.len(),
        repeats,
        threads: rayon::current_num_threads(),
    }
}

impl BenchReport {
    /// The figures as the Markdown table `rivulet bench cconv` prints.
    pub fn markdown(&self) -> String {
        let r = self;
        format!(
            "| measurement | ms (median of {}) |\n\
             |---|---|\n\
             | 96→64 layer forward, {} points, {:.1} neighbours | {:.1} |\n\
             | 96→64 layer forward + backward (filter and feature gradients) | {:.1} |\n\
             | the same with bf16 products (training's default) | {:.1} |\n\
             | 4→32 layer forward | {:.1} |\n\
             | neighbour search and filter taps of the 10k cloud | {:.1} |\n\
             | network forward, {} fluid + {} box particles, with neighbour search | {:.1} |\n\
             ({} threads)\n",
            r.repeats,
            r.points,
            r.mean_neighbors,
            r.layer_96_64_forward_ms,
            r.layer_96_64_forward_backward_ms,
            r.layer_96_64_forward_backward_bf16_ms,
            r.layer_4_32_forward_ms,
            r.pair_search_ms,
            r.network_fluid_particles,
            r.network_boundary_particles,
            r.network_forward_ms,
            r.threads
        )
    }
}

/// [`scale`]'s points as a Markdown table: time per step and per particle, peak memory.
pub fn scale_markdown(points: &[ScalePoint]) -> String {
    let mut s = String::from(
        "| fluid particles | boundary particles | ms per step | µs per particle | peak RSS (MiB) |\n|---|---|---|---|---|\n",
    );
    for p in points {
        s.push_str(&format!(
            "| {} | {} | {:.1} | {:.1} | {} |\n",
            p.fluid_particles,
            p.boundary_particles,
            p.step_ms,
            1e3 * p.step_ms / p.fluid_particles as f64,
            p.peak_rss_mib.map_or("–".into(), |m| format!("{m:.0}"))
        ));
    }
    s
}

/// One point of the scale series: a network step on a fluid block in a box.
#[derive(Clone, Debug, Serialize)]
pub struct ScalePoint {
    pub fluid_particles: usize,
    pub boundary_particles: usize,
    pub step_ms: f64,
    /// Peak resident memory of the process so far (VmHWM), MiB; the series runs in
    /// increasing size, so this is the peak at this size.
    pub peak_rss_mib: Option<f64>,
}

fn peak_rss_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

/// Network step time (forward, with the neighbour search) from about 2k to 50k fluid
/// particles.
pub fn scale(repeats: usize) -> Vec<ScalePoint> {
    let net = CConvNet::new(Architecture::default(), 0).expect("valid architecture");
    let r = net.architecture.particle_radius;
    // nx·ny·nz blocks: 2k, 5k, 10k, 20k, 50k.
    [
        (16, 8, 16),
        (20, 12, 21),
        (25, 16, 25),
        (32, 20, 32),
        (45, 25, 45),
    ]
    .iter()
    .map(|&(nx, ny, nz)| {
        let (fluid, boundary) = box_scene(nx, ny, nz, r);
        let v = vec![[0.0f32; 3]; fluid.len()];
        let nu = vec![0.01f32; fluid.len()];
        let step_ms = time_ms(repeats, || {
            std::hint::black_box(net.step(&fluid, &v, Some(&nu), &boundary, false));
        });
        ScalePoint {
            fluid_particles: fluid.len(),
            boundary_particles: boundary.positions.len(),
            step_ms,
            peak_rss_mib: peak_rss_mib(),
        }
    })
    .collect()
}
