//! Evaluation as DeepLagrangianFluids' `evaluate_network.py`, plus the paper's and our
//! physical checks:
//!
//! - `err_n1`, `err_n2`: mean Euclidean distance to the ground truth after 1 and 2 steps
//!   from ground-truth frames 0, 5, 10, … (every `frame_stride`-th);
//! - `whole_seq`: a rollout from frame 0; at frames 0, 5, 10, … the mean distance from each
//!   ground-truth particle to its nearest predicted particle;
//! - `mse_T`: the paper's eq. 15 at the rollout's last frame, ‖X^T − X̂^T‖² averaged over
//!   particles (m²);
//! - the density error along the rollouts, max(ρ/ρ0 − 1, 0) with the cubic spline of
//!   support 4r over fluid and boundary particles (Akinci boundary volumes), average and
//!   maximum in %;
//! - `penetrations`: rollout particle-frames outside the container's bounds or inside an
//!   obstacle.
//!
//! This module holds the metrics and the network's step errors (the validation of
//! training); the rollout over any predictor, and `evaluate`, are `rivulet-learn`'s.

use glam::Vec3;
use rayon::prelude::*;
use rivulet_dataset::SceneRecord;
use rivulet_neighbors::CellList;
use rivulet_scene::{Scene, SceneBoundary};
use rivulet_sph::boundary_volumes;
use rivulet_sph::kernel::CubicSpline;
use serde::Serialize;

use crate::network::{Architecture, BoundaryParticles, CConvNet};

/// Euclidean distance, in f64.
pub fn distance(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) as f64).sqrt()
}

/// Mean distance between corresponding points.
pub fn mean_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
    a.iter().zip(b).map(|(p, q)| distance(p, q)).sum::<f64>() / a.len().max(1) as f64
}

/// Mean over `truth` of the distance to the nearest point of `predicted`.
pub fn mean_nearest_distance(truth: &[[f32; 3]], predicted: &[[f32; 3]]) -> f64 {
    if truth.is_empty() || predicted.is_empty() {
        return 0.0;
    }
    let pts: Vec<Vec3> = predicted.iter().map(|p| Vec3::from(*p)).collect();
    // Grow the search radius until every query finds a neighbour.
    let mut radius = 0.05f32;
    let mut out = Vec::new();
    let mut total = 0.0;
    let mut pending: Vec<usize> = (0..truth.len()).collect();
    while !pending.is_empty() {
        let list = CellList::new(&pts, radius);
        let mut next = Vec::new();
        for &i in &pending {
            out.clear();
            list.query(Vec3::from(truth[i]), radius, &mut out);
            match out
                .iter()
                .map(|&j| distance(&truth[i], &predicted[j as usize]))
                .min_by(|a, b| a.total_cmp(b))
            {
                Some(d) => total += d,
                None => next.push(i),
            }
        }
        pending = next;
        radius *= 4.0;
        if radius > 1e4 {
            break;
        }
    }
    total / truth.len() as f64
}

/// err_n1 and err_n2 over scenes.
#[derive(Clone, Copy, Debug, Default, Serialize)]
pub struct StepErrors {
    pub err_n1: f64,
    pub err_n2: f64,
    pub samples: usize,
}

pub(crate) fn boundary_of(record: &SceneRecord, a: &Architecture) -> BoundaryParticles {
    BoundaryParticles::new(
        record.boundary_positions.clone(),
        record.boundary_normals.clone(),
        a.conv_radius,
    )
}

/// Sums of the one- and two-step mean distances over start frames, and their count.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepErrorSums {
    pub err_n1: f64,
    pub err_n2: f64,
    pub count: usize,
}

impl std::ops::Add for StepErrorSums {
    type Output = StepErrorSums;

    fn add(self, o: StepErrorSums) -> StepErrorSums {
        StepErrorSums {
            err_n1: self.err_n1 + o.err_n1,
            err_n2: self.err_n2 + o.err_n2,
            count: self.count + o.count,
        }
    }
}

impl StepErrorSums {
    /// The means over all start frames.
    pub fn mean(self) -> StepErrors {
        let c = self.count.max(1) as f64;
        StepErrors {
            err_n1: self.err_n1 / c,
            err_n2: self.err_n2 / c,
            samples: self.count,
        }
    }
}

/// The one- and two-step errors of `step` (x, v, viscosity → x', v') on a record, from
/// every `stride`-th frame, as DLF's `evaluate_network.py`: the second step starts from the
/// first's prediction. Every predictor's step errors go through here.
pub fn record_step_errors<E>(
    r: &SceneRecord,
    stride: usize,
    mut step: impl FnMut(&[[f32; 3]], &[[f32; 3]], &[f32]) -> Result<StepState, E>,
) -> Result<StepErrorSums, E> {
    let mut sums = StepErrorSums::default();
    for k in (0..r.frames.saturating_sub(2)).step_by(stride.max(1)) {
        let (x1, v1) = step(r.frame_positions(k), r.frame_velocities(k), &r.viscosity)?;
        let (x2, _) = step(&x1, &v1, &r.viscosity)?;
        sums.err_n1 += mean_distance(&x1, r.frame_positions(k + 1));
        sums.err_n2 += mean_distance(&x2, r.frame_positions(k + 2));
        sums.count += 1;
    }
    Ok(sums)
}

