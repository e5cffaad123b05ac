use proptest::prelude::*;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::*;

fn uniform(n: usize, seed: u64) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n)
        .map(|_| [rng.random(), rng.random(), rng.random()])
        .collect()
}

/// A cubic lattice of about `n` points at spacing 0.05 (the particle spacing 2r).
fn lattice(n: usize) -> Vec<[f32; 3]> {
    let side = (n as f64).cbrt().ceil() as usize;
    let mut p = Vec::with_capacity(n);
    'outer: for x in 0..side {
        for y in 0..side {
            for z in 0..side {
                if p.len() == n {
                    break 'outer;
                }
                p.push([x as f32 * 0.05, y as f32 * 0.05, z as f32 * 0.05]);
            }
        }
    }
    p
}

/// Applies `f` to every point, adds Gaussian-ish jitter of size `sigma` and shuffles.
fn transformed(
    p: &[[f32; 3]],
    sigma: f32,
    seed: u64,
    f: impl Fn([f32; 3]) -> [f32; 3],
) -> Vec<[f32; 3]> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out: Vec<[f32; 3]> = p
        .iter()
        .map(|&q| {
            let r = f(q);
            let mut j = || (rng.random::<f32>() + rng.random::<f32>() - 1.0) * sigma;
            [r[0] + j(), r[1] + j(), r[2] + j()]
        })
        .collect();
    for i in (1..out.len()).rev() {
        let k = rng.random_range(0..=i);
        out.swap(i, k);
    }
    out
}

fn is_permutation(t: &[usize]) -> bool {
    let mut seen = vec![false; t.len()];
    t.iter()
        .all(|&j| j < t.len() && !std::mem::replace(&mut seen[j], true))
}

/// Checks the sparse solve against the dense one: equal cost within 1e-9 relative, a
/// certificate that meets the tolerance and a lower bound that holds.
fn check_against_dense(a: &[[f32; 3]], b: &[[f32; 3]], what: &str) {
    let sparse = optimal_assignment(a, b, &AssignmentOptions::default()).unwrap();
    let dense = dense_assignment(a, b).unwrap();
    assert!(is_permutation(&sparse.target_of), "{what}");
    // Identical clouds have optimum 0: there the bound is held to 1e-9 of n·spacing².
    let scale = dense.cost.max(a.len() as f64 * 0.05 * 0.05);
    let rel = (sparse.cost - dense.cost).abs() / scale;
    assert!(
        rel <= 1e-9,
        "{what}: sparse {} dense {} rel {rel:e}",
        sparse.cost,
        dense.cost
    );
    assert!(
        sparse.gap_bound <= 1e-9 * scale,
        "{what}: gap {:e} of {}",
        sparse.gap_bound,
        dense.cost
    );
    assert!(
        sparse.lower_bound <= dense.cost * (1.0 + 1e-12),
        "{what}: lower bound {} above the optimum {}",
        sparse.lower_bound,
        dense.cost
    );
}

#[test]
fn random_clouds_match_the_dense_solver() {
    for (n, seed) in [(100, 1), (400, 2), (1000, 3)] {
        check_against_dense(
            &uniform(n, seed),
            &uniform(n, seed + 100),
            &format!("uniform {n}"),
        );
    }
}

#[test]
fn structured_clouds_match_the_dense_solver() {
    let base = lattice(600);
    let (s, c) = (0.5f32.sin(), 0.5f32.cos());
    let cases: Vec<(&str, Vec<[f32; 3]>)> = vec![
        (
            "shifted",
            transformed(&base, 0.005, 1, |p| [p[0] + 0.13, p[1] - 0.07, p[2]]),
        ),
        (
            "rotated",
            transformed(&base, 0.005, 2, |p| {
                [c * p[0] - s * p[1], s * p[0] + c * p[1], p[2]]
            }),
        ),
        (
            "deformed",
            transformed(&base, 0.002, 3, |p| {
                [
                    p[0] + 0.1 * (4.0 * p[1]).sin(),
                    p[1] * 0.8,
                    p[2] + 0.05 * p[0] * p[0],
                ]
            }),
        ),
        ("identical, shuffled", transformed(&base, 0.0, 4, |p| p)),
    ];
    for (what, b) in cases {
        check_against_dense(&base, &b, what);
    }
}

