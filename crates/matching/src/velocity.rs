//! Velocity inference from two consecutive point clouds (§3.1, Table 2).
//!
//! Reconstructed clouds carry no particle identity, so the velocity of point a_i of the
//! first frame is (b − a_i)/Δt for the point b of the next frame it is matched to:
//! - [`Method::Nearest`]: b is a_i's nearest neighbour (the paper's eq. 2); several points
//!   may share one b, which is the failure Table 2 shows;
//! - [`Method::Hungarian`]: b = b_σ(i) for the optimal one-to-one assignment σ
//!   ([`crate::optimal_assignment`]; the paper uses the Hungarian algorithm);
//! - `mean`: every point gets the mean of the matched velocities, for free fall. For any
//!   one-to-one matching this is (mean(B) − mean(A))/Δt;
//! - `smooth`: each velocity is averaged over the points of the first frame within a
//!   radius (poly6 weights, as SPH smooths fields), for motion that is not free fall.

use glam::Vec3;
use rivulet_neighbors::CellList;

use crate::kdtree::KdTree;
use crate::{check_cloud, optimal_assignment, Assignment, AssignmentOptions, MatchError};

/// How points of the first frame are matched to the second.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Method {
    Nearest,
    Hungarian,
}

impl std::str::FromStr for Method {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "nearest" => Ok(Method::Nearest),
            "hungarian" | "optimal" => Ok(Method::Hungarian),
            _ => Err(format!(
                "unknown method '{s}' (expected nearest or hungarian)"
            )),
        }
    }
}

impl std::fmt::Display for Method {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Method::Nearest => "nearest",
            Method::Hungarian => "hungarian",
        })
    }
}

/// Options of [`infer_velocities`].
#[derive(Clone, Debug)]
pub struct VelocityOptions {
    pub method: Method,
    /// Give every point the mean velocity (free fall).
    pub mean: bool,
    /// Average over neighbours within this radius (metres); exclusive with `mean`.
    pub smooth: Option<f32>,
    /// Time between the frames, seconds.
    pub dt: f64,
    pub assignment: AssignmentOptions,
}

impl Default for VelocityOptions {
    fn default() -> Self {
        Self {
            method: Method::Hungarian,
            mean: false,
            smooth: None,
            dt: 0.02,
            assignment: AssignmentOptions::default(),
        }
    }
}

/// The velocity of every point of the first frame, and how it was matched.
#[derive(Clone, Debug)]
pub struct VelocityField {
    pub velocities: Vec<[f32; 3]>,
    /// `targets[i]`: the point of the second frame that point i was matched to.
    pub targets: Vec<usize>,
    /// The optimal assignment's certificate, for [`Method::Hungarian`].
    pub assignment: Option<Assignment>,
}

/// Each point of `from` to its nearest point of `to` (ties: the lower index of the
/// tree's order). The clouds may differ in size.
pub fn nearest_targets(from: &[[f32; 3]], to: &[[f32; 3]]) -> Result<Vec<usize>, MatchError> {
    use rayon::prelude::*;
    check_cloud(from, "from")?;
    check_cloud(to, "to")?;
    let tree = KdTree::new(&crate::to_f64(to));
    Ok(crate::to_f64(from)
        .par_iter()
        .map_init(Vec::new, |buf, q| {
            tree.k_best(q, 1, buf);
            buf[0].1 as usize
        })
        .collect())
}

/// Velocities of the points of `from` (the earlier frame) towards `to` (the frame `dt`
/// later). Errors name the problem: empty clouds, non-finite coordinates, clouds of
/// different sizes for the one-to-one method, or an invalid option.
pub fn infer_velocities(
    from: &[[f32; 3]],
    to: &[[f32; 3]],
    opts: &VelocityOptions,
) -> Result<VelocityField, MatchError> {
    if !(opts.dt.is_finite() && opts.dt > 0.0) {
        return Err(MatchError::InvalidOption(format!(
            "dt must be positive, got {}",
            opts.dt
        )));
    }
    if let Some(r) = opts.smooth {
        if !(r.is_finite() && r > 0.0) {
            return Err(MatchError::InvalidOption(format!(
                "the smoothing radius must be positive, got {r}"
            )));
        }
        if opts.mean {
            return Err(MatchError::InvalidOption(
                "mean and smooth exclude each other".into(),
            ));
        }
    }
    let (targets, assignment) = match opts.method {
        Method::Nearest => (nearest_targets(from, to)?, None),
        Method::Hungarian => {
            let a = optimal_assignment(from, to, &opts.assignment)?;
            (a.target_of.clone(), Some(a))
        }
    };
    let inv = 1.0 / opts.dt;
    let mut v: Vec<[f64; 3]> = targets
        .iter()
        .enumerate()
        .map(|(i, &j)| {
            let (a, b) = (from[i], to[j]);
            [0, 1, 2].map(|d| (b[d] as f64 - a[d] as f64) * inv)
        })
        .collect();
    if opts.mean {
        let n = v.len() as f64;
        let m = [0, 1, 2].map(|d| crate::sum_f64(v.iter().map(|x| x[d])) / n);
        v.iter_mut().for_each(|x| *x = m);
    }
    let mut velocities: Vec<[f32; 3]> = v.iter().map(|x| x.map(|c| c as f32)).collect();
    if let Some(r) = opts.smooth {
        velocities = smooth_velocities(from, &velocities, r);
    }
    Ok(VelocityField {
        velocities,
        targets,
        assignment,
    })
}

