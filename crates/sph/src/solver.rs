//! One DFSPH time step, following SPlisHSPlasH's `TimeStepDFSPH::step`:
//!
//! 1. neighbour search (fluid–fluid and fluid–boundary);
//! 2. densities and the DFSPH factor α (Bender & Koschier 2017, eq. 11);
//! 3. the divergence solve on v (making the velocity field divergence-free);
//! 4. non-pressure accelerations (gravity, viscosity) and the CFL time step;
//! 5. the density solve on v* (constant density);
//! 6. `x ← x + dt·v`.
//!
//! Boundaries are Akinci et al. 2012 particles: each has a volume `V_b = 1/Σ_k W_bk` over
//! its boundary neighbours, and contributes `ρ0_i V_b W_ib` to the density of fluid
//! particle i. Everything is scaled by a reference density (masses and densities are in
//! units of `rest_density`), which keeps the numbers near one in `f32`.

use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;
use rivulet_neighbors::{split_by_offsets, CellList, NeighborLists};

use crate::kernel::CubicSpline;
use crate::viscosity::ViscosityOperator;

/// Akinci et al. 2012 boundary volumes, V_b = 1 / Σ_k W(x_b − x_k) over the boundary
/// neighbours k of b, itself included, with the cell list of the boundary at the kernel's
/// support; `None` for an empty boundary.
pub fn boundary_volumes(boundary: &[Vec3], kernel: &CubicSpline) -> Option<(CellList, Vec<f32>)> {
    if boundary.is_empty() {
        return None;
    }
    let h = kernel.support_radius();
    let cells = CellList::new(boundary, h);
    let nb = cells.neighbors(boundary, h, true);
    let vol = (0..boundary.len())
        .into_par_iter()
        .map(|b| {
            let mut sum = kernel.w_zero();
            for &k in nb.of(b) {
                sum += kernel.w((boundary[b] - boundary[k as usize]).length());
            }
            1.0 / sum
        })
        .collect();
    Some((cells, vol))
}

/// Particles per rayon task in the pair loops.
const PARTICLE_CHUNK: usize = 256;

/// The fraction of last step's stiffness that warm-starts the solvers.
const WARM_START: f32 = 0.5;

/// How many times [`Dfsph::step_limited`] retakes a step that blew up (cold, then with
/// halved time steps).
pub const MAX_STEP_RETRIES: usize = 6;

/// What [`Dfsph::step_limited`] restores before retaking a step.
struct StepSnapshot {
    time: f64,
    steps: u64,
    dt: f32,
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    id: Vec<u32>,
    rho0: Vec<f32>,
    mass: Vec<f32>,
    nu: Vec<f32>,
    kappa_warm: Vec<f32>,
    kappa_v_warm: Vec<f32>,
    kappa_warm_dt: f32,
    kappa_v_warm_dt: f32,
}

/// How viscosity is integrated.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ViscosityMethod {
    /// No viscosity.
    None,
    /// Weiler 2018's operator, integrated explicitly (SPlisHSPlasH's "Standard").
    /// Cheap, but unstable for large `ν·dt/h²`.
    Explicit,
    /// Weiler 2018, implicit, solved by conjugate gradients. Stable for any viscosity.
    Implicit,
}

/// Solver settings. The defaults follow SPlisHSPlasH's DFSPH (maxError 0.05 %, maxErrorV
/// 0.1 %, at most 5 ms per step, Weiler 2018 viscosity, no surface tension), with the CFL
/// factor chosen by measurement; dataset scenes tighten them to the Liquid3D settings
/// (`rivulet_dataset::random_scene::liquid3d_settings`).
#[derive(Clone, Debug, PartialEq, serde::Deserialize, serde::Serialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverSettings {
    pub particle_radius: f32,
    /// Reference rest density (kg/m³) of particles that do not bring their own.
    pub rest_density: f32,
    pub gravity: [f32; 3],
    /// Density solver tolerance: average compression, in percent (SPlisHSPlasH maxError).
    pub max_error_pct: f32,
    /// Divergence solver tolerance, in percent per step (SPlisHSPlasH maxErrorV).
    pub max_error_v_pct: f32,
    pub max_iterations: usize,
    pub max_iterations_v: usize,
    pub divergence_solver: bool,
    /// dt = cfl_factor · 0.4 · 2r / max|v|. 1 by measurement: against 0.5 it halves the
    /// steps and lowers the share of jet particles on random scenes (`bench/fast_causes.py`),
    /// with a density error still below SPlisHSPlasH's at CFL 1 (`bench/solver_settings.py`).
    pub cfl_factor: f32,
    pub max_time_step: f32,
    pub min_time_step: f32,
    pub viscosity_method: ViscosityMethod,
    /// The implicit viscosity solve stops when its residual is this fraction of the initial
    /// one (the viscous velocity change).
    pub viscosity_tolerance: f32,
    pub viscosity_max_iterations: usize,
    /// A particle faster than this (m/s) is taken as a blow-up.
    pub max_speed: f32,
    /// Particle volume as a fraction of (2r)³. 1 gives rest density on a lattice of
    /// spacing 2r (the cubic kernel's lattice sum at h = 4r is 1 to 1e-4), as
    /// SPlisHSPlasH 2.19 does; older SPlisHSPlasH versions used 0.8 "to prevent pressure
    /// at the beginning of the simulation".
    pub particle_volume_factor: f32,
    /// Surface tension coefficient γ of Akinci et al. 2013 (0 = off; Liquid3D uses 0.2).
    pub surface_tension: f32,
}

impl Default for SolverSettings {
    fn default() -> Self {
        Self {
            particle_radius: 0.025,
            rest_density: 1000.0,
            gravity: [0.0, -9.81, 0.0],
            max_error_pct: 0.05,
            max_error_v_pct: 0.1,
            max_iterations: 100,
            max_iterations_v: 100,
            divergence_solver: true,
            cfl_factor: 1.0,
            max_time_step: 0.005,
            min_time_step: 1e-5,
            viscosity_method: ViscosityMethod::Implicit,
            viscosity_tolerance: 1e-2,
            viscosity_max_iterations: 100,
            max_speed: 200.0,
            particle_volume_factor: 1.0,
            surface_tension: 0.0,
        }
    }
}

