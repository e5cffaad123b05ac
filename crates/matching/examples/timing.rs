//! Ad-hoc timing of the sparse assignment: `cargo run --release --example timing N`.
use rivulet_matching::{optimal_assignment, AssignmentOptions};
use std::time::Instant;

fn main() {
    let n: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(20000);
    let mut s = 1u64;
    let mut next = || {
        s = s
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (s >> 40) as f32 / (1u64 << 24) as f32
    };
    let a: Vec<[f32; 3]> = (0..n).map(|_| [next(), next(), next()]).collect();
    let near: Vec<[f32; 3]> = a
        .iter()
        .rev()
        .map(|p| {
            [
                p[0] + 0.01 * (next() - 0.5),
                p[1] + 0.01 * (next() - 0.5) + 0.05,
                p[2],
            ]
        })
        .collect();
    let far: Vec<[f32; 3]> = (0..n).map(|_| [next(), next(), next()]).collect();
    let k: usize = std::env::args()
        .nth(2)
        .and_then(|s| s.parse().ok())
        .unwrap_or(32);
    let opts = AssignmentOptions {
        k,
        ..Default::default()
    };
    for (name, b) in [("near", &near), ("unrelated", &far)] {
        let t = Instant::now();
        let r = optimal_assignment(&a, b, &opts).unwrap();
        println!(
            "{name} n={n}: {:.3} s cost {:.6e} gap {:.2e} rel {:.2e} {:?}",
            t.elapsed().as_secs_f64(),
            r.cost,
            r.gap_bound,
            r.gap_bound / r.cost,
            r.stats
        );
    }
}