/// Averages each velocity over the points within `radius` of its point (itself
/// included), with poly6 weights (h² − r²)³.
pub fn smooth_velocities(
    positions: &[[f32; 3]],
    velocities: &[[f32; 3]],
    radius: f32,
) -> Vec<[f32; 3]> {
    let pts: Vec<Vec3> = positions.iter().map(|&p| Vec3::from(p)).collect();
    let list = CellList::new(&pts, radius);
    let nb = list.neighbors(&pts, radius, false);
    let h2 = radius * radius;
    (0..pts.len())
        .map(|i| {
            let (mut sum, mut wsum) = (Vec3::ZERO, 0.0f32);
            for &j in nb.of(i) {
                let j = j as usize;
                let w = (h2 - pts[i].distance_squared(pts[j])).max(0.0).powi(3);
                sum += w * Vec3::from(velocities[j]);
                wsum += w;
            }
            // A point always finds itself (distance 0, weight h⁶ > 0).
            if wsum > 0.0 {
                (sum / wsum).into()
            } else {
                velocities[i]
            }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn block() -> Vec<[f32; 3]> {
        let mut p = Vec::new();
        for x in 0..8 {
            for y in 0..6 {
                for z in 0..5 {
                    p.push([x as f32 * 0.05, y as f32 * 0.05, z as f32 * 0.05]);
                }
            }
        }
        p
    }

    #[test]
    fn a_translated_block_gets_its_velocity_from_the_assignment_not_from_nearest() {
        let a = block();
        // 3 cm down in 0.02 s: −1.5 m/s, more than half the spacing, and shuffled.
        let mut b: Vec<[f32; 3]> = a.iter().map(|p| [p[0], p[1] - 0.03, p[2]]).collect();
        b.reverse();
        let hung = infer_velocities(&a, &b, &VelocityOptions::default()).unwrap();
        for v in &hung.velocities {
            assert!((v[1] + 1.5).abs() < 1e-4 && v[0].abs() < 1e-4, "{v:?}");
        }
        let near = VelocityOptions {
            method: Method::Nearest,
            ..Default::default()
        };
        let nv = infer_velocities(&a, &b, &near).unwrap();
        // Nearest picks the lattice point 2 cm up for the inner layers.
        assert!(nv.velocities.iter().any(|v| (v[1] - 1.0).abs() < 1e-4));
        let mean = VelocityOptions { mean: true, ..near };
        let mv = infer_velocities(&a, &b, &mean).unwrap();
        assert!(mv.velocities.iter().all(|v| v == &mv.velocities[0]));
    }

    #[test]
    fn smoothing_keeps_a_uniform_field_and_averages_noise() {
        let a = block();
        let v: Vec<[f32; 3]> = (0..a.len())
            .map(|i| [if i % 2 == 0 { 1.0 } else { -1.0 }, 2.0, 0.0])
            .collect();
        let s = smooth_velocities(&a, &v, 0.12);
        let mean_abs_x = s.iter().map(|v| v[0].abs()).sum::<f32>() / s.len() as f32;
        assert!(mean_abs_x < 0.5, "{mean_abs_x}");
        assert!(s.iter().all(|v| (v[1] - 2.0).abs() < 1e-5));
    }

    #[test]
    fn bad_options_are_errors() {
        let a = block();
        let bad_dt = VelocityOptions {
            dt: 0.0,
            ..Default::default()
        };
        assert!(infer_velocities(&a, &a, &bad_dt)
            .unwrap_err()
            .to_string()
            .contains("dt must be positive"));
        let both = VelocityOptions {
            mean: true,
            smooth: Some(0.1),
            ..Default::default()
        };
        assert!(infer_velocities(&a, &a, &both).is_err());
        let near = VelocityOptions {
            method: Method::Nearest,
            ..Default::default()
        };
        // Nearest accepts clouds of different sizes; the one-to-one method does not.
        assert!(infer_velocities(&a, &a[..10], &near).is_ok());
        assert!(matches!(
            infer_velocities(&a, &a[..10], &VelocityOptions::default()),
            Err(MatchError::SizeMismatch { .. })
        ));
    }
}
