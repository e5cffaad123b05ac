//! `rivulet predict`: a rollout of the network (and its variants) from initial particles in
//! a scene, written frame by frame, with a summary.

use std::path::{Path, PathBuf};
use std::time::Instant;

use glam::Vec3;
use rivulet_cconv::eval::{DensityProbe, Solids};
use rivulet_energy::{Method, SolverConfig};
use rivulet_particles::{FrameFormat, FrameWriter, ParticleSet};
use rivulet_scene::Scene;
use serde::Serialize;

use crate::eval::{refuse_second_solve, DensityErrors};
use crate::models::{self, LoadedModel};
use crate::rollout::{rollout, Rollout};
use crate::{
    constraint_config, file_error, method_name, Boundary, Constrained, LearnError, Predictor,
    Projected,
};

/// What `rivulet predict` predicts.
pub struct PredictOptions {
    /// A model file, or `default` for the shipped model.
    pub model: String,
    /// Initial particles with velocities; default: the scene's own fluid bodies.
    pub init: Option<PathBuf>,
    pub frames: usize,
    /// After each step, push particles out of the solids ([`Projected`]).
    pub project_boundary: bool,
    /// After each step, the constraint solve ([`Constrained`]), with this method (none: the
    /// configuration's).
    pub constrain: bool,
    pub method: Option<Method>,
    pub constraint_config: Option<PathBuf>,
    /// Stop when a particle gets faster than this (m/s).
    pub max_speed: f32,
    /// The network alone: an energy model without its own constraint solve (the CConv
    /// baseline of the same weights). No effect on a CConv model.
    pub network_only: bool,
}

/// A checked prediction, ready to run: nothing has been written yet.
pub struct Prediction {
    options: PredictOptions,
    model: LoadedModel,
    scene_name: String,
    solids: Solids,
    boundary: Boundary,
    constraint: Option<SolverConfig>,
    x0: Vec<[f32; 3]>,
    v0: Vec<[f32; 3]>,
    viscosity: Vec<f32>,
    init_name: String,
}

/// `summary.json` of a prediction.
#[derive(Clone, Debug, Serialize)]
pub struct PredictSummary {
    pub model: String,
    pub scene: String,
    pub init: String,
    pub particles: usize,
    pub boundary_particles: usize,
    pub frames: usize,
    pub dt: f32,
    pub penetrations: usize,
    pub project_boundary: bool,
    /// The constraint solve's method, if any (`--constrain`, or an energy model's own).
    pub constrain: Option<String>,
    pub solve_iterations_per_step: f64,
    /// Steps whose solve stopped at N_max above c_threshold (the best iterate was taken).
    pub unconverged_solves: usize,
    /// max(ρ/ρ0 − 1, 0) over the predicted particle-frames (as `rivulet eval`), in %.
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    pub ms_per_step: f64,
    pub wall_s: f64,
    pub status: String,
}

impl Prediction {
    /// Loads the model and the initial state and checks them against `scene`.
    pub fn prepare(options: PredictOptions, scene: &Scene) -> Result<Self, LearnError> {
        if !(options.max_speed.is_finite() && options.max_speed > 0.0) {
            return Err(LearnError::Invalid(format!(
                "--max-speed must be a positive number of m/s, got {}",
                options.max_speed
            )));
        }
        let model = models::load(&options.model)?;
        refuse_second_solve(&model, options.constrain)?;
        let arch = model.architecture().clone();
        if (scene.solver.particle_radius - arch.particle_radius).abs() > 1e-6 {
            return Err(LearnError::Radius {
                what: scene.source.display().to_string(),
                found: scene.solver.particle_radius,
                expected: arch.particle_radius,
            });
        }
        let built = scene.build_boundary()?;
        let (x0, v0, viscosity, init_name) = match &options.init {
            Some(path) => {
                let set = rivulet_particles::read_particles(path)?;
                let v = set.velocities.clone().ok_or_else(|| {
                    file_error(
                        path,
                        "no velocities (the initial state needs vertex properties vx vy vz)",
                    )
                })?;
                if set.is_empty() {
                    return Err(file_error(path, "no particles"));
                }
                let nu = set.viscosity.clone().unwrap_or_else(|| {
                    vec![scene.fluids.first().map_or(0.01, |f| f.viscosity); set.len()]
                });
                (set.positions, v, nu, path.display().to_string())
            }
            None => {
                let f = scene.build()?.fluid;
                (
                    f.positions.iter().map(|p| (*p).into()).collect(),
                    f.velocities.iter().map(|p| (*p).into()).collect(),
                    f.viscosity.clone(),
                    format!("{} (its fluid bodies)", scene.source.display()),
                )
            }
        };
        let pts: Vec<Vec3> = x0.iter().map(|p| Vec3::from(*p)).collect();
        let outside = built.count_penetrations(&pts);
        if outside > 0 {
            return Err(LearnError::Outside {
                what: init_name,
                outside,
                total: x0.len(),
            });
        }
        let boundary = Boundary::new(
            built
                .boundary
                .positions
                .iter()
                .map(|p| (*p).into())
                .collect(),
            built.boundary.normals.iter().map(|p| (*p).into()).collect(),
            &arch,
        );
        let constraint = if options.constrain {
            let c = constraint_config(options.constraint_config.as_deref(), options.method)?;
            // Refuses a configuration for another particle radius before anything is written.
            Constrained::new(model.net(), c.clone())?;
            Some(c)
        } else {
            None
        };
        Ok(Self {
            options,
            model,
            scene_name: scene.name.clone(),
            solids: Solids::Scene(Box::new(built)),
            boundary,
            constraint,
            x0,
            v0,
            viscosity,
            init_name,
        })
    }

