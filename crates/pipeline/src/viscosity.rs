//! Viscosity from video: the kinematic viscosity that best explains the observed,
//! velocity-annotated sequence, with an interval.
//!
//! Two fits, chosen by [`ViscosityFitMethod`]:
//! - [`fit_viscosity_solver`] (the default): analysis by synthesis with the reference
//!   DFSPH solver and its implicit Weiler et al. 2018 viscosity. From several observed
//!   frames it simulates the next frames at each candidate viscosity and scores them
//!   against the video ([`FrameScore`]; in `run`, [`MaskMismatch`]: 1 − IoU of the
//!   simulated fluid's silhouette against the observed mask). The masks, not the
//!   reconstructed 3D frames, are the reference: a monocular reconstruction's depth lags
//!   once the liquid spreads, and a fit against it mistakes the lag for viscosity. The
//!   solver is valid for any viscosity, so this fit covers water-like to lava-like fluids.
//! - [`fit_viscosity_network`]: the learned network's viscosity input, scored by its
//!   two-step error. It can only land inside the viscosities the network was trained on.
//!
//! Either way the estimate then becomes the network's viscosity input for fine-tuning
//! and prediction.

use glam::Vec3;
use rand::{RngExt, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rivulet_dataset::SceneRecord;
use rivulet_sph::{run_frames, Dfsph, FluidInit, SolverSettings, ViscosityMethod};
use serde::{Deserialize, Serialize};

use crate::Progress;

/// How well simulated particles explain observed frame `k` of the video: 0 is perfect,
/// larger is worse, non-negative.
pub trait FrameScore {
    fn score(&self, k: usize, particles: &[Vec3]) -> f64;
    /// How many observed frames it can score.
    fn frames(&self) -> usize;
}

/// 1 − IoU between the silhouette of the particles, rendered as spheres over the scene's
/// backdrop (so solids occlude them as in the video), and the observed fluid mask.
pub struct MaskMismatch {
    backdrop: rivulet_vision::render::Backdrop,
    radius: f32,
    /// Row-major, true = fluid, one per observed frame.
    masks: Vec<Vec<bool>>,
}

impl MaskMismatch {
    /// `radius`: the splat radius, metres (the renderer's 1.5 r); `masks`: one per observed
    /// frame, non-zero = fluid, each of the backdrop's size.
    pub fn new(
        backdrop: rivulet_vision::render::Backdrop,
        radius: f32,
        masks: &[image::GrayImage],
    ) -> Result<Self, ViscosityFitError> {
        let (w, h) = (backdrop.view().width, backdrop.view().height);
        if let Some((k, m)) = masks
            .iter()
            .enumerate()
            .find(|(_, m)| m.dimensions() != (w, h))
        {
            return Err(ViscosityFitError::Invalid(format!(
                "mask {k} is {}×{}, the camera's images are {w}×{h}",
                m.width(),
                m.height()
            )));
        }
        Ok(Self {
            backdrop,
            radius,
            masks: masks
                .iter()
                .map(|m| m.pixels().map(|p| p.0[0] > 0).collect())
                .collect(),
        })
    }
}

impl FrameScore for MaskMismatch {
    fn frames(&self) -> usize {
        self.masks.len()
    }

    fn score(&self, k: usize, particles: &[Vec3]) -> f64 {
        let m = self.backdrop.mask(particles, self.radius);
        let (mut inter, mut union) = (0usize, 0usize);
        for (a, b) in m.iter().zip(&self.masks[k]) {
            inter += (*a && *b) as usize;
            union += (*a || *b) as usize;
        }
        if union == 0 {
            0.0
        } else {
            1.0 - inter as f64 / union as f64
        }
    }
}

/// Which fit [`crate::FinetuneParams::fit_viscosity`] runs.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ViscosityFitMethod {
    /// [`fit_viscosity_solver`].
    Solver,
    /// [`fit_viscosity_network`].
    Network,
}

impl std::str::FromStr for ViscosityFitMethod {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "solver" => Ok(Self::Solver),
            "network" => Ok(Self::Network),
            _ => Err(format!("unknown viscosity fit `{s}` (solver, network)")),
        }
    }
}