impl SolverSettings {
    /// Checks that every setting is in range; the message names the setting.
    pub fn validate(&self) -> Result<(), String> {
        let positive = |name: &str, v: f32| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err(format!("{name} must be positive and finite, got {v}"))
            }
        };
        positive("particle_radius", self.particle_radius)?;
        positive("rest_density", self.rest_density)?;
        positive("max_error_pct", self.max_error_pct)?;
        positive("max_error_v_pct", self.max_error_v_pct)?;
        positive("cfl_factor", self.cfl_factor)?;
        positive("max_time_step", self.max_time_step)?;
        positive("min_time_step", self.min_time_step)?;
        positive("viscosity_tolerance", self.viscosity_tolerance)?;
        positive("max_speed", self.max_speed)?;
        positive("particle_volume_factor", self.particle_volume_factor)?;
        if !(self.surface_tension.is_finite() && self.surface_tension >= 0.0) {
            return Err(format!(
                "surface_tension must be non-negative and finite, got {}",
                self.surface_tension
            ));
        }
        if self.min_time_step > self.max_time_step {
            return Err("min_time_step exceeds max_time_step".into());
        }
        if self.gravity.iter().any(|g| !g.is_finite()) {
            return Err("gravity must be finite".into());
        }
        if self.max_iterations == 0 || self.max_iterations_v == 0 {
            return Err("max_iterations and max_iterations_v must be at least 1".into());
        }
        Ok(())
    }

    pub fn support_radius(&self) -> f32 {
        4.0 * self.particle_radius
    }

    /// The volume of one fluid particle, `particle_volume_factor · (2r)³`.
    pub fn particle_volume(&self) -> f32 {
        self.particle_volume_factor * (2.0 * self.particle_radius).powi(3)
    }
}

/// The initial fluid state. All vectors have one entry per particle.
#[derive(Clone, Debug, Default)]
pub struct FluidInit {
    pub positions: Vec<Vec3>,
    pub velocities: Vec<Vec3>,
    /// Rest density per particle (kg/m³).
    pub rest_density: Vec<f32>,
    /// Kinematic viscosity per particle (m²/s).
    pub viscosity: Vec<f32>,
}

/// Why the solver stopped.
#[derive(Debug, thiserror::Error)]
pub enum SolverError {
    #[error("invalid solver input: {0}")]
    Invalid(String),
    #[error("simulation blew up at t = {time:.4} s (step {step}): {reason}")]
    BlowUp {
        time: f64,
        step: u64,
        reason: String,
    },
}

/// What one step did.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStats {
    pub dt: f32,
    pub pressure_iterations: usize,
    pub divergence_iterations: usize,
    pub viscosity_iterations: usize,
    /// Mean of max(ρ/ρ0 − 1, 0) over particles at the start of the step.
    pub density_error_avg: f64,
    /// Max of max(ρ/ρ0 − 1, 0) over particles at the start of the step.
    pub density_error_max: f64,
    pub max_speed: f32,
    pub mean_neighbors: f64,
    /// How many times this step was retaken because it blew up (0 on a healthy step; see
    /// [`Dfsph::step_limited`]).
    pub retries: u32,
}

/// Everything that evolves in a [`Dfsph`], for checkpoints: restoring it with
/// [`Dfsph::restore`] continues the run exactly (bit for bit) where it stopped.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct SolverState {
    pub time: f64,
    pub steps: u64,
    pub dt: f32,
    pub x: Vec<[f32; 3]>,
    pub v: Vec<[f32; 3]>,
    pub id: Vec<u32>,
    /// Rest density over the reference density (`rest_density` of the settings).
    pub rest_density_scaled: Vec<f32>,
    pub viscosity: Vec<f32>,
    pub kappa_warm: Vec<f32>,
    pub kappa_v_warm: Vec<f32>,
    /// The time steps `kappa_warm` and `kappa_v_warm` were computed with (0: unknown, as
    /// in checkpoints written before they were recorded).
    #[serde(default)]
    pub kappa_warm_dt: f32,
    #[serde(default)]
    pub kappa_v_warm_dt: f32,
}

/// Wall time spent in each phase of the step, summed over steps (seconds).
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct PhaseTimes {
    pub neighbor_search: f64,
    pub density_and_factor: f64,
    pub divergence_solve: f64,
    pub non_pressure: f64,
    pub pressure_solve: f64,
    pub integration: f64,
}

/// The DFSPH solver state. Particles are kept in a locality order that changes over
/// time; [`Dfsph::ids`] maps them back to the order they were given in.
pub struct Dfsph {
    settings: SolverSettings,
    kernel: CubicSpline,
    time: f64,
    steps: u64,
    dt: f32,
    // Fluid, in locality order.
    x: Vec<Vec3>,
    v: Vec<Vec3>,
    id: Vec<u32>,
    /// Rest density / reference density.
    rho0: Vec<f32>,
    /// Mass / (reference density), i.e. `rho0 · V`.
    mass: Vec<f32>,
    nu: Vec<f32>,
    /// Density / reference density, at the start of the step.
    rho: Vec<f32>,
    alpha: Vec<f32>,
    /// Σ_b V_b ∇W_ib per particle (static boundary: the boundary sums reduce to this).
    grad_boundary: Vec<Vec3>,
    boundary_count: Vec<u32>,
    /// Warm starts: the stiffnesses κ and κv accumulated over the previous step's
    /// iterations, and the time steps they were computed with (see [`Dfsph::warm_start`]
    /// for how a change of time step is handled).
    kappa_warm: Vec<f32>,
    kappa_v_warm: Vec<f32>,
    kappa_warm_dt: f32,
    kappa_v_warm_dt: f32,
    // Boundary.
    boundary_x: Vec<Vec3>,
    boundary_volume: Vec<f32>,
    boundary_cells: Option<CellList>,
    // Per step pair data.
    fluid_pairs: NeighborLists,
    /// `m_j ∇W_ij` per fluid pair.
    pair_grad: Vec<Vec3>,
    any_viscosity: bool,
    /// Set while [`Dfsph::step_limited`] retakes a step that blew up: both solvers then
    /// start cold (no warm start).
    cold_start: bool,
    times: PhaseTimes,
}

