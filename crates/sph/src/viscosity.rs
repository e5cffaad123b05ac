//! Viscosity after Weiler et al. 2018 ("A Physically Consistent Implicit Viscosity Solver
//! for SPH Fluids"), SPlisHSPlasH's `Viscosity_Weiler2018`.
//!
//! The Laplacian of the velocity is `(∇²v)_i = 2(d+2) Σ_j V_ij ((v_i − v_j)·x_ij) /
//! (|x_ij|² + 0.01h²) ∇W_ij` (d = 3). Writing `∇W_ij = x_ij W'(r)/r`, each pair adds the
//! symmetric negative semi-definite block `β_ij x_ij x_ijᵀ`, so `I − dt ν L` is symmetric
//! positive definite and conjugate gradients solve it for any viscosity: the implicit
//! form stays stable from water (ν = 0.01) to lava-like values (ν ≥ 10).
//!
//! To keep the matrix symmetric we use the pair volume `V_ij = (V_i + V_j)/2` and the pair
//! viscosity `ν_ij = (ν_i + ν_j)/2`, where Weiler uses `m_j/ρ_j` and one ν per fluid.
//! Boundaries are free-slip (SPlisHSPlasH's default boundary viscosity of 0).

use glam::{Mat3, Vec3};
use rayon::prelude::*;

/// The pairwise viscosity operator of one time step.
pub struct ViscosityOperator<'a> {
    pub offsets: &'a [u32],
    pub indices: &'a [u32],
    /// A direction `d_ij` per pair, parallel to `x_i − x_j` (the solver passes ∇W_ij).
    pub directions: &'a [Vec3],
    /// `β_ij` per pair (≤ 0), so that pair (i, j) adds `β_ij d_ij d_ijᵀ (v_i − v_j)`.
    pub beta: &'a [f32],
}

