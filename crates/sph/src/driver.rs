//! Running a solver over a duration and sampling it at a frame rate.

use std::time::Instant;

use crate::{Dfsph, SolverError};

/// Totals of a run. The means are kept up to date from running sums, so a run resumed
/// from a checkpoint (which stores these totals) reports the whole run.
#[derive(Clone, Debug, Default, serde::Serialize, serde::Deserialize)]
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
    /// Running sums behind the means.
    #[serde(default)]
    pub sums: [f64; 5],
    /// Retakes of steps that blew up (see [`Dfsph::step_limited`]). Left out of the serialised totals when zero, so runs
    /// without a retry serialise exactly as before this field existed.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub step_retries: u64,
}

fn is_zero(n: &u64) -> bool {
    *n == 0
}

impl RunStats {
    fn add(&mut self, s: &crate::StepStats) {
        self.steps += 1;
        self.step_retries += u64::from(s.retries);
        self.sums[0] += s.density_error_avg;
        self.sums[1] += s.pressure_iterations as f64;
        self.sums[2] += s.divergence_iterations as f64;
        self.sums[3] += s.viscosity_iterations as f64;
        self.sums[4] += s.mean_neighbors;
        self.density_error_max = self.density_error_max.max(s.density_error_max);
        let n = self.steps as f64;
        self.density_error_avg = self.sums[0] / n;
        self.pressure_iterations_avg = self.sums[1] / n;
        self.divergence_iterations_avg = self.sums[2] / n;
        self.viscosity_iterations_avg = self.sums[3] / n;
        self.mean_neighbors = self.sums[4] / n;
    }
}

/// Steps `solver` until `duration` seconds, calling `frame(k, solver, stats)` at t = k/fps
/// for k = 0, 1, … (frame 0 is the initial state). Steps are shortened to land on frame
/// times exactly, so frames are exactly 1/fps apart. `progress(t)` is called after every
/// step.
///
/// On a blow-up the frames already delivered stay delivered and the error is returned
/// together with the totals so far.
pub fn run_frames<F, P, E>(
    solver: &mut Dfsph,
    duration: f64,
    fps: f64,
    frame: F,
    progress: P,
) -> Result<RunStats, RunFailure<E>>
where
    F: FnMut(usize, &Dfsph, &RunStats) -> Result<(), E>,
    P: FnMut(f64),
{
    run_frames_from(
        solver,
        duration,
        fps,
        None,
        RunStats::default(),
        frame,
        progress,
    )
}

/// [`run_frames`] continued from a checkpoint: `done` is the last frame already delivered
/// (the solver's state is at that frame, t = done/fps) and `stats` the totals up to it.
/// With `done = None` this is a fresh run that starts by delivering frame 0.
pub fn run_frames_from<F, P, E>(
    solver: &mut Dfsph,
    duration: f64,
    fps: f64,
    done: Option<usize>,
    mut stats: RunStats,
    mut frame: F,
    mut progress: P,
) -> Result<RunStats, RunFailure<E>>
where
    F: FnMut(usize, &Dfsph, &RunStats) -> Result<(), E>,
    P: FnMut(f64),
{
    let frame_count = (duration * fps + 1e-9).floor() as usize;
    let first = match done {
        None => {
            if let Err(e) = frame(0, solver, &stats) {
                return Err(Box::new((stats, RunError::Frame(e))));
            }
            stats.frames = 1;
            1
        }
        Some(k) => k + 1,
    };
    for k in first..=frame_count {
        let target = k as f64 / fps;
        // Tolerate rounding: a frame is reached within a microsecond.
        while solver.time() < target - 1e-6 {
            let remaining = (target - solver.time()) as f32;
            let t0 = Instant::now();
            let step = solver.step_limited(remaining);
            stats.wall_s += t0.elapsed().as_secs_f64();
            stats.simulated_s = solver.time();
            match step {
                Ok(s) => stats.add(&s),
                Err(e) => return Err(Box::new((stats, RunError::Solver(e)))),
            }
            progress(solver.time());
        }
        stats.frames = k + 1;
        if let Err(e) = frame(k, solver, &stats) {
            return Err(Box::new((stats, RunError::Frame(e))));
        }
    }
    Ok(stats)
}

/// A run that stopped early: the totals up to the stop, and why.
pub type RunFailure<E> = Box<(RunStats, RunError<E>)>;

/// Why a run stopped early.
#[derive(Debug, thiserror::Error)]
pub enum RunError<E> {
    #[error(transparent)]
    Solver(SolverError),
    #[error("writing a frame failed: {0}")]
    Frame(E),
}

#[cfg(test)]
mod tests {
    use super::RunStats;

    #[test]
    fn step_retries_are_serialised_only_when_there_were_some() {
        // Records embed these totals, so a run without retakes must serialise exactly as
        // before the field existed (the data set's hashes depend on it).
        let healthy = serde_json::to_string(&RunStats::default()).unwrap();
        assert!(!healthy.contains("step_retries"), "{healthy}");
        let back: RunStats = serde_json::from_str(&healthy).unwrap();
        assert_eq!(back.step_retries, 0);
        let retried = RunStats {
            step_retries: 2,
            ..Default::default()
        };
        let text = serde_json::to_string(&retried).unwrap();
        assert!(text.contains("\"step_retries\":2"), "{text}");
    }
}