impl Dfsph {
    /// Sets up the solver for `fluid` against static boundary particles `boundary`.
    pub fn new(
        settings: SolverSettings,
        fluid: FluidInit,
        boundary: &[Vec3],
    ) -> Result<Self, SolverError> {
        settings.validate().map_err(SolverError::Invalid)?;
        let n = fluid.positions.len();
        if n == 0 {
            return Err(SolverError::Invalid("no fluid particles".into()));
        }
        if fluid.velocities.len() != n
            || fluid.rest_density.len() != n
            || fluid.viscosity.len() != n
        {
            return Err(SolverError::Invalid(
                "fluid attribute arrays differ in length".into(),
            ));
        }
        let finite = |v: &Vec3| v.is_finite();
        if !fluid.positions.iter().all(finite) || !fluid.velocities.iter().all(finite) {
            return Err(SolverError::Invalid(
                "non-finite fluid position or velocity".into(),
            ));
        }
        if !boundary.iter().all(finite) {
            return Err(SolverError::Invalid("non-finite boundary position".into()));
        }
        if let Some(d) = fluid
            .rest_density
            .iter()
            .find(|d| !(d.is_finite() && **d > 0.0))
        {
            return Err(SolverError::Invalid(format!(
                "rest density must be positive, got {d}"
            )));
        }
        if let Some(nu) = fluid
            .viscosity
            .iter()
            .find(|d| !(d.is_finite() && **d >= 0.0))
        {
            return Err(SolverError::Invalid(format!(
                "viscosity must be non-negative, got {nu}"
            )));
        }
        let h = settings.support_radius();
        let kernel = CubicSpline::new(h);
        let volume = settings.particle_volume();
        let rho0: Vec<f32> = fluid
            .rest_density
            .iter()
            .map(|d| d / settings.rest_density)
            .collect();
        let mass = rho0.iter().map(|r| r * volume).collect();
        let any_viscosity = settings.viscosity_method != ViscosityMethod::None
            && fluid.viscosity.iter().any(|&nu| nu > 0.0);

        let (boundary_cells, boundary_volume) = match boundary_volumes(boundary, &kernel) {
            Some((cells, vol)) => (Some(cells), vol),
            None => (None, Vec::new()),
        };

        let solver = Self {
            kernel,
            time: 0.0,
            steps: 0,
            dt: settings
                .max_time_step
                .min(0.001)
                .max(settings.min_time_step),
            x: fluid.positions,
            v: fluid.velocities,
            id: (0..n as u32).collect(),
            rho0,
            mass,
            nu: fluid.viscosity,
            rho: vec![0.0; n],
            alpha: vec![0.0; n],
            grad_boundary: vec![Vec3::ZERO; n],
            boundary_count: vec![0; n],
            kappa_warm: vec![0.0; n],
            kappa_v_warm: vec![0.0; n],
            kappa_warm_dt: 0.0,
            kappa_v_warm_dt: 0.0,
            boundary_x: boundary.to_vec(),
            boundary_volume,
            boundary_cells,
            fluid_pairs: NeighborLists::default(),
            pair_grad: Vec::new(),
            any_viscosity,
            cold_start: false,
            settings,
            times: PhaseTimes::default(),
        };
        Ok(solver)
    }

    /// The evolving state, for a checkpoint.
    pub fn state(&self) -> SolverState {
        let arr = |v: &[Vec3]| v.iter().map(|p| p.to_array()).collect();
        SolverState {
            time: self.time,
            steps: self.steps,
            dt: self.dt,
            x: arr(&self.x),
            v: arr(&self.v),
            id: self.id.clone(),
            rest_density_scaled: self.rho0.clone(),
            viscosity: self.nu.clone(),
            kappa_warm: self.kappa_warm.clone(),
            kappa_v_warm: self.kappa_v_warm.clone(),
            kappa_warm_dt: self.kappa_warm_dt,
            kappa_v_warm_dt: self.kappa_v_warm_dt,
        }
    }

    /// A solver continuing from `state` (see [`Dfsph::state`]), with the same settings and
    /// boundary as the run that saved it.
    pub fn restore(
        settings: SolverSettings,
        state: SolverState,
        boundary: &[Vec3],
    ) -> Result<Self, SolverError> {
        let n = state.x.len();
        let lens = [
            state.v.len(),
            state.id.len(),
            state.rest_density_scaled.len(),
            state.viscosity.len(),
            state.kappa_warm.len(),
            state.kappa_v_warm.len(),
        ];
        if lens.iter().any(|&l| l != n) {
            return Err(SolverError::Invalid(
                "checkpoint arrays differ in length".into(),
            ));
        }
        let mut seen = vec![false; n];
        for &i in &state.id {
            if (i as usize) >= n || std::mem::replace(&mut seen[i as usize], true) {
                return Err(SolverError::Invalid(
                    "checkpoint particle ids are not a permutation".into(),
                ));
            }
        }
        if !(state.time.is_finite() && state.dt.is_finite() && state.dt > 0.0) {
            return Err(SolverError::Invalid(
                "checkpoint time or time step is not valid".into(),
            ));
        }
        let vec = |v: &[[f32; 3]]| v.iter().map(|p| Vec3::from(*p)).collect::<Vec<_>>();
        let reference = settings.rest_density;
        let mut solver = Self::new(
            settings,
            FluidInit {
                positions: vec(&state.x),
                velocities: vec(&state.v),
                rest_density: state
                    .rest_density_scaled
                    .iter()
                    .map(|r| r * reference)
                    .collect(),
                viscosity: state.viscosity,
            },
            boundary,
        )?;
        // Exactly the saved scaled densities (a round trip through kg/m³ may move an ulp).
        let volume = solver.settings.particle_volume();
        solver.mass = state
            .rest_density_scaled
            .iter()
            .map(|r| r * volume)
            .collect();
        solver.rho0 = state.rest_density_scaled;
        solver.time = state.time;
        solver.steps = state.steps;
        solver.dt = state.dt;
        solver.id = state.id;
        solver.kappa_warm = state.kappa_warm;
        solver.kappa_v_warm = state.kappa_v_warm;
        solver.kappa_warm_dt = state.kappa_warm_dt;
        solver.kappa_v_warm_dt = state.kappa_v_warm_dt;
        Ok(solver)
    }

