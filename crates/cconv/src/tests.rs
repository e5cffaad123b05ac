//! The operator and the network against slow, obvious references: explicit per-pair
//! trilinear interpolation over all 64 filter cells, brute-force neighbours, and central
//! finite differences for every gradient.

use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::conv::{ContinuousConv, ConvPairs, Dense};
use crate::mapping::{ball_to_cube, poly6};
use crate::network::{Architecture, BoundaryParticles, CConvNet};

fn random_points(rng: &mut ChaCha8Rng, n: usize, extent: f32) -> Vec<[f32; 3]> {
    (0..n)
        .map(|_| {
            [
                rng.random_range(0.0..extent),
                rng.random_range(0.0..extent),
                rng.random_range(0.0..extent),
            ]
        })
        .collect()
}

fn random_vec(rng: &mut ChaCha8Rng, n: usize, scale: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-scale..scale)).collect()
}

/// out_i = b + Σ_j Σ_cells w · hat(c − cell) · f_j · K[cell], over all pairs by brute force.
#[allow(clippy::too_many_arguments)]
fn reference_conv(
    outs: &[[f32; 3]],
    ins: &[[f32; 3]],
    feats: &[f32],
    filter: &[f32],
    bias: &[f32],
    cin: usize,
    cout: usize,
    radius: f32,
    exclude_self: bool,
) -> Vec<f64> {
    let mut out = vec![0.0f64; outs.len() * cout];
    for (i, xi) in outs.iter().enumerate() {
        for o in 0..cout {
            out[i * cout + o] = bias[o] as f64;
        }
        for (j, xj) in ins.iter().enumerate() {
            if exclude_self && i == j {
                continue;
            }
            let d2: f32 = (0..3).map(|a| (xj[a] - xi[a]).powi(2)).sum();
            if d2 >= radius * radius {
                continue;
            }
            let r = [
                (xj[0] - xi[0]) / radius,
                (xj[1] - xi[1]) / radius,
                (xj[2] - xi[2]) / radius,
            ];
            let w = poly6(r) as f64;
            let u = ball_to_cube(r);
            let c: Vec<f64> = u.iter().map(|&v| (v as f64 + 1.0) * 1.5).collect();
            for z in 0..4 {
                for y in 0..4 {
                    for x in 0..4 {
                        let hat = |cv: f64, k: usize| (1.0 - (cv - k as f64).abs()).max(0.0);
                        let t = hat(c[0], x) * hat(c[1], y) * hat(c[2], z);
                        if t == 0.0 {
                            continue;
                        }
                        let cell = z * 16 + y * 4 + x;
                        for ch in 0..cin {
                            let f = feats[j * cin + ch] as f64 * w * t;
                            for o in 0..cout {
                                out[i * cout + o] +=
                                    f * filter[(cell * cin + ch) * cout + o] as f64;
                            }
                        }
                    }
                }
            }
        }
    }
    out
}

#[test]
fn conv_matches_explicit_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let radius = 0.3;
    // (20, 3) takes the transform-first path of small outputs.
    for (exclude_self, cin, cout) in [(true, 5, 7), (false, 5, 7), (true, 20, 3), (false, 20, 3)] {
        let pts = random_points(&mut rng, 150, 1.0);
        let ins = if exclude_self {
            pts.clone()
        } else {
            random_points(&mut rng, 120, 1.0)
        };
        let conv = ContinuousConv::new(cin, cout);
        let filter = random_vec(&mut rng, conv.filter_len(), 1.0);
        let bias = random_vec(&mut rng, cout, 1.0);
        let feats = random_vec(&mut rng, ins.len() * cin, 1.0);
        let pairs = ConvPairs::search(&pts, &ins, radius, exclude_self);
        let got = conv.forward(&pairs, &filter, &bias, &feats);
        let want = reference_conv(
            &pts,
            &ins,
            &feats,
            &filter,
            &bias,
            cin,
            cout,
            radius,
            exclude_self,
        );
        let mut worst = 0.0f64;
        for (g, w) in got.iter().zip(&want) {
            worst = worst.max((*g as f64 - w).abs() / (1.0 + w.abs()));
        }
        assert!(worst < 1e-4, "relative error {worst}");
        assert!(
            pairs.len() > 150,
            "the test needs neighbours: {}",
            pairs.len()
        );
    }
}