/// Positions and velocities after a step.
pub type StepState = (Vec<[f32; 3]>, Vec<[f32; 3]>);

/// err_n1, err_n2 of a network (the validation during training).
pub fn step_errors(net: &CConvNet, records: &[SceneRecord], stride: usize) -> StepErrors {
    let sums = records.iter().map(|r| {
        let boundary = boundary_of(r, &net.architecture);
        let step = |x: &[[f32; 3]], v: &[[f32; 3]], nu: &[f32]| {
            let out = net.step(x, v, Some(nu), &boundary, false);
            Ok::<_, std::convert::Infallible>((out.positions, out.velocities))
        };
        match record_step_errors(r, stride, step) {
            Ok(s) => s,
            Err(never) => match never {},
        }
    });
    sums.fold(StepErrorSums::default(), |a, b| a + b).mean()
}

/// SPH density of fluid particles over fluid and static boundary particles, as ρ/ρ0.
pub struct DensityProbe {
    kernel: CubicSpline,
    volume: f32,
    boundary: Vec<Vec3>,
    boundary_volume: Vec<f32>,
    boundary_index: Option<CellList>,
}

impl DensityProbe {
    pub fn new(boundary: &[[f32; 3]], particle_radius: f32) -> Self {
        let support = 4.0 * particle_radius;
        let kernel = CubicSpline::new(support);
        let pts: Vec<Vec3> = boundary.iter().map(|p| Vec3::from(*p)).collect();
        // The reference solver's own boundary volumes (Akinci et al. 2012).
        let (boundary_index, boundary_volume) = match boundary_volumes(&pts, &kernel) {
            Some((list, vol)) => (Some(list), vol),
            None => (None, Vec::new()),
        };
        DensityProbe {
            kernel,
            volume: (2.0 * particle_radius).powi(3),
            boundary: pts,
            boundary_volume,
            boundary_index,
        }
    }

    /// ρ/ρ0 of every particle.
    pub fn ratios(&self, x: &[[f32; 3]]) -> Vec<f32> {
        let pts: Vec<Vec3> = x.iter().map(|p| Vec3::from(*p)).collect();
        let h = self.kernel.support_radius();
        let fluid = CellList::new(&pts, h).neighbors(&pts, h, false);
        let bound = self
            .boundary_index
            .as_ref()
            .map(|l| l.neighbors(&pts, h, false));
        (0..pts.len())
            .into_par_iter()
            .map(|i| {
                let mut rho: f32 = fluid
                    .of(i)
                    .iter()
                    .map(|&j| self.kernel.w((pts[i] - pts[j as usize]).length()))
                    .sum::<f32>()
                    * self.volume;
                if let Some(b) = &bound {
                    rho += b
                        .of(i)
                        .iter()
                        .map(|&k| {
                            self.boundary_volume[k as usize]
                                * self.kernel.w((pts[i] - self.boundary[k as usize]).length())
                        })
                        .sum::<f32>();
                }
                rho
            })
            .collect()
    }
}

/// The container and obstacles of a record, for penetration counts: from the scene TOML
/// kept in rivulet records, else the boundary particles' bounding box.
pub enum Solids {
    Scene(Box<SceneBoundary>),
    Bounds(Vec3, Vec3),
}

impl Solids {
    pub fn of(record: &SceneRecord) -> Solids {
        if let Some(text) = record.metadata.get("scene_toml") {
            if let Ok(mut scene) = Scene::from_toml(text, std::path::Path::new(&record.name)) {
                // An OBJ obstacle that has moved since the dataset was made: count against
                // the container and the other obstacles.
                scene.drop_missing_obstacle_meshes();
                if let Ok(b) = scene.build_boundary() {
                    return Solids::Scene(Box::new(b));
                }
            }
        }
        let mut lo = Vec3::splat(f32::INFINITY);
        let mut hi = Vec3::splat(f32::NEG_INFINITY);
        for p in &record.boundary_positions {
            lo = lo.min(Vec3::from(*p));
            hi = hi.max(Vec3::from(*p));
        }
        if record.boundary_positions.is_empty() {
            // No container at all: nothing to leave.
            return Solids::Bounds(Vec3::splat(f32::NEG_INFINITY), Vec3::splat(f32::INFINITY));
        }
        Solids::Bounds(lo, hi)
    }

    /// Particles outside the container or inside an obstacle.
    pub fn count_penetrations(&self, x: &[[f32; 3]]) -> usize {
        let pts: Vec<Vec3> = x.iter().map(|p| Vec3::from(*p)).collect();
        match self {
            Solids::Scene(b) => b.count_penetrations(&pts),
            Solids::Bounds(lo, hi) => pts
                .iter()
                .filter(|p| p.cmplt(*lo).any() || p.cmpgt(*hi).any())
                .count(),
        }
    }
}