    /// Time spent per phase so far.
    pub fn phase_times(&self) -> PhaseTimes {
        self.times
    }

    pub fn settings(&self) -> &SolverSettings {
        &self.settings
    }

    /// Simulated time in seconds.
    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn fluid_count(&self) -> usize {
        self.x.len()
    }

    pub fn boundary_count(&self) -> usize {
        self.boundary_x.len()
    }

    /// The boundary particle volumes V_b (Akinci 2012).
    pub fn boundary_volumes(&self) -> &[f32] {
        &self.boundary_volume
    }

    /// The original index of each particle, in the solver's current order.
    pub fn ids(&self) -> &[u32] {
        &self.id
    }

    /// Positions in the order the particles were given.
    pub fn positions(&self) -> Vec<Vec3> {
        self.in_original_order(&self.x)
    }

    /// Velocities in the order the particles were given.
    pub fn velocities(&self) -> Vec<Vec3> {
        self.in_original_order(&self.v)
    }

    /// Densities (kg/m³) at the start of the last step, in the order the particles were
    /// given. Zero before the first step.
    pub fn densities(&self) -> Vec<f32> {
        let scaled: Vec<f32> = self
            .rho
            .iter()
            .map(|r| r * self.settings.rest_density)
            .collect();
        self.in_original_order(&scaled)
    }

    fn in_original_order<T: Copy + Default>(&self, values: &[T]) -> Vec<T> {
        let mut out = vec![T::default(); values.len()];
        for (k, &i) in self.id.iter().enumerate() {
            out[i as usize] = values[k];
        }
        out
    }

    /// Puts the particles in the order `order` (the cell order of the neighbour search),
    /// so that neighbours are close in memory and the search scans contiguous runs.
    fn apply_order(&mut self, order: &[u32]) {
        if order.iter().enumerate().all(|(k, &i)| k as u32 == i) {
            return;
        }
        fn apply<T: Copy + Send + Sync>(v: &mut Vec<T>, order: &[u32]) {
            *v = order.par_iter().map(|&i| v[i as usize]).collect();
        }
        apply(&mut self.x, order);
        apply(&mut self.v, order);
        apply(&mut self.id, order);
        apply(&mut self.rho0, order);
        apply(&mut self.mass, order);
        apply(&mut self.nu, order);
        apply(&mut self.kappa_warm, order);
        apply(&mut self.kappa_v_warm, order);
    }

    /// Step 1–2: neighbours, densities, the DFSPH factor and the boundary sums.
    ///
    /// One pass over the pairs computes W and ∇W together, stores ∇W_ij for the solver
    /// iterations, and sums the density and the factor's denominator.
    fn compute_density_and_factor(&mut self) -> (f64, f64, f64) {
        let h = self.kernel.support_radius();
        let n = self.x.len();
        let t0 = Instant::now();
        // Particles are re-sorted into the search's cell order every step (cheap next to
        // the search, and it keeps every pair loop cache-friendly).
        let fluid_cells = CellList::new(&self.x, h);
        self.apply_order(fluid_cells.order());
        self.fluid_pairs = fluid_cells.self_neighbors(h);
        let boundary_pairs = self
            .boundary_cells
            .as_ref()
            .map(|c| c.neighbors_of_list(&fluid_cells, h));
        self.times.neighbor_search += t0.elapsed().as_secs_f64();
        let t1 = Instant::now();

        let kernel = self.kernel;
        let pairs = &self.fluid_pairs;
        let (x, mass, rho0) = (&self.x, &self.mass, &self.rho0);
        let (bx, bv) = (&self.boundary_x, &self.boundary_volume);
        let w0 = kernel.w_zero();
        self.pair_grad.resize(pairs.pair_count(), Vec3::ZERO);
        let pair_chunks = split_by_offsets(&pairs.offsets, &mut self.pair_grad, PARTICLE_CHUNK);
        let (err_sum, err_max) = self
            .rho
            .par_chunks_mut(PARTICLE_CHUNK)
            .zip(self.alpha.par_chunks_mut(PARTICLE_CHUNK))
            .zip(self.grad_boundary.par_chunks_mut(PARTICLE_CHUNK))
            .zip(self.boundary_count.par_chunks_mut(PARTICLE_CHUNK))
            .zip(pair_chunks.into_par_iter())
            .enumerate()
            .map(|(c, ((((rho, alpha), gb), bc), grads))| {
                let first = c * PARTICLE_CHUNK;
                let pair_base = pairs.offsets[first] as usize;
                let (mut err_sum, mut err_max) = (0.0f64, 0.0f64);
                for k in 0..rho.len() {
                    let i = first + k;
                    let xi = x[i];
                    // Boundary: Σ_b V_b W_ib and Σ_b V_b ∇W_ib (Akinci 2012).
                    let (mut wb, mut gbi, mut count) = (0.0f32, Vec3::ZERO, 0u32);
                    if let Some(nb) = &boundary_pairs {
                        for &b in nb.of(i) {
                            let (w, g) = kernel.w_and_grad(xi - bx[b as usize]);
                            let vb = bv[b as usize];
                            wb += vb * w;
                            gbi += g * vb;
                        }
                        count = nb.of(i).len() as u32;
                    }
                    let mut density = mass[i] * w0 + rho0[i] * wb;
                    let mut g = gbi * rho0[i];
                    let mut sum_sq = 0.0f32;
                    let (s, e) = (pairs.offsets[i] as usize, pairs.offsets[i + 1] as usize);
                    for p in s..e {
                        let j = pairs.indices[p] as usize;
                        let (w, gw) = kernel.w_and_grad(xi - x[j]);
                        let gj = gw * mass[j];
                        grads[p - pair_base] = gj;
                        density += mass[j] * w;
                        g += gj;
                        sum_sq += gj.length_squared();
                    }
                    rho[k] = density;
                    gb[k] = gbi;
                    bc[k] = count;
                    let denom = g.length_squared() + sum_sq;
                    // eq. 11 of Bender & Koschier 2017; α = 0 for isolated particles.
                    alpha[k] = if denom > 1e-6 { density / denom } else { 0.0 };
                    let err = ((density / rho0[i]) - 1.0).max(0.0) as f64;
                    err_sum += err;
                    err_max = err_max.max(err);
                }
                (err_sum, err_max)
            })
            // Collected in chunk order and summed sequentially: the result does not depend
            // on how rayon happened to split the work (deterministic for any thread count).
            .collect::<Vec<_>>()
            .into_iter()
            .fold((0.0f64, 0.0f64), |a, b| (a.0 + b.0, a.1.max(b.1)));
        self.times.density_and_factor += t1.elapsed().as_secs_f64();
        (err_sum / n as f64, err_max, self.fluid_pairs.mean_count())
    }

