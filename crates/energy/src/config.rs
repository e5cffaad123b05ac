//! [`SolverConfig`]: every knob of the energy solver, validated, serialisable (it is stored
//! in model metadata).

use serde::{Deserialize, Serialize};

use crate::EnergyError;

/// How [`Solver::solve_dynamics`](crate::Solver::solve_dynamics) steps.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Method {
    /// Algorithm 2: one λ for the whole state, λ = −c / (Σ w_i‖g_i‖² + ε), Y ← Y + λ·w·g
    /// with the exact gradient g = ∇_Y c.
    Global,
    /// The per-constraint PBD Jacobi form (eq. 7–9): one λ_i per density constraint, all
    /// corrections applied together, then a projection onto the boundary constraints.
    Jacobi,
}

/// The kernel gradient of the Jacobi step.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum JacobiGradient {
    /// The spiky gradient, as Macklin & Müller 2013: not the gradient of the density.
    Spiky,
    /// The exact gradient of the density kernel (written `poly6` by models made when poly6
    /// was the only density kernel).
    #[serde(alias = "poly6")]
    Exact,
}

/// The SPH estimator of the density constraint (eq. 6).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum DensityKernel {
    /// Poly6, as Position Based Fluids: ρ0 calibrated on the rest lattice of spacing 2r and
    /// the Akinci boundary volumes rescaled so that fluid 2r in front of a flat wall is at
    /// rest ([`BoundarySet::rest_scale`](crate::BoundarySet::rest_scale)).
    Poly6,
    /// The reference solver's own estimator (the cubic spline of SPlisHSPlasH's
    /// `CubicKernel`, fluid volume (2r)³, unscaled Akinci boundary volumes, ρ0 = 1): the
    /// density that DFSPH holds at rest in the training data, and that the density error
    /// of `rivulet eval` measures.
    CubicSpline,
}

/// Every knob of the solver. Lengths in metres.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct SolverConfig {
    /// Particle radius r; the rest lattice has spacing 2r.
    pub particle_radius: f32,
    /// Support radius h of the density kernel (PBF and SPlisHSPlasH use 4r).
    pub kernel_radius: f32,
    /// The density estimator.
    pub density_kernel: DensityKernel,
    /// Stop when the constraint energy c falls below this (the weighted sum over particles
    /// of squared violations, so it grows with the particle count).
    pub c_threshold: f64,
    /// With n fluid particles, also stop when c < n × this while the boundary part of c
    /// is below `c_threshold`: a mean squared density violation per particle, the way
    /// DFSPH stops on the average density error, so that a large scene is not held to a
    /// ten times stricter mean than a small one, while walls keep the absolute bound.
    /// The default 1e-6 is an RMS violation of 0.1 %; 0 is the paper's Algorithm 2,
    /// c < c_threshold alone.
    pub c_threshold_per_particle: f64,
    /// N_max of Algorithm 2; 0 only evaluates.
    pub max_iterations: u32,
    /// ε of eq. 9 and Algorithm 2 line 7 (the relaxation against vanishing gradients).
    pub epsilon: f64,
    /// Weight of Σ_i C_i² (density, eq. 5) in c.
    pub density_weight: f64,
    /// Weight of Σ_(i,b) φ_ib² (boundary non-penetration, m⁻²) in c.
    pub boundary_weight: f64,
    /// The distance d_min a fluid particle keeps in front of each nearby boundary
    /// particle's tangent plane.
    pub boundary_distance: f32,
    /// Boundary particles within this distance of a fluid particle's path x → x + Y take
    /// part in its non-penetration constraint.
    pub boundary_search: f32,
    /// `max(C_i, 0)`: only compression is a violation (free surfaces, PBF's usual choice).
    pub unilateral: bool,
    pub method: Method,
    pub jacobi_gradient: JacobiGradient,
    /// The largest displacement of any particle in one iteration (a guard against the
    /// c/ε blow-up of a step where the gradient nearly vanishes).
    pub max_step: f32,
    /// Verlet skin: neighbour lists are built at radius h + skin and reused until some
    /// particle has moved skin/2 (exact, since no pair can come closer than h unlisted);
    /// then the fluid lists are rebuilt, and the boundary lists of the particles that
    /// moved more than skin/2 since theirs were made (the boundary is static).
    /// The default r/4 measured 3–6 % faster per rollout step than r/2 with the
    /// per-particle bound (a solve moves its particles little in its few iterations).
    pub skin: f32,
    /// How many times a step that does not lower c is halved before it is taken anyway
    /// (0: the plain λ step of Algorithm 2 / eq. 9).
    pub backtracking: u32,
    /// Confidences a_i below this count as this in the inverse masses w_i = 1/a_i.
    pub min_confidence: f32,
}

