use std::time::Instant;
fn main() {
    let r = 0.1125f32;
    let pts = rivulet_cconv::bench::random_cloud(10000, r, 40.0, 1);
    let t = Instant::now();
    let pairs = rivulet_cconv::ConvPairs::search(&pts, &pts, r, true);
    println!(
        "pairs {} in {:.1} ms",
        pairs.len(),
        t.elapsed().as_secs_f64() * 1e3
    );
    let conv = rivulet_cconv::ContinuousConv::new(96, 64);
    let filter = vec![0.01f32; conv.filter_len()];
    let bias = vec![0.0f32; 64];
    let feats = vec![0.5f32; 10000 * 96];
    for _ in 0..3 {
        let t = Instant::now();
        let out = conv.forward(&pairs, &filter, &bias, &feats);
        std::hint::black_box(out);
        println!("forward {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    // GEMM only on a full A.
    let a = vec![0.1f32; 10000 * 6144];
    let mut c = vec![0.0f32; 10000 * 64];
    for _ in 0..3 {
        let t = Instant::now();
        faer::linalg::matmul::matmul(
            faer::MatMut::from_row_major_slice_mut(&mut c, 10000, 64),
            faer::Accum::Replace,
            faer::MatRef::from_row_major_slice(&a, 10000, 6144),
            faer::MatRef::from_row_major_slice(&filter, 6144, 64),
            1.0f32,
            faer::Par::rayon(0),
        );
        println!("full gemm {:.1} ms", t.elapsed().as_secs_f64() * 1e3);
    }
    for rows in [64usize, 128, 256, 512, 1024] {
        let t = Instant::now();
        for b in 0..(10000 / rows) {
            faer::linalg::matmul::matmul(
                faer::MatMut::from_row_major_slice_mut(
                    &mut c[b * rows * 64..(b + 1) * rows * 64],
                    rows,
                    64,
                ),
                faer::Accum::Replace,
                faer::MatRef::from_row_major_slice(
                    &a[b * rows * 6144..(b + 1) * rows * 6144],
                    rows,
                    6144,
                ),
                faer::MatRef::from_row_major_slice(&filter, 6144, 64),
                1.0f32,
                faer::Par::Seq,
            );
        }
        println!(
            "blocked gemm seq rows {rows}: {:.1} ms",
            t.elapsed().as_secs_f64() * 1e3
        );
    }
}
