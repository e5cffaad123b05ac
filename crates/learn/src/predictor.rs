//! The [`Predictor`] trait (one frame step) and its implementations: the CConv network,
//! the inertial guess, the boundary projection and the constraint solve of Algorithm 2.

use std::sync::{Arc, Mutex};

use glam::Vec3;
use rivulet_cconv::{Architecture, BoundaryParticles, CConvNet};
use rivulet_dataset::SceneRecord;
use rivulet_energy::{update, EnergyError, Method, SearchedLists, Solver, SolverConfig};

use crate::LearnError;

/// The static boundary of a scene, with the indices predictors derive from it: the CConv
/// boundary particles (their cell list at the convolution radius) and, built on first use
/// and kept, one energy [`Solver`] per constraint configuration.
pub struct Boundary {
    particles: BoundaryParticles,
    solvers: Mutex<Vec<(SolverConfig, Arc<Solver>)>>,
}

impl Boundary {
    /// Boundary particles with unit normals pointing into the fluid.
    pub fn new(
        positions: Vec<[f32; 3]>,
        normals: Vec<[f32; 3]>,
        architecture: &Architecture,
    ) -> Self {
        Self {
            particles: BoundaryParticles::new(positions, normals, architecture.conv_radius),
            solvers: Mutex::new(Vec::new()),
        }
    }

    /// The boundary of a dataset record.
    pub fn of_record(record: &SceneRecord, architecture: &Architecture) -> Self {
        Self::new(
            record.boundary_positions.clone(),
            record.boundary_normals.clone(),
            architecture,
        )
    }

    pub fn particles(&self) -> &BoundaryParticles {
        &self.particles
    }

    /// The energy solver for `config` on this boundary (its Akinci volumes and cell list are
    /// computed once per scene, not per step).
    pub fn energy_solver(&self, config: &SolverConfig) -> Result<Arc<Solver>, EnergyError> {
        let mut cache = self.solvers.lock().unwrap_or_else(|e| e.into_inner());
        if let Some((_, s)) = cache.iter().find(|(c, _)| c == config) {
            return Ok(s.clone());
        }
        let v3 = |p: &[[f32; 3]]| p.iter().map(|p| Vec3::from(*p)).collect::<Vec<_>>();
        let solver = Arc::new(Solver::new(
            config.clone(),
            &v3(&self.particles.positions),
            &v3(&self.particles.normals),
        )?);
        cache.push((config.clone(), solver.clone()));
        Ok(solver)
    }
}

/// What a constraint solve did in one step.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct SolveStats {
    pub iterations: u32,
    pub converged: bool,
}

/// One predicted frame.
#[derive(Clone, Debug)]
pub struct Step {
    pub positions: Vec<[f32; 3]>,
    pub velocities: Vec<[f32; 3]>,
    /// Per-particle confidences a_i ≥ 0 of the prediction, the metric of the constraint
    /// solve (none: uniform, a_i = 1).
    pub confidence: Option<Vec<f32>>,
    /// Set by [`Constrained`].
    pub solve: Option<SolveStats>,
    /// The neighbour lists the predictor searched (the network's, at x*), which a
    /// constraint solve after it starts from instead of searching again. They index the
    /// step's input particles in their order: a wrapper that changes the particles
    /// drops them (positions may change; the lists keep where they were searched).
    pub searched: Option<SearchedLists>,
}

impl Step {
    fn plain(positions: Vec<[f32; 3]>, velocities: Vec<[f32; 3]>) -> Self {
        Self {
            positions,
            velocities,
            confidence: None,
            solve: None,
            searched: None,
        }
    }
}

/// A learned (or not) solver that advances the fluid by one frame: positions, velocities
/// and per-particle viscosity, in the static `boundary`, to the next positions and
/// velocities. Rollout, evaluation and prediction are written once over this trait.
pub trait Predictor: Sync {
    /// The name in tables and summaries.
    fn name(&self) -> String;
    /// The architecture the predictor steps with: its dt, particle radius and gravity.
    fn architecture(&self) -> &Architecture;
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        viscosity: &[f32],
        boundary: &Boundary,
    ) -> Result<Step, LearnError>;
}

impl<P: Predictor + ?Sized> Predictor for &P {
    fn name(&self) -> String {
        (**self).name()
    }
    fn architecture(&self) -> &Architecture {
        (**self).architecture()
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        (**self).step(x, v, nu, b)
    }
}

impl<P: Predictor + ?Sized> Predictor for Box<P> {
    fn name(&self) -> String {
        (**self).name()
    }
    fn architecture(&self) -> &Architecture {
        (**self).architecture()
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        (**self).step(x, v, nu, b)
    }
}

