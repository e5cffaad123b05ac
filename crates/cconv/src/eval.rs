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
//!   obstacle;
//! - `ms_per_step`: wall time per network step in the rollouts.

use std::time::Instant;

use glam::Vec3;
use rayon::prelude::*;
use rivulet_dataset::SceneRecord;
use rivulet_neighbors::CellList;
use rivulet_scene::{Scene, SceneBoundary};
use rivulet_sph::boundary_volumes;
use rivulet_sph::kernel::CubicSpline;
use serde::Serialize;

use crate::network::{Architecture, BoundaryParticles, CConvNet};

/// What predicts the next frame.
#[derive(Clone, Copy)]
pub enum Predictor<'a> {
    Network(&'a CConvNet),
    /// The network followed by [`BoundaryParticles::project_out`] at half a particle
    /// radius (an opt-in safeguard, not DLF's method).
    Projected(&'a CConvNet),
    /// x' = x* (the integration with no correction): the baseline with no network.
    Inertial(&'a Architecture),
}

impl Predictor<'_> {
    pub fn architecture(&self) -> &Architecture {
        match self {
            Predictor::Network(n) | Predictor::Projected(n) => &n.architecture,
            Predictor::Inertial(a) => a,
        }
    }

    pub fn step(
        &self,
        x: &[[f32; 3]],
        v: &[[f32; 3]],
        nu: &[f32],
        boundary: &BoundaryParticles,
    ) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
        match self {
            Predictor::Network(net) => {
                let out = net.step(x, v, Some(nu), boundary, false);
                (out.positions, out.velocities)
            }
            Predictor::Projected(net) => {
                let out = net.step(x, v, Some(nu), boundary, false);
                let mut p = out.positions;
                project_step(net, x, &mut p, boundary)
            }
            Predictor::Inertial(a) => a.integrate(x, v),
        }
    }
}

/// Projects a step's new positions out of the boundary and recomputes v' = (x' − x)/dt.
pub fn project_step(
    net: &CConvNet,
    x: &[[f32; 3]],
    new: &mut [[f32; 3]],
    boundary: &BoundaryParticles,
) -> (Vec<[f32; 3]>, Vec<[f32; 3]>) {
    let a = &net.architecture;
    boundary.project_out(new, 0.5 * a.particle_radius);
    let inv_dt = 1.0 / a.dt;
    let v = new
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
    (new.to_vec(), v)
}

fn distance(a: &[f32; 3], b: &[f32; 3]) -> f64 {
    let d = [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]) as f64).sqrt()
}