impl ViscosityOperator<'_> {
    /// `(L v)_i` for every particle.
    pub fn apply(&self, v: &[Vec3], out: &mut [Vec3]) {
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let mut acc = Vec3::ZERO;
            let vi = v[i];
            for p in self.offsets[i] as usize..self.offsets[i + 1] as usize {
                let j = self.indices[p] as usize;
                let x = self.directions[p];
                acc += x * (self.beta[p] * (vi - v[j]).dot(x));
            }
            *o = acc;
        });
    }

    /// The inverse 3×3 diagonal blocks of `I − dt L`, for block-Jacobi preconditioning.
    fn inverse_diagonal(&self, dt: f32, n: usize) -> Vec<Mat3> {
        (0..n)
            .into_par_iter()
            .map(|i| {
                let mut m = Mat3::IDENTITY;
                for p in self.offsets[i] as usize..self.offsets[i + 1] as usize {
                    let x = self.directions[p];
                    let b = -dt * self.beta[p];
                    m += Mat3::from_cols(x * (b * x.x), x * (b * x.y), x * (b * x.z));
                }
                let det = m.determinant();
                if det.abs() > 1e-12 {
                    m.inverse()
                } else {
                    Mat3::IDENTITY
                }
            })
            .collect()
    }

    /// Solves `(I − dt L) v = rhs` by preconditioned conjugate gradients, starting from
    /// `v`. Returns the iterations taken.
    ///
    /// Stops once the residual is `tolerance` times the initial residual, i.e. once the
    /// viscous velocity change is resolved to that relative accuracy (or the residual is at
    /// f32 round-off of the velocities, 1e-6 ‖rhs‖). A residual relative to ‖rhs‖, as Eigen's
    /// CG in SPlisHSPlasH's `Viscosity_Weiler2018` uses, makes the solve inert at water-like
    /// viscosities: starting from the inviscid velocity, the initial residual dt·ν·Lv is far
    /// below 1 % of ‖v‖, so it stops after 0 iterations and no viscosity is applied.
    pub fn solve_implicit(
        &self,
        dt: f32,
        rhs: &[Vec3],
        v: &mut [Vec3],
        tolerance: f32,
        max_iterations: usize,
    ) -> usize {
        let n = rhs.len();
        let inv_diag = self.inverse_diagonal(dt, n);
        let mut lv = vec![Vec3::ZERO; n];
        let apply_a = |x: &[Vec3], out: &mut [Vec3], lv: &mut [Vec3]| {
            self.apply(x, lv);
            out.par_iter_mut()
                .zip(x.par_iter().zip(lv.par_iter()))
                .for_each(|(o, (&xi, &li))| *o = xi - li * dt);
        };
        // Partial sums over fixed chunks, added in order: deterministic for any thread count.
        let dot = |a: &[Vec3], b: &[Vec3]| -> f64 {
            a.par_chunks(1024)
                .zip(b.par_chunks(1024))
                .map(|(x, y)| x.iter().zip(y).map(|(p, q)| p.dot(*q) as f64).sum::<f64>())
                .collect::<Vec<f64>>()
                .iter()
                .sum()
        };
        let mut ax = vec![Vec3::ZERO; n];
        apply_a(v, &mut ax, &mut lv);
        let mut r: Vec<Vec3> = rhs.iter().zip(&ax).map(|(b, a)| *b - *a).collect();
        let norm_b = dot(rhs, rhs).sqrt();
        let stop = (tolerance as f64 * dot(&r, &r).sqrt()).max(1e-6 * norm_b);
        let mut z: Vec<Vec3> = r.iter().zip(&inv_diag).map(|(ri, d)| *d * *ri).collect();
        let mut p = z.clone();
        let mut rz = dot(&r, &z);
        let mut iterations = 0;
        while iterations < max_iterations {
            if dot(&r, &r).sqrt() <= stop {
                break;
            }
            apply_a(&p, &mut ax, &mut lv);
            let pap = dot(&p, &ax);
            if pap <= 0.0 || !pap.is_finite() {
                break;
            }
            let alpha = (rz / pap) as f32;
            v.par_iter_mut()
                .zip(p.par_iter())
                .for_each(|(vi, pi)| *vi += *pi * alpha);
            r.par_iter_mut()
                .zip(ax.par_iter())
                .for_each(|(ri, ai)| *ri -= *ai * alpha);
            z.par_iter_mut()
                .zip(r.par_iter().zip(inv_diag.par_iter()))
                .for_each(|(zi, (ri, d))| *zi = *d * *ri);
            let rz_new = dot(&r, &z);
            let beta = (rz_new / rz.max(1e-300)) as f32;
            rz = rz_new;
            p.par_iter_mut()
                .zip(z.par_iter())
                .for_each(|(pi, zi)| *pi = *zi + *pi * beta);
            iterations += 1;
        }
        iterations
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A small random operator: a chain of particles with pair blocks.
    fn chain(n: usize) -> (Vec<u32>, Vec<u32>, Vec<Vec3>, Vec<f32>) {
        let mut offsets = vec![0u32];
        let mut indices = Vec::new();
        let mut xs = Vec::new();
        let mut beta = Vec::new();
        let pos = |i: usize| {
            Vec3::new(
                i as f32 * 0.05,
                (i as f32 * 0.7).sin() * 0.02,
                0.01 * (i % 3) as f32,
            )
        };
        for i in 0..n {
            for j in [i.wrapping_sub(1), i + 1, i + 2, i.wrapping_sub(2)] {
                if j < n {
                    indices.push(j as u32);
                    xs.push(pos(i) - pos(j));
                    let b = -(1.0 + ((i.min(j) * 7 + i.max(j)) % 5) as f32);
                    beta.push(b * 100.0);
                }
            }
            offsets.push(indices.len() as u32);
        }
        (offsets, indices, xs, beta)
    }

    /// The right-hand side b = (I − dt L) truth, so that `truth` solves the system.
    fn rhs_with_solution(op: &ViscosityOperator, truth: &[Vec3], dt: f32) -> Vec<Vec3> {
        let mut lv = vec![Vec3::ZERO; truth.len()];
        op.apply(truth, &mut lv);
        truth.iter().zip(&lv).map(|(t, l)| *t - *l * dt).collect()
    }

    #[test]
    fn operator_is_symmetric_negative_semidefinite() {
        let (o, idx, xs, beta) = chain(30);
        let op = ViscosityOperator {
            offsets: &o,
            indices: &idx,
            directions: &xs,
            beta: &beta,
        };
        let u: Vec<Vec3> = (0..30)
            .map(|i| Vec3::new((i as f32).sin(), (i as f32 * 0.3).cos(), 0.2))
            .collect();
        let w: Vec<Vec3> = (0..30)
            .map(|i| Vec3::new((i as f32 * 1.7).cos(), 0.1, (i as f32).sin()))
            .collect();
        let mut lu = vec![Vec3::ZERO; 30];
        let mut lw = vec![Vec3::ZERO; 30];
        op.apply(&u, &mut lu);
        op.apply(&w, &mut lw);
        let a: f32 = w.iter().zip(&lu).map(|(x, y)| x.dot(*y)).sum();
        let b: f32 = u.iter().zip(&lw).map(|(x, y)| x.dot(*y)).sum();
        assert!((a - b).abs() <= 1e-4 * a.abs().max(1.0), "{a} vs {b}");
        let uu: f32 = u.iter().zip(&lu).map(|(x, y)| x.dot(*y)).sum();
        assert!(uu <= 1e-6);
        // A uniform velocity has no Laplacian.
        let c = vec![Vec3::new(1.0, -2.0, 0.5); 30];
        op.apply(&c, &mut lu);
        assert!(lu.iter().all(|l| l.length() < 1e-4));
    }

    #[test]
    fn conjugate_gradients_solve_the_system() {
        let (o, idx, xs, beta) = chain(50);
        let op = ViscosityOperator {
            offsets: &o,
            indices: &idx,
            directions: &xs,
            beta: &beta,
        };
        let truth: Vec<Vec3> = (0..50)
            .map(|i| Vec3::new((i as f32 * 0.2).sin(), 1.0, (i as f32 * 0.1).cos()))
            .collect();
        let dt = 0.01;
        let rhs = rhs_with_solution(&op, &truth, dt);
        let mut v = rhs.clone();
        let it = op.solve_implicit(dt, &rhs, &mut v, 1e-6, 500);
        assert!(it < 500);
        for (a, b) in v.iter().zip(&truth) {
            assert!((*a - *b).length() < 1e-3, "{a} vs {b}");
        }
    }

    /// Water-like: the viscous change is tiny next to the velocity itself (a fast uniform
    /// flow), and the solve must still resolve it to the tolerance, not stop at once.
    #[test]
    fn small_viscous_change_is_resolved() {
        let (o, idx, xs, beta) = chain(50);
        let op = ViscosityOperator {
            offsets: &o,
            indices: &idx,
            directions: &xs,
            beta: &beta,
        };
        let truth: Vec<Vec3> = (0..50)
            .map(|i| Vec3::new(10.0 + 0.3 * (i as f32 * 0.4).sin(), -5.0, 0.0))
            .collect();
        let dt = 1e-4;
        let rhs = rhs_with_solution(&op, &truth, dt);
        let change: f32 = rhs
            .iter()
            .zip(&truth)
            .map(|(b, t)| (*b - *t).length_squared())
            .sum::<f32>()
            .sqrt();
        let rhs_norm: f32 = rhs.iter().map(|b| b.length_squared()).sum::<f32>().sqrt();
        assert!(
            change < 1e-3 * rhs_norm,
            "the change must be small: {change}"
        );
        let mut v = rhs.clone();
        let it = op.solve_implicit(dt, &rhs, &mut v, 0.01, 100);
        assert!(it >= 1);
        let error: f32 = v
            .iter()
            .zip(&truth)
            .map(|(a, t)| (*a - *t).length_squared())
            .sum::<f32>()
            .sqrt();
        assert!(
            error < 0.05 * change,
            "error {error} of a change of {change}"
        );
    }
}