impl std::fmt::Display for ViscosityFitMethod {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        f.write_str(match self {
            Self::Solver => "solver",
            Self::Network => "network",
        })
    }
}

/// The viscosity that best explains the observed sequence.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ViscosityFit {
    /// Kinematic viscosity, m²/s.
    pub viscosity_estimate: f64,
    /// [low, high], m²/s. Solver fit: the 5th and 95th percentiles of the estimate over
    /// bootstrap resamples of the observed windows, widened to at least
    /// [`SOLVER_FIT_FACTOR`] either side of the estimate (the bootstrap sees only the
    /// spread between windows, not the reconstruction's bias). Network
    /// fit: the neighbouring grid values of the best one, widened to every grid value
    /// within 1 % of the best error (a resolution interval, not a statistical one).
    pub viscosity_interval: [f64; 2],
    /// (viscosity, error) per candidate, sorted by viscosity. Solver fit: the mean
    /// [`FrameScore`] over the windows' simulated frames (1 − IoU in `run`); network fit:
    /// err_n2 (m).
    pub curve: Vec<(f64, f64)>,
    /// Which fit made it.
    #[serde(default = "network_method")]
    pub method: ViscosityFitMethod,
    /// The first observed frame of each window the solver fit simulated from.
    #[serde(default)]
    pub windows: Vec<usize>,
    /// The score of each window's relaxed start against its own frame.
    #[serde(default)]
    pub start_mismatch: Vec<f64>,
    /// The viscosity input the network gets for fine-tuning and prediction: the estimate,
    /// clamped to the viscosities the shipped networks were trained on
    /// ([`rivulet_dataset::random_scene::VISCOSITY_RANGE`]); a network fed an input far
    /// outside them diverges.
    pub network_input: f64,
    /// Something the user should know: a flat error curve, an estimate at the grid's
    /// edge, windows where the solver failed, a clamped network input.
    #[serde(default)]
    pub notes: Vec<String>,
}

fn network_method() -> ViscosityFitMethod {
    ViscosityFitMethod::Network
}

/// The largest factor between the solver fit's estimate and the true viscosity measured
/// on its validation (1.96: the §4.4 scene at 0.01–5 m²/s, simulated by rivulet and by
/// SPlisHSPlasH, filmed and reconstructed; `bench/pipeline/viscosity.md`), rounded up: the
/// solver fit's interval spans at least this factor either side of its estimate.
pub const SOLVER_FIT_FACTOR: f64 = 2.0;

/// The coarse grid of both fits: half-decades from water-like to lava-like, m²/s.
pub const VISCOSITY_GRID: [f64; 9] = [0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0, 10.0];

/// Settings of [`fit_viscosity_solver`].
#[derive(Clone, Debug)]
pub struct SolverFitParams {
    /// The reference solver's settings (particle radius, CFL, tolerances); the fit always
    /// uses the implicit viscosity, which is stable for every candidate.
    pub solver: SolverSettings,
    /// How many observed frames the simulation starts from: those whose relaxed
    /// reconstruction best matches their own mask (see [`fit_viscosity_solver`]).
    pub windows: usize,
    /// Frames simulated from each start (fewer where the video ends first).
    pub horizon: usize,
    /// A start leaves at least this many frames to compare with (fewer in a shorter video).
    pub min_horizon: usize,
    /// Bootstrap resamples of the windows for the interval.
    pub resamples: usize,
    pub seed: u64,
}

impl SolverFitParams {
    /// 3 windows of 10 to 50 frames (up to 1 s at 50 fps) and 400 resamples.
    pub fn new(solver: SolverSettings) -> Self {
        Self {
            solver,
            windows: 3,
            horizon: 50,
            min_horizon: 10,
            resamples: 400,
            seed: 0,
        }
    }
}

/// Why the solver fit could not run at all.
#[derive(Debug, thiserror::Error)]
pub enum ViscosityFitError {
    #[error("viscosity fit: {0}")]
    Invalid(String),
    #[error("viscosity fit: the reference solver failed in every window: {0}")]
    Solver(String),
}

