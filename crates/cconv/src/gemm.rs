//! Row-major f32 matrix products through faer (measured the fastest GEMM on the
//! development machines, about 90 % of the 2-core FMA peak). Every matrix here is a dense row-major slice.

use faer::{Accum, MatMut, MatRef, Par};

/// Parallel GEMM from the caller's thread; sequential inside a rayon task, whose caller
/// already splits the work (nested splitting only adds overhead).
fn par() -> Par {
    if rayon::current_thread_index().is_none() && rayon::current_num_threads() > 1 {
        Par::rayon(0)
    } else {
        Par::Seq
    }
}

fn view(a: &[f32], rows: usize, cols: usize) -> MatRef<'_, f32> {
    MatRef::from_row_major_slice(&a[..rows * cols], rows, cols)
}

fn view_mut(a: &mut [f32], rows: usize, cols: usize) -> MatMut<'_, f32> {
    MatMut::from_row_major_slice_mut(&mut a[..rows * cols], rows, cols)
}

fn accum(add: bool) -> Accum {
    if add {
        Accum::Add
    } else {
        Accum::Replace
    }
}

/// C (m×n) = [C +] A (m×k) · B (k×n).
pub fn a_b(c: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, add: bool) {
    if m == 0 || n == 0 {
        return;
    }
    faer::linalg::matmul::matmul(
        view_mut(c, m, n),
        accum(add),
        view(a, m, k),
        view(b, k, n),
        1.0f32,
        par(),
    );
}

/// C (k×n) = [C +] Aᵀ · B with A (m×k) and B (m×n): the weight gradient of a layer.
pub fn at_b(c: &mut [f32], a: &[f32], b: &[f32], m: usize, k: usize, n: usize, add: bool) {
    if k == 0 || n == 0 {
        return;
    }
    faer::linalg::matmul::matmul(
        view_mut(c, k, n),
        accum(add),
        view(a, m, k).transpose(),
        view(b, m, n),
        1.0f32,
        par(),
    );
}

/// C (m×k) = [C +] A (m×n) · Bᵀ with B (k×n): the input gradient of a layer.
pub fn a_bt(c: &mut [f32], a: &[f32], b: &[f32], m: usize, n: usize, k: usize, add: bool) {
    if m == 0 || k == 0 {
        return;
    }
    faer::linalg::matmul::matmul(
        view_mut(c, m, k),
        accum(add),
        view(a, m, n),
        view(b, k, n).transpose(),
        1.0f32,
        par(),
    );
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(a: &[f32], b: &[f32], m: usize, k: usize, n: usize) -> Vec<f32> {
        let mut c = vec![0.0; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|l| a[i * k + l] * b[l * n + j]).sum();
            }
        }
        c
    }

    fn transpose(a: &[f32], rows: usize, cols: usize) -> Vec<f32> {
        let mut t = vec![0.0; a.len()];
        for i in 0..rows {
            for j in 0..cols {
                t[j * rows + i] = a[i * cols + j];
            }
        }
        t
    }

    #[test]
    fn products_match_naive() {
        let (m, k, n) = (37, 29, 11);
        let a: Vec<f32> = (0..m * k).map(|i| ((i * 7919) % 13) as f32 - 6.0).collect();
        let b: Vec<f32> = (0..k * n)
            .map(|i| ((i * 104729) % 11) as f32 - 5.0)
            .collect();
        let mut c = vec![1.0; m * n];
        a_b(&mut c, &a, &b, m, k, n, false);
        assert_eq!(c, naive(&a, &b, m, k, n));
        // Aᵀ·B with A stored as (k×m).
        let at = transpose(&a, m, k);
        let mut c2 = vec![0.0; m * n];
        at_b(&mut c2, &at, &b, k, m, n, false);
        assert_eq!(c2, naive(&a, &b, m, k, n));
        // A·Bᵀ with B stored as (n×k).
        let bt = transpose(&b, k, n);
        let mut c3 = vec![0.0; m * n];
        a_bt(&mut c3, &a, &bt, m, k, n, false);
        assert_eq!(c3, naive(&a, &b, m, k, n));
        a_bt(&mut c3, &a, &bt, m, k, n, true);
        let twice: Vec<f32> = naive(&a, &b, m, k, n).iter().map(|x| 2.0 * x).collect();
        assert_eq!(c3, twice);
    }
}
