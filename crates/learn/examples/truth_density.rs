//! The compression of a dataset's ground truth by the evaluation's density (the reference
//! solver's estimator, which the cubic-spline constraint also uses): per validation scene,
//! the mean of max(ρ/ρ0 − 1, 0), the share of particles above 0.5 %, and the constraint
//! energy c = Σ max(ρ/ρ0 − 1, 0)² per frame against the solver's c_threshold. Every 10th
//! frame is measured.
//!
//! `cargo run --release -p rivulet-learn --example truth_density -- DATASET`

use rivulet_cconv::data::{load_split, Split};
use rivulet_cconv::eval::DensityProbe;

fn main() {
    let Some(dir) = std::env::args().nth(1) else {
        eprintln!("usage: truth_density DATASET");
        std::process::exit(2);
    };
    let scenes = match load_split(std::path::Path::new(&dir), Split::Validation) {
        Ok(s) => s,
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    };
    println!("| scene | particles | mean compression (%) | above 0.5 % (%) | c per frame, mean | c per frame, max |");
    println!("|---|---|---|---|---|---|");
    for r in &scenes.records {
        let probe = DensityProbe::new(&r.boundary_positions, r.particle_radius);
        let (mut c_sum, mut c_max, mut mean, mut over, mut n, mut frames) =
            (0.0f64, 0.0f64, 0.0f64, 0usize, 0usize, 0usize);
        for k in (1..r.frames).step_by(10) {
            let d = probe.ratios(r.frame_positions(k));
            let excess: Vec<f64> = d.iter().map(|&v| (v - 1.0).max(0.0) as f64).collect();
            let c: f64 = excess.iter().map(|e| e * e).sum();
            c_sum += c;
            c_max = c_max.max(c);
            mean += excess.iter().sum::<f64>();
            over += excess.iter().filter(|&&e| e > 0.005).count();
            n += d.len();
            frames += 1;
        }
        println!(
            "| {} | {} | {:.4} | {:.2} | {:.2e} | {:.2e} |",
            r.name,
            r.frame_positions(0).len(),
            100.0 * mean / n.max(1) as f64,
            100.0 * over as f64 / n.max(1) as f64,
            c_sum / frames.max(1) as f64,
            c_max
        );
    }
}