    /// The rate of density change Dρ/Dt (scaled) of every particle, from the current v.
    fn density_change(&self, out: &mut [f32]) {
        let pairs = &self.fluid_pairs;
        let (v, grad, gb, rho0) = (&self.v, &self.pair_grad, &self.grad_boundary, &self.rho0);
        out.par_iter_mut().enumerate().for_each(|(i, o)| {
            let vi = v[i];
            let mut d = rho0[i] * vi.dot(gb[i]);
            let range = pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize;
            for (&j, g) in pairs.indices[range.clone()].iter().zip(&grad[range]) {
                d += (vi - v[j as usize]).dot(*g);
            }
            *o = d;
        });
    }

    /// `v_i −= dt Σ_j m_j (κ_i/ρ_i + κ_j/ρ_j) ∇W_ij + dt ρ0_i (κ_i/ρ_i) Σ_b V_b ∇W_ib`
    /// (the stored pair gradients already carry m_j),
    /// where `k_i = κ_i/ρ_i` is given.
    fn apply_pressure(&mut self, k_over_rho: &[f32], dt: f32) {
        let pairs = &self.fluid_pairs;
        let (grad, gb, rho0) = (&self.pair_grad, &self.grad_boundary, &self.rho0);
        self.v.par_iter_mut().enumerate().for_each(|(i, vi)| {
            let ki = k_over_rho[i];
            let mut dv = gb[i] * (rho0[i] * ki);
            let range = pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize;
            for (&j, g) in pairs.indices[range.clone()].iter().zip(&grad[range]) {
                // Branch-free: most pairs have a non-zero sum, and a zero adds nothing.
                dv += *g * (ki + k_over_rho[j as usize]);
            }
            *vi -= dv * dt;
        });
    }

    /// Applies `WARM_START` of last step's accumulated stiffness `stored`, computed with
    /// the time step `stored_dt`, to the particles marked `active`, and returns the κ/ρ
    /// applied (the first iterate), the κ applied (the start of this step's accumulation)
    /// and whether any velocity changed.
    ///
    /// A change of time step between the two solves needs care either way. Re-applying κ
    /// as it is (κ carries the old step's 1/Δt, 1/Δt² for the density solve) makes the
    /// warm start's velocity change Δt·κ grow with Δt_new/Δt_old: when the CFL step jumped
    /// 6.6× (a fast particle stopped at a wall: random scene 0 of seed 0 at t = 1.008 s),
    /// it threw that particle out at 260 m/s. SPlisHSPlasH's `TimeStepDFSPH` stores κ·Δt²
    /// and κv·Δt instead and divides by the new step, which re-applies the same
    /// displacement; but then the velocity change grows like (Δt_old/Δt_new)² when the
    /// step shrinks, and on the initial lattice of the hydrostatic test (5 ms, then 1.9 ms,
    /// then 0.5 ms) that feeds back into ever smaller steps and blows up at step 4. So κ
    /// is scaled by min(1, Δt_old/Δt_new): the warm start never applies a larger velocity
    /// change than the previous step's stiffness did, and a steady pressure (hydrostatic,
    /// constant Δt) is re-applied unchanged.
    fn warm_start(
        &mut self,
        stored: &[f32],
        stored_dt: f32,
        active: &[bool],
        dt: f32,
    ) -> (Vec<f32>, Vec<f32>, bool) {
        let n = active.len();
        if self.cold_start || stored.len() != n {
            return (vec![0.0; n], vec![0.0; n], false);
        }
        let scale = if stored_dt > 0.0 {
            WARM_START * (stored_dt / dt).min(1.0)
        } else {
            WARM_START
        };
        let rho = &self.rho;
        let k: Vec<f32> = (0..n)
            .into_par_iter()
            .map(|i| {
                if active[i] {
                    scale * stored[i] / rho[i]
                } else {
                    0.0
                }
            })
            .collect();
        let applied = k.par_iter().any(|&x| x != 0.0);
        if applied {
            self.apply_pressure(&k, dt);
        }
        let acc = k
            .par_iter()
            .zip(self.rho.par_iter())
            .map(|(k, r)| k * r)
            .collect();
        (k, acc, applied)
    }