impl Default for SolverConfig {
    fn default() -> Self {
        let r = 0.025;
        Self {
            particle_radius: r,
            kernel_radius: 4.0 * r,
            density_kernel: DensityKernel::CubicSpline,
            c_threshold: 1e-4,
            c_threshold_per_particle: 1e-6,
            max_iterations: 50,
            epsilon: 1e-6,
            density_weight: 1.0,
            boundary_weight: 1.0,
            boundary_distance: r,
            boundary_search: 2.0 * r,
            unilateral: true,
            method: Method::Jacobi,
            jacobi_gradient: JacobiGradient::Spiky,
            max_step: r,
            backtracking: 0,
            skin: 0.25 * r,
            min_confidence: 1e-6,
        }
    }
}

fn bad(field: &'static str, value: impl std::fmt::Display, expected: String) -> EnergyError {
    EnergyError::Config {
        field,
        value: value.to_string(),
        expected,
    }
}

impl SolverConfig {
    /// Checks every field; the error names the field, its value and the allowed range.
    pub fn validate(&self) -> Result<(), EnergyError> {
        let r = self.particle_radius;
        if !(r.is_finite() && r > 0.0 && r <= 10.0) {
            return Err(bad("particle_radius", r, "0 < r ≤ 10 m".into()));
        }
        // Below 2.5r an interior particle has almost no neighbours at spacing 2r; above 8r
        // the neighbour counts (hundreds) make every iteration needlessly slow.
        let h = self.kernel_radius;
        if !(h.is_finite() && h >= 2.5 * r && h <= 8.0 * r) {
            return Err(bad(
                "kernel_radius",
                h,
                format!("2.5r ≤ h ≤ 8r, i.e. {} to {} m", 2.5 * r, 8.0 * r),
            ));
        }
        let c = self.c_threshold;
        if !(c.is_finite() && c >= 0.0) {
            return Err(bad("c_threshold", c, "finite, ≥ 0".into()));
        }
        let t = self.c_threshold_per_particle;
        // 1e-2 is an RMS violation of 10 %: beyond it the solve would stop on any state.
        if !(t.is_finite() && (0.0..=1e-2).contains(&t)) {
            return Err(bad(
                "c_threshold_per_particle",
                t,
                "0 ≤ value ≤ 1e-2 (an RMS violation of 10 %)".into(),
            ));
        }
        if self.max_iterations > 100_000 {
            return Err(bad(
                "max_iterations",
                self.max_iterations,
                "0 to 100000".into(),
            ));
        }
        let e = self.epsilon;
        if !(e.is_finite() && e > 0.0 && e <= 1e6) {
            return Err(bad("epsilon", e, "0 < ε ≤ 1e6".into()));
        }
        for (field, w) in [
            ("density_weight", self.density_weight),
            ("boundary_weight", self.boundary_weight),
        ] {
            if !(w.is_finite() && (0.0..=1e12).contains(&w)) {
                return Err(bad(field, w, "0 ≤ weight ≤ 1e12".into()));
            }
        }
        if self.density_weight == 0.0 && self.boundary_weight == 0.0 {
            return Err(bad(
                "density_weight",
                0,
                "density_weight and boundary_weight cannot both be 0".into(),
            ));
        }
        let d = self.boundary_distance;
        if !(d.is_finite() && d >= 0.0 && d <= 2.0 * r) {
            return Err(bad(
                "boundary_distance",
                d,
                format!("0 ≤ d_min ≤ 2r = {} m", 2.0 * r),
            ));
        }
        let s = self.boundary_search;
        if !(s.is_finite() && s >= r && s <= h) {
            return Err(bad(
                "boundary_search",
                s,
                format!("r ≤ radius ≤ h, i.e. {r} to {h} m"),
            ));
        }
        let m = self.max_step;
        if !(m.is_finite() && m > 0.0 && m <= h) {
            return Err(bad("max_step", m, format!("0 < max_step ≤ h = {h} m")));
        }
        let k = self.skin;
        if !(k.is_finite() && k > 0.0 && k <= h) {
            return Err(bad("skin", k, format!("0 < skin ≤ h = {h} m")));
        }
        if self.backtracking > 30 {
            return Err(bad("backtracking", self.backtracking, "0 to 30".into()));
        }
        let a = self.min_confidence;
        if !(a.is_finite() && a > 0.0 && a <= 1.0) {
            return Err(bad("min_confidence", a, "0 < value ≤ 1".into()));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_valid_and_round_trip_through_toml_and_json() {
        let c = SolverConfig::default();
        c.validate().unwrap();
        let t = toml::to_string(&c).unwrap();
        assert_eq!(toml::from_str::<SolverConfig>(&t).unwrap(), c);
        let j = serde_json::to_string(&c).unwrap();
        assert_eq!(serde_json::from_str::<SolverConfig>(&j).unwrap(), c);
        // A partial file takes the defaults for the rest; an unknown key is refused.
        let p: SolverConfig = toml::from_str("method = \"global\"\nmax_iterations = 7").unwrap();
        assert_eq!((p.method, p.max_iterations), (Method::Global, 7));
        assert_eq!(p.epsilon, c.epsilon);
        assert!(toml::from_str::<SolverConfig>("max_iteration = 7").is_err());
        assert!(toml::from_str::<SolverConfig>("method = \"newton\"").is_err());
    }

    #[test]
    fn out_of_range_values_are_named() {
        let cases: Vec<(&str, SolverConfig)> = vec![
            (
                "particle_radius",
                SolverConfig {
                    particle_radius: -1.0,
                    ..Default::default()
                },
            ),
            (
                "kernel_radius",
                SolverConfig {
                    kernel_radius: 0.04,
                    ..Default::default()
                },
            ),
            (
                "kernel_radius",
                SolverConfig {
                    kernel_radius: f32::NAN,
                    ..Default::default()
                },
            ),
            (
                "c_threshold",
                SolverConfig {
                    c_threshold: -1e-3,
                    ..Default::default()
                },
            ),
            (
                "c_threshold_per_particle",
                SolverConfig {
                    c_threshold_per_particle: -1e-7,
                    ..Default::default()
                },
            ),
            (
                "c_threshold_per_particle",
                SolverConfig {
                    c_threshold_per_particle: 0.5,
                    ..Default::default()
                },
            ),
            (
                "max_iterations",
                SolverConfig {
                    max_iterations: 1 << 30,
                    ..Default::default()
                },
            ),
            (
                "epsilon",
                SolverConfig {
                    epsilon: 0.0,
                    ..Default::default()
                },
            ),
            (
                "density_weight",
                SolverConfig {
                    density_weight: -1.0,
                    ..Default::default()
                },
            ),
            (
                "boundary_weight",
                SolverConfig {
                    boundary_weight: f64::INFINITY,
                    ..Default::default()
                },
            ),
            (
                "density_weight",
                SolverConfig {
                    density_weight: 0.0,
                    boundary_weight: 0.0,
                    ..Default::default()
                },
            ),
            (
                "boundary_distance",
                SolverConfig {
                    boundary_distance: 0.2,
                    ..Default::default()
                },
            ),
            (
                "boundary_search",
                SolverConfig {
                    boundary_search: 0.5,
                    ..Default::default()
                },
            ),
            (
                "max_step",
                SolverConfig {
                    max_step: 0.0,
                    ..Default::default()
                },
            ),
            (
                "min_confidence",
                SolverConfig {
                    min_confidence: 0.0,
                    ..Default::default()
                },
            ),
        ];
        for (field, c) in cases {
            match c.validate() {
                Err(EnergyError::Config { field: f, .. }) => assert_eq!(f, field),
                other => panic!("{field}: {other:?}"),
            }
        }
    }
}