fn mean_distance(a: &[[f32; 3]], b: &[[f32; 3]]) -> f64 {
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

fn boundary_of(record: &SceneRecord, a: &Architecture) -> BoundaryParticles {
    BoundaryParticles::new(
        record.boundary_positions.clone(),
        record.boundary_normals.clone(),
        a.conv_radius,
    )
}

/// Sums of the one- and two-step mean distances over a record's start frames (every
/// `stride`-th), and their count.
fn record_step_errors(
    p: Predictor,
    r: &SceneRecord,
    boundary: &BoundaryParticles,
    stride: usize,
) -> (f64, f64, usize) {
    let (mut e1, mut e2, mut count) = (0.0, 0.0, 0);
    for k in (0..r.frames.saturating_sub(2)).step_by(stride.max(1)) {
        let (x1, v1) = p.step(
            r.frame_positions(k),
            r.frame_velocities(k),
            &r.viscosity,
            boundary,
        );
        let (x2, _) = p.step(&x1, &v1, &r.viscosity, boundary);
        e1 += mean_distance(&x1, r.frame_positions(k + 1));
        e2 += mean_distance(&x2, r.frame_positions(k + 2));
        count += 1;
    }
    (e1, e2, count)
}

fn step_errors_from(sums: impl Iterator<Item = (f64, f64, usize)>) -> StepErrors {
    let (e1, e2, count) = sums.fold((0.0, 0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2));
    let c = count.max(1) as f64;
    StepErrors {
        err_n1: e1 / c,
        err_n2: e2 / c,
        samples: count,
    }
}

/// err_n1, err_n2 for a predictor, from every `stride`-th frame.
pub fn step_errors_of(p: Predictor, records: &[SceneRecord], stride: usize) -> StepErrors {
    step_errors_from(
        records
            .iter()
            .map(|r| record_step_errors(p, r, &boundary_of(r, p.architecture()), stride)),
    )
}

/// err_n1, err_n2 of a network.
pub fn step_errors(net: &CConvNet, records: &[SceneRecord], stride: usize) -> StepErrors {
    step_errors_of(Predictor::Network(net), records, stride)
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

/// The rollout metrics of one scene.
#[derive(Clone, Debug, Default, Serialize)]
pub struct RolloutMetrics {
    pub whole_seq: f64,
    pub mse_t: f64,
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    pub penetrations: usize,
    pub frames: usize,
    pub step_seconds: f64,
}

/// Rolls out from frame 0 over the whole record.
pub fn rollout(
    p: Predictor,
    record: &SceneRecord,
    boundary: &BoundaryParticles,
    stride: usize,
) -> RolloutMetrics {
    let probe = DensityProbe::new(&record.boundary_positions, record.particle_radius);
    let solids = Solids::of(record);
    let mut x = record.frame_positions(0).to_vec();
    let mut v = record.frame_velocities(0).to_vec();
    let mut m = RolloutMetrics {
        frames: record.frames,
        ..Default::default()
    };
    let (mut seq, mut seq_n) = (0.0, 0);
    let (mut dens_sum, mut dens_n) = (0.0f64, 0usize);
    for k in 0..record.frames {
        if k > 0 {
            let t = Instant::now();
            let (nx, nv) = p.step(&x, &v, &record.viscosity, boundary);
            m.step_seconds += t.elapsed().as_secs_f64();
            x = nx;
            v = nv;
            m.penetrations += solids.count_penetrations(&x);
            for r in probe.ratios(&x) {
                let e = (r - 1.0).max(0.0) as f64 * 100.0;
                dens_sum += e;
                dens_n += 1;
                m.density_error_max_pct = m.density_error_max_pct.max(e);
            }
        }
        if k % stride.max(1) == 0 {
            seq += mean_nearest_distance(record.frame_positions(k), &x);
            seq_n += 1;
        }
    }
    let truth = record.frame_positions(record.frames - 1);
    m.mse_t = x
        .iter()
        .zip(truth)
        .map(|(p, q)| distance(p, q).powi(2))
        .sum::<f64>()
        / x.len().max(1) as f64;
    m.whole_seq = seq / seq_n.max(1) as f64;
    m.density_error_avg_pct = dens_sum / dens_n.max(1) as f64;
    m
}

/// The evaluation report (`rivulet eval --json`).
#[derive(Clone, Debug, Default, Serialize)]
pub struct EvalReport {
    pub err_n1: f64,
    pub err_n2: f64,
    pub whole_seq: f64,
    #[serde(rename = "mse_T")]
    pub mse_t: f64,
    pub density_error_avg_pct: f64,
    pub density_error_max_pct: f64,
    pub penetrations: usize,
    pub ms_per_step: f64,
    pub scenes: usize,
    pub step_samples: usize,
    pub particle_frames: usize,
}

/// Evaluates a predictor on `records`; `report(k)` is called after each scene.
pub fn evaluate(
    p: Predictor,
    records: &[SceneRecord],
    stride: usize,
    mut report: impl FnMut(usize),
) -> EvalReport {
    let mut r = EvalReport {
        scenes: records.len(),
        ..Default::default()
    };
    let (mut seconds, mut step_count) = (0.0, 0usize);
    let mut dens_weighted = 0.0;
    let mut sums = Vec::with_capacity(records.len());
    for (k, rec) in records.iter().enumerate() {
        // One boundary index per record, shared by the step errors and the rollout.
        let boundary = boundary_of(rec, p.architecture());
        sums.push(record_step_errors(p, rec, &boundary, stride));
        let m = rollout(p, rec, &boundary, stride);
        r.whole_seq += m.whole_seq / records.len() as f64;
        r.mse_t += m.mse_t / records.len() as f64;
        let pf = rec.particles * (rec.frames - 1);
        dens_weighted += m.density_error_avg_pct * pf as f64;
        r.particle_frames += pf;
        r.density_error_max_pct = r.density_error_max_pct.max(m.density_error_max_pct);
        r.penetrations += m.penetrations;
        seconds += m.step_seconds;
        step_count += rec.frames - 1;
        report(k);
    }
    let steps = step_errors_from(sums.into_iter());
    r.err_n1 = steps.err_n1;
    r.err_n2 = steps.err_n2;
    r.step_samples = steps.samples;
    r.density_error_avg_pct = dens_weighted / r.particle_frames.max(1) as f64;
    r.ms_per_step = 1000.0 * seconds / step_count.max(1) as f64;
    r
}
