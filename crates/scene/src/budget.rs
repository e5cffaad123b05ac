//! The particle budget and the sensible ranges of a scene.
//!
//! A scene's particle count is estimated from its solids' areas and its fluid bodies'
//! volumes before anything is sampled, and a scene above the limit is refused with the
//! estimate in the message: a 1 m box at r = 0.1 mm is ~10¹¹ particles, which would exhaust
//! memory long before sampling ended.

use rivulet_geometry::surface_sample_count;

use crate::{Scene, SceneError};

/// The default particle limit (fluid and boundary together): about 4 GiB of solver state.
pub const DEFAULT_PARTICLE_LIMIT: u64 = 20_000_000;

/// The largest number of frames a scene may ask for (duration × fps).
pub const MAX_FRAMES: f64 = 1e7;

/// How many particles a scene will sample, estimated before sampling.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ParticleEstimate {
    /// Σ volume / (2r)³ over the fluid bodies (before removing those inside solids).
    pub fluid: f64,
    /// Σ of the boundary sampler's count over every solid surface.
    pub boundary: f64,
}

impl ParticleEstimate {
    pub fn total(&self) -> f64 {
        self.fluid + self.boundary
    }
}

impl Scene {
    /// The particle limit this scene is built under: `particle_limit`, or
    /// [`DEFAULT_PARTICLE_LIMIT`].
    pub fn effective_particle_limit(&self) -> u64 {
        self.particle_limit.unwrap_or(DEFAULT_PARTICLE_LIMIT)
    }

    /// Estimates the particle count from the shapes alone (meshes are read, nothing is
    /// sampled).
    pub fn estimate_particles(&self) -> Result<ParticleEstimate, SceneError> {
        let r = self.solver.particle_radius;
        let (meshes, _) = self.meshes()?;
        let boundary = meshes
            .iter()
            .map(|(_, m)| surface_sample_count(m.area() as f64, r) as f64)
            .sum();
        let cell = (2.0 * r as f64).powi(3);
        let mut fluid = 0.0;
        for (i, f) in self.fluids.iter().enumerate() {
            let what = format!("fluid[{i}]");
            let volume = if f.shape.mesh.is_some() {
                let (min, max) = self.shape_mesh(&what, &f.shape, &f.transform)?.aabb();
                let e = (max - min).as_dvec3();
                e.x * e.y * e.z
            } else {
                self.primitive_scaled(&what, &f.shape, f.transform.scale)?
                    .volume() as f64
            };
            fluid += volume / cell;
        }
        Ok(ParticleEstimate { fluid, boundary })
    }

    /// Refuses a scene whose estimated particle count exceeds its limit.
    pub fn check_particle_budget(&self) -> Result<ParticleEstimate, SceneError> {
        let e = self.estimate_particles()?;
        let limit = self.effective_particle_limit();
        // Written so that a NaN estimate would be refused too.
        let within = e.total() <= limit as f64;
        if !within {
            return Err(self.invalid(
                "[solver]",
                format!(
                    "about {:.3e} particles ({:.3e} fluid, {:.3e} boundary) at particle_radius {} m, above the limit of {limit}; raise the particle radius, or the limit with --max-particles",
                    e.total(),
                    e.fluid,
                    e.boundary,
                    self.solver.particle_radius
                ),
            ));
        }
        Ok(e)
    }

    /// Refuses numbers that parse but no simulation of this kind can mean, with the range.
    pub(crate) fn check_ranges(&self) -> Result<(), SceneError> {
        let duration = self.duration.unwrap_or(0.0);
        if duration > 1e6 {
            return Err(self.invalid(
                "duration",
                format!("{duration:e} s is out of range (0 to 1e6 s)"),
            ));
        }
        if self.fps > 1e4 {
            return Err(self.invalid(
                "fps",
                format!(
                    "{:e} is out of range (0 to 10,000 frames per second)",
                    self.fps
                ),
            ));
        }
        let frames = duration * self.fps;
        if frames > MAX_FRAMES {
            return Err(self.invalid(
                "duration",
                format!("duration × fps = {frames:.3e} frames, above the limit of {MAX_FRAMES:e}"),
            ));
        }
        let r = self.solver.particle_radius;
        if !(1e-5..=10.0).contains(&r) {
            return Err(self.invalid(
                "[solver]",
                format!("particle_radius {r} m is out of range (1e-5 to 10 m)"),
            ));
        }
        let far = |v: &[f32; 3]| v.iter().any(|c| c.abs() > 1e6);
        for (i, f) in self.fluids.iter().enumerate() {
            let what = format!("fluid[{i}]");
            if far(&f.transform.position) || f.transform.scale > 1e6 {
                return Err(self.invalid(&what, "position and scale must stay within 1e6 m"));
            }
            if far(&f.velocity) || f.velocity.iter().any(|c| c.abs() > 1e4) {
                return Err(self.invalid(&what, "velocity is out of range (within 1e4 m/s)"));
            }
            if !(1e-3..=1e6).contains(&f.density) {
                return Err(self.invalid(
                    &what,
                    format!("density {} is out of range (1e-3 to 1e6 kg/m³)", f.density),
                ));
            }
            if f.viscosity > 1e6 {
                return Err(self.invalid(
                    &what,
                    format!("viscosity {} is out of range (0 to 1e6 m²/s)", f.viscosity),
                ));
            }
        }
        for (i, o) in self.obstacles.iter().enumerate() {
            if far(&o.transform.position) || o.transform.scale > 1e6 {
                return Err(self.invalid(
                    format!("obstacle[{i}]"),
                    "position and scale must stay within 1e6 m",
                ));
            }
        }
        if let (Some(min), Some(max)) = (self.container.min, self.container.max) {
            if far(&min) || far(&max) {
                return Err(self.invalid("[container]", "`min` and `max` must stay within 1e6 m"));
            }
        }
        Ok(())
    }
}