/// The solver fit (see the module doc). For each candidate ν and each window start s the
/// reference solver runs from observed frame s (positions and matched velocities) for
/// up to `horizon` frames among the scene's boundary particles; the window's error is the
/// mean of `score` over its simulated frames.
///
/// The starts: a monocular reconstruction is denser than the liquid (by 15–35 % where the
/// silhouette hides its depth), and DFSPH removes such compression within one step by an
/// outward kick that would read as splashing. So each candidate start is first relaxed
/// ([`crate::relax::Relaxation`], velocities kept), and the `windows` starts whose relaxed
/// state best matches their own mask are used. The candidates are
/// [`VISCOSITY_GRID`], then a quarter-decade either side of the best; the estimate is the
/// minimum of a parabola in log ν through the best candidate and its neighbours.
///
/// Candidates are compared on the same windows: a window where the solver fails at any
/// grid value is left out, and so is a refinement value where it fails in a kept window
/// (each with a note); with no window left the fit is an error.
pub fn fit_viscosity_solver(
    record: &SceneRecord,
    score: &dyn FrameScore,
    params: &SolverFitParams,
    progress: &mut dyn FnMut(Progress),
) -> Result<ViscosityFit, ViscosityFitError> {
    record
        .validate()
        .map_err(|e| ViscosityFitError::Invalid(e.to_string()))?;
    let frames = record.frames;
    if frames < 2 {
        return Err(ViscosityFitError::Invalid(format!(
            "{frames} observed frame(s); at least 2 are needed"
        )));
    }
    if score.frames() < frames {
        return Err(ViscosityFitError::Invalid(format!(
            "{} frames to compare with, {frames} observed",
            score.frames()
        )));
    }
    if params.windows == 0 || params.horizon == 0 || params.min_horizon == 0 {
        return Err(ViscosityFitError::Invalid(
            "windows, horizon and min_horizon must be at least 1".into(),
        ));
    }
    let n = record.particles;
    let frame_of = |data: &[[f32; 3]], k: usize| -> Vec<Vec3> {
        data[k * n..(k + 1) * n]
            .iter()
            .map(|p| Vec3::from(*p))
            .collect()
    };
    let vec3s = |v: &[[f32; 3]]| -> Vec<Vec3> { v.iter().map(|p| Vec3::from(*p)).collect() };
    let boundary = vec3s(&record.boundary_positions);
    let relaxation = crate::relax::Relaxation::new(
        record.particle_radius,
        &boundary,
        &vec3s(&record.boundary_normals),
    )
    .map_err(|e| ViscosityFitError::Invalid(format!("relaxation: {e}")))?;
    let relax = |s: usize| -> Result<Vec<Vec3>, ViscosityFitError> {
        relaxation
            .relax(&frame_of(&record.positions, s))
            .map_err(|e| ViscosityFitError::Invalid(format!("relaxing frame {s}: {e}")))
    };
    let last_start = frames - 1 - params.min_horizon.min(frames - 1);
    let step = (last_start / 16).max(1);
    let mut candidates = Vec::new();
    let mut failures = Vec::new();
    for s in (0..=last_start).step_by(step) {
        match relax(s) {
            Ok(x) => candidates.push((score.score(s, &x), s, x)),
            Err(e) => failures.push(e.to_string()),
        }
    }
    if candidates.is_empty() {
        return Err(ViscosityFitError::Invalid(format!(
            "no observed frame could be relaxed: {}",
            failures.first().cloned().unwrap_or_default()
        )));
    }
    candidates.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
    candidates.truncate(params.windows);
    candidates.sort_by_key(|c| c.1);
    let starts: Vec<usize> = candidates.iter().map(|c| c.1).collect();
    let start_mismatch: Vec<f64> = candidates.iter().map(|c| c.0).collect();
    let relaxed: Vec<Vec<Vec3>> = candidates.into_iter().map(|c| c.2).collect();
    let horizon_of = |s: usize| params.horizon.min(frames - 1 - s);
    let mut settings = params.solver.clone();
    settings.viscosity_method = ViscosityMethod::Implicit;
    let dt = 1.0 / record.fps;
    // One error per window at viscosity ν.
    let evaluate = |nu: f64, failures: &mut Vec<String>| -> Vec<f64> {
        starts
            .iter()
            .zip(&relaxed)
            .map(|(&s, x)| {
                let fluid = FluidInit {
                    positions: x.clone(),
                    velocities: frame_of(&record.velocities, s),
                    rest_density: record.rest_density.clone(),
                    viscosity: vec![nu as f32; n],
                };
                let mut sum = 0.0;
                let horizon = horizon_of(s);
                let run = Dfsph::new(settings.clone(), fluid, &boundary)
                    .map_err(|e| e.to_string())
                    .and_then(|mut solver| {
                        run_frames(
                            &mut solver,
                            horizon as f64 * dt,
                            record.fps,
                            |k, s2: &Dfsph, _: &rivulet_sph::RunStats| {
                                if k > 0 {
                                    sum += score.score(s + k, &s2.positions());
                                }
                                Ok::<(), std::convert::Infallible>(())
                            },
                            |_| {},
                        )
                        .map_err(|f| f.1.to_string())
                    });
                match run {
                    Ok(_) if sum.is_finite() => sum / horizon as f64,
                    Ok(_) => f64::INFINITY,
                    Err(e) => {
                        failures.push(format!("window at frame {s}, ν = {nu}: {e}"));
                        f64::INFINITY
                    }
                }
            })
            .collect()
    };
    let total = VISCOSITY_GRID.len() + 2;
    let mut evaluated: Vec<(f64, Vec<f64>)> = Vec::new();
    let report = |done: usize, nu: f64, e: &[f64], progress: &mut dyn FnMut(Progress)| {
        progress(Progress::Step {
            done,
            total,
            message: format!("ν = {nu:.4} m²/s: score {:.4}", mean(e)),
        });
    };
    for (i, &nu) in VISCOSITY_GRID.iter().enumerate() {
        let e = evaluate(nu, &mut failures);
        report(i + 1, nu, &e, progress);
        evaluated.push((nu, e));
    }
    // Candidates are compared on the same windows: a window where the solver failed at
    // any grid value is left out.
    let keep: Vec<usize> = (0..starts.len())
        .filter(|&w| evaluated.iter().all(|(_, e)| e[w].is_finite()))
        .collect();
    if keep.is_empty() {
        return Err(ViscosityFitError::Solver(
            failures.first().cloned().unwrap_or_default(),
        ));
    }
    let mut notes = Vec::new();
    let coarse_best = best_candidate(&evaluated, &keep);
    let centre = evaluated[coarse_best].0;
    for (j, nu) in [centre / 10f64.powf(0.25), centre * 10f64.powf(0.25)]
        .into_iter()
        .enumerate()
    {
        let e = evaluate(nu, &mut failures);
        report(VISCOSITY_GRID.len() + j + 1, nu, &e, progress);
        if keep.iter().all(|&w| e[w].is_finite()) {
            evaluated.push((nu, e));
        } else {
            notes.push(format!(
                "the refinement at {nu:.4} m²/s was left out: the solver failed"
            ));
        }
    }
    evaluated.sort_by(|a, b| a.0.total_cmp(&b.0));
    let estimate = parabolic_minimum(&evaluated, &keep);
    // The interval: the same estimate over bootstrap resamples of the windows.
    let mut rng = ChaCha8Rng::seed_from_u64(params.seed);
    let mut boot: Vec<f64> = (0..params.resamples)
        .map(|_| {
            let pick: Vec<usize> = (0..keep.len())
                .map(|_| keep[rng.random_range(0..keep.len())])
                .collect();
            parabolic_minimum(&evaluated, &pick)
        })
        .collect();
    boot.sort_by(f64::total_cmp);
    let (lo, hi) = if boot.is_empty() {
        (estimate, estimate)
    } else {
        let q = |p: f64| boot[((boot.len() - 1) as f64 * p).round() as usize];
        (q(0.05), q(0.95))
    };
    let (lo, hi) = (
        lo.min(estimate / SOLVER_FIT_FACTOR),
        hi.max(estimate * SOLVER_FIT_FACTOR),
    );
    let curve: Vec<(f64, f64)> = evaluated
        .iter()
        .map(|(nu, e)| (*nu, mean_of(e, &keep)))
        .collect();
    if keep.len() < starts.len() {
        notes.push(format!(
            "{} of {} windows left out: the solver failed there at some viscosity",
            starts.len() - keep.len(),
            starts.len()
        ));
    }
    if let Some(f) = failures.first() {
        notes.push(format!(
            "the solver failed {} time(s), first: {f}",
            failures.len()
        ));
    }
    // Every curve value is a mean over the kept windows, each finite.
    let (emin, emax) = curve
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), c| {
            (a.min(c.1), b.max(c.1))
        });
    let (first, last) = (curve[0].0, curve[curve.len() - 1].0);
    if emax <= emin * 1.02 {
        notes.push(format!(
            "the score changes by under 2 % over {first:.4}–{last:.4} m²/s: the sequence barely tells viscosities apart"
        ));
    }
    if estimate <= first * 1.0001 || estimate >= last * 0.9999 {
        notes.push(format!(
            "the estimate lies at the edge of the searched range {first:.4}–{last:.4} m²/s"
        ));
    }
    let network_input = clamped_input(estimate, &mut notes);
    Ok(ViscosityFit {
        network_input,
        viscosity_estimate: estimate,
        viscosity_interval: [lo, hi],
        curve,
        method: ViscosityFitMethod::Solver,
        windows: keep.iter().map(|&w| starts[w]).collect(),
        start_mismatch: keep.iter().map(|&w| start_mismatch[w]).collect(),
        notes,
    })
}