/// A layer with bf16 products agrees with its f32 twin to bf16 precision, forward and
/// in every gradient (filter, bias, features, positions), and does differ from it (the
/// products are rounded). 32 outputs and 48-wide im2col rows take the AVX512-BF16
/// kernels where the CPU has them.
#[test]
fn bf16_layers_agree_with_f32_to_bf16_precision() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let (cin, cout, radius) = (24, 32, 0.3);
    let pts = random_points(&mut rng, 160, 1.0);
    let exact = ContinuousConv::new(cin, cout);
    let rounded = exact.with_precision(crate::MatmulPrecision::Bf16);
    let filter = random_vec(&mut rng, exact.filter_len(), 1.0);
    let bias = random_vec(&mut rng, cout, 1.0);
    let feats = random_vec(&mut rng, pts.len() * cin, 1.0);
    let g = random_vec(&mut rng, pts.len() * cout, 1.0);
    let pairs = ConvPairs::search(&pts, &pts, radius, true);
    // ‖a − b‖ / ‖b‖ over a whole output.
    let relative = |a: &[f32], b: &[f32]| {
        let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        (d / n).sqrt()
    };
    let flat = |v: Vec<[f32; 3]>| v.into_iter().flatten().collect::<Vec<f32>>();
    let run = |conv: &ContinuousConv| {
        let out = conv.forward(&pairs, &filter, &bias, &feats);
        let (mut gf, mut gb) = (vec![0.0; conv.filter_len()], vec![0.0; cout]);
        let r = conv.backward(&pairs, &filter, &feats, &g, &mut gf, &mut gb, true, true);
        let (gx, gy) = (
            flat(r.out_positions.unwrap()),
            flat(r.in_positions.unwrap()),
        );
        [out, gf, gb, r.features.unwrap(), gx, gy]
    };
    let (a, b) = (run(&rounded), run(&exact));
    for (k, what) in [
        "output",
        "filter",
        "bias",
        "features",
        "out positions",
        "in positions",
    ]
    .iter()
    .enumerate()
    {
        let e = relative(&a[k], &b[k]);
        // bf16 keeps 8 significant bits: 2⁻⁹ relative per input, averaging over the sums.
        assert!(e < 4e-3, "{what}: relative difference {e}");
        // The bias gradient is Σ grad_out, no product; everything else is rounded.
        assert!(k == 2 || e > 1e-6, "{what}: bf16 left it unchanged ({e})");
    }
}

/// L = Σ out · G for a fixed random G, so ∂L/∂out = G.
#[allow(clippy::too_many_arguments)]
fn loss_of(
    conv: &ContinuousConv,
    outs: &[[f32; 3]],
    ins: &[[f32; 3]],
    filter: &[f32],
    bias: &[f32],
    feats: &[f32],
    radius: f32,
    g: &[f32],
) -> f64 {
    let pairs = ConvPairs::search(outs, ins, radius, false);
    conv.forward(&pairs, filter, bias, feats)
        .iter()
        .zip(g)
        .map(|(a, b)| *a as f64 * *b as f64)
        .sum()
}