    /// Step 3: make the velocity field divergence-free (DFSPH's divergence solver).
    fn divergence_solve(&mut self, dt: f32) -> usize {
        let n = self.x.len();
        let mut d = vec![0.0f32; n];
        // Particles with fewer than 20 neighbours are not corrected, as in SPlisHSPlasH:
        // near a free surface the estimate of Dρ/Dt is unreliable.
        let corrected: Vec<bool> = (0..n)
            .into_par_iter()
            .map(|i| self.fluid_pairs.of(i).len() + (self.boundary_count[i] as usize) >= 20)
            .collect();
        // Warm start with a fraction of last step's accumulated stiffness, only where the
        // density is increasing (Dρ/Dt > 0), as SPlisHSPlasH's warmstartDivergenceSolve: a
        // particle that the last step stopped at a wall is not pushed again.
        self.density_change(&mut d);
        let active: Vec<bool> = (0..n)
            .into_par_iter()
            .map(|i| corrected[i] && d[i] > 0.0)
            .collect();
        let warm = std::mem::take(&mut self.kappa_v_warm);
        let (mut k, mut acc, applied) = self.warm_start(&warm, self.kappa_v_warm_dt, &active, dt);
        // `d` is still current when the warm start changed no velocity.
        let mut d_current = !applied;
        let eta = self.settings.max_error_v_pct as f64 * 0.01;
        let mut iterations = 0;
        loop {
            if !d_current {
                self.density_change(&mut d);
            }
            d_current = false;
            let (alpha, rho, rho0) = (&self.alpha, &self.rho, &self.rho0);
            let err: f64 = k
                .par_iter_mut()
                .zip(acc.par_iter_mut())
                .enumerate()
                .map(|(i, (ki, acc_i))| {
                    let di = if corrected[i] { d[i].max(0.0) } else { 0.0 };
                    // κv_i = (Dρ/Dt) α_i / dt, kept as κv_i/ρ_i.
                    let kv = di * alpha[i] / dt;
                    *ki = kv / rho[i];
                    *acc_i += kv;
                    (di / rho0[i]) as f64
                })
                .collect::<Vec<f64>>()
                .iter()
                .sum::<f64>()
                / n as f64
                * dt as f64;
            if (err <= eta && iterations >= 1) || iterations >= self.settings.max_iterations_v {
                break;
            }
            self.apply_pressure(&k, dt);
            iterations += 1;
        }
        self.kappa_v_warm = acc;
        self.kappa_v_warm_dt = dt;
        iterations
    }

    /// Step 5: the constant-density solve on the predicted velocities.
    fn pressure_solve(&mut self, dt: f32) -> usize {
        let n = self.x.len();
        let inv_dt2 = 1.0 / (dt * dt);
        let mut d = vec![0.0f32; n];
        // Warm start with a fraction of last step's accumulated stiffness, and only where
        // the particle is predicted to be compressed: re-applying a transient pressure
        // after the compression it answered is gone pumps energy in.
        self.density_change(&mut d);
        let active: Vec<bool> = (0..n)
            .into_par_iter()
            .map(|i| self.rho[i] + dt * d[i] > self.rho0[i])
            .collect();
        let warm = std::mem::take(&mut self.kappa_warm);
        let (mut k, mut acc, applied) = self.warm_start(&warm, self.kappa_warm_dt, &active, dt);
        let eta = self.settings.max_error_pct as f64 * 0.01;
        let mut iterations = 0;
        // `d` is still current when the warm start changed no velocity.
        let mut d_current = !applied;
        loop {
            if !d_current {
                self.density_change(&mut d);
            }
            d_current = false;
            let (alpha, rho, rho0) = (&self.alpha, &self.rho, &self.rho0);
            let err: f64 = k
                .par_iter_mut()
                .zip(acc.par_iter_mut())
                .enumerate()
                .map(|(i, (ki, acc_i))| {
                    // Predicted density, clamped below at rest density: a free surface is
                    // not pulled together (unilateral constraint).
                    let predicted = (rho[i] + dt * d[i]).max(rho0[i]);
                    let residual = predicted - rho0[i];
                    let kappa = residual * alpha[i] * inv_dt2;
                    *ki = kappa / rho[i];
                    *acc_i += kappa;
                    (residual / rho0[i]) as f64
                })
                .collect::<Vec<f64>>()
                .iter()
                .sum::<f64>()
                / n as f64;
            if (err <= eta && iterations >= 2) || iterations >= self.settings.max_iterations {
                break;
            }
            self.apply_pressure(&k, dt);
            iterations += 1;
        }
        // κ accumulates pressure, never tension.
        self.kappa_warm = acc.into_par_iter().map(|a| a.max(0.0)).collect();
        self.kappa_warm_dt = dt;
        iterations
    }

    /// Adds the surface tension acceleration of Akinci et al. 2013 ("Versatile surface
    /// tension and adhesion for SPH fluids", eq. 1–4; SPlisHSPlasH's
    /// `SurfaceTension_Akinci2013`): cohesion `−γ m_j C(r) x̂_ij` and curvature
    /// `−γ (n_i − n_j)`, both scaled by `K_ij = 2ρ0/(ρ_i + ρ_j)`, with the surface normal
    /// `n_i = h Σ_j (m_j/ρ_j) ∇W_ij`. Fluid–boundary adhesion is not included.
    fn add_surface_tension(&self, accel: &mut [Vec3]) {
        let h = self.kernel.support_radius();
        let gamma = self.settings.surface_tension;
        let rho_ref = self.settings.rest_density;
        let pairs = &self.fluid_pairs;
        let (x, mass, rho, rho0, grad) =
            (&self.x, &self.mass, &self.rho, &self.rho0, &self.pair_grad);
        // The stored pair gradient is m_j ∇W_ij in units of the reference density, so
        // m_j/ρ_j ∇W_ij = grad/ρ_j (both scaled alike).
        let normals: Vec<Vec3> = (0..x.len())
            .into_par_iter()
            .map(|i| {
                let range = pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize;
                let mut n = Vec3::ZERO;
                for (&j, g) in pairs.indices[range.clone()].iter().zip(&grad[range]) {
                    n += *g / rho[j as usize];
                }
                n * h
            })
            .collect();
        // C(r) of eq. 2.
        let c_norm = 32.0 / (std::f32::consts::PI * h.powi(9));
        let h6 = h.powi(6);
        let cohesion = |r: f32| {
            if r <= 0.0 || r > h {
                0.0
            } else {
                let a = (h - r).powi(3) * r.powi(3);
                c_norm * if 2.0 * r > h { a } else { 2.0 * a - h6 / 64.0 }
            }
        };
        accel.par_iter_mut().enumerate().for_each(|(i, a)| {
            let range = pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize;
            let mut acc = Vec3::ZERO;
            for &j in &pairs.indices[range] {
                let j = j as usize;
                let d = x[i] - x[j];
                let r = d.length();
                if r < 1e-9 {
                    continue;
                }
                let k_ij = (rho0[i] + rho0[j]) / (rho[i] + rho[j]);
                let m_j = mass[j] * rho_ref;
                acc -= (d * (m_j * cohesion(r) / r) + (normals[i] - normals[j])) * (gamma * k_ij);
            }
            *a += acc;
        });
    }