/// `estimate` clamped to the viscosities the shipped networks were trained on
/// ([`rivulet_dataset::random_scene::VISCOSITY_RANGE`]), with a note when that changes it.
fn clamped_input(estimate: f64, notes: &mut Vec<String>) -> f64 {
    let (lo, hi) = rivulet_dataset::random_scene::VISCOSITY_RANGE;
    let input = estimate.clamp(lo, hi);
    if input != estimate {
        notes.push(format!(
            "the estimate {estimate:.3} m²/s is outside the {lo}–{hi} m²/s the shipped networks were trained on; their viscosity input is clamped to {input} m²/s, so the prediction moves like the nearest fluid they know"
        ));
    }
    input
}

fn mean(e: &[f64]) -> f64 {
    e.iter().sum::<f64>() / e.len() as f64
}

/// The mean of `e` over the windows `pick` (repeats count as often as they appear).
fn mean_of(e: &[f64], pick: &[usize]) -> f64 {
    pick.iter().map(|&w| e[w]).sum::<f64>() / pick.len() as f64
}

/// The candidate with the least mean error over `pick` (the first of equals).
fn best_candidate(evaluated: &[(f64, Vec<f64>)], pick: &[usize]) -> usize {
    (0..evaluated.len())
        .min_by(|&a, &b| mean_of(&evaluated[a].1, pick).total_cmp(&mean_of(&evaluated[b].1, pick)))
        .expect("at least one candidate")
}

