//! Relaxing reconstructed particles to the liquid's density.
//!
//! A monocular reconstruction keeps the particle count but not the volume: where the
//! silhouette hides the liquid's depth, the cloud comes out 15–35 % denser than the liquid
//! (measured on the §4.4 scene). A solver handed such a state removes the compression
//! within one step by an outward kick, and a network fine-tuned on it learns to compress.
//! [`Relaxation`] moves the particles, positions only, onto the density and wall
//! constraints: the PBD projection of [`rivulet_energy::Solver::solve_dynamics`] started
//! from a zero update, so each particle moves as little as the constraints allow.

use glam::Vec3;
use rivulet_energy::{DensityKernel, EnergyError, JacobiGradient, Solver, SolverConfig};

/// The projection for one scene's solids and particle radius.
pub struct Relaxation {
    solver: Solver,
}

impl Relaxation {
    /// `boundary` and `normals` (unit, into the fluid): the scene's boundary particles.
    pub fn new(
        particle_radius: f32,
        boundary: &[Vec3],
        normals: &[Vec3],
    ) -> Result<Self, EnergyError> {
        let config = SolverConfig {
            particle_radius,
            kernel_radius: 4.0 * particle_radius,
            // A reconstruction is further from the constraints than a network step.
            max_iterations: 100,
            // The viscosity fit's starts were measured with PBF's poly6 and spiky
            // directions (docs/pipeline.md, viscosity from video); the prediction's solve
            // uses the reference solver's cubic spline instead.
            density_kernel: DensityKernel::Poly6,
            jacobi_gradient: JacobiGradient::Spiky,
            ..Default::default()
        };
        Ok(Self {
            solver: Solver::new(config, boundary, normals)?,
        })
    }

    /// `x` moved onto the constraints (the best iterate when the solve does not converge).
    pub fn relax(&self, x: &[Vec3]) -> Result<Vec<Vec3>, EnergyError> {
        let sol = self
            .solver
            .solve_dynamics(x, &vec![Vec3::ZERO; x.len()], None)?;
        Ok(x.iter().zip(&sol.y).map(|(a, b)| *a + *b).collect())
    }

    /// The mean over particles of max(ρ/ρ0 − 1, 0) at `x`, the constraint's own density.
    pub fn compression(&self, x: &[Vec3]) -> Result<f64, EnergyError> {
        let r = self.solver.density_ratios(x, &vec![Vec3::ZERO; x.len()])?;
        Ok(r.iter().map(|r| (r - 1.0).max(0.0) as f64).sum::<f64>() / r.len().max(1) as f64)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_compressed_block_relaxes_and_a_rest_lattice_stays() {
        let r = 0.05;
        let lattice = |spacing: f32| -> Vec<Vec3> {
            let mut v = Vec::new();
            for i in 0..8 {
                for j in 0..8 {
                    for k in 0..8 {
                        v.push(Vec3::new(i as f32, j as f32, k as f32) * spacing);
                    }
                }
            }
            v
        };
        let relax = Relaxation::new(r, &[], &[]).unwrap();
        // At spacing 2r the lattice is at rest: nothing moves.
        let rest = lattice(2.0 * r);
        assert!(relax.compression(&rest).unwrap() < 1e-3);
        let same = relax.relax(&rest).unwrap();
        let moved = rest
            .iter()
            .zip(&same)
            .map(|(a, b)| a.distance(*b))
            .fold(0f32, f32::max);
        assert!(moved < 1e-4 * r, "{moved}");
        // 15 % closer: about 50 % over-dense, then within the solve's threshold.
        let dense = lattice(1.7 * r);
        let before = relax.compression(&dense).unwrap();
        let after = relax.compression(&relax.relax(&dense).unwrap()).unwrap();
        assert!(before > 0.3, "{before}");
        assert!(after < 0.01 * before, "{before} → {after}");
    }
}