    /// The predictor: the network, then the projection, then the constraint solve, as
    /// asked.
    fn predictor(&self) -> Result<Box<dyn Predictor + '_>, LearnError> {
        let m: &dyn Predictor = if self.options.network_only {
            self.model.net()
        } else {
            &self.model
        };
        let base: Box<dyn Predictor + '_> = if self.options.project_boundary {
            Box::new(Projected(m))
        } else {
            Box::new(m)
        };
        Ok(match &self.constraint {
            Some(c) => Box::new(Constrained::new(base, c.clone())?),
            None => base,
        })
    }

    /// Runs the rollout into the prepared folder `out`, writing frame 0 and every predicted
    /// frame and `summary.json`; `progress(frame, penetrations so far)` after each frame.
    /// A diverged rollout writes its summary and returns [`LearnError::Stopped`].
    pub fn run(
        &self,
        out: &Path,
        format: FrameFormat,
        mut progress: impl FnMut(usize, usize),
    ) -> Result<PredictSummary, LearnError> {
        // Marks the folder as a rivulet run from the start, so that --force can replace an
        // interrupted prediction.
        let summary_path = out.join("summary.json");
        rivulet_particles::atomic_write(&summary_path, |w| {
            w.write_all(b"{\"status\": \"running\"}\n")
        })
        .map_err(|e| file_error(&summary_path, format!("cannot write: {e}")))?;
        let mut writer = FrameWriter::new(out, format, "fluid")?;
        let dt = self.model.architecture().dt;
        let predictor = self.predictor()?;
        let t0 = Instant::now();
        let mut penetrations = 0;
        let probe = DensityProbe::new(
            &self.boundary.particles().positions,
            self.model.architecture().particle_radius,
        );
        let mut density = DensityErrors::default();
        let start = Rollout {
            positions: &self.x0,
            velocities: &self.v0,
            viscosity: &self.viscosity,
            frames: self.options.frames,
            max_speed: Some(self.options.max_speed),
        };
        let s = rollout(&predictor, &self.boundary, &self.solids, &start, |f| {
            let set = ParticleSet {
                positions: f.positions.to_vec(),
                velocities: Some(f.velocities.to_vec()),
                density: None,
                viscosity: Some(self.viscosity.clone()),
            };
            writer.write_frame(f.index, f.index as f64 * dt as f64, &set)?;
            penetrations += f.penetrations;
            if f.index > 0 {
                density.add_frame(&probe, f.positions);
                progress(f.index, penetrations);
            }
            Ok(())
        })?;
        let status = s.stop.as_ref().map_or("ok".to_string(), |s| s.to_string());
        let summary = PredictSummary {
            model: self.options.model.clone(),
            scene: self.scene_name.clone(),
            init: self.init_name.clone(),
            particles: s.positions.len(),
            boundary_particles: self.boundary.particles().positions.len(),
            frames: s.frames,
            dt,
            penetrations: s.penetrations,
            project_boundary: self.options.project_boundary,
            // An energy model's own solve, unless its network runs alone.
            constrain: self
                .constraint
                .as_ref()
                .or(self.model.solver().filter(|_| !self.options.network_only))
                .map(|c| method_name(c.method).into()),
            solve_iterations_per_step: s.solve_iterations as f64 / s.frames.max(1) as f64,
            unconverged_solves: s.unconverged_solves,
            density_error_avg_pct: density.avg_pct(),
            density_error_max_pct: density.max_pct,
            ms_per_step: 1e3 * s.step_seconds / s.frames.max(1) as f64,
            wall_s: t0.elapsed().as_secs_f64(),
            status: status.clone(),
        };
        let text = serde_json::to_string_pretty(&summary)
            .map_err(|e| file_error(&summary_path, format!("cannot encode: {e}")))?;
        rivulet_particles::atomic_write(&summary_path, |w| w.write_all(text.as_bytes()))
            .map_err(|e| file_error(&summary_path, format!("cannot write: {e}")))?;
        if s.stop.is_some() {
            return Err(LearnError::Stopped {
                status,
                out: out.to_path_buf(),
            });
        }
        Ok(summary)
    }
}