/// The minimum of the parabola in log ν through the best candidate (by mean error over
/// `pick`) and its two neighbours, kept between them; the best candidate itself at either
/// end of the sorted candidates, or where the three do not bend upwards.
fn parabolic_minimum(evaluated: &[(f64, Vec<f64>)], pick: &[usize]) -> f64 {
    let b = best_candidate(evaluated, pick);
    if b == 0 || b + 1 == evaluated.len() {
        return evaluated[b].0;
    }
    let x = |i: usize| evaluated[i].0.ln();
    let y = |i: usize| mean_of(&evaluated[i].1, pick);
    let (x0, x1, x2) = (x(b - 1), x(b), x(b + 1));
    let (y0, y1, y2) = (y(b - 1), y(b), y(b + 1));
    if !(y0.is_finite() && y2.is_finite()) {
        return evaluated[b].0;
    }
    // Vertex of the parabola through three points.
    let num = (x1 - x0).powi(2) * (y1 - y2) - (x1 - x2).powi(2) * (y1 - y0);
    let den = (x1 - x0) * (y1 - y2) - (x1 - x2) * (y1 - y0);
    if den.abs() < 1e-300 || !num.is_finite() {
        return evaluated[b].0;
    }
    let xv = x1 - 0.5 * num / den;
    if !xv.is_finite() {
        return evaluated[b].0;
    }
    xv.clamp(x0, x2).exp()
}