#[test]
fn conv_gradients_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let (cin, cout, radius) = (3, 4, 0.35);
    let outs = random_points(&mut rng, 40, 0.8);
    let ins = random_points(&mut rng, 50, 0.8);
    let conv = ContinuousConv::new(cin, cout);
    let filter = random_vec(&mut rng, conv.filter_len(), 1.0);
    let bias = random_vec(&mut rng, cout, 1.0);
    let feats = random_vec(&mut rng, ins.len() * cin, 1.0);
    let g = random_vec(&mut rng, outs.len() * cout, 1.0);
    let pairs = ConvPairs::search(&outs, &ins, radius, false);
    let mut gf = vec![0.0; conv.filter_len()];
    let mut gb = vec![0.0; cout];
    let grads = conv.backward(&pairs, &filter, &feats, &g, &mut gf, &mut gb, true, true);
    let l = |f: &[f32], b: &[f32], x: &[f32], o: &[[f32; 3]], i: &[[f32; 3]]| {
        loss_of(&conv, o, i, f, b, x, radius, &g)
    };
    let h = 1e-2f32;
    // Filter, bias and features are linear: finite differences are exact up to rounding.
    for k in (0..conv.filter_len()).step_by(37) {
        let (mut fp, mut fm) = (filter.clone(), filter.clone());
        fp[k] += h;
        fm[k] -= h;
        let fd = (l(&fp, &bias, &feats, &outs, &ins) - l(&fm, &bias, &feats, &outs, &ins))
            / (2.0 * h as f64);
        assert!(
            (fd - gf[k] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "filter {k}: {fd} vs {}",
            gf[k]
        );
    }
    for k in 0..cout {
        let (mut bp, mut bm) = (bias.clone(), bias.clone());
        bp[k] += h;
        bm[k] -= h;
        let fd = (l(&filter, &bp, &feats, &outs, &ins) - l(&filter, &bm, &feats, &outs, &ins))
            / (2.0 * h as f64);
        assert!((fd - gb[k] as f64).abs() < 1e-3 * (1.0 + fd.abs()));
    }
    let gfeat = grads.features.unwrap();
    for k in (0..feats.len()).step_by(7) {
        let (mut xp, mut xm) = (feats.clone(), feats.clone());
        xp[k] += h;
        xm[k] -= h;
        let fd = (l(&filter, &bias, &xp, &outs, &ins) - l(&filter, &bias, &xm, &outs, &ins))
            / (2.0 * h as f64);
        assert!(
            (fd - gfeat[k] as f64).abs() < 1e-3 * (1.0 + fd.abs()),
            "feature {k}: {fd} vs {}",
            gfeat[k]
        );
    }
    // Positions: the map is piecewise smooth; a small step, and most entries must agree
    // tightly (a step may cross a branch of the map or the window's edge).
    let hp = 2e-4f32;
    let (gout, gin) = (grads.out_positions.unwrap(), grads.in_positions.unwrap());
    let mut checked = 0;
    let mut agreed = 0;
    for (set, analytic) in [(0, &gout), (1, &gin)] {
        let n = if set == 0 { outs.len() } else { ins.len() };
        for p in (0..n).step_by(3) {
            for a in 0..3 {
                let (mut op, mut om, mut ip, mut im) =
                    (outs.clone(), outs.clone(), ins.clone(), ins.clone());
                if set == 0 {
                    op[p][a] += hp;
                    om[p][a] -= hp;
                } else {
                    ip[p][a] += hp;
                    im[p][a] -= hp;
                }
                let fd = (l(&filter, &bias, &feats, &op, &ip)
                    - l(&filter, &bias, &feats, &om, &im))
                    / (2.0 * hp as f64);
                checked += 1;
                if (fd - analytic[p][a] as f64).abs() < 2e-2 * (1.0 + fd.abs()) {
                    agreed += 1;
                }
            }
        }
    }
    assert!(
        agreed as f64 >= 0.95 * checked as f64,
        "{agreed} of {checked} position gradients agree"
    );
}

/// The filter gradient through the direct im2col rows and through the transposed rows (the
/// path taken when input gradients are wanted or cout < cin) against finite differences.
#[test]
fn filter_gradients_of_both_paths_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let radius = 0.35;
    let outs = random_points(&mut rng, 60, 0.8);
    let ins = random_points(&mut rng, 70, 0.8);
    let pairs = ConvPairs::search(&outs, &ins, radius, false);
    // (cin, cout, want_features): direct, transposed for the features, transposed for cout < cin.
    for (cin, cout, want_features) in [(3, 4, false), (3, 4, true), (6, 2, false)] {
        let conv = ContinuousConv::new(cin, cout);
        let filter = random_vec(&mut rng, conv.filter_len(), 1.0);
        let bias = random_vec(&mut rng, cout, 1.0);
        let feats = random_vec(&mut rng, ins.len() * cin, 1.0);
        let g = random_vec(&mut rng, outs.len() * cout, 1.0);
        let mut gf = vec![0.5; conv.filter_len()];
        let mut gb = vec![0.0; cout];
        let grads = conv.backward(
            &pairs,
            &filter,
            &feats,
            &g,
            &mut gf,
            &mut gb,
            want_features,
            false,
        );
        assert_eq!(grads.features.is_some(), want_features);
        let h = 1e-2f32;
        let mut nonzero = 0;
        for k in (0..conv.filter_len()).step_by(5) {
            let (mut fp, mut fm) = (filter.clone(), filter.clone());
            fp[k] += h;
            fm[k] -= h;
            let fd = (loss_of(&conv, &outs, &ins, &fp, &bias, &feats, radius, &g)
                - loss_of(&conv, &outs, &ins, &fm, &bias, &feats, radius, &g))
                / (2.0 * h as f64);
            // The gradient is accumulated onto the 0.5 already there.
            let got = gf[k] as f64 - 0.5;
            assert!(
                (fd - got).abs() < 1e-3 * (1.0 + fd.abs()),
                "({cin}, {cout}, {want_features}) filter {k}: {fd} vs {got}"
            );
            nonzero += (fd.abs() > 1e-3) as usize;
        }
        assert!(nonzero > 50, "the test needs signal: {nonzero}");
    }
}

