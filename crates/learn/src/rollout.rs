//! The rollout: one loop for every predictor, for `evaluate` and `predict` alike.

use std::time::Instant;

use rivulet_cconv::eval::Solids;

use crate::{Boundary, LearnError, Predictor, SolveStats};

/// One frame of a rollout, as the callback sees it.
pub struct Frame<'a> {
    /// 0 for the initial state, then 1, 2, … for the predicted frames.
    pub index: usize,
    pub positions: &'a [[f32; 3]],
    pub velocities: &'a [[f32; 3]],
    /// Particles of this frame outside the container or inside an obstacle (0 for the
    /// initial state, which is not counted).
    pub penetrations: usize,
    /// The constraint solve of this frame's step, if the predictor ran one.
    pub solve: Option<SolveStats>,
}

/// Why a rollout ended before its last frame.
#[derive(Clone, Debug, PartialEq)]
pub enum Stop {
    /// A predicted position was NaN or infinite (the frame is not taken).
    NonFinite { frame: usize },
    /// A particle got faster than the limit (the frame is not taken).
    TooFast {
        frame: usize,
        speed: f32,
        limit: f32,
    },
}

impl std::fmt::Display for Stop {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            Stop::NonFinite { frame } => {
                write!(f, "stopped: non-finite positions at frame {frame}")
            }
            // As the reference solver's `max_speed`.
            Stop::TooFast {
                frame,
                speed,
                limit,
            } => write!(
                f,
                "stopped: the rollout diverged at frame {frame} (a particle reached {speed:.0} m/s, above --max-speed {limit})"
            ),
        }
    }
}

/// What a rollout did.
#[derive(Clone, Debug, Default)]
pub struct RolloutSummary {
    /// Predicted frames taken (the initial state not counted).
    pub frames: usize,
    /// Particle-frames outside the container or inside an obstacle, over the predicted
    /// frames.
    pub penetrations: usize,
    /// Wall time in the predictor's steps.
    pub step_seconds: f64,
    /// Constraint solver iterations summed over the steps, and the steps that did not
    /// reach c_threshold.
    pub solve_iterations: u64,
    /// Steps that ran a constraint solve.
    pub solves: usize,
    pub unconverged_solves: usize,
    pub stop: Option<Stop>,
    /// The last state taken.
    pub positions: Vec<[f32; 3]>,
    pub velocities: Vec<[f32; 3]>,
}

/// The rollout's start and length.
pub struct Rollout<'a> {
    pub positions: &'a [[f32; 3]],
    pub velocities: &'a [[f32; 3]],
    pub viscosity: &'a [f32],
    /// Steps to take.
    pub frames: usize,
    /// Stop when a particle is faster than this (m/s); non-finite positions always stop.
    pub max_speed: Option<f32>,
}

/// Rolls `predictor` out from `start` in `boundary`, counting penetrations of `solids`,
/// and calls `on_frame` for the initial state and for every frame taken.
pub fn rollout<P: Predictor + ?Sized>(
    predictor: &P,
    boundary: &Boundary,
    solids: &Solids,
    start: &Rollout,
    mut on_frame: impl FnMut(&Frame) -> Result<(), LearnError>,
) -> Result<RolloutSummary, LearnError> {
    if let Some(limit) = start.max_speed {
        // NaN would silently switch the divergence stop off; ≤ 0 would stop at frame 1.
        if !(limit.is_finite() && limit > 0.0) {
            return Err(LearnError::Invalid(format!(
                "the speed limit must be a positive number of m/s, got {limit}"
            )));
        }
    }
    let mut s = RolloutSummary {
        positions: start.positions.to_vec(),
        velocities: start.velocities.to_vec(),
        ..Default::default()
    };
    on_frame(&Frame {
        index: 0,
        positions: &s.positions,
        velocities: &s.velocities,
        penetrations: 0,
        solve: None,
    })?;
    for k in 1..=start.frames {
        let t = Instant::now();
        let step = predictor.step(&s.positions, &s.velocities, start.viscosity, boundary)?;
        s.step_seconds += t.elapsed().as_secs_f64();
        if step.positions.iter().flatten().any(|c| !c.is_finite()) {
            s.stop = Some(Stop::NonFinite { frame: k });
            break;
        }
        if let Some(limit) = start.max_speed {
            let top = step
                .velocities
                .iter()
                .map(|v| (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt())
                .fold(0.0f32, f32::max);
            if top > limit {
                s.stop = Some(Stop::TooFast {
                    frame: k,
                    speed: top,
                    limit,
                });
                break;
            }
        }
        if let Some(st) = step.solve {
            s.solve_iterations += st.iterations as u64;
            s.solves += 1;
            s.unconverged_solves += usize::from(!st.converged);
        }
        s.positions = step.positions;
        s.velocities = step.velocities;
        let penetrations = solids.count_penetrations(&s.positions);
        s.penetrations += penetrations;
        s.frames = k;
        on_frame(&Frame {
            index: k,
            positions: &s.positions,
            velocities: &s.velocities,
            penetrations,
            solve: step.solve,
        })?;
    }
    Ok(s)
}