/// The network fit: the grid value of the network's viscosity input that minimises
/// err_n2 (the mean position error after two network steps from observed states, as
/// DLF's metric) over the sequence. `None` when the sequence cannot tell (fewer than 3
/// frames, so no two-step sample, or no grid value with a finite error): the caller
/// keeps the given viscosity.
pub fn fit_viscosity_network(
    net: &rivulet_cconv::network::CConvNet,
    record: &SceneRecord,
    progress: &mut dyn FnMut(Progress),
) -> Option<ViscosityFit> {
    if record.frames < 3 {
        return None;
    }
    let stride = (record.frames / 5).max(1);
    let mut curve = Vec::new();
    for (i, nu) in VISCOSITY_GRID.iter().enumerate() {
        let mut r = record.clone();
        r.viscosity.iter_mut().for_each(|v| *v = *nu as f32);
        let e = rivulet_cconv::eval::step_errors(net, std::slice::from_ref(&r), stride);
        // A grid value where the network blew up (NaN, ∞) is never the best, and JSON
        // has no ∞: it is left out of the curve.
        if e.err_n2.is_finite() {
            curve.push((*nu, e.err_n2));
        }
        progress(Progress::Step {
            done: i + 1,
            total: VISCOSITY_GRID.len(),
            message: format!("viscosity {nu} m²/s: err_n2 {:.4} m", e.err_n2),
        });
    }
    let best = (0..curve.len()).min_by(|&a, &b| curve[a].1.total_cmp(&curve[b].1))?;
    let tol = curve[best].1 * 1.01;
    let near: Vec<usize> = (0..curve.len()).filter(|&i| curve[i].1 <= tol).collect();
    let lo = near
        .iter()
        .min()
        .copied()
        .unwrap_or(best)
        .min(best.saturating_sub(1));
    let hi = near
        .iter()
        .max()
        .copied()
        .unwrap_or(best)
        .max((best + 1).min(curve.len() - 1));
    let mut notes = Vec::new();
    let network_input = clamped_input(curve[best].0, &mut notes);
    Some(ViscosityFit {
        network_input,
        viscosity_estimate: curve[best].0,
        viscosity_interval: [curve[lo].0, curve[hi].0],
        curve,
        method: ViscosityFitMethod::Network,
        windows: Vec::new(),
        start_mismatch: Vec::new(),
        notes,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn candidates(curve: &[(f64, f64)]) -> Vec<(f64, Vec<f64>)> {
        curve.iter().map(|(nu, e)| (*nu, vec![*e])).collect()
    }

    #[test]
    fn parabolic_minimum_finds_the_vertex_in_log_space() {
        // e = (ln ν − ln 0.2)² + 1 at ν = 0.1, 0.3, 1: the vertex is 0.2 exactly.
        let f = |nu: f64| (nu.ln() - 0.2f64.ln()).powi(2) + 1.0;
        let c = candidates(&[(0.01, f(0.01)), (0.1, f(0.1)), (0.3, f(0.3)), (1.0, f(1.0))]);
        let v = parabolic_minimum(&c, &[0]);
        assert!((v - 0.2).abs() < 1e-9, "{v}");
    }

    #[test]
    fn parabolic_minimum_keeps_an_edge_or_a_flat_best() {
        let c = candidates(&[(0.01, 1.0), (0.1, 2.0), (1.0, 3.0)]);
        assert_eq!(parabolic_minimum(&c, &[0]), 0.01);
        let c = candidates(&[(0.01, 3.0), (0.1, 1.0), (1.0, f64::INFINITY)]);
        assert_eq!(parabolic_minimum(&c, &[0]), 0.1);
    }
}