/// Many blocks and gradient groups, both backward paths: bit-identical for 1, 2 and 3
/// threads.
#[test]
fn conv_backward_does_not_depend_on_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let pts = random_points(&mut rng, 1500, 1.0);
    let pairs = ConvPairs::search(&pts, &pts, 0.12, true);
    let conv = ContinuousConv::new(32, 32);
    let filter = random_vec(&mut rng, conv.filter_len(), 1.0);
    let feats = random_vec(&mut rng, pts.len() * 32, 1.0);
    let g = random_vec(&mut rng, pts.len() * 32, 1.0);
    let run = |threads: usize, want_features: bool| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let mut gf = vec![0.0; conv.filter_len()];
            let mut gb = vec![0.0; 32];
            let grads = conv.backward(
                &pairs,
                &filter,
                &feats,
                &g,
                &mut gf,
                &mut gb,
                want_features,
                false,
            );
            (gf, gb, grads.features)
        })
    };
    for want_features in [false, true] {
        let a = run(1, want_features);
        assert_eq!(a, run(2, want_features));
        assert_eq!(a, run(3, want_features));
    }
}

#[test]
fn dense_gradients_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let d = Dense::new(6, 5);
    let w = random_vec(&mut rng, 30, 1.0);
    let b = random_vec(&mut rng, 5, 1.0);
    let x = random_vec(&mut rng, 60, 1.0);
    let g = random_vec(&mut rng, 50, 1.0);
    let loss = |w: &[f32], x: &[f32]| -> f64 {
        d.forward(w, &b, x)
            .iter()
            .zip(&g)
            .map(|(a, b)| (*a * *b) as f64)
            .sum()
    };
    let (mut gw, mut gb) = (vec![0.0; 30], vec![0.0; 5]);
    let gx = d.backward(&w, &x, &g, &mut gw, &mut gb);
    for k in 0..30 {
        let (mut p, mut m) = (w.clone(), w.clone());
        p[k] += 0.01;
        m[k] -= 0.01;
        let fd = (loss(&p, &x) - loss(&m, &x)) / 0.02;
        assert!((fd - gw[k] as f64).abs() < 1e-3);
    }
    for k in 0..60 {
        let (mut p, mut m) = (x.clone(), x.clone());
        p[k] += 0.01;
        m[k] -= 0.01;
        let fd = (loss(&w, &p) - loss(&w, &m)) / 0.02;
        assert!((fd - gx[k] as f64).abs() < 1e-3);
    }
}

#[test]
fn reference_architecture_has_the_published_parameter_count() {
    let net = CConvNet::zeros(Architecture::reference());
    assert_eq!(net.parameter_count(), 692_902);
    // The viscosity channel adds one input row to conv0_fluid (64·32) and dense0 (32).
    assert_eq!(
        CConvNet::zeros(Architecture::default()).parameter_count(),
        692_902 + 2048 + 32
    );
}

