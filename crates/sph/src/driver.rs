//! Running a solver over a duration and sampling it at a frame rate.

use std::time::Instant;

use crate::{Dfsph, SolverError};

/// Totals of a run.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct RunStats {
    pub steps: u64,
    pub frames: usize,
    pub simulated_s: f64,
    /// Wall time spent in solver steps (frame output excluded).
    pub wall_s: f64,
    /// Mean over steps of the mean over particles of max(ρ/ρ0 − 1, 0).
    pub density_error_avg: f64,
    /// Max over steps and particles of max(ρ/ρ0 − 1, 0).
    pub density_error_max: f64,
    pub pressure_iterations_avg: f64,
    pub divergence_iterations_avg: f64,
    pub viscosity_iterations_avg: f64,
    pub mean_neighbors: f64,
}

/// Steps `solver` until `duration` seconds, calling `frame(k, solver)` at t = k/fps for
/// k = 0, 1, … (frame 0 is the initial state). Steps are shortened to land on frame times
/// exactly, so frames are exactly 1/fps apart. `progress(t)` is called after every step.
///
/// On a blow-up the frames already delivered stay delivered and the error is returned
/// together with the totals so far.
pub fn run_frames<F, P, E>(
    solver: &mut Dfsph,
    duration: f64,
    fps: f64,
    mut frame: F,
    mut progress: P,
) -> Result<RunStats, (RunStats, RunError<E>)>
where
    F: FnMut(usize, &Dfsph) -> Result<(), E>,
    P: FnMut(f64),
{
    let mut stats = RunStats::default();
    let frame_count = (duration * fps + 1e-9).floor() as usize;
    let start_time = solver.time();
    let mut sums = [0.0f64; 5];
    if let Err(e) = frame(0, solver) {
        return Err((stats, RunError::Frame(e)));
    }
    stats.frames = 1;
    for k in 1..=frame_count {
        let target = start_time + k as f64 / fps;
        // Tolerate rounding: a frame is reached within a microsecond.
        while solver.time() < target - 1e-6 {
            let remaining = (target - solver.time()) as f32;
            let t0 = Instant::now();
            let step = solver.step_limited(remaining);
            stats.wall_s += t0.elapsed().as_secs_f64();
            match step {
                Ok(s) => {
                    stats.steps += 1;
                    sums[0] += s.density_error_avg;
                    sums[1] += s.pressure_iterations as f64;
                    sums[2] += s.divergence_iterations as f64;
                    sums[3] += s.viscosity_iterations as f64;
                    sums[4] += s.mean_neighbors;
                    stats.density_error_max = stats.density_error_max.max(s.density_error_max);
                }
                Err(e) => {
                    finish(&mut stats, &sums, solver.time() - start_time);
                    return Err((stats, RunError::Solver(e)));
                }
            }
            progress(solver.time() - start_time);
        }
        if let Err(e) = frame(k, solver) {
            finish(&mut stats, &sums, solver.time() - start_time);
            return Err((stats, RunError::Frame(e)));
        }
        stats.frames += 1;
    }
    finish(&mut stats, &sums, solver.time() - start_time);
    Ok(stats)
}

fn finish(stats: &mut RunStats, sums: &[f64; 5], simulated: f64) {
    let n = stats.steps.max(1) as f64;
    stats.simulated_s = simulated;
    stats.density_error_avg = sums[0] / n;
    stats.pressure_iterations_avg = sums[1] / n;
    stats.divergence_iterations_avg = sums[2] / n;
    stats.viscosity_iterations_avg = sums[3] / n;
    stats.mean_neighbors = sums[4] / n;
}

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum RunError<E> {
    #[error(transparent)]
    Solver(SolverError),
    #[error("writing a frame failed: {0}")]
    Frame(E),
}