    /// Adds Weiler's viscous acceleration `ν ∇²v` to `accel`, in one pass over the pairs
    /// (the explicit method; the implicit one needs the per-pair β of
    /// [`Dfsph::viscosity_beta`] for its CG iterations).
    fn add_explicit_viscosity(&self, accel: &mut [Vec3]) {
        let h2 = self.kernel.support_radius().powi(2);
        let pairs = &self.fluid_pairs;
        let (x, v, nu, mass, rho, grad) = (
            &self.x,
            &self.v,
            &self.nu,
            &self.mass,
            &self.rho,
            &self.pair_grad,
        );
        accel.par_iter_mut().enumerate().for_each(|(i, a)| {
            let (xi, vi) = (x[i], v[i]);
            let vol_i = mass[i] / rho[i];
            let mut lap = Vec3::ZERO;
            let range = pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize;
            for (&j, g) in pairs.indices[range.clone()].iter().zip(&grad[range]) {
                let j = j as usize;
                let d = xi - x[j];
                let vol = 0.5 * (vol_i + mass[j] / rho[j]);
                let nu_ij = 0.5 * (nu[i] + nu[j]);
                // 2(d + 2) = 10 in 3D; g carries m_j.
                let c = 10.0 * nu_ij * vol / mass[j] * (vi - v[j]).dot(d)
                    / (d.length_squared() + 0.01 * h2);
                lap += *g * c;
            }
            *a += lap;
        });
    }

    /// The viscosity operator's per-pair coefficients (see [`crate::viscosity`]). The
    /// pair direction is the stored `m_j ∇W_ij = m_j x_ij W'/r`, so Weiler's pair term
    /// `c_ij (v_ij·x_ij) ∇W_ij` becomes `β_ij (v_ij·d_ij) d_ij` with β_ij = c_ij r / (W' m_j²).
    fn viscosity_beta(&self) -> Vec<f32> {
        let h = self.kernel.support_radius();
        let kernel = self.kernel;
        let pairs = &self.fluid_pairs;
        let (x, nu, mass, rho) = (&self.x, &self.nu, &self.mass, &self.rho);
        let mut beta = vec![0.0f32; pairs.pair_count()];
        let chunks = split_by_offsets(&pairs.offsets, &mut beta, PARTICLE_CHUNK);
        chunks.into_par_iter().enumerate().for_each(|(c, out)| {
            let first = c * PARTICLE_CHUNK;
            let last = (first + PARTICLE_CHUNK).min(x.len());
            let base = pairs.offsets[first] as usize;
            for i in first..last {
                for p in pairs.offsets[i] as usize..pairs.offsets[i + 1] as usize {
                    let j = pairs.indices[p] as usize;
                    let r2 = (x[i] - x[j]).length_squared();
                    let r = r2.sqrt();
                    let dwdr = kernel.dw_dr(r);
                    out[p - base] = if r < 1e-9 || dwdr == 0.0 {
                        0.0
                    } else {
                        let vol = 0.5 * (mass[i] / rho[i] + mass[j] / rho[j]);
                        let nu_ij = 0.5 * (nu[i] + nu[j]);
                        // 2(d + 2) = 10 in 3D; the stored direction is m_j ∇W_ij.
                        10.0 * nu_ij * vol / (r2 + 0.01 * h * h) * r / (dwdr * mass[j] * mass[j])
                    };
                }
            }
        });
        beta
    }

    /// Advances one adaptive time step.
    pub fn step(&mut self) -> Result<StepStats, SolverError> {
        self.step_limited(f32::INFINITY)
    }

    /// Advances one adaptive time step of at most `limit` seconds (used to land exactly on
    /// frame times).
    ///
    /// A step that would blow up (a particle above `max_speed`, or a NaN) is retaken from
    /// the same state, at most [`MAX_STEP_RETRIES`] times: first with both solvers started
    /// cold, then also with half the time step that failed each time (not below
    /// `min_time_step`). [`StepStats::retries`] counts the retakes.
    ///
    /// This is the last line of defence: the warm starts no longer amplify a change of
    /// time step (see [`Dfsph::warm_start`]), and a warm start is only an accelerator
    /// (Bender & Koschier 2017, §4.4): the solvers converge to the same tolerance without
    /// it, so a cold retake is still a DFSPH step. A healthy step runs exactly once (the
    /// snapshot is only read back after a failure).
    pub fn step_limited(&mut self, limit: f32) -> Result<StepStats, SolverError> {
        let snapshot = self.snapshot();
        let mut limit = limit;
        let mut retries = 0u32;
        loop {
            let result = self.try_step(limit);
            self.cold_start = false;
            match result {
                Ok(mut stats) => {
                    stats.retries = retries;
                    return Ok(stats);
                }
                Err(SolverError::BlowUp { time, step, reason }) => {
                    // The first retake keeps the time step; later ones halve it.
                    let next = if retries == 0 { limit } else { 0.5 * self.dt };
                    if retries as usize >= MAX_STEP_RETRIES || next < self.settings.min_time_step {
                        let reason = if retries > 0 {
                            format!("{reason} (after {retries} retakes of the step)")
                        } else {
                            reason
                        };
                        return Err(SolverError::BlowUp { time, step, reason });
                    }
                    self.restore_snapshot(&snapshot);
                    self.cold_start = true;
                    limit = next;
                    retries += 1;
                }
                Err(e) => return Err(e),
            }
        }
    }