/// A small fluid block over a floor of boundary particles.
fn toy_scene(rng: &mut ChaCha8Rng) -> (Vec<[f32; 3]>, Vec<[f32; 3]>, BoundaryParticles) {
    let mut x = Vec::new();
    for i in 0..5 {
        for j in 0..4 {
            for k in 0..5 {
                x.push([
                    0.05 * i as f32 + rng.random_range(-0.005..0.005),
                    0.03 + 0.05 * j as f32 + rng.random_range(-0.005..0.005),
                    0.05 * k as f32 + rng.random_range(-0.005..0.005),
                ]);
            }
        }
    }
    let v = (0..x.len())
        .map(|_| {
            [
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
                rng.random_range(-0.5..0.5),
            ]
        })
        .collect();
    let mut bp = Vec::new();
    for i in -2..8 {
        for k in -2..8 {
            bp.push([0.04 * i as f32, 0.0, 0.04 * k as f32]);
        }
    }
    let normals = vec![[0.0, 1.0, 0.0]; bp.len()];
    (x, v, BoundaryParticles::new(bp, normals, 0.1125))
}

#[test]
fn network_step_gradients_match_finite_differences() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut net = CConvNet::new(Architecture::default(), 7).unwrap();
    // Non-zero biases so every branch carries signal.
    for spec in net.tensors.clone() {
        if spec.name.ends_with(".bias") {
            for v in &mut net.params[spec.offset..spec.offset + spec.len] {
                *v = rng.random_range(-0.1..0.1);
            }
        }
    }
    let (x, v, boundary) = toy_scene(&mut rng);
    let nu = vec![0.01f32; x.len()];
    let g: Vec<[f32; 3]> = (0..x.len())
        .map(|_| {
            [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ]
        })
        .collect();
    let loss = |net: &CConvNet, v: &[[f32; 3]]| -> f64 {
        let out = net.step(&x, v, Some(&nu), &boundary, false);
        out.positions
            .iter()
            .zip(&g)
            .map(|(p, gg)| (0..3).map(|a| p[a] as f64 * gg[a] as f64).sum::<f64>())
            .sum()
    };
    let out = net.step(&x, &v, Some(&nu), &boundary, true);
    let mut grad = vec![0.0f32; net.parameter_count()];
    net.backward(out.tape.as_ref().unwrap(), &boundary, &g, &mut grad, false);
    // Parameters: a sample from every tensor.
    for spec in &net.tensors {
        for k in [0, spec.len / 3, spec.len - 1] {
            let idx = spec.offset + k;
            let h = 4e-3f32;
            let (mut p, mut m) = (net.clone(), net.clone());
            p.params[idx] += h;
            m.params[idx] -= h;
            let fd = (loss(&p, &v) - loss(&m, &v)) / (2.0 * h as f64);
            let tol = 2e-3 * (1.0 + fd.abs()) + 1e-4;
            assert!(
                (fd - grad[idx] as f64).abs() < tol,
                "{} [{k}]: fd {fd} vs {}",
                spec.name,
                grad[idx]
            );
        }
    }
    // With position gradients the full input gradient is exact: check ∂L/∂v.
    let dt = net.architecture.dt;
    let mut grad2 = vec![0.0f32; net.parameter_count()];
    let full = net.backward(out.tape.as_ref().unwrap(), &boundary, &g, &mut grad2, true);
    let pos = full.positions.unwrap();
    let mut checked = 0;
    let mut agreed = 0;
    for i in (0..x.len()).step_by(5) {
        for a in 0..3 {
            let h = 2e-3f32;
            let (mut vp, mut vm) = (v.clone(), v.clone());
            vp[i][a] += h;
            vm[i][a] -= h;
            let fd = (loss(&net, &vp) - loss(&net, &vm)) / (2.0 * h as f64);
            // ∂x*/∂v = dt (x* = x + dt·v + dt²g/2), ∂v*/∂v = 1, x' = x* + Δx.
            let analytic =
                full.velocities[i][a] as f64 + dt as f64 * (g[i][a] as f64 + pos[i][a] as f64);
            checked += 1;
            if (fd - analytic).abs() < 2e-2 * (1.0 + fd.abs()) + 1e-4 {
                agreed += 1;
            }
        }
    }
    assert!(
        agreed as f64 >= 0.9 * checked as f64,
        "{agreed} of {checked}"
    );
}