/// The CConv network of DLF: x' = x* + Δx(x*, v*), v' = (x' − x)/dt.
impl Predictor for CConvNet {
    fn name(&self) -> String {
        "CConv".into()
    }
    fn architecture(&self) -> &Architecture {
        &self.architecture
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        let out = CConvNet::step(self, x, v, Some(nu), &b.particles, false);
        let integrated = &out.integrated;
        let searched = out.lists.map(|l| SearchedLists {
            at: integrated.iter().map(|p| Vec3::from(*p)).collect(),
            radius: l.radius,
            fluid: l.fluid,
            boundary: l.boundary,
        });
        Ok(Step {
            confidence: out.confidence,
            searched,
            ..Step::plain(out.positions, out.velocities)
        })
    }
}

/// x' = x* (the integration with no correction): the baseline with no network.
pub struct Inertial(pub Architecture);

impl Predictor for Inertial {
    fn name(&self) -> String {
        "inertial, no network".into()
    }
    fn architecture(&self) -> &Architecture {
        &self.0
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        _: &[f32],
        _: &Boundary,
    ) -> Result<Step, LearnError> {
        let (p, v) = self.0.integrate(x, v);
        Ok(Step::plain(p, v))
    }
}

/// The inner predictor followed by [`BoundaryParticles::project_out`] at half a particle
/// radius, and v' = (x' − x)/dt (an opt-in safeguard, not DLF's method).
pub struct Projected<P>(pub P);

impl<P: Predictor> Predictor for Projected<P> {
    fn name(&self) -> String {
        format!("{} + boundary projection", self.0.name())
    }
    fn architecture(&self) -> &Architecture {
        self.0.architecture()
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        let a = self.0.architecture();
        let mut step = self.0.step(x, v, nu, b)?;
        b.particles
            .project_out(&mut step.positions, 0.5 * a.particle_radius);
        let inv_dt = 1.0 / a.dt;
        step.velocities = step
            .positions
            .iter()
            .zip(x)
            .map(|(p, q)| {
                [
                    (p[0] - q[0]) * inv_dt,
                    (p[1] - q[1]) * inv_dt,
                    (p[2] - q[2]) * inv_dt,
                ]
            })
            .collect();
        Ok(step)
    }
}

/// The inner predictor's update Ŷ = x' − x held to the PBD density and boundary
/// constraints: SolveDynamics (Algorithm 2, started from Ŷ, in the metric
/// Σ a_i‖Y_i − Ŷ_i‖² with the inner predictor's confidences, else a_i = 1), then UPDATE
/// (eq. 10), x' = x + Y, v' = Y/dt.
pub struct Constrained<P> {
    pub inner: P,
    pub config: SolverConfig,
}

impl<P: Predictor> Constrained<P> {
    /// Refuses a configuration that is out of range or made for another particle radius.
    pub fn new(inner: P, config: SolverConfig) -> Result<Self, LearnError> {
        config.validate()?;
        let r = inner.architecture().particle_radius;
        if (config.particle_radius - r).abs() > 1e-6 {
            return Err(LearnError::Radius {
                what: "constraint configuration".into(),
                found: config.particle_radius,
                expected: r,
            });
        }
        Ok(Self { inner, config })
    }
}

/// The CLI's name of a [`Method`].
pub fn method_name(m: Method) -> &'static str {
    match m {
        Method::Global => "global",
        Method::Jacobi => "jacobi",
    }
}

impl<P: Predictor> Predictor for Constrained<P> {
    fn name(&self) -> String {
        format!(
            "{} + constraint ({})",
            self.inner.name(),
            method_name(self.config.method)
        )
    }
    fn architecture(&self) -> &Architecture {
        self.inner.architecture()
    }
    fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        b: &Boundary,
    ) -> Result<Step, LearnError> {
        let mut guess = self.inner.step(x, v, nu, b)?;
        // A diverged guess is passed on as it is, for the rollout's divergence stop.
        if guess.positions.iter().flatten().any(|c| !c.is_finite()) {
            return Ok(guess);
        }
        let solver = b.energy_solver(&self.config)?;
        let xs: Vec<Vec3> = x.iter().map(|p| Vec3::from(*p)).collect();
        let y_hat: Vec<Vec3> = guess
            .positions
            .iter()
            .zip(&xs)
            .map(|(p, q)| Vec3::from(*p) - *q)
            .collect();
        let sol = solver.solve_dynamics_from(
            &xs,
            &y_hat,
            guess.confidence.as_deref(),
            guess.searched.take(),
        )?;
        let (xn, vn) = update(&xs, &sol.y, self.architecture().dt)?;
        Ok(Step {
            positions: xn.into_iter().map(Into::into).collect(),
            velocities: vn.into_iter().map(Into::into).collect(),
            confidence: guess.confidence,
            solve: Some(SolveStats {
                iterations: sol.iterations,
                converged: sol.converged,
            }),
            searched: None,
        })
    }
}