    /// The state a step starts from and changes (everything else is recomputed from it
    /// at the start of a step).
    fn snapshot(&self) -> StepSnapshot {
        StepSnapshot {
            time: self.time,
            steps: self.steps,
            dt: self.dt,
            x: self.x.clone(),
            v: self.v.clone(),
            id: self.id.clone(),
            rho0: self.rho0.clone(),
            mass: self.mass.clone(),
            nu: self.nu.clone(),
            kappa_warm: self.kappa_warm.clone(),
            kappa_v_warm: self.kappa_v_warm.clone(),
            kappa_warm_dt: self.kappa_warm_dt,
            kappa_v_warm_dt: self.kappa_v_warm_dt,
        }
    }

    fn restore_snapshot(&mut self, s: &StepSnapshot) {
        self.time = s.time;
        self.steps = s.steps;
        self.dt = s.dt;
        self.x.clone_from(&s.x);
        self.v.clone_from(&s.v);
        self.id.clone_from(&s.id);
        self.rho0.clone_from(&s.rho0);
        self.mass.clone_from(&s.mass);
        self.nu.clone_from(&s.nu);
        self.kappa_warm.clone_from(&s.kappa_warm);
        self.kappa_v_warm.clone_from(&s.kappa_v_warm);
        self.kappa_warm_dt = s.kappa_warm_dt;
        self.kappa_v_warm_dt = s.kappa_v_warm_dt;
    }

    /// One attempt at a step of at most `limit` seconds.
    fn try_step(&mut self, limit: f32) -> Result<StepStats, SolverError> {
        let (density_error_avg, density_error_max, mean_neighbors) =
            self.compute_density_and_factor();
        let mut stats = StepStats {
            density_error_avg,
            density_error_max,
            mean_neighbors,
            ..Default::default()
        };

        let t0 = Instant::now();
        if self.settings.divergence_solver {
            stats.divergence_iterations = self.divergence_solve(self.dt);
        }
        let t1 = Instant::now();
        self.times.divergence_solve += (t1 - t0).as_secs_f64();

        // Non-pressure accelerations and the CFL step (SPlisHSPlasH's cflMethod 1:
        // dt = cfl · 0.4 · 2r / max |v + a·dt|).
        let g = Vec3::from(self.settings.gravity);
        let prev_dt = self.dt;
        let mut visc_op = None;
        let mut accel = vec![g; self.x.len()];
        if self.any_viscosity {
            if self.settings.viscosity_method == ViscosityMethod::Explicit {
                self.add_explicit_viscosity(&mut accel);
            } else {
                visc_op = Some(self.viscosity_beta());
            }
        }
        if self.settings.surface_tension > 0.0 {
            self.add_surface_tension(&mut accel);
        }
        let max_v2 = self
            .v
            .par_iter()
            .zip(accel.par_iter())
            .map(|(v, a)| (*v + *a * prev_dt).length_squared())
            .reduce(|| 0.0f32, f32::max);
        let diameter = 2.0 * self.settings.particle_radius;
        let mut dt = if max_v2 > 1e-12 {
            self.settings.cfl_factor * 0.4 * diameter / max_v2.sqrt()
        } else {
            self.settings.max_time_step
        };
        dt = dt.clamp(self.settings.min_time_step, self.settings.max_time_step);
        // Land on `limit` without a sliver of a step: a tiny dt turns the density solver's
        // remaining error into a huge velocity correction (Δv ∝ error/dt). Take the rest
        // when it fits, half of it when up to two steps remain.
        if limit <= dt {
            dt = limit;
        } else if limit < 2.0 * dt {
            dt = 0.5 * limit;
        }
        self.dt = dt;
        self.v
            .par_iter_mut()
            .zip(accel.par_iter())
            .for_each(|(v, a)| *v += *a * dt);
        if let (Some(beta), ViscosityMethod::Implicit) = (&visc_op, self.settings.viscosity_method)
        {
            let op = ViscosityOperator {
                offsets: &self.fluid_pairs.offsets,
                indices: &self.fluid_pairs.indices,
                directions: &self.pair_grad,
                beta,
            };
            let rhs = self.v.clone();
            stats.viscosity_iterations = op.solve_implicit(
                dt,
                &rhs,
                &mut self.v,
                self.settings.viscosity_tolerance,
                self.settings.viscosity_max_iterations,
            );
        }

        let t2 = Instant::now();
        self.times.non_pressure += (t2 - t1).as_secs_f64();
        stats.pressure_iterations = self.pressure_solve(dt);
        let t3 = Instant::now();
        self.times.pressure_solve += (t3 - t2).as_secs_f64();

        self.x
            .par_iter_mut()
            .zip(self.v.par_iter())
            .for_each(|(x, v)| *x += *v * dt);
        self.time += dt as f64;
        self.steps += 1;
        stats.dt = dt;

        let (max_speed2, bad) = self
            .v
            .par_iter()
            .zip(self.x.par_iter())
            .map(|(v, x)| (v.length_squared(), !(v.is_finite() && x.is_finite())))
            .reduce(|| (0.0, false), |a, b| (a.0.max(b.0), a.1 || b.1));
        stats.max_speed = max_speed2.sqrt();
        self.times.integration += t3.elapsed().as_secs_f64();
        if bad {
            return Err(SolverError::BlowUp {
                time: self.time,
                step: self.steps,
                reason: "a position or velocity became NaN or infinite".into(),
            });
        }
        if stats.max_speed > self.settings.max_speed {
            return Err(SolverError::BlowUp {
                time: self.time,
                step: self.steps,
                reason: format!(
                    "a particle reached {:.1} m/s, above max_speed = {} m/s",
                    stats.max_speed, self.settings.max_speed
                ),
            });
        }
        Ok(stats)
    }
}