#[test]
fn two_thousand_points_match_the_dense_solver() {
    // Unrelated clouds: structured ones of this size take the dense reference several
    // seconds (near-ties); `bench/match_scipy.py` checks those against scipy.
    check_against_dense(&uniform(2000, 10), &uniform(2000, 11), "unrelated 2000");
}

#[test]
fn identical_clouds_give_the_inverse_permutation_at_zero_cost() {
    let a = uniform(300, 7);
    let b = transformed(&a, 0.0, 8, |p| p);
    let r = optimal_assignment(&a, &b, &AssignmentOptions::default()).unwrap();
    assert_eq!(r.cost, 0.0);
    for (i, &j) in r.target_of.iter().enumerate() {
        assert_eq!(a[i], b[j]);
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let (a, b) = (uniform(3000, 21), uniform(3000, 22));
    let solve = |threads| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| optimal_assignment(&a, &b, &AssignmentOptions::default()).unwrap())
    };
    let (one, two) = (solve(1), solve(2));
    assert_eq!(one.target_of, two.target_of);
    assert_eq!(one.cost.to_bits(), two.cost.to_bits());
    assert_eq!(one.gap_bound.to_bits(), two.gap_bound.to_bits());
}

#[test]
fn degenerate_clouds() {
    // All points on one spot, and a cloud with every point doubled.
    let same = vec![[0.5f32, 0.5, 0.5]; 200];
    let r = optimal_assignment(&same, &same, &AssignmentOptions::default()).unwrap();
    assert!(is_permutation(&r.target_of) && r.cost == 0.0);
    let mut doubled = uniform(150, 3);
    doubled.extend(doubled.clone());
    let b = transformed(&doubled, 0.01, 4, |p| [p[0], p[1] + 0.02, p[2]]);
    check_against_dense(&doubled, &b, "doubled points");
}

#[test]
fn bad_input_is_an_error_naming_the_problem() {
    let a = uniform(10, 1);
    let opts = AssignmentOptions::default();
    let e = optimal_assignment(&a, &a[..9], &opts).unwrap_err();
    assert!(
        e.to_string().contains("differ in size (10 points to 9)"),
        "{e}"
    );
    let e = optimal_assignment(&[], &[], &opts).unwrap_err();
    assert!(e.to_string().contains("from cloud is empty"), "{e}");
    let mut b = a.clone();
    b[3][1] = f32::NAN;
    let e = optimal_assignment(&a, &b, &opts).unwrap_err();
    assert!(e.to_string().contains("point 3 of the to cloud"), "{e}");
    assert!(matches!(
        dense_assignment(&b, &a),
        Err(MatchError::NotFinite {
            which: "from",
            index: 3,
            ..
        })
    ));
    let bad = AssignmentOptions {
        k: 0,
        ..Default::default()
    };
    assert!(optimal_assignment(&a, &a, &bad)
        .unwrap_err()
        .to_string()
        .contains("k must be"));
}

#[test]
fn one_point_and_sparse_k() {
    let r = optimal_assignment(
        &[[0.0, 1.0, 2.0]],
        &[[1.0, 1.0, 2.0]],
        &AssignmentOptions::default(),
    )
    .unwrap();
    assert_eq!((r.target_of, r.cost, r.gap_bound), (vec![0], 1.0, 0.0));
    // k = 1 leans on the pairing edges and on the certificate's added edges.
    let (a, b) = (uniform(300, 11), uniform(300, 12));
    let r = optimal_assignment(
        &a,
        &b,
        &AssignmentOptions {
            k: 1,
            ..Default::default()
        },
    )
    .unwrap();
    let d = dense_assignment(&a, &b).unwrap();
    assert!(
        (r.cost - d.cost).abs() <= 1e-9 * d.cost,
        "{} vs {}",
        r.cost,
        d.cost
    );
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]
    #[test]
    fn small_clouds_are_optimal(
        pts in prop::collection::vec(prop::array::uniform3(-2.0f32..2.0), 2..40),
        seed in 0u64..1000,
        k in 1usize..6,
    ) {
        let n = pts.len();
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let b: Vec<[f32; 3]> = (0..n).map(|_| [rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0), rng.random_range(-2.0..2.0)]).collect();
        let r = optimal_assignment(&pts, &b, &AssignmentOptions { k, ..Default::default() }).unwrap();
        let d = dense_assignment(&pts, &b).unwrap();
        prop_assert!(is_permutation(&r.target_of));
        prop_assert!((r.cost - d.cost).abs() <= 1e-9 * d.cost.max(1e-30), "{} vs {}", r.cost, d.cost);
        prop_assert!(r.lower_bound <= d.cost * (1.0 + 1e-12));
    }
}