/// The parameter-only backward of a rollout's first step gives backward's parameter gradient.
#[test]
fn parameter_backward_matches_the_full_backward() {
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    let net = CConvNet::new(Architecture::default(), 3).unwrap();
    let (x, v, boundary) = toy_scene(&mut rng);
    let out = net.step(&x, &v, None, &boundary, true);
    let tape = out.tape.as_ref().unwrap();
    let g: Vec<[f32; 3]> = (0..x.len())
        .map(|_| std::array::from_fn(|_| rng.random_range(-1.0..1.0f32)))
        .collect();
    let mut full = vec![0.0f32; net.parameter_count()];
    net.backward(tape, &boundary, &g, &mut full, false);
    let mut params_only = vec![0.0f32; net.parameter_count()];
    net.backward_parameters(tape, &boundary, &g, None, &mut params_only);
    let scale = full.iter().fold(0.0f32, |m, v| m.max(v.abs()));
    assert!(scale > 0.0);
    for (a, b) in full.iter().zip(&params_only) {
        assert!((a - b).abs() <= 1e-5 * scale, "{a} vs {b}");
    }
}

#[test]
fn results_do_not_depend_on_the_thread_count() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let net = CConvNet::new(Architecture::default(), 1).unwrap();
    let (x, v, boundary) = toy_scene(&mut rng);
    let run = |threads: usize| {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap();
        pool.install(|| {
            let out = net.step(&x, &v, None, &boundary, true);
            let mut grad = vec![0.0f32; net.parameter_count()];
            let ones = vec![[1.0f32; 3]; x.len()];
            net.backward(
                out.tape.as_ref().unwrap(),
                &boundary,
                &ones,
                &mut grad,
                true,
            );
            (out.positions, grad)
        })
    };
    let a = run(1);
    assert_eq!(a, run(2));
    assert_eq!(a, run(3));
}

#[test]
fn boundary_projection_pushes_crossed_particles_out_and_leaves_others() {
    let mut bp = Vec::new();
    for i in 0..20 {
        for k in 0..20 {
            bp.push([0.025 * i as f32, 0.0, 0.025 * k as f32]);
        }
    }
    let boundary = BoundaryParticles::new(bp.clone(), vec![[0.0, 1.0, 0.0]; bp.len()], 0.1125);
    let mut x = vec![
        [0.2, -0.03, 0.2],
        [0.25, 0.2, 0.25],
        [0.3, 0.004, 0.3],
        [3.0, -1.0, 3.0],
    ];
    let moved = boundary.project_out(&mut x, 0.0125);
    assert_eq!(moved, 2);
    assert!(
        (x[0][1] - 0.0125).abs() < 1e-6 && x[0][0] == 0.2,
        "{:?}",
        x[0]
    );
    assert_eq!(x[1], [0.25, 0.2, 0.25]);
    assert!((x[2][1] - 0.0125).abs() < 1e-6);
    assert_eq!(x[3], [3.0, -1.0, 3.0], "far away: nothing to project onto");
}

/// Widening a trained network with a confidence output keeps its prediction (every a_i =
/// 1), and the wider model survives a save and load.
#[test]
fn a_confidence_output_added_to_a_network_changes_nothing_until_trained() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let net = CConvNet::new(Architecture::default(), 3).unwrap();
    let (x, v, boundary) = toy_scene(&mut rng);
    let wide = net.with_confidence_output();
    assert!(wide.architecture.confidence_output);
    assert_eq!(
        wide.parameter_count(),
        net.parameter_count() + 64 * 64 + 1 + 64 + 1
    );
    let (a, b) = (
        net.step(&x, &v, None, &boundary, false),
        wide.step(&x, &v, None, &boundary, false),
    );
    assert_eq!(a.positions, b.positions);
    assert!(a.confidence.is_none());
    assert_eq!(b.confidence.as_deref(), Some(&vec![1.0; x.len()][..]));
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("wide.safetensors");
    let config = crate::train::TrainConfig {
        architecture: wide.architecture.clone(),
        ..Default::default()
    };
    let info = crate::train::model_info(&config, "h", 0, &wide);
    crate::model::save(&path, &wide, &info, &[]).unwrap();
    let back = crate::model::load(path.to_str().unwrap()).unwrap();
    assert_eq!(back.net.params, wide.params);
    assert!(back.net.architecture.confidence_output);
}