/// The `n` sites of a lattice of spacing `h` (within 40 spacings of the origin) nearest
/// the origin under the weights `w` (‖(x, y, z)‖² weighted per axis; ties in lattice
/// order), in the half space y ≥ 0 if `upper`, moved by `off`. Exact lattices give many exactly equal costs.
fn lattice_shape(n: usize, h: f32, w: [f32; 3], off: [f32; 3], upper: bool) -> Vec<[f32; 3]> {
    let m = 40;
    let mut p = Vec::new();
    for x in -m..=m {
        for y in if upper { 0 } else { -m }..=m {
            for z in -m..=m {
                let q = [x as f32, y as f32, z as f32];
                let d = q[0] * q[0] * w[0] + q[1] * q[1] * w[1] + q[2] * q[2] * w[2];
                p.push((d, [q[0] * h + off[0], q[1] * h + off[1], q[2] * h + off[2]]));
            }
        }
    }
    p.sort_by(|a, b| a.0.total_cmp(&b.0));
    p.truncate(n);
    p.into_iter().map(|e| e.1).collect()
}

/// The stall of the reconstruction EMD: a lattice hemisphere (the reconstruction) against
/// lattices of other shapes at the same spacing (a settled slab, an ellipsoid), exact or
/// half a spacing off. The optimum moves points far beyond their k nearest neighbours and
/// ties make every auction raise exactly ε: before the shortest-augmenting-path finish the
/// auction ran into its 20,000·n bid guard (about 10 s each here) on each of these.
#[test]
fn lattices_of_different_shapes_do_not_stall() {
    let (n, h) = (1500, 0.05f32);
    let hemi = lattice_shape(n, h, [1.0, 1.0, 1.0], [0.0; 3], true);
    let cases = [
        ("slab", lattice_shape(n, h, [1.0, 6.0, 1.0], [0.0; 3], true)),
        (
            "slab, moved 3 cm",
            lattice_shape(n, h, [1.0, 6.0, 1.0], [0.03, -0.02, 0.01], true),
        ),
        (
            "ellipsoid, half a spacing off",
            lattice_shape(n, h, [1.0, 0.5, 2.0], [0.025, 0.025, 0.0], false),
        ),
    ];
    for (what, b) in cases {
        let solve = |threads| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| optimal_assignment(&hemi, &b, &AssignmentOptions::default()).unwrap())
        };
        let (r, one) = (solve(2), solve(1));
        assert!(r.stats.bids < 2_000 * n as u64, "{what}: {:?}", r.stats);
        assert!(r.stats.augmented > 0, "{what}: {:?}", r.stats);
        assert_eq!(r.target_of, one.target_of, "{what}: thread count");
        check_against_dense(&hemi, &b, what);
    }
}

fn read_ascii_ply(name: &str) -> Vec<[f32; 3]> {
    let path = format!("{}/tests/data/{name}", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path}: {e}"));
    let body = text.split("end_header\n").nth(1).expect("a PLY header");
    body.lines()
        .map(|l| {
            let v: Vec<f32> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            [v[0], v[1], v[2]]
        })
        .collect()
}

/// A pair that stalled eval-recon: falling_hemisphere frame 3, the +MLS reconstruction
/// (a 0.05 m lattice, MLS-moved near the surface) against the DFSPH particles (1,556).
#[test]
fn reconstruction_against_truth_does_not_stall() {
    let a = read_ascii_ply("hemisphere_f3_mls_recon.ply");
    let b = read_ascii_ply("hemisphere_f3_mls_truth.ply");
    assert_eq!((a.len(), b.len()), (1556, 1556));
    let r = optimal_assignment(&a, &b, &AssignmentOptions::default()).unwrap();
    assert!(r.stats.bids < 2_000 * a.len() as u64, "{:?}", r.stats);
    check_against_dense(&a, &b, "hemisphere frame 3 +MLS");
}
